"""Fast CPU rasterizer: numba kernels with hand-written backward passes inside ``torch.autograd.Function``s.

The split follows gsplat: a fused EWA projection (``ProjectFunction``: means, quaternions, scales
-> 2D means, conics, depths, radii; forward and backward per Gaussian), SH colours in vectorised
PyTorch (autograd gives their backward), and the per-pixel work, which is O(pixels x Gaussians
per tile), in tile kernels (``CompositeFunction``). The rules are exactly those of
:mod:`dgh_avatar.render.reference` (read its docstring); tests compare the two.

Kernels:
    - ``_bin``: counting sort of (tile, Gaussian) pairs; Gaussians are visited in depth order, so
      every tile's list comes out front to back without a per-tile sort.
    - ``_pixel_boxes``: per Gaussian, the pixel rectangle outside which ``o exp(-sigma) < 1/255``
      for sure (from the ellipse's extent); pixels outside it can never be composited.
    - ``_forward``: one tile per ``prange`` iteration (largest tiles first, dynamic scheduling).
      Gaussian-major inside a tile: each Gaussian, front to back, visits only the pixels of its
      box, updating their running colour and transmittance. Per pixel the Gaussians are seen in
      the same order as a pixel-major loop, so the result is identical, but thin hair Gaussians
      cost their footprint rather than the whole tile. Records each pixel's final transmittance
      and the local index of its last contributor.
    - ``_backward``: the same tiles, Gaussians back to front; each pixel recovers ``T_i`` by
      division (as Inria does) and the colour behind each Gaussian by the running ``accum``
      recurrence. Gradients are accumulated per (tile, Gaussian) pair, i.e. in the pair list
      itself, so threads never write to the same address; one ``index_add_`` then sums the
      pairs of each Gaussian. Deterministic.
    - ``_project_fwd`` / ``_project_bwd``: the EWA projection and its chain rule, scalar code per
      Gaussian (serial below ``PARALLEL_PROJECTION_MIN`` Gaussians).

Compositing arithmetic stays in the dtype of the inputs (float32 or float64): every constant is
passed in that dtype so that numba does not promote float32 expressions to float64. The
projection computes in float64 and returns the input dtype (it is O(N) and cheap either way).
"""
from __future__ import annotations

import math
import os

import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

from .reference import ALPHA_MAX, ALPHA_MIN, T_MIN, TILE_SIZE, tile_ranges

# numba's OpenMP pool and torch's are separate; with the default (active) wait policy the idle
# pool keeps spinning on the cores the other needs, which on a 2-core machine more than doubles
# wall time. Passive waiting costs a few microseconds per parallel region. setdefault: a user's
# own setting wins; it only affects an OpenMP runtime loaded after this point (numba's is loaded
# lazily at the first parallel kernel call).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# A cheap test rejects a pair before the exp when sigma > log(255 o) + margin; the margin keeps
# it conservative, so the exact test below it still decides every pair that matters.
_REJECT_MARGIN = 1e-3


@njit(cache=True)
def _bin(lo, hi, order, ntx, n_tiles):  # pragma: no cover - numba
    counts = np.zeros(n_tiles + 1, np.int64)
    for gi in range(order.shape[0]):
        g = order[gi]
        for ty in range(lo[g, 1], hi[g, 1]):
            for tx in range(lo[g, 0], hi[g, 0]):
                counts[ty * ntx + tx + 1] += 1
    offsets = np.cumsum(counts)
    fill = offsets[:-1].copy()
    ids = np.empty(offsets[-1], np.int64)
    for gi in range(order.shape[0]):
        g = order[gi]
        for ty in range(lo[g, 1], hi[g, 1]):
            for tx in range(lo[g, 0], hi[g, 0]):
                t = ty * ntx + tx
                ids[fill[t]] = g
                fill[t] += 1
    return offsets, ids


@njit(cache=True)
def _pixel_boxes(m2d, conic, smax, width, height):  # pragma: no cover - numba
    """Inclusive pixel ranges outside which ``sigma > smax`` for sure (x0, x1, y0, y1; empty if x1 < x0).

    ``0.5 d^T Q d <= s`` implies ``|d_x| <= sqrt(2 s (Q^-1)_xx)``; the box is padded so float
    rounding can never drop a pixel the exact test would keep.
    """
    n = m2d.shape[0]
    out = np.empty((n, 4), np.int64)
    for g in range(n):
        s = smax[g]
        A = np.float64(conic[g, 0])
        B = np.float64(conic[g, 1])
        C = np.float64(conic[g, 2])
        det = A * C - B * B
        if s < 0 or not (det > 0) or not (A > 0):
            out[g, 0] = 0
            out[g, 1] = -1
            out[g, 2] = 0
            out[g, 3] = -1
            continue
        ex = math.sqrt(2.0 * s * C / det) * (1.0 + 1e-5) + 1e-3
        ey = math.sqrt(2.0 * s * A / det) * (1.0 + 1e-5) + 1e-3
        mx = np.float64(m2d[g, 0])
        my = np.float64(m2d[g, 1])
        # pixel centre x + 0.5 within [mx - ex, mx + ex]
        out[g, 0] = max(0, int(math.ceil(max(mx - ex - 0.5, -1.0))))
        out[g, 1] = min(width - 1, int(math.floor(min(mx + ex - 0.5, width + 1.0))))
        out[g, 2] = max(0, int(math.ceil(max(my - ey - 0.5, -1.0))))
        out[g, 3] = min(height - 1, int(math.floor(min(my + ey - 0.5, height + 1.0))))
    return out


@njit(parallel=True, cache=True)
def _forward(offsets, ids, tile_order, m2d, conic, opac, feat, smax, boxes, pxs, pys, consts, ts, ntx,
             out_acc, out_T, out_last):  # pragma: no cover - numba
    # Gaussian-major within a tile: each Gaussian (front to back) visits only the pixels of its
    # box, which for thin hair Gaussians is a small part of the tile. Per pixel the order of
    # the Gaussians is the same as a pixel-major loop, so the result is identical.
    half, amax, amin, tmin, one = consts[0], consts[1], consts[2], consts[3], consts[4]
    H, W = out_T.shape
    C = feat.shape[1]
    for i in prange(tile_order.shape[0]):
        t = tile_order[i]
        start, end = offsets[t], offsets[t + 1]
        ty0 = (t // ntx) * ts
        tx0 = (t % ntx) * ts
        ty1 = min(ty0 + ts, H) - 1
        tx1 = min(tx0 + ts, W) - 1
        alive = (ty1 - ty0 + 1) * (tx1 - tx0 + 1)
        for k in range(end - start):
            g = ids[start + k]
            xa = max(boxes[g, 0], tx0)
            xb = min(boxes[g, 1], tx1)
            ya = max(boxes[g, 2], ty0)
            yb = min(boxes[g, 3], ty1)
            if xa > xb or ya > yb:
                continue
            mx = m2d[g, 0]
            my = m2d[g, 1]
            cA = conic[g, 0]
            cB = conic[g, 1]
            cC = conic[g, 2]
            o = opac[g]
            sm = smax[g]
            for y in range(ya, yb + 1):
                dy = pys[y] - my
                for x in range(xa, xb + 1):
                    T = out_T[y, x]
                    if T < 0:  # done
                        continue
                    dx = pxs[x] - mx
                    sigma = half * (cA * dx * dx + cC * dy * dy) + cB * dx * dy
                    if sigma < 0 or sigma > sm:
                        continue
                    a = min(amax, o * math.exp(-sigma))
                    if a < amin:
                        continue
                    test_T = T * (one - a)
                    if test_T < tmin:
                        out_T[y, x] = -T  # done; the sign is cleared below
                        alive -= 1
                        continue
                    w = a * T
                    for c in range(C):
                        out_acc[y, x, c] += w * feat[g, c]
                    out_T[y, x] = test_T
                    out_last[y, x] = k
            if alive == 0:
                break
        for y in range(ty0, ty1 + 1):
            for x in range(tx0, tx1 + 1):
                if out_T[y, x] < 0:
                    out_T[y, x] = -out_T[y, x]


@njit(parallel=True, cache=True)
def _backward(offsets, ids, tile_order, m2d, conic, opac, feat, smax, boxes, pxs, pys, consts, ts, ntx,
              out_T, out_last, g_acc, g_alpha,
              gi_m2d, gi_conic, gi_opac, gi_feat):  # pragma: no cover - numba
    # Back to front, Gaussian-major: per pixel the contributors are revisited in exactly the
    # reverse order of the forward pass, carrying T (by division), the colour behind
    # (``accum``) and the previous contributor's alpha and features.
    half, amax, amin, one = consts[0], consts[1], consts[2], consts[4]
    zero = one - one
    H, W = out_T.shape
    C = feat.shape[1]
    dt = m2d.dtype
    for i in prange(tile_order.shape[0]):
        t = tile_order[i]
        start, end = offsets[t], offsets[t + 1]
        ty0 = (t // ntx) * ts
        tx0 = (t % ntx) * ts
        th = min(ty0 + ts, H) - ty0
        tw = min(tx0 + ts, W) - tx0
        T = np.empty((th, tw), dt)
        last_a = np.zeros((th, tw), dt)
        accum = np.zeros((th, tw, C), dt)
        last_f = np.zeros((th, tw, C), dt)
        max_last = -1
        for y in range(th):
            for x in range(tw):
                T[y, x] = out_T[ty0 + y, tx0 + x]
                max_last = max(max_last, out_last[ty0 + y, tx0 + x])
        gf = np.zeros(C, dt)
        for k in range(max_last, -1, -1):
            g = ids[start + k]
            xa = max(boxes[g, 0], tx0)
            xb = min(boxes[g, 1], tx0 + tw - 1)
            ya = max(boxes[g, 2], ty0)
            yb = min(boxes[g, 3], ty0 + th - 1)
            if xa > xb or ya > yb:
                continue
            mx = m2d[g, 0]
            my = m2d[g, 1]
            cA = conic[g, 0]
            cB = conic[g, 1]
            cC = conic[g, 2]
            o = opac[g]
            sm = smax[g]
            gmx = zero
            gmy = zero
            gcA = zero
            gcB = zero
            gcC = zero
            go = zero
            for c in range(C):
                gf[c] = zero
            touched = False
            for y in range(ya, yb + 1):
                dy = pys[y] - my
                ly = y - ty0
                for x in range(xa, xb + 1):
                    if k > out_last[y, x]:
                        continue
                    dx = pxs[x] - mx
                    sigma = half * (cA * dx * dx + cC * dy * dy) + cB * dx * dy
                    if sigma < 0 or sigma > sm:
                        continue
                    G = math.exp(-sigma)
                    raw = o * G
                    a = min(amax, raw)
                    if a < amin:
                        continue
                    touched = True
                    lx = x - tx0
                    Tk = T[ly, lx] / (one - a)
                    T[ly, lx] = Tk
                    w = a * Tk
                    la = last_a[ly, lx]
                    d_a = zero
                    for c in range(C):
                        gc = g_acc[y, x, c]
                        gf[c] += w * gc
                        acc_c = la * last_f[ly, lx, c] + (one - la) * accum[ly, lx, c]
                        accum[ly, lx, c] = acc_c
                        fc = feat[g, c]
                        d_a += (fc - acc_c) * gc
                        last_f[ly, lx, c] = fc
                    d_a = d_a * Tk + g_alpha[y, x] * out_T[y, x] / (one - a)
                    last_a[ly, lx] = a
                    if raw <= amax:  # the 0.99 clamp has zero gradient where it is active
                        go += G * d_a
                        d_s = -raw * d_a
                        gmx -= d_s * (cA * dx + cB * dy)
                        gmy -= d_s * (cC * dy + cB * dx)
                        gcA += d_s * half * dx * dx
                        gcB += d_s * dx * dy
                        gcC += d_s * half * dy * dy
            if touched:
                p = start + k
                gi_m2d[p, 0] = gmx
                gi_m2d[p, 1] = gmy
                gi_conic[p, 0] = gcA
                gi_conic[p, 1] = gcB
                gi_conic[p, 2] = gcC
                gi_opac[p] = go
                for c in range(C):
                    gi_feat[p, c] = gf[c]


def _consts(dtype) -> np.ndarray:
    return np.array([0.5, ALPHA_MAX, ALPHA_MIN, T_MIN, 1.0], dtype=dtype)


def _reject_threshold(opac: np.ndarray) -> np.ndarray:
    """sigma above which ``o exp(-sigma) < 1/255`` for sure (float64, -1 for hopeless Gaussians)."""
    o = opac.astype(np.float64)
    out = np.full(o.shape, -1.0)
    ok = o * 255.0 > 1.0 - 1e-9
    out[ok] = np.log(np.maximum(o[ok], 1e-300) * 255.0) + _REJECT_MARGIN
    return out


def bin_gaussians(means2d: Tensor, radii: Tensor, depths: Tensor, width: int, height: int,
                  tile_size: int = TILE_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """(offsets [tiles + 1], ids [pairs]): tile ``t`` holds ``ids[offsets[t]:offsets[t+1]]``, front to back."""
    ntx = (width + tile_size - 1) // tile_size
    nty = (height + tile_size - 1) // tile_size
    lo, hi = tile_ranges(means2d, radii, width, height, tile_size)
    live = torch.nonzero(radii > 0).flatten()
    order = live[torch.argsort(depths.detach()[live], stable=True)]
    return _bin(lo.numpy(), hi.numpy(), order.numpy().astype(np.int64), ntx, ntx * nty)


def _tile_order(offsets: np.ndarray) -> np.ndarray:
    """Non-empty tiles, most pairs first: with dynamic scheduling this balances the threads."""
    counts = np.diff(offsets)
    nz = np.nonzero(counts)[0]
    return nz[np.argsort(-counts[nz], kind="stable")].astype(np.int64)


def _run_parallel(kernel, *args) -> None:
    import numba

    old = numba.set_parallel_chunksize(1)
    try:
        kernel(*args)
    finally:
        numba.set_parallel_chunksize(old)


class CompositeFunction(torch.autograd.Function):
    """(means2d, conics, opacities, features) -> (acc [H, W, C], alpha [H, W]) with the numba kernels."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, features, offsets, ids, width, height, tile_size):
        npdt = np.float32 if means2d.dtype == torch.float32 else np.float64
        m = means2d.detach().contiguous().numpy()
        q = conics.detach().contiguous().numpy()
        o = opacities.detach().contiguous().numpy()
        f = features.detach().contiguous().numpy()
        smax = _reject_threshold(o)
        boxes = _pixel_boxes(m, q, smax, width, height)
        pxs = (np.arange(width, dtype=np.float64) + 0.5).astype(npdt)
        pys = (np.arange(height, dtype=np.float64) + 0.5).astype(npdt)
        consts = _consts(npdt)
        ntx = (width + tile_size - 1) // tile_size
        order = _tile_order(offsets)
        C = f.shape[1]
        acc = np.zeros((height, width, C), npdt)
        T = np.ones((height, width), npdt)
        last = np.full((height, width), -1, np.int64)
        if order.shape[0] > 0:
            _run_parallel(_forward, offsets, ids, order, m, q, o, f, smax, boxes, pxs, pys, consts, tile_size, ntx,
                          acc, T, last)
        ctx.np_state = (offsets, ids, order, m, q, o, f, smax, boxes, pxs, pys, consts, tile_size, ntx, T, last)
        return torch.from_numpy(acc), torch.from_numpy((1 - T).astype(npdt))

    @staticmethod
    def backward(ctx, g_acc, g_alpha):
        offsets, ids, order, m, q, o, f, smax, boxes, pxs, pys, consts, ts, ntx, T, last = ctx.np_state
        tdt = torch.float32 if m.dtype == np.float32 else torch.float64
        n_isect = ids.shape[0]
        n, C = f.shape
        gi_m = np.zeros((n_isect, 2), m.dtype)
        gi_q = np.zeros((n_isect, 3), m.dtype)
        gi_o = np.zeros(n_isect, m.dtype)
        gi_f = np.zeros((n_isect, C), m.dtype)
        if g_acc is None:
            g_acc = torch.zeros(T.shape + (C,), dtype=tdt)
        if g_alpha is None:
            g_alpha = torch.zeros(T.shape, dtype=tdt)
        ga = g_acc.detach().to(tdt).contiguous().numpy()
        gal = g_alpha.detach().to(tdt).contiguous().numpy()
        if order.shape[0] > 0:
            _run_parallel(_backward, offsets, ids, order, m, q, o, f, smax, boxes, pxs, pys, consts, ts, ntx, T, last,
                          ga, gal, gi_m, gi_q, gi_o, gi_f)
        idx = torch.from_numpy(ids)
        g_m = torch.zeros(n, 2, dtype=tdt).index_add_(0, idx, torch.from_numpy(gi_m))
        g_q = torch.zeros(n, 3, dtype=tdt).index_add_(0, idx, torch.from_numpy(gi_q))
        g_o = torch.zeros(n, dtype=tdt).index_add_(0, idx, torch.from_numpy(gi_o))
        g_f = torch.zeros(n, C, dtype=tdt).index_add_(0, idx, torch.from_numpy(gi_f))
        return g_m, g_q, g_o, g_f, None, None, None, None, None


def composite_fast(
    means2d: Tensor,  # [N, 2]
    conics: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    features: Tensor,  # [N, C]
    depths: Tensor,  # [N]
    radii: Tensor,  # [N]
    width: int,
    height: int,
    tile_size: int = TILE_SIZE,
) -> tuple[Tensor, Tensor]:
    """Same contract as :func:`dgh_avatar.render.reference.composite_reference`."""
    if means2d.device.type != "cpu":
        raise ValueError("the fast CPU rasterizer needs CPU tensors; use backend='gsplat' on CUDA")
    dt = features.dtype
    if dt not in (torch.float32, torch.float64):
        raise ValueError(f"fast rasterizer supports float32 and float64, got {dt}")
    means2d, conics, opacities = means2d.to(dt), conics.to(dt), opacities.to(dt)
    offsets, ids = bin_gaussians(means2d.detach(), radii, depths, width, height, tile_size)
    return CompositeFunction.apply(means2d, conics, opacities, features, offsets, ids, width, height, tile_size)


# the projection half lives in its own room; imported last (it takes _run_parallel from here)
from .fast_project import ProjectFunction, project_fast  # noqa: E402,F401
