"""Numba kernel of :func:`dgh_avatar.strand_gaussians.segment_geometry` (segment frames and quaternions).

One thread per strand (``prange``); float64 inside. The rules are those of the torch functions it
replaces (:func:`~dgh_avatar.strand_gaussians.segment_frames`, ``tangent_rotations``,
:func:`~dgh_avatar.rotation.matrix_to_quat`), so both give the same Gaussians.
"""
from __future__ import annotations

import math

import numba
from numba import prange


@numba.njit(parallel=True, cache=True)
def segment_geometry_kernel(p, mid, tan, length, quats):  # p [S, V, 3] -> mid, tan [S, M, 3], length [S, M], quats [S, M, 4]
    S, V = p.shape[0], p.shape[1]
    for s in prange(S):
        for i in range(V - 1):
            dx = float(p[s, i + 1, 0]) - float(p[s, i, 0])
            dy = float(p[s, i + 1, 1]) - float(p[s, i, 1])
            dz = float(p[s, i + 1, 2]) - float(p[s, i, 2])
            ln = math.sqrt(dx * dx + dy * dy + dz * dz)
            for c in range(3):
                mid[s, i, c] = 0.5 * (float(p[s, i + 1, c]) + float(p[s, i, c]))
            length[s, i] = ln
            if ln > 1e-12:
                tx, ty, tz = dx / ln, dy / ln, dz / ln
            else:  # zero-length segment: +y, as segment_frames
                tx, ty, tz = 0.0, 1.0, 0.0
            tan[s, i, 0], tan[s, i, 1], tan[s, i, 2] = tx, ty, tz
            # second axis: world z (world x where the tangent is nearly parallel to z) made orthogonal
            if abs(tz) > 0.9:
                rx, ry, rz = 1.0, 0.0, 0.0
            else:
                rx, ry, rz = 0.0, 0.0, 1.0
            d = rx * tx + ry * ty + rz * tz
            nx, ny, nz = rx - d * tx, ry - d * ty, rz - d * tz
            nn = max(math.sqrt(nx * nx + ny * ny + nz * nz), 1e-12)
            nx, ny, nz = nx / nn, ny / nn, nz / nn
            bx, by, bz = ty * nz - tz * ny, tz * nx - tx * nz, tx * ny - ty * nx
            # R = [t n b] (columns) -> wxyz, the largest-component branch of matrix_to_quat
            m00, m01, m02 = tx, nx, bx
            m10, m11, m12 = ty, ny, by
            m20, m21, m22 = tz, nz, bz
            c0 = 1.0 + m00 + m11 + m22
            c1 = 1.0 + m00 - m11 - m22
            c2 = 1.0 - m00 + m11 - m22
            c3 = 1.0 - m00 - m11 + m22
            b = 0
            best = c0
            if c1 > best:
                b, best = 1, c1
            if c2 > best:
                b, best = 2, c2
            if c3 > best:
                b, best = 3, c3
            ss = math.sqrt(max(best, 1e-12)) * 2.0
            if b == 0:
                w, x, y, z = 0.25 * ss, (m21 - m12) / ss, (m02 - m20) / ss, (m10 - m01) / ss
            elif b == 1:
                w, x, y, z = (m21 - m12) / ss, 0.25 * ss, (m01 + m10) / ss, (m02 + m20) / ss
            elif b == 2:
                w, x, y, z = (m02 - m20) / ss, (m01 + m10) / ss, 0.25 * ss, (m12 + m21) / ss
            else:
                w, x, y, z = (m10 - m01) / ss, (m02 + m20) / ss, (m12 + m21) / ss, 0.25 * ss
            if w < 0:
                w, x, y, z = -w, -x, -y, -z
            quats[s, i, 0], quats[s, i, 1], quats[s, i, 2], quats[s, i, 3] = w, x, y, z
