"""Cylindrical hair Gaussians from strands (geometry only; Stage II learns their appearance).

Convention:
    One Gaussian per strand segment ``(p_i, p_{i+1})``: the mean is the midpoint, the local x
    axis is the unit tangent ``(p_{i+1} - p_i) / |p_{i+1} - p_i|``, ``scale_x = length_factor *
    rule(|p_{i+1} - p_i|)`` (one degree of freedom, the length factor, learned by the appearance
    model), and ``scale_y = scale_z = radius`` (a small fixed strand radius). A strand of ``V``
    vertices gives ``V - 1`` Gaussians, ordered strand-major: Gaussian ``s * (V - 1) + i`` is
    segment ``i`` of strand ``s``.

    Length rules (published codes differ, so the rule is a named parameter):
    ``"half"`` — standard deviation = half the segment length (Gaussian Haircut);
    ``"half_over_1.96"`` — half length / 1.96, so the segment spans the 95% interval (Hair-GS).
"""
from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from .gaussians import GaussianCloud
from .rotation import matrix_to_quat
from .sh import rgb_to_sh0

LengthRule = Literal["half", "half_over_1.96"]
DEFAULT_RADIUS = 2.5e-4  # metres; wider than a real hair (~35 um) so one Gaussian covers a small wisp
DEFAULT_OPACITY = 0.9


def segment_scale(lengths: Tensor, rule: LengthRule = "half") -> Tensor:  # [...] -> [...]
    if rule == "half":
        return 0.5 * lengths
    if rule == "half_over_1.96":
        return 0.5 * lengths / 1.96
    raise ValueError(f"unknown length rule {rule!r}; use 'half' or 'half_over_1.96'")


def segment_frames(points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Midpoints, unit tangents and lengths of every segment.

    points: Tensor  # [S, V, 3]
    returns: (mid [S, V-1, 3], tangent [S, V-1, 3], length [S, V-1])
    """
    if points.dim() != 3 or points.shape[-1] != 3 or points.shape[1] < 2:
        raise ValueError(f"points must be [S, V>=2, 3], got {list(points.shape)}")
    d = points[:, 1:] - points[:, :-1]
    length = d.norm(dim=-1)
    # Zero-length segments get an arbitrary but finite tangent (+y) instead of NaN.
    safe = length.clamp_min(1e-12)[..., None]
    tangent = torch.where(length[..., None] > 1e-12, d / safe, torch.tensor([0.0, 1.0, 0.0], dtype=points.dtype, device=points.device))
    return 0.5 * (points[:, 1:] + points[:, :-1]), tangent, length


def tangent_rotations(tangents: Tensor) -> Tensor:
    """Rotation matrices whose first column is the tangent.

    The second axis is the component of a reference direction orthogonal to the tangent (world
    z, or world x where the tangent is nearly parallel to z); for a cylinder with equal y/z
    radii the roll about the tangent does not change the Gaussian, so any continuous choice works.

    tangents: Tensor  # [N, 3], unit
    returns: Tensor  # [N, 3, 3]
    """
    ref = torch.zeros_like(tangents)
    near_z = tangents[:, 2].abs() > 0.9
    ref[:, 2] = (~near_z).to(tangents.dtype)
    ref[:, 0] = near_z.to(tangents.dtype)
    n = ref - (ref * tangents).sum(-1, keepdim=True) * tangents
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    b = torch.cross(tangents, n, dim=-1)
    return torch.stack([tangents, n, b], dim=-1)


def strands_to_gaussians(
    points,  # [S, V, 3]
    colors=None,  # [S, 3] per strand (or [S, V-1, 3] per segment)
    radius: float = DEFAULT_RADIUS,
    length_rule: LengthRule = "half",
    length_factor=1.0,  # scalar or [S, V-1]
    opacity: float = DEFAULT_OPACITY,
    sh_degree: int = 0,
) -> GaussianCloud:
    """Hair GaussianCloud with one cylindrical Gaussian per segment (see module docstring).

    Differentiable in ``points`` and ``length_factor``; extras ``strand`` and ``segment`` index
    each Gaussian's strand and segment.
    """
    import numpy as np

    P = torch.as_tensor(points, dtype=torch.float32)
    S, V = P.shape[0], P.shape[1]
    mid, tan, length = segment_frames(P)
    N = S * (V - 1)
    R = tangent_rotations(tan.reshape(N, 3))
    quats = matrix_to_quat(R)
    lf = torch.as_tensor(length_factor, dtype=torch.float32)
    sx = (segment_scale(length, length_rule) * lf).reshape(N).clamp_min(1e-7)
    scales = torch.stack([sx, torch.full_like(sx, radius), torch.full_like(sx, radius)], -1)
    if colors is None:
        from .groom import DEFAULT_COLOR

        colors = torch.tensor(DEFAULT_COLOR).expand(S, 3)
    c = torch.as_tensor(colors, dtype=torch.float32)
    if c.dim() == 2:
        c = c[:, None, :].expand(S, V - 1, 3)
    sh = torch.zeros(N, (sh_degree + 1) ** 2, 3)
    sh[:, 0] = rgb_to_sh0(c.reshape(N, 3))
    extras = {
        "strand": np.repeat(np.arange(S, dtype=np.int32), V - 1),
        "segment": np.tile(np.arange(V - 1, dtype=np.int32), S),
    }
    logit = torch.full((N,), float(np.log(opacity / (1 - opacity))))
    return GaussianCloud(mid.reshape(N, 3), quats, torch.log(scales), logit, sh, extras)


def groom_to_gaussians(groom, **kw) -> GaussianCloud:
    """Hair Gaussians of a :class:`~dgh_avatar.groom.Groom` (must have a fixed vertex count)."""
    return strands_to_gaussians(torch.from_numpy(groom.points), torch.from_numpy(groom.colors), **kw)


def segment_geometry(points) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Midpoints, unit tangents, lengths and quaternions of every segment in one fused CPU pass.

    The same numbers as :func:`segment_frames` + :func:`tangent_rotations` +
    :func:`~dgh_avatar.rotation.matrix_to_quat` (same zero-length rule, reference axis and
    quaternion sign ``w >= 0``; computed in float64, returned float32), without the intermediate
    3x3 matrices: the per-frame geometry of the fast appearance path. Not differentiable.

    points: Tensor or array  # [S, V, 3]
    returns: (mid [S, V-1, 3], tangent [S, V-1, 3], length [S, V-1], quats [S * (V-1), 4])
    """
    import numpy as np

    from ._strand_kernels import segment_geometry_kernel

    p = points.detach().cpu().numpy() if isinstance(points, Tensor) else np.asarray(points)
    if p.ndim != 3 or p.shape[-1] != 3 or p.shape[1] < 2:
        raise ValueError(f"points must be [S, V>=2, 3], got {list(p.shape)}")
    S, V = p.shape[:2]
    mid = np.empty((S, V - 1, 3), np.float32)
    tan = np.empty((S, V - 1, 3), np.float32)
    length = np.empty((S, V - 1), np.float32)
    quats = np.empty((S, V - 1, 4), np.float32)
    segment_geometry_kernel(np.ascontiguousarray(p, np.float32), mid, tan, length, quats)
    return (torch.from_numpy(mid), torch.from_numpy(tan), torch.from_numpy(length),
            torch.from_numpy(quats.reshape(S * (V - 1), 4)))
