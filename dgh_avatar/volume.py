"""Regular 3D grids and the volumes defined on them (hair distance volumes, body SDFs).

Convention:
    A :class:`Grid` spans the axis-aligned box ``[min, max]`` (metres) with ``resolution``
    voxels per axis ``(Rx, Ry, Rz)``. Values live at **voxel centres**: the centre of voxel
    ``(i, j, k)`` is ``min + (i + 0.5, j + 0.5, k + 0.5) * size`` with ``size = (max - min) / R``.
    A volume is a numpy array ``[Rx, Ry, Rz]`` (or a torch tensor ``[B, C, Rx, Ry, Rz]``)
    whose index ``[i, j, k]`` is the (x, y, z) voxel: the first array axis is x.

    Normalised coordinates (for ``torch.nn.functional.grid_sample`` with
    ``align_corners=False``) map ``min -> -1`` and ``max -> +1``, so voxel centres sit at
    ``(2 i + 1) / R - 1``, exactly grid_sample's pixel-centre convention. grid_sample reads its
    sampling grid's last axis as ``(x, y, z)`` indexing the tensor's ``(W, H, D)`` axes, i.e. the
    *reversed* tensor axes; since our tensor axes are ``(x, y, z) = (D, H, W)`` the coordinates are
    passed to grid_sample in ``(z, y, x)`` order. :func:`sample_features` does this for you.

    Trilinear sampling clamps to the outermost voxel centres (grid_sample's ``padding_mode="border"``).
    For signed distance volumes ``outside="extrapolate"`` adds the distance from the point to the box
    of voxel centres, which keeps the value an upper bound of a 1-Lipschitz distance outside the box.

Everything here is general (no hair or body specifics) so that the simulator's collider and
Stage I's head-centric volumes share one implementation.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import numba
import numpy as np

from .errors import DGHError

Outside = Literal["clamp", "extrapolate"]


class VolumeError(ValueError, DGHError):
    """Invalid grid or volume (shape mismatch, empty box, ...)."""


@dataclass(frozen=True, eq=False)
class Grid:
    """Axis-aligned voxel grid; see the module docstring for the voxel-centre convention.

    min, max: [3] box corners in metres; resolution: voxels per axis (an int for all three, or
    ``(Rx, Ry, Rz)``). Immutable; equal when bounds and resolution are equal."""

    min: np.ndarray  # [3]
    max: np.ndarray  # [3]
    resolution: int | tuple[int, int, int] = 32

    def __post_init__(self) -> None:
        lo = np.asarray(self.min, np.float64).reshape(3)
        hi = np.asarray(self.max, np.float64).reshape(3)
        res = self.resolution
        res = (int(res),) * 3 if np.isscalar(res) else tuple(int(r) for r in res)
        if len(res) != 3 or min(res) < 1:
            raise VolumeError(f"Grid resolution must be a positive int or 3 positive ints, got {self.resolution!r}")
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or not (hi > lo).all():
            raise VolumeError(f"Grid needs finite bounds with max > min on every axis, got min={lo}, max={hi}")
        object.__setattr__(self, "min", lo)
        object.__setattr__(self, "max", hi)
        object.__setattr__(self, "resolution", res)

    def __eq__(self, other) -> bool:
        if not isinstance(other, Grid):
            return NotImplemented
        return (self.resolution == other.resolution and np.array_equal(self.min, other.min)
                and np.array_equal(self.max, other.max))

    def __hash__(self) -> int:
        return hash((self.resolution, self.min.tobytes(), self.max.tobytes()))

    def __repr__(self) -> str:
        return f"Grid(min={self.min.round(4).tolist()}, max={self.max.round(4).tolist()}, resolution={self.resolution})"

    # ------------------------------------------------------------------ construction
    @classmethod
    def around(cls, points: np.ndarray, resolution: int | tuple[int, int, int] = 32, padding: float = 0.0,
               cubic: bool = False) -> "Grid":
        """Bounding box of ``points [N, 3]`` grown by ``padding`` metres on every side; ``cubic``
        makes all sides equal (centred on the box), so that voxels are cubes for a scalar resolution."""
        p = np.asarray(points, np.float64).reshape(-1, 3)
        if p.shape[0] == 0:
            raise VolumeError("Grid.around needs at least one point")
        lo, hi = p.min(0) - padding, p.max(0) + padding
        if cubic:
            c, half = (lo + hi) / 2, (hi - lo).max() / 2
            lo, hi = c - half, c + half
        hi = np.maximum(hi, lo + 1e-6)
        return cls(lo, hi, resolution)

    @classmethod
    def with_voxel_size(cls, lo: np.ndarray, hi: np.ndarray, voxel_size: float) -> "Grid":
        """Box ``[lo, hi]`` grown (symmetrically) to a whole number of cubic voxels of ``voxel_size``."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        if voxel_size <= 0:
            raise VolumeError("voxel_size must be positive")
        n = np.maximum(np.ceil((hi - lo) / voxel_size - 1e-9), 1).astype(int)
        c = (lo + hi) / 2
        half = n * voxel_size / 2
        return cls(c - half, c + half, tuple(int(v) for v in n))

    # ------------------------------------------------------------------ geometry
    @property
    def shape(self) -> tuple[int, int, int]:
        return self.resolution  # type: ignore[return-value]

    @property
    def size(self) -> np.ndarray:
        """Voxel edge lengths [3]."""
        return (self.max - self.min) / np.asarray(self.resolution, np.float64)

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Voxel-centre coordinates along x, y, z."""
        return tuple(self.min[a] + (np.arange(self.resolution[a]) + 0.5) * self.size[a] for a in range(3))  # type: ignore[return-value]

    def points(self, dtype=np.float32) -> np.ndarray:
        """Voxel centres ``[Rx, Ry, Rz, 3]`` (index [i, j, k] is voxel (x, y, z))."""
        x, y, z = self.axes()
        return np.stack(np.meshgrid(x, y, z, indexing="ij"), -1).astype(dtype)

    def world_to_grid(self, points: np.ndarray) -> np.ndarray:
        """Continuous voxel index ``[..., 3]``: voxel centre (i, j, k) maps to exactly (i, j, k)."""
        return (np.asarray(points, np.float64) - self.min) / self.size - 0.5

    def grid_to_world(self, index: np.ndarray) -> np.ndarray:
        return (np.asarray(index, np.float64) + 0.5) * self.size + self.min

    def world_to_normalized(self, points):
        """Normalised coordinates in [-1, 1] (``min -> -1``, ``max -> 1``), in (x, y, z) order.
        Works on numpy arrays and torch tensors. Reverse the last axis before grid_sample
        (see the module docstring) or use :func:`sample_features`."""
        lo, hi = self.min, self.max
        try:
            import torch

            if isinstance(points, torch.Tensor):
                lo_t = torch.as_tensor(lo, dtype=points.dtype, device=points.device)
                hi_t = torch.as_tensor(hi, dtype=points.dtype, device=points.device)
                return 2.0 * (points - lo_t) / (hi_t - lo_t) - 1.0
        except ImportError:  # pragma: no cover - torch is a dependency
            pass
        return 2.0 * (np.asarray(points, np.float64) - lo) / (hi - lo) - 1.0

    def contains(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points)
        return ((p >= self.min) & (p <= self.max)).all(-1)

    def to_dict(self) -> dict:
        return {"min": self.min.tolist(), "max": self.max.tolist(), "resolution": list(self.resolution)}

    @classmethod
    def from_dict(cls, d: dict) -> "Grid":
        return cls(np.asarray(d["min"]), np.asarray(d["max"]), tuple(d["resolution"]))

    def check_volume(self, volume: np.ndarray, name: str = "volume") -> None:
        if tuple(volume.shape[-3:]) != self.shape:
            raise VolumeError(f"{name} has spatial shape {list(volume.shape[-3:])}, grid expects {list(self.shape)}")


# ---------------------------------------------------------------------- numba kernels
@numba.njit(cache=True, inline="always")
def _trilinear_one(vol, lo, inv_size, p0, p1, p2, extrapolate):
    """Trilinear value and gradient (d value / d world) at one point.

    ``vol`` [Rx, Ry, Rz]; ``lo`` world position of voxel centre (0, 0, 0); ``inv_size`` 1 / voxel size.
    Returns (value, gx, gy, gz). Clamped to the box of voxel centres; with ``extrapolate`` the
    distance to that box is added (and its direction to the gradient)."""
    rx, ry, rz = vol.shape
    u = (p0 - lo[0]) * inv_size[0]
    v = (p1 - lo[1]) * inv_size[1]
    w = (p2 - lo[2]) * inv_size[2]
    # distance outside the box of voxel centres, per axis, in index units
    ou = 0.0
    ov = 0.0
    ow = 0.0
    if u < 0.0:
        ou = u
        u = 0.0
    elif u > rx - 1:
        ou = u - (rx - 1)
        u = rx - 1.0
    if v < 0.0:
        ov = v
        v = 0.0
    elif v > ry - 1:
        ov = v - (ry - 1)
        v = ry - 1.0
    if w < 0.0:
        ow = w
        w = 0.0
    elif w > rz - 1:
        ow = w - (rz - 1)
        w = rz - 1.0
    i = min(int(u), rx - 2) if rx > 1 else 0
    j = min(int(v), ry - 2) if ry > 1 else 0
    k = min(int(w), rz - 2) if rz > 1 else 0
    fu = u - i
    fv = v - j
    fw = w - k
    i1 = min(i + 1, rx - 1)
    j1 = min(j + 1, ry - 1)
    k1 = min(k + 1, rz - 1)
    c000 = vol[i, j, k]
    c100 = vol[i1, j, k]
    c010 = vol[i, j1, k]
    c110 = vol[i1, j1, k]
    c001 = vol[i, j, k1]
    c101 = vol[i1, j, k1]
    c011 = vol[i, j1, k1]
    c111 = vol[i1, j1, k1]
    c00 = c000 + (c100 - c000) * fu
    c10 = c010 + (c110 - c010) * fu
    c01 = c001 + (c101 - c001) * fu
    c11 = c011 + (c111 - c011) * fu
    c0 = c00 + (c10 - c00) * fv
    c1 = c01 + (c11 - c01) * fv
    val = c0 + (c1 - c0) * fw
    # analytic derivatives of the trilinear form (index units), then to world units
    du = ((c100 - c000) * (1 - fv) + (c110 - c010) * fv) * (1 - fw) + ((c101 - c001) * (1 - fv) + (c111 - c011) * fv) * fw
    dv = (c10 - c00) * (1 - fw) + (c11 - c01) * fw
    dw = c1 - c0
    gx = du * inv_size[0]
    gy = dv * inv_size[1]
    gz = dw * inv_size[2]
    if extrapolate and (ou != 0.0 or ov != 0.0 or ow != 0.0):
        ex = ou / inv_size[0]
        ey = ov / inv_size[1]
        ez = ow / inv_size[2]
        d = np.sqrt(ex * ex + ey * ey + ez * ez)
        val += d
        # outside the box the distance term dominates the direction
        gx = ex / d
        gy = ey / d
        gz = ez / d
    return val, gx, gy, gz


@numba.njit(cache=True, parallel=True)
def _trilinear_many(vol, lo, inv_size, pts, extrapolate, out_val, out_grad):
    n = pts.shape[0]
    for q in numba.prange(n):
        val, gx, gy, gz = _trilinear_one(vol, lo, inv_size, pts[q, 0], pts[q, 1], pts[q, 2], extrapolate)
        out_val[q] = val
        out_grad[q, 0] = gx
        out_grad[q, 1] = gy
        out_grad[q, 2] = gz


def _kernel_args(volume: np.ndarray, grid: Grid):
    vol = np.ascontiguousarray(volume, dtype=np.float32)
    grid.check_volume(vol)
    lo = (grid.min + 0.5 * grid.size).astype(np.float64)  # world position of voxel centre (0,0,0)
    inv = (1.0 / grid.size).astype(np.float64)
    return vol, lo, inv


def sample_trilinear(volume: np.ndarray, grid: Grid, points: np.ndarray, gradient: bool = False,
                     outside: Outside = "clamp"):
    """Trilinear interpolation of ``volume [Rx, Ry, Rz]`` at world ``points [..., 3]`` (numba, parallel).

    Returns values ``[...]`` (float32), and with ``gradient=True`` also the spatial gradient
    ``[..., 3]`` of the interpolant (d value / d x in world units; for an SDF, normalise it to get
    the surface normal). ``outside``: ``"clamp"`` (border values) or ``"extrapolate"`` (SDF-style,
    see the module docstring)."""
    if outside not in ("clamp", "extrapolate"):
        raise VolumeError(f"outside must be 'clamp' or 'extrapolate', got {outside!r}")
    vol, lo, inv = _kernel_args(volume, grid)
    p = np.asarray(points, np.float64)
    if p.shape[-1] != 3:
        raise VolumeError(f"points must have shape [..., 3], got {list(p.shape)}")
    flat = np.ascontiguousarray(p.reshape(-1, 3))
    val = np.empty(flat.shape[0], np.float64)
    grad = np.empty((flat.shape[0], 3), np.float64)
    if flat.shape[0]:
        _trilinear_many(vol, lo, inv, flat, outside == "extrapolate", val, grad)
    val = val.astype(np.float32).reshape(p.shape[:-1])
    if gradient:
        return val, grad.astype(np.float32).reshape(p.shape)
    return val


def sample_trilinear_reference(volume: np.ndarray, grid: Grid, points: np.ndarray) -> np.ndarray:
    """Plain numpy trilinear sampling (clamp at the border), kept as the reference for tests."""
    vol = np.asarray(volume, np.float64)
    grid.check_volume(vol)
    idx = grid.world_to_grid(np.asarray(points, np.float64).reshape(-1, 3))
    res = np.asarray(grid.shape)
    idx = np.clip(idx, 0, res - 1)
    i0 = np.minimum(np.floor(idx).astype(int), np.maximum(res - 2, 0))
    f = idx - i0
    i1 = np.minimum(i0 + 1, res - 1)
    out = np.zeros(idx.shape[0])
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                wgt = ((f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
                       * (f[:, 2] if dz else 1 - f[:, 2]))
                ii = (i1 if dx else i0)[:, 0], (i1 if dy else i0)[:, 1], (i1 if dz else i0)[:, 2]
                out += wgt * vol[ii]
    return out.reshape(np.shape(points)[:-1])


def sample_features(volume, grid: Grid, points, padding_mode: Literal["border", "zeros", "reflection"] = "border",
                    mode: Literal["bilinear", "nearest"] = "bilinear"):
    """Trilinear feature lookup with ``torch.nn.functional.grid_sample`` (differentiable).

    volume: Tensor  # [B, C, Rx, Ry, Rz] (index [i, j, k] = voxel (x, y, z))
    points: Tensor  # [B, N, 3] or [N, 3] world coordinates
    returns Tensor  # [B, N, C]

    Uses ``align_corners=False`` so that voxel centres follow :class:`Grid`'s convention; with
    ``padding_mode="border"`` the result equals :func:`sample_trilinear` (``outside="clamp"``)."""
    import torch
    import torch.nn.functional as F

    if volume.dim() != 5:
        raise VolumeError(f"sample_features expects volume [B, C, Rx, Ry, Rz], got {list(volume.shape)}")
    grid.check_volume(volume)
    pts = torch.as_tensor(points, dtype=volume.dtype, device=volume.device)
    if pts.dim() == 2:
        pts = pts.unsqueeze(0).expand(volume.shape[0], -1, -1)
    if pts.dim() != 3 or pts.shape[-1] != 3 or pts.shape[0] != volume.shape[0]:
        raise VolumeError(f"points must be [B, N, 3] (B={volume.shape[0]}) or [N, 3], got {list(pts.shape)}")
    n = grid.world_to_normalized(pts).flip(-1)  # (x, y, z) -> (z, y, x): grid_sample indexes (W, H, D)
    out = F.grid_sample(volume, n[:, :, None, None, :], mode=mode, padding_mode=padding_mode, align_corners=False)
    return out[:, :, :, 0, 0].transpose(1, 2)  # [B, C, N, 1, 1] -> [B, N, C]


def gather_features(pool, frames, grid: Grid, points):
    """:func:`sample_features` (trilinear, ``padding_mode="border"``) into selected volumes of a
    stack, reading only the 8 corner voxels of each point.

    pool: Tensor    # [N, C, Rx, Ry, Rz], any floating dtype (e.g. a float16 cache); not copied
    frames: Tensor  # [B] int64, which volume of the stack each batch row samples
    points: Tensor  # [B, n, 3] world coordinates
    returns Tensor  # [B, n, C] in the points' dtype (float32 for float32 points)

    Equal to ``sample_features(pool[frames].to(points.dtype), grid, points)`` (the tests compare
    them, values and gradients). Why it exists: the decoder stage samples ~100 points from each of
    64 cached frames per step, and converting those frames' whole float16 grids to float32 for
    ``grid_sample`` took ~0.3 s a step on one core, most of the step. Differentiable with
    respect to ``points`` (the interpolation weights); ``pool`` is treated as a constant."""
    import torch

    if pool.dim() != 5:
        raise VolumeError(f"gather_features expects pool [N, C, Rx, Ry, Rz], got {list(pool.shape)}")
    grid.check_volume(pool, "pool")
    if points.dim() != 3 or points.shape[-1] != 3 or frames.shape != points.shape[:1]:
        raise VolumeError(f"points must be [B, n, 3] with frames [B], got points {list(points.shape)}, frames {list(frames.shape)}")
    res = torch.tensor(grid.shape, dtype=points.dtype, device=points.device)
    # grid_sample with align_corners=False: normalised -1 is the outer face of voxel 0 (index -0.5)
    x = ((grid.world_to_normalized(points) + 1.0) * res - 1.0) / 2.0
    x = torch.minimum(x.clamp(min=0.0), res - 1)  # border padding: clamp the sample point
    i0 = torch.minimum(x.detach().floor(), (res - 2).clamp(min=0)).long()
    f = x - i0.to(x.dtype)  # [B, n, 3]
    hi = torch.tensor(grid.shape, device=points.device) - 1
    i1 = torch.minimum(i0 + 1, hi)
    N, C = pool.shape[:2]
    flat = pool.reshape(N, C, -1)
    Ry, Rz = grid.shape[1], grid.shape[2]
    rows = frames.to(torch.long)[:, None]
    out = None
    for dx in (0, 1):
        ix, wx = (i1[..., 0], f[..., 0]) if dx else (i0[..., 0], 1 - f[..., 0])
        for dy in (0, 1):
            iy, wy = (i1[..., 1], f[..., 1]) if dy else (i0[..., 1], 1 - f[..., 1])
            for dz in (0, 1):
                iz, wz = (i1[..., 2], f[..., 2]) if dz else (i0[..., 2], 1 - f[..., 2])
                corner = flat[rows, :, (ix * Ry + iy) * Rz + iz].to(points.dtype)  # [B, n, C]
                term = corner * (wx * wy * wz)[..., None]
                out = term if out is None else out + term
    return out


# ---------------------------------------------------------------------- volumes from geometry
def points_to_distance_volume(points: np.ndarray, grid: Grid, truncation: float | None = None,
                              radius: float = 0.0, workers: int = -1) -> np.ndarray:
    """Distance from every voxel centre to the nearest of ``points [N, 3]``, minus ``radius``
    (the paper's hair "SDF": point cloud -> distance grid). Returns ``[Rx, Ry, Rz]`` float32.

    ``truncation`` (metres) caps the distance (voxels farther than it get ``truncation``), which
    also makes the k-d tree query faster. An empty point set gives the truncation value
    everywhere (or +inf without one)."""
    from scipy.spatial import cKDTree

    p = np.asarray(points, np.float64).reshape(-1, 3)
    cap = np.inf if truncation is None else float(truncation)
    if p.shape[0] == 0:
        return np.full(grid.shape, cap - radius, np.float32)
    if not np.isfinite(p).all():
        raise VolumeError("points_to_distance_volume: points contain NaN or inf")
    tree = cKDTree(p)
    q = grid.points(np.float64).reshape(-1, 3)
    d, _ = tree.query(q, k=1, distance_upper_bound=cap if np.isfinite(cap) else np.inf, workers=workers)
    d = np.minimum(d, cap)
    return (d - radius).astype(np.float32).reshape(grid.shape)


def points_to_distance_volume_reference(points: np.ndarray, grid: Grid) -> np.ndarray:
    """Brute-force version of :func:`points_to_distance_volume` for tests (small inputs only)."""
    q = grid.points(np.float64).reshape(-1, 1, 3)
    p = np.asarray(points, np.float64).reshape(1, -1, 3)
    return np.sqrt(((q - p) ** 2).sum(-1)).min(1).reshape(grid.shape).astype(np.float32)


def mesh_sdf(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, nsamples: int = 3) -> np.ndarray:
    """Signed distance of ``points [..., 3]`` to a watertight triangle mesh (negative inside), with
    open3d's RaycastingScene (the sign comes from a majority vote of ``nsamples`` rays)."""
    import open3d as o3d

    v = np.ascontiguousarray(vertices, np.float32).reshape(-1, 3)
    f = np.ascontiguousarray(faces, np.uint32).reshape(-1, 3)
    if f.shape[0] == 0:
        raise VolumeError("mesh_sdf: mesh has no faces")
    if f.max() >= v.shape[0]:
        raise VolumeError(f"mesh_sdf: face index {int(f.max())} out of range for {v.shape[0]} vertices")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
    p = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
    if nsamples % 2 == 0:
        nsamples += 1
    d = scene.compute_signed_distance(o3d.core.Tensor(p), nsamples=nsamples).numpy()
    return d.reshape(np.shape(points)[:-1]).astype(np.float32)


def mesh_unsigned_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Unsigned distance to a triangle mesh (need not be closed), open3d RaycastingScene."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32).reshape(-1, 3)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32).reshape(-1, 3)))
    p = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
    return scene.compute_distance(o3d.core.Tensor(p)).numpy().reshape(np.shape(points)[:-1]).astype(np.float32)


def mesh_sdf_volume(vertices: np.ndarray, faces: np.ndarray, grid: Grid, nsamples: int = 3) -> np.ndarray:
    """Signed distance volume ``[Rx, Ry, Rz]`` float32 of a watertight mesh at the voxel centres
    (negative inside; open3d RaycastingScene, ~1 s for 128^3 on 2 cores)."""
    return mesh_sdf(vertices, faces, grid.points(np.float32), nsamples=nsamples)


def sdf_function_volume(fn, grid: Grid, chunk: int = 1 << 20) -> np.ndarray:
    """Evaluate any ``fn(points [N, 3]) -> [N]`` at the voxel centres (chunked)."""
    q = grid.points(np.float64).reshape(-1, 3)
    out = np.empty(q.shape[0], np.float32)
    for s in range(0, q.shape[0], chunk):
        out[s:s + chunk] = np.asarray(fn(q[s:s + chunk]), np.float32).reshape(-1)
    return out.reshape(grid.shape)


__all__: Sequence[str] = [
    "Grid",
    "VolumeError",
    "mesh_sdf",
    "mesh_sdf_volume",
    "mesh_unsigned_distance",
    "points_to_distance_volume",
    "points_to_distance_volume_reference",
    "sample_features",
    "sample_trilinear",
    "sample_trilinear_reference",
    "sdf_function_volume",
]
