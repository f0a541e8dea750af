"""Signed distance to one closed triangle mesh, and the helpers the body proxy builds on
(see :mod:`dgh_avatar.body` for the conventions).

Distance computation:
    Exact closest points on the triangles, by default from a bounding volume hierarchy searched
    by a numba kernel, threaded for large batches (``backend="numba"``; ``"open3d"`` uses
    ``RaycastingScene`` closest points, ``"reference"`` plain numpy against every triangle, for
    tests). The sign comes from the angle-weighted pseudo-normal of the closest feature (face, edge
    or vertex; Baerentzen and Aanaes 2005), exact for a closed oriented mesh: one query per point
    and no ray casting (the ray-parity sign of open3d's ``compute_signed_distance`` flips when a ray
    grazes an edge, and costs a second query). The gradient of the SDF is
    ``sign * (x - closest) / |x - closest|``, the pseudo-normal on the surface itself.

    Voxel grids sample voxel *centres*: for a box ``[grid_min, grid_max]`` split into ``R`` voxels
    per axis, voxel ``[i, j, k]`` holds the value at
    ``grid_min + (i + 0.5, j + 0.5, k + 0.5) * (grid_max - grid_min) / R``; the first array axis is
    x, then y, then z (the same convention as :class:`dgh_avatar.volume.Grid`).
"""
from __future__ import annotations

import os
from typing import Literal

import numba
import numpy as np

from .errors import DGHError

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

