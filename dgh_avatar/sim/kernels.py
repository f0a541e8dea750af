"""Numba kernels of the XPBD strand simulator.

Strands do not interact with each other, so one thread takes one strand through *all* substeps of
a frame (``prange`` over strands): the strand's data stay in cache and the frame is one kernel call.
Each strand is computed in the same order whatever the thread count, so results are bit-identical
between runs and thread counts.

State is float64 (positions, velocities); volumes are float32. The model is described in
:mod:`dgh_avatar.sim.simulator`.
"""
from __future__ import annotations

import numba
import numpy as np

from ..volume import _trilinear_one
from .rotation_kernels import _curvature, _curvature_window, _extract_rotation, _window_counts
from .rotation_kernels import fit_rotations  # noqa: F401  (the simulator imports it from here)

_EPS = 1e-12


@numba.njit(cache=True, inline="always")
def _lower_bound(vol, lo, inv, p0, p1, p2):
    """Cheap lower bound of the extrapolated trilinear SDF: the nearest voxel value, plus the
    distance outside the grid, minus a voxel diagonal (sampled SDF values are 1-Lipschitz)."""
    rx, ry, rz = vol.shape
    u = (p0 - lo[0]) * inv[0]
    v = (p1 - lo[1]) * inv[1]
    w = (p2 - lo[2]) * inv[2]
    ou = max(0.0, -u, u - (rx - 1)) / inv[0]
    ov = max(0.0, -v, v - (ry - 1)) / inv[1]
    ow = max(0.0, -w, w - (rz - 1)) / inv[2]
    i = min(max(int(u + 0.5), 0), rx - 1)
    j = min(max(int(v + 0.5), 0), ry - 1)
    k = min(max(int(w + 0.5), 0), rz - 1)
    diag = np.sqrt(1.0 / (inv[0] * inv[0]) + 1.0 / (inv[1] * inv[1]) + 1.0 / (inv[2] * inv[2]))
    return vol[i, j, k] + np.sqrt(ou * ou + ov * ov + ow * ow) - diag


@numba.njit(cache=True)
def _body_sdf(x0, x1, x2, R, T, has_head, hvol, hlo, hinv, has_torso, tvol, tlo, tinv, cutoff):
    """Posed body SDF = min(head part in the head frame, torso in the world).

    Returns (sdf, nx, ny, nz, part) with the world-space unit normal; part 0 = head, 1 = torso, -1 none.
    Parts whose cheap lower bound exceeds ``cutoff`` are skipped (the result is then only known to be
    above ``cutoff``: enough for collision tests; pass inf for exact values)."""
    best = 1e30
    nx, ny, nz = 0.0, 1.0, 0.0
    part = -1
    if has_head:
        # head-frame point: R^T (x - T)
        dx, dy, dz = x0 - T[0], x1 - T[1], x2 - T[2]
        h0 = R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz
        h1 = R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz
        h2 = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz
        if _lower_bound(hvol, hlo, hinv, h0, h1, h2) <= cutoff:
            val, gx, gy, gz = _trilinear_one(hvol, hlo, hinv, h0, h1, h2, True)
            if val < best:
                best = val
                nx = R[0, 0] * gx + R[0, 1] * gy + R[0, 2] * gz
                ny = R[1, 0] * gx + R[1, 1] * gy + R[1, 2] * gz
                nz = R[2, 0] * gx + R[2, 1] * gy + R[2, 2] * gz
                part = 0
    if has_torso:
        if _lower_bound(tvol, tlo, tinv, x0, x1, x2) <= cutoff:
            val, gx, gy, gz = _trilinear_one(tvol, tlo, tinv, x0, x1, x2, True)
            if val < best:
                best = val
                nx, ny, nz = gx, gy, gz
                part = 1
    n = np.sqrt(nx * nx + ny * ny + nz * nz)
    if n > _EPS:
        nx /= n
        ny /= n
        nz /= n
    else:
        nx, ny, nz = 0.0, 1.0, 0.0
    return best, nx, ny, nz, part


@numba.njit(cache=True, inline="always")
def _band_cholesky(Lb, n, b):
    """In-place Cholesky factor of a symmetric positive definite band matrix of half-bandwidth ``b``
    stored by rows, ``Lb[i, k] = A[i, i - k]`` (k = 0..b); afterwards ``Lb[i, k] = L[i, i - k]``."""
    for i in range(n):
        for k in range(min(i, b), -1, -1):
            j = i - k
            s = Lb[i, k]
            for q in range(max(0, i - b), j):
                s -= Lb[i, i - q] * Lb[j, j - q]
            if k == 0:
                Lb[i, 0] = np.sqrt(max(s, 1e-300))
            else:
                Lb[i, k] = s / Lb[j, 0]


@numba.njit(cache=True, inline="always")
def _band_solve(Lb, n, b, r):
    """Solve ``L L^T y = r`` in place for the three columns of ``r [n, 3]`` (factor from :func:`_band_cholesky`)."""
    for i in range(n):
        for c in range(3):
            s = r[i, c]
            for q in range(max(0, i - b), i):
                s -= Lb[i, i - q] * r[q, c]
            r[i, c] = s / Lb[i, 0]
    for i in range(n - 1, -1, -1):
        for c in range(3):
            s = r[i, c]
            for q in range(i + 1, min(n, i + b + 1)):
                s -= Lb[q, q - i] * r[q, c]
            r[i, c] = s / Lb[i, 0]


@numba.njit(cache=True, inline="always")
def _damp_window(x, v, mass, inv_mass, p, j, W, k):
    """Pull the velocities of window ``j``'s free vertices a fraction ``k`` towards the window's
    best-fit rigid velocity (mass-weighted linear and angular momentum). What is removed carries no
    linear or angular momentum, so a strand moving rigidly (swinging, turning) is not slowed at all:
    only deformation (bending, twisting) is damped."""
    mt = 0.0
    c0 = 0.0
    c1 = 0.0
    c2 = 0.0
    u0 = 0.0
    u1 = 0.0
    u2 = 0.0
    for i in range(j, j + W):
        m = mass[p, i]
        mt += m
        c0 += m * x[p, i, 0]
        c1 += m * x[p, i, 1]
        c2 += m * x[p, i, 2]
        u0 += m * v[p, i, 0]
        u1 += m * v[p, i, 1]
        u2 += m * v[p, i, 2]
    c0 /= mt
    c1 /= mt
    c2 /= mt
    u0 /= mt
    u1 /= mt
    u2 /= mt
    # angular momentum about the centroid and inertia tensor
    l0 = 0.0
    l1 = 0.0
    l2 = 0.0
    i00 = 0.0
    i01 = 0.0
    i02 = 0.0
    i11 = 0.0
    i12 = 0.0
    i22 = 0.0
    for i in range(j, j + W):
        m = mass[p, i]
        r0 = x[p, i, 0] - c0
        r1 = x[p, i, 1] - c1
        r2 = x[p, i, 2] - c2
        w0 = v[p, i, 0] - u0
        w1 = v[p, i, 1] - u1
        w2 = v[p, i, 2] - u2
        l0 += m * (r1 * w2 - r2 * w1)
        l1 += m * (r2 * w0 - r0 * w2)
        l2 += m * (r0 * w1 - r1 * w0)
        rr = r0 * r0 + r1 * r1 + r2 * r2
        i00 += m * (rr - r0 * r0)
        i11 += m * (rr - r1 * r1)
        i22 += m * (rr - r2 * r2)
        i01 -= m * r0 * r1
        i02 -= m * r0 * r2
        i12 -= m * r1 * r2
    # a straight window has no inertia about its axis (and no momentum about it): regularise
    eps = 1e-9 * (i00 + i11 + i22) + 1e-300
    i00 += eps
    i11 += eps
    i22 += eps
    a00 = i11 * i22 - i12 * i12
    a01 = i02 * i12 - i01 * i22
    a02 = i01 * i12 - i02 * i11
    a11 = i00 * i22 - i02 * i02
    a12 = i01 * i02 - i00 * i12
    a22 = i00 * i11 - i01 * i01
    det = i00 * a00 + i01 * a01 + i02 * a02
    o0 = (a00 * l0 + a01 * l1 + a02 * l2) / det
    o1 = (a01 * l0 + a11 * l1 + a12 * l2) / det
    o2 = (a02 * l0 + a12 * l1 + a22 * l2) / det
    for i in range(j, j + W):
        if inv_mass[p, i] <= 0.0:
            continue
        r0 = x[p, i, 0] - c0
        r1 = x[p, i, 1] - c1
        r2 = x[p, i, 2] - c2
        v[p, i, 0] -= k * (v[p, i, 0] - u0 - (o1 * r2 - o2 * r1))
        v[p, i, 1] -= k * (v[p, i, 1] - u1 - (o2 * r0 - o0 * r2))
        v[p, i, 2] -= k * (v[p, i, 2] - u2 - (o0 * r1 - o1 * r0))


@numba.njit(cache=True, inline="always")
def _stretch(x, xp, shake, p, V, s0, nfix, inv_mass, rest_len, stretch_alpha, en, nn, lo, dg, up, rh, cp):
    """All segment lengths of strand ``p`` at once (segments s0..V-2): one Newton step of the
    tridiagonal system (J W N^T + alpha) dlam = -C (Thomas algorithm; Deul et al. 2018 solve rods
    directly too). The corrections act along the segment directions at the *start* of the substep
    (``xp``), as in SHAKE (Ryckaert et al. 1977), not along the current ones as in PBD: projecting
    along the current directions is implicit Euler on the constraint forces and damped a swinging
    strand at a rate ~omega^2 h (a 5 cm pendulum lost 60% of its energy per second at 16 substeps)."""
    for j in range(s0, V - 1):
        dx = x[p, j + 1, 0] - x[p, j, 0]
        dy = x[p, j + 1, 1] - x[p, j, 1]
        dz = x[p, j + 1, 2] - x[p, j, 2]
        ln = np.sqrt(dx * dx + dy * dy + dz * dz)
        if ln > _EPS:
            en[j, 0], en[j, 1], en[j, 2] = dx / ln, dy / ln, dz / ln
        else:
            en[j, 0], en[j, 1], en[j, 2] = 0.0, 0.0, 0.0
        ox = xp[j + 1, 0] - xp[j, 0]
        oy = xp[j + 1, 1] - xp[j, 1]
        oz = xp[j + 1, 2] - xp[j, 2]
        lo_ = np.sqrt(ox * ox + oy * oy + oz * oz)
        dot = (ox * en[j, 0] + oy * en[j, 1] + oz * en[j, 2]) / lo_ if lo_ > _EPS else 0.0
        if shake and dot > 0.5:
            nn[j, 0], nn[j, 1], nn[j, 2] = ox / lo_, oy / lo_, oz / lo_
        else:  # turned by more than 60 degrees in one substep (extreme input): PBD's direction
            nn[j, 0], nn[j, 1], nn[j, 2] = en[j, 0], en[j, 1], en[j, 2]
        rh[j] = -(ln - rest_len[p, j]) if ln > _EPS else 0.0
    for j in range(s0, V - 1):
        wa = inv_mass[p, j]
        wb = inv_mass[p, j + 1]
        dg[j] = (wa + wb) * (en[j, 0] * nn[j, 0] + en[j, 1] * nn[j, 1] + en[j, 2] * nn[j, 2]) + stretch_alpha + 1e-12
        lo[j] = -wa * (en[j, 0] * nn[j - 1, 0] + en[j, 1] * nn[j - 1, 1] + en[j, 2] * nn[j - 1, 2]) if j > s0 else 0.0
        up[j] = -wb * (en[j, 0] * nn[j + 1, 0] + en[j, 1] * nn[j + 1, 1] + en[j, 2] * nn[j + 1, 2]) if j + 1 < V - 1 else 0.0
    # forward sweep
    for j in range(s0, V - 1):
        if j > s0:
            m = dg[j] - lo[j] * cp[j - 1]
            rh[j] = (rh[j] - lo[j] * rh[j - 1]) / m
            cp[j] = up[j] / m
        else:
            rh[j] = rh[j] / dg[j]
            cp[j] = up[j] / dg[j]
    # back substitution: rh becomes dlam
    for j in range(V - 3, s0 - 1, -1):
        rh[j] -= cp[j] * rh[j + 1]
    for i in range(nfix, V):
        w = inv_mass[p, i]
        l1 = rh[i - 1]
        l2 = rh[i] if i < V - 1 else 0.0
        for c in range(3):
            x[p, i, c] += w * (nn[i - 1, c] * l1 - (nn[i, c] * l2 if i < V - 1 else 0.0))


@numba.njit(cache=True)
def _strand(p, x, v, qs, anchors, nfix, rest, rest_len, inv_len, seg_mid, inv_mass, mass, bend_weight, kappa0,
            curvature_rest, window, rot_iters, twist_reg,
            Rs, Ts, h, gravity, stretch_alpha, iterations, air_factor, internal_factor, max_velocity,
            friction, margin, strict_length,
            has_head, hvol, hlo, hinv, has_torso, tvol, tlo, tinv, status):
    """All substeps of one frame for strand ``p`` (see :func:`step_frame`)."""
    V = x.shape[1]
    nsub = Rs.shape[0] - 1
    gx, gy, gz = gravity[0], gravity[1], gravity[2]
    xp = np.empty((V, 3))
    W = min(window, V)
    A = np.empty((3, 3))
    Q = np.empty((3, 3))
    Qp = np.empty((3, 3))
    # bending: the banded system (M + h^2 K) of the free vertices (K = D^T diag(B / l) D, D the
    # curvature operator below), constant, so it is factored once per frame
    nf = V - nfix
    bw = 2
    bend = bend_weight[p] > 0.0 and nf > 0 and V >= 3
    curved = curvature_rest[p] > 0.0
    Lb = np.zeros((max(nf, 1), bw + 1))
    rhs = np.zeros((max(nf, 1), 3))
    kap = np.zeros((V, 3))  # curvature residual D x - Q kappa0 at each interior vertex
    tgt = np.zeros((V, 3))  # rotated rest curvature
    K = max(W - 2, 1)  # curvature vertices per window
    nreg = V - 1 - K
    nwin = np.zeros(V)
    _window_counts(V, K, nwin)
    lamf = np.zeros((V, 3))  # accumulated bending force x h^2 of this substep (XPBD's J^T lambda)
    if bend:
        for i in range(nfix, V):
            Lb[i - nfix, 0] = mass[p, i]
        for i in range(1, V - 1):
            wi = bend_weight[p] / seg_mid[p, i]
            # D row i: x_{i-1} / l_{i-1} - x_i (1 / l_{i-1} + 1 / l_i) + x_{i+1} / l_i
            d0 = inv_len[p, i - 1]
            d2 = inv_len[p, i]
            d1 = -(d0 + d2)
            for a in range(3):
                va = i - 1 + a
                if va < nfix:
                    continue
                ca = d0 if a == 0 else (d1 if a == 1 else d2)
                for b in range(a + 1):
                    vb = i - 1 + b
                    if vb < nfix:
                        continue
                    cb_ = d0 if b == 0 else (d1 if b == 1 else d2)
                    Lb[va - nfix, va - vb] += wi * ca * cb_
        _band_cholesky(Lb, nf, bw)
    # tridiagonal stretch solve over the segments that touch a free vertex
    s0 = nfix - 1
    en = np.zeros((V, 3))
    nn = np.zeros((V, 3))
    lo = np.zeros(V)
    up = np.zeros(V)
    dg = np.zeros(V)
    rh = np.zeros(V)
    cp = np.zeros(V)
    # contact planes found this substep (for the length post-stabilisation)
    cn = np.zeros((V, 3))
    cb = np.zeros(V)
    hit = np.zeros(V, np.bool_)
    bad = False
    for s in range(nsub):
        R = Rs[s + 1]
        T = Ts[s + 1]
        # 1. kinematic vertices (root, and the next one for a clamped root) follow the head
        for a in range(nfix):
            ax, ay, az = anchors[p, a, 0], anchors[p, a, 1], anchors[p, a, 2]
            for c in range(3):
                xp[a, c] = x[p, a, c]
                x[p, a, c] = R[c, 0] * ax + R[c, 1] * ay + R[c, 2] * az + T[c]
        # 2. predict
        for i in range(nfix, V):
            v0 = v[p, i, 0] + gx * h
            v1 = v[p, i, 1] + gy * h
            v2 = v[p, i, 2] + gz * h
            sp = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            if sp > max_velocity:
                f = max_velocity / sp
                v0 *= f
                v1 *= f
                v2 *= f
            xp[i, 0] = x[p, i, 0]
            xp[i, 1] = x[p, i, 1]
            xp[i, 2] = x[p, i, 2]
            x[p, i, 0] += v0 * h
            x[p, i, 1] += v1 * h
            x[p, i, 2] += v2 * h
        for i in range(V):
            lamf[i, 0] = 0.0
            lamf[i, 1] = 0.0
            lamf[i, 2] = 0.0
        for it in range(iterations):
            # 3a. stretch (direct, see _stretch), before the bending solve, so that the bending Newton
            #     step sees length-consistent positions and a static strand settles at its equilibrium;
            #     and again after it, so that the velocities see consistent lengths (the bending step
            #     changes lengths a little; left to the position-only post-stabilisation, that change
            #     would stay in the velocities: a curly strand crept instead of resting)
            _stretch(x, xp, True, p, V, s0, nfix, inv_mass, rest_len, stretch_alpha, en, nn, lo, dg, up, rh, cp)
            # 3b. bending (discrete elastica): the curvature vector at vertex i is the change of the
            #     unit tangent, D x_i = e_i / l_i - e_{i-1} / l_{i-1} (exact for inextensible strands),
            #     pulled towards its rest value kappa0_i (head frame) turned by the rotation of the shape
            #     window around vertex i; energy sum_i B |D x_i - Q_i kappa0_i|^2 / (2 lbar_i). One Newton
            #     step of the XPBD system (M + h^2 K) dx = -(h^2 grad E + J^T lambda), K constant and
            #     factored above: a direct solve along the strand, so global bending needs no sweeps.
            #     After the stretch block, so that a static strand settles at its exact equilibrium.
            if bend:
                for i in range(1, V - 1):
                    _curvature(x[p], inv_len[p], i, kap[i])
                if curved:
                    # rotations of the curvature windows (Mueller et al. 2016, warm-started), fitted to the
                    # current positions, where the Newton step linearises: the force at fixed rotations is
                    # then the exact gradient of the energy (conservative). The target of vertex i is the
                    # mean over its windows of Q_w kappa0_i.
                    for r in range(3):
                        for c in range(3):
                            Qp[r, c] = R[r, c]
                    for i in range(V):
                        tgt[i, 0] = 0.0
                        tgt[i, 1] = 0.0
                        tgt[i, 2] = 0.0
                    for j in range(nreg):
                        _curvature_window(kap, kappa0, seg_mid, nwin, p, j, K, A, Qp, twist_reg)
                        _extract_rotation(A, qs, p, j, rot_iters, Q)
                        for r in range(3):
                            for c in range(3):
                                Qp[r, c] = Q[r, c]
                        for i in range(j + 1, j + K + 1):
                            a0_, a1_, a2_ = kappa0[p, i, 0], kappa0[p, i, 1], kappa0[p, i, 2]
                            f = 1.0 / nwin[i]
                            for c in range(3):
                                tgt[i, c] += f * (Q[c, 0] * a0_ + Q[c, 1] * a1_ + Q[c, 2] * a2_)
                if curved:
                    for i in range(1, V - 1):
                        for c in range(3):
                            kap[i, c] -= tgt[i, c]
                for i in range(nf):
                    for c in range(3):
                        rhs[i, c] = -lamf[i + nfix, c]
                for i in range(1, V - 1):
                    wi = bend_weight[p] / seg_mid[p, i]
                    d0 = inv_len[p, i - 1]
                    d2 = inv_len[p, i]
                    d1 = -(d0 + d2)
                    for c in range(3):
                        g = wi * kap[i, c]
                        if i - 1 >= nfix:
                            rhs[i - 1 - nfix, c] -= d0 * g
                        if i >= nfix:
                            rhs[i - nfix, c] -= d1 * g
                        if i + 1 >= nfix:
                            rhs[i + 1 - nfix, c] -= d2 * g
                _band_solve(Lb, nf, bw, rhs)
                for i in range(nf):
                    m = mass[p, i + nfix]
                    for c in range(3):
                        x[p, i + nfix, c] += rhs[i, c]
                        lamf[i + nfix, c] += m * rhs[i, c]
                _stretch(x, xp, False, p, V, s0, nfix, inv_mass, rest_len, stretch_alpha, en, nn, lo, dg, up, rh, cp)
        # 4. body collision with friction
        Rp = Rs[s]
        Tp = Ts[s]
        for i in range(nfix, V):
            hit[i] = False
            if has_head or has_torso:
                sdf, nx, ny, nz, part = _body_sdf(x[p, i, 0], x[p, i, 1], x[p, i, 2], R, T, has_head, hvol,
                                                  hlo, hinv, has_torso, tvol, tlo, tinv, margin)
                if sdf < margin:
                    pen = margin - sdf
                    hit[i] = True
                    cn[i, 0], cn[i, 1], cn[i, 2] = nx, ny, nz
                    # contact plane (the linearised surface offset by the margin): n . y >= cb
                    cb[i] = nx * x[p, i, 0] + ny * x[p, i, 1] + nz * x[p, i, 2] + pen
                    x[p, i, 0] += pen * nx
                    x[p, i, 1] += pen * ny
                    x[p, i, 2] += pen * nz
                    if friction > 0.0:
                        # Coulomb friction on the displacement relative to the body surface this substep
                        mx = x[p, i, 0] - xp[i, 0]
                        my = x[p, i, 1] - xp[i, 1]
                        mz = x[p, i, 2] - xp[i, 2]
                        if part == 0:
                            # the head-surface point under x moved from Rp q + Tp to R q + T
                            qx = x[p, i, 0] - T[0]
                            qy = x[p, i, 1] - T[1]
                            qz = x[p, i, 2] - T[2]
                            h0 = R[0, 0] * qx + R[1, 0] * qy + R[2, 0] * qz
                            h1 = R[0, 1] * qx + R[1, 1] * qy + R[2, 1] * qz
                            h2 = R[0, 2] * qx + R[1, 2] * qy + R[2, 2] * qz
                            mx -= x[p, i, 0] - (Rp[0, 0] * h0 + Rp[0, 1] * h1 + Rp[0, 2] * h2 + Tp[0])
                            my -= x[p, i, 1] - (Rp[1, 0] * h0 + Rp[1, 1] * h1 + Rp[1, 2] * h2 + Tp[1])
                            mz -= x[p, i, 2] - (Rp[2, 0] * h0 + Rp[2, 1] * h1 + Rp[2, 2] * h2 + Tp[2])
                        dn = mx * nx + my * ny + mz * nz
                        tx = mx - dn * nx
                        ty = my - dn * ny
                        tz = mz - dn * nz
                        tl = np.sqrt(tx * tx + ty * ty + tz * tz)
                        if tl > _EPS:
                            f = min(1.0, friction * pen / tl)
                            x[p, i, 0] -= f * tx
                            x[p, i, 1] -= f * ty
                            x[p, i, 2] -= f * tz
        # 5. velocities from positions, then internal damping and air drag
        inv_h = 1.0 / h
        for i in range(V):
            for c in range(3):
                v[p, i, c] = (x[p, i, c] - xp[i, c]) * inv_h
        if internal_factor > 0.0 and W >= 2:
            # internal (deformation) damping: towards each window's rigid velocity, root to tip
            for j in range(nreg):
                _damp_window(x, v, mass, inv_mass, p, j, W, internal_factor)
        for i in range(nfix, V):
            for c in range(3):
                v[p, i, c] *= air_factor
        # 6. length post-stabilisation (positions only, velocities untouched: no energy is injected):
        #    restore each rest length from root to tip, staying on the free side of this substep's
        #    contact planes (the nearest point of the circle sphere ∩ plane when the plain fix would enter)
        if strict_length:
            for i in range(nfix, V):
                L = rest_len[p, i - 1]
                cx, cy, cz = x[p, i - 1, 0], x[p, i - 1, 1], x[p, i - 1, 2]
                dx = x[p, i, 0] - cx
                dy = x[p, i, 1] - cy
                dz = x[p, i, 2] - cz
                ln = np.sqrt(dx * dx + dy * dy + dz * dz)
                if ln <= _EPS:
                    continue
                if not hit[i]:
                    f = L / ln
                    x[p, i, 0] = cx + dx * f
                    x[p, i, 1] = cy + dy * f
                    x[p, i, 2] = cz + dz * f
                    continue
                nx, ny, nz = cn[i, 0], cn[i, 1], cn[i, 2]
                hc = nx * cx + ny * cy + nz * cz - cb[i]  # parent height above the plane
                if hc + L * (nx * dx + ny * dy + nz * dz) / ln >= 0.0:
                    f = L / ln
                    x[p, i, 0] = cx + dx * f
                    x[p, i, 1] = cy + dy * f
                    x[p, i, 2] = cz + dz * f
                elif -L < hc < L:
                    dn = dx * nx + dy * ny + dz * nz
                    ux = dx - dn * nx
                    uy = dy - dn * ny
                    uz = dz - dn * nz
                    ul = np.sqrt(ux * ux + uy * uy + uz * uz)
                    if ul <= _EPS:
                        # the edge is along the normal: any direction on the circle will do
                        if abs(nx) < 0.9:
                            ux, uy, uz = 0.0, -nz, ny
                        else:
                            ux, uy, uz = nz, 0.0, -nx
                        ul = np.sqrt(ux * ux + uy * uy + uz * uz)
                    r = np.sqrt(L * L - hc * hc) / ul
                    x[p, i, 0] = cx - hc * nx + r * ux
                    x[p, i, 1] = cy - hc * ny + r * uy
                    x[p, i, 2] = cz - hc * nz + r * uz
                else:
                    # the parent sits more than a segment below this plane: keep the length and go as far
                    # out as it allows (for a zero-length segment: stay welded to the parent)
                    x[p, i, 0] = cx + L * nx
                    x[p, i, 1] = cy + L * ny
                    x[p, i, 2] = cz + L * nz
        # 7. guard: stop this strand at the first non-finite value (reported through status)
        for i in range(V):
            if not (np.isfinite(x[p, i, 0]) and np.isfinite(x[p, i, 1]) and np.isfinite(x[p, i, 2])):
                bad = True
                break
        if bad:
            break
    status[p] = 1 if bad else 0



@numba.njit(cache=True, parallel=True)
def step_frame(x, v, qs, anchors, nfix, rest, rest_len, inv_len, seg_mid, inv_mass, mass, bend_weight, kappa0,
               curvature_rest, window, rot_iters, twist_reg,
               Rs, Ts, h, gravity, stretch_alpha, iterations, air_factor, internal_factor, max_velocity,
               friction, margin, strict_length,
               has_head, hvol, hlo, hinv, has_torso, tvol, tlo, tinv, status):
    """Advance every strand by ``Rs.shape[0] - 1`` substeps of length ``h``.

    x, v: [S, V, 3] float64 state (updated in place); qs: [S, V - W + 1, 4] window rotations (wxyz)
    anchors: [S, 2, 3] head-frame positions of the root and the vertex after it; the first ``nfix``
        (1 pinned root, 2 clamped root) are kinematic
    rest: [S, V, 3] rest shape; rest_len: [S, V-1]; inv_mass, mass: [S, V] (inv_mass 0 for the
        kinematic vertices; masses per unit linear density)
    inv_len: [S, V-1] inverse rest segment lengths (floored); seg_mid: [S, V] rest length per vertex
        (mean of the two adjacent segments)
    bend_weight: [S] bending stiffness x h^2 (B h^2, <= 0 disables bending); kappa0: [S, V, 3] rest
        curvature vectors D x0 (head frame); curvature_rest: [S] > 0 where a strand has rest curvature
        (only those need the window rotations)
    Rs, Ts: [n+1, 3, 3], [n+1, 3] head transform (x -> R x + T) at the start and the end of each substep
    air_factor: velocity factor of the air drag per substep; internal_factor: fraction of a window's
        deformation velocity removed per window pass
    status: [S] int32 out: 0 ok, 1 non-finite values were met (the caller raises)
    """
    # the parallel loop stays tiny: numba's parfor passes are slow on large bodies
    for p in numba.prange(x.shape[0]):
        _strand(p, x, v, qs, anchors, nfix, rest, rest_len, inv_len, seg_mid, inv_mass, mass, bend_weight, kappa0,
                curvature_rest, window, rot_iters,
                twist_reg, Rs, Ts, h, gravity, stretch_alpha, iterations, air_factor, internal_factor,
                max_velocity, friction, margin, strict_length, has_head, hvol, hlo, hinv, has_torso, tvol, tlo,
                tinv, status)
