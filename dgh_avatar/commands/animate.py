"""``dgh animate``: hair model + groom + avatar + motion -> merged 3DGS PLY per frame, MP4, report."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ._args import add_common, positive_int


def register(sub) -> None:
    an = add_common(sub.add_parser("animate", help="hair model + groom + avatar + motion -> merged 3DGS PLY per frame, MP4, report"),
                    json_out=True)
    an.add_argument("--model", default="auto", choices=("auto", "learned", "coarse", "xpbd", "rigid"),
                    help="hair model: learned (shipped checkpoints of --style, --coarse/--fine, or --hair DIR), coarse "
                         "(--hair DIR's coarse stage only), xpbd (the physics layer: the XPBD simulator on the "
                         "avatar's voxelized body, no training; any --groom on any --avatar), rigid, auto = learned when "
                         "available (default auto)")
    an.add_argument("--hair", default=None, metavar="DIR",
                    help="a hair-layer folder written by dgh fit: its models, groom and avatar (default: none; not "
                         "with --avatar/--groom)")
    an.add_argument("--guides", type=positive_int, default=1000,
                    help="--model xpbd: simulated guide strands (evenly spaced strands of the groom; the others "
                         "follow them; default 1000)")
    an.add_argument("--style", default="straight", help="toy groom / shipped checkpoints: straight or ponytail (default straight)")
    an.add_argument("--coarse", default=None, metavar="CKPT", help="your Stage I coarse checkpoint (dgh train coarse)")
    an.add_argument("--fine", default=None, metavar="CKPT", help="your Stage I fine checkpoint (default: coarse only with --coarse)")
    an.add_argument("--use-fine", dest="use_fine", action=argparse.BooleanOptionalAction, default=True,
                    help="with the shipped checkpoints: run the fine stage too (default; --no-use-fine: coarse only)")
    an.add_argument("--appearance", default=None, metavar="CKPT", help="your Stage II checkpoint (default: geometric Gaussians with --coarse)")
    an.add_argument("--projection", default="output", choices=("none", "output", "state"),
                    help="after the network: push hair out of the body and restore segment lengths "
                         "(output: the returned strands, default; state: also fed back; none: raw network)")
    an.add_argument("--groom", default=None, help="strand file (default: the checkpoint's training groom)")
    an.add_argument("--groom-scale", type=float, default=1.0, help="unit scale of the strand file (0.001 for mm; default 1: metres)")
    an.add_argument("--groom-up", default=None,
                    help="the --groom file's up axis: +x -x +y -y +z -z, turned to +y (default +y: unchanged)")
    an.add_argument("--groom-front", default=None,
                    help="the direction the --groom file's head faces: +x -x +y -y +z -z, turned to +z "
                         "(default: +z, or what --groom-up's turn makes of it)")
    an.add_argument("--fit-groom", action="store_true",
                    help="place the --groom strands on the avatar's head (roots onto the scalp: "
                         "adapters.avatar.fit_groom_to_head) before animating")
    an.add_argument("--strands", type=positive_int, default=None, help="rendered strands (default: the model's guides)")
    an.add_argument("--vertices", type=positive_int, default=24, help="vertices per strand the --groom file is resampled to (default 24)")
    an.add_argument("--avatar", default=None, help="body 3DGS PLY: Inria, gsplat, SuperSplat compressed (default: the toy avatar)")
    an.add_argument("--up", default=None, help="the avatar file's up axis: +x -x +y -y +z -z, e.g. --up=-y for a y-down capture (default: estimated)")
    an.add_argument("--front", default=None, help="the avatar file's facing axis: +x -x +y -y +z -z (default: estimated)")
    an.add_argument("--scale", type=float, default=None, help="file units to metres (default: estimated)")
    an.add_argument("--pivot", default=None, help="head pivot x,y,z in the file's frame (default: estimated)")
    an.add_argument("--drop-nonfinite", action="store_true",
                    help="drop --avatar Gaussians with NaN/Inf values (with a warning) instead of refusing the file")
    an.add_argument("--body-gaussians", type=int, default=20000, help="Gaussians of the toy body, without --avatar (default 20000)")
    an.add_argument("--motion", default=None, help="motion npz (dgh motion make) or BVH (default: random)")
    an.add_argument("--frames", type=positive_int, default=None,
                    help="frames of the random motion (default 60), or the first N frames of --motion (default: all)")
    an.add_argument("--fps", type=float, default=30.0,
                    help="frames per second of the random motion; a BVH --motion is resampled to it (default 30)")
    an.add_argument("--sh-degree", type=int, default=None, choices=(0, 1, 2, 3),
                    help="SH degree of the PLY frames (default: the scene's, 3 with the appearance model; "
                         "0 makes files about 3.5x smaller and drops view-dependent colour)")
    an.add_argument("--usd", action="store_true", help="also write the strands as USD BasisCurves (hair.usda)")
    an.add_argument("--abc", action="store_true",
                    help="also write the strands as an Unreal groom Alembic file (hair.abc: centimetres, y up, one "
                         "sample per frame; needs alembic3d; default: off)")
    an.add_argument("--compress", action="store_true",
                    help="write the compact layered sequence instead of frame_*.ply: the body once and the hair per "
                         "frame as SuperSplat compressed PLY (*.compressed.ply; 5.9x smaller on the demo; dgh view and "
                         "dgh render read it; default: off)")
    an.add_argument("--no-video", action="store_true", help="do not write video.mp4 (default: write it)")
    an.add_argument("--no-preview", action="store_true", help="do not write preview.png (default: write it)")
    an.add_argument("--out", required=True, metavar="DIR", help="output folder: frame_*.ply, manifest.json, report.json, video ...")
    an.add_argument("--force", action="store_true",
                    help="replace files of the output's names (frame_*.ply, manifest.json, ...) in --out that no dgh "
                         "run wrote (default: refuse them; a previous dgh run there is always replaced whole)")
    an.set_defaults(func=run_animate, announce=True)  # announce: cli.main prints a stage line before torch loads


def load_motion(spec: str | None, frames: int | None, fps: float, seed: int, amplitude: float = 1.0):
    """``--motion`` -> HeadMotion: a random one of ``frames`` (default 60) frames, or a motion file
    (npz or BVH), of which ``frames``, when given, keeps the first frames."""
    from ..motion import MotionError, random_motion
    from ._inputs import read_motion_file

    if spec is None or spec == "random":
        return random_motion(60 if frames is None else frames, fps=fps, seed=seed, amplitude=amplitude)
    p = Path(spec)
    motion = read_motion_file(p, fps=fps)
    if frames is not None:
        if not 1 <= frames <= len(motion):
            raise MotionError(f"{p}: --frames {frames}, but the motion has {len(motion)} frames"
                              + (f" at {motion.fps:g} fps" if p.suffix.lower() == ".bvh" else ""))
        motion = motion.slice(0, frames)
    return motion


def _user_groom(a, avatar_cloud=None):
    """``--groom``: read (``--groom-scale``), placed on the avatar's head (``--fit-groom``),
    resampled to ``--vertices`` per strand."""
    import numpy as np

    from ..adapters.strands import read_strands

    turn = None
    if a.groom_front is not None:  # both axes: the rotation that takes them to +y and +z
        from ..adapters.avatar_frames import frame_rotation

        turn = frame_rotation(a.groom_up or "+y", a.groom_front)
    g = read_strands(a.groom, scale=a.groom_scale, up=None if turn is not None else a.groom_up, transform=turn)
    if a.fit_groom:
        from ..adapters.avatar import fit_groom_to_head
        from ..motion import DEFAULT_PIVOT

        fit = fit_groom_to_head(g, avatar_cloud, pivot=DEFAULT_PIVOT)  # both in the project frame
        moved = float(np.linalg.norm(fit.groom.roots - g.roots, axis=1).mean())
        print(f"fitted {a.groom} to the head: roots moved {moved:.3f} m on average, mean root |SDF| "
              f"{fit.root_sdf_before * 1e3:.1f} -> {fit.root_sdf_after * 1e3:.1f} mm")
        g = fit.groom
    return g.resample(a.vertices)


def _xpbd_layer(a, collider, avatar_cloud):
    """``--model xpbd``: the physics layer on ``--groom`` (or the toy ``--style`` groom, fitted to the
    head of an ``--avatar``) colliding with the avatar's voxelized body (the toy body's collider without one)."""
    from ..physics_layer import PhysicsHairLayer
    from ..toy import make_groom
    from ._inputs import toy_collider

    if a.groom:
        groom, what = _user_groom(a, avatar_cloud), f"groom {a.groom}"
    else:
        groom, what = make_groom(a.style, num_strands=a.strands or 1000, num_vertices=a.vertices, seed=a.seed), f"toy {a.style} groom"
        if a.avatar:  # the toy groom's roots are the toy head's: put them on this avatar's scalp
            from ..adapters.avatar import fit_groom_to_head
            from ..motion import DEFAULT_PIVOT

            groom = fit_groom_to_head(groom, avatar_cloud, pivot=DEFAULT_PIVOT).groom
    layer = PhysicsHairLayer.from_groom(groom, collider if collider is not None else toy_collider(), max_guides=a.guides)
    return layer, f"xpbd ({len(layer.guides)} simulated guides, {layer.num_strands} rendered strands, {what})"


def _hair_layer_from_args(a, body=None, avatar_cloud=None):
    """The hair layer from the command line (``body``: the collider; ``avatar_cloud``: the body
    Gaussians, which ``--fit-groom`` fits the groom to)."""
    from ..layer import HairLayer, RigidHairLayer
    from ..pretrained import load_hair_layer

    if a.fit_groom and not a.groom:
        raise ValueError("--fit-groom places a --groom strand file on the head; give --groom")
    if getattr(a, "hair", None):
        layer = load_hair_layer(a.hair, model=a.model, projection=a.projection)
        return layer, f"{a.model if a.model != 'auto' else 'learned'} (dgh fit folder {a.hair})"
    if a.model == "xpbd":
        return _xpbd_layer(a, body, avatar_cloud)
    if a.model == "coarse":
        raise ValueError("--model coarse needs --hair DIR (a dgh fit folder); with shipped checkpoints use --no-use-fine")
    if getattr(a, "coarse", None):
        groom = _user_groom(a, avatar_cloud).points if a.groom else None
        return HairLayer.from_checkpoints(a.coarse, a.fine, a.appearance, groom=groom, body=body,
                                          projection=a.projection), "learned (given checkpoints)"
    if a.groom and a.model == "rigid":
        return RigidHairLayer(_user_groom(a, avatar_cloud)), "rigid"
    if a.groom:
        from ..pretrained import checkpoint_paths

        paths = checkpoint_paths(a.style)
        groom = _user_groom(a, avatar_cloud).points
        return HairLayer.from_checkpoints(paths.coarse, paths.fine if a.use_fine else None, paths.appearance, groom=groom, body=body,
                                          projection=a.projection), f"learned (shipped {a.style} checkpoints, your groom)"
    layer = load_hair_layer(a.style, model=a.model, render_strands=a.strands, body=body, projection=a.projection,
                            fine=a.use_fine, seed=a.seed)
    kind = "learned" if isinstance(layer, HairLayer) else "rigid"
    return layer, f"{kind} (shipped {a.style} checkpoints)" if kind == "learned" else "rigid (canonical groom attached to the head)"


def _parse_vec(s: str | None):
    if s is None:
        return None
    parts = [float(v) for v in s.split(",")]
    if len(parts) != 3:
        raise ValueError(f"expected x,y,z, got {s!r}")
    return parts


def _avatar_body(a):
    """Body Gaussians (+ collision proxy): the toy avatar or a 3DGS PLY."""
    from ..toy import toy_body_gaussians

    if getattr(a, "hair", None):
        if a.avatar or a.groom:
            raise ValueError("--hair DIR brings its own avatar and groom (those it was fitted to); drop --avatar/--groom")
        from ..pretrained import load_hair_model

        m = load_hair_model(a.hair)
        return m.body_cloud(), m.collider, {"avatar": m.manifest.get("sources", {}).get("avatar"), "hair_folder": str(a.hair)}
    if not a.avatar:
        return toy_body_gaussians(count=a.body_gaussians, seed=a.seed), None, {"avatar": "toy"}
    from ._inputs import prepare_avatar_cli

    # into the project frame with the head pivot moved onto the toy avatar's (the shipped models'
    # head-centric grid); the collider is voxelized from the Gaussians themselves
    prep = prepare_avatar_cli(a.avatar, up=a.up, front=a.front, scale=a.scale, pivot=_parse_vec(a.pivot),
                              drop_nonfinite=a.drop_nonfinite)
    return prep.cloud, prep.collider, {"avatar": str(a.avatar), "prepare": prep.report}


def run_animate(a) -> int:
    from ..progress import Stage
    from ..run_folder import check_run_folder

    check_run_folder(a.out, force=a.force)  # refuse at once, not after the set-up
    with Stage("dgh animate", "loading dgh_avatar"):
        from ..animate import animate_to_folder, write_report
        from ..io_utils import write_json
        from ..layer import LayeredAvatar
        from ._inputs import toy_collider

    if a.abc:  # say it before the frames are computed, not after
        from ..adapters.alembic import AlembicUnavailable, require_alembic

        try:
            require_alembic()
        except AlembicUnavailable as e:
            print(f"dgh animate: error: --abc: {e}", file=sys.stderr)
            return 1
    with Stage("dgh animate", "reading the motion, preparing the avatar and the hair model"):
        motion = load_motion(a.motion, a.frames, a.fps, a.seed)
        body, collider, info = _avatar_body(a)
        hair, kind = _hair_layer_from_args(a, body=collider, avatar_cloud=body)
    avatar = LayeredAvatar(body, {"hair": hair})
    learned = hasattr(hair, "dynamics")
    body_sdf = collider if collider is not None else (getattr(hair, "collider", None) or (None if learned else toy_collider()))
    rep = animate_to_folder(avatar, motion, a.out, video=not a.no_video, preview=not a.no_preview, usd=a.usd,
                            body_sdf=body_sdf, sh_degree=a.sh_degree, compress=a.compress, abc=a.abc,
                            force=a.force, finish=False, command="dgh animate",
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
    write_json(a.json, rep)
    return 0
