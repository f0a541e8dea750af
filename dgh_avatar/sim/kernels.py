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
def _transport(F, ax, ay, az, bx, by, bz):
    """Parallel transport: F <- Rot(a -> b) @ F, the minimal rotation taking unit a to unit b."""
    c = ax * bx + ay * by + az * bz
    vx = ay * bz - az * by
    vy = az * bx - ax * bz
    vz = ax * by - ay * bx
    if c > 1.0 - 1e-12:
        return
    if c < -1.0 + 1e-9:
        # half turn about an axis perpendicular to a: R = 2 u u^T - I
        if abs(ax) < 0.9:
            ux, uy, uz = 0.0, -az, ay  # a x e_x
        else:
            ux, uy, uz = az, 0.0, -ax  # a x e_y
        nrm = np.sqrt(ux * ux + uy * uy + uz * uz)
        ux /= nrm
        uy /= nrm
        uz /= nrm
        for j in range(3):
            f0, f1, f2 = F[0, j], F[1, j], F[2, j]
            d = 2.0 * (ux * f0 + uy * f1 + uz * f2)
            F[0, j] = d * ux - f0
            F[1, j] = d * uy - f1
            F[2, j] = d * uz - f2
        return
    k = 1.0 / (1.0 + c)
    # R = I + [v]x + k [v]x^2 ; apply to each column of F
    for j in range(3):
        f0, f1, f2 = F[0, j], F[1, j], F[2, j]
        # w = v x f
        w0 = vy * f2 - vz * f1
        w1 = vz * f0 - vx * f2
        w2 = vx * f1 - vy * f0
        # v x w
        u0 = vy * w2 - vz * w1
        u1 = vz * w0 - vx * w2
        u2 = vx * w1 - vy * w0
        F[0, j] = f0 + w0 + k * u0
        F[1, j] = f1 + w1 + k * u1
        F[2, j] = f2 + w2 + k * u2


@numba.njit(cache=True)
def rest_frames(rest, out_local, out_d0):
    """Rest edge vectors in the Bishop frame of the previous edge.

    rest: [S, V, 3] canonical strands (head frame); out_local: [S, V-1, 3]; out_d0: [S, 3] the first
    non-degenerate rest edge direction, where the transport starts (edge 0 unless it has zero length).
    Edge 0's frame is the head frame (identity); edge k's frame is edge k-1's carried by the minimal
    rotation between their directions, so every frame maps d0 to its edge's direction. Zero-length
    edges keep the previous frame."""
    S, V = rest.shape[0], rest.shape[1]
    for p in range(S):
        dx, dy, dz = 0.0, 1.0, 0.0
        for k in range(V - 1):
            ex = rest[p, k + 1, 0] - rest[p, k, 0]
            ey = rest[p, k + 1, 1] - rest[p, k, 1]
            ez = rest[p, k + 1, 2] - rest[p, k, 2]
            ln = np.sqrt(ex * ex + ey * ey + ez * ez)
            if ln > _EPS:
                dx, dy, dz = ex / ln, ey / ln, ez / ln
                break
        out_d0[p, 0], out_d0[p, 1], out_d0[p, 2] = dx, dy, dz
        F = np.eye(3)
        for k in range(V - 1):
            ex = rest[p, k + 1, 0] - rest[p, k, 0]
            ey = rest[p, k + 1, 1] - rest[p, k, 1]
            ez = rest[p, k + 1, 2] - rest[p, k, 2]
            # local = F^T e
            out_local[p, k, 0] = F[0, 0] * ex + F[1, 0] * ey + F[2, 0] * ez
            out_local[p, k, 1] = F[0, 1] * ex + F[1, 1] * ey + F[2, 1] * ez
            out_local[p, k, 2] = F[0, 2] * ex + F[1, 2] * ey + F[2, 2] * ez
            ln = np.sqrt(ex * ex + ey * ey + ez * ez)
            if ln > _EPS:
                ex /= ln
                ey /= ln
                ez /= ln
                _transport(F, dx, dy, dz, ex, ey, ez)
                dx, dy, dz = ex, ey, ez


@numba.njit(cache=True, inline="always")
def _fix_length(x, p, i, L):
    """Move x[p, i] along its edge so that |x[p, i] - x[p, i-1]| = L (follow-the-leader)."""
    dx = x[p, i, 0] - x[p, i - 1, 0]
    dy = x[p, i, 1] - x[p, i - 1, 1]
    dz = x[p, i, 2] - x[p, i - 1, 2]
    ln = np.sqrt(dx * dx + dy * dy + dz * dz)
    if ln > _EPS:
        f = L / ln
        x[p, i, 0] = x[p, i - 1, 0] + dx * f
        x[p, i, 1] = x[p, i - 1, 1] + dy * f
        x[p, i, 2] = x[p, i - 1, 2] + dz * f


@numba.njit(cache=True, inline="always")
def _body_sdf(x0, x1, x2, R, T, has_head, hvol, hlo, hinv, has_torso, tvol, tlo, tinv):
    """Posed body SDF = min(head part in the head frame, torso in the world).

    Returns (sdf, nx, ny, nz, part) with the world-space unit normal; part 0 = head, 1 = torso, -1 none."""
    best = 1e30
    nx, ny, nz = 0.0, 1.0, 0.0
    part = -1
    if has_head:
        # head-frame point: R^T (x - T)
        dx, dy, dz = x0 - T[0], x1 - T[1], x2 - T[2]
        h0 = R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz
        h1 = R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz
        h2 = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz
        val, gx, gy, gz = _trilinear_one(hvol, hlo, hinv, h0, h1, h2, True)
        if val < best:
            best = val
            nx = R[0, 0] * gx + R[0, 1] * gy + R[0, 2] * gz
            ny = R[1, 0] * gx + R[1, 1] * gy + R[1, 2] * gz
            nz = R[2, 0] * gx + R[2, 1] * gy + R[2, 2] * gz
            part = 0
    if has_torso:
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
def _strand(p, x, v, anchors, d0, rest_local, rest_len, inv_mass, alpha_bend,
           Rs, Ts, h, gravity, stretch_alpha, iterations, air_factor, internal_factor, max_velocity,
           friction, margin, strict_length,
           has_head, hvol, hlo, hinv, has_torso, tvol, tlo, tinv, status):
    """All substeps of one frame for strand ``p`` (see :func:`step_frame`)."""
    S, V = x.shape[0], x.shape[1]
    nsub = Rs.shape[0] - 1
    gx, gy, gz = gravity[0], gravity[1], gravity[2]
    xp = np.empty((V, 3))
    lam_s = np.zeros(V)
    lam_b = np.zeros((V, 3))
    F = np.empty((3, 3))
    Rr = np.empty((3, 3))
    M = np.empty((3, 3))
    tmp = np.empty((3, 3))
    dl3 = np.empty(3)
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
        # 3. constraints, Gauss-Seidel from root to tip
        for i in range(V):
            lam_s[i] = 0.0
            lam_b[i, 0] = 0.0
            lam_b[i, 1] = 0.0
            lam_b[i, 2] = 0.0
        for it in range(iterations):
            for r in range(3):
                for c in range(3):
                    F[r, c] = R[r, c]
            # the frame of edge 0 is the head's; it maps the rest direction d0 to the head-rotated one
            px = R[0, 0] * d0[p, 0] + R[0, 1] * d0[p, 1] + R[0, 2] * d0[p, 2]
            py = R[1, 0] * d0[p, 0] + R[1, 1] * d0[p, 1] + R[1, 2] * d0[p, 2]
            pz = R[2, 0] * d0[p, 0] + R[2, 1] * d0[p, 1] + R[2, 2] * d0[p, 2]
            for k in range(1, V - 1):
                a = k
                b = k + 1
                wa = inv_mass[p, a]
                wb = inv_mass[p, b]
                wsum = wa + wb
                if wsum <= 0.0:
                    continue
                # stretch: C = |x_b - x_a| - L
                dx = x[p, b, 0] - x[p, a, 0]
                dy = x[p, b, 1] - x[p, a, 1]
                dz = x[p, b, 2] - x[p, a, 2]
                ln = np.sqrt(dx * dx + dy * dy + dz * dz)
                if ln > _EPS:
                    C = ln - rest_len[p, k]
                    dl = (-C - stretch_alpha * lam_s[k]) / (wsum + stretch_alpha)
                    lam_s[k] += dl
                    f = dl / ln
                    x[p, b, 0] += wb * f * dx
                    x[p, b, 1] += wb * f * dy
                    x[p, b, 2] += wb * f * dz
                    x[p, a, 0] -= wa * f * dx
                    x[p, a, 1] -= wa * f * dy
                    x[p, a, 2] -= wa * f * dz
                # bend: C = e_k - M e_{k-1}, M = (L_k / L_{k-1}) F Rrel F^T with F the transported frame
                # of edge k-1 and Rrel the rest turn from edge k-1 to edge k in that frame (lagged, so C
                # is linear in the three vertices; momentum-conserving: the weights sum to zero)
                ab = alpha_bend[p, k]
                Lp = rest_len[p, k - 1]
                if ab >= 0.0 and Lp > _EPS and rest_len[p, k] > _EPS:
                    sc = rest_len[p, k] / Lp
                    o = k - 1
                    wo = inv_mass[p, o]
                    # Rrel = minimal rotation d0 -> c_k (both in rest-local coordinates)
                    ck0 = rest_local[p, k, 0] / rest_len[p, k]
                    ck1 = rest_local[p, k, 1] / rest_len[p, k]
                    ck2 = rest_local[p, k, 2] / rest_len[p, k]
                    for r in range(3):
                        for c in range(3):
                            Rr[r, c] = 1.0 if r == c else 0.0
                    _transport(Rr, d0[p, 0], d0[p, 1], d0[p, 2], ck0, ck1, ck2)
                    # M = sc * F Rr F^T
                    for r in range(3):
                        for c in range(3):
                            acc = 0.0
                            for q in range(3):
                                acc += Rr[r, q] * F[c, q]
                            tmp[r, c] = acc  # Rr F^T
                    for r in range(3):
                        for c in range(3):
                            acc = 0.0
                            for q in range(3):
                                acc += F[r, q] * tmp[q, c]
                            M[r, c] = sc * acc
                    u0 = x[p, a, 0] - x[p, o, 0]
                    u1 = x[p, a, 1] - x[p, o, 1]
                    u2 = x[p, a, 2] - x[p, o, 2]
                    den = wb + wa * (1.0 + sc) * (1.0 + sc) + wo * sc * sc + ab
                    for c in range(3):
                        Cc = x[p, b, c] - x[p, a, c] - (M[c, 0] * u0 + M[c, 1] * u1 + M[c, 2] * u2)
                        dlc = (-Cc - ab * lam_b[k, c]) / den
                        lam_b[k, c] += dlc
                        dl3[c] = dlc
                    for c in range(3):
                        mt = M[0, c] * dl3[0] + M[1, c] * dl3[1] + M[2, c] * dl3[2]  # (M^T dl)_c
                        x[p, b, c] += wb * dl3[c]
                        x[p, a, c] -= wa * (dl3[c] + mt)
                        x[p, o, c] += wo * mt
                # carry the frame to edge k
                dx = x[p, b, 0] - x[p, a, 0]
                dy = x[p, b, 1] - x[p, a, 1]
                dz = x[p, b, 2] - x[p, a, 2]
                ln = np.sqrt(dx * dx + dy * dy + dz * dz)
                if ln > _EPS:
                    dx /= ln
                    dy /= ln
                    dz /= ln
                    _transport(F, px, py, pz, dx, dy, dz)
                    px, py, pz = dx, dy, dz
        # 4. exact lengths (follow-the-leader) and body collision with friction, root to tip
        Rp = Rs[s]
        Tp = Ts[s]
        for i in range(2, V):
            L = rest_len[p, i - 1]
            if strict_length:
                _fix_length(x, p, i, L)
            if has_head or has_torso:
                sdf, nx, ny, nz, part = _body_sdf(x[p, i, 0], x[p, i, 1], x[p, i, 2], R, T, has_head, hvol,
                                                  hlo, hinv, has_torso, tvol, tlo, tinv)
                if sdf < margin:
                    pen = margin - sdf
                    # the contact plane (linearised body surface, offset by the margin): n . y >= pb
                    pb = nx * x[p, i, 0] + ny * x[p, i, 1] + nz * x[p, i, 2] + pen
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
                    if strict_length:
                        # back onto the length sphere around the parent, staying on the free side of the
                        # contact plane: the nearest point of the circle (sphere ∩ plane) when needed
                        cx, cy, cz = x[p, i - 1, 0], x[p, i - 1, 1], x[p, i - 1, 2]
                        dx = x[p, i, 0] - cx
                        dy = x[p, i, 1] - cy
                        dz = x[p, i, 2] - cz
                        ln = np.sqrt(dx * dx + dy * dy + dz * dz)
                        hc = nx * cx + ny * cy + nz * cz - pb  # parent height above the plane
                        if ln > _EPS and hc + L * (nx * dx + ny * dy + nz * dz) / ln >= 0.0:
                            f = L / ln  # the plain length fix stays outside
                            x[p, i, 0] = cx + dx * f
                            x[p, i, 1] = cy + dy * f
                            x[p, i, 2] = cz + dz * f
                        elif -L < hc < L:
                            dn = dx * nx + dy * ny + dz * nz
                            ux = dx - dn * nx
                            uy = dy - dn * ny
                            uz = dz - dn * nz
                            ul = np.sqrt(ux * ux + uy * uy + uz * uz)
                            if ul > _EPS:
                                r = np.sqrt(L * L - hc * hc) / ul
                                x[p, i, 0] = cx - hc * nx + r * ux
                                x[p, i, 1] = cy - hc * ny + r * uy
                                x[p, i, 2] = cz - hc * nz + r * uz
                        # else: the parent is deeper than a segment: the length gives way this substep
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
        # 6. guard: stop this strand at the first non-finite value (reported through status)
        for i in range(V):
            if not (np.isfinite(x[p, i, 0]) and np.isfinite(x[p, i, 1]) and np.isfinite(x[p, i, 2])):
                bad = True
                break
        if bad:
            break
    if bad:
        status[p] = 1
    else:
        status[p] = 0


@numba.njit(cache=True, parallel=True)
def step_frame(x, v, anchors, d0, rest_local, rest_len, inv_mass, alpha_bend,
           Rs, Ts, h, gravity, stretch_alpha, iterations, air_factor, internal_factor, max_velocity,
           friction, margin, strict_length,
           has_head, hvol, hlo, hinv, has_torso, tvol, tlo, tinv, status):
    """Advance every strand by ``Rs.shape[0] - 1`` substeps of length ``h``.

    x, v: [S, V, 3] float64 state (updated in place)
    anchors: [S, 2, 3] head-frame positions of the root and the vertex after it (kinematic)
    rest_local: [S, V-1, 3] rest edges in the transported frame (see :func:`rest_frames`)
    rest_len: [S, V-1]; inv_mass: [S, V] (0 for the kinematic vertices); alpha_bend: [S, V-1]
        bending compliance per edge (already divided by h^2)
    Rs, Ts: [n+1, 3, 3], [n+1, 3] head transform (x -> R x + T) at the start and the end of each substep
    status: [S] int32 out: 0 ok, 1 non-finite values were met (the caller raises)
    """
    # the parallel loop stays tiny: numba's parfor passes are slow on large bodies
    for p in numba.prange(x.shape[0]):
        _strand(p, x, v, anchors, d0, rest_local, rest_len, inv_mass, alpha_bend, Rs, Ts, h, gravity, stretch_alpha, iterations, air_factor, internal_factor, max_velocity, friction, margin, strict_length, has_head, hvol, hlo, hinv, has_torso, tvol, tlo, tinv, status)
