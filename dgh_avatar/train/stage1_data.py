"""Stage I training data: simulated sequences of one groom on one body, read from a geometry
dataset, merged, split, or made synthetically for tests.

Convention:
    :class:`Stage1Data` is a canonical groom in the head frame (the settled groom the sequences
    start from, ``[S, V, 3]``), the ``collider`` (anything with ``sdf(points, pose)``: the collider
    of the dataset or the analytic test body; ``body`` is the same object, its older name) and :class:`Sequence` s of simulated world positions
    ``[T, S, V, 3]`` with the :class:`~dgh_avatar.motion.HeadMotion` that drove them. Metres; all
    sequences of one data set turn the head about one pivot.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from ..errors import DGHError
from ..models.checkpoint import strands_hash
from ..models.volumes import BodyLike, describe_body
from ..motion import HeadMotion, HeadPose, MotionError


class DataError(ValueError, DGHError):
    """Empty, inconsistent or mismatched training data."""


class Sequence:
    """One simulated sequence: world hair positions ``[T, S, V, 3]`` (frame 0 = the settled start
    state) and the :class:`~dgh_avatar.motion.HeadMotion` that drove them (``head_motion``; its
    ``rotvecs``, ``translations``, ``pivot`` and ``fps`` are readable here too).

    Built as before from the arrays, ``Sequence(positions, rotvecs, translations, pivot, fps, name)``,
    or from a motion with :meth:`from_motion`. Bad input raises :class:`DataError` naming the sequence."""

    __slots__ = ("positions", "head_motion", "name")

    def __init__(self, positions: np.ndarray, rotvecs: np.ndarray, translations: np.ndarray, pivot: np.ndarray,
                 fps: float = 30.0, name: str = ""):
        # positions: [T, S, V, 3]; rotvecs, translations: [T, 3] (axis-angle radians, metres); pivot: [3]
        self.name = name
        self.positions = p = np.asarray(positions, np.float32)
        if p.ndim != 4 or p.shape[-1] != 3:
            raise DataError(f"sequence {name!r}: positions must be [T, S, V, 3], got {list(p.shape)}")
        rv = np.asarray(rotvecs, np.float64).reshape(-1, 3)
        tr = np.asarray(translations, np.float64).reshape(-1, 3)
        if rv.shape[0] != p.shape[0] or tr.shape[0] != p.shape[0]:
            raise DataError(f"sequence {name!r}: {p.shape[0]} frames but {rv.shape[0]} poses")
        if not (np.isfinite(rv).all() and np.isfinite(tr).all()):
            raise DataError(f"sequence {name!r}: head poses contain NaN or inf")
        try:
            self.head_motion = HeadMotion(rv, tr, pivot, float(fps))
        except MotionError as e:  # a non-finite pivot, fps <= 0
            raise DataError(f"sequence {name!r}: {e}") from e
        if not np.isfinite(p).all():
            raise DataError(f"sequence {name!r}: hair positions contain NaN or inf")

    @classmethod
    def from_motion(cls, positions: np.ndarray, motion: HeadMotion, name: str = "") -> "Sequence":
        return cls(positions, motion.rotvecs, motion.translations, motion.pivot, motion.fps, name)

    @property
    def rotvecs(self) -> np.ndarray:  # [T, 3]
        return self.head_motion.rotvecs

    @property
    def translations(self) -> np.ndarray:  # [T, 3]
        return self.head_motion.translations

    @property
    def pivot(self) -> np.ndarray:  # [3]
        return self.head_motion.pivot

    @property
    def fps(self) -> float:
        return self.head_motion.fps

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    def __repr__(self) -> str:
        return f"Sequence(name={self.name!r}, positions={list(self.positions.shape)}, fps={self.fps})"

    def pose(self, t: int) -> HeadPose:
        return self.head_motion[t]

    def motion(self) -> HeadMotion:
        return self.head_motion

    def slice(self, start: int = 0, stop: int | None = None) -> "Sequence":
        """Frames ``start..stop-1`` (Python slice rules) as a new sequence of the same name."""
        r = slice(start, stop)
        try:
            return Sequence.from_motion(self.positions[r], self.head_motion.slice(start, stop), self.name)
        except MotionError as e:  # an empty slice
            raise DataError(f"sequence {self.name!r}: {e}") from e


# the appearance checkpoints' hash of the same [S, V, 3] strands: one function under both names
groom_hash = strands_hash


@dataclass
class Stage1Data:
    canonical: np.ndarray  # [S, V, 3] settled groom in the head frame
    sequences: list[Sequence]
    collider: BodyLike  # what the hair collides with: sdf(points, pose)
    name: str = "data"
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.canonical = np.asarray(self.canonical, np.float32)
        if self.canonical.ndim != 3 or self.canonical.shape[-1] != 3 or self.canonical.shape[1] < 2:
            raise DataError(f"canonical groom must be [S, V>=2, 3], got {list(self.canonical.shape)}")
        if not np.isfinite(self.canonical).all():
            raise DataError("canonical groom contains NaN or inf")
        if len(self.sequences) == 0:
            raise DataError(f"dataset {self.name!r} has no sequences")
        for s in self.sequences:
            if s.positions.shape[1:] != self.canonical.shape:
                raise DataError(f"sequence {s.name!r} has hair {list(s.positions.shape[1:])}, the canonical groom is "
                                f"{list(self.canonical.shape)}: the data come from another groom")
            if not np.allclose(s.pivot, self.sequences[0].pivot, atol=1e-6):
                raise DataError(f"sequence {s.name!r} turns the head about {s.pivot.tolist()}, sequence "
                                f"{self.sequences[0].name!r} about {self.sequences[0].pivot.tolist()}: one dataset has one head pivot")

    @property
    def body(self) -> BodyLike:
        """The collider under its older name (kept for callers)."""
        return self.collider

    @property
    def groom_hash(self) -> str:
        return groom_hash(self.canonical)

    @property
    def num_frames(self) -> int:
        return sum(len(s) for s in self.sequences)

    def bbox_diagonal(self) -> float:
        c = self.canonical.reshape(-1, 3)
        return float(np.linalg.norm(c.max(0) - c.min(0)))

    def rigid(self, seq: int, t: int, idx: np.ndarray | None = None) -> np.ndarray:
        """[S, V, 3] canonical groom rigidly attached to the head at frame t; with ``idx`` only those
        points of the flattened groom, ``[n, 3]`` (without transforming the whole groom)."""
        can = self.canonical if idx is None else self.canonical.reshape(-1, 3)[idx]
        return self.sequences[seq].pose(t).apply(can).astype(np.float32)

    def summary(self) -> dict:
        S, V = self.canonical.shape[:2]
        return {"name": self.name, "sequences": len(self.sequences), "frames": self.num_frames, "strands": S,
                "vertices": V, "groom_hash": self.groom_hash, "body": describe_body(self.collider), **self.extra}


def load_geometry_data(root: str | os.PathLike, split: str = "train", limit: int | None = None,
                       canonical: Literal["settled", "gravity_free"] = "settled") -> Stage1Data:
    """Read a geometry dataset written by ``dgh dataset geometry`` (:mod:`dgh_avatar.data.geometry`).

    ``canonical``: the groom the models take as P_can, ``"settled"`` (default: the rest shape under
    gravity that every sequence starts from, in the head frame) or ``"gravity_free"`` (the groom as
    modelled). The body is the dataset's collider (the simulator's SDF grids: fast to query)."""
    from ..data.geometry import GeometryDataset, GeometryDatasetError

    try:
        ds = GeometryDataset(root)
        ids = list(ds.sequences(split))
    except GeometryDatasetError as e:
        raise DataError(str(e)) from e
    if limit is not None:
        ids = ids[:limit]
    if not ids:
        raise DataError(f"{root}: no {split!r} sequences")
    seqs = []
    for sid in ids:
        r = ds.load(sid)
        seqs.append(Sequence(r.positions, r.rotvecs, r.translations, r.pivot, float(r.fps), f"seq_{int(sid):05d}"))
    if canonical not in ("settled", "gravity_free"):
        raise ValueError(f"canonical must be 'settled' or 'gravity_free', got {canonical!r}")
    pts = ds.settled if canonical == "settled" else ds.canonical
    man = ds.manifest
    extra = {"root": str(root), "split": split, "canonical": canonical, "dataset_groom": man.get("groom", {}),
             "dataset_body": man.get("body", {}), "dataset_preset": man.get("config", {}).get("preset"),
             "style": man.get("config", {}).get("style")}
    return Stage1Data(np.asarray(pts, np.float32), seqs, ds.collider(), name=Path(root).name, extra=_plain(extra))


def merge_data(parts: list[Stage1Data]) -> Stage1Data:
    """One training set from several datasets of the same groom and body (e.g. a folder written
    with ``first_sequence`` that adds sequences to another): the sequences in the given order.

    Raises :class:`DataError` when the settled grooms differ (the hash of the canonical groom the
    models take as input), when the bodies differ (by the datasets' body hashes where known) or
    the frame rates do, and when a sequence occurs in two parts (the datasets overlap)."""
    if not parts:
        raise DataError("merge_data: no datasets given")
    if len(parts) == 1:
        return parts[0]
    first = parts[0]
    where = lambda d: d.extra.get("root", d.name)  # noqa: E731
    seen: dict[str, str] = {}
    for d in parts:
        if d.groom_hash != first.groom_hash:
            raise DataError(f"{where(d)}: groom {d.groom_hash} differs from {where(first)}'s {first.groom_hash} "
                            "(a dataset from another groom cannot add training sequences)")
        hb, ha = (d.extra.get("dataset_body") or {}).get("hash"), (first.extra.get("dataset_body") or {}).get("hash")
        if ha and hb and ha != hb:
            raise DataError(f"{where(d)}: body {hb[:16]} differs from {where(first)}'s {ha[:16]}")
        if d.sequences[0].fps != first.sequences[0].fps:
            raise DataError(f"{where(d)}: {d.sequences[0].fps} fps, {where(first)} has {first.sequences[0].fps}")
        for s in d.sequences:
            if s.name and s.name in seen:
                raise DataError(f"{where(d)}: sequence {s.name} is also in {seen[s.name]} (the datasets overlap)")
            seen[s.name] = where(d)
    extra = dict(first.extra)
    extra["roots"] = [where(d) for d in parts]
    extra["root"] = "+".join(extra["roots"])
    return Stage1Data(first.canonical, [s for d in parts for s in d.sequences], first.collider,
                      name="+".join(d.name for d in parts), extra=_plain(extra))


# ---------------------------------------------------------------------- synthetic data (tests, smoke runs)
def synthetic_data(num_sequences: int = 4, frames: int = 40, num_strands: int = 300, num_vertices: int = 16,
                   seed: int = 0, style: str = "straight", length: float = 0.25, dynamics: Literal["spring", "xpbd"] = "spring",
                   amplitude: float = 1.0, fps: float = 30.0) -> Stage1Data:
    """Small data sets without the dataset pipeline, on the analytic test body (sphere head on
    capsule shoulders, :mod:`dgh_avatar.sim.analytic`).

    ``dynamics="spring"`` (instant; for tests): each vertex follows a damped spring towards a
    pose-dependent target, where tips partly keep their world position (a gravity-like sag) and
    roots follow the head exactly, which gives lag, overshoot and settling. ``"xpbd"`` runs the
    real simulator (settled groom, body collisions; seconds to minutes)."""
    from ..motion import random_motion
    from ..sim.analytic import analytic_collider, make_strands

    strands = make_strands(num_strands, num_vertices, length, style, seed=seed)
    collider = analytic_collider(voxel_size=0.006)
    motions = [random_motion(frames, fps=fps, seed=seed * 1000 + i + 1, amplitude=amplitude) for i in range(num_sequences)]
    seqs = []
    if dynamics == "xpbd":
        from ..sim import HairSimulator, SimConfig

        sim = HairSimulator(strands, collider, SimConfig(settle_frames=80))
        canonical = sim.settle()
        for i, m in enumerate(motions):
            r = sim.simulate(m, progress=False)
            seqs.append(Sequence.from_motion(r.positions, m, f"synthetic_{i:03d}"))
    elif dynamics == "spring":
        canonical = strands.astype(np.float32)
        seg = np.linalg.norm(np.diff(canonical, axis=1), axis=-1)
        u = np.concatenate([np.zeros((canonical.shape[0], 1)), np.cumsum(seg, 1)], 1)
        u = (u / np.maximum(u[:, -1:], 1e-9))[..., None]  # [S, V, 1] arc parameter 0 (root) .. 1 (tip)
        sag, k, beta = 0.35 * u ** 2, 1.0 - 0.75 * u, 0.85 * u
        for i, m in enumerate(motions):
            out = np.empty((len(m),) + canonical.shape, np.float32)
            y = v = None
            for t in range(len(m)):
                pose = m[t]
                x = pose.apply(canonical).astype(np.float64)
                target = (1 - sag) * x + sag * (canonical + pose.translation)
                if y is None:
                    y, v = target, np.zeros_like(target)
                else:
                    v = beta * v + k * (target - y)
                    y = y + v
                out[t] = y
            seqs.append(Sequence.from_motion(out, m, f"synthetic_{i:03d}"))
    else:
        raise ValueError(f"unknown synthetic dynamics {dynamics!r}")
    return Stage1Data(canonical, seqs, collider, name=f"synthetic-{dynamics}-{style}",
                      extra={"synthetic": dynamics, "seed": seed})


def split_data(data: Stage1Data, test_sequences: int) -> tuple[Stage1Data, Stage1Data]:
    """First sequences for training, the last ``test_sequences`` held out (the paper: 90 / 10)."""
    if not 0 < test_sequences < len(data.sequences):
        raise DataError(f"cannot hold out {test_sequences} of {len(data.sequences)} sequences")
    a = dataclasses.replace(data, sequences=data.sequences[:-test_sequences], extra={**data.extra, "split": "train"})
    b = dataclasses.replace(data, sequences=data.sequences[-test_sequences:], extra={**data.extra, "split": "test"})
    return a, b


def _plain(d):
    """``d`` with numpy scalars, tuples and other objects turned into JSON-plain values (checkpoint meta)."""
    if isinstance(d, dict):
        return {str(k): _plain(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_plain(v) for v in d]
    if isinstance(d, (np.integer,)):
        return int(d)
    if isinstance(d, (np.floating,)):
        return float(d)
    if isinstance(d, (str, int, float, bool)) or d is None:
        return d
    return str(d)
