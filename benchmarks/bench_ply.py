"""PLY read/write speed: dgh_avatar.adapters.ply against plyfile on the same data, measured in the same run.

Rows follow the ``dgh bench`` schema: ``{"name", "params", "seconds", "per_second", "baseline", "ratio"}``.
``seconds`` is the best of ``repeats`` runs; ``per_second`` is Gaussians per second; ``ratio`` is
``baseline seconds / our seconds`` (a speed-up: > 1 means ours is faster), ``None`` on baseline rows.

Run: ``python benchmarks/bench_ply.py [--n 1000000] [--degree 3] [--repeats 3]`` (prints JSON).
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


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def bench_ply(n: int = 1_000_000, degree: int = 3, tmpdir: str | Path | None = None, repeats: int = 3) -> list[dict]:
    """Time our write/read and plyfile's PlyData.write/PlyData.read of the same rows (binary little endian)."""
    cloud = _cloud(n, degree)
    arr = _structured(cloud)
    lab = _label(n)
    params = {"n": n, "sh_degree": degree, "bytes": int(arr.nbytes), "repeats": repeats}
    with tempfile.TemporaryDirectory(dir=tmpdir) as d:
        ours, theirs = Path(d) / "ours.ply", Path(d) / "plyfile.ply"

        def pf_write():
            PlyData([PlyElement.describe(arr, "vertex")]).write(str(theirs))

        def pf_read():
            v = PlyData.read(str(theirs))["vertex"]
            return v.data

        t_w = _best(lambda: write_ply(ours, cloud), repeats)
        t_pw = _best(pf_write, repeats)
        t_r = _best(lambda: read_ply(ours), repeats)
        t_pr = _best(pf_read, repeats)
        # sanity: both files hold the same bytes after the header
        assert np.array_equal(PlyData.read(str(ours))["vertex"].data, arr)
    rows = []
    for op, ours_s, base_s in (("write", t_w, t_pw), ("read", t_r, t_pr)):
        base_name = f"plyfile_{op}_{lab}"
        rows.append({"name": f"ply_{op}_{lab}", "params": dict(params), "seconds": ours_s, "per_second": n / ours_s,
                     "baseline": base_name, "ratio": base_s / ours_s})
        rows.append({"name": base_name, "params": dict(params), "seconds": base_s, "per_second": n / base_s,
                     "baseline": None, "ratio": None})
    return rows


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
