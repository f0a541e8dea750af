"""What the engine-facing groom writers share: a curve set (render strands or guides) and the file unit /
up-axis conventions of Alembic (:mod:`.alembic`) and USD (:mod:`.usd`) grooms.

Convention:
    In memory everything is in the project frame: metres, right-handed, y up, the avatar facing +z.
    A file may be in centimetres or millimetres and y-up or z-up; ``up="Z"`` is the proper rotation +90
    degrees about x, ``(x, y, z) -> (x, -z, y)``, so the avatar then faces -y (Blender's front).
"""
from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np

Units = Literal["cm", "m", "mm"]
UpAxis = Literal["Y", "Z"]

UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}
"""Metres per file unit of each ``units`` choice."""

Y_TO_Z = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""Rotation from the project frame (y up) to a z-up file frame."""


class CurveSet(NamedTuple):
    """One set of curves (an Alembic ``ICurves`` or a USD ``BasisCurves``) in the project frame."""

    name: str
    points: np.ndarray  # [T, P, 3] float32 metres, P = counts.sum()
    counts: np.ndarray  # [C] int32 vertices per curve
    guide: bool  # simulation guides (groom_guide = 1) rather than render strands
    group_ids: np.ndarray  # [C] int32
    ids: np.ndarray  # [C] int32
    widths: np.ndarray  # [C] float32 diameters in metres
    colors: np.ndarray | None  # [C, 3] float32 linear RGB
    root_uv: np.ndarray | None  # [C, 2] float32

    def frames(self) -> np.ndarray:
        """``[T, C, V, 3]`` when every curve has the same vertex count."""
        if len(self.counts) == 0 or (self.counts != self.counts[0]).any():
            raise ValueError(f"{self.name}: curves have different vertex counts; use points/counts")
        return self.points.reshape(len(self.points), len(self.counts), int(self.counts[0]), 3)


def up_rotation(up: str) -> np.ndarray:
    """The 3x3 rotation project frame -> a file whose up axis is ``up`` ("Y" or "Z", "+" allowed)."""
    u = str(up).upper().lstrip("+")
    if u not in ("Y", "Z"):
        raise ValueError(f"up must be 'Y' or 'Z', got {up!r}")
    return np.eye(3) if u == "Y" else Y_TO_Z


def normalise_up(up: str) -> str:
    up_rotation(up)
    return str(up).upper().lstrip("+")
