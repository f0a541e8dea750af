"""Reader of a geometry dataset folder (layout in :mod:`dgh_avatar.data.geometry`): :class:`GeometryDataset`
and its :class:`GeometrySequence`."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterator, Literal, NamedTuple

import numpy as np

from ..groom import Groom
from ..io_utils import read_npz, reading
from ..motion import HeadMotion


class GeometrySequence(NamedTuple):
    seq_id: int
    split: str
    seed: int
    positions: np.ndarray  # [T, S, V, 3] float32
    rotvecs: np.ndarray  # [T, 3]
    translations: np.ndarray  # [T, 3]
    pivot: np.ndarray  # [3]
    fps: float
    head_matrices: np.ndarray  # [T, 4, 4]
    torso_matrices: np.ndarray  # [T, 4, 4]

    def motion(self) -> HeadMotion:
        return HeadMotion(self.rotvecs, self.translations, self.pivot, self.fps)


def _reading(path: Path, what: str):
    """:func:`dgh_avatar.io_utils.reading` with this reader's error type."""
    return reading(path, what, GeometryDatasetError)


class GeometryDataset:
    """Reader of a geometry dataset folder (see the module docstring); validates as it goes and
    names the offending file in every error.

    ``sequences(split)`` lists ids; ``load(id)`` returns a :class:`GeometrySequence`;
    ``rigid(id)`` the rigid baseline; ``canonical`` / ``settled`` the groom ``[S, V, 3]``.
    """

    def __init__(self, root: str | os.PathLike, check_shards: bool = True) -> None:
        self.root = Path(root)
        mpath = self.root / "manifest.json"
        if not mpath.exists():
            raise GeometryDatasetError(f"{mpath}: no manifest; not a geometry dataset folder")
        with _reading(mpath, "manifest"):
            try:
                self.manifest = json.loads(mpath.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError, OSError) as e:
                raise GeometryDatasetError(f"{mpath}: unreadable manifest: {e}") from None
            if not isinstance(self.manifest, dict):
                raise GeometryDatasetError(f"{mpath}: the manifest is a JSON {type(self.manifest).__name__}, not an object")
            if self.manifest.get("format") != FORMAT:
                raise GeometryDatasetError(f"{mpath}: format {self.manifest.get('format')!r}, expected {FORMAT!r}")
            for key in ("config", "split", "sequences", "shapes"):
                if key not in self.manifest:
                    raise GeometryDatasetError(f"{mpath}: manifest lacks {key!r}")
            self.config = GeometryDatasetConfig.from_dict(self.manifest["config"])
            self.shape = tuple(int(n) for n in self.manifest["shapes"]["positions"])
            if len(self.shape) != 4 or min(self.shape) < 1 or self.shape[3] != 3:
                raise GeometryDatasetError(f"{mpath}: positions shape {list(self.shape)} is not [T, S, V, 3]")
            self._entries = {int(e["id"]): e for e in self.manifest["sequences"]}
            files = [str(e["file"]) for e in self._entries.values()]
            for split in ("train", "test"):
                [int(i) for i in self.manifest["split"][split]]
        cpath = self.root / "canonical.npz"
        if not cpath.exists():
            raise GeometryDatasetError(f"{cpath}: missing (the dataset was never settled; rerun the writer)")
        z = read_npz(cpath, GeometryDatasetError, "canonical npz")
        with _reading(cpath, "canonical npz"):
            self.canonical = z["canonical"]
            self.settled = z["settled"]
            self._canonical_arrays = {k: z[k] for k in z.files if k not in ("canonical", "settled")}
            if self.canonical.shape != self.shape[1:] or self.settled.shape != self.shape[1:]:
                raise GeometryDatasetError(f"{cpath}: groom {list(self.canonical.shape)} / settled "
                                           f"{list(self.settled.shape)} do not match the manifest {list(self.shape[1:])}")
            for name in ("canonical", "settled"):
                if not np.isfinite(getattr(self, name)).all():
                    raise GeometryDatasetError(f"{cpath}: the {name} groom holds NaN or Inf")
        if check_shards:
            missing = [f for f in files if not (self.root / f).exists()]
            if missing:
                raise GeometryDatasetError(
                    f"{self.root / missing[0]}: missing shard ({len(missing)} of {len(self._entries)} missing; "
                    "the dataset is incomplete: rerun `dgh dataset geometry` with the same --out to resume)")

    def __len__(self) -> int:
        return len(self._entries)

    def __iter__(self) -> Iterator[GeometrySequence]:
        for i in self.sequences("all"):
            yield self.load(i)

    @property
    def complete(self) -> bool:
        return bool(self.manifest.get("complete"))

    def sequences(self, split: Split = "all") -> list[int]:
        if split == "all":
            return sorted(self._entries)
        if split not in ("train", "test"):
            raise GeometryDatasetError(f"split must be 'train', 'test' or 'all', got {split!r}")
        return list(self.manifest["split"][split])

    def path(self, seq_id: int) -> Path:
        if int(seq_id) not in self._entries:
            raise GeometryDatasetError(f"{self.root}: no sequence {seq_id} (has {len(self)})")
        return self.root / self._entries[int(seq_id)]["file"]

    def load(self, seq_id: int) -> GeometrySequence:
        path = self.path(seq_id)
        if not path.exists():
            raise GeometryDatasetError(f"{path}: missing shard (rerun the writer with the same --out to resume)")
        z = read_npz(path, lambda m: GeometryDatasetError(f"{m}; delete the shard and rerun the writer to redo it"),
                     "geometry shard")
        need = ("positions", "rotvecs", "translations", "pivot", "fps", "head_matrices")
        missing = [k for k in need if k not in z]
        if missing:
            raise GeometryDatasetError(f"{path}: shard lacks {missing}")
        with _reading(path, "geometry shard"):
            return self._sequence(path, int(seq_id), {k: z[k] for k in z.files if k != "sim_config"})

    def _sequence(self, path: Path, seq_id: int, arr: dict) -> GeometrySequence:
        pos = arr["positions"]
        if pos.shape != self.shape or pos.dtype != np.float32:
            raise GeometryDatasetError(f"{path}: positions {list(pos.shape)} {pos.dtype}, manifest says "
                                       f"{list(self.shape)} float32")
        T = self.shape[0]
        for k, shp in (("rotvecs", (T, 3)), ("translations", (T, 3)), ("pivot", (3,)), ("head_matrices", (T, 4, 4))):
            if arr[k].shape != shp:
                raise GeometryDatasetError(f"{path}: {k} has shape {list(arr[k].shape)}, expected {list(shp)}")
        if "seq_id" in arr and int(arr["seq_id"]) != int(seq_id):
            raise GeometryDatasetError(f"{path}: holds sequence {int(arr['seq_id'])}, expected {seq_id}")
        torso = arr.get("torso_matrices", np.tile(np.eye(4, dtype=np.float32), (T, 1, 1)))
        if torso.shape != (T, 4, 4):
            raise GeometryDatasetError(f"{path}: torso_matrices has shape {list(torso.shape)}, expected {[T, 4, 4]}")
        for k in ("positions", "head_matrices"):
            if not np.isfinite(arr[k]).all():
                raise GeometryDatasetError(f"{path}: {k} hold NaN or Inf")
        e = self._entries[int(seq_id)]
        seq = GeometrySequence(int(seq_id), str(e.get("split", "train")), int(e.get("seed", -1)), pos,
                               arr["rotvecs"], arr["translations"], arr["pivot"], float(arr["fps"]),
                               arr["head_matrices"], torso)
        seq.motion()  # validates the poses (finite, fps > 0): a MotionError names the shard
        return seq

    def motion(self, seq_id: int) -> HeadMotion:
        return self.load(seq_id).motion()

    def rigid(self, seq_id: int, source: Literal["canonical", "settled"] = "canonical") -> np.ndarray:
        """The rigid baseline ``[T, S, V, 3]``: the canonical (default, the paper's lower bound) or the
        settled groom rigidly attached to the head for this sequence's poses."""
        from ..sim import rigid_sequence

        pts = self.canonical if source == "canonical" else self.settled
        return rigid_sequence(pts, self.motion(seq_id))

    def groom(self, settled: bool = False) -> Groom:
        pts = self.settled if settled else self.canonical
        a = self._canonical_arrays
        with _reading(self.root / "canonical.npz", "groom colours/thickness"):
            return Groom.from_points(pts, colors=a.get("colors"), thickness=a.get("thickness"),
                                     name=str((self.manifest.get("groom") or {}).get("name", "groom")))

    def body(self):
        """The body as a :class:`~dgh_avatar.body.BodyModel`; for a dataset of a voxelized avatar (no
        mesh) its :class:`~dgh_avatar.sim.BodyCollider`."""
        from ..body import BodyModel

        a = self._canonical_arrays
        if "body_vertices" not in a:
            return self.collider()
        return BodyModel(a["body_vertices"], a["body_faces"], a["body_pivot"], a["body_head_weights"],
                         self.manifest.get("body", {}).get("name", "body"))

    def collider(self):
        from ..sim import BodyCollider

        return BodyCollider.from_arrays(self._canonical_arrays)

    def __repr__(self) -> str:
        return (f"GeometryDataset({str(self.root)!r}, sequences={len(self)}, shape={list(self.shape)}, "
                f"complete={self.complete})")


# last, so that either module can be imported first: geometry imports this one at its end, after these names
from .geometry import FORMAT, GeometryDatasetConfig, GeometryDatasetError, Split  # noqa: E402
