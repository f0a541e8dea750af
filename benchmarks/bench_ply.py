"""PLY read/write speed: dgh_avatar.adapters.ply against plyfile on the same data, measured in the same run.

Rows follow the ``dgh bench`` schema: ``{"name", "params", "seconds", "per_second", "baseline", "ratio"}``.
``seconds`` is the best of ``repeats`` runs; ``per_second`` is Gaussians per second; ``ratio`` is
``baseline seconds / our seconds`` (a speed-up: > 1 means ours is faster), ``None`` on baseline rows.

``run(quick)`` is the ``dgh bench`` entry point. Run alone (prints JSON):
``python benchmarks/bench_ply.py [--n 1000000] [--degree 3] [--repeats 3]``.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData, PlyElement

from dgh_avatar.adapters.ply import read_ply, write_ply
from dgh_avatar.gaussians import GaussianCloud


def _label(n: int) -> str:
    if n >= 1_000_000 and n % 1_000_000 == 0:
        return f"{n // 1_000_000}M"
    if n >= 1000 and n % 1000 == 0:
        return f"{n // 1000}k"
    return str(n)


def _cloud(n: int, degree: int, seed: int = 0) -> GaussianCloud:
    g = torch.Generator().manual_seed(seed)
    k = (degree + 1) ** 2
    return GaussianCloud(torch.randn(n, 3, generator=g), torch.randn(n, 4, generator=g),
                         torch.randn(n, 3, generator=g) - 4, torch.randn(n, generator=g),
                         torch.randn(n, k, 3, generator=g) * 0.3)


def _structured(cloud: GaussianCloud) -> np.ndarray:
    """The same Inria rows as a numpy structured array, for plyfile."""
    n, k = len(cloud), cloud.sh.shape[1]
    names = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
             + [f"f_rest_{i}" for i in range(3 * (k - 1))]
             + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])
    sh = cloud.sh.numpy()
    mat = np.concatenate([cloud.means.numpy(), np.zeros((n, 3), np.float32), sh[:, 0],
                          sh[:, 1:].transpose(0, 2, 1).reshape(n, -1), cloud.logit_opacities.numpy()[:, None],
                          cloud.log_scales.numpy(), cloud.quats.numpy()], 1).astype("<f4")
    return np.ascontiguousarray(mat).view([(nm, "<f4") for nm in names])[:, 0]


def _cloud_from_plyfile(v) -> GaussianCloud:
    """What a plyfile-based loader does (as in Inria's ``load_ply``): stack the named columns."""
    d = v.data
    names = d.dtype.names
    n_rest = sum(nm.startswith("f_rest_") for nm in names)
    k = n_rest // 3 + 1

    def col(*nms: str) -> np.ndarray:
        return np.stack([np.asarray(d[nm], np.float32) for nm in nms], 1)

    sh = np.empty((len(d), k, 3), np.float32)
    sh[:, 0] = col("f_dc_0", "f_dc_1", "f_dc_2")
    if k > 1:
        sh[:, 1:] = col(*[f"f_rest_{i}" for i in range(n_rest)]).reshape(len(d), 3, k - 1).transpose(0, 2, 1)
    return GaussianCloud(torch.from_numpy(col("x", "y", "z")), torch.from_numpy(col("rot_0", "rot_1", "rot_2", "rot_3")),
                         torch.from_numpy(col("scale_0", "scale_1", "scale_2")),
                         torch.from_numpy(np.asarray(d["opacity"], np.float32)), torch.from_numpy(sh))


def bench_ply(n: int = 1_000_000, degree: int = 3, tmpdir: str | Path | None = None, repeats: int = 3) -> list[dict]:
    """Time our write/read against plyfile's PlyData.write/PlyData.read of the same structured array.

    Baselines (binary little endian, the same file bytes): ``plyfile_write_*`` writes a ready structured
    array; ``plyfile_read_*`` is ``PlyData.read(path)`` (memory-mapped, its fast path) plus copying the vertex
    data into memory (with ``mmap=False`` plyfile 1.1 reads value by value, ~200x slower). Two
    context rows add what a plyfile user also has to do: ``plyfile_write_from_cloud_*`` (GaussianCloud ->
    structured array -> write) and ``plyfile_read_to_cloud_*`` (read -> GaussianCloud). Each measurement is
    the best of ``repeats`` rounds, the rounds interleaved so that disk-cache noise hits every variant alike.
    """
    cloud = _cloud(n, degree)
    arr = _structured(cloud)
    lab = _label(n)
    params = {"n": n, "sh_degree": degree, "bytes": int(arr.nbytes), "repeats": repeats}
    best: dict[str, float] = {}
    with tempfile.TemporaryDirectory(dir=tmpdir) as d:
        ours, theirs = Path(d) / "ours.ply", Path(d) / "plyfile.ply"
        ops = {
            "ply_write": lambda: write_ply(ours, cloud),
            "plyfile_write": lambda: PlyData([PlyElement.describe(arr, "vertex")]).write(str(theirs)),
            "plyfile_write_from_cloud": lambda: PlyData([PlyElement.describe(_structured(cloud), "vertex")]).write(
                str(theirs)),
            "ply_read": lambda: read_ply(ours),
            "plyfile_read": lambda: np.array(PlyData.read(str(theirs))["vertex"].data),
            "plyfile_read_to_cloud": lambda: _cloud_from_plyfile(PlyData.read(str(theirs))["vertex"]),
        }
        for _ in range(repeats):
            for name, fn in ops.items():
                t = time.perf_counter()
                fn()
                best[name] = min(best.get(name, float("inf")), time.perf_counter() - t)
        # sanity: our file holds exactly plyfile's rows, and reading it back gives the same cloud
        assert np.array_equal(PlyData.read(str(ours))["vertex"].data, arr)
        back = read_ply(ours)
        assert torch.equal(back.sh, cloud.sh) and torch.equal(back.means, cloud.means)
    rows = []
    baselines = {"ply_write": "plyfile_write", "ply_read": "plyfile_read"}
    for name, secs in best.items():
        base = baselines.get(name)
        rows.append({"name": f"{name}_{lab}", "params": dict(params), "seconds": secs, "per_second": n / secs,
                     "baseline": f"{base}_{lab}" if base else None,
                     "ratio": best[base] / secs if base else None})
    return rows


def run(quick: bool = False) -> list[dict]:
    """Entry point for ``dgh bench``: 1M Gaussians at SH degree 3 (quick: 100k, one round)."""
    return bench_ply(100_000, 3, repeats=1) if quick else bench_ply(1_000_000, 3, repeats=3)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--degree", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tmpdir", default=None)
    a = ap.parse_args(argv)
    print(json.dumps({"rows": bench_ply(a.n, a.degree, a.tmpdir, a.repeats)}, indent=2))


if __name__ == "__main__":
    main()
