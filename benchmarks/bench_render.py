"""Rendering benchmarks: the Gaussian rasterizer (fast vs reference) and the strand ground-truth renderer.

Rows follow ``dgh bench``'s schema: ``{"name", "params", "seconds", "per_second", "baseline", "ratio"}``.
``seconds`` is the best of ``--repeat`` wall-clock runs (this machine is often shared; the best run
is the least disturbed one). For rasterizer rows ``per_second`` is pixel x Gaussian pairs per
second, counting every pixel of every tile a Gaussian's footprint touches (the work a tile
rasterizer is defined by); ``ratio`` is the speed-up over ``baseline`` (``baseline seconds /
seconds``). Hair Gaussians come from synthetic scalp strands (24 vertices, 23 segments each) with
degree-3 SH, seen from 1 m like a portrait.

    python benchmarks/bench_render.py [--quick] [--json FILE] [--repeat N] [--no-reference]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dgh_avatar.camera import Camera  # noqa: E402
from dgh_avatar.render.rasterize import rasterize  # noqa: E402
from dgh_avatar.render.strands import render_strands, sphere_mesh  # noqa: E402
from dgh_avatar.strand_gaussians import strands_to_gaussians  # noqa: E402

HEAD = np.array([0.0, 1.62, 0.0])


def scalp_strands(S: int, V: int = 24, radius: float = 0.095, length: float = 0.25, seed: int = 0) -> np.ndarray:
    """Strands rooted on the upper and back scalp of a sphere, falling under a gravity-like bias."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(4 * S, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    keep = ((d[:, 1] > 0.15) & ~((d[:, 2] > 0.35) & (d[:, 1] < 0.6))) | ((d[:, 2] < -0.2) & (d[:, 1] > -0.4))
    d = d[keep][:S]
    pts = [HEAD + radius * 1.02 * d]
    direction = d.copy()
    for _ in range(V - 1):
        direction = direction + np.array([0.0, -0.28, 0.0]) + 0.03 * rng.normal(size=direction.shape)
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        q = pts[-1] + length / (V - 1) * direction
        r = q - HEAD
        n = np.linalg.norm(r, axis=1, keepdims=True)
        pts.append(np.where(n < radius * 1.03, HEAD + r / n * radius * 1.03, q))
    return np.stack(pts, 1).astype(np.float32)


def hair_gaussians(n: int, seed: int = 0):
    S = max(1, round(n / 23))
    cloud = strands_to_gaussians(torch.from_numpy(scalp_strands(S, seed=seed)), sh_degree=3)
    g = torch.Generator().manual_seed(seed)
    sh = cloud.sh.clone()
    sh[:, 1:] = 0.1 * torch.randn(sh[:, 1:].shape, generator=g)
    return cloud.means, cloud.quats, cloud.scales(), cloud.opacities(), sh


def portrait_camera(res: int) -> Camera:
    return Camera.orbit(HEAD - [0.0, 0.08, 0.0], 0.95, 25.0, 10.0, width=res, height=res, fov_y_deg=35.0)


def best_of(fn, repeat: int) -> tuple[float, float]:
    """(best wall seconds, process CPU seconds of that run) after one warm-up call."""
    fn()  # warm-up (JIT, caches)
    best, cpu = float("inf"), float("nan")
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        fn()
        w = time.perf_counter() - t
        if w < best:
            best, cpu = w, time.process_time() - c
    return best, cpu


def tile_pairs(tensors, cam: Camera) -> tuple[int, int]:
    """(isects, pixel x Gaussian pairs) of the tile binning for this view."""
    from dgh_avatar.render.fast import bin_gaussians
    from dgh_avatar.render.reference import project_gaussians

    m, q, s = tensors[:3]
    with torch.no_grad():
        p = project_gaussians(m, q, s, cam.viewmat, cam.K, cam.width, cam.height, cam.near, cam.far)
    offsets, _ = bin_gaussians(p.means2d, p.radii, p.depths, cam.width, cam.height)
    counts = np.diff(offsets)
    ntx = (cam.width + 15) // 16
    px = np.array([min(16, cam.width - 16 * (t % ntx)) * min(16, cam.height - 16 * (t // ntx)) for t in range(len(counts))])
    return int(counts.sum()), int((counts * px).sum())


def bench_rasterizer(sizes, counts, repeat: int, reference: bool, ref_limit: int) -> list[dict]:
    rows = []
    for n in counts:
        tensors = hair_gaussians(n)
        for res in sizes:
            cam = portrait_camera(res)
            isects, pairs = tile_pairs(tensors, cam)
            params = {"resolution": res, "gaussians": int(tensors[0].shape[0]), "isects": isects, "pairs": pairs,
                      "sh_degree": 3, "threads_numba": _numba_threads(), "threads_torch": torch.get_num_threads()}
            for mode in ("fwd", "fwdbwd"):
                names = {}
                for backend in ("reference", "fast"):
                    # the reference's backward keeps every pair's graph: cap it lower than its forward
                    limit = ref_limit if mode == "fwd" else ref_limit // 4
                    if backend == "reference" and (not reference or pairs > limit):
                        continue
                    ps = [t.detach().clone().requires_grad_(mode == "fwdbwd") for t in tensors]

                    def run(ps=ps, backend=backend, mode=mode):
                        if mode == "fwd":
                            with torch.no_grad():
                                rasterize(*ps[:4], sh=ps[4], camera=cam, backend=backend)
                        else:
                            out = rasterize(*ps[:4], sh=ps[4], camera=cam, backend=backend)
                            (out.rgb.sum() + out.alpha.sum() + 0.1 * out.depth.sum()).backward()
                            for p in ps:
                                p.grad = None

                    sec, cpu = best_of(run, repeat if backend == "fast" else max(1, repeat // 3))
                    name = f"rasterize_{mode}_{backend}_{res}px_{n // 1000}k"
                    names[backend] = (name, sec)
                    base = names.get("reference") if backend == "fast" else None
                    rows.append({"name": name, "params": dict(params, backend=backend, mode=mode, cpu_seconds=cpu),
                                 "seconds": sec,
                                 "per_second": pairs / sec, "baseline": base[0] if base else None,
                                 "ratio": (base[1] / sec) if base else None})
                    print(f"{name:42s} {sec * 1000:9.1f} ms  {pairs / sec / 1e6:8.1f} M pairs/s"
                          + (f"  x{base[1] / sec:.1f} vs reference" if base else ""), file=sys.stderr)
    return rows


def bench_strands(res: int, strands: int, repeat: int) -> list[dict]:
    P = scalp_strands(strands)
    body = sphere_mesh(tuple(HEAD), 0.095, rings=24, segments=32)
    cam = portrait_camera(res)
    sec, cpu = best_of(lambda: render_strands(P, cam, body=body), repeat)
    name = f"strand_render_{res}px_{strands // 1000}k_strands"
    print(f"{name:42s} {sec * 1000:9.1f} ms", file=sys.stderr)
    return [{"name": name, "params": {"resolution": res, "strands": strands, "vertices": 24, "supersample": 3,
                                      "body_faces": int(len(body[1])), "cpu_seconds": cpu},
             "seconds": sec, "per_second": 1.0 / sec, "baseline": None, "ratio": None}]


def _numba_threads() -> int:
    import numba

    return int(numba.get_num_threads())


def machine() -> dict:
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
            "cpus": os.cpu_count(), "loadavg": load}


def run(quick: bool = False, repeat: int = 5, reference: bool = True) -> list[dict]:
    """The rows (``dgh bench`` calls ``run(quick)``)."""
    sizes = [256] if quick else [256, 512]
    counts = [20000] if quick else [20000, 100000]
    rows = bench_rasterizer(sizes, counts, repeat, reference, ref_limit=400_000_000)
    rows += bench_strands(256, 2000, max(1, repeat // 2))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="only 256^2 and 20k Gaussians")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-reference", action="store_true", help="skip the (slow) reference rows")
    ap.add_argument("--json", metavar="FILE", help="also write the JSON here")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    torch.manual_seed(a.seed)
    res = {"machine": machine(), "rows": run(a.quick, a.repeat, not a.no_reference)}
    text = json.dumps(res, indent=2)
    print(text)
    if a.json:
        Path(a.json).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
