"""Positional encodings (NeRF, Mildenhall et al. 2020).

Convention:
    ``E(x) = (x, sin(2^0 pi x), cos(2^0 pi x), ..., sin(2^(L-1) pi x), cos(2^(L-1) pi x))`` per
    coordinate, grouped by frequency (all sines of one frequency, then all cosines). Inputs are
    expected in about ``[-1, 1]`` (the models feed grid-normalised positions and flows divided by a
    data scale), so the lowest frequency spans the whole range once. Output size
    ``D * (1 + 2 L)`` with ``include_input``, else ``2 D L``; ``L = 0`` is the identity.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn


def positional_encoding_dim(in_dim: int, num_freqs: int, include_input: bool = True) -> int:
    return in_dim * ((1 if include_input else 0) + 2 * num_freqs)


def positional_encoding(x: Tensor, num_freqs: int, include_input: bool = True) -> Tensor:
    """x: [..., D] -> [..., D * (include_input + 2 L)]."""
    if num_freqs < 0:
        raise ValueError(f"num_freqs must be >= 0, got {num_freqs}")
    parts = [x] if include_input else []
    if num_freqs > 0:
        freqs = (2.0 ** torch.arange(num_freqs, dtype=x.dtype, device=x.device)) * torch.pi  # [L]
        xf = x[..., None, :] * freqs[:, None]  # [..., L, D]
        parts.append(torch.sin(xf).flatten(-2))
        parts.append(torch.cos(xf).flatten(-2))
    if not parts:
        raise ValueError("positional_encoding with num_freqs=0 and include_input=False is empty")
    return torch.cat(parts, -1)


class PositionalEncoding(nn.Module):
    def __init__(self, in_dim: int, num_freqs: int, include_input: bool = True):
        super().__init__()
        self.in_dim, self.num_freqs, self.include_input = in_dim, num_freqs, include_input

    @property
    def out_dim(self) -> int:
        return positional_encoding_dim(self.in_dim, self.num_freqs, self.include_input)

    def forward(self, x: Tensor) -> Tensor:  # [..., in_dim] -> [..., out_dim]
        return positional_encoding(x, self.num_freqs, self.include_input)
