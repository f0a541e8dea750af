"""Stage I training batches: the head-centric volumes, the data's scales, and the samples of each
step (coarse, fine, decoder stage), with the fine stage's self-rollout chains.

Convention:
    Each step draws ``frames_per_step`` random frames and ``points_per_step`` random hair points
    spread over them (the paper: one frame, 200k points) and builds the head-centric volumes on the
    fly (:class:`VolumeMaker`: hair distance and posed-body SDF, metres). Batches are dicts of float32
    tensors with a leading batch (frame) axis.

    Decoder stage of the coarse model (``CoarseConfig.feature_pool > 0``, a training schedule that
    is not in the paper; the model is unchanged): the U-Nets are frozen and their feature grids
    for a fixed pool of training frames are computed once (:class:`FeaturePool`), so a step can
    spread its points over many frames (:func:`decoder_batch`) at the cost of the MLP alone. Joint
    training pays two U-Net passes per frame and so sees only a few poses per step, which limits
    how well M fits the pose dependence.

    Fine-stage samples (:func:`fine_batch`) are (t-2, t-1, t) triples of ground-truth frames
    (teacher forcing, as the paper), plus a share ``t1_probability`` of the t = 1 case that
    inference starts with (t-2 := t-1, previous flow 0). Noise of RMS length ``input_noise`` times
    the data's RMS change of flow per frame is added to the t-1 state, and the target flow is taken
    from the noisy state, so that the recurrent inference learns to correct its own drift (the
    "training noise" of learned simulators, Sanchez-Gonzalez et al. 2020; a deviation from the
    paper, which does not say how it keeps the recurrence stable). Against the exposure bias that
    noise alone does not remove (teacher-forced, the fine model beats the coarse one; fed its own
    outputs it drifts), a share ``rollout_probability`` of the samples takes its previous states
    from the model's own recurrence: one step from ground truth (``rollout_length = 1``) or
    persistent chains (:class:`RolloutChains`, ``rollout_length > 1``) that run the model
    recurrently as inference does, advanced one frame per use (the "pushforward" idea of
    Brandstetter et al. 2022, with the chains' states a few optimiser steps old). With
    ``history="coarse"`` the previous states are the coarse model's outputs at the previous poses,
    exactly what inference feeds (no noise is added: nothing drifts).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..models.config import CoarseConfig, FineConfig
from ..models.fine import frame_rotations, head_motion
from ..models.mlp import pose_vector
from ..models.volumes import BodyLike, body_sdf_volume, hair_distance_volume, head_grid
from ..motion import HeadPose
from ..volume import Grid, gather_features
from .stage1_data import DataError, Sequence, Stage1Data


class VolumeMaker:
    """Hair distance and posed-body SDF volumes on one grid (numpy, metres)."""

    def __init__(self, grid: Grid, collider: BodyLike, truncation_voxels: float):
        self.grid, self.collider = grid, collider
        self.truncation = float(truncation_voxels * np.max(grid.size))

    def hair(self, points: np.ndarray) -> np.ndarray:  # [..., 3] -> [R, R, R]
        return hair_distance_volume(points, self.grid, self.truncation)

    @property
    def body(self) -> BodyLike:
        """The collider under its older name."""
        return self.collider

    def body_sdf(self, pose: HeadPose) -> np.ndarray:  # -> [R, R, R]
        return body_sdf_volume(self.collider, self.grid, pose)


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
    / frames_per_step`` random hair points of each. Many frames per step is the point (the measurement
    behind it: docs/experiments.md, phase 8)."""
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
