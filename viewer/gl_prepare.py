"""The GL viewer's per-Gaussian CPU work in one fused numba pass: EWA projection, culling, SH colour and opacity
-> instance rows, then one depth sort.

The rules are exactly those of :func:`dgh_avatar.render.reference.project_gaussians` and
:func:`dgh_avatar.render.reference.gaussian_colors` (the torch reference, which
:class:`~dgh_avatar.viewer.gl.GLSplatRenderer` keeps as ``prepare_backend="torch"``), computed in
float64 per Gaussian instead of float32 tensors: the 3x3 rotations, covariances and SH bases are
never stored. Rows as :meth:`GLSplatRenderer.prepare <dgh_avatar.viewer.gl.GLSplatRenderer.prepare>`:
``[mean2d (2), conic (3), rgb (3), opacity, radius]`` float32, back to front (a stable ascending
sort of the float32 depths with ties by index, reversed: :func:`depth_order`).
"""
from __future__ import annotations

import math

import numba
import numpy as np
from numba import prange

from dgh_avatar.render.reference import DET_MIN, FRUSTUM_CLAMP, RADIUS_SIGMAS
from dgh_avatar.sh import C0, C1, C2, C3

_C2 = np.asarray(C2, np.float64)
_C3 = np.asarray(C3, np.float64)


@numba.njit(cache=True, inline="always")
def _sh_color(sh, g, ch, x, y, z, deg, c2, c3):
    v = C0 * sh[g, 0, ch]
    if deg >= 1:
        v += -C1 * y * sh[g, 1, ch] + C1 * z * sh[g, 2, ch] - C1 * x * sh[g, 3, ch]
    if deg >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        v += (c2[0] * xy * sh[g, 4, ch] + c2[1] * yz * sh[g, 5, ch] + c2[2] * (2.0 * zz - xx - yy) * sh[g, 6, ch]
              + c2[3] * xz * sh[g, 7, ch] + c2[4] * (xx - yy) * sh[g, 8, ch])
        if deg >= 3:
            v += (c3[0] * y * (3 * xx - yy) * sh[g, 9, ch] + c3[1] * xy * z * sh[g, 10, ch]
                  + c3[2] * y * (4 * zz - xx - yy) * sh[g, 11, ch] + c3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[g, 12, ch]
                  + c3[4] * x * (4 * zz - xx - yy) * sh[g, 13, ch] + c3[5] * z * (xx - yy) * sh[g, 14, ch]
                  + c3[6] * x * (xx - 3 * yy) * sh[g, 15, ch])
    return max(v + 0.5, 0.0)


@numba.njit(parallel=True, cache=True)
def _project_kernel(means, quats, log_scales, logit_op, sh, colors, use_colors, deg, V, Kd, lims, width, height, near, far,
                    eps2d, c2, c3, rows, depth, keep):
    N = means.shape[0]
    fx, fy, cx, cy = Kd[0], Kd[1], Kd[2], Kd[3]
    lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg = lims[0], lims[1], lims[2], lims[3]
    # camera centre -R^T t
    cpx = -(V[0, 0] * V[0, 3] + V[1, 0] * V[1, 3] + V[2, 0] * V[2, 3])
    cpy = -(V[0, 1] * V[0, 3] + V[1, 1] * V[1, 3] + V[2, 1] * V[2, 3])
    cpz = -(V[0, 2] * V[0, 3] + V[1, 2] * V[1, 3] + V[2, 2] * V[2, 3])
    for g in prange(N):
        keep[g] = False
        mx, my, mz = float(means[g, 0]), float(means[g, 1]), float(means[g, 2])
        tx = V[0, 0] * mx + V[0, 1] * my + V[0, 2] * mz + V[0, 3]
        ty = V[1, 0] * mx + V[1, 1] * my + V[1, 2] * mz + V[1, 3]
        tz = V[2, 0] * mx + V[2, 1] * my + V[2, 2] * mz + V[2, 3]
        depth[g] = tz
        if not (tz > near and tz < far):
            continue
        # rotation of the normalised quaternion (wxyz)
        qw, qx, qy, qz = float(quats[g, 0]), float(quats[g, 1]), float(quats[g, 2]), float(quats[g, 3])
        qn = max(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12)
        qw, qx, qy, qz = qw / qn, qx / qn, qy / qn, qz / qn
        r00, r01, r02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)
        r10, r11, r12 = 2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)
        r20, r21, r22 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)
        s0, s1, s2 = math.exp(log_scales[g, 0]), math.exp(log_scales[g, 1]), math.exp(log_scales[g, 2])
        txc = tz * max(min(tx / tz, lim_x_pos), -lim_x_neg)
        tyc = tz * max(min(ty / tz, lim_y_pos), -lim_y_neg)
        j00, j02 = fx / tz, -fx * txc / (tz * tz)
        j11, j12 = fy / tz, -fy * tyc / (tz * tz)
        # JW = J @ W (2 x 3)
        a0, a1, a2 = j00 * V[0, 0] + j02 * V[2, 0], j00 * V[0, 1] + j02 * V[2, 1], j00 * V[0, 2] + j02 * V[2, 2]
        b0, b1, b2 = j11 * V[1, 0] + j12 * V[2, 0], j11 * V[1, 1] + j12 * V[2, 1], j11 * V[1, 2] + j12 * V[2, 2]
        # B = JW R S
        B00 = (a0 * r00 + a1 * r10 + a2 * r20) * s0
        B01 = (a0 * r01 + a1 * r11 + a2 * r21) * s1
        B02 = (a0 * r02 + a1 * r12 + a2 * r22) * s2
        B10 = (b0 * r00 + b1 * r10 + b2 * r20) * s0
        B11 = (b0 * r01 + b1 * r11 + b2 * r21) * s1
        B12 = (b0 * r02 + b1 * r12 + b2 * r22) * s2
        ca = B00 * B00 + B01 * B01 + B02 * B02 + eps2d
        cb = B00 * B10 + B01 * B11 + B02 * B12
        cc = B10 * B10 + B11 * B11 + B12 * B12 + eps2d
        det_raw = ca * cc - cb * cb
        if not det_raw > 0:
            continue
        det = max(det_raw, DET_MIN)
        half = 0.5 * (ca + cc)
        lam = half + math.sqrt(max(half * half - det, 0.01))
        radius = math.ceil(RADIUS_SIGMAS * math.sqrt(lam))
        if not math.isfinite(radius) or radius <= 0:
            continue
        u = fx * tx / tz + cx
        v = fy * ty / tz + cy
        if not (u + radius > 0 and u - radius < width and v + radius > 0 and v - radius < height):
            continue
        rows[g, 0], rows[g, 1] = u, v
        rows[g, 2], rows[g, 3], rows[g, 4] = cc / det, -cb / det, ca / det
        if use_colors:
            rows[g, 5], rows[g, 6], rows[g, 7] = colors[g, 0], colors[g, 1], colors[g, 2]
        else:
            dx, dy, dz = mx - cpx, my - cpy, mz - cpz
            dn = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
            dx, dy, dz = dx / dn, dy / dn, dz / dn
            for ch in range(3):
                rows[g, 5 + ch] = _sh_color(sh, g, ch, dx, dy, dz, deg, c2, c3)
        rows[g, 8] = 1.0 / (1.0 + math.exp(-float(logit_op[g])))
        rows[g, 9] = radius
        keep[g] = True


@numba.njit(cache=True)
def _finite_bounds(m, lo, hi):
    found = False
    for i in range(m.shape[0]):
        x, y, z = m[i, 0], m[i, 1], m[i, 2]
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            continue
        if not found:
            lo[0] = hi[0] = x
            lo[1] = hi[1] = y
            lo[2] = hi[2] = z
            found = True
            continue
        lo[0], hi[0] = min(lo[0], x), max(hi[0], x)
        lo[1], hi[1] = min(lo[1], y), max(hi[1], y)
        lo[2], hi[2] = min(lo[2], z), max(hi[2], z)
    return found


def finite_bounds(means: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """``(lo [3], hi [3])`` float64 of the rows of ``means [N, 3]`` whose three coordinates are finite, in
    one pass (no masked copy); None when there is none."""
    lo, hi = np.zeros(3), np.zeros(3)
    return (lo, hi) if _finite_bounds(np.ascontiguousarray(means), lo, hi) else None


@numba.njit(cache=True)
def _radix_order(keys):
    """Stable ascending order ``[n]`` int64 of ``keys [n]`` uint32: an LSD radix sort, 3 passes of 11 bits."""
    n = keys.shape[0]
    order = np.arange(n)
    tmp = np.empty(n, np.int64)
    k = keys.copy()
    ktmp = np.empty(n, np.uint32)
    counts = np.empty(2049, np.int64)
    for shift in (0, 11, 22):
        counts[:] = 0
        for i in range(n):
            counts[((k[i] >> shift) & 2047) + 1] += 1
        for b in range(2048):
            counts[b + 1] += counts[b]
        for i in range(n):
            b = (k[i] >> shift) & 2047
            p = counts[b]
            counts[b] = p + 1
            tmp[p] = order[i]
            ktmp[p] = k[i]
        order, tmp = tmp, order
        k, ktmp = ktmp, k
    return order


def depth_order(depth: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``index`` reordered back to front: descending ``depth`` (float32), ties by descending index
    (the reverse of a stable ascending sort). The float32 depth's order-preserving bits are sorted:
    with ``index`` ascending (as :func:`prepare_rows` gives it) by a stable radix sort of the positions,
    whose reverse puts ties in descending index, about 4x faster than ``np.sort``; otherwise one
    ``np.sort`` of uint64 keys (the depth bits, then the index)."""
    bits = np.ascontiguousarray(depth, np.float32).view(np.uint32)
    mono = np.where(bits & np.uint32(0x80000000), ~bits, bits | np.uint32(0x80000000))
    index = np.asarray(index)
    if len(index) < 2 or bool((index[1:] > index[:-1]).all()):
        return index[_radix_order(mono)[::-1]].astype(np.int64)
    key = (mono.astype(np.uint64) << np.uint64(32)) | index.astype(np.uint64)
    return (np.sort(key)[::-1] & np.uint64(0xFFFFFFFF)).astype(np.int64)


def _int_array(x) -> np.ndarray:
    return np.ascontiguousarray(x.cpu().numpy() if hasattr(x, "cpu") else x, np.int32).reshape(-1)


def prepare_rows(cloud, camera, sh_degree: int | None = None, colors=None, eps2d: float = 0.3,
                 timings: dict | None = None, lod_pixels: float = 0.0) -> np.ndarray:
    """Instance rows ``[M, 10]`` float32 of the visible Gaussians of ``cloud``, back to front
    (module docstring). ``colors [N, 3]`` replaces the SH colour. ``timings["sort"]`` gets the
    seconds of the sort and reorder (``timings["lod"]``: of the merge).

    ``lod_pixels > 0``: consecutive segment pairs of a hair strand whose projected means are at most
    that many pixels apart become one row (:mod:`dgh_avatar.viewer.gl_lod`; needs the cloud's
    ``extras`` ``"layer"``, ``"strand"`` and ``"segment"``, else nothing is merged); 0 draws every Gaussian."""
    import time

    from dgh_avatar.sh import sh_degree_from_bases

    N = len(cloud)
    if N == 0:
        return np.zeros((0, 10), np.float32)

    def host(t):
        return np.ascontiguousarray(t.detach().float().cpu().numpy())

    sh = host(cloud.sh)
    avail = sh_degree_from_bases(sh.shape[1])
    deg = avail if sh_degree is None else int(sh_degree)
    if not 0 <= deg <= avail:
        raise ValueError(f"sh_degree={deg} but the cloud has SH degree {avail}")
    use_colors = colors is not None
    col = (np.ascontiguousarray(np.asarray(colors.detach().cpu() if hasattr(colors, "detach") else colors,
                                           np.float32).reshape(N, 3)) if use_colors else np.zeros((1, 3), np.float32))
    V = camera.viewmat.double().numpy()
    Km = camera.K.double().numpy()
    Kd = np.array([Km[0, 0], Km[1, 1], Km[0, 2], Km[1, 2]], np.float64)
    # x / z, y / z clamp of J: the image edges plus (FRUSTUM_CLAMP - 1) half fields of view, each side
    size = np.array([camera.width, camera.width, camera.height, camera.height], np.float64)
    focal, centre = Kd[[0, 0, 1, 1]], Kd[[2, 2, 3, 3]]
    edge = np.where([True, False, True, False], size - centre, centre) / focal
    lims = edge + (FRUSTUM_CLAMP - 1.0) * 0.5 * size / focal
    rows = np.empty((N, 10), np.float32)
    depth = np.empty(N, np.float32)
    keep = np.empty(N, np.bool_)
    _project_kernel(host(cloud.means), host(cloud.quats), host(cloud.log_scales), host(cloud.logit_opacities), sh, col,
                    use_colors, deg, V, Kd, lims, float(camera.width), float(camera.height), float(camera.near),
                    float(camera.far), float(eps2d), _C2, _C3, rows, depth, keep)
    ex = cloud.extras
    if lod_pixels > 0 and all(k in ex for k in ("layer", "strand", "segment")):
        from .gl_lod import merge_strand_pairs

        t = time.perf_counter()
        rows, depth, _ = merge_strand_pairs(rows, depth, keep, _int_array(ex["layer"]), _int_array(ex["strand"]),
                                              _int_array(ex["segment"]), lod_pixels)
        if timings is not None:
            timings["lod"] = time.perf_counter() - t
        t = time.perf_counter()
        out = rows[depth_order(depth, np.arange(len(depth)))]  # positions rise with the cloud index: same ties
        if timings is not None:
            timings["sort"] = time.perf_counter() - t
        return out
    t = time.perf_counter()
    idx = np.flatnonzero(keep)
    out = rows[depth_order(depth[idx], idx)]
    if timings is not None:
        timings["sort"] = time.perf_counter() - t
    return out
