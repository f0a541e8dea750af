"""``dgh simulate``: XPBD, groom + body + head motion -> strand sequence (npz)."""
from __future__ import annotations

from pathlib import Path

from ._args import add_groom_args, add_sim_args, positive_int


def register(sub) -> None:
    s = sub.add_parser("simulate", help="XPBD: groom + body + head motion -> strand sequence (npz)",
                       description="Simulate hair strands with XPBD driven by head motion, colliding "
                                   "with the body. Writes positions [T,S,V,3], head poses and matrices.")
    add_groom_args(s, 1000, 24)
    s.add_argument("--motion", default=None, help="head motion npz (dgh motion make) or BVH; default: random")
    s.add_argument("--frames", type=positive_int, default=100, help="frames of the random motion (default 100)")
    s.add_argument("--fps", type=float, default=30.0,
                   help="frames per second of the random motion; a BVH --motion is resampled to it (default 30)")
    s.add_argument("--amplitude", type=float, default=1.0, help="scale of the random motion's rotation ranges (default 1)")
    s.add_argument("--voxel-size", type=float, default=0.004, help="collider SDF voxel size in metres (default 0.004)")
    s.add_argument("--no-settle", action="store_true", help="start from the canonical groom instead of the settled one")
    s.add_argument("--settle-frames", type=int, default=None, help="maximum settling frames (default 200)")
    add_sim_args(s)
    s.add_argument("--out", required=True, help="sequence npz to write")
    s.add_argument("--preview", default=None, metavar="FILE", help="strand drawing: .png (4 frames) or .mp4/.gif")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.add_argument("--seed", type=int, default=0, help="random seed (motion, toy groom; default 0)")
    s.add_argument("--json", metavar="FILE", help="also write the reported numbers as JSON")
    s.set_defaults(func=run_simulate, announce=True)  # announce: cli.main prints a stage line before torch loads


def _groom(a):
    if a.groom:
        from ..adapters.strands import read_strands

        g = read_strands(a.groom, scale=a.groom_scale) if a.groom_scale != 1.0 else read_strands(a.groom)
        if a.strands and g.num_strands > a.strands:
            import numpy as np

            g = g.select(np.linspace(0, g.num_strands - 1, a.strands).round().astype(int))
        return g.resample(a.vertices)
    from ..toy import make_groom

    return make_groom(a.style, a.strands, a.vertices, seed=a.seed)


def _body(path: str | None):
    if path:
        from ..body import BodyModel

        return BodyModel.load(path)
    from ..toy import toy_body

    return toy_body()


def _motion(a):
    from ..motion import random_motion
    from ._inputs import read_motion_file

    if a.motion:
        return read_motion_file(a.motion, fps=a.fps)
    return random_motion(a.frames, fps=a.fps, seed=a.seed, amplitude=a.amplitude)


def sequence_arrays(frames: int, strands: int, vertices: int, sim_config_json: str, canonical: bool = True) -> dict:
    """``(shape, dtype)`` of every array ``dgh simulate`` writes (``SimResult.to_arrays``, and
    ``canonical`` unless ``canonical=False``: a dataset shard), for
    :func:`dgh_avatar.announce.npz_bytes` before the simulation runs."""
    from ..sim.simulator import SEQUENCE_FORMAT

    pts = (strands, vertices, 3)
    return {"format": ((), f"<U{len(SEQUENCE_FORMAT)}"), "positions": ((frames,) + pts, "f4"), "rotvecs": ((frames, 3), "f8"),
            "translations": ((frames, 3), "f8"), "pivot": ((3,), "f8"), "fps": ((), "f8"),
            "head_matrices": ((frames, 4, 4), "f4"), "torso_matrices": ((frames, 4, 4), "f4"),
            "sim_config": ((), f"<U{len(sim_config_json)}"), "seconds": ((), "f8"), "settled": (pts, "f4"),
            **({"canonical": (pts, "f4")} if canonical else {})}


def time_one_step(sim, pose) -> float:
    """Seconds of one XPBD frame of ``sim`` at ``pose``, measured (the second of two steps: the first
    may compile numba kernels). The simulator's state is reset afterwards by ``settle``/``simulate``."""
    import time

    sim.step(pose)
    t0 = time.perf_counter()
    sim.step(pose)
    return time.perf_counter() - t0


def run_simulate(a) -> int:
    import time

    from ..progress import Stage

    with Stage("dgh simulate", "loading the simulator"):
        import numpy as np

        from ..announce import announce, npz_bytes
        from ..io_utils import atomic_write, write_json
        from ..sim.collider import BodyCollider
        from ..sim.simulator import HairSimulator
        from ._inputs import sim_config

    t0 = time.perf_counter()
    with Stage("dgh simulate", "reading the groom, body and motion; voxelizing the body"):
        groom = _groom(a)
        body = _body(a.body)
        motion = _motion(a)
        collider = BodyCollider.from_body(body, voxel_size=a.voxel_size)
    t_col = time.perf_counter() - t0
    sim = HairSimulator(groom, collider, sim_config(a))
    progress = not a.quiet
    out = Path(a.out)
    settle_max = 0 if a.no_settle else (sim.config.settle_frames if a.settle_frames is None else int(a.settle_frames))
    T, (S, V) = len(motion), groom.points.shape[:2]
    step_s = time_one_step(sim, motion[0])
    import dataclasses
    import json

    cfg_json = json.dumps(dataclasses.replace(sim.config, fps=float(motion.fps)).to_dict())  # as SimResult stores it
    nbytes = npz_bytes(sequence_arrays(T, S, V, cfg_json))
    announce("dgh simulate", out, nbytes,
             exact=True, detail=f"{T} frames x {S:,} strands x {V} vertices, float32" + (", plus the preview" if a.preview else ""),
             units=settle_max + T - 1, unit="frame", unit_seconds=step_s, at_most=settle_max > 0,
             measured=f"measured; settling: at most {settle_max} frames, it stops when the hair is still" if settle_max
             else "measured")
    t1 = time.perf_counter()
    settled = None
    if not a.no_settle:
        settled = sim.settle(frames=a.settle_frames, progress=progress)
    t_settle = time.perf_counter() - t1
    res = sim.simulate(motion, progress=progress, settled=settled if settled is not None else groom.points)
    arrays = res.to_arrays()
    arrays["canonical"] = groom.points.astype(np.float32)
    with atomic_write(out) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    P = res.positions
    rest = sim.rest_len[None].astype(np.float32)
    L = np.linalg.norm(np.diff(P, axis=2), axis=-1)
    len_err = float(np.max(np.abs(L - rest) / np.maximum(rest, 1e-9)))
    sd = np.stack([collider.sdf(P[t][:, 2:], motion[t]) for t in range(len(motion))])
    frames = max(len(motion) - 1, 1)
    report = {
        "out": str(out), "frames": len(motion), "fps": float(motion.fps), "strands": int(groom.num_strands),
        "vertices": int(P.shape[2]), "substeps": int(sim.config.substeps),
        "collider_seconds": t_col, "settle_seconds": t_settle, "settle_frames": int(getattr(sim, "settle_frames_used", 0)),
        "simulate_seconds": res.seconds, "frames_per_second": frames / max(res.seconds, 1e-9),
        "max_length_error": len_err, "min_body_sdf": float(sd.min()),
        "penetration": float((sd < 0).mean()), "units": {"length": "m", "penetration": "share of non-root vertices with body SDF < 0"},
    }
    if a.preview:
        from ..render.strand_preview import render_strands_preview

        report["preview"] = str(render_strands_preview(P, a.preview, body=body, motion=motion, fps=motion.fps))
    print(f"wrote {out}: {len(motion)} frames x {groom.num_strands} strands x {P.shape[2]} vertices, "
          f"{report['frames_per_second']:.1f} simulated frames/s, max length error {len_err:.2e}, "
          f"penetration {report['penetration']:.2e}")
    write_json(a.json, report)
    return 0
