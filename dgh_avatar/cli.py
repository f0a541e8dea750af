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
def _write_json(path: str | None, data: dict) -> None:
    if not path:
        return
    from .io_utils import atomic_write

    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, default=_json_default))


def _json_default(o):
    import numpy as np

    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def _common(p: argparse.ArgumentParser, json_out: bool = False) -> argparse.ArgumentParser:
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    if json_out:
        p.add_argument("--json", metavar="FILE", help="also write the reported numbers as JSON")
    return p


def _load_motion(spec: str | None, frames: int, fps: float, seed: int, amplitude: float = 1.0):
    from .motion import HeadMotion, random_motion

    if spec is None or spec == "random":
        return random_motion(frames, fps=fps, seed=seed, amplitude=amplitude)
    p = Path(spec)
    if p.suffix.lower() == ".bvh":
        from .adapters.bvh import read_bvh_head_motion

        return read_bvh_head_motion(p, fps=fps)
    return HeadMotion.load(p)


def _load_groom(spec: str | None, style: str, strands: int, vertices: int, seed: int, scale: float = 1.0):
    if spec:
        from .adapters.strands import read_strands

        g = read_strands(spec, scale=scale)
        return g.resample(vertices)
    from .toy import make_groom

    return make_groom(style, num_strands=strands, num_vertices=vertices, seed=seed)


# ---------------------------------------------------------------------- groom
def cmd_groom_make(a) -> int:
    from .adapters.strands import write_strands
    from .toy import make_groom

    g = make_groom(a.style, num_strands=a.strands, num_vertices=a.vertices, length=a.length, seed=a.seed)
    write_strands(a.out, g)
    print(f"wrote {a.out}: {g.num_strands} strands x {a.vertices} vertices ({a.style})")
    return 0


def cmd_groom_convert(a) -> int:
    from .adapters.strands import read_strands, write_strands

    g = read_strands(a.input, scale=a.scale, up=a.up)
    if a.resample:
        g = g.resample(a.resample)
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
    import numpy as np

    speed = np.degrees(m.angular_speed()) if len(m) > 1 else np.zeros(1)
    info = {"frames": len(m), "fps": m.fps, "max_angle_deg": float(np.degrees(np.linalg.norm(m.rotvecs, axis=1)).max()),
            "max_speed_deg_s": float(speed.max()), "mean_speed_deg_s": float(speed.mean())}
    print(f"wrote {a.out}: " + ", ".join(f"{k} {v:.4g}" for k, v in info.items()))
    _write_json(a.json, info)
    return 0


def cmd_motion_from_bvh(a) -> int:
    from .adapters.bvh import read_bvh_head_motion

    m = read_bvh_head_motion(a.input, joint=a.joint, fps=a.fps, include_neck=not a.head_only)
    m.save(a.out)
    print(f"wrote {a.out}: {len(m)} frames at {m.fps:g} fps from {a.input}")
    return 0


# ---------------------------------------------------------------------- avatar
def cmd_avatar_info(a) -> int:
    from .adapters.ply import ply_info

    info = ply_info(a.input)
    print(json.dumps(info, indent=2, default=_json_default))
    _write_json(a.json, info)
    return 0


# ---------------------------------------------------------------------- animate / demo
def _rigid_animation(out: Path, groom, body_gaussians, motion, preview: bool, progress: bool) -> dict:
    from .camera import Camera
    from .layer import LayeredAvatar, RigidHairLayer
    from .render.preview import save_png

    avatar = LayeredAvatar(body_gaussians, {"hair": RigidHairLayer(groom)})
    rec = avatar.export_sequence(motion, out, progress=progress)
    result = {"frames": len(rec.files), "directory": str(out), "manifest": str(rec.manifest),
              "export_seconds": rec.seconds, "hair_model": "rigid (canonical groom attached to the head)"}
    if preview:
        from .adapters.ply import read_ply

        mid = rec.files[len(rec.files) // 2]
        cloud = read_ply(mid)
        lo, hi = cloud.bounds()
        target = [0.0, 1.45, 0.0]
        cams = [Camera.orbit(target, 1.4, az, 10, width=320, height=320, fov_y_deg=40) for az in (0, 60, 180)]
        import numpy as np

        from .render.rasterize import render_cloud, to_uint8

        # The real 3DGS rasterizer (CPU): what any 3DGS viewer would show of this frame.
        img = np.concatenate([to_uint8(render_cloud(cloud, c, background=(1.0, 1.0, 1.0), return_depth=False).rgb)
                              for c in cams], axis=1)
        png = out / "preview.png"
        save_png(png, img)
        result["preview"] = str(png)
    return result


def cmd_animate(a) -> int:
    import numpy as np

    from .adapters.ply import read_ply
    from .toy import toy_body_gaussians

    groom = _load_groom(a.groom, a.style, a.strands, a.vertices, a.seed, a.groom_scale)
    motion = _load_motion(a.motion, a.frames, a.fps, a.seed)
    body = read_ply(a.avatar) if a.avatar else toy_body_gaussians(count=a.body_gaussians, seed=a.seed)
    if a.model != "rigid":
        print(f"dgh animate: model {a.model!r} is not available yet; use --model rigid", file=sys.stderr)
        return 2
    res = _rigid_animation(Path(a.out), groom, body, motion, preview=not a.no_preview, progress=True)
    print(f"wrote {res['frames']} PLY frames to {res['directory']} ({res['hair_model']})")
    if "preview" in res:
        print(f"preview: {res['preview']}")
    _write_json(a.json, res)
    return 0


def cmd_demo(a) -> int:
    import numpy as np

    from .motion import random_motion
    from .toy import make_groom, toy_body_gaussians

    out = Path(a.out)
    t0 = time.perf_counter()
    groom = make_groom(a.style, num_strands=a.strands, num_vertices=24, seed=a.seed)
    body = toy_body_gaussians(count=a.body_gaussians, seed=a.seed)
    motion = random_motion(a.frames, fps=30, seed=a.seed)
    t_build = time.perf_counter() - t0
    res = _rigid_animation(out / "frames", groom, body, motion, preview=True, progress=True)
    groom_path = out / "groom.npz"
    motion_path = out / "motion.npz"
    from .adapters.strands import write_strands

    write_strands(groom_path, groom)
    motion.save(motion_path)
    report = {
        "what": "toy avatar + procedural groom, head driven by a random spline motion, hair rigidly attached",
        "groom": {"style": a.style, "strands": groom.num_strands, "vertices": 24, "file": str(groom_path)},
        "body_gaussians": len(body), "motion": {"frames": len(motion), "fps": motion.fps, "file": str(motion_path)},
        "build_seconds": t_build, **res, "total_seconds": time.perf_counter() - t0,
    }
    _write_json(str(out / "report.json"), report)
    print("\ndgh demo finished:")
    print(f"  PLY sequence : {res['directory']}/frame_*.ply ({res['frames']} frames, open in any 3DGS viewer)")
    print(f"  manifest     : {res['manifest']}")
    print(f"  preview image: {res['preview']}")
    print(f"  groom, motion: {groom_path}, {motion_path}")
    print(f"  report       : {out / 'report.json'}  ({report['total_seconds']:.1f} s)")
    return 0


# ---------------------------------------------------------------------- bench
def cmd_bench(a) -> int:
    from . import bench

    if a.list:
        print("\n".join(bench.available()))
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

    d = _common(sub.add_parser("demo", help="end-to-end demo on the built-in toy avatar"))
    d.add_argument("--out", default="demo_out", help="output folder (default demo_out/)")
    d.add_argument("--frames", type=int, default=60)
    d.add_argument("--style", default="straight")
    d.add_argument("--strands", type=int, default=2000)
    d.add_argument("--body-gaussians", type=int, default=20000)
    d.set_defaults(func=cmd_demo)

    g = sub.add_parser("groom", help="procedural grooms; convert and inspect strand files")
    gs = g.add_subparsers(dest="sub", metavar="SUBCOMMAND")
    gm = _common(gs.add_parser("make", help="write a procedural toy groom"))
    gm.add_argument("--style", default="straight", help="straight, short, wavy, curly, ponytail")
    gm.add_argument("--strands", type=int, default=300)
    gm.add_argument("--vertices", type=int, default=24)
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
    mm.add_argument("--frames", type=int, default=100)
    mm.add_argument("--fps", type=float, default=30.0)
    mm.add_argument("--amplitude", type=float, default=1.0, help="scale of the key rotation ranges")
    mm.add_argument("--out", required=True)
    mm.set_defaults(func=cmd_motion_make)
    mb = _common(ms.add_parser("from-bvh", help="head/neck rotation of a BVH file -> npz"))
    mb.add_argument("input")
    mb.add_argument("--out", required=True)
    mb.add_argument("--joint", default=None, help="head joint name (default: found automatically)")
    mb.add_argument("--fps", type=float, default=None, help="resample to this frame rate")
    mb.add_argument("--head-only", action="store_true", help="ignore the neck joints' rotation")
    mb.set_defaults(func=cmd_motion_from_bvh)

    av = sub.add_parser("avatar", help="3DGS avatar PLY tools")
    avs = av.add_subparsers(dest="sub", metavar="SUBCOMMAND")
    ai = _common(avs.add_parser("info", help="count, SH degree, bounds, properties, non-finite rows"), json_out=True)
    ai.add_argument("input")
    ai.set_defaults(func=cmd_avatar_info)
    _register_optional("dgh_avatar.adapters.avatar_cli", avs)  # dgh avatar voxelize (the adapters own it)

    an = _common(sub.add_parser("animate", help="groom + avatar + motion -> merged 3DGS PLY per frame"), json_out=True)
    an.add_argument("--groom", default=None, help="strand file (default: a toy groom, see --style)")
    an.add_argument("--groom-scale", type=float, default=1.0, help="unit scale of the strand file (0.001 for mm)")
    an.add_argument("--style", default="straight")
    an.add_argument("--strands", type=int, default=1000)
    an.add_argument("--vertices", type=int, default=24)
    an.add_argument("--avatar", default=None, help="body 3DGS PLY (default: the toy avatar)")
    an.add_argument("--body-gaussians", type=int, default=20000)
    an.add_argument("--motion", default=None, help="motion npz or BVH (default: random)")
    an.add_argument("--frames", type=int, default=60)
    an.add_argument("--fps", type=float, default=30.0)
    an.add_argument("--model", default="rigid", help="hair model (rigid: hair attached to the head)")
    an.add_argument("--no-preview", action="store_true")
    an.add_argument("--out", required=True)
    an.set_defaults(func=cmd_animate)

    b = _common(sub.add_parser("bench", help="the performance table (JSON + Markdown)"), json_out=True)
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
    try:
        return int(args.func(args) or 0)
    except (ValueError, OSError) as e:  # our readers raise ValueError subclasses naming the file
        print(f"dgh {args.command}: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
