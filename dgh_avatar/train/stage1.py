"""Stage I training loops: the coarse model (pose -> displacement) and the fine model (flow).

Convention:
    Training data (:class:`Stage1Data`) is a canonical groom in the head frame (the settled groom
    the sequences start from, ``[S, V, 3]``), the body (anything with ``sdf(points, pose)``) and
    sequences of simulated world positions ``[T, S, V, 3]`` with their head poses. Each step draws
    ``frames_per_step`` random frames and ``points_per_step`` random hair points spread over them
    (the paper: one frame, 200k points), builds the head-centric volumes on the fly, and takes one
    Adam step at the config's learning rate (paper: 1e-4).

    Coarse loss (paper eq. 2 and section 3.3): ``lambda_p * mean ||p_hat - p_gt||^2 + lambda_SDF *
    mean relu(-SDF_body(p_hat))`` with ``p_hat = rigid + M(...)``, lambda_p = 1, lambda_SDF = 0.01,
    metres; the body SDF at ``p_hat`` is the trilinear sample of the posed body volume
    (differentiable). Fine loss: ``mean ||flow_hat - (P^t - P^{t-1})||^2``.

    Decoder stage of the coarse model (``CoarseConfig.feature_pool > 0``, a training schedule that
    is not in the paper; the model is unchanged): the U-Nets are frozen and their feature grids
    for a fixed pool of training frames are computed once (:class:`FeaturePool`), so a step can
    spread its points over many frames (:func:`decoder_batch`) at the cost of the MLP alone. Joint
    training pays two U-Net passes per frame and so sees only a few poses per step, which limits
    how well M fits the pose dependence.

    Fine-stage training samples (t-2, t-1, t) triples of ground-truth frames (teacher forcing, as
    the paper), plus a share ``t1_probability`` of the t = 1 case that inference starts with
    (t-2 := t-1, previous flow 0). Noise of RMS length ``input_noise`` times the data's RMS change
    of flow per frame is added to the t-1 state, and the target flow is taken from the noisy state, so that the recurrent
    inference learns to correct its own drift (the "training noise" of learned simulators,
    Sanchez-Gonzalez et al. 2020; a deviation from the paper, which does not say how it keeps the
    recurrence stable). Against the exposure bias that noise alone does not remove (teacher-forced,
    the fine model beats the coarse one; fed its own outputs it drifts), a share
    ``rollout_probability`` of the samples takes its previous states from the model's own recurrence:
    one step from ground truth (``rollout_length = 1``) or persistent chains (:class:`RolloutChains`,
    ``rollout_length > 1``) that run the model recurrently as inference does, advanced one frame per
    use (the "pushforward" idea of Brandstetter et al. 2022, with the chains' states a few optimiser
    steps old). With ``history="coarse"`` the previous states are the coarse model's outputs at the
    previous poses, exactly what inference feeds (no noise is added: nothing drifts).

    Runs are resumable: a checkpoint (see :mod:`dgh_avatar.train.checkpoint`) is written every
    ``save_every`` steps, at the end and on Ctrl-C or SIGTERM, with the optimiser and the per-rank RNG state,
    so that a resumed run draws the same batches as an uninterrupted one. The metrics log (JSONL,
    one line per ``log_every`` steps) is cut back to the checkpoint's step on resume, and a loss
    curve PNG is drawn from it. Under ``torchrun`` (``WORLD_SIZE`` > 1) the model is wrapped in
    DistributedDataParallel over gloo; each rank draws its own batches, rank 0 writes the files,
    and the run ends by checking that all replicas hold the same parameters.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from ..host import record_host
from ..motion import HeadMotion, HeadPose
from ..models.config import CoarseConfig, FineConfig, preset
from ..models.fine import frame_rotations, head_motion
from ..models.encodings import positional_encoding_dim
from ..models.mlp import count_parameters, pose_vector
from ..models.volumes import BodyLike, body_sdf_volume, describe_body, hair_distance_volume, head_grid
from ..volume import Grid, gather_features, sample_features
from .checkpoint import (CheckpointError, build_model, check_compatible, load_checkpoint, restore_rng, rng_state,
                         save_checkpoint)
from .loop import exponential_lr, optimizer_step, stop_between_steps

Kind = Literal["coarse", "fine"]


class DataError(ValueError):
    """Empty, inconsistent or mismatched training data."""


# ---------------------------------------------------------------------- data
@dataclass
class Sequence:
    positions: np.ndarray  # [T, S, V, 3] world hair positions (frame 0 = the settled start state)
    rotvecs: np.ndarray  # [T, 3] head rotation (axis-angle, radians)
    translations: np.ndarray  # [T, 3]
    pivot: np.ndarray  # [3]
    fps: float = 30.0
    name: str = ""

    def __post_init__(self) -> None:
        self.positions = np.asarray(self.positions, np.float32)
        self.rotvecs = np.asarray(self.rotvecs, np.float64).reshape(-1, 3)
        self.translations = np.asarray(self.translations, np.float64).reshape(-1, 3)
        self.pivot = np.asarray(self.pivot, np.float64).reshape(3)
        p = self.positions
        if p.ndim != 4 or p.shape[-1] != 3:
            raise DataError(f"sequence {self.name!r}: positions must be [T, S, V, 3], got {list(p.shape)}")
        if self.rotvecs.shape[0] != p.shape[0] or self.translations.shape[0] != p.shape[0]:
            raise DataError(f"sequence {self.name!r}: {p.shape[0]} frames but {self.rotvecs.shape[0]} poses")
        if not (np.isfinite(self.rotvecs).all() and np.isfinite(self.translations).all()):
            raise DataError(f"sequence {self.name!r}: head poses contain NaN or inf")
        if not np.isfinite(p).all():
            raise DataError(f"sequence {self.name!r}: hair positions contain NaN or inf")

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    def pose(self, t: int) -> HeadPose:
        return HeadPose(Rotation.from_rotvec(self.rotvecs[t]).as_matrix(), self.translations[t], self.pivot)

    def motion(self) -> HeadMotion:
        return HeadMotion(self.rotvecs, self.translations, self.pivot, self.fps)


def groom_hash(canonical: np.ndarray) -> str:
    c = np.ascontiguousarray(np.asarray(canonical, np.float32))
    h = hashlib.sha256(np.asarray(c.shape, np.int64).tobytes() + c.tobytes())
    return h.hexdigest()[:16]


@dataclass
class Stage1Data:
    canonical: np.ndarray  # [S, V, 3] settled groom in the head frame
    sequences: list[Sequence]
    body: BodyLike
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
                "vertices": V, "groom_hash": self.groom_hash, "body": describe_body(self.body), **self.extra}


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
    return Stage1Data(first.canonical, [s for d in parts for s in d.sequences], first.body,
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
    body = analytic_collider(voxel_size=0.006)
    motions = [random_motion(frames, fps=fps, seed=seed * 1000 + i + 1, amplitude=amplitude) for i in range(num_sequences)]
    seqs = []
    if dynamics == "xpbd":
        from ..sim import HairSimulator, SimConfig

        sim = HairSimulator(strands, body, SimConfig(settle_frames=80))
        canonical = sim.settle()
        for i, m in enumerate(motions):
            r = sim.simulate(m, progress=False)
            seqs.append(Sequence(r.positions, m.rotvecs, m.translations, m.pivot, fps, f"synthetic_{i:03d}"))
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
            seqs.append(Sequence(out, m.rotvecs, m.translations, m.pivot, fps, f"synthetic_{i:03d}"))
    else:
        raise ValueError(f"unknown synthetic dynamics {dynamics!r}")
    return Stage1Data(canonical, seqs, body, name=f"synthetic-{dynamics}-{style}",
                      extra={"synthetic": dynamics, "seed": seed})


def split_data(data: Stage1Data, test_sequences: int) -> tuple[Stage1Data, Stage1Data]:
    """First sequences for training, the last ``test_sequences`` held out (the paper: 90 / 10)."""
    if not 0 < test_sequences < len(data.sequences):
        raise DataError(f"cannot hold out {test_sequences} of {len(data.sequences)} sequences")
    a = dataclasses.replace(data, sequences=data.sequences[:-test_sequences], extra={**data.extra, "split": "train"})
    b = dataclasses.replace(data, sequences=data.sequences[-test_sequences:], extra={**data.extra, "split": "test"})
    return a, b


# ---------------------------------------------------------------------- volumes and scales
class VolumeMaker:
    """Hair distance and posed-body SDF volumes on one grid (numpy, metres)."""

    def __init__(self, grid: Grid, body: BodyLike, truncation_voxels: float):
        self.grid, self.body = grid, body
        self.truncation = float(truncation_voxels * np.max(grid.size))

    def hair(self, points: np.ndarray) -> np.ndarray:  # [..., 3] -> [R, R, R]
        return hair_distance_volume(points, self.grid, self.truncation)

    def body_sdf(self, pose: HeadPose) -> np.ndarray:  # -> [R, R, R]
        return body_sdf_volume(self.body, self.grid, pose)


def data_grid(data: Stage1Data, resolution: int, padding: float, max_points: int = 400_000, seed: int = 0) -> Grid:
    """The head-centric cube around every hair position of the data (ground truth and rigid)."""
    rng = np.random.default_rng(seed)
    frames = [(i, t) for i, s in enumerate(data.sequences) for t in range(len(s))]
    take = frames if len(frames) <= 64 else [frames[j] for j in rng.choice(len(frames), 64, replace=False)]
    pts = [data.sequences[i].positions[t].reshape(-1, 3) for i, t in take] + [data.rigid(i, t).reshape(-1, 3) for i, t in take]
    # hull of all frames too, so that no frame's extreme strand is left out of the box
    lo = np.min([s.positions.reshape(-1, 3).min(0) for s in data.sequences], 0)
    hi = np.max([s.positions.reshape(-1, 3).max(0) for s in data.sequences], 0)
    p = np.concatenate(pts + [lo[None], hi[None]])
    if p.shape[0] > max_points:
        p = np.concatenate([p[rng.choice(p.shape[0], max_points, replace=False)], lo[None], hi[None]])
    return head_grid(p, data.sequences[0].pivot, resolution, padding)


def data_scales(data: Stage1Data, seed: int = 0, max_frames: int = 64) -> dict[str, float]:
    """RMS displacement from the rigid groom, RMS per-frame flow and RMS change of flow between
    frames (metres): the input and output scales of the networks (so that their raw values are of
    order one)."""
    rng = np.random.default_rng(seed)
    frames = [(i, t) for i, s in enumerate(data.sequences) for t in range(1, len(s))]
    if not frames:
        raise DataError("sequences need at least 2 frames")
    pick = [frames[j] for j in rng.choice(len(frames), min(max_frames, len(frames)), replace=False)]
    disp, flow, acc = [], [], []
    for i, t in pick:
        s = data.sequences[i]
        disp.append(np.mean(np.sum((s.positions[t] - data.rigid(i, t)) ** 2, -1)))
        flow.append(np.mean(np.sum((s.positions[t] - s.positions[t - 1]) ** 2, -1)))
        prev = s.positions[t - 1] - s.positions[t - 2] if t >= 2 else 0.0
        acc.append(np.mean(np.sum((s.positions[t] - s.positions[t - 1] - prev) ** 2, -1)))
    d, f, a = (math.sqrt(float(np.mean(x))) for x in (disp, flow, acc))
    return {"displacement_scale": max(d, 1e-4), "flow_scale": max(f, 1e-5), "acceleration_scale": max(a, 1e-6)}


def residual_scales(data: Stage1Data, coarse, vm: "VolumeMaker", seed: int = 0, max_frames: int = 16) -> dict[str, float]:
    """RMS of ``C^t - P^{t-1}`` (anchor offsets) and ``P^t - C^t`` (what the fine stage corrects), with C the coarse model."""
    rng = np.random.default_rng(seed + 7)
    frames = [(i, t) for i, s in enumerate(data.sequences) for t in range(1, len(s))]
    pick = [frames[j] for j in rng.choice(len(frames), min(max_frames, len(frames)), replace=False)]
    a, r = [], []
    for i, t in pick:
        s = data.sequences[i]
        c = coarse_predict(coarse, vm, data.rigid(i, t).reshape(-1, 3), vm.body_sdf(s.pose(t)), s.pose(t),
                           motion=motion_input(coarse.cfg, s, t))
        a.append(np.mean(np.sum((c - s.positions[t - 1].reshape(-1, 3)) ** 2, -1)))
        r.append(np.mean(np.sum((s.positions[t].reshape(-1, 3) - c) ** 2, -1)))
    return {"anchor_scale": max(math.sqrt(float(np.mean(a))), 1e-5), "residual_scale": max(math.sqrt(float(np.mean(r))), 1e-5)}


# ---------------------------------------------------------------------- batches
def _pick_frames(data: Stage1Data, rng: np.random.Generator, n: int, min_t: int) -> list[tuple[int, int]]:
    lens = np.array([max(len(s) - min_t, 0) for s in data.sequences])
    if lens.sum() == 0:
        raise DataError(f"no frames with t >= {min_t} in the data")
    flat = rng.integers(0, int(lens.sum()), size=n)
    cum = np.cumsum(lens)
    seq = np.searchsorted(cum, flat, side="right")
    t = flat - np.concatenate([[0], cum[:-1]])[seq] + min_t
    return [(int(a), int(b)) for a, b in zip(seq, t)]


def _subset(rng: np.random.Generator, total: int, n: int) -> np.ndarray:
    return rng.choice(total, n, replace=total < n)


def coarse_batch(data: Stage1Data, vm: VolumeMaker, cfg: CoarseConfig, rng: np.random.Generator) -> dict[str, torch.Tensor]:
    B = cfg.frames_per_step
    n = max(cfg.points_per_step // B, 1)
    hair, body, pts, gt, pose, motion = [], [], [], [], [], []
    for i, t in _pick_frames(data, rng, B, 0):
        s = data.sequences[i]
        p = s.pose(t)
        rigid = data.rigid(i, t).reshape(-1, 3)
        idx = _subset(rng, rigid.shape[0], n)
        hair.append(vm.hair(rigid))
        body.append(vm.body_sdf(p))
        pts.append(rigid[idx])
        gt.append(s.positions[t].reshape(-1, 3)[idx])
        pose.append(pose_vector(s.rotvecs[t], s.translations[t]))
        if cfg.motion_history:
            motion.append(motion_input(cfg, s, t))
    f = lambda xs: torch.from_numpy(np.stack(xs)).float()  # noqa: E731
    out = {"hair": f(hair), "body": f(body), "points": f(pts), "gt": f(gt), "pose": torch.stack(pose)}
    if cfg.motion_history:
        out["motion"] = f(motion)
    return out


@torch.no_grad()
def fine_step_all(model, coarse, vm: VolumeMaker, data: Stage1Data, i: int, t: int, p2: np.ndarray, p1: np.ndarray,
                  prev: np.ndarray) -> np.ndarray:
    """One fine-model step for every hair point (as at inference): states ``p2, p1 [N, 3]`` at t-2, t-1
    and the flow ``prev [N, 3]`` between them -> positions at t [N, 3]."""
    s = data.sequences[i]
    pose = s.pose(t)
    body = vm.body_sdf(pose)
    anchor = None
    if model.cfg.anchor == "rigid":
        anchor = data.rigid(i, t).reshape(-1, 3) - p1
    elif model.cfg.anchor == "coarse":
        anchor = coarse_predict(coarse, vm, data.rigid(i, t).reshape(-1, 3), body, pose, motion=motion_input(coarse.cfg, s, t)) - p1
    f = lambda a: torch.from_numpy(np.ascontiguousarray(a, np.float32))[None]  # noqa: E731
    vflow, vpose = model.encode(f(vm.hair(p2)), f(vm.hair(p1)), f(body) if model.e_pose is not None else None)
    pv = pose_vector(s.rotvecs[t], s.translations[t])[None]
    motion = motion_input(model.cfg, s, t)
    flow = model.decode_points(vflow, vpose, f(p1), pv, f(prev), None if anchor is None else f(anchor),
                               None if motion is None else f(motion))
    return (p1 + flow[0].numpy()).astype(np.float32)


def motion_input(cfg: CoarseConfig | FineConfig, s: Sequence, t: int) -> np.ndarray | None:
    """The head motion a model with ``cfg.motion_history = K`` sees at frame ``t`` of ``s``
    (:func:`~dgh_avatar.models.fine.head_motion`, ``[6K]``), or None for K = 0."""
    K = cfg.motion_history
    return head_motion(s.rotvecs, s.translations, t, K) if K else None


def motion_scale(data: Stage1Data) -> float:
    """RMS head rotation per frame (radians) of the training data: the unit of the motion inputs
    (the fine model's and the coarse model's ``motion_history``)."""
    w = [np.linalg.norm(frame_rotations(s.rotvecs), axis=-1) for s in data.sequences if len(s) > 1]
    return max(float(np.sqrt(np.mean(np.concatenate(w) ** 2))) if w else 0.0, 1e-4)


class RolloutChains:
    """Persistent self-rollout chains for fine-stage training, one per batch slot.

    A chain holds the model's own recurrent states ``p2, p1 [N, 3]`` (frames t-2, t-1 of sequence
    ``seq``) and the flow ``prev`` between them, and the frame ``t`` its next sample predicts. It
    starts either as inference does (frame 0 = the coarse model's output, then the t = 1 case with
    V^{t-2} = V^{t-1} and zero flow) or, with probability ``gt_start``, from ground truth at a random
    frame; it advances by one model step each time it is used and restarts after ``length`` frames
    or at the end of its sequence. The states (torch tensors) go into the training checkpoint, so
    that a resumed run continues the same chains."""

    def __init__(self, slots: int, length: int, gt_start: float = 0.5):
        self.length, self.gt_start = int(length), float(gt_start)
        self.chains: list[dict | None] = [None] * int(slots)

    def state(self) -> list[dict | None]:
        return [None if c is None else {k: (torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v)
                                        for k, v in c.items()} for c in self.chains]

    def load(self, states: list) -> None:
        if len(states) != len(self.chains):
            return  # another batch size: start fresh chains
        self.chains = [None if c is None else {k: (v.numpy() if isinstance(v, torch.Tensor) else v) for k, v in c.items()}
                       for c in states]

    def _restart(self, data: Stage1Data, vm: VolumeMaker, coarse, rng: np.random.Generator) -> dict:
        lens = np.array([len(s) for s in data.sequences])
        i = int(rng.choice(len(lens), p=lens / lens.sum()))
        s = data.sequences[i]
        if len(s) >= 3 and (coarse is None or rng.random() < self.gt_start):
            t0 = int(rng.integers(1, len(s) - 1))
            p2 = s.positions[t0 - 1].reshape(-1, 3).astype(np.float32)
            p1 = s.positions[t0].reshape(-1, 3).astype(np.float32)
            return {"seq": i, "t": t0 + 1, "p2": p2, "p1": p1, "prev": p1 - p2, "age": 0, "t1": False}
        pose = s.pose(0)
        p1 = (coarse_predict(coarse, vm, data.rigid(i, 0).reshape(-1, 3), vm.body_sdf(pose), pose,
                             motion=motion_input(coarse.cfg, s, 0)) if coarse is not None
              else s.positions[0].reshape(-1, 3)).astype(np.float32)
        return {"seq": i, "t": 1, "p2": p1, "p1": p1, "prev": np.zeros_like(p1), "age": 0, "t1": True}

    def take(self, slot: int, data: Stage1Data, vm: VolumeMaker, coarse, rng: np.random.Generator) -> dict:
        c = self.chains[slot]
        if (c is None or c["seq"] >= len(data.sequences) or c["age"] >= self.length
                or c["t"] >= len(data.sequences[c["seq"]])):
            c = self.chains[slot] = self._restart(data, vm, coarse, rng)
        return c

    def advance(self, slot: int, model, coarse, vm: VolumeMaker, data: Stage1Data) -> None:
        """One recurrent model step of the chain in ``slot`` (no gradients, all points)."""
        c = self.chains[slot]
        p = fine_step_all(model, coarse, vm, data, c["seq"], c["t"], c["p2"], c["p1"], c["prev"])
        self.chains[slot] = {"seq": c["seq"], "t": c["t"] + 1, "p2": c["p1"], "p1": p, "prev": p - c["p1"],
                             "age": c["age"] + 1, "t1": False}


def fine_batch(data: Stage1Data, vm: VolumeMaker, cfg: FineConfig, rng: np.random.Generator,
               noise_scale: float, coarse=None, model=None, chains: RolloutChains | None = None) -> dict[str, torch.Tensor]:
    """One fine-stage batch; ``noise_scale`` (metres) is the data's RMS change of flow per frame.
    ``model``: the model being trained, for the self-rollout samples (``cfg.rollout_probability``);
    ``chains``: the persistent rollout chains (``cfg.rollout_length > 1``)."""
    B = cfg.frames_per_step
    n = max(cfg.points_per_step // B, 1)
    keys = (("hair2", "hair1", "body", "points", "prev_flow", "target", "pose") + (("anchor",) if cfg.anchor != "none" else ())
            + (("motion",) if cfg.motion_history else ()))
    out: dict[str, list] = {k: [] for k in keys}
    min_t = 1 if any(len(s) == 2 for s in data.sequences) else 2
    rolled = 0
    for slot, (i, t) in enumerate(_pick_frames(data, rng, B, min_t)):
        if chains is not None and model is not None and rng.random() < cfg.rollout_probability:
            c = chains.take(slot, data, vm, coarse, rng)
            i, t, t1_case = c["seq"], c["t"], c["t1"]
            sigma = cfg.input_noise * noise_scale / math.sqrt(3.0)
            noise = rng.normal(0.0, sigma, c["p1"].shape) if cfg.input_noise > 0 else 0.0
            p1n = (c["p1"] + noise).astype(np.float32)
            p2 = p1n if t1_case else c["p2"]
            prev = np.zeros_like(p1n) if t1_case else p1n - p2
            chains.advance(slot, model, coarse, vm, data)  # from the clean state, as inference runs
            rolled += 1
            _append_fine_sample(out, data, vm, cfg, rng, coarse, i, t, p1n, p2, prev, t1_case, n)
            continue
        s = data.sequences[i]
        t1_case = t == 1 or rng.random() < cfg.t1_probability
        if t1_case:
            t = 1 if len(s) > 1 else t
        if cfg.history == "coarse":  # the states inference will see: the coarse model at the previous poses
            p1n = _coarse_all(coarse, vm, data, i, t - 1)
            p2 = p1n if t1_case else _coarse_all(coarse, vm, data, i, t - 2)
            _append_fine_sample(out, data, vm, cfg, rng, coarse, i, t, p1n, p2, p1n - p2, t1_case, n)
            continue
        p1 = s.positions[t - 1].reshape(-1, 3).astype(np.float64)
        if (not t1_case and t >= 3 and model is not None and chains is None and cfg.rollout_probability > 0
                and rng.random() < cfg.rollout_probability):
            # pushforward: the t-1 state is the model's own prediction from ground-truth t-3, t-2, so
            # that training sees (and learns to correct) the errors the recurrence feeds back
            g3, g2 = s.positions[t - 3].reshape(-1, 3), s.positions[t - 2].reshape(-1, 3)
            p1 = fine_step_all(model, coarse, vm, data, i, t - 1, g3, g2, g2 - g3).astype(np.float64)
        sigma = cfg.input_noise * noise_scale / math.sqrt(3.0)  # per coordinate: RMS length input_noise * scale
        noise = rng.normal(0.0, sigma, p1.shape) if cfg.input_noise > 0 else 0.0
        p1n = (p1 + noise).astype(np.float32)
        if t1_case:  # inference at t = 1: V^{t-2} = V^{t-1}, previous flow 0
            p2 = p1n
            prev = np.zeros_like(p1n)
        else:
            p2 = s.positions[t - 2].reshape(-1, 3)
            prev = p1n - p2
        _append_fine_sample(out, data, vm, cfg, rng, coarse, i, t, p1n, p2, prev, t1_case, n)
    batch = {k: torch.from_numpy(np.stack(v)).float() for k, v in out.items()}
    batch["rollout_share"] = torch.tensor(rolled / B)
    return batch


def _coarse_all(coarse, vm: VolumeMaker, data: Stage1Data, i: int, t: int) -> np.ndarray:
    """The coarse model's positions of all points of sequence ``i`` at frame ``t`` -> [N, 3] float32."""
    if coarse is None:
        raise ValueError("a fine model with history='coarse' is trained with a coarse model (coarse_checkpoint)")
    pose = data.sequences[i].pose(t)
    return coarse_predict(coarse, vm, data.rigid(i, t).reshape(-1, 3), vm.body_sdf(pose), pose,
                          motion=motion_input(coarse.cfg, data.sequences[i], t)).astype(np.float32)


def _append_fine_sample(out: dict, data: Stage1Data, vm: VolumeMaker, cfg: FineConfig, rng: np.random.Generator, coarse,
                        i: int, t: int, p1n: np.ndarray, p2: np.ndarray, prev: np.ndarray, t1_case: bool, n: int) -> None:
    """Add one (t-2, t-1 -> t) sample of sequence ``i`` with the given t-1 / t-2 states to ``out``."""
    s = data.sequences[i]
    idx = _subset(rng, p1n.shape[0], n)
    hv1 = vm.hair(p1n)
    out["hair1"].append(hv1)
    out["hair2"].append(hv1 if t1_case else vm.hair(p2))
    out["body"].append(vm.body_sdf(s.pose(t)))
    out["points"].append(p1n[idx])
    out["prev_flow"].append(prev[idx])
    out["target"].append(s.positions[t].reshape(-1, 3)[idx] - p1n[idx])
    out["pose"].append(pose_vector(s.rotvecs[t], s.translations[t]).numpy())
    if cfg.motion_history:
        out["motion"].append(motion_input(cfg, s, t))
    if cfg.anchor == "rigid":
        out["anchor"].append(data.rigid(i, t).reshape(-1, 3)[idx] - p1n[idx])
    elif cfg.anchor == "coarse":
        if coarse is None:
            raise ValueError("a fine model with the 'coarse' anchor is trained with a coarse model (coarse_checkpoint)")
        rigid = data.rigid(i, t).reshape(-1, 3)
        c = coarse_predict(coarse, vm, rigid, out["body"][-1], s.pose(t), idx, motion=motion_input(coarse.cfg, s, t))
        out["anchor"].append(c - p1n[idx])


class FeaturePool:
    """The decoder stage's cache (``CoarseConfig.feature_pool``): the frozen encoders' feature grids
    V ``[N, 2C, r, r, r]`` and the body SDF volumes ``[N, R, R, R]`` (both float16; metres for the
    SDF) of N training frames, with their ``frames [(sequence, t)]``.

    The frames are drawn from their own random stream (``seed``), not the training one, so a resumed
    run rebuilds the same pool and continues exactly. Features are computed with the model in its
    current mode; the U-Nets have no state that depends on it (instance norm without running
    statistics), so they equal what inference computes."""

    def __init__(self, model, data: Stage1Data, vm: VolumeMaker, size: int, seed: int = 0, progress: bool = False):
        frames = [(i, t) for i, s in enumerate(data.sequences) for t in range(len(s))]
        rng = np.random.default_rng([seed, 0xFEA7])
        pick = np.sort(rng.choice(len(frames), min(int(size), len(frames)), replace=False))
        self.frames = [frames[j] for j in pick]
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(self.frames), desc="decoder stage: encoding the feature pool", unit="frame", dynamic_ncols=True)
        # filled in place: a list of per-frame tensors and a stack would need twice the memory, and
        # the freed 2 MB blocks stay in the process's heap
        self.features: torch.Tensor | None = None
        self.body: torch.Tensor | None = None
        with torch.no_grad():
            for k, (i, t) in enumerate(self.frames):
                body = vm.body_sdf(data.sequences[i].pose(t))
                hair = vm.hair(data.rigid(i, t).reshape(-1, 3))
                v = model.encode(torch.from_numpy(hair)[None], torch.from_numpy(body)[None])[0]
                if self.features is None:
                    self.feature_grid = model.feature_grid(v.shape[1:])
                    self.features = torch.empty((len(self.frames),) + tuple(v.shape), dtype=torch.float16)
                    self.body = torch.empty((len(self.frames),) + body.shape, dtype=torch.float16)
                self.features[k] = v
                self.body[k] = torch.from_numpy(body)
                if bar is not None:
                    bar.update(1)
        if bar is not None:
            bar.close()

    def __len__(self) -> int:
        return len(self.frames)


def decoder_batch(data: Stage1Data, pool: FeaturePool, cfg: CoarseConfig, rng: np.random.Generator) -> dict[str, torch.Tensor]:
    """A decoder-stage batch: ``frames_per_step`` pooled frames (with replacement), ``points_per_step
    / frames_per_step`` random hair points of each. Many frames per step is the point: the diagnostic
    behind it (M alone on the straight groom, 3000 steps of 8192 points) reached a held-out L2 of
    0.0235 with every point from its own frame and 0.0289 with 2 frames per step."""
    B = cfg.frames_per_step
    n = max(cfg.points_per_step // B, 1)
    take = rng.integers(0, len(pool), size=B)
    total = data.canonical.shape[0] * data.canonical.shape[1]
    pts, gt, pose, motion = [], [], [], []
    for j in take:
        i, t = pool.frames[int(j)]
        s = data.sequences[i]
        idx = _subset(rng, total, n)
        pts.append(data.rigid(i, t, idx))
        gt.append(s.positions[t].reshape(-1, 3)[idx])
        pose.append(pose_vector(s.rotvecs[t], s.translations[t]))
        if cfg.motion_history:
            motion.append(motion_input(cfg, s, t))
    idx = torch.from_numpy(take)
    f = lambda xs: torch.from_numpy(np.stack(xs)).float()  # noqa: E731
    points = f(pts)
    # only the corners the points need are read from the float16 cache (gather_features' docstring)
    out = {"sampled": gather_features(pool.features, idx, pool.feature_grid, points), "body_pool": pool.body,
           "frames": idx, "points": points, "gt": f(gt), "pose": torch.stack(pose)}
    if cfg.motion_history:
        out["motion"] = f(motion)
    return out


@torch.no_grad()
def coarse_predict(coarse, vm: VolumeMaker, rigid: np.ndarray, body_volume: np.ndarray, pose: HeadPose,
                   idx: np.ndarray | None = None, motion: np.ndarray | None = None) -> np.ndarray:
    """Coarse-model positions of the rigid points ``rigid [N, 3]`` (or of ``rigid[idx]``) -> [n, 3].
    ``motion [6K]``: the head motion at this frame, for a model with ``motion_history``
    (:func:`motion_input`)."""
    hv = torch.from_numpy(vm.hair(rigid))[None]
    feats = coarse.encode(hv, torch.from_numpy(np.asarray(body_volume, np.float32))[None])
    p = torch.from_numpy(np.ascontiguousarray(rigid if idx is None else rigid[idx], np.float32))[None]
    pv = pose_vector(pose.rotvec, pose.translation)[None]
    m = None if motion is None else torch.from_numpy(np.asarray(motion, np.float32))[None]
    return (p + coarse.decode_points(feats, p, pv, motion=m))[0].numpy()


def sdf_at(body_volume: torch.Tensor, grid: Grid, points: torch.Tensor) -> torch.Tensor:
    """Trilinear body SDF of ``body_volume [B, R, R, R]`` at ``points [B, N, 3]`` -> [B, N] (differentiable)."""
    return sample_features(body_volume[:, None], grid, points, padding_mode="border")[..., 0]


def coarse_loss(model, batch: dict, cfg: CoarseConfig, grid: Grid) -> tuple[torch.Tensor, dict[str, float]]:
    disp = model(batch.get("hair"), batch.get("body"), batch["points"], batch["pose"], sampled=batch.get("sampled"),
                 motion=batch.get("motion"))
    p_hat = batch["points"] + disp
    point = (p_hat - batch["gt"]).square().sum(-1).mean()
    if "body_pool" in batch:  # decoder stage: the cached body volumes [N, R, R, R] of the batch's frames
        sdf = gather_features(batch["body_pool"][:, None], batch["frames"], grid, p_hat)[..., 0]
    else:
        sdf = sdf_at(batch["body"], grid, p_hat)
    sdf_pen = torch.relu(-sdf).mean()
    loss = cfg.lambda_point * point + (cfg.lambda_sdf * sdf_pen if cfg.lambda_sdf > 0 else 0.0)
    with torch.no_grad():
        rigid = (batch["points"] - batch["gt"]).square().sum(-1).mean()
        stats = {"loss": loss.item(), "point": point.item(), "sdf": sdf_pen.item(),
                 "penetration": (sdf < 0).float().mean().item(), "rigid_point": rigid.item()}
    return loss, stats


def fine_loss(model, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
    flow = model(batch["hair2"], batch["hair1"], batch["body"], batch["points"], batch["pose"], batch["prev_flow"],
                 batch.get("anchor"), batch.get("motion"))
    loss = (flow - batch["target"]).square().sum(-1).mean()
    with torch.no_grad():
        zero = batch["target"].square().sum(-1).mean()
        const = (batch["prev_flow"] - batch["target"]).square().sum(-1).mean()
        stats = {"loss": loss.item(), "flow": loss.item(), "zero_flow": zero.item(), "constant_velocity": const.item()}
        if batch.get("anchor") is not None:  # "jump to the anchor" (for the coarse anchor: the coarse model alone)
            stats["anchor_only"] = (batch["anchor"] - batch["target"]).square().sum(-1).mean().item()
    return loss, stats


# ---------------------------------------------------------------------- distributed helpers
def _dist_env() -> tuple[int, int]:
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


def _init_dist(world: int) -> bool:
    if world <= 1:
        return False
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("gloo")
    return True


def _tears_down_its_process_group(fn):
    """Destroy the gloo process group that ``fn`` created (under torchrun) when it returns or raises.
    Left alive, its background threads can abort the process at interpreter exit ("terminate called
    without an active exception", exit -6) after the run has finished. A group the caller created
    before is left to the caller."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        import torch.distributed as dist

        owned = _dist_env()[1] > 1 and not (dist.is_available() and dist.is_initialized())
        try:
            return fn(*args, **kwargs)
        finally:
            if owned and dist.is_initialized():
                dist.destroy_process_group()

    return wrapper


def _gather(obj, world: int) -> list:
    if world <= 1:
        return [obj]
    import torch.distributed as dist

    out = [None] * world
    dist.all_gather_object(out, obj)
    return out


def _replica_difference(model: torch.nn.Module, world: int) -> float:
    """Largest absolute difference of any parameter between rank 0 and the other ranks."""
    if world <= 1:
        return 0.0
    import torch.distributed as dist

    flat = torch.cat([p.detach().reshape(-1) for p in model.parameters()]).double()
    ref = flat.clone()
    dist.broadcast(ref, 0)
    diff = (flat - ref).abs().max()
    dist.all_reduce(diff, op=dist.ReduceOp.MAX)
    return float(diff)


# ---------------------------------------------------------------------- the loop
@dataclass
class TrainResult:
    kind: str
    checkpoint: str
    steps: int
    start_step: int
    seconds: float
    seconds_per_step: float
    parameters: int
    last: dict[str, float]
    log: str | None
    plot: str | None
    world_size: int = 1
    replica_max_difference: float = 0.0
    # mean step time over the whole run's metrics log, resumed parts included (``seconds_per_step``
    # is this call's only: 0 when a finished run is called again)
    log_seconds_per_step: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _truncate_log(path: Path, step: int) -> None:
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                keep.append(line)
        except json.JSONDecodeError:
            continue  # a line cut by a kill
    path.write_text("".join(s + "\n" for s in keep))


def plot_log(log: str | os.PathLike, png: str | os.PathLike, title: str = "") -> None:
    """Loss curve PNG from a metrics JSONL (training loss and the trivial baseline)."""
    from .plotting import line_plot

    rows = [json.loads(x) for x in Path(log).read_text().splitlines() if x.strip()]
    rows = [r for r in rows if "step" in r and "loss" in r]
    if not rows:
        return
    steps = [r["step"] for r in rows]
    series = {"loss": (steps, [r["loss"] for r in rows])}
    for k, name in (("rigid_point", "rigid baseline"), ("zero_flow", "zero flow"), ("constant_velocity", "constant velocity"),
                    ("anchor_only", "anchor only")):
        if k in rows[0]:
            series[name] = (steps, [r.get(k, float("nan")) for r in rows])
    line_plot(series, png, title=title, xlabel="step", ylabel="loss (m^2)", log_y=True)


@_tears_down_its_process_group
def train_stage1(kind: Kind, data: Stage1Data, cfg: CoarseConfig | FineConfig, out: str | os.PathLike, *,
                 seed: int = 0, resume: bool = True, progress: bool = True, log: str | os.PathLike | None = None,
                 plot: str | os.PathLike | None = None, stop_after: int | None = None,
                 coarse_checkpoint: str | os.PathLike | None = None,
                 init_from: str | os.PathLike | None = None) -> TrainResult:
    """Train (or continue training) a Stage I model; the checkpoint is written to ``out``.

    ``resume``: continue from ``out`` when it exists (its architecture must match ``cfg`` and its
    groom the data's); otherwise start over (the old file is replaced at the first save).
    ``log`` / ``plot``: metrics JSONL and loss-curve PNG paths (default: next to ``out``).
    ``stop_after``: stop after this many steps of this call (tests of kill-and-resume).
    ``coarse_checkpoint``: the coarse model that gives the anchors of a fine model with
    ``anchor="coarse"`` (it must come from the same groom).
    ``init_from``: a new run starts from this checkpoint's weights and head-centric grid (same stage,
    groom and layer shapes; fine-tuning, e.g. a fine model with another ``flow_base``). Its scale buffers are
    recomputed for ``cfg``; when the fine stage's ``flow_base`` differs, the MLP's output layer is
    zeroed, so the new model starts from its base flow alone (for ``"previous"``: constant
    velocity). Ignored when ``out`` is resumed."""
    if kind not in ("coarse", "fine"):
        raise ValueError(f"kind must be 'coarse' or 'fine', got {kind!r}")
    if cfg.kind != kind:
        raise ValueError(f"a {cfg.kind!r} config was given for {kind!r} training")
    out = Path(out)
    log_path = Path(log) if log is not None else out.with_suffix(".metrics.jsonl")
    png_path = Path(plot) if plot is not None else out.with_suffix(".loss.png")
    rank, world = _dist_env()
    distributed = _init_dist(world)
    t_start = time.perf_counter()

    ck = None
    if resume and out.exists():
        ck = load_checkpoint(out, kind)
        check_compatible(ck, cfg)
        if ck["meta"].get("groom_hash") != data.groom_hash:
            raise CheckpointError(f"{out}: checkpoint was trained on groom {ck['meta'].get('groom_hash')} but the data "
                                  f"come from groom {data.groom_hash} (a dataset from another groom)")
    coarse = None
    coarse_meta = None
    if kind == "fine" and cfg.anchor == "coarse":
        if coarse_checkpoint is None:
            raise ValueError("a fine model with anchor='coarse' needs the coarse model whose predictions are its anchors "
                             "(coarse_checkpoint; on the command line --coarse CKPT)")
        cck = load_checkpoint(coarse_checkpoint, "coarse")
        if cck["meta"].get("groom_hash") != data.groom_hash:
            raise CheckpointError(f"{coarse_checkpoint}: coarse checkpoint was trained on another groom "
                                  f"({cck['meta'].get('groom_hash')}, data {data.groom_hash})")
        coarse = build_model(cck)
        coarse_meta = {"path": str(coarse_checkpoint), "step": int(cck["step"])}
    torch.manual_seed(seed)
    rng = np.random.default_rng([seed, rank])
    if ck is not None:
        model = build_model(ck)
        grid = model.grid
        scales = {k: ck["meta"].get(k) for k in ("displacement_scale", "flow_scale", "acceleration_scale")}
        step0 = int(ck["step"])
    else:
        init_ck = load_checkpoint(init_from, kind) if init_from is not None else None
        if coarse is not None:  # the anchors come from the coarse model: share its grid exactly
            if coarse.resolution != (cfg.volume.resolution,) * 3:
                raise CheckpointError(f"{coarse_checkpoint}: coarse volumes are {coarse.resolution[0]}^3, this fine config "
                                      f"uses {cfg.volume.resolution}^3; train both stages with the same preset")
            grid = coarse.grid
        elif init_ck is not None:  # fine-tuning keeps the source's grid, as a resumed run does (with more data, too)
            grid = Grid.from_dict(init_ck["meta"]["grid"])
        else:
            grid = data_grid(data, cfg.volume.resolution, cfg.volume.padding)
        scales = data_scales(data, seed=seed)
        if kind == "coarse":
            from ..models.coarse import CoarseModel

            if cfg.motion_history:
                scales["motion_scale"] = motion_scale(data)
            model = CoarseModel(cfg, grid, scales["displacement_scale"], tuple(data.sequences[0].pivot),
                                scales.get("motion_scale", 0.02))
        else:
            from ..models.fine import FineModel

            if cfg.anchor == "coarse":
                scales.update(residual_scales(data, coarse, VolumeMaker(grid, data.body, cfg.volume.truncation_voxels), seed))
            anchor_scale = scales.get("anchor_scale", scales["displacement_scale"] + scales["flow_scale"])
            noise = 2.0 * cfg.input_noise * scales["acceleration_scale"]  # targets also undo the input noise
            output_scale = {"zero": scales["flow_scale"],
                            "previous": math.hypot(scales["acceleration_scale"], noise),
                            "anchor": math.hypot(scales.get("residual_scale", scales["displacement_scale"]), noise)}[cfg.flow_base]
            scales["output_scale"] = output_scale
            if cfg.motion_history:
                scales["motion_scale"] = motion_scale(data)
            model = FineModel(cfg, grid, scales["flow_scale"], anchor_scale, output_scale,
                              scales.get("motion_scale", 0.02))
        if init_ck is not None:
            _init_weights(model, init_ck, init_from, kind, cfg, data)
        step0 = 0
    model.train()
    vm = VolumeMaker(grid, data.body, cfg.volume.truncation_voxels)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    if ck is not None and ck.get("optimizer"):
        opt.load_state_dict(ck["optimizer"])
    if ck is not None and ck.get("rng"):
        states = ck["rng"]
        if len(states) == world:
            restore_rng(states[rank], rng)
        else:  # another world size: continue with fresh, still deterministic streams
            rng = np.random.default_rng([seed, rank, step0])
    chains = None
    if kind == "fine" and cfg.rollout_length > 1 and cfg.rollout_probability > 0:
        chains = RolloutChains(cfg.frames_per_step, cfg.rollout_length)
        saved = (ck or {}).get("train_state") or {}
        if len(saved.get("rollout_chains") or []) == world:
            chains.load(saved["rollout_chains"][rank])
    pool = None
    if kind == "coarse" and cfg.feature_pool > 0:  # decoder stage: frozen U-Nets, M on many pooled frames per step
        for enc in (model.e_hair, model.e_pose):
            enc.requires_grad_(False)
        pool = FeaturePool(model, data, vm, cfg.feature_pool, seed, progress and rank == 0)
    net = model
    if distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        net = DDP(model)

    meta = dict(ck["meta"]) if ck is not None else {
        "grid": grid.to_dict(), "groom_hash": data.groom_hash, "num_strands": int(data.canonical.shape[0]),
        "num_vertices": int(data.canonical.shape[1]), "bbox_diagonal": data.bbox_diagonal(),
        "canonical": torch.from_numpy(np.ascontiguousarray(data.canonical)), "pivot": data.sequences[0].pivot.tolist(),
        "fps": float(data.sequences[0].fps), "data": _plain(data.summary()), "seed": int(seed),
        **{k: float(v) for k, v in scales.items()},
    }
    if coarse_meta is not None:
        meta["coarse_checkpoint"] = coarse_meta
    if ck is None and init_from is not None:
        meta["initialised_from"] = {"path": str(init_from)}
    if ck is not None and meta.get("data") != _plain(data.summary()):
        # a continued run on other (e.g. more) data: record what each stretch of steps saw
        history = list(meta.get("data_history") or [{"from_step": 0, "data": meta.get("data")}])
        history.append({"from_step": step0, "data": _plain(data.summary())})
        meta["data_history"] = history
        meta["data"] = _plain(data.summary())
    meta["world_size"] = world
    meta["torch"] = str(torch.__version__)
    record_host(meta, step0)

    def save(step: int, last: dict) -> None:
        states = _gather(rng_state(rng), world)
        extra = {"rollout_chains": _gather(chains.state(), world)} if chains is not None else None
        if rank == 0:
            save_checkpoint(out, kind=kind, config=cfg.to_dict(), model=model.state_dict(), optimizer=opt.state_dict(),
                            step=step, rng=states, meta=meta, metrics=last, train_state=extra)

    if rank == 0:
        if ck is not None:
            _truncate_log(log_path, step0)
        elif log_path.exists():
            log_path.unlink()
        log_path.parent.mkdir(parents=True, exist_ok=True)
    end = cfg.steps if stop_after is None else min(cfg.steps, step0 + stop_after)
    bar = None
    if progress and rank == 0:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step0, desc=f"train {kind} ({cfg.preset})", unit="step", dynamic_ncols=True)
    acc: dict[str, list[float]] = {}
    last: dict[str, float] = dict(ck["metrics"]) if ck is not None and ck.get("metrics") else {}
    step = step0
    t_loop = time.perf_counter()
    noise_scale = float(scales.get("acceleration_scale") or scales["flow_scale"])

    def save_finished() -> int:
        save(step, last)
        return step

    # Ctrl-C / kill: finish the step, save, stop (TrainingStopped)
    with stop_between_steps(save_finished, str(out), bar, world) as stop:
        while step < end and not stop():
            t0 = time.perf_counter()
            lr = exponential_lr(cfg.lr, cfg.lr_final_ratio, step, cfg.steps, cfg.lr_decay_start)
            for g in opt.param_groups:  # the config's schedule, also over a resumed optimiser's saved rate
                g["lr"] = lr
            if kind == "coarse":
                batch = coarse_batch(data, vm, cfg, rng) if pool is None else decoder_batch(data, pool, cfg, rng)
                t_data = time.perf_counter() - t0
                loss, m = coarse_loss(net, batch, cfg, grid)
            else:
                batch = fine_batch(data, vm, cfg, rng, noise_scale, coarse, model, chains)
                share = float(batch.pop("rollout_share"))
                t_data = time.perf_counter() - t0
                loss, m = fine_loss(net, batch)
                m["rollout_share"] = share
            optimizer_step(opt, model, loss, cfg.grad_clip, step, m)
            step += 1
            m["data_s"] = t_data
            m["step_s"] = time.perf_counter() - t0
            for k, v in m.items():
                acc.setdefault(k, []).append(v)
            # rows at multiples of log_every and at the very end, so that a resumed run writes the
            # same rows as an uninterrupted one
            if step % cfg.log_every == 0 or step == cfg.steps:
                last = {k: float(np.mean(v)) for k, v in acc.items()}
                acc = {}
                if rank == 0:
                    with open(log_path, "a") as f:
                        f.write(json.dumps({"step": step, **last, "lr": lr, "time": time.time()}) + "\n")
                    if bar is not None:
                        bar.set_postfix(loss=f"{last['loss']:.3g}", s_step=f"{last['step_s']:.2f}")
            if bar is not None:
                bar.update(1)
            if step % cfg.save_every == 0 and step < end:
                save(step, last)
    if bar is not None:
        bar.close()
    loop_s = time.perf_counter() - t_loop
    save(step, last)
    diff = _replica_difference(model, world)
    if rank == 0 and log_path.exists():
        try:
            plot_log(log_path, png_path, title=f"{kind} ({cfg.preset}) on {data.name}")
        except Exception as e:  # a plot must never lose a training run
            print(f"warning: loss plot failed: {e}")
    done = step - step0
    log_step_s = None
    if rank == 0 and log_path.exists():
        times = [r["step_s"] for r in map(json.loads, filter(str.strip, log_path.read_text().splitlines())) if "step_s" in r]
        log_step_s = float(np.mean(times)) if times else None
    return TrainResult(kind, str(out), step, step0, time.perf_counter() - t_start, loop_s / max(done, 1),
                       count_parameters(model), last, str(log_path), str(png_path) if png_path.exists() else None,
                       world, diff, log_step_s)


def _init_weights(model, src: dict, path, kind: str, cfg, data: Stage1Data) -> None:
    """Copy the weights of another checkpoint ``src`` (loaded from ``path``) into a freshly built ``model``
    (see ``init_from``)."""
    if src["meta"].get("groom_hash") != data.groom_hash:
        raise CheckpointError(f"{path}: init checkpoint was trained on groom {src['meta'].get('groom_hash')}, "
                              f"the data come from groom {data.groom_hash}")
    if Grid.from_dict(src["meta"]["grid"]).to_dict() != model.grid.to_dict():
        raise CheckpointError(f"{path}: init checkpoint uses another head-centric grid than this run")
    own = model.state_dict()
    weights = {k: v for k, v in src["model"].items() if not k.endswith("_scale")}
    if kind == "fine":
        added = 6 * (cfg.motion_history - int(src["config"].get("motion_history", 0)))
    else:
        src_head, src_motion = bool(src["config"].get("pe_head_frame", False)), int(src["config"].get("motion_history", 0))
        if cfg.pe_head_frame and not src_head and src_motion:
            # E(H^-1 p) sits before the head motion in M's input: new columns would land in the middle
            raise CheckpointError(f"{path}: cannot add the head-frame input to a model that already has head motion")
        added = ((int(cfg.pe_head_frame) - int(src_head)) * positional_encoding_dim(3, cfg.pe_freqs)
                 + 6 * (cfg.motion_history - src_motion))
    if added > 0:  # head-motion / head-frame inputs come last: copy the old columns, the new ones start at 0
        for k in [k for k in weights if k.startswith("mlp.layers.") and k.endswith(".weight")]:
            w, o = weights[k], own[k]
            if o.shape[0] == w.shape[0] and o.shape[1] == w.shape[1] + added:
                weights[k] = torch.cat([w, torch.zeros(w.shape[0], added, dtype=w.dtype)], 1)
    bad = [k for k, v in weights.items() if k not in own or own[k].shape != v.shape]
    if bad or set(own) - set(weights) - {k for k in own if k.endswith("_scale")}:
        raise CheckpointError(f"{path}: init checkpoint's layers do not fit this config ({', '.join(bad[:4]) or 'missing layers'})")
    model.load_state_dict(weights, strict=False)
    if kind == "fine" and src["config"].get("flow_base") != cfg.flow_base:
        torch.nn.init.zeros_(model.mlp.last.weight)
        torch.nn.init.zeros_(model.mlp.last.bias)


def _plain(d):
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


def default_config(kind: Kind, name: str = "toy", **overrides):
    return preset(name, kind, **overrides)
