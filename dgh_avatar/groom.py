"""Groom: a set of hair strands with per-strand attributes.

Convention:
    Strands are polylines from the root (index 0, on the scalp) to the tip, float32 positions in
    metres in the avatar's canonical frame (right-handed, y up, the avatar faces +z). Strands may
    have different vertex counts as read from files (``strands``, a list of ``[V_i, 3]`` arrays);
    the models need a fixed count, which :meth:`Groom.resample` produces by arc length, after
    which ``points`` is the dense ``[S, V, 3]`` array. Per-strand ``colors`` are linear RGB in
    [0, 1] ``[S, 3]``; ``thickness`` is the strand diameter in metres ``[S]``.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from .errors import DGHError

DEFAULT_COLOR = (0.25, 0.16, 0.09)  # medium brown
DEFAULT_THICKNESS = 7e-5  # 70 micrometres, a typical human hair diameter


class GroomError(ValueError, DGHError):
    """Invalid groom data (empty groom, one-vertex strands, non-finite points, ...)."""


@dataclass
class Groom:
    strands: list[np.ndarray]  # S x [V_i, 3] float32
    colors: np.ndarray | None = None  # [S, 3]
    thickness: np.ndarray | None = None  # [S]
    name: str = "groom"
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # per-strand [S] arrays (e.g. transparency)

    def __post_init__(self) -> None:
        strands = [np.ascontiguousarray(np.asarray(s, dtype=np.float32)) for s in self.strands]
        if len(strands) == 0:
            raise GroomError(f"groom {self.name!r} has no strands")
        for i, s in enumerate(strands):
            if s.ndim != 2 or s.shape[1] != 3:
                raise GroomError(f"groom {self.name!r}: strand {i} has shape {list(s.shape)}, expected [V, 3]")
            if s.shape[0] < 2:
                raise GroomError(f"groom {self.name!r}: strand {i} has {s.shape[0]} vertex; a strand needs at least 2")
            if not np.isfinite(s).all():
                raise GroomError(f"groom {self.name!r}: strand {i} has non-finite coordinates")
        self.strands = strands
        S = len(strands)
        if self.colors is None:
            self.colors = np.tile(np.asarray(DEFAULT_COLOR, np.float32), (S, 1))
        self.colors = np.asarray(self.colors, dtype=np.float32).reshape(-1, 3)
        if self.colors.shape[0] == 1 and S > 1:
            self.colors = np.tile(self.colors, (S, 1))
        if self.thickness is None:
            self.thickness = np.full(S, DEFAULT_THICKNESS, np.float32)
        self.thickness = np.asarray(self.thickness, dtype=np.float32).reshape(-1)
        if self.thickness.shape[0] == 1 and S > 1:
            self.thickness = np.full(S, self.thickness[0], np.float32)
        if self.colors.shape[0] != S or self.thickness.shape[0] != S:
            raise GroomError(f"groom {self.name!r}: {S} strands but {self.colors.shape[0]} colours and "
                             f"{self.thickness.shape[0]} thickness values")
        self.extras = {k: np.asarray(v) for k, v in self.extras.items()}
        for k, v in self.extras.items():
            if v.shape[0] != S:
                raise GroomError(f"groom {self.name!r}: extra {k!r} has {v.shape[0]} rows for {S} strands")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_points(cls, points: np.ndarray, **kw) -> "Groom":
        """points: [S, V, 3]."""
        points = np.asarray(points, dtype=np.float32)
        if points.ndim != 3 or points.shape[2] != 3:
            raise GroomError(f"from_points expects [S, V, 3], got {list(points.shape)}")
        return cls(list(points), **kw)

    # ------------------------------------------------------------------ views
    @property
    def num_strands(self) -> int:
        return len(self.strands)

    @property
    def vertex_counts(self) -> np.ndarray:  # [S]
        return np.array([len(s) for s in self.strands], dtype=np.int64)

    @property
    def num_points(self) -> int:
        return int(self.vertex_counts.sum())

    @property
    def is_uniform(self) -> bool:
        c = self.vertex_counts
        return bool((c == c[0]).all())

    @property
    def points(self) -> np.ndarray:
        """[S, V, 3]; only when every strand has the same vertex count (see :meth:`resample`)."""
        if not self.is_uniform:
            raise GroomError(f"groom {self.name!r} has strands of {self.vertex_counts.min()}..{self.vertex_counts.max()} "
                             "vertices; call groom.resample(V) for a dense [S, V, 3] array")
        return np.stack(self.strands)

    @property
    def roots(self) -> np.ndarray:  # [S, 3]
        return np.stack([s[0] for s in self.strands])

    def flat_points(self) -> np.ndarray:  # [sum V_i, 3]
        return np.concatenate(self.strands)

    def strand_lengths(self) -> np.ndarray:  # [S]
        return np.array([np.linalg.norm(np.diff(s, axis=0), axis=1).sum() for s in self.strands], np.float64)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        p = self.flat_points()
        return p.min(0), p.max(0)

    def bbox_diagonal(self) -> float:
        lo, hi = self.bounds()
        return float(np.linalg.norm(hi - lo))

    def content_hash(self) -> str:
        """SHA-256 of the strand geometry (vertex counts and float32 positions)."""
        h = hashlib.sha256()
        h.update(self.vertex_counts.astype("<i8").tobytes())
        h.update(self.flat_points().astype("<f4").tobytes())
        return h.hexdigest()

    # ------------------------------------------------------------------ editing
    def resample(self, num_vertices: int = 24) -> "Groom":
        """Every strand resampled to ``num_vertices`` points uniformly spaced by arc length
        (root and tip kept exactly). Zero-length segments are skipped."""
        if num_vertices < 2:
            raise GroomError("resample needs at least 2 vertices per strand")
        out = []
        u = np.linspace(0.0, 1.0, num_vertices)
        for s in self.strands:
            s64 = s.astype(np.float64)
            seg = np.linalg.norm(np.diff(s64, axis=0), axis=1)
            cum = np.concatenate([[0.0], np.cumsum(seg)])
            total = cum[-1]
            if total <= 0:
                out.append(np.repeat(s64[:1], num_vertices, 0))
                continue
            keep = np.concatenate([[True], seg > 0])
            c, p = cum[keep] / total, s64[keep]
            res = np.stack([np.interp(u, c, p[:, k]) for k in range(3)], -1)
            res[0], res[-1] = s64[0], s64[-1]
            out.append(res)
        return Groom(out, self.colors.copy(), self.thickness.copy(), self.name, dict(self.extras))

    def select(self, index) -> "Groom":
        idx = np.arange(self.num_strands)[np.asarray(index)]
        return Groom([self.strands[i] for i in idx], self.colors[idx], self.thickness[idx], self.name,
                     {k: v[idx] for k, v in self.extras.items()})

    def transformed(self, R: np.ndarray | None = None, t: np.ndarray | None = None, scale: float = 1.0) -> "Groom":
        """``x' = scale * R x + t`` for every vertex (unit/axis conversions, rigid moves)."""
        R = np.eye(3) if R is None else np.asarray(R, np.float64)
        t = np.zeros(3) if t is None else np.asarray(t, np.float64)
        out = [(scale * s.astype(np.float64) @ R.T + t) for s in self.strands]
        return Groom(out, self.colors.copy(), self.thickness.copy() * abs(scale), self.name, dict(self.extras))

    def with_points(self, points: np.ndarray) -> "Groom":
        """Same attributes, new dense positions [S, V, 3] (e.g. a simulated frame)."""
        points = np.asarray(points, np.float32)
        if points.shape[0] != self.num_strands:
            raise GroomError(f"with_points: {points.shape[0]} strands given, groom has {self.num_strands}")
        return Groom(list(points), self.colors, self.thickness, self.name, dict(self.extras))
