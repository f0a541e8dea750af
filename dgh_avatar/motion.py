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
from typing import Literal
from pathlib import Path

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.spatial.transform import Rotation, Slerp

from .errors import DGHError

DEFAULT_PIVOT = (0.0, 1.50, 0.0)
"""Neck joint of the toy avatar (metres)."""


class MotionError(ValueError, DGHError):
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


# ---------------------------------------------------------------------- stops, shakes and turns
MotionKind = Literal["spline", "stop_and_go", "shake_stop", "nod_stop", "slow_turn"]
MOTION_KINDS: tuple[str, ...] = ("spline", "stop_and_go", "shake_stop", "nod_stop", "slow_turn")


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 on [0, 1] (clamped outside): the shape of human
    point-to-point movements (Flash & Hogan 1985); peak speed 1.875x the mean."""
    s = np.clip(np.asarray(s, np.float64), 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s * s)


def _euler_motion(eul_deg: np.ndarray, fps: float, pivot) -> HeadMotion:
    R = Rotation.from_euler("YXZ", np.asarray(eul_deg, np.float64), degrees=True)
    return HeadMotion(R.as_rotvec(), np.zeros((len(eul_deg), 3)), pivot, fps)


def _check(frames: int, fps: float) -> None:
    if frames < 1:
        raise MotionError(f"a head motion needs at least one frame, got {frames}")
    if not (np.isfinite(fps) and fps > 0):
        raise MotionError(f"fps must be positive, got {fps}")


def nod_stop(frames: int = 90, fps: float = 30.0, angle: float = 30.0, duration: float = 0.4,
             start: float = 0.1, pivot=DEFAULT_PIVOT) -> HeadMotion:
    """Nod and stop: still for ``start`` s, pitch down by ``angle`` degrees (+x, the chin moves down)
    along a minimum-jerk profile lasting ``duration`` s, then hold still. Defaults: 30 deg in 0.4 s
    (peak 140 deg/s, a brisk human nod)."""
    _check(frames, fps)
    if not duration > 0:
        raise MotionError(f"nod_stop: duration must be positive, got {duration}")
    t = np.arange(frames) / fps
    a = angle * min_jerk((t - start) / duration)
    return _euler_motion(np.stack([0 * a, a, 0 * a], -1), fps, pivot)


def shake_stop(frames: int = 105, fps: float = 30.0, amplitude: float = 40.0, frequency: float = 2.0,
               duration: float = 2.0, start: float = 0.0, pivot=DEFAULT_PIVOT) -> HeadMotion:
    """Head shake, then still: yaw ``amplitude * sin(2 pi frequency (t - start))`` degrees for
    ``duration`` s from ``start``, then held where it ends (0 for whole cycles: an abrupt stop at peak
    speed, 2 pi f A = 500 deg/s at the defaults, 40 deg at 2 Hz for 2 s)."""
    _check(frames, fps)
    t = np.arange(frames) / fps
    u = np.clip(t - start, 0.0, duration)
    yaw = amplitude * np.sin(2 * np.pi * frequency * u)
    return _euler_motion(np.stack([yaw, 0 * yaw, 0 * yaw], -1), fps, pivot)


def slow_turn(frames: int = 120, fps: float = 30.0, angle: float = 60.0, duration: float = 2.5,
              start: float = 0.1, pivot=DEFAULT_PIVOT) -> HeadMotion:
    """A slow look to the side and stop: yaw by ``angle`` degrees along a minimum-jerk profile of
    ``duration`` s from ``start``, then hold (defaults: 60 deg in 2.5 s, peak 45 deg/s)."""
    _check(frames, fps)
    if not duration > 0:
        raise MotionError(f"slow_turn: duration must be positive, got {duration}")
    t = np.arange(frames) / fps
    a = angle * min_jerk((t - start) / duration)
    return _euler_motion(np.stack([a, 0 * a, 0 * a], -1), fps, pivot)


def stop_and_go(frames: int = 100, fps: float = 30.0, seed: int = 0, ranges: MotionRanges | None = None,
                pivot=DEFAULT_PIVOT, amplitude: float = 1.0, move: tuple[float, float] = (0.25, 0.8),
                hold: tuple[float, float] = (0.3, 1.0)) -> HeadMotion:
    """Random moves between key poses, each a minimum-jerk movement of ``move`` s (uniform), separated
    by holds of ``hold`` s: the head comes to a full stop after every move (human turns at 60-300 deg/s
    peak), which the PCHIP splines of :func:`random_motion` rarely do. Key poses are drawn within
    ``ranges * amplitude`` (Euler yaw, pitch, roll) as there; the first pose is the rest pose."""
    _check(frames, fps)
    rng = np.random.default_rng(seed)
    r = ranges or MotionRanges()
    t = np.arange(frames) / fps
    eul = np.zeros((frames, 3))
    cur = np.zeros(3)
    time = rng.uniform(*hold) * 0.5
    while time < t[-1]:
        nxt = np.array([rng.uniform(-r.yaw, r.yaw), rng.uniform(-r.pitch_up, r.pitch_down),
                        rng.uniform(-r.roll, r.roll)]) * amplitude
        d = rng.uniform(*move)
        s = min_jerk((t - time) / d)[:, None]
        after = t >= time
        eul[after] = (cur + s * (nxt - cur))[after]
        cur = nxt
        time += d + rng.uniform(*hold)
    return _euler_motion(eul, fps, pivot)


def motion_of_kind(kind: str, frames: int, fps: float = 30.0, seed: int = 0, pivot=DEFAULT_PIVOT,
                   amplitude: float = 1.0) -> HeadMotion:
    """A head motion of one kind with parameters drawn from ``seed`` within human ranges (used by the
    dataset writer to mix kinds): ``spline`` = :func:`random_motion`; ``stop_and_go``; ``shake_stop``
    (yaw, or pitch for a "yes", 15-45 deg at 1.5-3 Hz for 2-5 half cycles, then still); ``nod_stop``
    (pitch 15-40 deg, down or up, in 0.3-0.6 s); ``slow_turn`` (yaw 30-70 deg either way in 1.5-3 s).
    The stop motions start within the first quarter of the sequence and end by 70% of it. ``amplitude`` scales the angles."""
    if kind not in MOTION_KINDS:
        raise MotionError(f"unknown motion kind {kind!r}; choose from {list(MOTION_KINDS)}")
    if kind == "spline":
        return random_motion(frames, fps, seed=seed, pivot=pivot, amplitude=amplitude)
    if kind == "stop_and_go":
        return stop_and_go(frames, fps, seed=seed, pivot=pivot, amplitude=amplitude)
    _check(frames, fps)
    rng = np.random.default_rng(seed)
    dur = (frames - 1) / fps
    start = rng.uniform(0.0, dur / 4)
    room = max(0.7 * dur - start, 0.3)  # the motion ends by 70% of the sequence: the rest shows the settling
    sign = rng.choice([-1.0, 1.0])
    if kind == "shake_stop":
        f = rng.uniform(1.5, 3.0)
        half_cycles = int(min(rng.integers(2, 6), max(1, np.floor(room * 2 * f))))
        m = shake_stop(frames, fps, sign * amplitude * rng.uniform(15, 45), f, half_cycles / (2 * f), start, pivot)
        if rng.random() < 0.3:  # a "yes" shake: the same about the pitch axis
            rv = Rotation.from_rotvec(m.rotvecs).as_euler("YXZ", degrees=True)
            m = _euler_motion(rv[:, [1, 0, 2]], fps, pivot)
        return m
    if kind == "nod_stop":
        return nod_stop(frames, fps, sign * amplitude * rng.uniform(15, 40), min(rng.uniform(0.3, 0.6), room), start, pivot)
    return slow_turn(frames, fps, sign * amplitude * rng.uniform(30, 70), min(rng.uniform(1.5, 3.0), room), start, pivot)
