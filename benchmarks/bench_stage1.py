"""Stage I inference speed beside the XPBD simulator, for the same strands in the same run.

Rows (``dgh bench`` schema), N in 1k, 10k, 50k strands of 24 vertices:

- ``xpbd_<N>``: one simulated frame of the strands (16 substeps, body collision), the baseline.
- ``stage1_fast_<N>``: **the SDK default model** (:class:`dgh_avatar.fast.FastHairDynamics` on the
  shipped ``stage1_straight_fast.pt``: the latent dynamical system of :mod:`dgh_avatar.models.latent`,
  or a coarse model distilled into a per-groom displacement basis; the guides' motion interpolated to
  the N strands, the output projection), mean seconds per frame. ``ratio`` = XPBD seconds / these seconds
  (> 1: the model is faster). ``params.heldout_l2`` is its held-out L2 (results/stage1_fast.json,
  ``scripts/eval_fast_stage1.py``) beside the reference's.
- ``stage1_full_<N>``, ``stage1_coarse_<N>``: the reference networks (:class:`dgh_avatar.dynamics.HairDynamics`,
  coarse + fine, or coarse alone; projection ``"output"`` as the SDK ran them), same baseline.
  ``params`` split their time into ``volumes``, ``encode`` (U-Nets, attention) and ``points``
  (per-point MLPs). At 50k strands the references time one frame (``--quick``: none).

Strands: the shipped straight model's guide groom (2000 strands) -- a random subset of it for 1k,
more strands interpolated between its guides (:func:`dgh_avatar.guides.densify_guides`) for 10k and
50k; XPBD simulates exactly those strands. The paper's claim is 6x faster than XPBD on a GPU.

Run alone: ``python benchmarks/bench_stage1.py [--quick]``.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
RESULTS = Path(__file__).resolve().parents[1] / "results" / "stage1_fast.json"


def strands_for(guides: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """``n`` strands of the guide groom: a random subset (n <= guides) or the guides plus blends of neighbours."""
    from dgh_avatar.guides import densify_guides

    if n <= len(guides):
        return guides[np.sort(np.random.default_rng(seed).choice(len(guides), n, replace=False))]
    return densify_guides(guides, n, seed=seed)


def heldout_l2(latent: bool = False) -> dict:
    """The SDK default's held-out L2. A latent model (:mod:`dgh_avatar.models.latent`): its
    full-protocol figures from results/latent_<groom>.json (``scripts/train_latent_stage1.py``: every
    held-out sequence x every frame, coarse + fine + projection, against rigid hair); the distilled
    model: results/stage1_fast.json beside the reference networks'."""
    if latent:
        files = sorted(RESULTS.parent.glob("latent_*.json"))
        if not files:
            return {"heldout_l2": None, "heldout_note": "results/latent_<groom>.json missing: run scripts/train_latent_stage1.py"}
        reps = {f.stem[len("latent_"):]: json.loads(f.read_text()) for f in files}
        rows = {g: r["rows"] for g, r in reps.items()}
        return {"heldout_l2": round(float(np.mean([r["full_projected"]["l2"] for r in rows.values()])), 5),
                "heldout_l2_over_rigid": round(float(np.mean([r["full_projected"]["l2_vs_rigid"] for r in rows.values()])), 4),
                "heldout_l2_grooms": sorted(rows),
                "heldout_l2_units": "mean point distance / groom bbox diagonal, every held-out sequence x every frame "
                                    "(10 x 100 per groom), mean over the grooms"}
    if not RESULTS.exists():
        return {"heldout_l2": None, "heldout_note": f"{RESULTS.name} missing: run scripts/eval_fast_stage1.py"}
    rep = json.loads(RESULTS.read_text())
    ref = rep["methods"].get("full_projected", {}).get("l2", rep["committed"]["full_projected"])
    return {"heldout_l2": round(rep["methods"]["fast"]["l2"], 5), "heldout_l2_replaced_model": round(ref, 5),
            "heldout_l2_units": "mean point distance / groom bbox diagonal, 2 held-out sequences x 40 frames per groom"}


def time_xpbd(collider, strands: np.ndarray, frames: int) -> tuple[float, float]:
    """(wall, CPU) seconds per simulated frame after 2 warm-up frames."""
    from dgh_avatar.motion import random_motion
    from dgh_avatar.sim import HairSimulator, SimConfig

    sim = HairSimulator(strands.astype(np.float64), collider, SimConfig())
    motion = random_motion(frames + 3, 30.0, seed=1)
    sim.reset(None, motion[0])
    for t in range(1, 3):
        sim.step(motion[t])
    t0, c0 = time.perf_counter(), time.process_time()
    for t in range(3, frames + 3):
        sim.step(motion[t])
    return (time.perf_counter() - t0) / frames, (time.process_time() - c0) / frames


def time_dynamics(dyn, motion, warm: int = 2) -> tuple[float, dict]:
    """Mean seconds per frame over the frames after ``warm`` (the fine stage runs from t = 1), and the split."""
    dyn.reset()
    for t in range(warm):
        dyn.step(motion[t])
    parts: dict[str, float] = {}
    t0 = time.perf_counter()
    n = len(motion) - warm
    for t in range(warm, len(motion)):
        dyn.step(motion[t])
        for k, v in dyn.timings.items():
            parts[k] = parts.get(k, 0.0) + v
    secs = (time.perf_counter() - t0) / n
    return secs, {f"{k}_s": round(v / n, 5) for k, v in parts.items()}


def run(quick: bool = False) -> list[dict]:
    import torch

    from bench_sim import _collider
    from dgh_avatar.dynamics import HairDynamics, default_body
    from dgh_avatar.fast import FastHairDynamics, fast_checkpoint_for
    from dgh_avatar.motion import random_motion
    from dgh_avatar.pretrained import checkpoint_paths
    from dgh_avatar.threads import describe

    paths = checkpoint_paths("straight")
    body = default_body()
    col, _ = _collider()
    fast_ck = fast_checkpoint_for(paths.coarse)
    probe = FastHairDynamics.from_checkpoint(fast_ck, collider=body)
    guides = probe.canonical
    l2 = heldout_l2(latent=probe.recurrent)
    what = ("latent dynamics (quasi-static coarse + recurrent fine stage)" if probe.recurrent else
            "distilled coarse model")
    threads = describe()
    rows = []
    sizes = (1000, 10_000) if quick else (1000, 10_000, 50_000)
    for n in sizes:
        label = f"{n // 1000}k"
        strands = strands_for(guides, n)
        xf = (3 if quick else 6) if n <= 10_000 else 2
        xs, xcpu = time_xpbd(col, strands, xf)
        xname = f"xpbd_{label}"
        common = {"strands": n, "vertices": int(strands.shape[1]), "torch_threads": torch.get_num_threads(),
                  "numba_threads": threads.get("numba_threads"), "load_average": round(os.getloadavg()[0], 2)}
        rows.append({"name": xname, "params": dict(common, frames_timed=xf, cpu_seconds=round(xcpu, 4), substeps=16),
                     "seconds": xs, "per_second": 1.0 / xs, "baseline": None, "ratio": None})
        fast = FastHairDynamics.from_checkpoint(fast_ck, groom=strands, collider=body, projection="output")
        ff = 30 if n <= 10_000 else 10
        fs, fsplit = time_dynamics(fast, random_motion(ff + 2, 30.0, seed=3))
        rows.append({"name": f"stage1_fast_{label}",
                     "params": dict(common, model=f"fast (SDK default): {what}, rank "
                                    f"{fast.model.rank}, {fast.model.num_guides} guides, projection output",
                                    sdk_default=True, frames_timed=ff, **fsplit, **l2),
                     "seconds": fs, "per_second": 1.0 / fs, "baseline": xname, "ratio": xs / fs})
        print(f"{n:6d} strands: xpbd {xs:.4f} s, fast {fs:.4f} s -> {xs / fs:.1f}x", file=sys.stderr, flush=True)
        if quick and n > 1000:
            continue
        rf = (4 if n <= 1000 else 2) if n <= 10_000 else 1
        for name, fine in (("full", paths.fine), ("coarse", None)):
            dyn = HairDynamics.from_checkpoints(paths.coarse, fine, groom=strands, collider=body, projection="output")
            secs, split = time_dynamics(dyn, random_motion(rf + 2, 30.0, seed=3))
            rows.append({"name": f"stage1_{name}_{label}",
                         "params": dict(common, model=f"reference networks ({'coarse + fine' if fine else 'coarse'}), projection output",
                                        frames_timed=rf, grid=list(dyn.grid.shape), **split),
                         "seconds": secs, "per_second": 1.0 / secs, "baseline": xname, "ratio": xs / secs})
            print(f"{n:6d} strands: {name} {secs:.3f} s -> {xs / secs:.2f}x", file=sys.stderr, flush=True)
    return rows


if __name__ == "__main__":
    from dgh_avatar.bench import machine_info, to_markdown

    rep = {"machine": machine_info(), "rows": run(quick="--quick" in sys.argv)}
    print(json.dumps(rep, indent=2))
    print(to_markdown(rep))
