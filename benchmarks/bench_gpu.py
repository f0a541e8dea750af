"""The hair layer on a CUDA GPU (``device="cuda"``), beside the same work on the CPU; no rows without CUDA.

Rows (``dgh bench`` schema), only when ``torch.cuda.is_available()``:

- ``gpu_stage1_fast_<N>``: one frame of the fast Stage I path (:class:`dgh_avatar.fast.FastHairDynamics`
  with ``device="cuda"``, ``return_tensor=True``: features, guide basis, interpolation, projection on
  the GPU, nothing copied to the host), N in 10k, 50k, 150k strands (the paper's count); baseline
  ``cpu_stage1_fast_<N>``, the same on the CPU in the same run.
- ``gpu_hair_layer_<N>``: :class:`dgh_avatar.layer.HairLayer` (Stage I + the Stage II appearance
  model) on the GPU, strands and Gaussians staying there; baseline ``cpu_hair_layer_<N>``.

Timing: mean over frames after two warm-up frames, ``torch.cuda.synchronize()`` before reading the
clock. Written for a GPU machine and not run on this project's (CPU-only) machines.

Run alone: ``python benchmarks/bench_gpu.py [--quick]``.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _time(step, motion, sync) -> float:
    for t in range(2):
        step(motion[t])
    sync()
    t0 = time.perf_counter()
    for t in range(2, len(motion)):
        step(motion[t])
    sync()
    return (time.perf_counter() - t0) / (len(motion) - 2)


def run(quick: bool = False) -> list[dict]:
    import torch

    if not torch.cuda.is_available():
        print("bench_gpu: no CUDA device, no rows", file=sys.stderr)
        return []
    from bench_stage1 import strands_for
    from dgh_avatar.dynamics import default_body
    from dgh_avatar.fast import FastHairDynamics, fast_checkpoint_for
    from dgh_avatar.layer import HairLayer
    from dgh_avatar.motion import random_motion
    from dgh_avatar.pretrained import checkpoint_paths

    paths = checkpoint_paths("straight")
    ck = fast_checkpoint_for(paths.coarse)
    body = default_body()
    guides = FastHairDynamics.from_checkpoint(ck, collider=body).canonical
    gpu = torch.cuda.get_device_name(0)
    rows = []
    motion = random_motion(12 if quick else 32, 30.0, seed=3)
    for n in ((10_000, 50_000) if quick else (10_000, 50_000, 150_000)):
        label = f"{n // 1000}k"
        strands = strands_for(guides, n)
        secs = {}
        for dev in ("cpu", "cuda"):
            dyn = FastHairDynamics.from_checkpoint(ck, groom=strands, collider=body, device=dev, return_tensor=True)
            secs[dev] = _time(dyn.step, motion, torch.cuda.synchronize)
        params = {"strands": n, "vertices": int(strands.shape[1]), "gpu": gpu, "projection": "output"}
        rows.append({"name": f"cpu_stage1_fast_{label}", "params": params, "seconds": secs["cpu"],
                     "per_second": 1 / secs["cpu"], "baseline": None, "ratio": None})
        rows.append({"name": f"gpu_stage1_fast_{label}", "params": params, "seconds": secs["cuda"],
                     "per_second": 1 / secs["cuda"], "baseline": f"cpu_stage1_fast_{label}", "ratio": secs["cpu"] / secs["cuda"]})
    for n in ((2000,) if quick else (2000, 10_000)):
        label = f"{n // 1000}k"
        secs = {}
        for dev in ("cpu", "cuda"):
            layer = HairLayer.from_checkpoints(paths.coarse, None, paths.appearance, device=dev,
                                               render_groom=strands_for(guides, n) if n != len(guides) else None)
            secs[dev] = _time(layer.step, motion, torch.cuda.synchronize)
        params = {"strands": n, "gpu": gpu, "appearance": paths.appearance.name if paths.appearance else None}
        rows.append({"name": f"cpu_hair_layer_{label}", "params": params, "seconds": secs["cpu"],
                     "per_second": 1 / secs["cpu"], "baseline": None, "ratio": None})
        rows.append({"name": f"gpu_hair_layer_{label}", "params": params, "seconds": secs["cuda"],
                     "per_second": 1 / secs["cuda"], "baseline": f"cpu_hair_layer_{label}", "ratio": secs["cpu"] / secs["cuda"]})
    return rows


if __name__ == "__main__":
    from dgh_avatar.bench import machine_info, to_markdown

    rep = {"machine": machine_info(), "rows": run(quick="--quick" in sys.argv)}
    print(json.dumps(rep, indent=2))
    print(to_markdown(rep))
