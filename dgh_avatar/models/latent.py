"""Stage I as a latent dynamical system: a quasi-static coarse stage and a recurrent fine stage in a per-groom basis.

The paper's split, with its inputs: the coarse stage sees the head pose of the current frame only
(quasi-static: where the hair hangs for this pose), and all temporal information enters through the
fine stage, which looks at the hair's own states at t-1 and t-2 (its previous outputs, fed back) and
the head's motion, and predicts the per-frame flow. What differs from the paper is the space both
stages work in: instead of SDF volumes and 3D U-Nets, a per-groom basis of head-frame displacements
(principal components of the simulated training frames), so that a state is ``r`` numbers and a frame
costs a few small matrix products whatever the strand count (the fine stage's own cost does not
grow with the groom). Trained by :mod:`dgh_avatar.train.latent` on XPBD frames: closed-form fits,
then the fine stage on its own full-length rollouts (backpropagation through every frame of a
sequence, noise on the fed-back states).

Convention:
    ``canonical [S, V, 3]``: the settled training groom in the head frame at the canonical pose
    (metres). Head-frame displacement of frame t: ``u_t = R_t^T (P_t - rigid_t(canonical))`` flattened
    to ``[S*V*3]``; ``u_t = mean + c_t @ basis`` with ``basis [r, S*V*3]`` orthonormal rows, so
    ``|dc|^2`` is the summed squared point error.
    Coarse: ``q_t = phi(pose_t) @ qs_weights`` with ``phi`` the 55 quadratic pose features of
    :mod:`dgh_avatar.eval.pose_space` (gravity in the head frame, axis-angle, translation, standardised
    with ``pose_mean / pose_scale``).
    Fine: the dynamic residual ``e_t = c_t - q_t`` evolves as
    ``e_t = e_{t-1} + flow([e_{t-1}, e_{t-2}, q_t - q_{t-1}, q_{t-1} - q_{t-2}, k_t])`` with ``k_t [18]``
    the head's angular and linear velocity over the last 3 frames in the head frame at t
    (:func:`dgh_avatar.models.fine.head_motion`, standardised with ``kin_mean / kin_scale``), and
    ``flow`` = a linear map plus an optional 2-hidden-layer GELU MLP. Before the first frame,
    ``e = 0`` and ``q`` repeats the first frame's (the hair starts hanging at rest).
    ``states = 1`` is the paper's "w/o attention" ablation (its appendix: the flow from the t-1 state
    only): the flow sees ``[e_{t-1}, q_t - q_{t-1}, k_t]``, nothing of the hair at t-2.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from .basis import GuideBasis

FORMAT = "dgh-stage1-latent/1"
KIN_FRAMES = 3
KIN_DIM = 6 * KIN_FRAMES
POSE_FEATURES = 55
DOWN = (0.0, -1.0, 0.0)


def flow_inputs(rank: int, states: int = 2) -> int:
    return 2 * int(states) * int(rank) + KIN_DIM


class LatentFlow(nn.Module):
    """The fine stage's flow: ``[..., 2 states r + 18] -> [..., r]`` (a linear map + an optional MLP);
    ``states``: how many past hair states it sees (2: t-1 and t-2, the model; 1: t-1 only, the ablation)."""

    def __init__(self, rank: int, hidden: int = 0, states: int = 2):
        super().__init__()
        if states not in (1, 2):
            raise ValueError(f"LatentFlow: states must be 1 or 2, got {states}")
        n = flow_inputs(rank, states)
        self.rank, self.hidden, self.states = int(rank), int(hidden), int(states)
        self.linear = nn.Linear(n, rank)
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)
        self.mlp = None
        if hidden:
            self.mlp = nn.Sequential(nn.Linear(n, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                                     nn.Linear(hidden, rank))
            nn.init.zeros_(self.mlp[-1].weight)  # starts as the linear model
            nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, e1: Tensor, e2: Tensor, q0: Tensor, q1: Tensor, q2: Tensor, kin: Tensor) -> Tensor:
        """The next dynamic residual ``e_t`` from ``e_{t-1}, e_{t-2}``, coarse ``q_t, q_{t-1}, q_{t-2}`` and ``k_t``."""
        z = (torch.cat([e1, e2, q0 - q1, q1 - q2, kin], -1) if self.states == 2
             else torch.cat([e1, q0 - q1, kin], -1))
        out = self.linear(z)
        if self.mlp is not None:
            out = out + self.mlp(z)
        return e1 + out


def pose_phi(rotvecs: np.ndarray, translations: np.ndarray, pose_mean: np.ndarray, pose_scale: np.ndarray) -> np.ndarray:
    """``[T, 3], [T, 3] -> [T, 55]`` float64 quadratic pose features (see the module docstring)."""
    from ..eval.pose_space import _quadratic, pose_features

    z = (pose_features(rotvecs, translations) - pose_mean) / pose_scale
    return _quadratic(z)


def kinematics(rotvecs: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """``[T, 3], [T, 3] -> [T, 18]`` raw head motion of the last 3 frames before every frame."""
    from ..eval.pose_space import motion_features

    return motion_features(rotvecs, translations, KIN_FRAMES)


class LatentDynamics(GuideBasis):
    """The trained model (see the module docstring). :meth:`reset`, then :meth:`step` once per frame
    -> coefficients ``c_t [r]``; :meth:`displacement` turns coefficients into head-frame guide
    displacements. ``fine=False`` runs the coarse (quasi-static) stage alone."""

    def __init__(self, canonical: np.ndarray, mean: np.ndarray, basis: np.ndarray, qs_weights: np.ndarray,
                 pose_mean: np.ndarray, pose_scale: np.ndarray, kin_mean: np.ndarray, kin_scale: np.ndarray,
                 flow: LatentFlow | None, device: str | torch.device = "cpu"):
        S, V, _ = np.shape(canonical)
        r = int(np.shape(basis)[0])
        if np.shape(basis) != (r, S * V * 3) or np.shape(mean) != (S * V * 3,):
            raise ValueError(f"latent model: basis {np.shape(basis)} / mean {np.shape(mean)} do not match the groom [{S}, {V}, 3]")
        if np.shape(qs_weights) != (POSE_FEATURES, r):
            raise ValueError(f"latent model: coarse weights {np.shape(qs_weights)}, expected [{POSE_FEATURES}, {r}]")
        if flow is not None and flow.rank != r:
            raise ValueError(f"latent model: the fine stage has rank {flow.rank}, the basis {r}")
        self.device = torch.device(device)
        t = lambda a: torch.as_tensor(np.asarray(a, np.float32), device=self.device)  # noqa: E731
        self.canonical = np.ascontiguousarray(canonical, np.float32)
        self.mean, self.basis, self.qs_weights = t(mean), t(basis), t(qs_weights)
        self.pose_mean = np.asarray(pose_mean, np.float64)
        self.pose_scale = np.asarray(pose_scale, np.float64)
        self.kin_mean = np.asarray(kin_mean, np.float64)
        self.kin_scale = np.asarray(kin_scale, np.float64)
        self.flow = flow.to(self.device).eval() if flow is not None else None
        self.reset()

    # ------------------------------------------------------------------ per frame
    def reset(self) -> None:
        self._e = None  # (e_{t-1}, e_{t-2})
        self._q: list[Tensor] = []  # coarse outputs of the last frames, newest last

    def coarse(self, rotvec: np.ndarray, translation: np.ndarray) -> Tensor:
        phi = pose_phi(np.reshape(rotvec, (1, 3)), np.reshape(translation, (1, 3)), self.pose_mean, self.pose_scale)
        return torch.as_tensor(phi[0], dtype=torch.float32, device=self.device) @ self.qs_weights

    @torch.no_grad()
    def step(self, rotvec: np.ndarray, translation: np.ndarray, kin: np.ndarray, fine: bool = True) -> Tensor:
        """Coefficients ``c_t [r]`` for the next frame (``kin [18]``: :func:`kinematics` of this frame)."""
        q0 = self.coarse(rotvec, translation)
        if not self._q:
            self._q = [q0, q0]
        q1, q2 = self._q[-1], self._q[-2]
        self._q = [q1, q0]
        if not fine or self.flow is None:
            return q0
        if self._e is None:
            z = torch.zeros_like(q0)
            self._e = (z, z)
        k = torch.as_tensor((np.asarray(kin, np.float64) - self.kin_mean) / self.kin_scale, dtype=torch.float32,
                            device=self.device)
        e = self.flow(self._e[0], self._e[1], q0, q1, q2, k)
        self._e = (e, self._e[0])
        return q0 + e

    def guide_subset(self, rows: np.ndarray) -> "LatentDynamics":
        """The same model on the guides ``rows [G]`` only (their basis columns; the coefficients and
        both stages are unchanged, so those guides move exactly as before): for a smaller file, the
        other strands of a groom then follow their nearest guides (:class:`~dgh_avatar.fast.FastHairDynamics`)."""
        rows = np.asarray(rows, np.int64)
        S, V = self.canonical.shape[:2]
        mean, basis = self.restrict(torch.as_tensor(rows, device=self.device))
        return LatentDynamics(self.canonical[rows], mean.cpu().numpy(), basis.cpu().numpy(), self.qs_weights.cpu().numpy(),
                              self.pose_mean, self.pose_scale, self.kin_mean, self.kin_scale, self.flow, device=self.device)

    def to(self, device: str | torch.device) -> "LatentDynamics":
        return LatentDynamics.from_state(self.state(), device=device)

    # ------------------------------------------------------------------ files
    def state(self, half_basis: bool = False) -> dict:
        """Tensors for a file; ``half_basis`` stores the basis in float16 (half the file; read back as
        float32: a relative rounding of 2^-11 on each displacement mode)."""
        basis = self.basis.cpu().half() if half_basis else self.basis.cpu()
        st = {"canonical": torch.from_numpy(self.canonical), "mean": self.mean.cpu(), "basis": basis,
              "qs_weights": self.qs_weights.cpu(), "pose_mean": torch.from_numpy(self.pose_mean),
              "pose_scale": torch.from_numpy(self.pose_scale), "kin_mean": torch.from_numpy(self.kin_mean),
              "kin_scale": torch.from_numpy(self.kin_scale), "hidden": 0 if self.flow is None else self.flow.hidden,
              "has_fine": self.flow is not None, "states": 2 if self.flow is None else self.flow.states}
        if self.flow is not None:
            st["flow"] = {k: v.detach().cpu() for k, v in self.flow.state_dict().items()}
        return st

    @classmethod
    def from_state(cls, state: dict, device: str | torch.device = "cpu") -> "LatentDynamics":
        def a(v):
            return v.detach().cpu().float().numpy() if isinstance(v, Tensor) else np.asarray(v)

        basis = a(state["basis"])
        flow = None
        if bool(state.get("has_fine", "flow" in state)):
            flow = LatentFlow(basis.shape[0], int(state.get("hidden", 0)), int(state.get("states", 2)))
            flow.load_state_dict(state["flow"])
        return cls(a(state["canonical"]), a(state["mean"]), basis, a(state["qs_weights"]), a(state["pose_mean"]),
                   a(state["pose_scale"]), a(state["kin_mean"]), a(state["kin_scale"]), flow, device=device)
