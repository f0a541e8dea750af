"""XPBD strand simulator and geometry-dataset speed.

Rows follow the ``dgh bench`` schema ``{"name", "params", "seconds", "per_second", "baseline", "ratio"}``:

- ``sim_{1k,10k,50k}``: one simulated frame of that many strands x 24 vertices on the toy body at the
  default settings (16 substeps, 1 iteration, body collision); ``seconds`` per frame (mean over a few
  frames after a warm-up), ``per_second`` = simulated frames per second. ``sim_10k`` has the
  single-thread run ``sim_10k_1thread`` as its baseline, so its ratio is the thread speed-up.
  For reference, the paper reports 0.33 FPS for 150k strands on an A100.
- ``dataset_toy``: wall time of ``dgh dataset geometry --preset toy`` (300 x 16 strands, 4 x 30 frames,
  collider voxelisation and settling included), ``per_second`` = sequences per second.
- ``dataset_cpu``: the cpu preset (2000 x 24 strands, 100 sequences x 100 frames): settling plus one
  100-frame sequence measured, the other 99 extrapolated (``params.estimated``); ``--full-cpu`` writes
  the whole dataset instead (about 6 GB).
- ``peak_rss_mb`` in every row's params: the process's peak resident memory so far (getrusage).

Run alone: ``python benchmarks/bench_sim.py [--quick] [--full-cpu] [--json FILE]`` prints JSON and Markdown.
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time

import numpy as np


def _peak_rss_mb() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024.0 if sys.platform != "darwin" else r / 2**20


def _groom(n: int, vertices: int = 24, seed: int = 0) -> np.ndarray:
    """n strands: a 1000-strand toy groom, tiled with small random rotations about the head centre."""
    from scipy.spatial.transform import Rotation

    from dgh_avatar.toy import make_groom

    base = make_groom("straight", min(n, 1000), vertices, seed=seed).points.astype(np.float64)
    if n <= base.shape[0]:
        return base[:n]
    rng = np.random.default_rng(seed)
    centre = base[:, 0].mean(0)
    reps = [base]
    while sum(r.shape[0] for r in reps) < n:
        R = Rotation.from_rotvec(rng.normal(0, np.radians(2.5), 3)).as_matrix()
        reps.append((base - centre) @ R.T + centre)
    return np.concatenate(reps)[:n]


def _collider():
    from dgh_avatar.sim import BodyCollider
    from dgh_avatar.toy import toy_body

    t = time.perf_counter()
    col = BodyCollider.from_body(toy_body(), voxel_size=0.004)
    return col, time.perf_counter() - t


def bench_fps(collider, strands: int, frames: int, threads: int | None = None) -> dict:
    import numba

    from dgh_avatar.motion import random_motion
    from dgh_avatar.sim import HairSimulator, SimConfig

    cfg = SimConfig()
    pts = _groom(strands)
    sim = HairSimulator(pts, collider, cfg)
    motion = random_motion(frames + 3, 30.0, seed=1)
    old = numba.get_num_threads()
    if threads:
        numba.set_num_threads(threads)
    try:
        sim.reset(None, motion[0])
        for t in range(1, 3):  # warm-up (compilation, caches)
            sim.step(motion[t])
        t0, c0 = time.perf_counter(), time.process_time()
        for t in range(3, frames + 3):
            sim.step(motion[t])
        secs = (time.perf_counter() - t0) / frames
        cpu = (time.process_time() - c0) / frames
    finally:
        numba.set_num_threads(old)
    label = f"{strands // 1000}k" if strands % 1000 == 0 else str(strands)
    name = f"sim_{label}" + (f"_{threads}thread" if threads else "")
    vs = strands * 24 * cfg.substeps
    return {"name": name, "params": {"strands": strands, "vertices": 24, "substeps": cfg.substeps,
                                     "iterations": cfg.iterations, "frames_timed": frames,
                                     "threads": threads or numba.get_num_threads(),
                                     "cpu_seconds": cpu, "vertex_substeps_per_second": vs / secs,
                                     "load_average": round(__import__("os").getloadavg()[0], 2),
                                     "peak_rss_mb": _peak_rss_mb()},
            "seconds": secs, "per_second": 1.0 / secs, "baseline": None, "ratio": None}


def bench_dataset_toy() -> dict:
    from dgh_avatar.data.geometry import preset_config, write_geometry_dataset

    cfg = preset_config("toy")
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        s = write_geometry_dataset(d, cfg, progress=False)
        secs = time.perf_counter() - t
    return {"name": "dataset_toy", "params": {"strands": s["strands"], "vertices": s["vertices"],
                                              "sequences": s["sequences"], "frames": s["frames"],
                                              "settle_seconds": round(s["settle_seconds"], 3),
                                              "simulate_seconds": round(s["simulate_seconds"], 3),
                                              "peak_rss_mb": _peak_rss_mb()},
            "seconds": secs, "per_second": s["sequences"] / secs, "baseline": None, "ratio": None}


def bench_dataset_cpu(full: bool = False, frames: int = 100) -> dict:
    """cpu preset: settle + one sequence measured, the rest extrapolated (or everything with ``full``)."""
    from dgh_avatar.data.geometry import preset_config, write_geometry_dataset

    cfg = preset_config("cpu")
    n_seq, n_frames = cfg.num_sequences, cfg.frames
    shard_mb = n_frames * cfg.num_strands * cfg.num_vertices * 3 * 4 / 2**20
    with tempfile.TemporaryDirectory() as d:
        if full:
            t = time.perf_counter()
            s = write_geometry_dataset(d, cfg, progress=True)
            secs, estimated = time.perf_counter() - t, False
            fixed, per_seq = s["settle_seconds"], s["simulate_seconds"] / max(s["written"], 1)
        else:
            probe = preset_config("cpu", num_sequences=1, frames=frames)
            t = time.perf_counter()
            s = write_geometry_dataset(d, probe, progress=False)
            total = time.perf_counter() - t
            per_seq = s["simulate_seconds"] * (n_frames - 1) / max(frames - 1, 1)
            fixed = total - s["simulate_seconds"]  # collider + settle + writing the canonical state
            secs, estimated = fixed + n_seq * per_seq, True
    return {"name": "dataset_cpu", "params": {"strands": cfg.num_strands, "vertices": cfg.num_vertices,
                                              "sequences": n_seq, "frames": n_frames, "estimated": estimated,
                                              "fixed_seconds": round(fixed, 2), "seconds_per_sequence": round(per_seq, 2),
                                              "disk_gb": round(n_seq * shard_mb / 1024, 2), "workers": 1,
                                              "peak_rss_mb": _peak_rss_mb()},
            "seconds": secs, "per_second": n_seq / secs, "baseline": None, "ratio": None}


def run(quick: bool = False, full_cpu: bool = False) -> list[dict]:
    """Entry point for ``dgh bench`` (quick: 1k and 10k strands only, fewer frames, cpu-preset probe of 20 frames)."""
    col, col_seconds = _collider()
    rows = [{"name": "collider_toy_body", "params": {"voxel_size": 0.004, "head": list(col.head.grid.shape),
                                                     "torso": list(col.torso.grid.shape), "peak_rss_mb": _peak_rss_mb()},
             "seconds": col_seconds, "per_second": None, "baseline": None, "ratio": None}]
    rows.append(bench_fps(col, 1000, 5 if quick else 20))
    rows.append(bench_fps(col, 10_000, 2 if quick else 5, threads=1))
    rows.append(bench_fps(col, 10_000, 2 if quick else 5))
    rows[-1]["baseline"] = rows[-2]["name"]
    rows[-1]["ratio"] = rows[-2]["seconds"] / rows[-1]["seconds"]
    if not quick:
        rows.append(bench_fps(col, 50_000, 3))
    rows.append(bench_dataset_toy())
    rows.append(bench_dataset_cpu(full=full_cpu, frames=20 if quick else 100))
    return rows


def to_markdown(rows: list[dict]) -> str:
    lines = ["| name | seconds | per second | baseline | ratio | params |", "|---|---|---|---|---|---|"]
    for r in rows:
        ps = f"{r['per_second']:.4g}" if r.get("per_second") else ""
        ratio = f"{r['ratio']:.3g}x" if r.get("ratio") else ""
        params = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in r["params"].items())
        lines.append(f"| {r['name']} | {r['seconds']:.4g} | {ps} | {r.get('baseline') or ''} | {ratio} | {params} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--full-cpu", action="store_true", help="write the whole cpu-preset dataset (~6 GB, long)")
    ap.add_argument("--json", default=None, help="also write the rows as JSON")
    a = ap.parse_args(argv)
    rows = run(quick=a.quick, full_cpu=a.full_cpu)
    try:
        from dgh_avatar.bench import machine_info

        machine = machine_info()
    except Exception:  # pragma: no cover - the bench module is optional here
        machine = {}
    report = {"machine": machine, "rows": rows}
    text = json.dumps(report, indent=2)
    print(text)
    print()
    print(to_markdown(rows))
    if a.json:
        with open(a.json, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
