"""Head-centric volumes of Stage I: the grid, hair distance volumes and posed-body SDF volumes.

Convention:
    One fixed world-space cube (a :class:`~dgh_avatar.volume.Grid`, metres, y up) per trained
    model, chosen from the training data so that it holds the head pivot and every hair position
    of every training frame, grown by ``padding`` times its edge on each side. The body does not
    move with the grid: the torso stays in the world and the head part moves with the pose, which
    is what the pose volume V_pose shows the network.

    Hair volume = unsigned distance from each voxel centre to the nearest hair point (the paper's
    hair "SDF", appendix A.1), capped at the network's truncation distance (the U-Nets clamp there
    anyway, and the cap makes the k-d tree query a narrow-band one). Body volume = signed distance
    to the posed body (negative inside), from its ``collider``: any object with ``sdf(points [N, 3],
    pose) -> [N]`` (:class:`dgh_avatar.sim.BodyCollider`, :class:`dgh_avatar.body.BodyModel`) or a
    callable with that signature.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Protocol, Union

import numba
import numpy as np

from ..deprecation import renamed_keyword
from ..motion import HeadPose
from ..volume import Grid, points_to_distance_volume


class BodySDF(Protocol):
    def sdf(self, points: np.ndarray, pose: HeadPose | None = None) -> np.ndarray: ...


BodyLike = Union[BodySDF, Callable[[np.ndarray, HeadPose], np.ndarray]]


def head_grid(points: np.ndarray, pivot: np.ndarray, resolution: int, padding: float = 0.05) -> Grid:
    """Cube holding ``points [..., 3]`` and ``pivot``, grown by ``padding`` times its edge."""
    p = np.concatenate([np.asarray(points, np.float64).reshape(-1, 3), np.asarray(pivot, np.float64).reshape(1, 3)])
    if not np.isfinite(p).all():
        raise ValueError("head_grid: points contain NaN or inf")
    lo, hi = p.min(0), p.max(0)
    c, half = (lo + hi) / 2, (hi - lo).max() / 2
    half = half * (1 + 2 * padding) + 1e-6
    return Grid(c - half, c + half, int(resolution))


def voxel_size(grid: Grid) -> float:
    return float(np.max(grid.size))


@numba.njit(cache=True, parallel=True)
def _band_distance(cell_start, cell_count, pts, lo, size, edt, band, trunc, out):
    R0, R1, R2 = edt.shape
    h2 = 1.7320508075688772  # twice the half-diagonal of a cube voxel, in voxel units
    for flat in numba.prange(R0 * R1 * R2):
        i = flat // (R1 * R2)
        j = (flat // R2) % R1
        k = flat % R2
        e = edt[i, j, k]
        if e > band:
            out[i, j, k] = min(e * size[0], trunc)
            continue
        reach = e + h2
        r = int(math.ceil(reach))
        cx = lo[0] + (i + 0.5) * size[0]
        cy = lo[1] + (j + 0.5) * size[1]
        cz = lo[2] + (k + 0.5) * size[2]
        best = 1e30
        for ii in range(max(i - r, 0), min(i + r + 1, R0)):
            di = ii - i
            for jj in range(max(j - r, 0), min(j + r + 1, R1)):
                dj = jj - j
                for kk in range(max(k - r, 0), min(k + r + 1, R2)):
                    dk = kk - k
                    if di * di + dj * dj + dk * dk > reach * reach:
                        continue
                    c = (ii * R1 + jj) * R2 + kk
                    for q in range(cell_start[c], cell_start[c] + cell_count[c]):
                        dx = pts[q, 0] - cx
                        dy = pts[q, 1] - cy
                        dz = pts[q, 2] - cz
                        d2 = dx * dx + dy * dy + dz * dz
                        if d2 < best:
                            best = d2
        out[i, j, k] = min(math.sqrt(best), trunc)


def hair_distance_volume(points: np.ndarray, grid: Grid, truncation: float, band_voxels: float = 1.5,
                         exact: bool = False) -> np.ndarray:
    """[R, R, R] float32 distance (metres) to the nearest of ``points [..., 3]``, capped at ``truncation``.

    Exact within ``band_voxels`` voxels of the hair (a cell-list search, numba), and beyond it the
    Euclidean distance transform's distance to the nearest occupied voxel centre (error below half
    a voxel diagonal, where the U-Nets see clamped, smooth values anyway). About 20x faster than
    a k-d tree query of every voxel at 64^3; ``exact=True`` uses
    :func:`dgh_avatar.volume.points_to_distance_volume` instead. Points outside the grid count
    as if they were in the nearest border voxel for the search (their distances stay exact only
    in the band)."""
    from scipy.ndimage import distance_transform_edt

    p = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3))
    if exact:
        return points_to_distance_volume(p, grid, truncation=truncation)
    if p.shape[0] == 0:
        return np.full(grid.shape, truncation, np.float32)
    if not np.isfinite(p).all():
        raise ValueError("hair_distance_volume: points contain NaN or inf")
    shape = np.asarray(grid.shape)
    if not np.allclose(grid.size, grid.size[0], rtol=1e-6):
        return points_to_distance_volume(p, grid, truncation=truncation)  # the band bound assumes cube voxels
    cell = np.clip(np.floor((p - grid.min) / grid.size).astype(np.int64), 0, shape - 1)
    lin = (cell[:, 0] * shape[1] + cell[:, 1]) * shape[2] + cell[:, 2]
    order = np.argsort(lin, kind="stable")
    count = np.bincount(lin, minlength=int(shape.prod())).astype(np.int64)
    start = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    occ = (count > 0).reshape(grid.shape)
    edt = distance_transform_edt(~occ).astype(np.float64)
    out = np.empty(grid.shape, np.float64)
    _band_distance(start, count, p[order], grid.min.astype(np.float64), grid.size.astype(np.float64), edt,
                   float(band_voxels), float(truncation), out)
    return out.astype(np.float32)


@renamed_keyword("body", "collider")
def body_sdf(collider: BodyLike, points: np.ndarray, pose: HeadPose | None) -> np.ndarray:
    """Posed body SDF of ``collider`` at ``points [..., 3]`` -> [...] float32 (negative inside)."""
    p = np.asarray(points, np.float64)
    flat = p.reshape(-1, 3)
    if hasattr(collider, "sdf"):  # a duck-typed input (an object or a plain function), not a layer
        d = collider.sdf(flat, pose)
    elif callable(collider):
        d = collider(flat, pose)
    else:
        raise TypeError(f"collider must have sdf(points, pose) or be a callable, got {type(collider).__name__}")
    return np.asarray(d, np.float32).reshape(p.shape[:-1])


@renamed_keyword("body", "collider")
def body_sdf_volume(collider: BodyLike, grid: Grid, pose: HeadPose | None) -> np.ndarray:
    """[R, R, R] float32 posed-body SDF of ``collider`` at the voxel centres."""
    return body_sdf(collider, grid.points(np.float64), pose)


def describe_body(collider: Any) -> str:
    """A short name of a collider for checkpoint metadata (its class, or a function's name)."""
    if not callable(collider) or hasattr(collider, "sdf"):
        return type(collider).__name__
    return getattr(collider, "__name__", "sdf function")
