"""Shared pieces of the strand adapters (:mod:`dgh_avatar.adapters.strands`): the error type, the
parsed-strands record, format resolution and the constants the format modules share."""

from __future__ import annotations

import os
from typing import Literal
from pathlib import Path
from dataclasses import dataclass, field

import numpy as np

from dgh_avatar.errors import DGHError



UpAxis = Literal["+y", "-y", "+z", "-z", "+x", "-x"]

_HAIR_MAGIC = b"HAIR"
_HAIR_HEADER_BYTES = 128
_HAIR_SEGMENTS, _HAIR_POINTS, _HAIR_THICKNESS, _HAIR_TRANSPARENCY, _HAIR_COLORS = 1, 2, 4, 8, 16
_BIN_FLOATS_PER_POINT = 7
_PLY_HEADER_MAX_BYTES = 1 << 20

# Proper rotations (det +1) taking the file's up axis to +y.
_UP_ROTATIONS = {
    "+y": np.eye(3),
    "-y": np.diag([1.0, -1.0, -1.0]),  # 180 degrees about x
    "+z": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),  # -90 degrees about x: (x, y, z) -> (x, z, -y)
    "-z": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),  # +90 degrees about x: (x, y, z) -> (x, -z, y)
    # beyond the four usual ones: the CT2Hair test groom hangs along -x
    "+x": np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]),  # +90 degrees about z: (x, y, z) -> (-y, x, z)
    "-x": np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]]),  # -90 degrees about z: (x, y, z) -> (y, -x, z)
}


class StrandFormatError(ValueError, DGHError):
    """A strand file that cannot be read or written as asked; ``path`` and ``problem`` say why."""

    def __init__(self, path: str | os.PathLike, problem: str | None = None):
        if problem is None:  # StrandFormatError("message") also works, without a path
            path, problem = "", str(path)
        super().__init__(str(path), problem)
        self.path = str(path)
        self.problem = problem

    def __str__(self) -> str:
        return f"{self.path}: {self.problem}" if self.path else self.problem


@dataclass
class _RawStrands:
    """What a parser found, before validation and unit conversion."""

    format: str
    counts: np.ndarray  # [S] int64
    points: np.ndarray  # [P, 3] float32, P = counts.sum()
    point_colors: np.ndarray | None = None  # [P, 3]
    point_thickness: np.ndarray | None = None  # [P]
    point_transparency: np.ndarray | None = None  # [P]
    colors: np.ndarray | None = None  # [S, 3]
    thickness: np.ndarray | None = None  # [S]
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # [S]
    name: str | None = None
    has_colors: bool = False  # per point or per strand values stored in the file
    has_thickness: bool = False
    meta: dict = field(default_factory=dict)  # JSON-serialisable header facts for strands_info


# ---------------------------------------------------------------------------------------- helpers
def _resolve_format(path: Path, format: str | None, allowed: tuple[str, ...]) -> str:
    ext = format if format is not None else path.suffix
    ext = ext.lower()
    if ext and not ext.startswith("."):
        ext = "." + ext
    if ext not in allowed:
        what = f"format {format!r}" if format is not None else f"extension {path.suffix!r}"
        extra = " (USD is written as text: .usda)" if ext in (".usdc", ".usd") else ""
        raise StrandFormatError(path, f"unknown strand {what}{extra}; expected one of {', '.join(allowed)}")
    return ext[1:]


def _short_strand(path: Path, i: int, n: int, how_many: int | None = None) -> StrandFormatError:
    more = f" ({how_many} such strands)" if how_many and how_many > 1 else ""
    return StrandFormatError(path, f"strand {i} has {n} {'vertex' if n == 1 else 'vertices'}; "
                                   f"a strand needs at least 2{more}")


def _exception_text(e: BaseException) -> str:
    """The last line of an exception's message, never failing (pxr's ``Tf.ErrorException`` raises in
    ``str()`` when the message quotes invalid UTF-8 from the file)."""
    try:
        text = str(e)
    except Exception:
        text = f"{type(e).__name__} whose message is not valid UTF-8 (the file has bytes that are not text)"
    lines = text.strip().splitlines()
    return (lines[-1] if lines else type(e).__name__)[:200]
