"""The implicit per-point MLPs (M of the coarse stage, D* of the fine stage) and shared model helpers."""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from ..volume import Grid


class ImplicitMLP(nn.Module):
    """Fully connected layers ``in -> hidden[0] -> ... -> hidden[-1] -> out`` with LeakyReLU after
    every layer but the last. Hidden layers listed in ``skips`` take ``cat(h, x)`` (the MLP input
    concatenated with the previous layer's output: the appendix's "residual connections ... by
    concatenating input features with intermediate outputs", as in DeepSDF / NeRF)."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], out_dim: int = 3, skips: tuple[int, ...] = (2,),
                 slope: float = 0.2, last_gain: float = 0.1):
        super().__init__()
        self.in_dim, self.hidden, self.out_dim, self.skips = in_dim, tuple(hidden), out_dim, tuple(skips)
        layers = []
        prev = in_dim
        for i, h in enumerate(self.hidden):
            layers.append(nn.Linear(prev + (in_dim if i in self.skips else 0), h))
            prev = h
        self.layers = nn.ModuleList(layers)
        self.last = nn.Linear(prev, out_dim)
        self.act = nn.LeakyReLU(slope)
        # small initial outputs: the prediction starts near zero displacement / flow (the rigid or
        # "keep moving" baseline) instead of a random offset of the order of the output scale
        with torch.no_grad():
            self.last.weight.mul_(last_gain)
            self.last.bias.zero_()

    def forward(self, x: Tensor) -> Tensor:  # [..., in_dim] -> [..., out_dim]
        h = x
        for i, layer in enumerate(self.layers):
            if i in self.skips:
                h = torch.cat([h, x], -1)
            h = self.act(layer(h))
        return self.last(h)


class GridModule(nn.Module):
    """Holds the head-centric grid as buffers (so it travels with the state dict) and turns raw
    distance volumes (metres) into network inputs."""

    def _init_stage(self, cfg, grid: Grid) -> None:
        """Shared start of every Stage I model: validate the config, check it against the grid,
        keep the config and register the grid buffers."""
        cfg.validate()
        if tuple(grid.resolution) != (cfg.volume.resolution,) * 3:
            raise ValueError(f"grid resolution {grid.resolution} does not match config resolution {cfg.volume.resolution}")
        self.cfg = cfg
        self._init_grid(grid, cfg.volume.truncation_voxels)

    @staticmethod
    def _encoder(cfg) -> nn.Module:
        """A volume encoder (E_hair or E_pose) as the config describes it."""
        from .unet3d import UNet3D

        return UNet3D(1, cfg.feature_channels, cfg.unet_base, cfg.unet_levels, cfg.leaky_slope, cfg.unet_output_level)

    def _init_grid(self, grid: Grid, truncation_voxels: float) -> None:
        if not isinstance(grid, Grid):
            raise TypeError(f"grid must be a dgh_avatar.volume.Grid, got {type(grid).__name__}")
        self.register_buffer("grid_min", torch.as_tensor(grid.min, dtype=torch.float64))
        self.register_buffer("grid_max", torch.as_tensor(grid.max, dtype=torch.float64))
        self.resolution = tuple(int(r) for r in grid.resolution)
        self.truncation_voxels = float(truncation_voxels)

    @property
    def grid(self) -> Grid:
        return Grid(self.grid_min.cpu().numpy(), self.grid_max.cpu().numpy(), self.resolution)

    @property
    def truncation(self) -> float:
        """Clamp distance for the network inputs, metres."""
        size = (self.grid_max - self.grid_min).max().item() / max(self.resolution)
        return self.truncation_voxels * size

    def normalize_volume(self, vol: Tensor) -> Tensor:
        """[B, R, R, R] or [B, 1, R, R, R] distance (metres) -> [B, 1, R, R, R] in [-1, 1]."""
        if vol.dim() == 4:
            vol = vol[:, None]
        if vol.dim() != 5 or tuple(vol.shape[2:]) != self.resolution:
            raise ValueError(f"volume must be [B, {', '.join(map(str, self.resolution))}], got {list(vol.shape)}")
        t = self.truncation
        return vol.clamp(-t, t) / t

    def normalized_points(self, points: Tensor) -> Tensor:
        """World points -> grid-normalised [-1, 1] coordinates (the input of E(p))."""
        lo = self.grid_min.to(points.dtype)
        hi = self.grid_max.to(points.dtype)
        return 2.0 * (points - lo) / (hi - lo) - 1.0

    def feature_grid(self, shape) -> Grid:
        """The grid of a feature volume of spatial ``shape (r, r, r)``: the same box as the input
        grid at its own resolution (the U-Net may stop decoding at R/2)."""
        return Grid(self.grid_min.cpu().numpy(), self.grid_max.cpu().numpy(), tuple(int(s) for s in shape))

    def sample(self, volume: Tensor, points: Tensor) -> Tensor:
        """Trilinear features of ``volume [B, C, r, r, r]`` (on :meth:`feature_grid`) at world
        ``points [B, N, 3]`` -> [B, N, C]."""
        from ..volume import sample_features

        return sample_features(volume, self.feature_grid(volume.shape[2:]), points, padding_mode="border")


def pose_vector(rotvec: np.ndarray | Tensor, translation: np.ndarray | Tensor) -> Tensor:
    """The pose input H: axis-angle (3) and translation (3) -> [..., 6] float32."""
    r = torch.as_tensor(np.asarray(rotvec, np.float32) if not isinstance(rotvec, Tensor) else rotvec).float()
    t = torch.as_tensor(np.asarray(translation, np.float32) if not isinstance(translation, Tensor) else translation).float()
    return torch.cat([r, t], -1)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
