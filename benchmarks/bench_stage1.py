"""Stage I inference speed beside the XPBD simulator, for the same strands in the same run.

Rows (``dgh bench`` schema):

- ``stage1_full_{1k,10k}``: one frame of the full model (fine stage, recurrent; with the cpu preset's
  coarse anchor the coarse model runs inside every fine step), mean over frames after t = 1.
  ``params`` split the time per frame into ``volumes`` (hair distance volume + body SDF volume),
  ``encode`` (the 3D U-Nets and the cross-attention) and ``points`` (the per-point MLPs).
  Baseline: ``xpbd_{1k,10k}``, so ``ratio`` = XPBD seconds / learned seconds (> 1: the model is faster).
- ``stage1_coarse_{1k,10k}``: the coarse model alone, same split, same baseline.
- ``xpbd_{1k,10k}``: one simulated frame of the same strands (16 substeps, body collision).

The models are the shipped cpu-preset checkpoints (``dgh_avatar/checkpoints/stage1_straight_*``) when
present, otherwise freshly initialised cpu-preset models of the same size (``params.weights``); speed
does not depend on the weights. Strands beyond the groom's are tiled copies with small rotations
(as in ``bench_sim``). The paper's claim is 6x faster than XPBD on a GPU.

Run alone: ``python benchmarks/bench_stage1.py [--quick]``.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _models():
    """(coarse, fine, meta, weights description)."""
    from dgh_avatar.pretrained import available

    shipped = available().get("straight")
    if shipped is not None and shipped.fine is not None:
        from dgh_avatar.train.checkpoint import build_model, load_checkpoint

        ck = load_checkpoint(shipped.coarse, "coarse")
        return build_model(ck), build_model(load_checkpoint(shipped.fine, "fine")), ck["meta"], "shipped straight checkpoints"
    from dgh_avatar.models.coarse import CoarseModel
    from dgh_avatar.models.config import preset
    from dgh_avatar.models.fine import FineModel
    from dgh_avatar.models.volumes import head_grid
    from dgh_avatar.motion import DEFAULT_PIVOT
    from dgh_avatar.toy import make_groom

    pts = make_groom("straight", 1000, 24).points.reshape(-1, 3)
    cc, fc = preset("cpu", "coarse"), preset("cpu", "fine")
    grid = head_grid(pts, np.asarray(DEFAULT_PIVOT), cc.volume.resolution, 0.08)
    return CoarseModel(cc, grid).eval(), FineModel(fc, grid).eval(), {"num_vertices": 24}, "fresh cpu-preset models (no checkpoint shipped)"


def _time_dynamics(dyn, motion, warm: int = 2) -> tuple[float, dict]:
    dyn.reset()
    parts = {"volumes": 0.0, "encode": 0.0, "points": 0.0}
    for t in range(warm):
        dyn.step(motion[t])
    t0 = time.perf_counter()
    n = len(motion) - warm
    for t in range(warm, len(motion)):
        dyn.step(motion[t])
        for k in parts:
            parts[k] += dyn.timings.get(k, 0.0)
    secs = (time.perf_counter() - t0) / n
    return secs, {k: round(v / n, 4) for k, v in parts.items()}


def run(quick: bool = False) -> list[dict]:
    import torch

    from bench_sim import _collider, _groom, bench_fps
    from dgh_avatar.dynamics import HairDynamics, default_body
    from dgh_avatar.motion import random_motion

    coarse, fine, meta, weights = _models()
    body = default_body()
    col, _ = _collider()
    rows = []
    threads = torch.get_num_threads()
    for n in ((1000,) if quick else (1000, 10_000)):
        label = f"{n // 1000}k"
        frames = (4 if quick else 8) if n <= 1000 else (3 if quick else 4)
        motion = random_motion(frames + 2, 30.0, seed=3)
        groom = _groom(n).astype(np.float32)
        sim = bench_fps(col, n, frames)
        sim["name"] = f"xpbd_{label}"
        rows.append(sim)
        for name, f in (("full", fine), ("coarse", None)):
            dyn = HairDynamics(coarse, f, groom, body, meta=meta)
            secs, parts = _time_dynamics(dyn, motion)
            rows.append({"name": f"stage1_{name}_{label}",
                         "params": {"strands": n, "vertices": groom.shape[1], "weights": weights, "torch_threads": threads,
                                    "frames_timed": frames, **{f"{k}_s": v for k, v in parts.items()},
                                    "grid": list(coarse.grid.shape), "load_average": round(os.getloadavg()[0], 2)},
                         "seconds": secs, "per_second": 1.0 / secs, "baseline": sim["name"], "ratio": sim["seconds"] / secs})
    return rows


if __name__ == "__main__":
    import json

    from dgh_avatar.bench import machine_info, to_markdown

    rep = {"machine": machine_info(), "rows": run(quick="--quick" in sys.argv)}
    print(json.dumps(rep, indent=2))
    print(to_markdown(rep))
