"""Upper-body proxy: a closed triangle mesh with head skinning weights, posed by head poses, with a
signed distance function (SDF) for collisions and for the pose volume ``V_pose`` of Stage I.

Convention:
    Metres, right-handed, y up, the avatar faces +z, canonical (rest) pose. The head pivots about
    the neck joint ``pivot`` (:data:`dgh_avatar.motion.DEFAULT_PIVOT` for the toy avatar). A head
    pose moves a head point ``x`` to ``R (x - pivot) + pivot + t`` (:meth:`HeadPose.apply`; the
    pose's own pivot is used). ``head_weights [V]`` is the skinning weight of the head: 1 on the head
    and upper neck, 0 on the torso, smooth across a band around the neck joint; a posed vertex is the
    linear blend ``w * pose(x) + (1 - w) * x`` (two-bone linear blend skinning, torso bone = identity).

    Signed distances are negative inside the body. The mesh must be closed (watertight) and
    consistently oriented, normals outward. SDF grids sample voxel *centres*: for a box
    ``[grid_min, grid_max]`` split into ``R`` voxels per axis, voxel ``[i, j, k]`` holds the SDF at
    ``grid_min + (i + 0.5, j + 0.5, k + 0.5) * (grid_max - grid_min) / R``; the first array axis is
    x, then y, then z (the same convention as :class:`dgh_avatar.volume.Grid`).

Posed SDF (an approximation, exact away from the neck blend band):
    The LBS-posed mesh is not rigid, so its SDF is not a transformed canonical SDF. We use the union
    of two rigid closed parts instead: the *head part* (faces whose mean head weight is at least
    ``head_part_min_weight``) moves rigidly with the head and is queried in the head frame
    (``pose^-1 x``); the *torso part* (mean weight at most ``torso_part_max_weight``) stays in the
    world. ``sdf(x, pose) = min(sdf_head(pose^-1 x), sdf_torso(x))``. Each part is closed by capping
    its cut (a fan from the centroid of each boundary loop), so each has a true SDF. The parts
    overlap over the neck band (default weights 0.05 .. 0.95, not a single cut at 0.5), so that at
    the canonical pose their union is exactly the mesh, values outside the body are exact, and the
    caps lie inside the other part and do not create false surfaces near the neck. Posed, the value
    outside is the exact distance to (moved head part) union (torso part); the only difference from
    the LBS mesh is inside the neck band, where the rigid neck stub of the head part and the static
    neck of the torso part stand in for the blended neck. Inside, depth is exact to within the
    overlap half-height of a cap (a few cm in the neck), which collision handling never reaches.

Distance computation: exact closest points on the triangles (BVH + numba by default, open3d or a numpy
    reference on request), signed by angle-weighted pseudo-normals; see :mod:`dgh_avatar.mesh_sdf`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal  # noqa: F401  (re-exported as before the split)

import numba  # noqa: F401
import numpy as np

from .errors import DGHError  # noqa: F401
from .mesh_sdf import (_PARALLEL_MIN_POINTS, _EXECUTOR, Backend, BodyError, TriangleMeshSDF,  # noqa: F401
                       _box_d2, _bvh_build, _bvh_closest, _bvh_query_one, _closest_on_triangles, _closest_one,
                       _executor, cap_boundary_loops, smoothstep, voxel_centers)
from .motion import DEFAULT_PIVOT, HeadPose


# ---------------------------------------------------------------------- the body
@dataclass(eq=False)
class BodyModel:
    """Upper-body proxy mesh with head skinning weights and a posed SDF (see the module docstring).

    ``scalp`` optionally holds a bool ``[V]`` mask of the scalp vertices (e.g. painted for a captured
    avatar); without it :meth:`scalp_mask` derives one from the head's shape.
    """

    vertices: np.ndarray  # [V, 3] float32, canonical pose
    faces: np.ndarray  # [F, 3] int32, outward oriented, closed
    pivot: np.ndarray  # [3] neck joint
    head_weights: np.ndarray  # [V] float32 in [0, 1]
    name: str = "body"
    scalp: np.ndarray | None = None  # [V] bool
    head_part_min_weight: float = 0.05
    torso_part_max_weight: float = 0.95
    backend: Backend = "auto"
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(np.asarray(self.vertices, np.float32).reshape(-1, 3))
        self.faces = np.ascontiguousarray(np.asarray(self.faces, np.int64).reshape(-1, 3)).astype(np.int32)
        self.pivot = np.asarray(self.pivot, np.float64).reshape(3)
        self.head_weights = np.asarray(self.head_weights, np.float32).reshape(-1)
        nv = self.vertices.shape[0]
        if nv == 0 or self.faces.shape[0] == 0:
            raise BodyError(f"body {self.name!r} has no vertices or no faces")
        if self.faces.min() < 0 or self.faces.max() >= nv:
            raise BodyError(f"body {self.name!r}: faces index vertices outside 0..{nv - 1}")
        if not np.isfinite(self.vertices).all() or not np.isfinite(self.pivot).all():
            raise BodyError(f"body {self.name!r} has non-finite vertices or pivot")
        if self.head_weights.shape[0] != nv:
            raise BodyError(f"body {self.name!r}: {self.head_weights.shape[0]} head weights for {nv} vertices")
        if not (np.isfinite(self.head_weights).all() and self.head_weights.min() >= 0 and self.head_weights.max() <= 1):
            raise BodyError(f"body {self.name!r}: head weights must be finite and in [0, 1]")
        if self.scalp is not None:
            self.scalp = np.asarray(self.scalp, bool).reshape(-1)
            if self.scalp.shape[0] != nv:
                raise BodyError(f"body {self.name!r}: scalp mask has {self.scalp.shape[0]} entries for {nv} vertices")
        if not 0.0 <= self.head_part_min_weight <= 0.5 <= self.torso_part_max_weight <= 1.0:
            raise BodyError("need 0 <= head_part_min_weight <= 0.5 <= torso_part_max_weight <= 1")

    def __getstate__(self):
        st = dict(self.__dict__)
        st["_cache"] = {}
        return st

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_mesh(cls, vertices: np.ndarray, faces: np.ndarray, pivot=DEFAULT_PIVOT,
                  neck_band: tuple[float, float] | None = None, name: str = "body",
                  require_watertight: bool = True, **kw) -> "BodyModel":
        """Body from any closed mesh in the canonical pose; head weights from height:
        ``smoothstep((y - y0) / (y1 - y0))`` over ``neck_band = (y0, y1)`` (default: 6 cm below to
        4 cm above the pivot). Faces are flipped if the mesh is oriented inward."""
        V = np.asarray(vertices, np.float64).reshape(-1, 3)
        F = np.asarray(faces, np.int64).reshape(-1, 3)
        pivot = np.asarray(pivot, np.float64).reshape(3)
        y0, y1 = (pivot[1] - 0.06, pivot[1] + 0.04) if neck_band is None else map(float, neck_band)
        if not y1 > y0:
            raise BodyError(f"neck_band must be (low, high) with high > low, got {neck_band}")
        if require_watertight:
            import trimesh

            m = trimesh.Trimesh(V, F, process=False)
            if not m.is_watertight:
                raise BodyError(f"body {name!r}: mesh is not watertight (closed); the SDF sign needs a closed mesh")
            if m.volume < 0:
                F = F[:, ::-1]
        w = smoothstep((V[:, 1] - y0) / (y1 - y0)).astype(np.float32)
        return cls(V, F, pivot, w, name, **kw)

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike) -> None:
        """npz with ``vertices faces pivot head_weights name`` (+ ``scalp``), written atomically."""
        from .io_utils import atomic_write

        arrays = dict(vertices=self.vertices, faces=self.faces, pivot=self.pivot, head_weights=self.head_weights,
                      name=np.array(self.name),
                      part_weights=np.array([self.head_part_min_weight, self.torso_part_max_weight]))
        if self.scalp is not None:
            arrays["scalp"] = self.scalp
        with atomic_write(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "BodyModel":
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in ("vertices", "faces", "head_weights") if k not in z]
                if missing:
                    raise BodyError(f"{path}: not a body npz (missing {missing}; has {sorted(z.files)})")
                pw = z["part_weights"] if "part_weights" in z else np.array([0.05, 0.95])
                return cls(z["vertices"], z["faces"], z["pivot"] if "pivot" in z else np.asarray(DEFAULT_PIVOT),
                           z["head_weights"], str(z["name"]) if "name" in z else path.stem,
                           z["scalp"] if "scalp" in z else None, float(pw[0]), float(pw[1]))
        except BodyError:
            raise
        except (OSError, ValueError, KeyError) as e:
            raise BodyError(f"{path}: cannot read body: {e}") from e

    def to_trimesh(self, pose: HeadPose | None = None):
        import trimesh

        v = self.vertices if pose is None else self.posed_vertices(pose)
        return trimesh.Trimesh(np.asarray(v, np.float64), self.faces, process=False)

    # ------------------------------------------------------------------ views
    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    def bounds(self, pose: HeadPose | None = None, padding: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        v = self.vertices if pose is None else self.posed_vertices(pose)
        return v.min(0).astype(np.float64) - padding, v.max(0).astype(np.float64) + padding

    def face_areas(self) -> np.ndarray:  # [F]
        v = self.vertices.astype(np.float64)
        a, b, c = v[self.faces[:, 0]], v[self.faces[:, 1]], v[self.faces[:, 2]]
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)

    def vertex_normals(self) -> np.ndarray:  # [V, 3] unit, angle-weighted
        n = self._sdf("whole").vertex_normals
        return (n / np.maximum(np.linalg.norm(n, axis=1), 1e-12)[:, None]).astype(np.float32)

    def face_normals(self) -> np.ndarray:  # [F, 3] unit
        return self._sdf("whole").face_normals.astype(np.float32)

    # ------------------------------------------------------------------ pose
    def posed_vertices(self, pose: HeadPose) -> np.ndarray:
        """Linear blend skinning, ``w * pose(x) + (1 - w) * x`` -> ``[V, 3]`` float32."""
        v = self.vertices.astype(np.float64)
        w = self.head_weights.astype(np.float64)[:, None]
        return (w * pose.apply(v) + (1.0 - w) * v).astype(np.float32)

    # ------------------------------------------------------------------ SDF
    def part_meshes(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The closed ``"head"`` and ``"torso"`` parts (canonical vertices [V', 3], faces [F', 3])
        used by the posed SDF; see the module docstring."""
        if "parts" not in self._cache:
            fw = self.head_weights[self.faces].mean(1)
            parts = {}
            for name, sel in (("head", fw >= self.head_part_min_weight), ("torso", fw <= self.torso_part_max_weight)):
                if not sel.any():
                    continue
                used = np.unique(self.faces[sel])
                remap = np.full(self.num_vertices, -1, np.int64)
                remap[used] = np.arange(used.size)
                parts[name] = cap_boundary_loops(self.vertices[used], remap[self.faces[sel]])
            self._cache["parts"] = parts
        return self._cache["parts"]

    def _sdf(self, part: str) -> TriangleMeshSDF:
        key = "sdf_" + part
        if key not in self._cache:
            if part == "whole":
                self._cache[key] = TriangleMeshSDF(self.vertices, self.faces, self.backend)
            else:
                parts = self.part_meshes()
                self._cache[key] = None if part not in parts else TriangleMeshSDF(*parts[part], self.backend)
        return self._cache[key]

    def sdf_and_normal(self, points: np.ndarray, pose: HeadPose | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance ``[...]`` and its unit gradient (outward normal) ``[..., 3]`` (float32) at
        world ``points [..., 3]``; ``pose=None`` is the canonical mesh itself (exact), a pose the
        two-part union of the module docstring (also at the identity pose, for continuity in pose)."""
        p = np.asarray(points, np.float64)
        if p.shape[-1] != 3:
            raise BodyError(f"points must have shape [..., 3], got {list(p.shape)}")
        flat = p.reshape(-1, 3)
        d_out = np.empty(flat.shape[0], np.float32)
        g_out = np.empty(flat.shape, np.float32)
        chunk = 1 << 18  # bounds the temporaries of a large query (a 128^3 grid is 2M points)
        for s0 in range(0, flat.shape[0], chunk):
            d_out[s0:s0 + chunk], g_out[s0:s0 + chunk] = self._sdf_flat(flat[s0:s0 + chunk], pose)
        return d_out.reshape(p.shape[:-1]), g_out.reshape(p.shape)

    def _sdf_flat(self, flat: np.ndarray, pose: HeadPose | None) -> tuple[np.ndarray, np.ndarray]:
        if pose is None:
            d, g, _ = self._sdf("whole").query(flat)
            return d, g
        head, torso = self._sdf("head"), self._sdf("torso")
        d = np.full(flat.shape[0], np.inf)
        g = np.zeros_like(flat)
        if torso is not None:
            d, g, _ = torso.query(flat)
        if head is not None:
            R = pose.rotation
            local = (flat - pose.pivot - pose.translation) @ R + pose.pivot  # R^T (x - pivot - t) + pivot
            dh, gh, _ = head.query(local)
            take = dh < d
            d = np.where(take, dh, d)
            g = np.where(take[:, None], gh @ R.T, g)
        return d, g

    def sdf(self, points: np.ndarray, pose: HeadPose | None = None) -> np.ndarray:
        """Signed distance (metres, negative inside) at world ``points [..., 3]`` -> ``[...]`` float32."""
        return self.sdf_and_normal(points, pose)[0]

    def sdf_grad(self, points: np.ndarray, pose: HeadPose | None = None) -> np.ndarray:
        """Unit SDF gradient (outward) ``[..., 3]`` float32."""
        return self.sdf_and_normal(points, pose)[1]

    def sdf_grid(self, grid_min, grid_max, resolution: int | tuple[int, int, int],
                 pose: HeadPose | None = None) -> np.ndarray:
        """SDF at voxel centres ``[Rx, Ry, Rz]`` float32, index ``[i, j, k]`` = (x, y, z) voxel
        centred at ``grid_min + (i + 0.5, j + 0.5, k + 0.5) * (grid_max - grid_min) / R``."""
        pts = voxel_centers(grid_min, grid_max, resolution)
        return self.sdf(pts, pose)

    # ------------------------------------------------------------------ scalp
    def head_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Centre ``[3]`` and half extents ``[3]`` of the box around the rigid head vertices
        (head weight ~1), float64; a rough head ellipsoid for scalp masks and procedural grooms."""
        if "head_bounds" not in self._cache:
            sel = self.head_weights >= 0.999
            if not sel.any():
                raise BodyError(f"body {self.name!r} has no vertex with head weight 1")
            v = self.vertices[sel].astype(np.float64)
            lo, hi = v.min(0), v.max(0)
            self._cache["head_bounds"] = ((lo + hi) / 2, (hi - lo) / 2)
        c, h = self._cache["head_bounds"]
        return c.copy(), h.copy()

    def scalp_mask(self, front: float = 0.45, side: float = 0.22, back: float = -0.60) -> np.ndarray:
        """Bool ``[V]``: the scalp, the top and back of the head above the forehead and the ears.

        The stored :attr:`scalp` mask when there is one. Otherwise, in the head box's normalised
        coordinates ``u = (x - centre) / half`` (see :meth:`head_bounds`), a head vertex is scalp
        when ``u_y`` is above a hairline height that depends on the azimuth around the vertical
        axis (0 = the face, +z): ``front`` at the forehead, ``side`` above the ears (90 degrees),
        ``back`` at the nape, interpolated in between.
        """
        if self.scalp is not None:
            return self.scalp.copy()
        c, h = self.head_bounds()
        u = (self.vertices.astype(np.float64) - c) / h
        az = np.degrees(np.abs(np.arctan2(u[:, 0], u[:, 2])))
        hair = np.interp(az, [0, 40, 75, 100, 130, 160, 180],
                         [front, front - 0.03, side + 0.08, side, 0.5 * (side + back), 0.9 * back, back])
        return (self.head_weights >= 0.999) & (u[:, 1] > hair)

    def scalp_vertices(self, **kw) -> np.ndarray:
        """Indices ``[n]`` of the scalp vertices (:meth:`scalp_mask`)."""
        return np.nonzero(self.scalp_mask(**kw))[0]

    def scalp_faces(self, **kw) -> np.ndarray:
        """Indices ``[m]`` of the faces whose three vertices are scalp vertices."""
        return np.nonzero(self.scalp_mask(**kw)[self.faces].all(1))[0]

    def __repr__(self) -> str:
        return (f"BodyModel(name={self.name!r}, vertices={self.num_vertices}, faces={self.num_faces}, "
                f"pivot={self.pivot.tolist()})")
