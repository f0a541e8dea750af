"""A pose-space linear baseline for hair deformation: per-point ridge regression on quadratic pose features.

This is the classic pose-space deformation idea of rigging (a blendshape per pose feature), fitted
in closed form to the same training sequences the Stage I models learn from. It is a reference
for the evaluation, not part of DGH: it has one weight matrix per hair point of the training
groom (so it works for that groom only, unlike the implicit models). With ``motion_history = 0``
it sees the current pose only (quasi-static, like the paper's coarse model); with K > 0 it also
sees the head's motion over the last K frames, a causal linear filter of the head motion: a
reference for how much of the hair's dynamics the head's recent motion alone explains.

Convention:
    Pose features: ``z = [R^T g, axis-angle, translation]`` (9; ``g`` = world down, so ``R^T g`` is
    gravity in the head frame), standardised with the training data's mean and spread, then
    ``phi = [1, z, z_i z_j for i <= j]`` (1 + 9 + 45 = 55), followed with ``motion_history = K``
    by the 6K values of :func:`dgh_avatar.models.fine.head_motion` (angular and linear velocity per
    frame in the head frame at t, newest first), standardised the same way, linearly. Target: the world-space displacement
    ``P^t - rigid^t`` of every hair point (``[S * V * 3]``). ``W = (Phi^T Phi + ridge * n * I')^-1
    Phi^T Y`` with ``n`` the number of training frames and ``I'`` the identity without the constant's
    entry. The sums are accumulated sequence by sequence, so memory is ``(55 + 6K) x S * V * 3``
    floats, not the data's size.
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


def motion_features(rotvecs: np.ndarray, translations: np.ndarray, frames: int) -> np.ndarray:
    """The head motion before every frame of a sequence -> ``[T, 6 * frames]`` (``[T, 0]`` for 0)."""
    from ..models.fine import head_motion

    T = len(np.asarray(rotvecs).reshape(-1, 3))
    if not frames:
        return np.zeros((T, 0))
    return np.stack([head_motion(rotvecs, translations, t, frames) for t in range(T)]).astype(np.float64)


def _quadratic(z: np.ndarray) -> np.ndarray:
    i, j = np.triu_indices(z.shape[1])
    return np.concatenate([np.ones((len(z), 1)), z, z[:, i] * z[:, j]], 1)


class PoseSpaceLinear:
    """Fit with :meth:`fit` on a :class:`~dgh_avatar.train.stage1.Stage1Data`, then :meth:`run` a sequence."""

    def __init__(self, canonical: np.ndarray, weights: np.ndarray, mean: np.ndarray, scale: np.ndarray,
                 motion_history: int = 0, motion_mean: np.ndarray | None = None, motion_scale: np.ndarray | None = None) -> None:
        self.canonical = np.asarray(canonical, np.float32)
        self.weights, self.mean, self.scale = weights, mean, scale
        self.motion_history = int(motion_history)
        self.motion_mean = np.zeros(6 * self.motion_history) if motion_mean is None else motion_mean
        self.motion_scale = np.ones(6 * self.motion_history) if motion_scale is None else motion_scale

    @staticmethod
    def _standardise(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        scale = x.std(0)
        return x.mean(0), np.where(scale > 1e-9, scale, 1.0)  # constant features (e.g. no translation) stay 0

    def features(self, rotvecs: np.ndarray, translations: np.ndarray) -> np.ndarray:
        """The regression's inputs ``phi [T, 55 + 6K]`` for a pose sequence."""
        phi = _quadratic((pose_features(rotvecs, translations) - self.mean) / self.scale)
        if not self.motion_history:
            return phi
        m = (motion_features(rotvecs, translations, self.motion_history) - self.motion_mean) / self.motion_scale
        return np.concatenate([phi, m], 1)

    @classmethod
    def fit(cls, data, ridge: float = 1e-3, motion_history: int = 0) -> "PoseSpaceLinear":
        if ridge < 0:
            raise ValueError(f"ridge must be >= 0, got {ridge}")
        if motion_history < 0:
            raise ValueError(f"motion_history must be >= 0, got {motion_history}")
        mean, scale = cls._standardise(np.concatenate([pose_features(s.rotvecs, s.translations) for s in data.sequences]))
        mm = ms = None
        if motion_history:
            mm, ms = cls._standardise(np.concatenate([motion_features(s.rotvecs, s.translations, motion_history)
                                                      for s in data.sequences]))
        shell = cls(data.canonical, np.zeros(0), mean, scale, motion_history, mm, ms)
        n_out = data.canonical.size
        gram = np.zeros((1 + 9 + 45 + 6 * motion_history,) * 2)
        cross = np.zeros((gram.shape[0], n_out))
        frames = 0
        for s in data.sequences:
            phi = shell.features(s.rotvecs, s.translations)
            disp = np.stack([(s.positions[t] - s.pose(t).apply(data.canonical)).reshape(-1) for t in range(len(s))])
            gram += phi.T @ phi
            cross += phi.T @ disp.astype(np.float64)
            frames += len(s)
        reg = np.eye(gram.shape[0]) * ridge * frames
        reg[0, 0] = 0.0  # the mean displacement is not shrunk
        # least squares, not solve: features that are constant or dependent in the data (no translation, the
        # products of a 2-D motion) leave the system singular without ridge; lstsq takes the minimum-norm fit
        shell.weights = np.linalg.lstsq(gram + reg, cross, rcond=None)[0].astype(np.float32)
        return shell

    def predict(self, rotvecs: np.ndarray, translations: np.ndarray, pivot: np.ndarray) -> np.ndarray:
        """Hair positions ``[T, S, V, 3]`` for head poses ``rotvecs / translations [T, 3]`` about ``pivot``
        (a whole sequence from its first frame: with ``motion_history`` the head is taken to stand
        still before it, as in the training data)."""
        from ..motion import HeadPose

        phi = self.features(rotvecs, translations).astype(np.float32)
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
