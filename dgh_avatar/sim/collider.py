"""Body collider of the strand simulator: precomputed SDF grids, sampled trilinearly in numba.

Convention:
    The posed body is two rigid parts: the **head part** follows the head pose (a point ``x`` of
    the head moves to ``R (x - pivot) + pivot + t``, see :mod:`dgh_avatar.motion`) and the **torso
    part** stays in the world. The posed SDF is ``min(head_sdf(pose^-1 x), torso_sdf(x))``,
    negative inside. Each part's SDF is stored on its own :class:`~dgh_avatar.volume.Grid` (the
    head grid in the head's canonical frame), computed once (open3d raycasting or any SDF
    function); the simulator samples them per substep with the numba trilinear kernel and never
    calls open3d in the loop. Outside a grid the SDF is extrapolated by the distance to the grid,
    so a grid must enclose its part with some padding (:attr:`BodyCollider.padding`).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numba
import numpy as np

from ..motion import DEFAULT_PIVOT, HeadPose
from ..volume import Grid, mesh_sdf, mesh_unsigned_distance, sdf_function_volume
from .config import SimulationError, open_npz
from .kernels import _body_sdf

SDFFunction = Callable[[np.ndarray], np.ndarray]  # points [N, 3] -> signed distance [N]


@dataclass
class SDFPart:
    volume: np.ndarray  # [Rx, Ry, Rz] float32
    grid: Grid

    def __post_init__(self) -> None:
        self.volume = np.ascontiguousarray(self.volume, np.float32)
        self.grid.check_volume(self.volume, "SDF part")
        if not np.isfinite(self.volume).all():
            raise SimulationError("collider SDF volume has non-finite values")

    def kernel_args(self):
        lo = (self.grid.min + 0.5 * self.grid.size).astype(np.float64)
        return self.volume, lo, (1.0 / self.grid.size).astype(np.float64)


_EMPTY = (np.ones((2, 2, 2), np.float32), np.zeros(3), np.ones(3))


@numba.njit(cache=True, parallel=True)
def _sdf_many(pts, R, T, has_head, hvol, hlo, hinv, has_torso, tvol, tlo, tinv, out_d, out_n, out_part):
    for q in numba.prange(pts.shape[0]):
        d, nx, ny, nz, part = _body_sdf(pts[q, 0], pts[q, 1], pts[q, 2], R, T, has_head, hvol, hlo, hinv,
                                        has_torso, tvol, tlo, tinv, np.inf)
        out_d[q] = d
        out_n[q, 0] = nx
        out_n[q, 1] = ny
        out_n[q, 2] = nz
        out_part[q] = part


def _part_of(volume: np.ndarray, grid: Grid, own: np.ndarray, other: np.ndarray) -> SDFPart:
    """One part of a split SDF grid (see :meth:`BodyCollider.from_grid`): the body SDF, except
    inside the other part's solid, where it is the distance to this part's voxels."""
    from scipy.ndimage import distance_transform_edt

    dist_own = distance_transform_edt(~own, sampling=grid.size.astype(np.float64))  # 0 on own voxels
    d = np.where(other, dist_own, volume)
    return SDFPart(d.astype(np.float32), grid)


def _closed_mesh_sdf(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Signed distance to a closed mesh: the body module's exact kernel when available, else open3d."""
    try:
        from ..body import TriangleMeshSDF
    except ImportError:  # pragma: no cover - body.py ships with the package
        return mesh_sdf(vertices, faces, points)
    return np.asarray(TriangleMeshSDF(vertices, faces).query(points)[0], np.float32)


class BodyCollider:
    """Head part (rigid with the head) + torso part (static), each an SDF grid."""

    def __init__(self, head: SDFPart | None = None, torso: SDFPart | None = None, pivot=DEFAULT_PIVOT) -> None:
        if head is None and torso is None:
            raise SimulationError("BodyCollider needs a head part, a torso part, or both")
        self.head = head
        self.torso = torso
        self.pivot = np.asarray(pivot, np.float64).reshape(3)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_sdf_functions(cls, head_sdf: SDFFunction | None, torso_sdf: SDFFunction | None,
                           head_bounds: tuple[np.ndarray, np.ndarray] | None = None,
                           torso_bounds: tuple[np.ndarray, np.ndarray] | None = None,
                           voxel_size: float = 0.004, pivot=DEFAULT_PIVOT) -> "BodyCollider":
        """From analytic SDFs (canonical frame). Bounds are the boxes the grids cover (include padding)."""
        parts = []
        for fn, b, name in ((head_sdf, head_bounds, "head"), (torso_sdf, torso_bounds, "torso")):
            if fn is None:
                parts.append(None)
                continue
            if b is None:
                raise SimulationError(f"from_sdf_functions: {name}_bounds are needed with a {name} SDF")
            g = Grid.with_voxel_size(b[0], b[1], voxel_size)
            parts.append(SDFPart(sdf_function_volume(fn, g), g))
        return cls(parts[0], parts[1], pivot)

    @classmethod
    def from_grid(cls, volume: np.ndarray, grid: Grid, part: str | None = None, pivot=DEFAULT_PIVOT,
                  head_weights: np.ndarray | None = None) -> "BodyCollider":
        """A voxelized body: one SDF grid (negative inside, metres).

        Without ``head_weights`` the whole grid is one part, static (``part="torso"``, the default)
        or rigid with the head (``part="head"``). With ``head_weights`` (per voxel ``[Rx, Ry, Rz]``
        in [0, 1], e.g. the avatar's skinning weights sampled at the voxel centres) the solid is
        split into a head part (inside voxels with weight > 0.5, moving with the pose about
        ``pivot``) and a torso part (the rest, static), so that a voxelized avatar turns its head
        in the simulator as a mesh body does.

        Split rule (why: keep the grid's sub-voxel surface on the outside): each part keeps the
        body SDF where it owns the solid and outside the body; inside the *other* part's solid it
        takes the distance to its own voxels (positive), so a posed head never drags torso voxels
        along. At the rest pose ``min(head, torso)`` equals ``volume`` exactly.
        """
        sp = SDFPart(volume, grid)
        if head_weights is None:
            part = part or "torso"
            if part == "head":
                return cls(sp, None, pivot)
            if part == "torso":
                return cls(None, sp, pivot)
            raise SimulationError(f"from_grid: part must be 'head' or 'torso', got {part!r}")
        if part is not None:
            raise SimulationError("from_grid: give either part= (one rigid part) or head_weights= (split), not both")
        w = np.asarray(head_weights, np.float64)
        if w.shape != sp.volume.shape:
            raise SimulationError(f"from_grid: head_weights must be one per voxel {list(sp.volume.shape)}, "
                                  f"got {list(w.shape)}")
        if not np.isfinite(w).all():
            raise SimulationError("from_grid: head_weights have non-finite values")
        solid = sp.volume < 0
        head_solid = solid & (w > 0.5)
        torso_solid = solid & ~head_solid
        if not head_solid.any() or not torso_solid.any():
            return cls.from_grid(sp.volume, grid, "head" if head_solid.any() else "torso", pivot)
        return cls(_part_of(sp.volume, grid, head_solid, torso_solid),
                   _part_of(sp.volume, grid, torso_solid, head_solid), pivot)

    @classmethod
    def from_mesh(cls, vertices: np.ndarray, faces: np.ndarray, head_weights: np.ndarray | None = None,
                  pivot=DEFAULT_PIVOT, voxel_size: float = 0.004, torso_voxel_size: float | None = None,
                  padding: float = 0.04) -> "BodyCollider":
        """From a closed triangle mesh (or several closed components) in the canonical pose.

        ``head_weights [V]`` (> 0.5 = head) split it into the head and torso parts; without them the
        whole mesh is one static torso part. A component that is all head or all torso keeps its own
        SDF; a component spanning the neck is split by the nearest part surface inside it (a point
        inside belongs to the part whose surface is nearer), so that at the canonical pose
        ``min(head, torso)`` is exactly the mesh SDF.
        """
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        V = np.asarray(vertices, np.float64).reshape(-1, 3)
        Fc = np.asarray(faces, np.int64).reshape(-1, 3)
        if Fc.shape[0] == 0 or Fc.min() < 0 or Fc.max() >= V.shape[0]:
            raise SimulationError("from_mesh: faces are empty or index missing vertices")
        if head_weights is None:
            is_head_v = np.zeros(V.shape[0], bool)
        else:
            hw = np.asarray(head_weights, np.float64).reshape(-1)
            if hw.shape[0] != V.shape[0]:
                raise SimulationError(f"from_mesh: {hw.shape[0]} head weights for {V.shape[0]} vertices")
            is_head_v = hw > 0.5
        face_head = is_head_v[Fc].mean(1) > 0.5
        tvs = torso_voxel_size or voxel_size * 1.5

        def grid_for(mask_faces: np.ndarray, vs: float) -> Grid | None:
            if not mask_faces.any():
                return None
            pts = V[np.unique(Fc[mask_faces])]
            return Grid.with_voxel_size(pts.min(0) - padding, pts.max(0) + padding, vs)

        head_grid = grid_for(face_head, voxel_size)
        torso_grid = grid_for(~face_head, tvs)
        # connected components of the vertex graph spanned by the face edges
        e = np.concatenate([Fc[:, [0, 1]], Fc[:, [1, 2]]])
        adj = coo_matrix((np.ones(e.shape[0]), (e[:, 0], e[:, 1])), shape=(V.shape[0], V.shape[0]))
        ncomp, vlabel = connected_components(adj, directed=False)
        flabel = vlabel[Fc[:, 0]]

        head_vol = None if head_grid is None else np.full(head_grid.shape, np.inf, np.float32)
        torso_vol = None if torso_grid is None else np.full(torso_grid.shape, np.inf, np.float32)
        for c in range(ncomp):
            fm = flabel == c
            if not fm.any():
                continue
            fc = Fc[fm]
            fh = face_head[fm]
            for grid, vol, want_head in ((head_grid, head_vol, True), (torso_grid, torso_vol, False)):
                if grid is None:
                    continue
                q = grid.points(np.float32).reshape(-1, 3)
                if fh.all() or (~fh).all():
                    if bool(fh.all()) != want_head:
                        continue
                    d = mesh_sdf(V, fc, q)
                else:
                    s_full = mesh_sdf(V, fc, q)
                    d_h = mesh_unsigned_distance(V, fc[fh], q)
                    d_t = mesh_unsigned_distance(V, fc[~fh], q)
                    mine, other = (d_h, d_t) if want_head else (d_t, d_h)
                    inside_mine = (s_full < 0) & (mine <= other)
                    d = np.where(inside_mine, -mine, mine)
                np.minimum(vol.reshape(-1), d.astype(np.float32), out=vol.reshape(-1))
        head = None if head_grid is None else SDFPart(np.minimum(head_vol, 1e3), head_grid)
        torso = None if torso_grid is None else SDFPart(np.minimum(torso_vol, 1e3), torso_grid)
        out = cls(head, torso, pivot)
        out.padding = padding
        return out

    @classmethod
    def from_body(cls, body, voxel_size: float = 0.004, torso_voxel_size: float | None = None,
                  padding: float = 0.04) -> "BodyCollider":
        """From a :class:`dgh_avatar.body.BodyModel`: its closed ``part_meshes()`` (head part, rigid
        with the head; torso part, static) are voxelised once, with the body's exact mesh SDF
        (closest point + pseudo-normal sign); the posed SDF is then the same two-part union as
        ``BodyModel.sdf(points, pose)``. Bodies without part meshes go through :meth:`from_mesh`."""
        pivot = getattr(body, "pivot", DEFAULT_PIVOT)
        if not hasattr(body, "part_meshes"):
            return cls.from_mesh(body.vertices, body.faces, getattr(body, "head_weights", None), pivot,
                                 voxel_size, torso_voxel_size, padding)
        tvs = torso_voxel_size or voxel_size * 1.5
        parts = body.part_meshes()
        out = {}
        for name, vs in (("head", voxel_size), ("torso", tvs)):
            if name not in parts:
                continue
            v, f = parts[name]
            v = np.asarray(v, np.float64)
            g = Grid.with_voxel_size(v.min(0) - padding, v.max(0) + padding, vs)
            out[name] = SDFPart(_closed_mesh_sdf(v, f, g.points(np.float64).reshape(-1, 3)).reshape(g.shape), g)
        col = cls(out.get("head"), out.get("torso"), pivot)
        col.padding = padding
        return col

    padding: float = 0.04

    # ------------------------------------------------------------------ queries
    def kernel_args(self) -> tuple:
        h = self.head.kernel_args() if self.head is not None else _EMPTY
        t = self.torso.kernel_args() if self.torso is not None else _EMPTY
        return (self.head is not None, *h, self.torso is not None, *t)

    def sdf(self, points: np.ndarray, pose: HeadPose | None = None, normals: bool = False):
        """Posed body SDF at world ``points [..., 3]`` -> ``[...]`` (and unit normals ``[..., 3]``)."""
        p = np.asarray(points, np.float64)
        flat = np.ascontiguousarray(p.reshape(-1, 3))
        M = np.eye(4) if pose is None else pose.matrix()
        R = np.ascontiguousarray(M[:3, :3])
        T = np.ascontiguousarray(M[:3, 3])
        d = np.empty(flat.shape[0])
        n = np.empty((flat.shape[0], 3))
        part = np.empty(flat.shape[0], np.int32)
        if flat.shape[0]:
            _sdf_many(flat, R, T, *self.kernel_args(), d, n, part)
        d = d.astype(np.float32).reshape(p.shape[:-1])
        if normals:
            return d, n.astype(np.float32).reshape(p.shape)
        return d

    # ------------------------------------------------------------------ files
    def to_arrays(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {"collider_pivot": self.pivot}
        for name, part in (("head", self.head), ("torso", self.torso)):
            if part is None:
                continue
            out[f"collider_{name}_volume"] = part.volume
            out[f"collider_{name}_min"] = part.grid.min
            out[f"collider_{name}_max"] = part.grid.max
            out[f"collider_{name}_resolution"] = np.asarray(part.grid.shape, np.int64)
        return out

    @classmethod
    def from_arrays(cls, z) -> "BodyCollider":
        parts = {}
        for name in ("head", "torso"):
            if f"collider_{name}_volume" in z:
                g = Grid(np.asarray(z[f"collider_{name}_min"]), np.asarray(z[f"collider_{name}_max"]),
                         tuple(int(r) for r in np.asarray(z[f"collider_{name}_resolution"])))
                parts[name] = SDFPart(np.asarray(z[f"collider_{name}_volume"]), g)
        return cls(parts.get("head"), parts.get("torso"), np.asarray(z["collider_pivot"]))

    def save(self, path: str | os.PathLike) -> None:
        from ..io_utils import atomic_write

        with atomic_write(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **self.to_arrays())

    @classmethod
    def load(cls, path: str | os.PathLike) -> "BodyCollider":
        path = Path(path)
        try:
            with open_npz(path, what="collider npz") as z:
                if "collider_pivot" not in z:
                    raise SimulationError(f"{path}: not a collider npz (no 'collider_pivot')")
                return cls.from_arrays(z)
        except SimulationError:
            raise
        except (OSError, ValueError, KeyError, EOFError) as e:
            raise SimulationError(f"{path}: cannot read collider: {e}") from e

    def __repr__(self) -> str:
        def s(p):
            return "none" if p is None else f"{list(p.grid.shape)} @ {float(p.grid.size.max()) * 1e3:.1f} mm"

        return f"BodyCollider(head={s(self.head)}, torso={s(self.torso)}, pivot={self.pivot.tolist()})"
