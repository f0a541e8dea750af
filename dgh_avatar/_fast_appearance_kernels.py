"""Numba kernels of :class:`dgh_avatar.fast_appearance.FastHairAppearance`: D's per-frame inputs, and its
outputs interpolated along the strand, activated and curvature-blended, in one pass each.

The rules are those of the reference (:class:`dgh_avatar.models.appearance.AppearanceModel`): NeRF
encodings ``(x, sin(2^l pi x) for l, cos(2^l pi x) for l)`` grouped by frequency
(:func:`dgh_avatar.models.encodings.positional_encoding`), grid-normalised positions, unit view
directions from the camera centre, ``kappa_i = |t_i - t_{i-1}|``, ``w_i = s kappa_i / (max kappa +
eps)``, ``v_i <- (1 - w_i) v_i + w_i v_{i-1}`` on SH and activated opacity. One thread per strand.
"""
from __future__ import annotations

import math

import numba
from numba import prange


@numba.njit(cache=True, inline="always")
def _encode(x0, x1, x2, L, out, row, col):  # writes 3 (1 + 2 L) numbers from out[row, col]; returns the next col
    # sin / cos of the doubled frequencies by the double-angle rules (float64: error ~1e-15 per octave),
    # one sin / cos pair per coordinate instead of L
    out[row, col], out[row, col + 1], out[row, col + 2] = x0, x1, x2
    s0, s1, s2 = math.sin(math.pi * x0), math.sin(math.pi * x1), math.sin(math.pi * x2)
    c0, c1, c2 = math.cos(math.pi * x0), math.cos(math.pi * x1), math.cos(math.pi * x2)
    cs = col + 3
    cc = col + 3 + 3 * L
    for _ in range(L):
        out[row, cs], out[row, cs + 1], out[row, cs + 2] = s0, s1, s2
        out[row, cc], out[row, cc + 1], out[row, cc + 2] = c0, c1, c2
        s0, c0 = 2.0 * s0 * c0, c0 * c0 - s0 * s0
        s1, c1 = 2.0 * s1 * c1, c1 * c1 - s1 * s1
        s2, c2 = 2.0 * s2 * c2, c2 * c2 - s2 * s2
        cs += 3
        cc += 3
    return col + 3 + 6 * L


@numba.njit(parallel=True, cache=True)
def dynamic_inputs(mid, tan, evaluated, origin, gmin, gmax, L_pos, L_tan, L_view, use_tangent, out):
    """``out [S * E, ...]``: ``[E(p_norm), E(t), E(d)]`` of the evaluated segments (D's input order)."""
    S, E = mid.shape[0], evaluated.shape[0]
    for s in prange(S):
        for j in range(E):
            i = evaluated[j]
            row = s * E + j
            m0, m1, m2 = mid[s, i, 0], mid[s, i, 1], mid[s, i, 2]
            c = _encode(2.0 * (m0 - gmin[0]) / (gmax[0] - gmin[0]) - 1.0, 2.0 * (m1 - gmin[1]) / (gmax[1] - gmin[1]) - 1.0,
                        2.0 * (m2 - gmin[2]) / (gmax[2] - gmin[2]) - 1.0, L_pos, out, row, 0)
            if use_tangent:
                c = _encode(tan[s, i, 0], tan[s, i, 1], tan[s, i, 2], L_tan, out, row, c)
            d0, d1, d2 = m0 - origin[0], m1 - origin[1], m2 - origin[2]
            n = max(math.sqrt(d0 * d0 + d1 * d1 + d2 * d2), 1e-9)
            _encode(d0 / n, d1 / n, d2 / n, L_view, out, row, c)


@numba.njit(parallel=True, cache=True)
def decode_outputs(raw, lo, hi, a, tan, length, num_sh, min_f, max_f, length_scale, log_radius, blend, blend_scale,
                   eps, sh, log_scales, logit_op):
    """Raw outputs of the evaluated segments ``raw [S, E, 3 K + 2]`` -> every segment's ``sh [S, M, K, 3]``,
    ``log_scales [S, M, 3]`` and ``logit_op [S, M]``."""
    S, M = tan.shape[0], tan.shape[1]
    C = raw.shape[2]
    for s in prange(S):
        kmax = 0.0
        if blend:
            for i in range(1, M):
                k0 = tan[s, i, 0] - tan[s, i - 1, 0]
                k1 = tan[s, i, 1] - tan[s, i - 1, 1]
                k2 = tan[s, i, 2] - tan[s, i - 1, 2]
                kmax = max(kmax, math.sqrt(k0 * k0 + k1 * k1 + k2 * k2))
        prev = raw[s, 0].copy()
        prev_op = 0.0
        cur = raw[s, 0].copy()
        for i in range(M):
            ai = a[i]
            jl, jh = lo[i], hi[i]
            for c in range(C):
                cur[c] = (1.0 - ai) * raw[s, jl, c] + ai * raw[s, jh, c]
            op = 1.0 / (1.0 + math.exp(-cur[C - 1]))
            factor = min_f + (max_f - min_f) / (1.0 + math.exp(-cur[C - 2]))
            w = 0.0
            if blend and i > 0:
                k0 = tan[s, i, 0] - tan[s, i - 1, 0]
                k1 = tan[s, i, 1] - tan[s, i - 1, 1]
                k2 = tan[s, i, 2] - tan[s, i - 1, 2]
                w = blend_scale * math.sqrt(k0 * k0 + k1 * k1 + k2 * k2) / (kmax + eps)
            for k in range(num_sh):
                for ch in range(3):
                    v = cur[3 * k + ch]
                    pv = prev[3 * k + ch] if i > 0 else v
                    sh[s, i, k, ch] = (1.0 - w) * v + w * pv
            pop = prev_op if i > 0 else op
            ob = (1.0 - w) * op + w * pop
            ob = min(max(ob, 1e-6), 1.0 - 1e-6)
            logit_op[s, i] = math.log(ob / (1.0 - ob))
            sx = max(length_scale * length[s, i] * factor, 1e-7)
            log_scales[s, i, 0] = math.log(sx)
            log_scales[s, i, 1] = log_radius
            log_scales[s, i, 2] = log_radius
            for c in range(C):
                prev[c] = cur[c]
            prev_op = op
