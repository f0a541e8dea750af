"""``dgh motion make|from-bvh``: random spline head motion; head/neck rotation from a BVH file."""
from __future__ import annotations

from ._args import add_common, positive_int


def register(sub) -> None:
    m = sub.add_parser("motion", help="head motion: random spline motion, BVH import")
    ms = m.add_subparsers(dest="sub", metavar="SUBCOMMAND")
    mm = add_common(ms.add_parser("make", help="random spline head motion -> npz"), json_out=True)
    mm.add_argument("--frames", type=positive_int, default=100, help="number of frames (default 100)")
    mm.add_argument("--fps", type=float, default=30.0, help="frames per second (default 30)")
    mm.add_argument("--amplitude", type=float, default=1.0, help="scale of the key rotation ranges (default 1)")
    mm.add_argument("--out", required=True, metavar="NPZ", help="motion file to write (.npz)")
    mm.set_defaults(func=run_make, announce=True)  # announce: cli.main prints a stage line before torch loads
    mb = add_common(ms.add_parser("from-bvh", help="head/neck rotation of a BVH file -> npz"), json_out=True)
    mb.add_argument("input", help="BVH motion capture file")
    mb.add_argument("--out", required=True, metavar="NPZ", help="motion file to write (.npz)")
    mb.add_argument("--joint", default=None, help="head joint name (default: found automatically)")
    mb.add_argument("--fps", type=float, default=None, help="resample to this frame rate in frames per second (default: the file's)")
    mb.add_argument("--head-only", action="store_true", help="ignore the neck joints' rotation")
    mb.add_argument("--root-motion", action="store_true",
                    help="also translate the head by the neck's world displacement since the first frame "
                         "(default: rotation only, the avatar stays in place)")
    mb.add_argument("--unit-scale", type=float, default=None,
                    help="metres per BVH unit for --root-motion (default: estimated from the skeleton's hips-to-crown "
                         "length, about 0.7 m on an adult: centimetres for Mixamo, 1/0.45 inch for CMU; a warning "
                         "when no common unit fits)")
    mb.set_defaults(func=run_from_bvh, announce=True)


def motion_summary(m) -> dict:
    import numpy as np

    speed = np.degrees(m.angular_speed()) if len(m) > 1 else np.zeros(1)
    return {"frames": len(m), "fps": m.fps, "max_angle_deg": float(np.degrees(np.linalg.norm(m.rotvecs, axis=1)).max()),
            "max_speed_deg_s": float(speed.max()), "mean_speed_deg_s": float(speed.mean()),
            "max_translation_m": float(np.linalg.norm(m.translations, axis=1).max())}


def announce_motion(command: str, out: str, m) -> None:
    """Exact size of ``m.save(out)`` and the time of writing it once into memory (measured)."""
    import io
    import time

    import numpy as np

    from ..announce import announce, npz_bytes

    arrays = {"rotvecs": m.rotvecs, "translations": m.translations, "pivot": m.pivot, "fps": np.float64(m.fps)}
    t0 = time.perf_counter()
    np.savez(io.BytesIO(), **arrays)
    announce(command, out, npz_bytes(arrays), exact=True, detail=f"{len(m)} frames at {m.fps:g} fps",
             units=1, unit="file", unit_seconds=time.perf_counter() - t0, measured="written once into memory")


def run_make(a) -> int:
    from ..progress import Stage

    with Stage("dgh motion make", "loading the motion tools"):
        from ..io_utils import write_json
        from ..motion import random_motion

    m = random_motion(a.frames, fps=a.fps, seed=a.seed, amplitude=a.amplitude)
    announce_motion("dgh motion make", a.out, m)
    m.save(a.out)
    info = motion_summary(m)
    print(f"wrote {a.out}: " + ", ".join(f"{k} {v:.4g}" for k, v in info.items()))
    write_json(a.json, info)
    return 0


def run_from_bvh(a) -> int:
    from ..progress import Stage

    with Stage("dgh motion from-bvh", "loading the BVH reader"):
        from ..adapters.bvh import bvh_units, read_bvh_head_motion
        from ..io_utils import write_json

    with Stage("dgh motion from-bvh", f"reading {a.input}"):
        m = read_bvh_head_motion(a.input, joint=a.joint, fps=a.fps, include_neck=not a.head_only,
                                 root_motion=a.root_motion, unit_scale=a.unit_scale)
    announce_motion("dgh motion from-bvh", a.out, m)
    m.save(a.out)
    info = {**motion_summary(m), "source": str(a.input), "root_motion": bool(a.root_motion)}
    units = ""
    if a.root_motion:
        if a.unit_scale is None:
            u = bvh_units(a.input, a.joint)
            info["units"] = {"metres_per_unit": u.metres_per_unit, "how": u.how, "plausible": u.plausible,
                             "hips_to_crown_units": u.torso_units, "estimated": True}
            units = f" ({u.how}: {u.metres_per_unit:.4g} m per unit, estimated; --unit-scale overrides)"
        else:
            info["units"] = {"metres_per_unit": a.unit_scale, "estimated": False}
    print(f"wrote {a.out}: {len(m)} frames at {m.fps:g} fps from {a.input}, max head angle "
          f"{info['max_angle_deg']:.1f} deg" + (f", max translation {info['max_translation_m']:.3f} m{units}"
                                                if a.root_motion else ""))
    write_json(a.json, info)
    return 0
