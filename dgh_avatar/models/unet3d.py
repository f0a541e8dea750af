"""3D U-Net volume encoders E_hair and E_pose (paper appendix B.1, Fig. 9).

Convention:
    Input ``[B, C_in, R, R, R]`` (any spatial size divisible by ``2 ** levels``), output
    ``[B, C_out, R, R, R]``: a feature grid at the input resolution (or at ``R / 2 ** output_level``
    when the last decoder blocks are left out, a CPU saving: see :mod:`dgh_avatar.models.config`), so that features can be
    sampled at hair points with :func:`dgh_avatar.volume.sample_features`. Encoder block ``i``
    (``i = 1..levels``) halves the resolution and has ``base * 2 ** (i - 1)`` filters
    (F, 2F, 4F, 8F for the paper's four blocks with F = 4); the decoder mirrors it with transposed
    convolutions and skip connections (the last skip is the input volume itself, which keeps
    full-resolution detail at the cost of one channel). Every convolution is followed by instance
    normalisation and LeakyReLU, except the final 1x1x1 projection to ``C_out`` (16 in the paper).

    The encoder can be run alone (:meth:`UNet3D.encode`) and can take an ``inject`` callback that
    rewrites the features of one level before the deeper levels are computed from them; the fine
    stage uses it for latent cross-attention between time steps.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor, nn

Inject = Callable[[int, Tensor], Tensor]


def _norm_act(ch: int, slope: float) -> list[nn.Module]:
    # affine instance norm: the paper's blocks; track_running_stats off so train and eval agree
    return [nn.InstanceNorm3d(ch, affine=True), nn.LeakyReLU(slope, inplace=True)]


class DownBlock(nn.Module):
    """Conv (stride 2) -> IN -> LReLU -> conv -> IN -> LReLU."""

    def __init__(self, cin: int, cout: int, slope: float = 0.2):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv3d(cin, cout, 3, stride=2, padding=1), *_norm_act(cout, slope),
            nn.Conv3d(cout, cout, 3, padding=1), *_norm_act(cout, slope),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class UpBlock(nn.Module):
    """Transposed conv (x2) -> IN -> LReLU, concatenate the skip, conv -> IN -> LReLU."""

    def __init__(self, cin: int, cskip: int, cout: int, slope: float = 0.2):
        super().__init__()
        self.up = nn.Sequential(nn.ConvTranspose3d(cin, cout, 2, stride=2), *_norm_act(cout, slope))
        self.fuse = nn.Sequential(nn.Conv3d(cout + cskip, cout, 3, padding=1), *_norm_act(cout, slope))

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        return self.fuse(torch.cat([self.up(x), skip], 1))


class UNet3D(nn.Module):
    def __init__(self, in_channels: int = 1, out_channels: int = 16, base: int = 4, levels: int = 4,
                 slope: float = 0.2, output_level: int = 0):
        super().__init__()
        if levels < 1:
            raise ValueError("UNet3D needs at least one level")
        if not 0 <= output_level < levels:
            raise ValueError(f"output_level must be in [0, {levels - 1}], got {output_level}")
        self.in_channels, self.out_channels, self.base, self.levels = in_channels, out_channels, base, levels
        self.output_level = output_level
        chans = [base * 2 ** i for i in range(levels)]  # F, 2F, 4F, 8F
        self.channels = chans
        self.down = nn.ModuleList(DownBlock(cin, cout, slope) for cin, cout in zip([in_channels] + chans[:-1], chans))
        # decoder: 8F -> 4F -> 2F -> F -> F, each joined with the encoder output one level up
        skips = [in_channels] + chans[:-1]
        outs = chans[:-1][::-1] + [chans[0]]
        ins = [chans[-1]] + outs[:-1]
        n_up = levels - output_level
        self.up = nn.ModuleList(UpBlock(ci, cs, co, slope)
                                for ci, cs, co in list(zip(ins, skips[::-1], outs))[:n_up])
        self.head = nn.Conv3d(outs[n_up - 1] if n_up > 0 else chans[-1], out_channels, 1)

    def level_channels(self, level: int) -> int:
        """Channels of encoder level ``level`` (1-based: level 1 has F channels at R/2)."""
        return self.channels[level - 1]

    def check_input(self, x: Tensor) -> None:
        if x.dim() != 5 or x.shape[1] != self.in_channels:
            raise ValueError(f"UNet3D expects [B, {self.in_channels}, D, H, W], got {list(x.shape)}")
        m = 2 ** self.levels
        if any(s % m for s in x.shape[2:]):
            raise ValueError(f"UNet3D with {self.levels} levels needs spatial sizes divisible by {m}, got {list(x.shape[2:])}")

    def encode(self, x: Tensor, inject: tuple[int, Inject] | None = None, stop_at: int | None = None) -> list[Tensor]:
        """Encoder features ``[x, level 1, ..., level L]`` (level i at R / 2^i).

        ``inject=(level, fn)`` replaces that level's features by ``fn(level, features)`` before the
        deeper levels are computed; ``stop_at`` returns after that level."""
        self.check_input(x)
        feats = [x]
        h = x
        for i, blk in enumerate(self.down, start=1):
            h = blk(h)
            if inject is not None and inject[0] == i:
                h = inject[1](i, h)
            feats.append(h)
            if stop_at is not None and i >= stop_at:
                break
        return feats

    def decode(self, feats: list[Tensor]) -> Tensor:
        if len(feats) != self.levels + 1:
            raise ValueError(f"decode needs {self.levels + 1} feature levels, got {len(feats)}")
        h = feats[-1]
        for blk, skip in zip(self.up, feats[-2::-1][:len(self.up)]):
            h = blk(h, skip)
        return self.head(h)

    @property
    def output_stride(self) -> int:
        return 2 ** self.output_level

    def forward(self, x: Tensor, inject: tuple[int, Inject] | None = None) -> Tensor:  # [B,Cin,R,R,R] -> [B,Cout,R/s,R/s,R/s]
        return self.decode(self.encode(x, inject=inject))
