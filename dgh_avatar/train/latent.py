"""Training of the latent Stage I model (:mod:`dgh_avatar.models.latent`) on simulated sequences.

Four steps, each measured on the XPBD data (:class:`~dgh_avatar.train.stage1.Stage1Data`):

1. Basis: the principal components of the head-frame displacements of every ``pca_every``-th
   training frame (randomised SVD, ``torch.svd_lowrank``); every frame is then projected on it.
2. Coarse: ridge regression of the coefficients on the current pose's 55 quadratic features
   (closed form): the quasi-static stage.
3. Fine, initial: the flow's linear map fitted in closed form to the one-step residual changes with
   the true previous states (teacher forcing).
4. Fine, rollouts: the whole flow (linear map + MLP) trained on its own full-length rollouts from
   rest, as it runs at inference: backpropagation through all ``T`` frames of a batch of training
   sequences, Gaussian noise of ``noise`` x the residuals' RMS added to the fed-back states, Adam with
   a cosine schedule, loss = summed squared point error (``|dc|^2``, the basis being orthonormal).
   A teacher-forced fit alone drifts when run on its own outputs (measured on the straight groom:
   rollout error 0.0291 with the closed-form map, 0.0273 after 600 rollout steps, in RMS units of the
   bounding-box diagonal), hence step 4.

Resume: ``fit_latent(..., resume=PATH)`` keeps steps 1-3 and the rollout training's model,
optimizer and RNG state in ``PATH`` (written atomically every ``save_every`` steps) and continues
from it when the configuration and data fingerprint match.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..models.latent import FORMAT, KIN_DIM, POSE_FEATURES, LatentDynamics, LatentFlow, kinematics, pose_phi


@dataclass
class LatentTrainConfig:
    rank: int = 64  # basis size
    hidden: int = 256  # width of the fine stage's MLP (0: linear flow only)
    states: int = 2  # past hair states the flow sees (1: t-1 only, the paper's "w/o attention" ablation)
    pca_every: int = 2  # every n-th training frame enters the basis
    ridge: float = 1e-6  # coarse ridge, x the number of frames
    flow_ridge: float = 1e-4  # closed-form flow ridge, x the number of frames
    steps: int = 1500  # rollout training steps
    lr: float = 3e-4
    batch: int = 30  # sequences per rollout step
    noise: float = 0.0  # std of the noise on fed-back states, x the residuals' RMS
    clip: float = 10.0  # gradient norm clip
    save_every: int = 100
    seed: int = 0


def head_frame_displacements(seq, canonical: np.ndarray) -> np.ndarray:
    """``R_t^T (P_t - rigid_t(canonical))`` for every frame of a sequence -> ``[T, S*V*3]`` float32."""
    from scipy.spatial.transform import Rotation

    canon = np.asarray(canonical, np.float64)
    R = Rotation.from_rotvec(seq.rotvecs).as_matrix()  # [T, 3, 3]
    rig = np.stack([seq.pose(t).apply(canon) for t in range(len(seq))])
    d = (np.asarray(seq.positions, np.float64) - rig).reshape(len(seq), -1, 3)
    return np.einsum("tji,tnj->tni", R, d).reshape(len(seq), -1).astype(np.float32)


def fit_basis(data, rank: int, every: int = 2, seed: int = 0) -> tuple[np.ndarray, np.ndarray, float]:
    """(mean [D], basis [r, D], explained share of the variance) of the head-frame displacements."""
    every = max(int(every), 1)
    rows = sum(len(range(0, len(s), every)) for s in data.sequences)
    U = torch.empty(rows, int(np.prod(data.canonical.shape)))  # filled in place: the frame matrix is most of the memory
    i = 0
    for s in data.sequences:
        u = head_frame_displacements(s, data.canonical)[::every]
        U[i:i + len(u)] = torch.from_numpy(u)
        i += len(u)
    if rank >= min(U.shape):
        raise ValueError(f"rank {rank} needs more than {U.shape[0]} frames")
    mean = U.mean(0)
    U -= mean
    total = sum(float(torch.sum(b * b, dtype=torch.float64)) for b in U.split(256))
    torch.manual_seed(seed)
    _, S, Vt = torch.svd_lowrank(U, q=min(rank + 16, min(U.shape)), niter=3)
    del U
    share = float((S[:rank].double() ** 2).sum() / max(total, 1e-30))
    return mean.numpy(), Vt[:, :rank].T.contiguous().numpy(), share


def sequence_coefficients(data, mean: np.ndarray, basis: np.ndarray) -> dict[str, np.ndarray]:
    """Per sequence: ``coeffs [N, T, r]``, ``rotvecs / translations [N, T, 3]``, ``kin [N, T, 18]``
    and the basis residual (mean per-point distance, metres) ``residual [N]``."""
    B, m = torch.from_numpy(basis), torch.from_numpy(mean)
    out: dict[str, list] = {"coeffs": [], "rotvecs": [], "translations": [], "kin": [], "residual": []}
    for s in data.sequences:
        u = torch.from_numpy(head_frame_displacements(s, data.canonical)) - m
        c = u @ B.T
        out["residual"].append(float((u - c @ B).view(len(s), -1, 3).norm(dim=-1).mean()))
        out["coeffs"].append(c.numpy())
        out["rotvecs"].append(np.asarray(s.rotvecs, np.float64))
        out["translations"].append(np.asarray(s.translations, np.float64))
        out["kin"].append(kinematics(s.rotvecs, s.translations))
    return {k: np.stack(v) if k != "residual" else np.asarray(v) for k, v in out.items()}


def _fingerprint(data, config: LatentTrainConfig) -> str:
    h = hashlib.sha256(json.dumps(asdict(config), sort_keys=True).encode())
    h.update(str(data.groom_hash).encode())
    h.update(str(len(data.sequences)).encode())
    for s in data.sequences:
        h.update(np.ascontiguousarray(s.rotvecs, np.float64).tobytes())
    return h.hexdigest()


def rollout(flow: LatentFlow, q: torch.Tensor, kin: torch.Tensor, noise: float = 0.0) -> torch.Tensor:
    """Run the fine stage from rest over ``q [N, T, r]`` (coarse), ``kin [N, T, 18]`` (standardised)
    -> coefficients ``[N, T, r]``; ``noise`` (absolute std) is added to the fed-back states."""
    N, T, r = q.shape
    e1 = e2 = torch.zeros(N, r, dtype=q.dtype)
    outs = []
    for t in range(T):
        q1, q2 = q[:, max(t - 1, 0)], q[:, max(t - 2, 0)]
        a, b = (e1 + noise * torch.randn_like(e1), e2 + noise * torch.randn_like(e2)) if noise else (e1, e2)
        e = flow(a, b, q[:, t], q1, q2, kin[:, t])
        outs.append(q[:, t] + e)
        e2, e1 = e1, e
    return torch.stack(outs, 1)


def _closed_form_flow(flow: LatentFlow, c: np.ndarray, q: np.ndarray, k: np.ndarray, ridge: float) -> None:
    """Teacher-forced least squares for the flow's linear map (step 3)."""
    e = c - q
    z0 = np.zeros_like(e[:, :1])
    e1 = np.concatenate([z0, e[:, :-1]], 1)
    e2 = np.concatenate([z0, z0, e[:, :-2]], 1)
    q1 = np.concatenate([q[:, :1], q[:, :-1]], 1)
    q2 = np.concatenate([q[:, :1], q[:, :1], q[:, :-2]], 1)
    parts = [e1, e2, q - q1, q1 - q2, k] if flow.states == 2 else [e1, q - q1, k]
    X = np.concatenate(parts, -1)[:, 2:].reshape(-1, flow.linear.in_features)
    Y = (e - e1)[:, 2:].reshape(-1, flow.rank)
    X1 = np.concatenate([X, np.ones((len(X), 1))], 1)
    A = X1.T @ X1
    A[np.diag_indices_from(A)] += ridge * len(X)
    W = np.linalg.solve(A, X1.T @ Y)
    with torch.no_grad():
        flow.linear.weight.copy_(torch.as_tensor(W[:-1].T, dtype=torch.float32))
        flow.linear.bias.copy_(torch.as_tensor(W[-1], dtype=torch.float32))


def rms_error(pred: np.ndarray, coeffs: np.ndarray, points: int) -> float:
    """RMS per-point distance (metres) of coefficient predictions (the basis being orthonormal)."""
    return float(np.sqrt(((pred - coeffs) ** 2).sum(-1).mean() / points))


def fit_latent(data, config: LatentTrainConfig = LatentTrainConfig(), test=None, resume: str | os.PathLike | None = None,
               on_step: Callable[[int, dict], None] | None = None, log: Callable[[str], None] = print,
               basis: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[LatentDynamics, dict]:
    """Fit the model to ``data`` (see the module docstring); ``test`` (optional Stage1Data) is only
    reported on; ``basis = (mean, basis)`` skips step 1 (e.g. another model's, to compare flows on
    the same basis). Returns ``(model, report)``."""
    t_start, c_start = time.perf_counter(), time.process_time()
    fp = _fingerprint(data, config)
    rpath = Path(resume) if resume else None
    canon = np.asarray(data.canonical, np.float32)
    points = canon.shape[0] * canon.shape[1]
    st = None
    if rpath is not None and rpath.is_file():
        st = torch.load(rpath, map_location="cpu", weights_only=True)
        if st.get("fingerprint") != fp:
            raise ValueError(f"{rpath}: resume state of another configuration or dataset; delete it or pass another path")
        log(f"latent: resuming from {rpath} at step {int(st['step'])}")
    if st is None and basis is not None:
        mean, basis = (np.asarray(x, np.float32) for x in basis)
        if basis.shape != (config.rank, points * 3):
            raise ValueError(f"the given basis is {list(basis.shape)}, expected [{config.rank}, {points * 3}]")
        share = float("nan")
    elif st is None:
        mean, basis, share = fit_basis(data, config.rank, config.pca_every, config.seed)
        log(f"latent: basis of rank {config.rank} explains {share:.4%} of the training displacement variance")
    else:
        mean, basis, share = st["mean"].numpy(), st["basis"].numpy(), float(st["share"])
    tr = sequence_coefficients(data, mean, basis)
    from ..eval.pose_space import pose_features

    z = pose_features(tr["rotvecs"].reshape(-1, 3), tr["translations"].reshape(-1, 3))
    pose_mean, pose_scale = z.mean(0), z.std(0) + 1e-8
    kin_mean, kin_scale = tr["kin"].reshape(-1, KIN_DIM).mean(0), tr["kin"].reshape(-1, KIN_DIM).std(0) + 1e-8
    N, T, r = tr["coeffs"].shape
    phi = pose_phi(tr["rotvecs"].reshape(-1, 3), tr["translations"].reshape(-1, 3), pose_mean, pose_scale)
    Y = tr["coeffs"].reshape(-1, r)
    A = phi.T @ phi
    A[np.arange(1, POSE_FEATURES), np.arange(1, POSE_FEATURES)] += config.ridge * len(phi)
    qs_w = np.linalg.solve(A, phi.T @ Y)
    q = (phi @ qs_w).reshape(N, T, r)
    k = (tr["kin"] - kin_mean) / kin_scale
    flow = LatentFlow(r, config.hidden, config.states)
    _closed_form_flow(flow, tr["coeffs"], q, k, config.flow_ridge)
    report = {"config": asdict(config), "rank": r, "explained_variance": share, "train_sequences": N, "frames": T,
              "train_basis_residual_m": float(tr["residual"].mean()),
              "train_rms_coarse_m": rms_error(q, tr["coeffs"], points)}
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    opt = torch.optim.Adam(flow.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(config.steps, 1))
    start = 0
    if st is not None:
        flow.load_state_dict(st["flow"])
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        torch.set_rng_state(st["torch_rng"])
        rng = np.random.default_rng()
        rng.bit_generator.state = json.loads(st["numpy_rng"])
        start = int(st["step"])
    qt, kt, ct = (torch.as_tensor(a, dtype=torch.float32) for a in (q, k, tr["coeffs"]))
    with torch.no_grad():
        report["train_rms_closed_form_m"] = rms_error(rollout(flow, qt, kt).numpy(), tr["coeffs"], points) if start == 0 else None
    e_rms = float(torch.sqrt(((ct - qt) ** 2).mean()))
    losses = []
    for step in range(start, config.steps):
        idx = torch.as_tensor(rng.choice(N, min(config.batch, N), replace=False))
        pred = rollout(flow, qt[idx], kt[idx], config.noise * e_rms)
        loss = ((pred - ct[idx]) ** 2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(flow.parameters(), config.clip)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if rpath is not None and ((step + 1) % config.save_every == 0 or step + 1 == config.steps):
            from ..io_utils import atomic_write

            state = {"fingerprint": fp, "step": step + 1, "mean": torch.from_numpy(mean), "basis": torch.from_numpy(basis),
                     "share": share, "flow": flow.state_dict(), "optimizer": opt.state_dict(),
                     "scheduler": sched.state_dict(), "torch_rng": torch.get_rng_state(),
                     "numpy_rng": json.dumps(rng.bit_generator.state)}
            with atomic_write(rpath) as tmp:
                torch.save(state, tmp)
        if on_step is not None:
            on_step(step + 1, {"loss": losses[-1]})
    model = LatentDynamics(canon, mean, basis, qs_w, pose_mean, pose_scale, kin_mean, kin_scale, flow)
    with torch.no_grad():
        report["train_rms_full_m"] = rms_error(rollout(flow, qt, kt).numpy(), tr["coeffs"], points)
    report["losses_first_last"] = [losses[0], losses[-1]] if losses else None
    if test is not None:
        te = sequence_coefficients(test, mean, basis)
        Nt = te["coeffs"].shape[0]
        qe = pose_phi(te["rotvecs"].reshape(-1, 3), te["translations"].reshape(-1, 3), pose_mean, pose_scale) @ qs_w
        qe = torch.as_tensor(qe.reshape(Nt, T if te["coeffs"].shape[1] == T else te["coeffs"].shape[1], r), dtype=torch.float32)
        ke = torch.as_tensor((te["kin"] - kin_mean) / kin_scale, dtype=torch.float32)
        with torch.no_grad():
            report["test_rms_coarse_m"] = rms_error(qe.numpy(), te["coeffs"], points)
            report["test_rms_full_m"] = rms_error(rollout(flow, qe, ke).numpy(), te["coeffs"], points)
        report["test_basis_residual_m"] = float(te["residual"].mean())
    report["seconds"] = time.perf_counter() - t_start
    report["cpu_seconds"] = time.process_time() - c_start
    return model, report


def save_latent_checkpoint(path: str | os.PathLike, model: LatentDynamics, meta: dict, half_basis: bool = False) -> None:
    """Write the model as :func:`dgh_avatar.fast.load_fast_checkpoint` reads it (atomically)."""
    from ..io_utils import atomic_write

    with atomic_write(Path(path)) as tmp:
        torch.save({"format": FORMAT, "state": model.state(half_basis=half_basis), "meta": dict(meta)}, tmp)
