"""Numba kernels of the XPBD simulator's rotation fitting: per window of a strand, the rotational part of the
window's deformation (Mueller et al. 2016 extraction) and the discrete curvature, with which the rest
curvature of curls is turned (:mod:`dgh_avatar.sim.kernels` steps the strands with them; conventions in
:mod:`dgh_avatar.sim.simulator`).
"""
from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def _extract_rotation(A, qs, p, j, iters, Q):
    """Rotation part of ``A`` (Mueller et al. 2016, "A robust method to extract the rotational part
    of deformations"), warm-started from and written back to the quaternion ``qs[p, j]`` (wxyz);
    the matrix goes to ``Q``. Robust for degenerate (e.g. collinear) windows: the twist about a
    straight window's axis simply keeps its previous value."""
    qw, qx, qy, qz = qs[p, j, 0], qs[p, j, 1], qs[p, j, 2], qs[p, j, 3]
    for itr in range(iters + 1):
        Q[0, 0] = 1.0 - 2.0 * (qy * qy + qz * qz)
        Q[0, 1] = 2.0 * (qx * qy - qw * qz)
        Q[0, 2] = 2.0 * (qx * qz + qw * qy)
        Q[1, 0] = 2.0 * (qx * qy + qw * qz)
        Q[1, 1] = 1.0 - 2.0 * (qx * qx + qz * qz)
        Q[1, 2] = 2.0 * (qy * qz - qw * qx)
        Q[2, 0] = 2.0 * (qx * qz - qw * qy)
        Q[2, 1] = 2.0 * (qy * qz + qw * qx)
        Q[2, 2] = 1.0 - 2.0 * (qx * qx + qy * qy)
        if itr == iters:
            break
        # omega = sum_c Q[:, c] x A[:, c] / |sum_c Q[:, c] . A[:, c]|
        o0 = 0.0
        o1 = 0.0
        o2 = 0.0
        dd = 0.0
        for c in range(3):
            o0 += Q[1, c] * A[2, c] - Q[2, c] * A[1, c]
            o1 += Q[2, c] * A[0, c] - Q[0, c] * A[2, c]
            o2 += Q[0, c] * A[1, c] - Q[1, c] * A[0, c]
            dd += Q[0, c] * A[0, c] + Q[1, c] * A[1, c] + Q[2, c] * A[2, c]
        dd = abs(dd) + 1e-30
        o0 /= dd
        o1 /= dd
        o2 /= dd
        wn2 = o0 * o0 + o1 * o1 + o2 * o2
        if wn2 < 1e-24:
            break
        if wn2 < 0.01:
            # small step (the warm-started case): first-order quaternion, normalised below; no sin/cos
            dw, dx, dy, dz = 1.0, 0.5 * o0, 0.5 * o1, 0.5 * o2
        else:
            wn = np.sqrt(wn2)
            sh = np.sin(0.5 * wn) / wn
            dw, dx, dy, dz = np.cos(0.5 * wn), o0 * sh, o1 * sh, o2 * sh
        # q <- dq * q
        nw = dw * qw - dx * qx - dy * qy - dz * qz
        nx = dw * qx + dx * qw + dy * qz - dz * qy
        ny = dw * qy - dx * qz + dy * qw + dz * qx
        nz = dw * qz + dx * qy - dy * qx + dz * qw
        nq = np.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        qw, qx, qy, qz = nw / nq, nx / nq, ny / nq, nz / nq
    qs[p, j, 0], qs[p, j, 1], qs[p, j, 2], qs[p, j, 3] = qw, qx, qy, qz


@numba.njit(cache=True, inline="always")
def _curvature(y, il, i, out):
    """Discrete curvature vector at vertex ``i`` of one strand ``y [V, 3]`` (``il [V-1]`` inverse rest
    lengths): D y_i = e_i / l_i - e_{i-1} / l_{i-1} -> ``out [3]``."""
    d0 = il[i - 1]
    d2 = il[i]
    for c in range(3):
        out[c] = d0 * (y[i - 1, c] - y[i, c]) + d2 * (y[i + 1, c] - y[i, c])


@numba.njit(cache=True, inline="always")
def _curvature_window(dx, kappa0, seg_mid, nwin, p, j, K, A, Qprev, kappa):
    """``A = sum_i (x) (D x_i) kappa0_i^T / (lbar_i n_i) + kappa * sum_i |kappa0_i|^2 / (lbar_i n_i) * Qprev``
    over the curvature vertices i = j+1..j+K of window ``j`` (``dx [V, 3]`` the current D x_i, ``n_i`` the
    number of windows holding vertex i). The window's rotation maximises tr(Q^T A), i.e. minimises the
    window's share of the bending energy: the envelope theorem then makes the force at fixed rotations
    the exact gradient (conservative, so curls cannot gain energy). The small ``Qprev`` term (the
    root-ward window's rotation, or the head's) makes the rotation unique where the rest curvature
    vectors are parallel (planar waves) or zero."""
    for r in range(3):
        for c in range(3):
            A[r, c] = 0.0
    spread = 0.0
    for i in range(j + 1, j + K + 1):
        wgt = 1.0 / (seg_mid[p, i] * nwin[i])
        k0, k1, k2 = kappa0[p, i, 0], kappa0[p, i, 1], kappa0[p, i, 2]
        for r in range(3):
            e = wgt * dx[i, r]
            A[r, 0] += e * k0
            A[r, 1] += e * k1
            A[r, 2] += e * k2
        spread += wgt * (k0 * k0 + k1 * k1 + k2 * k2)
    k = kappa * spread
    for r in range(3):
        for c in range(3):
            A[r, c] += k * Qprev[r, c]


@numba.njit(cache=True, inline="always")
def _window_counts(V, K, nwin):
    """Number of curvature windows (vertices j+1..j+K, j = 0..V-2-K) holding each vertex -> ``nwin [V]``."""
    for i in range(V):
        nwin[i] = 0.0
    for j in range(V - 1 - K):
        for i in range(j + 1, j + K + 1):
            nwin[i] += 1.0


@numba.njit(cache=True, parallel=True)
def fit_rotations(x, inv_len, seg_mid, kappa0, window, qs, iters, R, kappa):
    """Best-fit rotation of every curvature window for the positions ``x`` (``qs [S, nreg, 4]`` wxyz,
    warm-started from its content and refined by ``iters`` iterations): used on reset, so that a
    strand started in a deformed (e.g. settled) shape is at equilibrium from the first substep."""
    V = x.shape[1]
    K = max(min(window, V) - 2, 1)
    for p in numba.prange(x.shape[0]):
        A = np.empty((3, 3))
        Q = np.empty((3, 3))
        Qp = np.empty((3, 3))
        dx = np.zeros((V, 3))
        nwin = np.zeros(V)
        _window_counts(V, K, nwin)
        for i in range(1, V - 1):
            _curvature(x[p], inv_len[p], i, dx[i])
        for r in range(3):
            for c in range(3):
                Qp[r, c] = R[r, c]
        for j in range(V - 1 - K):
            _curvature_window(dx, kappa0, seg_mid, nwin, p, j, K, A, Qp, kappa)
            _extract_rotation(A, qs, p, j, iters, Q)
            for r in range(3):
                for c in range(3):
                    Qp[r, c] = Q[r, c]
