"""Stage I networks (hair dynamics): 3D U-Net encoders, the coarse model (E_hair, E_pose, M) and the
fine model (shared E_hair over time, latent cross-attention, D*), with their configs and presets.

The networks never read files (checkpoint files are :mod:`dgh_avatar.models.checkpoint`); the
streaming inference API is :class:`dgh_avatar.dynamics.HairDynamics`."""
from .coarse import CoarseModel
from .config import CoarseConfig, ConfigError, FineConfig, VolumeConfig, preset
from .encodings import PositionalEncoding, positional_encoding
from .fine import FineModel, LatentCrossAttention
from .mlp import ImplicitMLP, count_parameters
from .unet3d import UNet3D

__all__ = ["CoarseConfig", "CoarseModel", "ConfigError", "FineConfig", "FineModel", "ImplicitMLP",
           "LatentCrossAttention", "PositionalEncoding", "UNet3D", "VolumeConfig", "count_parameters",
           "positional_encoding", "preset"]
