"""Rotation helpers (torch, batched).

Convention: quaternions are ``wxyz``; rotation matrices act on column vectors (``x' = R @ x``);
axis-angle vectors have the rotation angle (radians) as their norm.
"""
from __future__ import annotations

import torch
from torch import Tensor


def quat_to_matrix(q: Tensor) -> Tensor:
    """q: [..., 4] wxyz (normalised here) -> [..., 3, 3]."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: Tensor) -> Tensor:
    """R: [..., 3, 3] -> [..., 4] wxyz with w >= 0 (numerically stable branch choice)."""
    m = R.reshape(-1, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    cand = torch.stack(
        [
            1 + m00 + m11 + m22,
            1 + m00 - m11 - m22,
            1 - m00 + m11 - m22,
            1 - m00 - m11 + m22,
        ],
        -1,
    )
    idx = cand.argmax(-1)
    out = torch.empty(m.shape[0], 4, dtype=R.dtype, device=R.device)
    s = torch.sqrt(cand.clamp_min(1e-12)) * 2  # 4 * |component|
    # Each branch divides by the largest component to avoid cancellation.
    for b in range(4):
        sel = idx == b
        if not sel.any():
            continue
        mm, ss = m[sel], s[sel, b]
        if b == 0:
            q = [0.25 * ss, (mm[:, 2, 1] - mm[:, 1, 2]) / ss, (mm[:, 0, 2] - mm[:, 2, 0]) / ss, (mm[:, 1, 0] - mm[:, 0, 1]) / ss]
        elif b == 1:
            q = [(mm[:, 2, 1] - mm[:, 1, 2]) / ss, 0.25 * ss, (mm[:, 0, 1] + mm[:, 1, 0]) / ss, (mm[:, 0, 2] + mm[:, 2, 0]) / ss]
        elif b == 2:
            q = [(mm[:, 0, 2] - mm[:, 2, 0]) / ss, (mm[:, 0, 1] + mm[:, 1, 0]) / ss, 0.25 * ss, (mm[:, 1, 2] + mm[:, 2, 1]) / ss]
        else:
            q = [(mm[:, 1, 0] - mm[:, 0, 1]) / ss, (mm[:, 0, 2] + mm[:, 2, 0]) / ss, (mm[:, 1, 2] + mm[:, 2, 1]) / ss, 0.25 * ss]
        out[sel] = torch.stack(q, -1)
    out = torch.where(out[:, :1] < 0, -out, out)
    return out.reshape(R.shape[:-2] + (4,))


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a * b (apply b, then a), wxyz."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def axis_angle_to_matrix(rotvec: Tensor) -> Tensor:
    """rotvec: [..., 3] -> [..., 3, 3] (through the unit quaternion; exact and differentiable at angle 0)."""
    half = 0.5 * rotvec.norm(dim=-1, keepdim=True)
    # sin(half) / (2 half) = sinc(half / pi) / 2, finite at 0 (torch.sinc is the normalised sinc)
    xyz = rotvec * (0.5 * torch.sinc(half / torch.pi))
    return quat_to_matrix(torch.cat([torch.cos(half), xyz], -1))
