"""Real spherical harmonics as 3DGS uses them (Inria / gsplat constants and signs).

Convention:
    Coefficients are coefficient-major ``[N, K, 3]`` with ``K = (degree + 1) ** 2``; index 0 is
    the DC term. Colour for a unit view direction ``d`` (from the camera to the Gaussian) is
    ``sum_k Y_k(d) * sh[:, k] + 0.5``, clamped at 0, with the basis below (the same polynomial
    basis and sign convention as Inria's ``eval_sh`` and gsplat's ``spherical_harmonics``).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def num_sh_bases(degree: int) -> int:
    if degree not in (0, 1, 2, 3):
        raise ValueError(f"SH degree must be 0..3, got {degree}")
    return (degree + 1) ** 2


def sh_degree_from_bases(k: int) -> int:
    """Degree for a coefficient count K; raises if K is not (d+1)^2 for d in 0..3."""
    for d in range(4):
        if (d + 1) ** 2 == k:
            return d
    raise ValueError(f"{k} SH coefficients per channel is not (degree+1)^2 for a degree 0..3")


def sh_basis(dirs: Tensor, degree: int) -> Tensor:
    """Basis values ``Y_k(dirs)``.

    dirs: Tensor  # [..., 3], unit vectors
    returns: Tensor  # [..., (degree+1)^2]
    """
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    out = [torch.full_like(x, C0)]
    if degree >= 1:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [
            C2[0] * xy,
            C2[1] * yz,
            C2[2] * (2.0 * zz - xx - yy),
            C2[3] * xz,
            C2[4] * (xx - yy),
        ]
    if degree >= 3:
        out += [
            C3[0] * y * (3 * xx - yy),
            C3[1] * xy * z,
            C3[2] * y * (4 * zz - xx - yy),
            C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            C3[4] * x * (4 * zz - xx - yy),
            C3[5] * z * (xx - yy),
            C3[6] * x * (xx - 3 * yy),
        ]
    return torch.stack(out, dim=-1)


def eval_sh(sh: Tensor, dirs: Tensor) -> Tensor:
    """Raw SH value (no +0.5 offset, no clamp).

    sh: Tensor    # [N, K, 3]
    dirs: Tensor  # [N, 3], unit
    returns: Tensor  # [N, 3]
    """
    degree = sh_degree_from_bases(sh.shape[-2])
    basis = sh_basis(dirs, degree)  # [N, K]
    return (basis.unsqueeze(-1) * sh).sum(-2)


def sh_to_rgb(sh: Tensor, dirs: Tensor) -> Tensor:
    """Colour as 3DGS renders it: ``clamp(SH(dir) + 0.5, min=0)``."""
    return torch.clamp_min(eval_sh(sh, dirs) + 0.5, 0.0)


def rgb_to_sh0(rgb: Tensor) -> Tensor:
    """DC coefficient whose colour is ``rgb`` in every direction."""
    return (rgb - 0.5) / C0


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = math.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], -1)


def sh_rotation_matrices(R: Tensor, degree: int) -> list[Tensor]:
    """Per-band matrices ``M_l`` with ``rotated_coeffs_l = M_l @ coeffs_l``.

    The rotated function satisfies ``f'(d) = f(R^T d)``: rotating a Gaussian by ``R`` and looking
    at it from ``R d`` gives the colour the original had from ``d``. ``M_l`` is found exactly by
    least squares on a fixed, well-conditioned set of directions (band l is closed under
    rotation, so the fit has zero residual); this avoids hand-written Wigner-D recursions. The
    pseudo-inverse of the basis is shared, so a batch of rotations costs one matrix product.

    R: Tensor  # [3, 3] or [N, 3, 3]
    returns: list of [2l+1, 2l+1] (or [N, 2l+1, 2l+1]) for l = 1..degree
    """
    R64 = R.detach().to(torch.float64).cpu()
    dirs = torch.from_numpy(_fibonacci_sphere(64))
    Y = sh_basis(dirs, degree)  # [M, K]
    Yr = sh_basis(dirs @ R64, degree)  # [..., M, K], rows are (R^T d)^T
    mats = []
    for l in range(1, degree + 1):
        s = slice(l * l, (l + 1) * (l + 1))
        # Y_l(d) M = Y_l(R^T d)  =>  M = pinv(Y_l) Y_l(R^T d); f'(d) = Y(d) M c, so c' = M c
        mats.append(torch.linalg.pinv(Y[:, s]) @ Yr[..., s])
    return mats


def rotate_sh(sh: Tensor, R: Tensor) -> Tensor:
    """Rotate SH coefficients by ``R`` (one rotation, or one per Gaussian).

    sh: Tensor  # [N, K, 3]
    R: Tensor   # [3, 3] or [N, 3, 3]
    """
    degree = sh_degree_from_bases(sh.shape[-2])
    if degree == 0:
        return sh.clone()
    out = sh.clone()
    for l, M in enumerate(sh_rotation_matrices(R, degree), start=1):
        s = slice(l * l, (l + 1) * (l + 1))
        M = M.to(sh.dtype).to(sh.device)
        out[:, s] = torch.einsum("ij,njc->nic" if M.dim() == 2 else "nij,njc->nic", M, sh[:, s])
    return out
