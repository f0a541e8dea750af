"""Head poses and head motion sequences.

Convention:
    A head pose is a rotation ``R`` about the head pivot (the neck joint, ``pivot`` in the
    avatar's canonical frame, metres) followed by a translation ``t``: a point ``x`` on the head
    moves to ``R (x - pivot) + pivot + t``. ``R`` acts on column vectors; in files rotations are
    stored as axis-angle vectors (radians) ``[T, 3]``. The canonical pose is the identity. Angles
    named yaw / pitch / roll are rotations about +y (turn left/right), +x (nod) and +z (tilt).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.spatial.transform import Rotation, Slerp

DEFAULT_PIVOT = (0.0, 1.50, 0.0)
"""Neck joint of the toy avatar (metres)."""


class MotionError(ValueError):
    pass


@dataclass
class HeadPose:
    rotation: np.ndarray  # [3, 3]
    translation: np.ndarray  # [3]
    pivot: np.ndarray  # [3]

    def __post_init__(self) -> None:
        self.rotation = np.asarray(self.rotation, np.float64).reshape(3, 3)
        self.translation = np.asarray(self.translation, np.float64).reshape(3)
        self.pivot = np.asarray(self.pivot, np.float64).reshape(3)
        if not (np.isfinite(self.rotation).all() and np.isfinite(self.translation).all() and np.isfinite(self.pivot).all()):
            raise MotionError("HeadPose has non-finite values")
        if not np.allclose(self.rotation @ self.rotation.T, np.eye(3), atol=1e-5) or np.linalg.det(self.rotation) < 0:
            raise MotionError("HeadPose.rotation is not a proper rotation matrix")

    @classmethod
    def identity(cls, pivot=DEFAULT_PIVOT) -> "HeadPose":
        return cls(np.eye(3), np.zeros(3), pivot)

    @classmethod
    def from_euler(cls, yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0, degrees: bool = True,
                   pivot=DEFAULT_PIVOT, translation=(0.0, 0.0, 0.0)) -> "HeadPose":
        """Intrinsic yaw (y), then pitch (x), then roll (z)."""
        R = Rotation.from_euler("YXZ", [yaw, pitch, roll], degrees=degrees).as_matrix()
        return cls(R, translation, pivot)

    @property
    def rotvec(self) -> np.ndarray:
        return Rotation.from_matrix(self.rotation).as_rotvec()

    def matrix(self) -> np.ndarray:
        """4x4 homogeneous transform of head points."""
        M = np.eye(4)
        M[:3, :3] = self.rotation
        M[:3, 3] = self.pivot + self.translation - self.rotation @ self.pivot
        return M

    def apply(self, points: np.ndarray) -> np.ndarray:
        """points [..., 3] -> transformed [..., 3] (float dtype kept)."""
        p = np.asarray(points)
        out = (p.astype(np.float64) - self.pivot) @ self.rotation.T + self.pivot + self.translation
        return out.astype(p.dtype if np.issubdtype(p.dtype, np.floating) else np.float64)

    def apply_inverse(self, points: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`apply`: posed points [..., 3] -> head frame (identity pose) [..., 3]."""
        p = np.asarray(points)
        out = (p.astype(np.float64) - self.pivot - self.translation) @ self.rotation + self.pivot
        return out.astype(p.dtype if np.issubdtype(p.dtype, np.floating) else np.float64)

    def vector(self) -> np.ndarray:
        """Pose as the network input the paper calls H: axis-angle (3) + translation (3)."""
        return np.concatenate([self.rotvec, self.translation]).astype(np.float32)


@dataclass
class HeadMotion:
    rotvecs: np.ndarray  # [T, 3]
    translations: np.ndarray  # [T, 3]
    pivot: np.ndarray  # [3]
    fps: float = 30.0

    def __post_init__(self) -> None:
        self.rotvecs = np.asarray(self.rotvecs, np.float64).reshape(-1, 3)
        T = self.rotvecs.shape[0]
        if self.translations is None:
            self.translations = np.zeros((T, 3))
        self.translations = np.asarray(self.translations, np.float64).reshape(-1, 3)
        self.pivot = np.asarray(self.pivot, np.float64).reshape(3)
        if T == 0:
            raise MotionError("HeadMotion has no frames")
        if self.translations.shape[0] != T:
            raise MotionError(f"HeadMotion: {T} rotations but {self.translations.shape[0]} translations")
        if not np.isfinite(self.pivot).all():
            raise MotionError(f"HeadMotion: the pivot {self.pivot.tolist()} is not finite")
        if not (np.isfinite(self.rotvecs).all() and np.isfinite(self.translations).all()):
            bad = np.nonzero(~(np.isfinite(self.rotvecs).all(1) & np.isfinite(self.translations).all(1)))[0]
            raise MotionError(f"HeadMotion has non-finite poses at frames {bad[:10].tolist()}"
                              + (f" ({len(bad)} frames)" if len(bad) > 10 else ""))
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise MotionError(f"HeadMotion.fps must be positive, got {self.fps}")

    def __len__(self) -> int:
        return int(self.rotvecs.shape[0])

    def __getitem__(self, i: int) -> HeadPose:
        return HeadPose(Rotation.from_rotvec(self.rotvecs[i]).as_matrix(), self.translations[i], self.pivot)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    @property
    def duration(self) -> float:
        return (len(self) - 1) / self.fps

    def slice(self, start: int = 0, stop: int | None = None) -> "HeadMotion":
        """Frames ``start..stop-1`` (Python slice rules) as a new motion."""
        r = slice(start, stop)
        out = HeadMotion(self.rotvecs[r].copy(), self.translations[r].copy(), self.pivot, self.fps)
        if len(out) == 0:
            raise MotionError(f"HeadMotion.slice({start}, {stop}) of {len(self)} frames is empty")
        return out

    def rotations(self) -> np.ndarray:  # [T, 3, 3]
        return Rotation.from_rotvec(self.rotvecs).as_matrix()

    def matrices(self) -> np.ndarray:  # [T, 4, 4]
        return np.stack([p.matrix() for p in self])

    @classmethod
    def still(cls, frames: int, fps: float = 30.0, pivot=DEFAULT_PIVOT) -> "HeadMotion":
        return cls(np.zeros((frames, 3)), np.zeros((frames, 3)), pivot, fps)

    def pose_at(self, time: float) -> HeadPose:
        """Pose at a time in seconds (slerp between frames, clamped to the ends)."""
        f = np.clip(time * self.fps, 0, len(self) - 1)
        i0 = int(np.floor(f))
        i1 = min(i0 + 1, len(self) - 1)
        a = f - i0
        if i1 == i0:
            return self[i0]
        r = Slerp([0, 1], Rotation.from_rotvec(self.rotvecs[[i0, i1]]))([a])[0]
        tr = (1 - a) * self.translations[i0] + a * self.translations[i1]
        return HeadPose(r.as_matrix(), tr, self.pivot)

    def resampled(self, fps: float) -> "HeadMotion":
        """Same motion at another frame rate (slerp for rotations, linear for translations)."""
        n = int(np.floor(self.duration * fps + 1e-9)) + 1
        times = np.arange(n) / fps
        if len(self) == 1:
            return HeadMotion(np.repeat(self.rotvecs, n, 0), np.repeat(self.translations, n, 0), self.pivot, fps)
        src = np.arange(len(self)) / self.fps
        rots = Slerp(src, Rotation.from_rotvec(self.rotvecs))(np.clip(times, 0, src[-1]))
        tr = np.stack([np.interp(times, src, self.translations[:, k]) for k in range(3)], -1)
        return HeadMotion(rots.as_rotvec(), tr, self.pivot, fps)

    def angular_speed(self) -> np.ndarray:
        """Per-frame angular speed in rad/s ``[T-1]``."""
        R = Rotation.from_rotvec(self.rotvecs)
        return (R[1:] * R[:-1].inv()).magnitude() * self.fps

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike) -> None:
        """npz with ``rotvecs [T,3]``, ``translations [T,3]``, ``pivot [3]``, ``fps``; written atomically."""
        from .io_utils import atomic_write

        with atomic_write(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, rotvecs=self.rotvecs, translations=self.translations, pivot=self.pivot,
                         fps=np.float64(self.fps))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "HeadMotion":
        from .io_utils import read_npz

        path = Path(path)
        z = read_npz(path, MotionError, "head-motion npz")  # bounded memory; damaged archives named
        if "rotvecs" not in z:
            raise MotionError(f"{path}: not a head-motion npz (no 'rotvecs' array; has {sorted(z.files)})")
        rv = z["rotvecs"]
        tr = z["translations"] if "translations" in z else np.zeros_like(rv)
        pivot = z["pivot"] if "pivot" in z else np.asarray(DEFAULT_PIVOT)
        try:
            fps = float(z["fps"]) if "fps" in z else 30.0
            return cls(rv, tr, pivot, fps)
        except (MotionError, TypeError, ValueError) as e:  # TypeError: a non-scalar fps
            raise MotionError(f"{path}: {e}") from e


# ---------------------------------------------------------------------- random generator
@dataclass
class MotionRanges:
    """Human head rotation ranges (degrees) and timing of the random generator."""

    yaw: float = 70.0
    pitch_down: float = 40.0
    pitch_up: float = 30.0
    roll: float = 25.0
    key_interval: tuple[float, float] = (0.35, 1.2)  # seconds between key poses
    hold_probability: float = 0.25  # chance that a key repeats the previous one (the head stops)


def random_motion(frames: int = 100, fps: float = 30.0, seed: int = 0, ranges: MotionRanges | None = None,
                  pivot=DEFAULT_PIVOT, start_at_rest: bool = True, amplitude: float = 1.0) -> HeadMotion:
    """Random head motion as the paper's data protocol describes: key rotations within human
    ranges, joined by a C1 monotone cubic spline (PCHIP) over irregularly spaced key times, so
    that speed varies within a sequence (fast turns, slow drifts and stops, which excite inertia
    and damping). PCHIP never overshoots its keys, so poses stay inside the human ranges, and the
    head eases in and out of every turning point.

    Keys are Euler angles (yaw, pitch, roll) drawn uniformly within ``ranges * amplitude``;
    the spline is evaluated on Euler angles, which stay far from gimbal lock in these ranges.
    """
    if frames < 1:
        raise MotionError("random_motion needs at least one frame")
    rng = np.random.default_rng(seed)
    r = ranges or MotionRanges()
    duration = (frames - 1) / fps
    times = [0.0]
    while times[-1] < duration:
        times.append(times[-1] + rng.uniform(*r.key_interval))
    keys = []
    for i, _ in enumerate(times):
        if i == 0 and start_at_rest:
            keys.append(np.zeros(3))
        elif i > 0 and rng.random() < r.hold_probability:
            keys.append(keys[-1].copy())
        else:
            keys.append(np.array([
                rng.uniform(-r.yaw, r.yaw),
                rng.uniform(-r.pitch_up, r.pitch_down),
                rng.uniform(-r.roll, r.roll),
            ]) * amplitude)
    keys = np.stack(keys)
    t = np.arange(frames) / fps
    if len(times) >= 2:
        eul = PchipInterpolator(np.asarray(times), keys, axis=0)(t)
    else:
        eul = np.repeat(keys[:1], frames, 0)
    R = Rotation.from_euler("YXZ", eul, degrees=True)
    return HeadMotion(R.as_rotvec(), np.zeros((frames, 3)), pivot, fps)
