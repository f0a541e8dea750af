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

Distance computation:
    Exact closest points on the triangles, by default from a bounding volume hierarchy searched
    by a numba kernel, threaded for large batches (``backend="numba"``; ``"open3d"`` uses
    ``RaycastingScene`` closest points, ``"reference"`` plain numpy against every triangle, for
    tests). The sign comes from the angle-weighted pseudo-normal of the closest feature (face, edge
    or vertex; Baerentzen and Aanaes 2005), exact for a closed oriented mesh: one query per point
    and no ray casting (the ray-parity sign of open3d's ``compute_signed_distance`` flips when a ray
    grazes an edge, and costs a second query). The gradient of the SDF is
    ``sign * (x - closest) / |x - closest|``, the pseudo-normal on the surface itself.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numba
import numpy as np

from .errors import DGHError
from .motion import DEFAULT_PIVOT, HeadPose

Backend = Literal["auto", "numba", "open3d", "reference"]


class BodyError(ValueError, DGHError):
    """Invalid body mesh or body file."""


def smoothstep(x: np.ndarray) -> np.ndarray:
    """``3x^2 - 2x^3`` on ``[0, 1]``, clamped outside."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def voxel_centers(grid_min, grid_max, resolution: int | tuple[int, int, int]) -> np.ndarray:
    """Voxel centres ``[Rx, Ry, Rz, 3]`` float64 of the box ``[grid_min, grid_max]``
    (index ``[i, j, k]`` = (x, y, z) voxel, see the module docstring)."""
    lo = np.asarray(grid_min, np.float64).reshape(3)
    hi = np.asarray(grid_max, np.float64).reshape(3)
    res = (int(resolution),) * 3 if np.isscalar(resolution) else tuple(int(r) for r in resolution)
    if len(res) != 3 or min(res) < 1:
        raise BodyError(f"resolution must be a positive int or 3 positive ints, got {resolution!r}")
    if not (hi > lo).all():
        raise BodyError(f"grid_max must exceed grid_min on every axis, got {lo} .. {hi}")
    size = (hi - lo) / np.asarray(res)
    axes = [lo[a] + (np.arange(res[a]) + 0.5) * size[a] for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


# ---------------------------------------------------------------------- closest points
def _closest_on_triangles(p, a, b, c):
    """Closest points on triangles (Ericson, Real-Time Collision Detection 5.1.5), vectorised numpy
    (the reference for the numba kernel).

    p, a, b, c: [..., 3]. Returns barycentric weights ``(wb, wc)`` of ``b`` and ``c`` ([...] each);
    the closest point is ``a + wb (b - a) + wc (c - a)``.
    """
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        den = va + vb + vc
        f_b, f_c = vb / den, vc / den
    conds = [
        (d1 <= 0) & (d2 <= 0),  # vertex a
        (d3 >= 0) & (d4 <= d3),  # vertex b
        (vc <= 0) & (d1 >= 0) & (d3 <= 0),  # edge ab
        (d6 >= 0) & (d5 <= d6),  # vertex c
        (vb <= 0) & (d2 >= 0) & (d6 <= 0),  # edge ac
        (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0),  # edge bc
    ]
    wb = np.select(conds, [0.0, 1.0, t_ab, 0.0, 0.0, 1.0 - t_bc], f_b)
    wc = np.select(conds, [0.0, 0.0, 0.0, 1.0, t_ac, t_bc], f_c)
    bad = ~(np.isfinite(wb) & np.isfinite(wc))  # zero-area triangles: use vertex a
    if bad.any():
        wb = np.where(bad, 0.0, wb)
        wc = np.where(bad, 0.0, wc)
    return wb, wc


@numba.njit(cache=True, inline="always")
def _closest_one(px, py, pz, tri, f):
    """Squared distance and barycentrics (wb, wc) of the closest point of triangle ``f``
    (``tri [F, 3, 3]``); the same cases as :func:`_closest_on_triangles`."""
    ax, ay, az = tri[f, 0, 0], tri[f, 0, 1], tri[f, 0, 2]
    abx, aby, abz = tri[f, 1, 0] - ax, tri[f, 1, 1] - ay, tri[f, 1, 2] - az
    acx, acy, acz = tri[f, 2, 0] - ax, tri[f, 2, 1] - ay, tri[f, 2, 2] - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    wb = 0.0
    wc = 0.0
    if d1 <= 0.0 and d2 <= 0.0:
        pass
    else:
        bpx, bpy, bpz = apx - abx, apy - aby, apz - abz
        d3 = abx * bpx + aby * bpy + abz * bpz
        d4 = acx * bpx + acy * bpy + acz * bpz
        cpx, cpy, cpz = apx - acx, apy - acy, apz - acz
        d5 = abx * cpx + aby * cpy + abz * cpz
        d6 = acx * cpx + acy * cpy + acz * cpz
        vc = d1 * d4 - d3 * d2
        vb = d5 * d2 - d1 * d6
        va = d3 * d6 - d5 * d4
        if d3 >= 0.0 and d4 <= d3:
            wb = 1.0
        elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
            wb = d1 / (d1 - d3)
        elif d6 >= 0.0 and d5 <= d6:
            wc = 1.0
        elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
            wc = d2 / (d2 - d6)
        elif va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
            t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
            wb = 1.0 - t
            wc = t
        else:
            den = va + vb + vc
            if den != 0.0:
                wb = vb / den
                wc = vc / den
    qx = ax + wb * abx + wc * acx - px
    qy = ay + wb * aby + wc * acy - py
    qz = az + wb * abz + wc * acz - pz
    return qx * qx + qy * qy + qz * qz, wb, wc


@numba.njit(cache=True)
def _bvh_build(tri, leaf_size):
    """Bounding volume hierarchy over triangles ``tri [F, 3, 3]``: median split of the centroids
    along the longest axis. Returns (box_min [N, 3], box_max [N, 3], child [N] (first child; the
    second is child + 1; -1 for a leaf), start [N], count [N], order [F])."""
    F = tri.shape[0]
    cen = np.empty((F, 3))
    for f in range(F):
        for k in range(3):
            cen[f, k] = (tri[f, 0, k] + tri[f, 1, k] + tri[f, 2, k]) / 3.0
    order = np.arange(F)
    cap = 2 * F + 1
    bmin = np.empty((cap, 3))
    bmax = np.empty((cap, 3))
    child = np.full(cap, -1, np.int64)
    start = np.zeros(cap, np.int64)
    count = np.zeros(cap, np.int64)
    start[0], count[0] = 0, F
    n_nodes = 1
    stack = np.empty(cap, np.int64)
    stack[0] = 0
    top = 1
    while top > 0:
        top -= 1
        node = stack[top]
        s0, n = start[node], count[node]
        for k in range(3):
            lo = np.inf
            hi = -np.inf
            for i in range(s0, s0 + n):
                f = order[i]
                for v in range(3):
                    x = tri[f, v, k]
                    lo = min(lo, x)
                    hi = max(hi, x)
            bmin[node, k] = lo
            bmax[node, k] = hi
        if n <= leaf_size:
            continue
        axis = 0
        ext = -1.0
        for k in range(3):
            lo = np.inf
            hi = -np.inf
            for i in range(s0, s0 + n):
                lo = min(lo, cen[order[i], k])
                hi = max(hi, cen[order[i], k])
            if hi - lo > ext:
                ext = hi - lo
                axis = k
        sub = order[s0:s0 + n].copy()
        srt = np.argsort(cen[sub, axis])
        for i in range(n):
            order[s0 + i] = sub[srt[i]]
        half = n // 2
        c = n_nodes
        n_nodes += 2
        child[node] = c
        start[c], count[c] = s0, half
        start[c + 1], count[c + 1] = s0 + half, n - half
        stack[top] = c
        stack[top + 1] = c + 1
        top += 2
    return bmin[:n_nodes].copy(), bmax[:n_nodes].copy(), child[:n_nodes].copy(), start[:n_nodes].copy(), \
        count[:n_nodes].copy(), order


@numba.njit(cache=True, inline="always")
def _box_d2(px, py, pz, bmin, bmax, i):
    dx = max(max(bmin[i, 0] - px, px - bmax[i, 0]), 0.0)
    dy = max(max(bmin[i, 1] - py, py - bmax[i, 1]), 0.0)
    dz = max(max(bmin[i, 2] - pz, pz - bmax[i, 2]), 0.0)
    return dx * dx + dy * dy + dz * dz


@numba.njit(cache=True, inline="always")
def _bvh_query_one(px, py, pz, tri, sph, bmin, bmax, child, start, count, order):
    """Closest triangle (face id) and barycentrics (wb, wc) of one point: depth-first, nearer child
    first, pruned by box distance, triangles by bounding sphere before the exact test."""
    stack = np.empty(128, np.int64)
    stack[0] = 0
    top = 1
    best = np.inf
    bf = 0
    bb = 0.0
    bc = 0.0
    while top > 0:
        top -= 1
        node = stack[top]
        if _box_d2(px, py, pz, bmin, bmax, node) >= best:
            continue
        c = child[node]
        if c < 0:
            for i in range(start[node], start[node] + count[node]):  # tri is in leaf order
                sx, sy, sz = px - sph[i, 0], py - sph[i, 1], pz - sph[i, 2]
                lb = np.sqrt(sx * sx + sy * sy + sz * sz) - sph[i, 3]
                if lb > 0.0 and lb * lb >= best:
                    continue
                d2, wb, wc = _closest_one(px, py, pz, tri, i)
                if d2 < best:
                    best, bf, bb, bc = d2, order[i], wb, wc
        else:
            d0 = _box_d2(px, py, pz, bmin, bmax, c)
            d1 = _box_d2(px, py, pz, bmin, bmax, c + 1)
            if d0 <= d1:  # push the farther child first so that the nearer one is searched first
                if d1 < best:
                    stack[top] = c + 1
                    top += 1
                if d0 < best:
                    stack[top] = c
                    top += 1
            else:
                if d0 < best:
                    stack[top] = c
                    top += 1
                if d1 < best:
                    stack[top] = c + 1
                    top += 1
    return bf, bb, bc


@numba.njit(cache=True, nogil=True)
def _bvh_closest(pts, tri, sph, bmin, bmax, child, start, count, order, out_f, out_b, out_c):
    for q in range(pts.shape[0]):
        out_f[q], out_b[q], out_c[q] = _bvh_query_one(pts[q, 0], pts[q, 1], pts[q, 2], tri, sph, bmin, bmax,
                                                      child, start, count, order)


# Large batches are split over a thread pool (the kernel releases the GIL). Small ones run on the
# calling thread: a thread team costs more than it saves there, and on a busy machine a team's
# barrier can wait a whole time slice for a descheduled worker.
_PARALLEL_MIN_POINTS = 20000
_EXECUTOR: tuple[int, object] | None = None  # (pid, ThreadPoolExecutor)


def _executor():
    global _EXECUTOR
    # a forked child (e.g. a DataLoader worker) inherits the pool without its threads: make a new one
    if _EXECUTOR is None or _EXECUTOR[0] != os.getpid():
        from concurrent.futures import ThreadPoolExecutor

        _EXECUTOR = (os.getpid(), ThreadPoolExecutor(max_workers=min(os.cpu_count() or 1, 8),
                                                     thread_name_prefix="dgh-sdf"))
    return _EXECUTOR[1]


# ---------------------------------------------------------------------- one closed mesh
class TriangleMeshSDF:
    """Signed distance to one closed, outward-oriented triangle mesh (see the module docstring).

    ``backend``: ``"numba"`` (a bounding volume hierarchy searched by a numba kernel; the default),
    ``"open3d"`` (``RaycastingScene.compute_closest_points``), or ``"reference"`` (plain
    numpy against every triangle; for tests, slow). All three are exact and share the sign rule.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, backend: Backend = "numba"):
        V = np.ascontiguousarray(np.asarray(vertices, np.float64).reshape(-1, 3))
        F = np.ascontiguousarray(np.asarray(faces, np.int64).reshape(-1, 3))
        if F.shape[0] == 0:
            raise BodyError("TriangleMeshSDF needs at least one face")
        if F.min() < 0 or F.max() >= V.shape[0]:
            raise BodyError("TriangleMeshSDF: faces index missing vertices")
        if backend == "auto":
            backend = "numba"
        if backend not in ("numba", "open3d", "reference"):
            raise BodyError(f"unknown SDF backend {backend!r}; use 'numba', 'open3d' or 'reference'")
        self.vertices, self.faces, self.backend = V, F, backend
        a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        cr = np.cross(b - a, c - a)
        fn = cr / np.maximum(np.linalg.norm(cr, axis=1), 1e-300)[:, None]
        self.face_normals = fn
        # vertex pseudo-normals: incident face normals weighted by the corner angle
        vn = np.zeros_like(V)
        for i in range(3):
            e1 = V[F[:, (i + 1) % 3]] - V[F[:, i]]
            e2 = V[F[:, (i + 2) % 3]] - V[F[:, i]]
            cosang = (e1 * e2).sum(1) / np.maximum(np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-300)
            np.add.at(vn, F[:, i], fn * np.arccos(np.clip(cosang, -1.0, 1.0))[:, None])
        self.vertex_normals = vn
        # edge pseudo-normals: sum of the normals of the faces sharing an edge; local edge e of a
        # face joins corners (e, e+1), so edge 0 = ab, 1 = bc, 2 = ca
        he = np.stack([F, np.roll(F, -1, axis=1)], -1).reshape(-1, 2)
        key = np.sort(he, axis=1)
        _, inv = np.unique(key[:, 0] * V.shape[0] + key[:, 1], return_inverse=True)
        inv = inv.reshape(-1)
        en = np.zeros((inv.max() + 1, 3))
        np.add.at(en, inv, np.repeat(fn, 3, axis=0))
        self.edge_normals = en[inv].reshape(-1, 3, 3)  # [F, 3 local edges, 3]
        # local origin: better float precision in the kernels, and float32 for open3d
        self._origin = V.mean(0)
        self._tri = np.ascontiguousarray((V - self._origin)[F])  # [F, 3, 3]
        self._bvh = None
        self._scene = None
        self._pid = os.getpid()

    def __getstate__(self):
        st = dict(self.__dict__)
        st["_scene"] = None  # rebuilt on first use after unpickling
        return st

    # ------------------------------------------------------------------ closest points
    def _closest_numba(self, p: np.ndarray):
        if self._bvh is None:
            bvh = _bvh_build(self._tri, 4)
            tri = np.ascontiguousarray(self._tri[bvh[-1]])  # triangles in leaf order
            cen = tri.mean(1)
            rad = np.linalg.norm(tri - cen[:, None], axis=2).max(1)
            self._bvh = (tri, np.ascontiguousarray(np.concatenate([cen, rad[:, None]], 1))) + bvh
        n = p.shape[0]
        f, wb, wc = np.empty(n, np.int64), np.empty(n), np.empty(n)
        q = np.ascontiguousarray(p - self._origin)
        workers = min(os.cpu_count() or 1, 8, n // (_PARALLEL_MIN_POINTS // 2))
        if workers <= 1:
            _bvh_closest(q, *self._bvh, f, wb, wc)
        else:
            cuts = np.linspace(0, n, workers + 1).astype(np.int64)
            jobs = [_executor().submit(_bvh_closest, q[a:b], *self._bvh, f[a:b], wb[a:b], wc[a:b])
                    for a, b in zip(cuts[:-1], cuts[1:])]
            for j in jobs:
                j.result()
        return f, wb, wc

    def _closest_open3d(self, p: np.ndarray):
        import open3d as o3d

        if self._scene is None or self._pid != os.getpid():
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor((self.vertices - self._origin).astype(np.float32)),
                                o3d.core.Tensor(self.faces.astype(np.uint32)))
            self._scene, self._pid = scene, os.getpid()
        q = o3d.core.Tensor(np.ascontiguousarray((p - self._origin).astype(np.float32)))
        ans = self._scene.compute_closest_points(q)
        uv = ans["primitive_uvs"].numpy().astype(np.float64)
        return ans["primitive_ids"].numpy().astype(np.int64), uv[:, 0], uv[:, 1]

    def _closest_reference(self, p: np.ndarray, chunk: int = 64):
        a, b, c = (self._tri[None, :, i] for i in range(3))
        fid = np.empty(p.shape[0], np.int64)
        wb = np.empty(p.shape[0])
        wc = np.empty(p.shape[0])
        for s0 in range(0, p.shape[0], chunk):
            q = (p[s0:s0 + chunk] - self._origin)[:, None]
            cb, cc = _closest_on_triangles(q, a, b, c)
            cl = a + cb[..., None] * (b - a) + cc[..., None] * (c - a)
            j = ((q - cl) ** 2).sum(-1).argmin(1)
            r = np.arange(q.shape[0])
            fid[s0:s0 + chunk], wb[s0:s0 + chunk], wc[s0:s0 + chunk] = j, cb[r, j], cc[r, j]
        return fid, wb, wc

    # ------------------------------------------------------------------ queries
    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points [N, 3] -> (signed distance [N], unit gradient [N, 3], closest point [N, 3]), float64."""
        p = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3))
        if p.shape[0] == 0:
            return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
        if not np.isfinite(p).all():
            raise BodyError("SDF query points must be finite")
        fid, wb, wc = getattr(self, "_closest_" + self.backend)(p)
        tri = self.faces[fid]
        t = self._tri[fid]
        cl = t[:, 0] + wb[:, None] * (t[:, 1] - t[:, 0]) + wc[:, None] * (t[:, 2] - t[:, 0]) + self._origin
        # closest feature from the barycentric weights: which of (wa, wb, wc) vanish
        w = np.stack([1.0 - wb - wc, wb, wc], 1)
        z = w < 1e-5
        nz = z.sum(1)
        pn = self.face_normals[fid].copy()
        on_edge = nz == 1
        if on_edge.any():
            # zero weight at corner i -> the edge opposite it: i=2 -> edge 0 (ab), 0 -> 1 (bc), 1 -> 2 (ca)
            zi = np.argmax(z[on_edge], axis=1)
            pn[on_edge] = self.edge_normals[fid[on_edge], (zi + 1) % 3]
        at_vertex = nz == 2
        if at_vertex.any():
            vi = np.argmin(z[at_vertex], axis=1)
            pn[at_vertex] = self.vertex_normals[tri[at_vertex, vi]]
        diff = p - cl
        dist = np.linalg.norm(diff, axis=1)
        sign = np.where((diff * pn).sum(1) < 0, -1.0, 1.0)
        pn_unit = pn / np.maximum(np.linalg.norm(pn, axis=1), 1e-300)[:, None]
        grad = np.where((dist > 1e-9)[:, None], diff * (sign / np.maximum(dist, 1e-300))[:, None], pn_unit)
        return sign * dist, grad, cl


def cap_boundary_loops(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Close an oriented open mesh: each connected set of boundary edges gets a triangle fan from
    the centroid of its vertices, oriented consistently with the faces. Returns new (vertices, faces);
    the input vertices keep their indices."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    he = np.stack([F, np.roll(F, -1, axis=1)], -1).reshape(-1, 2)  # directed half-edges (a, b)
    n = V.shape[0]
    fwd = he[:, 0] * n + he[:, 1]
    rev = he[:, 1] * n + he[:, 0]
    bnd = he[~np.isin(fwd, rev)]
    if bnd.shape[0] == 0:
        return V.copy(), F.copy()
    g = coo_matrix((np.ones(bnd.shape[0]), (bnd[:, 0], bnd[:, 1])), shape=(n, n))
    _, label = connected_components(g, directed=False)
    loops = np.unique(label[bnd[:, 0]])
    new_v, new_f = [], []
    for i, lab in enumerate(loops):
        e = bnd[label[bnd[:, 0]] == lab]
        centre = V[np.unique(e)].mean(0)
        ci = n + i
        new_v.append(centre)
        # a boundary half-edge (a, b) of the part pairs with (b, a) in the cap
        new_f.append(np.stack([e[:, 1], e[:, 0], np.full(e.shape[0], ci)], 1))
    return np.concatenate([V, np.stack(new_v)]), np.concatenate([F, *new_f])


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
