"""A pose-space linear baseline for hair deformation: per-point ridge regression on quadratic pose features.

This is the classic pose-space deformation idea of rigging (a blendshape per pose feature), fitted
in closed form to the same training sequences the Stage I models learn from. It is a reference
for the evaluation, not part of DGH: it has one weight matrix per hair point of the training
groom (so it works for that groom only, unlike the implicit models) and sees the current pose
only (quasi-static, like the coarse model).

Convention:
    Pose features: ``z = [R^T g, axis-angle, translation]`` (9; ``g`` = world down, so ``R^T g`` is
    gravity in the head frame), standardised with the training data's mean and spread, then
    ``phi = [1, z, z_i z_j for i <= j]`` (1 + 9 + 45 = 55). Target: the world-space displacement
    ``P^t - rigid^t`` of every hair point (``[S * V * 3]``). ``W = (Phi^T Phi + ridge * n * I')^-1
    Phi^T Y`` with ``n`` the number of training frames and ``I'`` the identity without the constant's
    entry. The sums are accumulated frame by frame, so memory is ``55 x S * V * 3`` floats, not the
    data's size.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

DOWN = np.array([0.0, -1.0, 0.0])


def pose_features(rotvecs: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """``rotvecs [T, 3]``, ``translations [T, 3]`` -> raw features ``z [T, 9]`` (see the module docstring)."""
    R = Rotation.from_rotvec(np.asarray(rotvecs, np.float64).reshape(-1, 3)).as_matrix()
    g_head = np.einsum("tji,j->ti", R, DOWN)
    return np.concatenate([g_head, np.asarray(rotvecs, np.float64).reshape(-1, 3),
                           np.asarray(translations, np.float64).reshape(-1, 3)], 1)


def _quadratic(z: np.ndarray) -> np.ndarray:
    i, j = np.triu_indices(z.shape[1])
    return np.concatenate([np.ones((len(z), 1)), z, z[:, i] * z[:, j]], 1)


class PoseSpaceLinear:
    """Fit with :meth:`fit` on a :class:`~dgh_avatar.train.stage1.Stage1Data`, then :meth:`run` a sequence."""

    def __init__(self, canonical: np.ndarray, weights: np.ndarray, mean: np.ndarray, scale: np.ndarray) -> None:
        self.canonical = np.asarray(canonical, np.float32)
        self.weights, self.mean, self.scale = weights, mean, scale

    @classmethod
    def fit(cls, data, ridge: float = 1e-3) -> "PoseSpaceLinear":
        if ridge < 0:
            raise ValueError(f"ridge must be >= 0, got {ridge}")
        z = np.concatenate([pose_features(s.rotvecs, s.translations) for s in data.sequences])
        mean, scale = z.mean(0), z.std(0)
        scale = np.where(scale > 1e-9, scale, 1.0)  # constant features (e.g. no translation in the data) stay 0
        n_out = data.canonical.size
        gram = np.zeros((1 + 9 + 45,) * 2)
        cross = np.zeros((gram.shape[0], n_out))
        frames = 0
        for s in data.sequences:
            phi = _quadratic((pose_features(s.rotvecs, s.translations) - mean) / scale)
            disp = np.stack([(s.positions[t] - s.pose(t).apply(data.canonical)).reshape(-1) for t in range(len(s))])
            gram += phi.T @ phi
            cross += phi.T @ disp.astype(np.float64)
            frames += len(s)
        reg = np.eye(gram.shape[0]) * ridge * frames
        reg[0, 0] = 0.0  # the mean displacement is not shrunk
        # least squares, not solve: features that are constant or dependent in the data (no translation, the
        # products of a 2-D motion) leave the system singular without ridge; lstsq takes the minimum-norm fit
        weights = np.linalg.lstsq(gram + reg, cross, rcond=None)[0].astype(np.float32)
        return cls(data.canonical, weights, mean, scale)

    def predict(self, rotvecs: np.ndarray, translations: np.ndarray, pivot: np.ndarray) -> np.ndarray:
        """Hair positions ``[T, S, V, 3]`` for head poses ``rotvecs / translations [T, 3]`` about ``pivot``."""
        from ..motion import HeadPose

        phi = _quadratic((pose_features(rotvecs, translations) - self.mean) / self.scale).astype(np.float32)
        disp = (phi @ self.weights).reshape((-1,) + self.canonical.shape)
        R = Rotation.from_rotvec(np.asarray(rotvecs, np.float64).reshape(-1, 3)).as_matrix()
        rigid = np.stack([HeadPose(R[t], translations[t], pivot).apply(self.canonical) for t in range(len(R))])
        return (rigid + disp).astype(np.float32)

    def run(self, seq) -> np.ndarray:
        """Positions ``[T, S, V, 3]`` for a :class:`~dgh_avatar.train.stage1.Sequence`'s head motion."""
        if seq.positions.shape[1:] != self.canonical.shape:
            raise ValueError(f"sequence {seq.name!r} has hair {list(seq.positions.shape[1:])}, the baseline was fitted "
                             f"to a groom of {list(self.canonical.shape)}")
        return self.predict(seq.rotvecs, seq.translations, seq.pivot)
