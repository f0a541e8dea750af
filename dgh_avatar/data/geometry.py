"""Geometry dataset: simulated hair sequences for Stage I (the paper's XPBD training data).

Layout of a dataset folder::

    manifest.json            format, config, seeds, split, groom/body hashes, versions, per-sequence status
    canonical.npz            canonical groom [S, V, 3] (gravity-free, head frame), settled groom [S, V, 3],
                             body mesh (vertices, faces, head_weights, pivot) and the collider's SDF grids
    sequences/seq_00000.npz  one shard per sequence (see :class:`GeometrySequence`)

Convention:
    Every sequence starts from the settled groom placed at the first head pose, at rest; frame 0 is
    that state. ``positions [T, S, V, 3]`` float32 world metres; head pose per frame as axis-angle
    ``rotvecs [T, 3]`` (radians), ``translations [T, 3]`` and ``pivot [3]`` (a head point x moves to
    ``R (x - pivot) + pivot + t``); ``head_matrices [T, 4, 4]`` the same as 4x4 transforms of the
    head part of the body; ``torso_matrices [T, 4, 4]`` (identity: the torso is static).
    The rigid baseline (the paper's lower bound: the canonical groom rigidly attached to the head)
    is not stored; :meth:`GeometryDataset.rigid` computes it.

Writing is resumable: shards are written atomically (a killed run leaves no half shard), a rerun with
the same settings skips finished shards and does the rest; different settings are refused.
Sequences can be simulated by several processes (``workers``; spawn-safe).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from ..errors import DGHError
from ..groom import Groom
from ..motion import HeadMotion, random_motion
from ..io_utils import read_npz
from ..sim.config import SimConfig

FORMAT = "dgh-geometry-dataset/1"
Split = Literal["train", "test", "all"]


class GeometryDatasetError(ValueError, DGHError):
    """A geometry dataset folder or shard is missing, inconsistent or was written with other settings."""


# ---------------------------------------------------------------------- configuration
@dataclass
class GeometryDatasetConfig:
    """What a geometry dataset contains. Saved in ``manifest.json``; a resumed run must match it.

    style: toy groom style (``dgh_avatar.toy.make_groom``) when no groom file is given.
    num_strands: strands of the toy groom; for a groom file, an upper bound (evenly spaced guide
        strands are kept when the file has more). num_vertices: vertices per strand (resampled).
    num_sequences x frames at fps: the motion sequences (paper: 100 x 100 at 30 fps).
    test_fraction: share of sequences in the test split (paper: 10 of 100), drawn with ``seed``.
    first_sequence: id of the first sequence. Sequence ``i`` always has the motion seed
        ``sequence_seed(seed, i)`` and the groom depends on ``seed`` alone, so a second folder with the
        same settings and ``first_sequence`` = the first folder's ``num_sequences`` holds *more*
        sequences of the same groom, none repeating a motion of the first (with ``test_fraction=0``:
        extra training data that leaves the first folder's test split untouched). Omitted from
        ``to_dict`` when 0, so manifests written before it existed keep their fingerprint.
    motion_amplitude: scale of the random head-motion ranges (``dgh_avatar.motion.MotionRanges``).
    motion_mix: share of each motion kind (``dgh_avatar.motion.MOTION_KINDS``: random splines,
        stop-and-go moves, shakes / nods / slow turns that end still), e.g.
        ``{"spline": 0.5, "stop_and_go": 0.2, "shake_stop": 0.1, "nod_stop": 0.1, "slow_turn": 0.1}``;
        sequence ``i``'s kind and parameters follow from its motion seed (:func:`sequence_motion`).
        None (the default) = splines only; omitted from ``to_dict`` then, so older manifests keep
        their fingerprint.
    voxel_size: collider SDF voxel size of the head part (the torso's is 1.5x).
    """

    preset: str = "toy"
    style: str = "straight"
    num_strands: int = 300
    num_vertices: int = 16
    num_sequences: int = 4
    frames: int = 30
    fps: float = 30.0
    seed: int = 0
    test_fraction: float = 0.1
    first_sequence: int = 0
    motion_amplitude: float = 1.0
    motion_mix: dict | None = None
    voxel_size: float = 0.006
    groom_path: str | None = None
    groom_scale: float = 1.0
    body_path: str | None = None
    sim: SimConfig = field(default_factory=SimConfig)

    def __post_init__(self) -> None:
        if isinstance(self.sim, dict):
            self.sim = SimConfig.from_dict(self.sim)
        if self.num_sequences < 1 or self.frames < 1 or self.num_strands < 1 or self.num_vertices < 2:
            raise GeometryDatasetError("num_sequences, frames, num_strands must be >= 1 and num_vertices >= 2")
        if not 0.0 <= self.test_fraction < 1.0:
            raise GeometryDatasetError(f"test_fraction must be in [0, 1), got {self.test_fraction}")
        if not (self.fps > 0 and self.voxel_size > 0):
            raise GeometryDatasetError("fps and voxel_size must be positive")
        if self.first_sequence < 0:
            raise GeometryDatasetError(f"first_sequence must be >= 0, got {self.first_sequence}")
        if self.motion_mix is not None:
            from ..motion import MOTION_KINDS

            bad = sorted(set(self.motion_mix) - set(MOTION_KINDS))
            if bad:
                raise GeometryDatasetError(f"motion_mix: unknown motion kinds {bad}; choose from {list(MOTION_KINDS)}")
            w = np.asarray(list(self.motion_mix.values()), np.float64)
            if w.size == 0 or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
                raise GeometryDatasetError(f"motion_mix: shares must be finite, >= 0 and not all 0, got {self.motion_mix}")

    @property
    def sequence_ids(self) -> range:
        return range(self.first_sequence, self.first_sequence + self.num_sequences)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["sim"] = self.sim.to_dict()
        if d["first_sequence"] == 0:
            del d["first_sequence"]
        if d["motion_mix"] is None:
            del d["motion_mix"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "GeometryDatasetConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise GeometryDatasetError(f"unknown dataset settings {sorted(unknown)}")
        return cls(**d)


PRESETS: dict[str, dict] = {
    # tests and quick looks: seconds
    "toy": dict(num_strands=300, num_vertices=16, num_sequences=4, frames=30, voxel_size=0.006),
    # the shipped checkpoint's data: ~2k guide strands x 24 (DESIGN.md presets); 100 x 100 as the paper
    "cpu": dict(num_strands=2000, num_vertices=24, num_sequences=100, frames=100, voxel_size=0.004),
    # the paper's scale (GPU users; the simulator still runs on CPU: hours)
    "paper": dict(num_strands=150000, num_vertices=24, num_sequences=100, frames=100, voxel_size=0.004),
}


def preset_config(name: str = "toy", **overrides) -> GeometryDatasetConfig:
    """A preset with overrides (``None`` values are ignored)."""
    if name not in PRESETS:
        raise GeometryDatasetError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
    kw = dict(PRESETS[name], preset=name)
    kw.update({k: v for k, v in overrides.items() if v is not None})
    return GeometryDatasetConfig(**kw)


def split_sequences(num_sequences: int, test_fraction: float, seed: int, first: int = 0) -> dict[str, list[int]]:
    """Deterministic train/test split of the ids ``first .. first + num_sequences - 1`` (a
    permutation drawn with ``seed``; ``first`` only shifts the ids)."""
    n_test = int(round(num_sequences * test_fraction))
    if test_fraction > 0 and num_sequences > 1:
        n_test = max(1, n_test)
    n_test = min(n_test, num_sequences - 1) if num_sequences > 1 else 0
    perm = np.random.default_rng([seed, 7919]).permutation(num_sequences)
    test = sorted(int(i) + first for i in perm[:n_test])
    train = sorted(int(i) + first for i in perm[n_test:])
    return {"train": train, "test": test}


def sequence_seed(seed: int, index: int) -> int:
    """Motion seed of sequence ``index`` (independent streams per sequence)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def sequence_motion(cfg: GeometryDatasetConfig, index: int, pivot) -> tuple[str, HeadMotion]:
    """Motion kind and head motion of sequence ``index`` (deterministic in ``cfg.seed`` and ``index``)."""
    from ..motion import motion_of_kind

    seed = sequence_seed(cfg.seed, index)
    if not cfg.motion_mix:
        return "spline", random_motion(cfg.frames, cfg.fps, seed=seed, pivot=pivot, amplitude=cfg.motion_amplitude)
    kinds = sorted(cfg.motion_mix)
    w = np.asarray([cfg.motion_mix[k] for k in kinds], np.float64)
    kind = kinds[int(np.random.default_rng([seed, 7]).choice(len(kinds), p=w / w.sum()))]
    return kind, motion_of_kind(kind, cfg.frames, cfg.fps, seed=seed, pivot=pivot, amplitude=cfg.motion_amplitude)


def shard_name(index: int) -> str:
    return f"sequences/seq_{index:05d}.npz"


# ---------------------------------------------------------------------- small helpers
def _hash_arrays(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _versions() -> dict:
    import numba
    import scipy

    from .. import __version__

    return {"dgh_avatar": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "numba": numba.__version__}


def npz_array_header(path: str | os.PathLike, name: str) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of array ``name`` in an npz, read from its header only (no data)."""
    with zipfile.ZipFile(path) as zf:
        with zf.open(name + ".npy") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    return tuple(shape), dtype


def _write_json_atomic(path: Path, obj: dict) -> None:
    from ..io_utils import atomic_write

    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False))


def _load_groom(cfg: GeometryDatasetConfig, groom: Groom | None) -> Groom:
    if groom is None and cfg.groom_path:
        from dgh_avatar.adapters.strands import read_strands  # lazy: adapters may import dgh_avatar

        groom = read_strands(cfg.groom_path, scale=cfg.groom_scale) if cfg.groom_scale != 1.0 else read_strands(cfg.groom_path)
    if groom is None:
        from ..toy import make_groom

        return make_groom(cfg.style, cfg.num_strands, cfg.num_vertices, seed=cfg.seed)
    if groom.num_strands > cfg.num_strands:
        groom = groom.select(np.linspace(0, groom.num_strands - 1, cfg.num_strands).round().astype(int))
    if not groom.is_uniform or groom.vertex_counts[0] != cfg.num_vertices:
        groom = groom.resample(cfg.num_vertices)
    return groom


def _load_body(cfg: GeometryDatasetConfig, body=None):
    if body is not None:
        return body
    if cfg.body_path:
        from ..body import BodyModel

        return BodyModel.load(cfg.body_path)
    from ..toy import toy_body

    return toy_body()


# ---------------------------------------------------------------------- worker (spawn-safe)
_WORKER: dict = {}


def _worker_init(root: str, threads: int) -> None:
    if threads > 0:
        from ..threads import set_threads

        set_threads(threads)
    _WORKER.clear()
    _WORKER.update(_build_simulator(Path(root)))


def _build_simulator(root: Path) -> dict:
    from ..sim import BodyCollider, HairSimulator

    manifest = json.loads((root / "manifest.json").read_text())
    cfg = GeometryDatasetConfig.from_dict(manifest["config"])
    with np.load(root / "canonical.npz", allow_pickle=False) as z:
        canonical = z["canonical"]
        settled = z["settled"]
        collider = BodyCollider.from_arrays(z)
    sim = HairSimulator(canonical, collider, cfg.sim)
    sim.settled = settled
    return {"root": root, "cfg": cfg, "sim": sim, "manifest": manifest}


def _simulate_one(index: int) -> dict:
    """Simulate sequence ``index`` and write its shard atomically (runs in a worker or in-process)."""
    from ..io_utils import atomic_write

    w = _WORKER
    cfg: GeometryDatasetConfig = w["cfg"]
    sim = w["sim"]
    seed = sequence_seed(cfg.seed, index)
    kind, motion = sequence_motion(cfg, index, sim.pivot)
    res = sim.simulate(motion, progress=False)
    split = "test" if index in set(w["manifest"]["split"]["test"]) else "train"
    arrays = res.to_arrays()
    arrays.update(seq_id=np.int64(index), seed=np.int64(seed), split=np.asarray(split), motion_kind=np.asarray(kind))
    path = w["root"] / shard_name(index)
    with atomic_write(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    P = res.positions
    L = np.linalg.norm(np.diff(P, axis=2), axis=-1)
    rest = sim.rest_len[None].astype(np.float32)
    len_err = float(np.max(np.abs(L - rest) / np.maximum(rest, 1e-9))) if P.shape[2] > 1 else 0.0
    return {"id": index, "seconds": res.seconds, "max_length_error": len_err}


# ---------------------------------------------------------------------- writer
def write_geometry_dataset(out: str | os.PathLike, config: GeometryDatasetConfig | None = None,
                           groom: Groom | None = None, body=None, workers: int = 1, resume: bool = True,
                           progress: bool = True, on_settled=None) -> dict:
    """Simulate ``config.num_sequences`` sequences into ``out`` (see the module docstring).

    groom: a :class:`Groom` (default: ``config.groom_path`` or the toy ``config.style`` groom).
    body: a :class:`~dgh_avatar.body.BodyModel` (default: ``config.body_path`` or the toy body), or a
        voxelized avatar as a :class:`~dgh_avatar.sim.BodyCollider` (e.g. ``prepare_avatar(...).collider``:
        SDF grids, head part + pivot), used as the simulator's body as it is (no mesh is stored).
    resume: continue a dataset with the same settings (finished shards are kept); ``False`` starts
        over (removes the old shards). Returns a summary dict (also what ``--json`` reports).
    on_settled: called as ``on_settled(seconds_per_frame, canonical_arrays)`` after settling, before
        the first file is written (``dgh dataset geometry`` announces its size and time there).
    """
    from ..sim import BodyCollider, HairSimulator

    t_start = time.perf_counter()
    cfg = config or preset_config("toy")
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    (root / "sequences").mkdir(exist_ok=True)
    mpath, cpath = root / "manifest.json", root / "canonical.npz"
    for stale in list(root.glob(".*.tmp*")) + list((root / "sequences").glob(".*.tmp*")):
        stale.unlink()  # leftovers of a killed writer (atomic_write temporaries)

    groom = _load_groom(cfg, groom)
    body = _load_body(cfg, body)
    groom_hash = groom.content_hash()
    voxel_body = isinstance(body, BodyCollider)  # a voxelized avatar (no mesh): its SDF grids are the body
    body_hash = (_hash_arrays(*body.to_arrays().values()) if voxel_body else
                 _hash_arrays(np.asarray(body.vertices, np.float32), np.asarray(body.faces, np.int64),
                              np.asarray(body.head_weights, np.float32)))
    fingerprint = _hash_arrays(np.frombuffer(json.dumps(cfg.to_dict(), sort_keys=True).encode(), np.uint8),
                               np.frombuffer((groom_hash + body_hash).encode(), np.uint8))

    old = None
    if mpath.exists():
        try:
            old = json.loads(mpath.read_text())
        except json.JSONDecodeError as e:
            raise GeometryDatasetError(f"{mpath}: unreadable manifest ({e}); remove the folder or use another --out")
        if resume and old.get("fingerprint") != fingerprint:
            raise GeometryDatasetError(
                f"{mpath}: this folder holds a dataset with other settings (config, groom or body differ); "
                "use another --out, or --no-resume to overwrite it")
    if not resume:
        for f in (root / "sequences").glob("seq_*.npz"):
            f.unlink()
        for f in (mpath, cpath):
            if f.exists():
                f.unlink()
        old = None

    split = split_sequences(cfg.num_sequences, cfg.test_fraction, cfg.seed, cfg.first_sequence)
    seeds = {i: sequence_seed(cfg.seed, i) for i in cfg.sequence_ids}

    # canonical state: settle once (or reuse the settled groom of the run being resumed)
    t0 = time.perf_counter()
    settle_seconds = 0.0
    if cpath.exists() and old is not None:
        with np.load(cpath, allow_pickle=False) as z:
            settled = z["settled"]
        settle_info = old.get("settle", {})
    else:
        collider = body if voxel_body else BodyCollider.from_body(body, voxel_size=cfg.voxel_size)
        collider_seconds = time.perf_counter() - t0
        sim = HairSimulator(groom, collider, cfg.sim)
        t1 = time.perf_counter()
        settled = sim.settle(progress=progress)
        settle_seconds = time.perf_counter() - t1
        settle_info = {"frames": int(sim.settle_frames_used), "seconds": settle_seconds,
                       "collider_seconds": collider_seconds}
        from ..io_utils import atomic_write

        mesh = {} if voxel_body else dict(
            body_vertices=np.asarray(body.vertices, np.float32), body_faces=np.asarray(body.faces, np.int32),
            body_head_weights=np.asarray(body.head_weights, np.float32))
        arrays = dict(canonical=groom.points.astype(np.float32), settled=settled.astype(np.float32),
                      colors=groom.colors, thickness=groom.thickness, **mesh,
                      body_pivot=np.asarray(body.pivot, np.float64), **collider.to_arrays())
        if on_settled is not None:
            on_settled(settle_seconds / max(int(sim.settle_frames_used), 1), arrays)
        with atomic_write(cpath) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)

    manifest = {
        "format": FORMAT,
        "config": cfg.to_dict(),
        "fingerprint": fingerprint,
        "groom": {"hash": groom_hash, "name": groom.name, "num_strands": int(groom.num_strands),
                  "num_vertices": int(cfg.num_vertices), "bbox_diagonal": float(groom.bbox_diagonal())},
        "body": {"hash": body_hash, "name": getattr(body, "name", "body"), "pivot": np.asarray(body.pivot).tolist()},
        "split": split,
        "sequences": [{"id": i, "file": shard_name(i), "seed": seeds[i],
                       "split": "test" if i in set(split["test"]) else "train"} for i in cfg.sequence_ids],
        "shapes": {"positions": [cfg.frames, int(groom.num_strands), int(cfg.num_vertices), 3]},
        "settle": settle_info,
        "versions": _versions(),
        "created": (old or {}).get("created", time.strftime("%Y-%m-%dT%H:%M:%S")),
        "complete": False,
    }
    _write_json_atomic(mpath, manifest)

    expect = tuple(manifest["shapes"]["positions"])
    done, todo = [], []
    for i in cfg.sequence_ids:
        p = root / shard_name(i)
        ok = False
        if p.exists():
            try:
                shape, dtype = npz_array_header(p, "positions")
                ok = shape == expect and dtype == np.float32
            except (OSError, KeyError, ValueError, zipfile.BadZipFile):
                ok = False
            if not ok:
                p.unlink()  # damaged or foreign: redo it
        (done if ok else todo).append(i)

    stats: list[dict] = []
    t_sim = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.num_sequences, initial=len(done), desc="geometry dataset", unit="seq")
    try:
        if todo and workers <= 1:
            _WORKER.clear()
            _WORKER.update(_build_simulator(root))
            for i in todo:
                stats.append(_simulate_one(i))
                if bar is not None:
                    bar.update(1)
        elif todo:
            import multiprocessing as mp

            threads = max(1, (os.cpu_count() or 1) // workers)
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_worker_init, initargs=(str(root), threads)) as pool:
                for st in pool.imap_unordered(_simulate_one, todo):
                    stats.append(st)
                    if bar is not None:
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    sim_seconds = time.perf_counter() - t_sim

    by_id = {st["id"]: st for st in stats}
    for entry in manifest["sequences"]:
        st = by_id.get(entry["id"])
        if st is not None:
            entry["seconds"] = st["seconds"]
    manifest["complete"] = True
    _write_json_atomic(mpath, manifest)
    frames_done = len(todo) * max(cfg.frames - 1, 0)
    return {
        "root": str(root),
        "preset": cfg.preset,
        "sequences": cfg.num_sequences,
        "written": len(todo),
        "skipped": len(done),
        "frames": cfg.frames,
        "strands": int(groom.num_strands),
        "vertices": int(cfg.num_vertices),
        "workers": int(workers),
        "settle_seconds": settle_seconds,
        "simulate_seconds": sim_seconds,
        "simulated_frames_per_second": (frames_done / sim_seconds) if frames_done and sim_seconds > 0 else None,
        "max_length_error": max((st["max_length_error"] for st in stats), default=None),
        "seconds": time.perf_counter() - t_start,
    }


# ---------------------------------------------------------------------- reader


# the reader lives in geometry_read; its names stay importable from here
from .geometry_read import GeometryDataset, GeometrySequence, _reading  # noqa: E402

__all__ = [
    "FORMAT",
    "GeometryDataset",
    "GeometryDatasetConfig",
    "GeometryDatasetError",
    "GeometrySequence",
    "PRESETS",
    "npz_array_header",
    "preset_config",
    "sequence_seed",
    "shard_name",
    "split_sequences",
    "write_geometry_dataset",
]
