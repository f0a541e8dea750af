"""``dgh animate``: hair model + groom + avatar + motion -> merged 3DGS PLY per frame, MP4, report."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ._args import add_common, positive_int


def register(sub) -> None:
    an = add_common(sub.add_parser("animate", help="hair model + groom + avatar + motion -> merged 3DGS PLY per frame, MP4, report"),
                    json_out=True)
    an.add_argument("--model", default="auto", choices=("auto", "learned", "coarse", "fast", "xpbd", "rigid"),
                    help="hair model: learned (shipped checkpoints of --style, --coarse/--fine, or --hair DIR's best), coarse "
                         "(--hair DIR's coarse stage only), fast (--hair DIR's model fitted to its simulated motions), xpbd (the physics layer: the XPBD simulator on the "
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
    an.add_argument("--fit-groom", dest="fit_groom", action=argparse.BooleanOptionalAction, default=None,
                    help="place the groom (--groom, or the shipped/toy one) on the avatar's head before animating: "
                         "roots onto the scalp, strands pushed out of the body (adapters.avatar.place_groom_on_avatar); "
                         "prints the share of hair points inside the body before and after (default: on with "
                         "--avatar, off without; --no-fit-groom keeps the groom where it is)")
    an.add_argument("--baked-hair", default="keep", choices=("keep", "recolour", "remove"),
                    help="with --avatar and the groom fitted: the avatar's own hair Gaussians under the new groom "
                         "(those farther out than the groom's own scalp, placed by its root sphere) are kept, "
                         "recoloured to the groom's mean colour, or removed (default keep: the groom sits on the "
                         "captured surface; remove takes skin of a head bigger than the groom's scalp for hair)")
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


class _GroomPlacer:
    """Puts every groom the command animates on the avatar's head (``--fit-groom``, the default
    with ``--avatar``): :func:`~dgh_avatar.adapters.avatar.place_groom_on_avatar` on the prepared
    avatar (roots 1 mm out of the scalp, strands pushed outside the body, baked hair per
    ``--baked-hair``), or without ``--avatar`` :func:`fit_groom_to_head` on the toy avatar. A
    baked-hair removal changes the body, so ``cloud``/``collider`` are read after :meth:`place`."""

    def __init__(self, a, cloud, collider, prepared):
        self.a, self.cloud, self.collider, self.prepared = a, cloud, collider, prepared
        self.enabled = bool(a.avatar) if a.fit_groom is None else a.fit_groom
        self.report: dict | None = None

    def place(self, groom, what: str):
        if not self.enabled:
            return groom
        from ..adapters.avatar import fit_groom_to_head, inside_share, place_groom_on_avatar
        from ..motion import DEFAULT_PIVOT

        if self.prepared is None:  # the toy avatar (no --avatar): its Gaussians, voxelized
            fit = fit_groom_to_head(groom, self.cloud, pivot=DEFAULT_PIVOT)
            placed, rep = fit.groom, {"inside_before": fit.inside_before, "inside": fit.inside_after,
                                      "root_sdf_before_m": fit.root_sdf_before, "root_sdf_after_m": fit.root_sdf_after}
            before = None
        else:
            pa = self.prepared
            before = inside_share(list(groom.strands), pa.sdf_volume, pa.grid)  # as given, on this body
            res = place_groom_on_avatar(groom, pa, self.a.baked_hair)
            placed, rep = res.groom, dict(res.report)
            self.prepared, self.cloud, self.collider = res.prepared, res.prepared.cloud, res.prepared.collider
            rep["inside_as_given"] = before
        import numpy as np

        rep["roots_moved_mean_m"] = float(np.linalg.norm(placed.roots - groom.roots, axis=1).mean())
        rep["groom"] = what
        self.report = rep
        was = f"{before:.2%} of the hair points inside the body before, " if before is not None else ""
        baked = (f"; baked hair: {rep['baked_hair_gaussians']} Gaussians {rep['baked_hair']}"
                 + ("d" if rep["baked_hair"] == "remove" else "") if "baked_hair" in rep else "")
        print(f"fitted {what} to the head: {was}{rep['inside']:.2%} after; roots moved {rep['roots_moved_mean_m']:.3f} m "
              f"on average, mean root |SDF| {rep['root_sdf_before_m'] * 1e3:.1f} -> {rep['root_sdf_after_m'] * 1e3:.1f} mm"
              f"{baked} (--no-fit-groom: as given)", flush=True)
        return placed


def _user_groom(a, placer: _GroomPlacer):
    """``--groom``: read (``--groom-scale``, ``--groom-up/--groom-front``), placed on the avatar's
    head (``placer``), resampled to ``--vertices`` per strand."""
    from ..adapters.strands import read_strands

    turn = None
    if a.groom_front is not None:  # both axes: the rotation that takes them to +y and +z
        from ..adapters.avatar_frames import frame_rotation

        turn = frame_rotation(a.groom_up or "+y", a.groom_front)
    g = read_strands(a.groom, scale=a.groom_scale, up=None if turn is not None else a.groom_up, transform=turn)
    return placer.place(g, a.groom).resample(a.vertices)


def _checkpoint_groom(coarse, name: str):
    """The training groom stored in a coarse checkpoint (canonical guides [S, V, 3])."""
    import numpy as np

    from ..groom import Groom
    from ..models.checkpoint import load_checkpoint

    return Groom.from_points(np.asarray(load_checkpoint(coarse, "coarse")["meta"]["canonical"], np.float32), name=name)


def _xpbd_layer(a, placer: _GroomPlacer):
    """``--model xpbd``: the physics layer on ``--groom`` (or the toy ``--style`` groom), placed on
    the head, colliding with the avatar's voxelized body (the toy body's collider without one)."""
    from ..physics_layer import PhysicsHairLayer
    from ..toy import make_groom
    from ._inputs import toy_collider

    if a.groom:
        groom, what = _user_groom(a, placer), f"groom {a.groom}"
    else:
        groom, what = make_groom(a.style, num_strands=a.strands or 1000, num_vertices=a.vertices, seed=a.seed), f"toy {a.style} groom"
        groom = placer.place(groom, f"the {what}")
    col = placer.collider
    layer = PhysicsHairLayer.from_groom(groom, col if col is not None else toy_collider(), max_guides=a.guides)
    return layer, f"xpbd ({len(layer.guides)} simulated guides, {layer.num_strands} rendered strands, {what})"


def _hair_layer_from_args(a, placer: _GroomPlacer):
    """The hair layer from the command line; every groom goes through ``placer`` (fitted to the
    avatar's head unless ``--no-fit-groom``), and the layers collide with ``placer.collider``."""
    from ..layer import HairLayer, RigidHairLayer
    from ..pretrained import checkpoint_paths, load_hair_layer

    if getattr(a, "hair", None):
        if a.fit_groom:
            raise ValueError("--hair DIR holds a groom already fitted to its avatar; drop --fit-groom")
        layer = load_hair_layer(a.hair, model=a.model, projection=a.projection)
        return layer, f"{a.model if a.model != 'auto' else 'learned'} (dgh fit folder {a.hair})"
    if a.fit_groom and not a.groom and not a.avatar:
        raise ValueError("--fit-groom without --avatar places a --groom strand file on the toy head; give --groom "
                         "(with --avatar every groom is fitted by default)")
    if a.model == "xpbd":
        return _xpbd_layer(a, placer)
    if a.model in ("coarse", "fast"):
        raise ValueError(f"--model {a.model} needs --hair DIR (a dgh fit folder); with shipped checkpoints use --no-use-fine")
    if getattr(a, "coarse", None):
        groom = _user_groom(a, placer) if a.groom else placer.place(_checkpoint_groom(a.coarse, "given"), "the checkpoint's groom")
        return HairLayer.from_checkpoints(a.coarse, a.fine, a.appearance, groom=groom.points if (a.groom or placer.enabled) else None,
                                          collider=placer.collider, projection=a.projection), "learned (given checkpoints)"
    if a.groom and a.model == "rigid":
        return RigidHairLayer(_user_groom(a, placer)), "rigid"
    if a.groom:
        paths = checkpoint_paths(a.style)
        groom = _user_groom(a, placer).points
        return HairLayer.from_checkpoints(paths.coarse, paths.fine if a.use_fine else None, paths.appearance, groom=groom,
                                          collider=placer.collider, projection=a.projection), f"learned (shipped {a.style} checkpoints, your groom)"
    if placer.enabled:  # the shipped groom, placed on this avatar's head
        return _shipped_on_avatar(a, placer)
    layer = load_hair_layer(a.style, model=a.model, render_strands=a.strands, collider=placer.collider, projection=a.projection,
                            fine=a.use_fine, seed=a.seed)
    kind = "learned" if isinstance(layer, HairLayer) else "rigid"
    return layer, f"{kind} (shipped {a.style} checkpoints)" if kind == "learned" else "rigid (canonical groom attached to the head)"


def _shipped_on_avatar(a, placer: _GroomPlacer):
    """The shipped ``--style`` layer (learned, or rigid without checkpoints) with its training
    groom placed on the avatar's head; ``--strands`` rendered as :func:`load_hair_layer` does."""
    from ..layer import HairLayer, RigidHairLayer
    from ..pretrained import _render_groom, available, checkpoint_paths, load_hair_layer

    learned = a.model == "learned" or (a.model == "auto" and a.style in available())
    if not learned:
        rigid = load_hair_layer(a.style, model="rigid", render_strands=a.strands, seed=a.seed)
        return RigidHairLayer(placer.place(rigid.groom, f"the shipped {a.style} groom")), \
            "rigid (canonical groom attached to the head)"
    paths = checkpoint_paths(a.style)
    guides = placer.place(_checkpoint_groom(paths.coarse, a.style), f"the shipped {a.style} groom").points
    layer = HairLayer.from_checkpoints(paths.coarse, paths.fine if a.use_fine else None, paths.appearance, groom=guides,
                                       collider=placer.collider, projection=a.projection)
    dense = _render_groom(layer.dynamics.canonical, a.strands, a.seed)
    if dense is not None:
        layer = HairLayer(layer.dynamics, layer.appearance, render_groom=dense)
    return layer, f"learned (shipped {a.style} checkpoints, groom fitted to the avatar)"


def _parse_vec(s: str | None):
    if s is None:
        return None
    parts = [float(v) for v in s.split(",")]
    if len(parts) != 3:
        raise ValueError(f"expected x,y,z, got {s!r}")
    return parts


def _avatar_body(a):
    """Body Gaussians, collision proxy, report info and the PreparedAvatar (None for the toy
    avatar and a --hair folder): the toy avatar, a dgh fit folder's or a 3DGS PLY."""
    from ..toy import toy_body_gaussians

    if getattr(a, "hair", None):
        if a.avatar or a.groom:
            raise ValueError("--hair DIR brings its own avatar and groom (those it was fitted to); drop --avatar/--groom")
        from ..pretrained import load_hair_model

        m = load_hair_model(a.hair)
        return m.body_cloud(), m.collider, {"avatar": m.manifest.get("sources", {}).get("avatar"), "hair_folder": str(a.hair)}, None
    if not a.avatar:
        return toy_body_gaussians(count=a.body_gaussians, seed=a.seed), None, {"avatar": "toy"}, None
    from ._inputs import prepare_avatar_cli

    # into the project frame with the head pivot moved onto the toy avatar's (the shipped models'
    # head-centric grid); the collider is voxelized from the Gaussians themselves
    prep = prepare_avatar_cli(a.avatar, up=a.up, front=a.front, scale=a.scale, pivot=_parse_vec(a.pivot),
                              drop_nonfinite=a.drop_nonfinite)
    return prep.cloud, prep.collider, {"avatar": str(a.avatar), "prepare": prep.report}, prep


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
        body, collider, info, prep = _avatar_body(a)
        placer = _GroomPlacer(a, body, collider, prep)
        hair, kind = _hair_layer_from_args(a, placer)
        body, collider = placer.cloud, placer.collider  # a baked-hair removal changed them
        if placer.report is not None:
            info["groom_fit"] = placer.report
    avatar = LayeredAvatar(body, {"hair": hair})
    # the avatar's collider, else the layer's (dgh_avatar.layer.Layer; the rigid layer has none: the toy body's)
    body_sdf = collider if collider is not None else (hair.collider if hair.collider is not None else toy_collider())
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
