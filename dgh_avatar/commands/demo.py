"""``dgh demo``: end-to-end on the built-in toy avatar with the shipped checkpoints."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from ._args import add_common, positive_int


def register(sub) -> None:
    d = add_common(sub.add_parser(
        "demo", help="end-to-end demo: toy avatar + shipped checkpoints + random head motion",
        description="Drive the built-in toy avatar's head with a random spline motion and animate its hair with the "
                    "shipped checkpoints (Stage I coarse + fine, Stage II appearance), then write into --out: one "
                    "merged 3DGS PLY per frame (open in any 3DGS viewer; at the defaults 66,000 Gaussians = 20,000 body + "
                    "2,000 strands x 23 segments, 252 bytes each at SH degree 3: 16.6 MB a frame, about 1 GB for 60 frames), "
                    "video.mp4, preview.png, the strands (npz, and hair.usda when usd-core is installed), motion.npz, "
                    "groom.npz and report.json. Without shipped checkpoints the hair is rigid. It says what it will write and "
                    "about how long it takes once the first frame is computed. A rerun into the same --out replaces "
                    "the previous run whole; a run that stops early leaves an INCOMPLETE marker that dgh view and "
                    "dgh render refuse."))
    d.add_argument("--out", default="demo_out", help="output folder (default demo_out/)")
    d.add_argument("--frames", type=positive_int, default=60, help="frames of the random head motion, at 30 fps (default 60)")
    d.add_argument("--style", default="straight", help="groom of the shipped checkpoints: straight or ponytail (default straight)")
    d.add_argument("--strands", type=positive_int, default=None, help="rendered strands (default: the model's guide strands)")
    d.add_argument("--body-gaussians", type=int, default=20000, help="Gaussians of the toy body (default 20000)")
    d.add_argument("--sh-degree", type=int, default=None, choices=(0, 1, 2, 3),
                   help="SH degree of the PLY frames (default: the scene's, 3 with the shipped appearance model: "
                        "16.6 MB a frame at the defaults; 0: 4.8 MB a frame, no view-dependent colour)")
    d.add_argument("--force", action="store_true",
                   help="replace files of the output's names (frame_*.ply, manifest.json, ...) in --out that no dgh "
                        "run wrote (default: refuse them; a previous dgh run there is always replaced)")
    d.add_argument("--model", default="auto", choices=("auto", "learned", "rigid"),
                   help="hair model: learned (shipped checkpoints), rigid, auto = learned when shipped (default auto)")
    d.add_argument("--fine", dest="use_fine", action=argparse.BooleanOptionalAction, default=True,
                   help="run the shipped fine stage after the coarse one (default; --no-fine: coarse only, about "
                        "half the time per frame)")
    d.set_defaults(func=run_demo, announce=True)  # announce: cli.main prints a stage line before torch loads


def _usd_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("pxr") is not None and importlib.util.find_spec("dgh_avatar.adapters.usd") is not None


def run_demo(a) -> int:
    from ..progress import Stage
    from ..run_folder import check_run_folder

    out = Path(a.out)
    t0 = time.perf_counter()
    check_run_folder(out, force=a.force)  # refuse at once, not after a minute of set-up
    with Stage("dgh demo", "loading the shipped checkpoints, building the toy avatar"):
        from ..animate import animate_to_folder, write_report
        from ..layer import HairLayer
        from ..motion import random_motion
        from ..pretrained import available, load_demo_avatar
        from ._inputs import toy_collider

        shipped = available()
        avatar = load_demo_avatar(a.style, strands=a.strands, model=a.model, body_gaussians=a.body_gaussians,
                                  fine=a.use_fine, seed=a.seed)
    hair = avatar.layers["hair"]
    learned = isinstance(hair, HairLayer)
    motion = random_motion(a.frames, fps=30, seed=a.seed)
    t_build = time.perf_counter() - t0
    motion_path = out / "motion.npz"
    groom_path = out / "groom.npz"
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
    body_sdf = None if learned else toy_collider()  # the learned layer measures against its own collision body
    rep = animate_to_folder(avatar, motion, out, video=True, preview=True, usd=_usd_available(), describe=describe,
                            body_sdf=body_sdf, sh_degree=a.sh_degree, force=a.force, finish=False, command="dgh demo")
    from ..adapters.strands import write_strands
    from ..groom import Groom

    motion.save(motion_path)  # after animate_to_folder replaced the previous run, before the marker comes down
    canonical = hair.canonical if learned else hair.groom.points
    write_strands(groom_path, Groom.from_points(canonical, name=f"demo_{a.style}"))  # the canonical groom shown
    rep["total_seconds"] = round(time.perf_counter() - t0, 3)
    write_report(out / "report.json", rep)  # last: removes the INCOMPLETE marker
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
