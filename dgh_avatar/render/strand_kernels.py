"""The numba kernels of :mod:`dgh_avatar.render.strands` (its docstring has the conventions): rasterizing
segments and triangles into the fragment buffers, splatting strand density for the self-shadow volume,
shading hair and body fragments, and resolving the supersampled buffers into the image.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# ---------------------------------------------------------------------- raster kernels
@njit(parallel=True, cache=True)
def _raster_segments(u0, v0, z0, u1, v1, z1, hw, W, H, band, near,
                     zbuf, kind, prim, param):  # pragma: no cover - numba
    # Screen-space capsules, one z-buffer sample per (supersampled) pixel centre. Row bands run in
    # parallel; every band sees the segments in the same order, so the result is deterministic.
    nseg = u0.shape[0]
    nb = (H + band - 1) // band
    for b in prange(nb):
        r0 = b * band
        r1 = min(H, r0 + band)
        for s in range(nseg):
            if z0[s] <= near or z1[s] <= near:
                continue
            h = hw[s]
            ya = max(r0, int(math.floor(min(v0[s], v1[s]) - h - 0.5)))
            yb = min(r1 - 1, int(math.ceil(max(v0[s], v1[s]) + h - 0.5)))
            if ya > yb:
                continue
            xa = max(0, int(math.floor(min(u0[s], u1[s]) - h - 0.5)))
            xb = min(W - 1, int(math.ceil(max(u0[s], u1[s]) + h - 0.5)))
            if xa > xb:
                continue
            dx = u1[s] - u0[s]
            dy = v1[s] - v0[s]
            l2 = dx * dx + dy * dy
            h2 = h * h
            for y in range(ya, yb + 1):
                py = y + 0.5
                for x in range(xa, xb + 1):
                    px = x + 0.5
                    t = 0.0
                    if l2 > 1e-12:
                        t = ((px - u0[s]) * dx + (py - v0[s]) * dy) / l2
                        t = min(1.0, max(0.0, t))
                    ex = px - (u0[s] + t * dx)
                    ey = py - (v0[s] + t * dy)
                    if ex * ex + ey * ey > h2:
                        continue
                    z = z0[s] + t * (z1[s] - z0[s])
                    if z < zbuf[y, x]:
                        zbuf[y, x] = z
                        kind[y, x] = 1
                        prim[y, x] = s
                        param[y, x, 0] = t
                        param[y, x, 1] = 0.0


@njit(parallel=True, cache=True)
def _raster_triangles(su, sv, sz, faces, W, H, band, near, perspective, kind_value,
                      zbuf, kind, prim, param):  # pragma: no cover - numba
    # Edge-function triangle rasterizer (either winding). ``sz`` is camera depth; with
    # ``perspective`` depth and barycentrics are interpolated perspective-correctly.
    nf = faces.shape[0]
    nb = (H + band - 1) // band
    for b in prange(nb):
        r0 = b * band
        r1 = min(H, r0 + band)
        for f in range(nf):
            i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
            za, zb, zc = sz[i0], sz[i1], sz[i2]
            if za <= near or zb <= near or zc <= near:
                continue
            ax, ay, bx, by, cx, cy = su[i0], sv[i0], su[i1], sv[i1], su[i2], sv[i2]
            area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
            if abs(area) < 1e-12:
                continue
            ya = max(r0, int(math.floor(min(ay, min(by, cy)) - 0.5)))
            yb = min(r1 - 1, int(math.ceil(max(ay, max(by, cy)) - 0.5)))
            if ya > yb:
                continue
            xa = max(0, int(math.floor(min(ax, min(bx, cx)) - 0.5)))
            xb = min(W - 1, int(math.ceil(max(ax, max(bx, cx)) - 0.5)))
            inv = 1.0 / area
            for y in range(ya, yb + 1):
                py = y + 0.5
                for x in range(xa, xb + 1):
                    px = x + 0.5
                    l0 = ((bx - px) * (cy - py) - (by - py) * (cx - px)) * inv
                    l1 = ((cx - px) * (ay - py) - (cy - py) * (ax - px)) * inv
                    l2 = 1.0 - l0 - l1
                    if l0 < 0.0 or l1 < 0.0 or l2 < 0.0:
                        continue
                    if perspective:
                        iz = l0 / za + l1 / zb + l2 / zc
                        z = 1.0 / iz
                        w0 = l0 / za * z
                        w1 = l1 / zb * z
                    else:
                        z = l0 * za + l1 * zb + l2 * zc
                        w0 = l0
                        w1 = l1
                    if z < zbuf[y, x]:
                        zbuf[y, x] = z
                        kind[y, x] = kind_value
                        prim[y, x] = f
                        param[y, x, 0] = w0
                        param[y, x, 1] = w1


@njit(cache=True)
def _splat_density(points, weights, lo, cell, res, grid):  # pragma: no cover - numba
    # Trilinear splat of weighted points into a [res, res, res] grid.
    for i in range(points.shape[0]):
        g0 = (points[i, 0] - lo[0]) / cell[0] - 0.5
        g1 = (points[i, 1] - lo[1]) / cell[1] - 0.5
        g2 = (points[i, 2] - lo[2]) / cell[2] - 0.5
        i0 = int(math.floor(g0))
        i1 = int(math.floor(g1))
        i2 = int(math.floor(g2))
        f0 = g0 - i0
        f1 = g1 - i1
        f2 = g2 - i2
        for a in range(2):
            ia = i0 + a
            if ia < 0 or ia >= res:
                continue
            wa = f0 if a else 1.0 - f0
            for b in range(2):
                ib = i1 + b
                if ib < 0 or ib >= res:
                    continue
                wb = f1 if b else 1.0 - f1
                for c in range(2):
                    ic = i2 + c
                    if ic < 0 or ic >= res:
                        continue
                    wc = f2 if c else 1.0 - f2
                    grid[ia, ib, ic] += weights[i] * wa * wb * wc


def _trilinear(grid: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Sample ``grid`` [R, R, R] at fractional voxel-centre coordinates ``g`` [M, 3] (clamped)."""
    R = np.array(grid.shape) - 1
    g = np.clip(g, 0, R)
    i = np.minimum(np.floor(g).astype(np.int64), R - 1)
    i = np.maximum(i, 0)
    f = g - i
    out = np.zeros(len(g))
    for a in (0, 1):
        wa = f[:, 0] if a else 1 - f[:, 0]
        for b in (0, 1):
            wb = f[:, 1] if b else 1 - f[:, 1]
            for c in (0, 1):
                wc = f[:, 2] if c else 1 - f[:, 2]
                out += wa * wb * wc * grid[i[:, 0] + a, i[:, 1] + b, i[:, 2] + c]
    return out


# ---------------------------------------------------------------------- shading and resolve kernels
@njit(cache=True, inline="always")
def _norm3(x, y, z):  # pragma: no cover - numba
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        return 0.0, 0.0, 0.0
    return x / n, y / n, z / n


@njit(parallel=True, cache=True)
def _shade_hair(kind, prim, param, P, tan_v, vis_v, colors, centre, campos, L, key, amb, tint1, hp,
                out):  # pragma: no cover - numba
    # Kajiya-Kay per sample: diffuse = kd sin(T, L); specular lobes (sin(T', H))^e on tangents
    # shifted along the strand normal N (the outward direction from the roots' centre, made
    # orthogonal to T); a soft terminator ``facing`` keeps the groom's far side from the light dim.
    Hs, Ws = kind.shape
    V = P.shape[1]
    kd, s1, e1, sh1, s2, e2, sh2 = hp[0], hp[1], hp[2], hp[3], hp[4], hp[5], hp[6]
    for y in prange(Hs):
        for x in range(Ws):
            if kind[y, x] != 1:
                continue
            seg = prim[y, x]
            t = param[y, x, 0]
            s = seg // (V - 1)
            i = seg % (V - 1)
            px = P[s, i, 0] * (1 - t) + P[s, i + 1, 0] * t
            py = P[s, i, 1] * (1 - t) + P[s, i + 1, 1] * t
            pz = P[s, i, 2] * (1 - t) + P[s, i + 1, 2] * t
            tx, ty, tz = _norm3(tan_v[s, i, 0] * (1 - t) + tan_v[s, i + 1, 0] * t,
                                tan_v[s, i, 1] * (1 - t) + tan_v[s, i + 1, 1] * t,
                                tan_v[s, i, 2] * (1 - t) + tan_v[s, i + 1, 2] * t)
            vis = vis_v[s, i] * (1 - t) + vis_v[s, i + 1] * t
            ox, oy, oz = px - centre[0], py - centre[1], pz - centre[2]
            d = ox * tx + oy * ty + oz * tz
            nx, ny, nz = _norm3(ox - d * tx, oy - d * ty, oz - d * tz)
            vx, vy, vz = _norm3(campos[0] - px, campos[1] - py, campos[2] - pz)
            hx, hy, hz = _norm3(L[0] + vx, L[1] + vy, L[2] + vz)
            tl = tx * L[0] + ty * L[1] + tz * L[2]
            diff = kd * math.sqrt(max(0.0, 1.0 - tl * tl))
            nl = nx * L[0] + ny * L[1] + nz * L[2]
            facing = min(1.0, max(0.0, 0.5 + 0.8 * nl))
            ax, ay, az = _norm3(tx + sh1 * nx, ty + sh1 * ny, tz + sh1 * nz)
            th = ax * hx + ay * hy + az * hz
            spec1 = s1 * math.pow(math.sqrt(max(0.0, 1.0 - th * th)), e1)
            bx, by, bz = _norm3(tx + sh2 * nx, ty + sh2 * ny, tz + sh2 * nz)
            th = bx * hx + by * hy + bz * hz
            spec2 = s2 * math.pow(math.sqrt(max(0.0, 1.0 - th * th)), e2)
            for c in range(3):
                direct = key[c] * vis * facing
                hc = colors[s, c]
                out[y, x, c] = hc * (amb[c] + direct * diff) + direct * (spec1 * tint1[c] + spec2 * hc)


@njit(parallel=True, cache=True)
def _shade_body(kind, prim, param, faces, verts, vn, vis_v, campos, L, key, amb, albedo,
                out):  # pragma: no cover - numba
    # Lambert with interpolated vertex normals (two-sided) and per-vertex light visibility.
    Hs, Ws = kind.shape
    for y in prange(Hs):
        for x in range(Ws):
            if kind[y, x] != 2:
                continue
            f = prim[y, x]
            w0 = param[y, x, 0]
            w1 = param[y, x, 1]
            w2 = 1.0 - w0 - w1
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            nx, ny, nz = _norm3(w0 * vn[a, 0] + w1 * vn[b, 0] + w2 * vn[c, 0],
                                w0 * vn[a, 1] + w1 * vn[b, 1] + w2 * vn[c, 1],
                                w0 * vn[a, 2] + w1 * vn[b, 2] + w2 * vn[c, 2])
            px = w0 * verts[a, 0] + w1 * verts[b, 0] + w2 * verts[c, 0]
            py = w0 * verts[a, 1] + w1 * verts[b, 1] + w2 * verts[c, 1]
            pz = w0 * verts[a, 2] + w1 * verts[b, 2] + w2 * verts[c, 2]
            if nx * (campos[0] - px) + ny * (campos[1] - py) + nz * (campos[2] - pz) < 0:
                nx, ny, nz = -nx, -ny, -nz
            lam = max(0.0, nx * L[0] + ny * L[1] + nz * L[2])
            vis = w0 * vis_v[a] + w1 * vis_v[b] + w2 * vis_v[c]
            for k in range(3):
                out[y, x, k] = albedo[k] * (amb[k] + key[k] * vis * lam)


@njit(parallel=True, cache=True)
def _resolve(kind, zbuf, color, ss, bg, srgb, holdout, out_c, hair_cov, body_cov, depth):  # pragma: no cover
    # Box-filter the ss x ss samples of each pixel: display colour (sRGB-encoded, clipped) over
    # the background, hair and body coverage, and the mean depth of the covered samples.
    H, W = hair_cov.shape
    inv = 1.0 / (ss * ss)
    for y in prange(H):
        for x in range(W):
            r = 0.0
            g = 0.0
            b = 0.0
            nh = 0
            nb = 0
            zs = 0.0
            for j in range(ss):
                for i in range(ss):
                    yy = y * ss + j
                    xx = x * ss + i
                    k = kind[yy, xx]
                    if k == 0 or (k == 2 and holdout):
                        cr, cg, cb = bg[0], bg[1], bg[2]
                    else:
                        cr, cg, cb = color[yy, xx, 0], color[yy, xx, 1], color[yy, xx, 2]
                        if srgb:
                            cr, cg, cb = _srgb1(cr), _srgb1(cg), _srgb1(cb)
                        cr = min(1.0, max(0.0, cr))
                        cg = min(1.0, max(0.0, cg))
                        cb = min(1.0, max(0.0, cb))
                    if k == 1:
                        nh += 1
                    elif k == 2:
                        nb += 1
                    if k != 0:
                        zs += zbuf[yy, xx]
                    r += cr
                    g += cg
                    b += cb
            out_c[y, x, 0] = min(1.0, max(0.0, r * inv))
            out_c[y, x, 1] = min(1.0, max(0.0, g * inv))
            out_c[y, x, 2] = min(1.0, max(0.0, b * inv))
            hair_cov[y, x] = nh * inv
            body_cov[y, x] = nb * inv
            if nh + nb > 0:
                depth[y, x] = zs / (nh + nb)


@njit(cache=True, inline="always")
def _srgb1(v):  # pragma: no cover - numba
    if v <= 0.0031308:
        return 12.92 * max(v, 0.0)
    return 1.055 * math.pow(v, 1.0 / 2.4) - 0.055
