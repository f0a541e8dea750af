"""Fast CPU rasterizer, projection half: the fused EWA projection of :mod:`dgh_avatar.render.fast`
(``ProjectFunction``: means, quaternions, scales -> 2D means, conics, depths, radii; a numba kernel
forward and backward per Gaussian). The rules are those of :mod:`dgh_avatar.render.reference`; it
computes in float64 and returns the input dtype (it is O(N) and cheap either way).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

from .fast import _run_parallel

# ---------------------------------------------------------------------- fused EWA projection
# Scalar code only (tuples live on the stack): a heap array per Gaussian would cost more than the math.
@njit(cache=True, inline="always")
def _rotmat(w, x, y, z):  # pragma: no cover - numba
    n = max(math.sqrt(w * w + x * x + y * y + z * z), 1e-12)
    w, x, y, z = w / n, x / n, y / n, z / n
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


@njit(cache=True, inline="always")
def _row_times_R_S(j0, j1, j2, Wm, R, s0, s1, s2):  # pragma: no cover - numba
    # (j W) for a row j of J, then (j W) R and (j W) R S
    w0 = j0 * Wm[0, 0] + j1 * Wm[1, 0] + j2 * Wm[2, 0]
    w1 = j0 * Wm[0, 1] + j1 * Wm[1, 1] + j2 * Wm[2, 1]
    w2 = j0 * Wm[0, 2] + j1 * Wm[1, 2] + j2 * Wm[2, 2]
    r0 = w0 * R[0] + w1 * R[3] + w2 * R[6]
    r1 = w0 * R[1] + w1 * R[4] + w2 * R[7]
    r2 = w0 * R[2] + w1 * R[5] + w2 * R[8]
    return w0, w1, w2, r0, r1, r2, r0 * s0, r1 * s1, r2 * s2


def _project_fwd_py(means, quats, scales, Wm, tv, cam, out_m2d, out_conic, out_depth, out_radius):  # pragma: no cover
    # The math of reference.project_gaussians, one Gaussian per iteration.
    # cam = [fx, fy, cx, cy, lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg, near, far, eps2d, width, height, det_min]
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    lxp, lxn, lyp, lyn = cam[4], cam[5], cam[6], cam[7]
    near, far, eps2d, width, height, det_min = cam[8], cam[9], cam[10], cam[11], cam[12], cam[13]
    for n in prange(means.shape[0]):
        mx, my, mz = means[n, 0], means[n, 1], means[n, 2]
        tx = Wm[0, 0] * mx + Wm[0, 1] * my + Wm[0, 2] * mz + tv[0]
        ty = Wm[1, 0] * mx + Wm[1, 1] * my + Wm[1, 2] * mz + tv[1]
        tz = Wm[2, 0] * mx + Wm[2, 1] * my + Wm[2, 2] * mz + tv[2]
        out_depth[n] = tz
        ok = tz > near and tz < far
        z = tz if ok else 1.0
        ux = fx * tx / z + cx
        uy = fy * ty / z + cy
        out_m2d[n, 0] = ux
        out_m2d[n, 1] = uy
        R = _rotmat(quats[n, 0], quats[n, 1], quats[n, 2], quats[n, 3])
        xc = z * min(max(tx / z, -lxn), lxp)
        yc = z * min(max(ty / z, -lyn), lyp)
        s0, s1, s2 = scales[n, 0], scales[n, 1], scales[n, 2]
        b0 = _row_times_R_S(fx / z, 0.0, -fx * xc / (z * z), Wm, R, s0, s1, s2)
        b1 = _row_times_R_S(0.0, fy / z, -fy * yc / (z * z), Wm, R, s0, s1, s2)
        a = b0[6] * b0[6] + b0[7] * b0[7] + b0[8] * b0[8] + eps2d
        b = b0[6] * b1[6] + b0[7] * b1[7] + b0[8] * b1[8]
        c = b1[6] * b1[6] + b1[7] * b1[7] + b1[8] * b1[8] + eps2d
        det_raw = a * c - b * b
        det = max(det_raw, det_min)
        out_conic[n, 0] = c / det
        out_conic[n, 1] = -b / det
        out_conic[n, 2] = a / det
        r = 0.0
        if ok and det_raw > 0:
            h = 0.5 * (a + c)
            r = math.ceil(3.0 * math.sqrt(h + math.sqrt(max(h * h - det, 0.01))))
            if not (ux + r > 0 and ux - r < width and uy + r > 0 and uy - r < height) or not math.isfinite(r):
                r = 0.0
        out_radius[n] = r


def _project_bwd_py(means, quats, scales, Wm, tv, cam, g_m2d, g_conic, g_depth,
                 out_gm, out_gq, out_gs):  # pragma: no cover - numba
    # Hand-written backward of _project_fwd: the chain rule through conic <- cov2d = B B^T + eps,
    # B = J W R S, J <- (clamped) camera-space mean, R <- normalised quaternion. It reproduces
    # autograd of the reference exactly, including the zero gradient of active clamps.
    fx, fy = cam[0], cam[1]
    lxp, lxn, lyp, lyn = cam[4], cam[5], cam[6], cam[7]
    near, far, eps2d, det_min = cam[8], cam[9], cam[10], cam[13]
    for n in prange(means.shape[0]):
        mx, my, mz = means[n, 0], means[n, 1], means[n, 2]
        tx = Wm[0, 0] * mx + Wm[0, 1] * my + Wm[0, 2] * mz + tv[0]
        ty = Wm[1, 0] * mx + Wm[1, 1] * my + Wm[1, 2] * mz + tv[1]
        tz = Wm[2, 0] * mx + Wm[2, 1] * my + Wm[2, 2] * mz + tv[2]
        ok = tz > near and tz < far
        z = tz if ok else 1.0
        qw, qx, qy, qz = quats[n, 0], quats[n, 1], quats[n, 2], quats[n, 3]
        R = _rotmat(qw, qx, qy, qz)
        s0, s1, s2 = scales[n, 0], scales[n, 1], scales[n, 2]
        xc = z * min(max(tx / z, -lxn), lxp)
        yc = z * min(max(ty / z, -lyn), lyp)
        z2 = z * z
        J00, J02, J11, J12 = fx / z, -fx * xc / z2, fy / z, -fy * yc / z2
        b0 = _row_times_R_S(J00, 0.0, J02, Wm, R, s0, s1, s2)  # (JW row, JWR row, B row)
        b1 = _row_times_R_S(0.0, J11, J12, Wm, R, s0, s1, s2)
        a = b0[6] * b0[6] + b0[7] * b0[7] + b0[8] * b0[8] + eps2d
        b = b0[6] * b1[6] + b0[7] * b1[7] + b0[8] * b1[8]
        c = b1[6] * b1[6] + b1[7] * b1[7] + b1[8] * b1[8] + eps2d
        det_raw = a * c - b * b
        det = max(det_raw, det_min)
        gA, gB, gC = g_conic[n, 0], g_conic[n, 1], g_conic[n, 2]
        ga = gC / det  # conic = (c, -b, a) / det
        gb = -gB / det
        gc = gA / det
        if det_raw >= det_min:
            g_det = -(gA * c - gB * b + gC * a) / (det * det)
            ga += g_det * c
            gc += g_det * a
            gb -= 2.0 * b * g_det
        # d/dB of a = |B0|^2, b = B0.B1, c = |B1|^2
        gB00 = 2.0 * ga * b0[6] + gb * b1[6]
        gB01 = 2.0 * ga * b0[7] + gb * b1[7]
        gB02 = 2.0 * ga * b0[8] + gb * b1[8]
        gB10 = 2.0 * gc * b1[6] + gb * b0[6]
        gB11 = 2.0 * gc * b1[7] + gb * b0[7]
        gB12 = 2.0 * gc * b1[8] + gb * b0[8]
        # B = (J W R) S
        out_gs[n, 0] = gB00 * b0[3] + gB10 * b1[3]
        out_gs[n, 1] = gB01 * b0[4] + gB11 * b1[4]
        out_gs[n, 2] = gB02 * b0[5] + gB12 * b1[5]
        # gradient on (J W R) rows, then on R (outer products with the J W rows) and on J W
        h00, h01, h02 = gB00 * s0, gB01 * s1, gB02 * s2
        h10, h11, h12 = gB10 * s0, gB11 * s1, gB12 * s2
        gR0 = h00 * b0[0] + h10 * b1[0]  # gR[0, 0]
        gR1 = h01 * b0[0] + h11 * b1[0]  # gR[0, 1]
        gR2 = h02 * b0[0] + h12 * b1[0]
        gR3 = h00 * b0[1] + h10 * b1[1]
        gR4 = h01 * b0[1] + h11 * b1[1]
        gR5 = h02 * b0[1] + h12 * b1[1]
        gR6 = h00 * b0[2] + h10 * b1[2]
        gR7 = h01 * b0[2] + h11 * b1[2]
        gR8 = h02 * b0[2] + h12 * b1[2]
        gw0 = h00 * R[0] + h01 * R[1] + h02 * R[2]  # gJW[0, k] = sum_j h0j R[k, j]
        gw1 = h00 * R[3] + h01 * R[4] + h02 * R[5]
        gw2 = h00 * R[6] + h01 * R[7] + h02 * R[8]
        gv0 = h10 * R[0] + h11 * R[1] + h12 * R[2]
        gv1 = h10 * R[3] + h11 * R[4] + h12 * R[5]
        gv2 = h10 * R[6] + h11 * R[7] + h12 * R[8]
        # J W -> J (J has the non-zero entries J00, J02, J11, J12)
        gJ00 = gw0 * Wm[0, 0] + gw1 * Wm[0, 1] + gw2 * Wm[0, 2]
        gJ02 = gw0 * Wm[2, 0] + gw1 * Wm[2, 1] + gw2 * Wm[2, 2]
        gJ11 = gv0 * Wm[1, 0] + gv1 * Wm[1, 1] + gv2 * Wm[1, 2]
        gJ12 = gv0 * Wm[2, 0] + gv1 * Wm[2, 1] + gv2 * Wm[2, 2]
        # Culled Gaussians use z = 1 (the reference's torch.where): no gradient reaches tz through J
        # or the projected mean, but x and y still get theirs.
        g_tx = 0.0
        g_ty = 0.0
        g_z = -fx / z2 * gJ00 + 2.0 * fx * xc / (z2 * z) * gJ02 - fy / z2 * gJ11 + 2.0 * fy * yc / (z2 * z) * gJ12
        g_xc = -fx / z2 * gJ02
        g_yc = -fy / z2 * gJ12
        u = tx / z
        if u > lxp:
            g_z += g_xc * lxp
        elif u < -lxn:
            g_z -= g_xc * lxn
        else:
            g_tx += g_xc
        v = ty / z
        if v > lyp:
            g_z += g_yc * lyp
        elif v < -lyn:
            g_z -= g_yc * lyn
        else:
            g_ty += g_yc
        g_tx += g_m2d[n, 0] * fx / z
        g_ty += g_m2d[n, 1] * fy / z
        g_z -= (g_m2d[n, 0] * fx * tx + g_m2d[n, 1] * fy * ty) / z2
        g_tz = g_depth[n] + (g_z if ok else 0.0)
        for k in range(3):
            out_gm[n, k] = Wm[0, k] * g_tx + Wm[1, k] * g_ty + Wm[2, k] * g_tz
        # R from the normalised quaternion, then through the normalisation
        qn = max(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12)
        w, x, y, zq = qw / qn, qx / qn, qy / qn, qz / qn
        gw = 2.0 * (-zq * gR1 + y * gR2 + zq * gR3 - x * gR5 - y * gR6 + x * gR7)
        gx = 2.0 * (y * gR1 + zq * gR2 + y * gR3 - 2 * x * gR4 - w * gR5 + zq * gR6 + w * gR7 - 2 * x * gR8)
        gy = 2.0 * (-2 * y * gR0 + x * gR1 + w * gR2 + x * gR3 + zq * gR5 - w * gR6 + zq * gR7 - 2 * y * gR8)
        gz = 2.0 * (-2 * zq * gR0 - w * gR1 + x * gR2 + w * gR3 - 2 * zq * gR4 + y * gR5 + x * gR6 + y * gR7)
        dot = w * gw + x * gx + y * gy + zq * gz
        out_gq[n, 0] = (gw - w * dot) / qn
        out_gq[n, 1] = (gx - x * dot) / qn
        out_gq[n, 2] = (gy - y * dot) / qn
        out_gq[n, 3] = (gz - zq * dot) / qn


# A projection pass is ~50-80 ns per Gaussian: below a few hundred thousand Gaussians waking a
# second thread costs more than it saves (and on a loaded machine much more), so both variants exist.
_project_fwd_serial = njit(cache=True)(_project_fwd_py)
_project_bwd_serial = njit(cache=True)(_project_bwd_py)
_project_fwd_parallel = njit(parallel=True, cache=True)(_project_fwd_py)
_project_bwd_parallel = njit(parallel=True, cache=True)(_project_bwd_py)
PARALLEL_PROJECTION_MIN = 200_000


def _camera_consts(viewmat: Tensor, K: Tensor, width: int, height: int, near: float, far: float,
                   eps2d: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from .reference import DET_MIN, FRUSTUM_CLAMP

    V = viewmat.detach().double().cpu().numpy()
    Kn = K.detach().double().cpu().numpy()
    fx, fy, cx, cy = Kn[0, 0], Kn[1, 1], Kn[0, 2], Kn[1, 2]
    e = FRUSTUM_CLAMP - 1.0
    tfx, tfy = 0.5 * width / fx, 0.5 * height / fy
    cam = np.array([fx, fy, cx, cy, (width - cx) / fx + e * tfx, cx / fx + e * tfx, (height - cy) / fy + e * tfy,
                    cy / fy + e * tfy, near, far, eps2d, width, height, DET_MIN], np.float64)
    return np.ascontiguousarray(V[:3, :3]), np.ascontiguousarray(V[:3, 3]), cam


class ProjectFunction(torch.autograd.Function):
    """(means, quats, scales) -> (means2d, conics, depths); radii as a non-differentiable output.

    Computes in float64 inside the kernel and returns the input dtype.
    """

    @staticmethod
    def forward(ctx, means, quats, scales, viewmat, K, width, height, near, far, eps2d):
        dt = means.dtype
        m = means.detach().double().contiguous().numpy()
        q = quats.detach().double().contiguous().numpy()
        s = scales.detach().double().contiguous().numpy()
        Wm, tv, cam = _camera_consts(viewmat, K, width, height, near, far, eps2d)
        n = m.shape[0]
        m2d = np.empty((n, 2))
        conic = np.empty((n, 3))
        depth = np.empty(n)
        radius = np.empty(n)
        if n >= PARALLEL_PROJECTION_MIN:
            _run_parallel(_project_fwd_parallel, m, q, s, Wm, tv, cam, m2d, conic, depth, radius)
        elif n:
            _project_fwd_serial(m, q, s, Wm, tv, cam, m2d, conic, depth, radius)
        ctx.state = (m, q, s, Wm, tv, cam)
        ctx.dtype = dt
        radii = torch.from_numpy(radius.astype(np.int32))
        ctx.mark_non_differentiable(radii)
        return (torch.from_numpy(m2d).to(dt), torch.from_numpy(conic).to(dt), torch.from_numpy(depth).to(dt), radii)

    @staticmethod
    def backward(ctx, g_m2d, g_conic, g_depth, _g_radii):
        m, q, s, Wm, tv, cam = ctx.state
        n = m.shape[0]

        def arr(g, shape):
            return np.zeros(shape) if g is None else g.detach().double().contiguous().numpy()

        gm = np.zeros((n, 3))
        gq = np.zeros((n, 4))
        gs = np.zeros((n, 3))
        args = (m, q, s, Wm, tv, cam, arr(g_m2d, (n, 2)), arr(g_conic, (n, 3)), arr(g_depth, (n,)), gm, gq, gs)
        if n >= PARALLEL_PROJECTION_MIN:
            _run_parallel(_project_bwd_parallel, *args)
        elif n:
            _project_bwd_serial(*args)
        dt = ctx.dtype
        return (torch.from_numpy(gm).to(dt), torch.from_numpy(gq).to(dt), torch.from_numpy(gs).to(dt),
                None, None, None, None, None, None, None)


def project_fast(means, quats, scales, viewmat, K, width, height, near=0.01, far=1e10, eps2d=0.3):
    """Same contract as :func:`dgh_avatar.render.reference.project_gaussians` (``cov2d`` is not returned: None)."""
    from .reference import Projection

    m2d, conic, depth, radii = ProjectFunction.apply(means, quats, scales, viewmat, K, int(width), int(height),
                                                     float(near), float(far), float(eps2d))
    return Projection(m2d, conic, depth, radii, None)
