"""Hair deformation metrics (paper section 4 and appendix B.3).

Convention:
    Positions are world coordinates in metres, ``pred`` and ``gt`` in correspondence
    (``[..., 3]``, the same point order, e.g. ``[T, S, V, 3]``). Distances are reported **in units
    of the groom's bounding-box diagonal** (``diag``, metres; :func:`bbox_diagonal` of the
    canonical groom), so that numbers compare across grooms (the paper's "normalized subjects").

    * L2 error: mean over points of the Euclidean distance ``|pred - gt|``, divided by ``diag``.
    * Chamfer distance: the mean nearest-neighbour distance from pred to gt and from gt to pred,
      averaged (``0.5 * (a + b)``); **not squared** unless ``squared=True`` (then mean squared
      distances, divided by ``diag**2``). Computed per frame on the point sets (no correspondence).
    * Flow error at step t (appendix B.3): ``mean_i |(P_i^{t+1} - P_i^t) - (G_i^{t+1} - G_i^t)|``,
      divided by ``diag``; :func:`flow_error_per_step` returns it for t = 0 .. T-2.
    * Penetration: share of hair points with body SDF < 0 (inside the body), a fraction in [0, 1].
"""
from __future__ import annotations

from typing import Callable

import numpy as np

UNITS = {
    "l2": "mean per-point Euclidean distance / groom bounding-box diagonal",
    "chamfer": "0.5 * (mean NN distance pred->gt + gt->pred), not squared, / groom bounding-box diagonal",
    "flow": "mean over frames of mean_i |(P^{t+1}-P^t) - (G^{t+1}-G^t)| / groom bounding-box diagonal",
    "penetration": "share of hair points with body SDF < 0 (fraction of points)",
}


def _check_pair(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p, g = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if p.shape != g.shape or p.shape[-1] != 3:
        raise ValueError(f"pred and gt must have the same shape [..., 3], got {list(p.shape)} and {list(g.shape)}")
    return p, g


def _check_diag(diag: float) -> float:
    diag = float(diag)
    if not (np.isfinite(diag) and diag > 0):
        raise ValueError(f"diag must be a positive length, got {diag}")
    return diag


def bbox_diagonal(points: np.ndarray) -> float:
    """Length of the axis-aligned bounding-box diagonal of ``points [..., 3]`` (metres)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if p.shape[0] == 0:
        raise ValueError("bbox_diagonal of an empty point set")
    return float(np.linalg.norm(p.max(0) - p.min(0)))


def l2_error(pred: np.ndarray, gt: np.ndarray, diag: float = 1.0) -> float:
    """Mean per-point Euclidean distance / diag."""
    p, g = _check_pair(pred, gt)
    return float(np.linalg.norm(p - g, axis=-1).mean() / _check_diag(diag))


def chamfer_distance(a: np.ndarray, b: np.ndarray, diag: float = 1.0, squared: bool = False) -> float:
    """Symmetric Chamfer distance of point sets ``a [N, 3]`` and ``b [M, 3]`` (see module docstring)."""
    from scipy.spatial import cKDTree

    a = np.asarray(a, np.float64).reshape(-1, 3)
    b = np.asarray(b, np.float64).reshape(-1, 3)
    if a.shape[0] == 0 or b.shape[0] == 0:
        raise ValueError("chamfer_distance of an empty point set")
    da, _ = cKDTree(b).query(a, k=1)
    db, _ = cKDTree(a).query(b, k=1)
    diag = _check_diag(diag)
    if squared:
        return float(0.5 * ((da ** 2).mean() + (db ** 2).mean()) / diag ** 2)
    return float(0.5 * (da.mean() + db.mean()) / diag)


def chamfer_distance_reference(a: np.ndarray, b: np.ndarray, diag: float = 1.0, squared: bool = False) -> float:
    """Brute-force Chamfer distance (small inputs; the reference for tests)."""
    a = np.asarray(a, np.float64).reshape(-1, 3)
    b = np.asarray(b, np.float64).reshape(-1, 3)
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    if squared:
        return float(0.5 * ((d.min(1) ** 2).mean() + (d.min(0) ** 2).mean()) / diag ** 2)
    return float(0.5 * (d.min(1).mean() + d.min(0).mean()) / diag)


def chamfer_sequence(pred: np.ndarray, gt: np.ndarray, diag: float = 1.0, squared: bool = False) -> np.ndarray:
    """Per-frame Chamfer distance of ``[T, ..., 3]`` sequences -> [T]."""
    p, g = _check_pair(pred, gt)
    return np.array([chamfer_distance(p[t], g[t], diag, squared) for t in range(p.shape[0])])


def l2_per_frame(pred: np.ndarray, gt: np.ndarray, diag: float = 1.0) -> np.ndarray:
    """[T, ..., 3] -> [T] mean per-point distance per frame / diag."""
    p, g = _check_pair(pred, gt)
    d = np.linalg.norm(p - g, axis=-1)
    return d.reshape(d.shape[0], -1).mean(1) / _check_diag(diag)


def flow_error_per_step(pred: np.ndarray, gt: np.ndarray, diag: float = 1.0) -> np.ndarray:
    """[T, ..., 3] sequences -> [T-1]: ``f_t = mean_i |(P^{t+1}_i - P^t_i) - (G^{t+1}_i - G^t_i)| / diag``."""
    p, g = _check_pair(pred, gt)
    if p.shape[0] < 2:
        raise ValueError("flow error needs at least 2 frames")
    e = np.linalg.norm(np.diff(p, axis=0) - np.diff(g, axis=0), axis=-1)
    return e.reshape(e.shape[0], -1).mean(1) / _check_diag(diag)


def flow_error(pred: np.ndarray, gt: np.ndarray, diag: float = 1.0) -> float:
    return float(flow_error_per_step(pred, gt, diag).mean())


def penetration_rate(points: np.ndarray, sdf: Callable[[np.ndarray], np.ndarray] | np.ndarray) -> float:
    """Share of ``points [..., 3]`` with body SDF < 0; ``sdf`` is a function of points [N, 3] or precomputed values."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if p.shape[0] == 0:
        raise ValueError("penetration_rate of an empty point set")
    d = np.asarray(sdf(p) if callable(sdf) else sdf, np.float64).reshape(-1)
    if d.shape[0] != p.shape[0]:
        raise ValueError(f"{d.shape[0]} SDF values for {p.shape[0]} points")
    return float((d < 0).mean())
