"""Gaussians -> body solid -> signed distance volume and head/torso collider (no mesh).

Convention:
    Signed distance volumes are float32 ``[Rx, Ry, Rz]`` on a :class:`dgh_avatar.volume.Grid`
    (values at voxel centres, first axis x), metres, **negative inside**, built from the Gaussians
    alone, see :func:`voxelize`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal, NamedTuple, Sequence

import numba
import numpy as np

from dgh_avatar.gaussians import GaussianCloud
from dgh_avatar.volume import Grid, sample_trilinear

from .avatar_frames import AvatarError, check_cloud
from .avatar_pivot import find_head_pivot
from .avatar_weights import HEAD_WEIGHT_KEY, head_weights


@dataclass
class VoxelizeSettings:
    """How Gaussians become occupancy (see :func:`voxelize`).

    threshold: occupied where the summed opacity-weighted Gaussian footprints reach it (0.5: a
        point is covered when the splats there would stop half of the light).
    smoothing: the footprints are blurred by a Gaussian of ``smoothing * voxel`` std, so thin
        (flat) splats cannot fall between voxel centres.
    min_opacity: Gaussians below this opacity are ignored (floaters, transparent fringe).
    max_radius: footprint cut at 3 sigma, at most this many voxels (huge splats are floaters).
    closing: binary closing iterations before filling (closes pinholes between splats).
    cap: fill the lowest and highest occupied horizontal slices (2-D) before the 3-D fill, which
        closes a cropped body's open cut (y is up in the canonical frame).
    votes: a voxel is also inside when rays along at least this many of the 6 axis directions
        hit the shell (7 disables). The 3-D hole filling alone leaks through any gap in the shell
        (sparse splats); the vote does not, and 5 of 6 still holds under an open cut. Outside
        points in deep concavities (ear canal, mouth) count as inside: harmless for collisions.
    offset: ``"median"`` moves the zero level so that the median signed distance at the opaque
        splat centres (opacity >= 0.5) is 0 (the splats sit on the skin; the occupied shell
        around them is thicker); a number is an explicit shift in metres; 0 disables.
    padding_voxels: empty voxels around the Gaussians' bounds (for automatic grids).
    """

    threshold: float = 0.5
    smoothing: float = 0.5
    min_opacity: float = 0.05
    max_radius: int = 8
    closing: int = 1
    cap: bool = True
    offset: Literal["median"] | float = "median"
    padding_voxels: int = 5
    votes: int = 5


@numba.njit(cache=True, parallel=True)
def _splat_kernel(means, icov, amp, rad, lo, inv_h, out):  # pragma: no cover - compiled
    # parallel over slabs of x: every thread owns its voxels (no write races); each slab visits
    # the Gaussians whose 3-sigma box overlaps it
    rx, ry, rz = out.shape
    slab = 4
    nslab = (rx + slab - 1) // slab
    for sb in numba.prange(nslab):
        xa = sb * slab
        xb = min(xa + slab, rx) - 1
        for g in range(means.shape[0]):
            cx = (means[g, 0] - lo[0]) * inv_h[0]
            i0 = max(int(np.ceil(cx - rad[g, 0])), xa)
            i1 = min(int(np.floor(cx + rad[g, 0])), xb)
            if i1 < i0:
                continue
            cy = (means[g, 1] - lo[1]) * inv_h[1]
            cz = (means[g, 2] - lo[2]) * inv_h[2]
            j0 = max(int(np.ceil(cy - rad[g, 1])), 0)
            j1 = min(int(np.floor(cy + rad[g, 1])), ry - 1)
            k0 = max(int(np.ceil(cz - rad[g, 2])), 0)
            k1 = min(int(np.floor(cz + rad[g, 2])), rz - 1)
            a = icov[g]
            for i in range(i0, i1 + 1):
                dx = (i - cx) / inv_h[0]
                for j in range(j0, j1 + 1):
                    dy = (j - cy) / inv_h[1]
                    for k in range(k0, k1 + 1):
                        dz = (k - cz) / inv_h[2]
                        m = (a[0, 0] * dx * dx + a[1, 1] * dy * dy + a[2, 2] * dz * dz
                             + 2.0 * (a[0, 1] * dx * dy + a[0, 2] * dx * dz + a[1, 2] * dy * dz))
                        out[i, j, k] += amp[g] * np.exp(-0.5 * m)


def _footprints(cloud: GaussianCloud, grid: Grid, settings: VoxelizeSettings):
    o = cloud.opacities().detach().cpu().numpy().astype(np.float64)
    keep = o >= settings.min_opacity
    cov = cloud.covariances().detach().cpu().numpy().astype(np.float64)[keep]
    means = cloud.means.detach().cpu().numpy().astype(np.float64)[keep]
    h = grid.size
    cov_eff = cov + (settings.smoothing * float(h.min())) ** 2 * np.eye(3)
    icov = np.linalg.inv(cov_eff)
    sd = np.sqrt(np.diagonal(cov_eff, axis1=1, axis2=2))  # [M, 3] marginal std per axis
    rad = np.minimum(3.0 * sd / h, settings.max_radius)
    # voxel-centre index coordinates: centre (i, j, k) sits at min + (i + 0.5) h
    lo = grid.min + 0.5 * h
    return (np.ascontiguousarray(means), np.ascontiguousarray(icov), np.ascontiguousarray(o[keep]),
            np.ascontiguousarray(rad), lo, 1.0 / h)


def splat_density(cloud: GaussianCloud, grid: Grid, settings: VoxelizeSettings | None = None) -> np.ndarray:
    """Opacity-weighted Gaussian footprints summed at the voxel centres, float32 ``[Rx, Ry, Rz]``:
    ``sum_i o_i exp(-d^T (S_i + s^2 I)^-1 d / 2)`` over the Gaussians with ``o_i >= min_opacity``,
    each cut to its 3-sigma box (at most ``max_radius`` voxels); numba kernel, parallel over x slabs."""
    st = settings or VoxelizeSettings()
    out = np.zeros(grid.shape, np.float64)
    args = _footprints(cloud, grid, st)
    if len(args[0]):
        _splat_kernel(*args, out)
    return out.astype(np.float32)


def splat_density_reference(cloud: GaussianCloud, grid: Grid, settings: VoxelizeSettings | None = None) -> np.ndarray:
    """Plain numpy :func:`splat_density` (every Gaussian against every voxel), for tests on small inputs."""
    st = settings or VoxelizeSettings()
    means, icov, amp, rad, lo, inv_h = _footprints(cloud, grid, st)
    idx = np.stack(np.meshgrid(*[np.arange(r) for r in grid.shape], indexing="ij"), -1).reshape(-1, 3)
    out = np.zeros(idx.shape[0])
    for g in range(len(means)):
        cidx = (means[g] - lo) * inv_h
        inbox = (np.abs(idx - cidx) <= rad[g] + 1e-12).all(1)  # the kernel's ceil/floor box
        d = (idx - cidx) / inv_h
        m = np.einsum("ni,ij,nj->n", d, icov[g], d)
        out += np.where(inbox, amp[g] * np.exp(-0.5 * m), 0.0)
    return out.reshape(grid.shape).astype(np.float32)


def _fill_solid(shell: np.ndarray, settings: VoxelizeSettings) -> np.ndarray:
    from scipy import ndimage

    occ = shell
    if settings.closing > 0:
        occ = ndimage.binary_closing(occ, ndimage.generate_binary_structure(3, 1), iterations=settings.closing)
    occ = occ | shell
    if settings.cap:
        ys = np.nonzero(occ.any((0, 2)))[0]
        if len(ys):
            occ = occ.copy()
            for j in {int(ys.min()), int(ys.max())}:
                occ[:, j, :] = ndimage.binary_fill_holes(occ[:, j, :])
    solid = ndimage.binary_fill_holes(occ)
    if settings.votes <= 6:
        solid |= _blocked_directions(occ) >= settings.votes
        solid = ndimage.binary_fill_holes(solid)
    return solid


def _blocked_directions(occ: np.ndarray) -> np.ndarray:
    """For every voxel, in how many of the 6 axis directions a ray meets an occupied voxel (0..6)."""
    votes = np.zeros(occ.shape, np.uint8)
    for ax in range(3):
        votes += np.logical_or.accumulate(occ, axis=ax)
        votes += np.flip(np.logical_or.accumulate(np.flip(occ, ax), axis=ax), ax)
    return votes


def _signed_distance(inside: np.ndarray, grid: Grid) -> np.ndarray:
    """Signed EDT of a voxel mask in metres (negative inside), the surface half a voxel outside the
    outermost inside voxel centres."""
    from scipy import ndimage

    h = grid.size
    half = 0.5 * float(h.min())
    if not inside.any():
        raise AvatarError("voxelize: no voxel is occupied (lower VoxelizeSettings.threshold or check the scale)")
    if inside.all():
        raise AvatarError("voxelize: every voxel is occupied (the grid is inside the body; enlarge it)")
    d_out = ndimage.distance_transform_edt(~inside, sampling=h)
    d_in = ndimage.distance_transform_edt(inside, sampling=h)
    return np.where(inside, -(d_in - half), d_out - half).astype(np.float32)


def auto_grid(cloud: GaussianCloud, voxel_size: float | None = None, resolution: int | None = None,
              padding_voxels: int = 5, max_voxels: int = 64_000_000, min_opacity: float = 0.05) -> Grid:
    """Cubic-voxel grid around the Gaussians (opacity >= ``min_opacity``) with padding.

    The box is robust to stray floaters: per axis the 0.2 / 99.8 % quantiles of the means, grown
    by 5 % of their span, never beyond the extreme means (Gaussians outside the grid are ignored).
    ``voxel_size`` in the cloud's units, or ``resolution`` = voxels along the longest side
    (default 128)."""
    m = cloud.means.detach().cpu().numpy().astype(np.float64)
    o = cloud.opacities().detach().cpu().numpy()
    if (o >= min_opacity).sum() > 0:
        m = m[o >= min_opacity]
    q_lo, q_hi = np.quantile(m, [0.002, 0.998], axis=0)
    grow = 0.05 * (q_hi - q_lo)
    lo, hi = np.maximum(m.min(0), q_lo - grow), np.minimum(m.max(0), q_hi + grow)
    ext = float((hi - lo).max())
    if ext <= 0:
        raise AvatarError("voxelize: the Gaussians span no volume")
    if voxel_size is None:
        res = 128 if resolution is None else int(resolution)
        if res <= 2 * padding_voxels + 2:
            raise AvatarError(f"voxelize: resolution {res} is too small (needs > {2 * padding_voxels + 2})")
        voxel_size = ext / (res - 2 * padding_voxels)
    elif resolution is not None:
        raise AvatarError("voxelize: give voxel_size or resolution, not both")
    if not voxel_size > 0:
        raise AvatarError(f"voxelize: voxel_size must be positive, got {voxel_size}")
    pad = padding_voxels * voxel_size
    g = Grid.with_voxel_size(lo - pad, hi + pad, voxel_size)
    n = int(np.prod(g.shape))
    if n > max_voxels:
        raise AvatarError(f"voxelize: {list(g.shape)} = {n} voxels is too many (max {max_voxels}); "
                          f"use a larger voxel_size (now {voxel_size:.4g}) or check the scale")
    return g


class _Solid(NamedTuple):
    solid: np.ndarray
    offset: float
    stats: dict


def _solid(cloud: GaussianCloud, grid: Grid, st: VoxelizeSettings) -> _Solid:
    t0 = time.perf_counter()
    dens = splat_density(cloud, grid, st)
    t1 = time.perf_counter()
    shell = dens >= st.threshold
    solid = _fill_solid(shell, st)
    t2 = time.perf_counter()
    stats = {"splat_seconds": t1 - t0, "fill_seconds": t2 - t1, "shell_voxels": int(shell.sum()),
             "solid_voxels": int(solid.sum()), "filled_share": float(1 - shell.sum() / max(solid.sum(), 1))}
    return _Solid(solid, 0.0, stats)


def _median_offset(sdf: np.ndarray, grid: Grid, cloud: GaussianCloud) -> float:
    m = cloud.means.detach().cpu().numpy()
    o = cloud.opacities().detach().cpu().numpy()
    sel = (o >= 0.5) & grid.contains(m)
    if sel.sum() < 10:
        return 0.0
    v = sample_trilinear(sdf, grid, m[sel])
    # bounded: the shell is at most a few voxels thick; a larger value means interior splats
    h = float(grid.size.min())
    return float(np.clip(np.median(v), -3 * h, h))


def voxelize(cloud: GaussianCloud, grid: Grid | None = None, voxel_size: float | None = None,
             resolution: int | None = None, settings: VoxelizeSettings | None = None,
             return_stats: bool = False):
    """Signed distance volume of a Gaussian avatar from its Gaussians (no mesh).

    1. opacity-weighted Gaussian density at the voxel centres (:func:`splat_density`, footprints
       blurred by half a voxel);
    2. occupancy = density >= ``threshold`` (0.5): a shell around the splatted surface;
    3. pinholes closed (binary closing), the cut slices of a cropped body capped, interior filled
       (``scipy.ndimage.binary_fill_holes``);
    4. signed distance by ``scipy.ndimage.distance_transform_edt`` both ways (metres, negative
       inside), then shifted so the zero level passes through the opaque splat centres
       (``offset="median"``, see :class:`VoxelizeSettings`).

    ``grid`` (a :class:`Grid`), else an automatic cubic grid of ``voxel_size`` (cloud units) or
    ``resolution`` voxels along the longest side (default 128), padded. Returns ``(volume
    [Rx, Ry, Rz] float32, grid)`` (and a stats dict with ``return_stats``).
    """
    check_cloud(cloud)
    st = settings or VoxelizeSettings()
    t0 = time.perf_counter()
    if grid is None:
        grid = auto_grid(cloud, voxel_size, resolution, st.padding_voxels, min_opacity=st.min_opacity)
    elif voxel_size is not None or resolution is not None:
        raise AvatarError("voxelize: give a grid or voxel_size/resolution, not both")
    s = _solid(cloud, grid, st)
    raw = _signed_distance(s.solid, grid)
    off = _median_offset(raw, grid, cloud) if st.offset == "median" else float(st.offset)
    sdf = (raw - off).astype(np.float32)
    stats = dict(s.stats, offset=off, seconds=time.perf_counter() - t0, grid=grid.to_dict(),
                 voxel_size=float(grid.size.min()))
    if return_stats == "internal":
        return sdf, grid, stats, (s.solid, raw, off)
    return (sdf, grid, stats) if return_stats else (sdf, grid)


def avatar_collider(cloud: GaussianCloud, pivot: Sequence[float] | None = None, voxel_size: float = 0.006,
                    settings: VoxelizeSettings | None = None, grid: Grid | None = None):
    """A :class:`dgh_avatar.sim.collider.BodyCollider` from a canonical avatar cloud.

    The body solid of :func:`voxelize` is split in two: each inside voxel goes to the part of its
    nearest Gaussian (head where ``extras["head_weight"] > 0.5``, computed with
    :func:`head_weights` from ``pivot`` when missing); each part gets its own signed distance (same
    zero-level shift as the whole body). The head part moves with the pose about ``pivot``, the
    torso part stays: ready for the simulator and for Stage I (``sdf(points, pose)``).
    """
    check_cloud(cloud)
    pv = find_head_pivot(cloud, pivot)
    st = settings or VoxelizeSettings()
    if grid is None:
        grid = auto_grid(cloud, voxel_size, None, st.padding_voxels, min_opacity=st.min_opacity)
    s = _solid(cloud, grid, st)
    w = cloud.extras.get(HEAD_WEIGHT_KEY)
    w = head_weights(cloud, pv, solid=s.solid, grid=grid) if w is None else np.asarray(w, np.float64)
    full = _signed_distance(s.solid, grid)
    off = _median_offset(full, grid, cloud) if st.offset == "median" else float(st.offset)
    return _collider_from_solid(cloud, pv, w, grid, s.solid, full, off)


def _collider_from_solid(cloud: GaussianCloud, pv: np.ndarray, w: np.ndarray, grid: Grid, solid: np.ndarray,
                         full: np.ndarray, off: float):
    from scipy.spatial import cKDTree

    from dgh_avatar.sim.collider import BodyCollider, SDFPart

    is_head_g = w > 0.5
    if is_head_g.all() or not is_head_g.any():
        part = "head" if is_head_g.all() else "torso"
        return BodyCollider.from_grid(full - off, grid, part, pv)
    m = cloud.means.detach().cpu().numpy()
    inside = np.nonzero(solid.reshape(-1))[0]
    _, nn = cKDTree(m).query(grid.points(np.float64).reshape(-1, 3)[inside], workers=-1)
    head_mask = np.zeros(solid.size, bool)
    head_mask[inside[is_head_g[nn]]] = True
    head_mask = head_mask.reshape(solid.shape)
    torso_mask = solid & ~head_mask
    parts = []
    for mask in (head_mask, torso_mask):
        parts.append(SDFPart(_signed_distance(mask, grid) - off, grid) if mask.any() else None)
    return BodyCollider(parts[0], parts[1], pv)




def body_solid(cloud: GaussianCloud, voxel_size: float = 0.006,
               settings: VoxelizeSettings | None = None) -> tuple[np.ndarray, Grid]:
    """The filled body ``solid [Rx, Ry, Rz]`` (bool) of :func:`voxelize` on an automatic grid."""
    check_cloud(cloud)
    st = settings or VoxelizeSettings()
    grid = auto_grid(cloud, voxel_size, None, st.padding_voxels, min_opacity=st.min_opacity)
    return _solid(cloud, grid, st).solid, grid
