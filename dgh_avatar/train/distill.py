"""Distillation of the Stage I coarse model into the fast inference model (:mod:`dgh_avatar.models.fast`).

The teacher is the shipped coarse model (:class:`~dgh_avatar.dynamics.HairDynamics` without a fine
stage) on its own training groom and body. For a fixed groom and body its output is a pure function
of the current head pose and the head's motion over the last ``K`` frames (the volumes, the sampled
features and the position encodings all follow from them), so it can be tabulated on head motions
drawn from the same generator as the training data (:func:`dgh_avatar.motion.random_motion`) and
fitted by a model whose cost per frame does not grow with the network's width:

The same fit also takes the simulator's own frames instead of a teacher's (:func:`simulation_frames`:
``dgh fit`` fits the model to its XPBD training motions directly, no network in between).

1. :func:`teacher_frames` runs the teacher on every ``every``-th frame of random motions (the frames of
   one motion are far enough apart to be different samples; the motion history is exact since the
   teacher's state is only the pose list) and returns the world displacements ``[F, S * V * 3]``.
2. :func:`fit_fast_model` takes the displacements' principal components (a per-groom low-rank basis,
   ``K`` columns, with their mean) and fits the coefficients as a ridge regression on the features of
   :mod:`dgh_avatar.eval.pose_space` (quadratic pose features + the head motion, linear), closed form.

Convention: displacements are world-space, metres, ``teacher(p) - rigid(p)`` per canonical point.
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np

from ..motion import HeadMotion, random_motion


def teacher_motions(count: int, frames: int, seed: int = 1_000_003, pivot=None, fps: float = 30.0) -> list[HeadMotion]:
    """Random head motions for the teacher, from seeds no dataset uses (``seed + i``)."""
    from ..motion import DEFAULT_PIVOT

    piv = DEFAULT_PIVOT if pivot is None else pivot
    return [random_motion(frames, fps, seed=seed + i, pivot=piv) for i in range(count)]


def teacher_frames(dyn, motions: list[HeadMotion], every: int = 8, seed: int = 0,
                   on_motion: Callable[[int, dict], None] | None = None) -> dict[str, np.ndarray]:
    """Teacher displacements on every ``every``-th frame of each motion (random offset per motion).

    ``dyn``: a :class:`~dgh_avatar.dynamics.HairDynamics` without a fine stage. Returns ``rotvecs,
    translations [F, 3]``, ``motion [F, 6K]`` (:func:`~dgh_avatar.models.fine.head_motion`, the model's
    own motion input), ``displacement [F, S*V*3]`` float32 and ``seconds``. ``on_motion(i, partial)``
    is called after each motion (e.g. to save what is done)."""
    from ..models.fine import head_motion

    if dyn.fine is not None:
        raise ValueError("teacher_frames distils the coarse model: pass a HairDynamics without a fine stage")
    K = int(dyn.coarse.cfg.motion_history)
    rng = np.random.default_rng(seed)
    out: dict[str, list] = {"rotvecs": [], "translations": [], "motion": [], "displacement": []}
    t0 = time.perf_counter()
    for i, m in enumerate(motions):
        rv, tr = m.rotvecs, m.translations
        for t in range(int(rng.integers(0, every)), len(m), every):
            pose = m[t]
            lo = max(0, t - K)
            dyn._poses = [(rv[j], np.asarray(tr[j], np.float64)) for j in range(lo, t + 1)]
            tm = {"volumes": 0.0, "encode": 0.0, "points": 0.0}
            pts = dyn._coarse(pose, tm)  # [N, 3] world
            rigid = pose.apply(dyn.canonical).reshape(-1, 3)
            out["rotvecs"].append(rv[t])
            out["translations"].append(tr[t])
            out["motion"].append(head_motion(rv, tr, t, K) if K else np.zeros(0, np.float32))
            out["displacement"].append((pts - rigid).reshape(-1).astype(np.float32))
        if on_motion is not None:
            on_motion(i, _stack(out, time.perf_counter() - t0))
    return _stack(out, time.perf_counter() - t0)


def _stack(parts: dict[str, list], seconds: float) -> dict[str, np.ndarray]:
    res = {k: np.stack(v) if v else np.zeros((0,)) for k, v in parts.items()}
    res["seconds"] = np.float64(seconds)
    return res


def simulation_frames(data, motion_history: int = 16) -> dict[str, np.ndarray]:
    """Every frame of simulated sequences (:class:`~dgh_avatar.train.stage1.Stage1Data`) in the format
    of :func:`teacher_frames`: ``displacement [F, S*V*3]`` = XPBD positions - the settled groom
    rigidly posed, with the pose and the head motion of the last ``motion_history`` frames."""
    from ..eval.pose_space import motion_features

    out: dict[str, list] = {"rotvecs": [], "translations": [], "motion": [], "displacement": []}
    t0 = time.perf_counter()
    canon = np.asarray(data.canonical, np.float64)
    for s in data.sequences:
        out["motion"].extend(motion_features(s.rotvecs, s.translations, motion_history))
        for t in range(len(s)):
            out["rotvecs"].append(s.rotvecs[t])
            out["translations"].append(s.translations[t])
            out["displacement"].append((s.positions[t] - s.pose(t).apply(canon)).reshape(-1).astype(np.float32))
    res = _stack(out, time.perf_counter() - t0)
    if not motion_history:
        res["motion"] = np.zeros((len(res["rotvecs"]), 0))
    return res


def save_fast_checkpoint(path, model, meta: dict) -> None:
    """Write a fitted :class:`~dgh_avatar.models.fast.FastStage1` as the file
    :func:`dgh_avatar.fast.load_fast_checkpoint` reads (atomically)."""
    import torch

    from ..io_utils import atomic_write
    from ..models.fast import FORMAT

    state = {k: (v.cpu() if isinstance(v, torch.Tensor) else (torch.from_numpy(v) if isinstance(v, np.ndarray) else v))
             for k, v in model.state().items()}
    with atomic_write(path) as tmp:
        torch.save({"format": FORMAT, "state": state, "meta": meta}, tmp)


def fit_fast_model(canonical: np.ndarray, frames: dict[str, np.ndarray], rank: int = 64, ridge: float = 1e-3,
                   motion_history: int = 16):
    """Fit :class:`~dgh_avatar.models.fast.FastStage1` to teacher frames (:func:`teacher_frames`).

    The basis is the top ``rank`` principal components of the displacements (about their mean; an
    SVD of the frames' Gram matrix, ``F x F``, since frames are far fewer than coordinates); the
    coefficient weights are the ridge regression ``W = (Phi^T Phi + ridge F I')^-1 Phi^T C`` of the
    frames' coefficients ``C`` on their features ``Phi`` (``I'`` without the constant's entry). Returns
    ``(model, report)``; the report has the basis' share of the displacement variance and the RMS
    residual (metres) of the basis and of the whole fit on the given frames."""
    from ..eval.pose_space import _quadratic, pose_features
    from ..models.fast import FastStage1

    Y = np.asarray(frames["displacement"], np.float64)  # [F, N]
    F = Y.shape[0]
    if F < 2:
        raise ValueError(f"fit_fast_model needs at least 2 teacher frames, got {F}")
    rank = int(min(rank, F - 1))
    mean = Y.mean(0)
    Yc = Y - mean
    gram = Yc @ Yc.T
    evals, evecs = np.linalg.eigh(gram)
    order = np.argsort(evals)[::-1][:rank]
    sv = np.sqrt(np.maximum(evals[order], 1e-30))
    basis = (evecs[:, order].T @ Yc) / sv[:, None]  # [K, N] orthonormal rows
    C = Yc @ basis.T  # [F, K]
    z = pose_features(frames["rotvecs"], frames["translations"])
    pm, ps = z.mean(0), np.where(z.std(0) > 1e-9, z.std(0), 1.0)
    phi = _quadratic((z - pm) / ps)
    K = int(motion_history)
    mm, ms = np.zeros(6 * K), np.ones(6 * K)
    if K:
        m = np.asarray(frames["motion"], np.float64).reshape(F, 6 * K)
        mm, ms = m.mean(0), np.where(m.std(0) > 1e-9, m.std(0), 1.0)
        phi = np.concatenate([phi, (m - mm) / ms], 1)
    reg = np.eye(phi.shape[1]) * ridge * F
    reg[0, 0] = 0.0
    W = np.linalg.lstsq(phi.T @ phi + reg, phi.T @ C, rcond=None)[0]
    model = FastStage1(canonical, mean, basis, W, pm, ps, K, mm, ms)
    total = float((Yc ** 2).sum())
    resid_basis = float(((Yc - C @ basis) ** 2).sum())
    resid_fit = float(((Yc - (phi @ W) @ basis) ** 2).sum())
    n_pts = Y.shape[1] // 3
    report = {"frames": F, "rank": rank, "ridge": ridge, "motion_history": K,
              "explained_variance": 1.0 - resid_basis / max(total, 1e-30),
              "rms_displacement_m": float(np.sqrt(total / (F * n_pts))),
              "rms_basis_residual_m": float(np.sqrt(resid_basis / (F * n_pts))),
              "rms_fit_residual_m": float(np.sqrt(resid_fit / (F * n_pts)))}
    return model, report
