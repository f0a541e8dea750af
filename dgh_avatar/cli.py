"""The ``dgh`` command. Every subcommand has ``--help`` and ``--seed``; those that report
numbers take ``--json FILE``. Heavy modules are imported inside the handlers so that
``dgh --help`` stays fast, and the adapters are loaded lazily (the core never imports them at
module level)."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


# ---------------------------------------------------------------------- helpers
from .cli_args import positive_int  # noqa: E402
from .io_utils import json_default as _json_default  # noqa: E402
from .io_utils import write_json as _write_json  # noqa: E402


def _common(p: argparse.ArgumentParser, json_out: bool = False) -> argparse.ArgumentParser:
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    if json_out:
        p.add_argument("--json", metavar="FILE", help="also write the reported numbers as JSON")
    return p


def _load_motion(spec: str | None, frames: int | None, fps: float, seed: int, amplitude: float = 1.0):
    """``--motion`` -> HeadMotion: a random one of ``frames`` (default 60) frames, or a motion file
    (npz or BVH), of which ``frames``, when given, keeps the first frames."""
    from .motion import HeadMotion, MotionError, random_motion

    if spec is None or spec == "random":
        return random_motion(60 if frames is None else frames, fps=fps, seed=seed, amplitude=amplitude)
    p = Path(spec)
    if p.suffix.lower() == ".bvh":
        from .adapters.bvh import read_bvh_head_motion

        motion = read_bvh_head_motion(p, fps=fps)
    else:
        motion = HeadMotion.load(p)
    if frames is not None:
        if not 1 <= frames <= len(motion):
            raise MotionError(f"{p}: --frames {frames}, but the motion has {len(motion)} frames"
                              + (f" at {motion.fps:g} fps" if p.suffix.lower() == ".bvh" else ""))
        motion = motion.slice(0, frames)
    return motion


def _user_groom(a, avatar_cloud=None):
    """``--groom`` of ``dgh animate``: read (``--groom-scale``), placed on the avatar's head
    (``--fit-groom``), resampled to ``--vertices`` per strand."""
    import numpy as np

    from .adapters.strands import read_strands

    g = read_strands(a.groom, scale=a.groom_scale)
    if a.fit_groom:
        from .adapters.avatar import fit_groom_to_head
        from .motion import DEFAULT_PIVOT

        fit = fit_groom_to_head(g, avatar_cloud, pivot=DEFAULT_PIVOT)  # both in the project frame
        moved = float(np.linalg.norm(fit.groom.roots - g.roots, axis=1).mean())
        print(f"fitted {a.groom} to the head: roots moved {moved:.3f} m on average, mean root |SDF| "
              f"{fit.root_sdf_before * 1e3:.1f} -> {fit.root_sdf_after * 1e3:.1f} mm")
        g = fit.groom
    return g.resample(a.vertices)


# ---------------------------------------------------------------------- groom
def cmd_groom_make(a) -> int:
    from .adapters.strands import write_strands
    from .toy import make_groom

    g = make_groom(a.style, num_strands=a.strands, num_vertices=a.vertices, length=a.length, seed=a.seed)
    write_strands(a.out, g)
    print(f"wrote {a.out}: {g.num_strands} strands x {a.vertices} vertices ({a.style})")
    return 0


def cmd_groom_convert(a) -> int:
    import numpy as np

    from .adapters.strands import read_strands_with_info, write_strands
    from .groom import DEFAULT_THICKNESS

    g, info = read_strands_with_info(a.input, scale=a.scale, up=a.up)
    if a.resample:
        g = g.resample(a.resample)
    lo, hi = g.bounds()
    size = float(np.linalg.norm(hi - lo))
    if not 0.02 <= size <= 5.0:  # a head of hair spans about 0.2-1 m
        print(f"dgh groom: warning: {a.input}: the groom spans {size:.4g} units after --scale {a.scale:g}; the project "
              "works in metres (a millimetre file needs --scale 0.001, centimetres --scale 0.01)", file=sys.stderr)
    defaults = {"colours": "brown", "thickness": f"a diameter of {DEFAULT_THICKNESS:g} m"}
    missing = [k for k, has in (("colours", info["has_colors"]), ("thickness", info["has_thickness"])) if not has]
    if missing:
        print(f"dgh groom: note: {a.input} stores no {' or '.join(missing)}; {a.output} gets the defaults "
              f"({', '.join(defaults[k] for k in missing)})", file=sys.stderr)
    write_strands(a.output, g)
    print(f"wrote {a.output}: {g.num_strands} strands, {g.num_points} points")
    return 0


def cmd_groom_info(a) -> int:
    from .adapters.strands import strands_info

    info = strands_info(a.input)
    print(json.dumps(info, indent=2, default=_json_default))
    _write_json(a.json, info)
    return 0


# ---------------------------------------------------------------------- motion
def cmd_motion_make(a) -> int:
    from .motion import random_motion

    m = random_motion(a.frames, fps=a.fps, seed=a.seed, amplitude=a.amplitude)
    m.save(a.out)
    info = _motion_summary(m)
    print(f"wrote {a.out}: " + ", ".join(f"{k} {v:.4g}" for k, v in info.items()))
    _write_json(a.json, info)
    return 0


def _motion_summary(m) -> dict:
    import numpy as np

    speed = np.degrees(m.angular_speed()) if len(m) > 1 else np.zeros(1)
    return {"frames": len(m), "fps": m.fps, "max_angle_deg": float(np.degrees(np.linalg.norm(m.rotvecs, axis=1)).max()),
            "max_speed_deg_s": float(speed.max()), "mean_speed_deg_s": float(speed.mean()),
            "max_translation_m": float(np.linalg.norm(m.translations, axis=1).max())}


def cmd_motion_from_bvh(a) -> int:
    from .adapters.bvh import read_bvh_head_motion

    m = read_bvh_head_motion(a.input, joint=a.joint, fps=a.fps, include_neck=not a.head_only,
                             root_motion=a.root_motion, unit_scale=a.unit_scale)
    m.save(a.out)
    info = {**_motion_summary(m), "source": str(a.input), "root_motion": bool(a.root_motion)}
    print(f"wrote {a.out}: {len(m)} frames at {m.fps:g} fps from {a.input}, max head angle "
          f"{info['max_angle_deg']:.1f} deg" + (f", max translation {info['max_translation_m']:.3f} m" if a.root_motion else ""))
    _write_json(a.json, info)
    return 0


# ---------------------------------------------------------------------- avatar
def cmd_avatar_info(a) -> int:
    from .adapters.ply import ply_info

    info = ply_info(a.input)
    print(json.dumps(info, indent=2, default=_json_default))
    _write_json(a.json, info)
    return 0


# ---------------------------------------------------------------------- animate / demo
def _hair_layer_from_args(a, body=None, avatar_cloud=None):
    """The hair layer of ``dgh animate`` from the command line (``body``: the collider;
    ``avatar_cloud``: the body Gaussians, which ``--fit-groom`` fits the groom to)."""
    from .layer import HairLayer, RigidHairLayer
    from .pretrained import load_hair_layer

    if a.fit_groom and not a.groom:
        raise ValueError("--fit-groom places a --groom strand file on the head; give --groom")
    if getattr(a, "coarse", None):
        groom = _user_groom(a, avatar_cloud).points if a.groom else None
        return HairLayer.from_checkpoints(a.coarse, a.fine, a.appearance, groom=groom, body=body,
                                          projection=a.projection), "learned (given checkpoints)"
    if a.groom and a.model == "rigid":
        return RigidHairLayer(_user_groom(a, avatar_cloud)), "rigid"
    if a.groom:
        from .pretrained import checkpoint_paths

        paths = checkpoint_paths(a.style)
        groom = _user_groom(a, avatar_cloud).points
        return HairLayer.from_checkpoints(paths.coarse, paths.fine if a.use_fine else None, paths.appearance, groom=groom, body=body,
                                          projection=a.projection), f"learned (shipped {a.style} checkpoints, your groom)"
    layer = load_hair_layer(a.style, model=a.model, render_strands=a.strands, body=body, projection=a.projection,
                            fine=a.use_fine, seed=a.seed)
    kind = "learned" if isinstance(layer, HairLayer) else "rigid"
    return layer, f"{kind} (shipped {a.style} checkpoints)" if kind == "learned" else "rigid (canonical groom attached to the head)"


def _avatar_body(a):
    """Body Gaussians (+ collision proxy) for ``dgh animate``: the toy avatar or a 3DGS PLY."""
    from .toy import toy_body_gaussians

    if not a.avatar:
        return toy_body_gaussians(count=a.body_gaussians, seed=a.seed), None, {"avatar": "toy"}
    from .adapters.avatar_cli import prepare_avatar_cli

    # into the project frame with the head pivot moved onto the toy avatar's (the shipped models'
    # head-centric grid); the collider is voxelized from the Gaussians themselves
    prep = prepare_avatar_cli(a.avatar, up=a.up, front=a.front, scale=a.scale, pivot=_parse_vec(a.pivot),
                              drop_nonfinite=a.drop_nonfinite)
    return prep.cloud, prep.collider, {"avatar": str(a.avatar), "prepare": prep.report}


def _parse_vec(s: str | None):
    if s is None:
        return None
    parts = [float(v) for v in s.split(",")]
    if len(parts) != 3:
        raise ValueError(f"expected x,y,z, got {s!r}")
    return parts


def cmd_animate(a) -> int:
    from .animate import animate_to_folder, write_report
    from .layer import LayeredAvatar

    motion = _load_motion(a.motion, a.frames, a.fps, a.seed)
    body, collider, info = _avatar_body(a)
    hair, kind = _hair_layer_from_args(a, body=collider, avatar_cloud=body)
    avatar = LayeredAvatar(body, {"hair": hair})
    learned = hasattr(hair, "dynamics")
    body_sdf = collider if collider is not None else (None if learned else _toy_collider())
    rep = animate_to_folder(avatar, motion, a.out, video=not a.no_video, preview=not a.no_preview, usd=a.usd,
                            body_sdf=body_sdf, sh_degree=a.sh_degree,
                            describe={"hair_model": kind, **info, "motion": {"frames": len(motion), "fps": motion.fps,
                                                                            "source": a.motion or "random"}})
    write_report(Path(a.out) / "report.json", rep)
    print(f"wrote {rep['frames']} PLY frames to {rep['directory']} (hair: {kind})")
    pen = (rep.get("metrics") or {}).get("penetration")
    if pen is not None and pen > 0.25:  # learned hair + projection: ~0.1%; rigid hair on fast motion: ~10%
        print(f"dgh animate: warning: {pen:.0%} of the hair points are inside the body on average "
              f"(report.json metrics); the hair is placed relative to the avatar's neck pivot: check --pivot, "
              f"--up/--front and --scale, or place a strand file with --groom ... --fit-groom", file=sys.stderr)
    for k, v in rep["outputs"].items():
        print(f"  {k:8s} {v}")
    _write_json(a.json, rep)
    return 0


def cmd_demo(a) -> int:
    from .animate import animate_to_folder, write_report
    from .motion import random_motion
    from .pretrained import available, load_demo_avatar

    out = Path(a.out)
    t0 = time.perf_counter()
    shipped = available()
    model = a.model
    avatar = load_demo_avatar(a.style, strands=a.strands, model=model, body_gaussians=a.body_gaussians,
                              fine=a.use_fine, seed=a.seed)
    hair = avatar.layers["hair"]
    learned = hasattr(hair, "dynamics")
    motion = random_motion(a.frames, fps=30, seed=a.seed)
    t_build = time.perf_counter() - t0
    motion_path = out / "motion.npz"
    groom_path = out / "groom.npz"
    out.mkdir(parents=True, exist_ok=True)
    motion.save(motion_path)
    from .adapters.strands import write_strands
    from .groom import Groom

    canonical = hair.canonical if learned else hair.groom.points
    write_strands(groom_path, Groom.from_points(canonical, name=f"demo_{a.style}"))  # the canonical groom shown
    describe = {
        "what": ("toy avatar + shipped Stage I" + (" + Stage II" if learned and hair.appearance is not None else "")
                 + f" checkpoints ({a.style} groom), head driven by a random spline motion") if learned else
                ("toy avatar + procedural groom rigidly attached to the head (no shipped checkpoint found)"),
        "hair_model": "learned" if learned else "rigid",
        "checkpoints": ({"coarse": str(shipped[a.style].coarse),
                         "fine": str(shipped[a.style].fine) if hair.dynamics.fine is not None else None,
                         "appearance": str(shipped[a.style].appearance) if hair.appearance is not None else None}
                        if learned else None),
        "stage1": ("coarse + fine" if hair.dynamics.fine is not None else "coarse only (--no-fine)")
                  if learned else None,
        "projection": hair.dynamics.projection if learned else None,
        "groom": {"style": a.style, "rendered_strands": hair.num_strands if learned else hair.groom.num_strands,
                  "guide_strands": hair.dynamics.num_strands if learned else None, "file": str(groom_path)},
        "body_gaussians": len(avatar.body), "motion": {"frames": len(motion), "fps": motion.fps, "file": str(motion_path)},
        "build_seconds": round(t_build, 3),
    }
    body_sdf = None if learned else _toy_collider()  # the learned layer measures against its own collision body
    rep = animate_to_folder(avatar, motion, out, video=True, preview=True, usd=_usd_available(), describe=describe,
                            body_sdf=body_sdf)
    rep["total_seconds"] = round(time.perf_counter() - t0, 3)
    write_report(out / "report.json", rep)
    m = rep["metrics"]
    print("\ndgh demo finished:")
    print(f"  hair model   : {describe['what']}")
    print(f"  PLY sequence : {out}/frame_*.ply ({rep['frames']} frames, open in any 3DGS viewer)")
    for k in ("video", "preview", "strands", "usd"):
        if k in rep["outputs"]:
            print(f"  {k:13s}: {rep['outputs'][k]}")
    if m.get("penetration") is not None:
        print(f"  hair in body : {m['penetration']:.2%} of points (mean over frames)")
    print(f"  report       : {out / 'report.json'}  ({rep['total_seconds']:.1f} s)")
    return 0


def _toy_collider():
    from .dynamics import default_body

    return default_body()


def _usd_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("pxr") is not None and importlib.util.find_spec("dgh_avatar.adapters.usd") is not None


# ---------------------------------------------------------------------- bench
def cmd_bench(a) -> int:
    from . import bench

    if a.list:
        names = bench.available()
        w = max(map(len, names))
        print("\n".join(f"{n:<{w}}  {bench.describe(n)}" for n in names))
        print("\nrun: dgh bench --only NAME[,NAME] [--quick] (a full run of every group takes minutes)")
        return 0
    torch_seed(a.seed)
    report = bench.run(a.only.split(",") if a.only else None, quick=a.quick)
    md = bench.to_markdown(report)
    print(md)
    _write_json(a.json, report)
    if a.markdown:
        from .io_utils import atomic_write

        with atomic_write(a.markdown) as tmp:
            tmp.write_text(md)
    return 0


def torch_seed(seed: int) -> None:
    import random

    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


# ---------------------------------------------------------------------- parser
_PLUGINS = ("dgh_avatar.sim.cli", "dgh_avatar.render.cli", "dgh_avatar.train.cli", "dgh_avatar.viewer.cli")


def _register_optional(modname: str, subparsers) -> None:
    """Let ``modname`` add its subcommands to ``subparsers`` (its ``register(subparsers)``), if it
    is installed. Plugin modules import their heavy dependencies inside the handlers, so that
    building the parser stays fast and the core never imports adapters/viewer at module level."""
    import importlib
    import importlib.util

    try:
        found = importlib.util.find_spec(modname) is not None
    except ModuleNotFoundError:  # the parent package is missing
        found = False
    if found:
        importlib.import_module(modname).register(subparsers)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dgh", description="dgh-avatar: dynamic Gaussian hair for 3DGS avatars")
    from . import __version__

    p.add_argument("--version", action="version", version=f"dgh-avatar {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    d = _common(sub.add_parser("demo", help="end-to-end demo: toy avatar + shipped checkpoints + random head motion"))
    d.add_argument("--out", default="demo_out", help="output folder (default demo_out/)")
    d.add_argument("--frames", type=positive_int, default=60)
    d.add_argument("--style", default="straight", help="groom of the shipped checkpoints (straight, ponytail)")
    d.add_argument("--strands", type=positive_int, default=None, help="rendered strands (default: the model's guide strands)")
    d.add_argument("--body-gaussians", type=int, default=20000)
    d.add_argument("--model", default="auto", choices=("auto", "learned", "rigid"),
                   help="hair model: learned (shipped checkpoints), rigid, auto = learned when shipped")
    d.add_argument("--fine", dest="use_fine", action=argparse.BooleanOptionalAction, default=True,
                   help="run the shipped fine stage after the coarse one (default; --no-fine: coarse only, about "
                        "half the time per frame)")
    d.set_defaults(func=cmd_demo)

    g = sub.add_parser("groom", help="procedural grooms; convert and inspect strand files")
    gs = g.add_subparsers(dest="sub", metavar="SUBCOMMAND")
    gm = _common(gs.add_parser("make", help="write a procedural toy groom"))
    gm.add_argument("--style", default="straight", help="straight, short, wavy, curly, ponytail")
    gm.add_argument("--strands", type=positive_int, default=300)
    gm.add_argument("--vertices", type=positive_int, default=24)
    gm.add_argument("--length", type=float, default=None, help="strand length in metres")
    gm.add_argument("--out", required=True, help=".npz .hair .data .bin .ply or .usda")
    gm.set_defaults(func=cmd_groom_make)
    gc = _common(gs.add_parser("convert", help="convert between strand formats (by extension)"))
    gc.add_argument("input")
    gc.add_argument("output")
    gc.add_argument("--scale", type=float, default=1.0, help="multiply positions (0.001: mm -> m)")
    gc.add_argument("--up", default=None, help="the input's up axis (+y -y +z -z), mapped to +y")
    gc.add_argument("--resample", type=int, default=None, help="resample to N vertices per strand")
    gc.set_defaults(func=cmd_groom_convert)
    gi = _common(gs.add_parser("info", help="statistics of a strand file"), json_out=True)
    gi.add_argument("input")
    gi.set_defaults(func=cmd_groom_info)

    m = sub.add_parser("motion", help="head motion: random spline motion, BVH import")
    ms = m.add_subparsers(dest="sub", metavar="SUBCOMMAND")
    mm = _common(ms.add_parser("make", help="random spline head motion -> npz"), json_out=True)
    mm.add_argument("--frames", type=positive_int, default=100)
    mm.add_argument("--fps", type=float, default=30.0)
    mm.add_argument("--amplitude", type=float, default=1.0, help="scale of the key rotation ranges")
    mm.add_argument("--out", required=True)
    mm.set_defaults(func=cmd_motion_make)
    mb = _common(ms.add_parser("from-bvh", help="head/neck rotation of a BVH file -> npz"), json_out=True)
    mb.add_argument("input")
    mb.add_argument("--out", required=True)
    mb.add_argument("--joint", default=None, help="head joint name (default: found automatically)")
    mb.add_argument("--fps", type=float, default=None, help="resample to this frame rate")
    mb.add_argument("--head-only", action="store_true", help="ignore the neck joints' rotation")
    mb.add_argument("--root-motion", action="store_true",
                    help="also translate the head by the neck's world displacement since the first frame "
                         "(default: rotation only, the avatar stays in place)")
    mb.add_argument("--unit-scale", type=float, default=0.01,
                    help="metres per BVH unit for --root-motion (default 0.01: centimetres, as Mixamo)")
    mb.set_defaults(func=cmd_motion_from_bvh)

    av = sub.add_parser("avatar", help="3DGS avatar PLY tools")
    avs = av.add_subparsers(dest="sub", metavar="SUBCOMMAND")
    ai = _common(avs.add_parser("info", help="count, SH degree, bounds, properties, non-finite rows"), json_out=True)
    ai.add_argument("input")
    ai.set_defaults(func=cmd_avatar_info)
    _register_optional("dgh_avatar.adapters.avatar_cli", avs)  # dgh avatar voxelize (the adapters own it)

    an = _common(sub.add_parser("animate", help="hair model + groom + avatar + motion -> merged 3DGS PLY per frame, MP4, report"),
                 json_out=True)
    an.add_argument("--model", default="auto", choices=("auto", "learned", "rigid"),
                    help="hair model: learned (shipped checkpoints of --style, or --coarse/--fine), rigid, auto")
    an.add_argument("--style", default="straight", help="toy groom / shipped checkpoints (straight, ponytail)")
    an.add_argument("--coarse", default=None, metavar="CKPT", help="your Stage I coarse checkpoint (dgh train coarse)")
    an.add_argument("--fine", default=None, metavar="CKPT", help="your Stage I fine checkpoint")
    an.add_argument("--use-fine", dest="use_fine", action=argparse.BooleanOptionalAction, default=True,
                    help="with the shipped checkpoints: run the fine stage too (default; --no-use-fine: coarse only)")
    an.add_argument("--appearance", default=None, metavar="CKPT", help="your Stage II checkpoint")
    an.add_argument("--projection", default="output", choices=("none", "output", "state"),
                    help="after the network: push hair out of the body and restore segment lengths "
                         "(output: the returned strands, default; state: also fed back; none: raw network)")
    an.add_argument("--groom", default=None, help="strand file (default: the checkpoint's training groom)")
    an.add_argument("--groom-scale", type=float, default=1.0, help="unit scale of the strand file (0.001 for mm)")
    an.add_argument("--fit-groom", action="store_true",
                    help="place the --groom strands on the avatar's head (roots onto the scalp: "
                         "adapters.avatar.fit_groom_to_head) before animating")
    an.add_argument("--strands", type=positive_int, default=None, help="rendered strands (default: the model's guides)")
    an.add_argument("--vertices", type=positive_int, default=24)
    an.add_argument("--avatar", default=None, help="body 3DGS PLY: Inria, gsplat, SuperSplat compressed (default: the toy avatar)")
    an.add_argument("--up", default=None, help="the avatar file's up axis, e.g. --up=-y for a y-down capture (default: estimated)")
    an.add_argument("--front", default=None, help="the avatar file's facing axis, e.g. +z (default: estimated)")
    an.add_argument("--scale", type=float, default=None, help="file units to metres (default: estimated)")
    an.add_argument("--pivot", default=None, help="head pivot x,y,z in the file's frame (default: estimated)")
    an.add_argument("--drop-nonfinite", action="store_true",
                    help="drop --avatar Gaussians with NaN/Inf values (with a warning) instead of refusing the file")
    an.add_argument("--body-gaussians", type=int, default=20000)
    an.add_argument("--motion", default=None, help="motion npz (dgh motion make) or BVH (default: random)")
    an.add_argument("--frames", type=positive_int, default=None,
                    help="frames of the random motion (default 60), or the first N frames of --motion (default: all)")
    an.add_argument("--fps", type=float, default=30.0)
    an.add_argument("--sh-degree", type=int, default=None, choices=(0, 1, 2, 3),
                    help="SH degree of the PLY frames (default: the scene's, 3 with the appearance model; "
                         "0 makes files about 3.5x smaller and drops view-dependent colour)")
    an.add_argument("--usd", action="store_true", help="also write the strands as USD BasisCurves (hair.usda)")
    an.add_argument("--no-video", action="store_true")
    an.add_argument("--no-preview", action="store_true")
    an.add_argument("--out", required=True)
    an.set_defaults(func=cmd_animate)

    b = _common(sub.add_parser("bench", help="the performance table (JSON + Markdown)",
                               description="Speed benchmarks from benchmarks/bench_*.py (see --list). Each row is "
                                           "measured beside a baseline in the same run (the ratio column), so "
                                           "tables from different machines compare by ratio."), json_out=True)
    b.add_argument("--only", default=None, help="comma-separated benchmark groups (see --list)")
    b.add_argument("--quick", action="store_true", help="smaller sizes, for a fast check")
    b.add_argument("--markdown", default=None, metavar="FILE", help="also write the Markdown table")
    b.add_argument("--list", action="store_true", help="list the benchmark groups")
    b.set_defaults(func=cmd_bench)

    # Commands owned by other modules register themselves (lazily imported handlers inside).
    for modname in _PLUGINS:
        _register_optional(modname, sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        # a group without its subcommand: show that group's help
        parser.parse_args((argv or sys.argv[1:])[:1] + ["--help"]) if (argv or sys.argv[1:]) else parser.print_help()
        return 2
    import warnings

    def show(message, category, filename, lineno, file=None, line=None):  # one line, no source excerpt
        print(f"dgh {args.command}: warning: {message}", file=sys.stderr)

    with warnings.catch_warnings():  # restores the caller's warning display (main() runs inside tests too)
        warnings.showwarning = show
        try:
            return int(args.func(args) or 0)
        except (ValueError, OSError) as e:  # our readers raise ValueError subclasses naming the file
            print(f"dgh {args.command}: error: {e}", file=sys.stderr)
            return 1
        except KeyboardInterrupt as e:  # Ctrl-C / SIGTERM
            from .train.loop import interrupt_exit

            return interrupt_exit(args, e)


if __name__ == "__main__":
    sys.exit(main())
