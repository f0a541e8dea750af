"""The fast Stage I inference model: a per-groom low-rank displacement basis with predicted coefficients.

Distilled from the coarse model (:mod:`dgh_avatar.train.distill`), it answers the same question as
the coarse model for the groom and body it was distilled on, at a cost that does not depend on the
networks: per frame a feature vector of the head pose and motion (``phi``, 55 + 6K values), its
coefficients ``c = phi W`` (``K``), and the guides' displacement ``mean + B c``.

Convention:
    ``canonical [S, V, 3]`` the guide groom (head frame at the canonical pose, metres), the teacher's
    training groom. ``basis [K, S*V*3]``, ``mean [S*V*3]``: world-space displacements (metres) of the
    canonical points from their rigidly posed positions, as the coarse model's output
    (``points + displacement``). Features (:mod:`dgh_avatar.eval.pose_space`): ``z = [R^T g,
    axis-angle, translation]`` standardised with ``pose_mean / pose_scale``, ``phi = [1, z, z_i z_j
    (i <= j)]``, then the head motion of the last ``motion_history`` frames
    (:func:`dgh_avatar.models.fine.head_motion`) standardised with ``motion_mean / motion_scale``.
    ``weights [55 + 6K, K]`` maps ``phi`` to the coefficients. Everything is float32 tensors on one
    device, so a frame is a handful of small matrix products on the CPU or the GPU.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .basis import GuideBasis

DOWN = (0.0, -1.0, 0.0)
FORMAT = "dgh-stage1-fast/1"


def pose_feature_count(motion_history: int) -> int:
    return 1 + 9 + 45 + 6 * int(motion_history)


class FastStage1(GuideBasis):
    """The distilled model (see the module docstring). Build with :meth:`from_state` (a checkpoint's
    ``state``) or from the fit of :func:`dgh_avatar.train.distill.fit_fast_model`."""

    def __init__(self, canonical: np.ndarray, mean: np.ndarray, basis: np.ndarray, weights: np.ndarray,
                 pose_mean: np.ndarray, pose_scale: np.ndarray, motion_history: int,
                 motion_mean: np.ndarray, motion_scale: np.ndarray, device: str | torch.device = "cpu"):
        self.motion_history = int(motion_history)
        S, V, _ = np.shape(canonical)
        K = int(np.shape(basis)[0])
        if np.shape(basis) != (K, S * V * 3) or np.shape(mean) != (S * V * 3,):
            raise ValueError(f"fast model: basis {np.shape(basis)} / mean {np.shape(mean)} do not match the groom [{S}, {V}, 3]")
        if np.shape(weights) != (pose_feature_count(self.motion_history), K):
            raise ValueError(f"fast model: weights {np.shape(weights)}, expected [{pose_feature_count(self.motion_history)}, {K}]")
        self.device = torch.device(device)
        t = lambda a: torch.as_tensor(np.asarray(a, np.float32), device=self.device)  # noqa: E731
        self.canonical = np.ascontiguousarray(canonical, np.float32)
        self.mean, self.basis, self.weights = t(mean), t(basis), t(weights)
        self.pose_mean, self.pose_scale = t(pose_mean), t(pose_scale)
        self.motion_mean, self.motion_scale = t(motion_mean), t(motion_scale)
        iu = np.triu_indices(9)
        self._iu = (torch.as_tensor(iu[0], device=self.device), torch.as_tensor(iu[1], device=self.device))

    def to(self, device: str | torch.device) -> "FastStage1":
        return FastStage1(**{k: (v.cpu().numpy() if isinstance(v, Tensor) else v) for k, v in self.state().items()},
                          device=device)

    # ------------------------------------------------------------------ per frame
    def features(self, rotvec: np.ndarray, translation: np.ndarray, motion: np.ndarray | None) -> Tensor:
        """``phi [F]`` float32 for one frame (``motion [6K]`` the head motion, None when K = 0)."""
        from scipy.spatial.transform import Rotation

        rv = np.asarray(rotvec, np.float64).reshape(3)
        g = Rotation.from_rotvec(rv).as_matrix().T @ np.asarray(DOWN)
        z = torch.as_tensor(np.concatenate([g, rv, np.asarray(translation, np.float64).reshape(3)]), dtype=torch.float32,
                            device=self.device)
        z = (z - self.pose_mean) / self.pose_scale
        parts = [torch.ones(1, device=self.device), z, z[self._iu[0]] * z[self._iu[1]]]
        if self.motion_history:
            if motion is None or np.size(motion) != 6 * self.motion_history:
                raise ValueError(f"the fast model needs the head motion of the last {self.motion_history} frames "
                                 f"([{6 * self.motion_history}]), got {None if motion is None else np.shape(motion)}")
            m = torch.as_tensor(np.asarray(motion, np.float32), device=self.device)
            parts.append((m - self.motion_mean) / self.motion_scale)
        return torch.cat(parts)

    def coefficients(self, phi: Tensor) -> Tensor:  # [F] -> [K]
        return phi @ self.weights

    # ------------------------------------------------------------------ files
    def state(self) -> dict:
        return {"canonical": self.canonical, "mean": self.mean, "basis": self.basis, "weights": self.weights,
                "pose_mean": self.pose_mean, "pose_scale": self.pose_scale, "motion_history": self.motion_history,
                "motion_mean": self.motion_mean, "motion_scale": self.motion_scale}

    @classmethod
    def from_state(cls, state: dict, device: str | torch.device = "cpu") -> "FastStage1":
        def a(v):
            return v.cpu().numpy() if isinstance(v, Tensor) else np.asarray(v)
        return cls(a(state["canonical"]), a(state["mean"]), a(state["basis"]), a(state["weights"]), a(state["pose_mean"]),
                   a(state["pose_scale"]), int(state["motion_history"]), a(state["motion_mean"]), a(state["motion_scale"]),
                   device=device)
