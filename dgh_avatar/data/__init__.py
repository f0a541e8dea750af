"""Dataset writers and readers.

- :mod:`dgh_avatar.data.geometry`: simulated hair sequences for Stage I (``dgh dataset geometry``),
  :func:`write_geometry_dataset` and the reader :class:`GeometryDataset`.
- :mod:`dgh_avatar.data.appearance`: multi-view renders for Stage II (``dgh dataset appearance``).
"""
from .geometry import (
    GeometryDataset,
    GeometryDatasetConfig,
    GeometryDatasetError,
    GeometrySequence,
    preset_config,
    write_geometry_dataset,
)

__all__ = [
    "GeometryDataset",
    "GeometryDatasetConfig",
    "GeometryDatasetError",
    "GeometrySequence",
    "preset_config",
    "write_geometry_dataset",
]
