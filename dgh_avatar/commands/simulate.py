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
    s.set_defaults(func=run_simulate)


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


def run_simulate(a) -> int:
    import time

    import numpy as np

    from ..io_utils import atomic_write, write_json
    from ..sim.collider import BodyCollider
    from ..sim.simulator import HairSimulator
    from ._inputs import sim_config

    t0 = time.perf_counter()
    groom = _groom(a)
    body = _body(a.body)
    motion = _motion(a)
    collider = BodyCollider.from_body(body, voxel_size=a.voxel_size)
    t_col = time.perf_counter() - t0
    sim = HairSimulator(groom, collider, sim_config(a))
    progress = not a.quiet
    t1 = time.perf_counter()
    settled = None
    if not a.no_settle:
        settled = sim.settle(frames=a.settle_frames, progress=progress)
    t_settle = time.perf_counter() - t1
    res = sim.simulate(motion, progress=progress, settled=settled if settled is not None else groom.points)
    out = Path(a.out)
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
