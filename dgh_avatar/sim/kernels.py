"""Numba kernels of the XPBD strand simulator.

Strands do not interact with each other, so one thread takes one strand through *all* substeps of
a frame (``prange`` over strands): the strand's data stay in cache and the frame is one kernel call.
Each strand is computed in the same order whatever the thread count, so results are bit-identical
between runs and thread counts.

State is float64 (positions, velocities); volumes are float32.
"""
from __future__ import annotations

import numba
import numpy as np

from ..volume import _trilinear_one

_EPS = 1e-12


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
def _window_fit(x, rest, sm_mass, p, j, W, A, Qprev, kappa):
    """Weighted centroids (current c, rest r) of window ``j`` (vertices j..j+W-1) of strand ``p`` and
    ``A = sum m (x - c)(x0 - r)^T + kappa * sum m |x0 - r|^2 * Qprev`` (kinematic vertices weigh a lot:
    they anchor the root window). The small ``Qprev`` term (the root-ward window's rotation, or the
    head's) makes the best-fit rotation unique for straight windows, whose twist the shape alone does
    not fix: twist is then carried along from the root, and tracking and a fresh fit agree."""
    mt = 0.0
    c0 = 0.0
    c1 = 0.0
    c2 = 0.0
    r0 = 0.0
    r1 = 0.0
    r2 = 0.0
    for i in range(j, j + W):
        m = sm_mass[p, i]
        mt += m
        c0 += m * x[p, i, 0]
        c1 += m * x[p, i, 1]
        c2 += m * x[p, i, 2]
        r0 += m * rest[p, i, 0]
        r1 += m * rest[p, i, 1]
        r2 += m * rest[p, i, 2]
    c0 /= mt
    c1 /= mt
    c2 /= mt
    r0 /= mt
    r1 /= mt
    r2 /= mt
    for r in range(3):
        for c in range(3):
            A[r, c] = 0.0
    spread = 0.0
    for i in range(j, j + W):
        m = sm_mass[p, i]
        e0 = m * (x[p, i, 0] - c0)
        e1 = m * (x[p, i, 1] - c1)
        e2 = m * (x[p, i, 2] - c2)
        f0 = rest[p, i, 0] - r0
        f1 = rest[p, i, 1] - r1
        f2 = rest[p, i, 2] - r2
        A[0, 0] += e0 * f0
        A[0, 1] += e0 * f1
        A[0, 2] += e0 * f2
        A[1, 0] += e1 * f0
        A[1, 1] += e1 * f1
        A[1, 2] += e1 * f2
        A[2, 0] += e2 * f0
        A[2, 1] += e2 * f1
        A[2, 2] += e2 * f2
        if i >= 2:  # the kinematic vertices' huge weights would swamp the scale
            spread += m * (f0 * f0 + f1 * f1 + f2 * f2)
    k = kappa * spread
    for r in range(3):
        for c in range(3):
            A[r, c] += k * Qprev[r, c]
    return c0, c1, c2, r0, r1, r2


@numba.njit(cache=True, parallel=True)
def fit_rotations(x, rest, sm_mass, window, qs, iters, R, kappa):
    """Best-fit rotation of every shape window for the positions ``x`` (``qs [S, nreg, 4]`` wxyz,
    warm-started from its content and refined by ``iters`` iterations): used on reset, so that a
    strand started in a deformed (e.g. settled) shape is at equilibrium from the first substep."""
    V = x.shape[1]
    W = min(window, V)
    for p in numba.prange(x.shape[0]):
        A = np.empty((3, 3))
        Q = np.empty((3, 3))
        Qp = np.empty((3, 3))
        for r in range(3):
            for c in range(3):
                Qp[r, c] = R[r, c]
        for j in range(V - W + 1):
            _window_fit(x, rest, sm_mass, p, j, W, A, Qp, kappa)
            _extract_rotation(A, qs, p, j, iters, Q)
            for r in range(3):
                for c in range(3):
                    Qp[r, c] = Q[r, c]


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


@numba.njit(cache=True)
def _strand(p, x, v, qs, anchors, rest, rest_len, inv_mass, sm_mass, alpha_shape, window, rot_iters, twist_reg,
            Rs, Ts, h, gravity, stretch_alpha, iterations, air_factor, internal_factor, max_velocity,
            friction, margin, strict_length,
            has_head, hvol, hlo, hinv, has_torso, tvol, tlo, tinv, status):
    """All substeps of one frame for strand ``p`` (see :func:`step_frame`)."""
    V = x.shape[1]
    nsub = Rs.shape[0] - 1
    gx, gy, gz = gravity[0], gravity[1], gravity[2]
    xp = np.empty((V, 3))
    W = min(window, V)
    nreg = V - W + 1
    lam = np.zeros((nreg, W, 3))
    A = np.empty((3, 3))
    Q = np.empty((3, 3))
    Qp = np.empty((3, 3))
    # tridiagonal stretch solve
    en = np.zeros((V, 3))
    dg = np.zeros(V)
    od = np.zeros(V)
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
        # 1. kinematic root and second vertex follow the head
        for a in range(2):
            ax, ay, az = anchors[p, a, 0], anchors[p, a, 1], anchors[p, a, 2]
            for c in range(3):
                xp[a, c] = x[p, a, c]
                x[p, a, c] = R[c, 0] * ax + R[c, 1] * ay + R[c, 2] * az + T[c]
        # 2. predict
        for i in range(2, V):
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
        for j in range(nreg):
            for i in range(W):
                lam[j, i, 0] = 0.0
                lam[j, i, 1] = 0.0
                lam[j, i, 2] = 0.0
        for it in range(iterations):
            # 3a. shape: chain shape matching (Rungjiratananon et al. 2012), Gauss-Seidel over the
            #     overlapping windows of W vertices from root to tip. Each window's goal is its rest
            #     shape moved by the best-fit rigid motion (centroid + rotation, the rotation found by
            #     Mueller et al. 2016's iteration warm-started from the last substep). Because that
            #     rotation minimises the window's misfit, pulling to the goal follows the gradient of
            #     a true elastic energy (envelope theorem): stable, shape- and chirality-preserving.
            if alpha_shape[p] >= 0.0:
                for r in range(3):
                    for c in range(3):
                        Qp[r, c] = R[r, c]
                for j in range(nreg):
                    c0, c1, c2, r0, r1, r2 = _window_fit(x, rest, sm_mass, p, j, W, A, Qp, twist_reg)
                    _extract_rotation(A, qs, p, j, rot_iters, Q)
                    for r in range(3):
                        for c in range(3):
                            Qp[r, c] = Q[r, c]
                    al = alpha_shape[p]
                    for i in range(j, j + W):
                        w = inv_mass[p, i]
                        if w <= 0.0:
                            continue
                        f0 = rest[p, i, 0] - r0
                        f1 = rest[p, i, 1] - r1
                        f2 = rest[p, i, 2] - r2
                        # per-vertex compliance alpha / m (mass-independent response), over h^2 already
                        at = al * w
                        ii = i - j
                        for c in range(3):
                            g = Q[c, 0] * f0 + Q[c, 1] * f1 + Q[c, 2] * f2 + (c0 if c == 0 else (c1 if c == 1 else c2))
                            Cc = x[p, i, c] - g
                            dl = (-Cc - at * lam[j, ii, c]) / (w + at)
                            lam[j, ii, c] += dl
                            x[p, i, c] += w * dl
            # 3b. stretch: all segment lengths at once, one Newton step of the tridiagonal system
            #     (J W J^T + alpha) dlam = -C (Thomas algorithm), as in Deul et al. 2018 for rods
            for j in range(1, V - 1):
                dx = x[p, j + 1, 0] - x[p, j, 0]
                dy = x[p, j + 1, 1] - x[p, j, 1]
                dz = x[p, j + 1, 2] - x[p, j, 2]
                ln = np.sqrt(dx * dx + dy * dy + dz * dz)
                if ln > _EPS:
                    en[j, 0], en[j, 1], en[j, 2] = dx / ln, dy / ln, dz / ln
                else:
                    en[j, 0], en[j, 1], en[j, 2] = 0.0, 0.0, 0.0
                dg[j] = inv_mass[p, j] + inv_mass[p, j + 1] + stretch_alpha + 1e-12
                rh[j] = -(ln - rest_len[p, j]) if ln > _EPS else 0.0
                if j > 1:
                    od[j] = -inv_mass[p, j] * (en[j - 1, 0] * en[j, 0] + en[j - 1, 1] * en[j, 1]
                                               + en[j - 1, 2] * en[j, 2])
            # forward sweep
            cp[1] = 0.0
            for j in range(1, V - 1):
                if j > 1:
                    m = dg[j] - od[j] * cp[j - 1]
                    rh[j] = (rh[j] - od[j] * rh[j - 1]) / m
                    cp[j] = od[j + 1] / m if j + 1 < V - 1 else 0.0
                else:
                    rh[j] = rh[j] / dg[j]
                    cp[j] = od[j + 1] / dg[j] if j + 1 < V - 1 else 0.0
            # back substitution: rh becomes dlam
            for j in range(V - 3, 0, -1):
                rh[j] -= cp[j] * rh[j + 1]
            for i in range(2, V):
                w = inv_mass[p, i]
                l1 = rh[i - 1]
                l2 = rh[i] if i < V - 1 else 0.0
                for c in range(3):
                    x[p, i, c] += w * (en[i - 1, c] * l1 - (en[i, c] * l2 if i < V - 1 else 0.0))
        # 4. body collision with friction
        Rp = Rs[s]
        Tp = Ts[s]
        for i in range(2, V):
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
        # 5. velocities from positions, then damping (tip to root: parents still undamped)
        inv_h = 1.0 / h
        for i in range(V):
            for c in range(3):
                v[p, i, c] = (x[p, i, c] - xp[i, c]) * inv_h
        for i in range(V - 1, 1, -1):
            for c in range(3):
                vi = v[p, i, c]
                vi -= internal_factor * (vi - v[p, i - 1, c])
                v[p, i, c] = vi * air_factor
        # 6. length post-stabilisation (positions only, velocities untouched: no energy is injected):
        #    restore each rest length from root to tip, staying on the free side of this substep's
        #    contact planes (the nearest point of the circle sphere ∩ plane when the plain fix would enter)
        if strict_length:
            for i in range(2, V):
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
def step_frame(x, v, qs, anchors, rest, rest_len, inv_mass, sm_mass, alpha_shape, window, rot_iters, twist_reg,
           Rs, Ts, h, gravity, stretch_alpha, iterations, air_factor, internal_factor, max_velocity,
           friction, margin, strict_length,
           has_head, hvol, hlo, hinv, has_torso, tvol, tlo, tinv, status):
    """Advance every strand by ``Rs.shape[0] - 1`` substeps of length ``h``.

    x, v: [S, V, 3] float64 state (updated in place)
    anchors: [S, 2, 3] head-frame positions of the root and the vertex after it (kinematic)
    rest_dir: [S, V-1, 3] unit rest edge directions in the head frame (0 for zero-length edges)
    rest_len: [S, V-1]; inv_mass: [S, V] (0 for the kinematic vertices); alpha_bend: [S, V-1]
        bending compliance per edge (already divided by h^2)
    Rs, Ts: [n+1, 3, 3], [n+1, 3] head transform (x -> R x + T) at the start and the end of each substep
    status: [S] int32 out: 0 ok, 1 non-finite values were met (the caller raises)
    """
    # the parallel loop stays tiny: numba's parfor passes are slow on large bodies
    for p in numba.prange(x.shape[0]):
        _strand(p, x, v, qs, anchors, rest, rest_len, inv_mass, sm_mass, alpha_shape, window, rot_iters, twist_reg, Rs, Ts, h, gravity, stretch_alpha, iterations, air_factor, internal_factor, max_velocity, friction, margin, strict_length, has_head, hvol, hlo, hinv, has_torso, tvol, tlo, tinv, status)
