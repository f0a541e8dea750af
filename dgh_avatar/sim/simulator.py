"""XPBD strand simulator (Macklin et al. 2016; "small steps", Macklin et al. 2019).

Model (per strand, all substeps of a frame in one numba thread):

1. **Kinematic root.** The root and the vertex after it follow the head transform interpolated
   within the frame (slerp of the rotation, linear translation), which clamps the root tangent.
2. **Prediction** with gravity and a speed clamp (``max_velocity``).
3. **Constraints**, Gauss-Seidel from root to tip:
   *stretch* ``C = |x_b - x_a| - L`` (compliance ``stretch_compliance``, default 0) and *bending*
   as a vector constraint ``C = (x_b - x_a) - F_{k-1} e_k``: edge ``k`` should equal its rest
   vector ``e_k`` expressed in the frame ``F_{k-1}`` of the previous edge, where the frames are
   carried from the head (edge 0 is rigid with it) along the strand by parallel transport
   (a discrete Bishop frame; the rest-local vectors come from the same transport on the canonical
   strand). This keeps the full rest shape, including the handedness of curls and waves, and is
   covariant under rigid motion. It is a discrete elastic rod whose twist is relaxed (the material
   frame is the twist-free Bishop frame), which is what a rod with a clamped root and a free tip
   reaches quasi-statically. Compliance per edge ``L^3 / bend_stiffness`` (bending energy
   ``EI / (2 L) |dd|^2`` with masses per unit linear density), so the result does not depend on
   the vertex count.
4. **Exact lengths and collision.** A root-to-tip pass restores every rest length exactly (the
   XPBD residual is small, so this follow-the-leader step barely biases the dynamics) and pushes
   vertices out of the posed body SDF to ``collision_margin`` along its gradient, with Coulomb
   friction on the motion relative to the (moving) body surface.
5. **Velocities** ``(x - x_prev) / h``, internal damping (relative to the parent vertex), air drag.

Everything is deterministic: no random numbers, one thread per strand, fixed operation order.
"""
from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..groom import Groom
from ..motion import DEFAULT_PIVOT, HeadMotion, HeadPose
from .collider import BodyCollider
from .config import SimConfig, SimulationError
from .kernels import step_frame

SEQUENCE_FORMAT = "dgh-sequence/1"


@dataclass
class SimResult:
    """A simulated sequence.

    positions: [T, S, V, 3] float32 world positions per frame (frame 0 = the initial state)
    rotvecs, translations: [T, 3] head pose per frame (axis-angle radians, metres), ``pivot`` [3]
    settled: [S, V, 3] float32 head-frame starting shape (the settled groom), or None
    """

    positions: np.ndarray
    rotvecs: np.ndarray
    translations: np.ndarray
    pivot: np.ndarray
    fps: float
    settled: np.ndarray | None = None
    config: dict = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def num_frames(self) -> int:
        return int(self.positions.shape[0])

    def motion(self) -> HeadMotion:
        return HeadMotion(self.rotvecs, self.translations, self.pivot, self.fps)

    def head_matrices(self) -> np.ndarray:
        """[T, 4, 4] head-part transform per frame (the torso is static: identity)."""
        return self.motion().matrices().astype(np.float32)

    def to_arrays(self) -> dict[str, np.ndarray]:
        import json

        out = {
            "format": np.asarray(SEQUENCE_FORMAT),
            "positions": np.asarray(self.positions, np.float32),
            "rotvecs": np.asarray(self.rotvecs, np.float64),
            "translations": np.asarray(self.translations, np.float64),
            "pivot": np.asarray(self.pivot, np.float64),
            "fps": np.float64(self.fps),
            "head_matrices": self.head_matrices(),
            "torso_matrices": np.tile(np.eye(4, dtype=np.float32), (self.num_frames, 1, 1)),
            "sim_config": np.asarray(json.dumps(self.config)),
            "seconds": np.float64(self.seconds),
        }
        if self.settled is not None:
            out["settled"] = np.asarray(self.settled, np.float32)
        return out

    def save(self, path: str | os.PathLike) -> None:
        """npz (uncompressed: float noise does not compress), written atomically."""
        from ..io_utils import atomic_write

        with atomic_write(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **self.to_arrays())

    @classmethod
    def load(cls, path: str | os.PathLike) -> "SimResult":
        import json

        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in ("positions", "rotvecs", "translations", "pivot", "fps") if k not in z]
                if missing:
                    raise SimulationError(f"{path}: not a simulated sequence (missing {missing})")
                pos = z["positions"]
                r = cls(pos, z["rotvecs"], z["translations"], z["pivot"], float(z["fps"]),
                        z["settled"] if "settled" in z else None,
                        json.loads(str(z["sim_config"])) if "sim_config" in z else {},
                        float(z["seconds"]) if "seconds" in z else 0.0)
        except (OSError, ValueError, KeyError) as e:
            raise SimulationError(f"{path}: cannot read sequence: {e}") from e
        if pos.ndim != 4 or pos.shape[-1] != 3 or r.rotvecs.shape != (pos.shape[0], 3):
            raise SimulationError(f"{path}: positions {list(pos.shape)} / rotvecs {list(r.rotvecs.shape)} "
                                  "do not match ([T, S, V, 3] and [T, 3])")
        return r


def _pose_rt(pose: HeadPose) -> tuple[np.ndarray, np.ndarray]:
    M = pose.matrix()
    return M[:3, :3].copy(), M[:3, 3].copy()


def substep_transforms(pose0: HeadPose, pose1: HeadPose, substeps: int) -> tuple[np.ndarray, np.ndarray]:
    """Head transforms ``x -> R x + T`` at substep boundaries 0..n: slerp of the rotation, linear
    translation and pivot. Returns ``Rs [n+1, 3, 3]``, ``Ts [n+1, 3]``."""
    a = np.linspace(0.0, 1.0, substeps + 1)
    rots = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([pose0.rotation, pose1.rotation])))(a).as_matrix()
    tr = (1 - a)[:, None] * pose0.translation + a[:, None] * pose1.translation
    pv = (1 - a)[:, None] * pose0.pivot + a[:, None] * pose1.pivot
    Ts = pv + tr - np.einsum("nij,nj->ni", rots, pv)
    return np.ascontiguousarray(rots), np.ascontiguousarray(Ts)


class HairSimulator:
    """XPBD simulation of a groom's strands driven by head poses, colliding with a body.

    groom: a :class:`Groom` with equal vertex counts (see ``Groom.resample``) or points [S, V, 3],
        the canonical (gravity-free) shape in the head's canonical frame; it is the rest shape.
    body_collider: :class:`BodyCollider` or None (no collisions).
    """

    def __init__(self, groom: Groom | np.ndarray, body_collider: BodyCollider | None = None,
                 config: SimConfig | None = None) -> None:
        self.config = config or SimConfig()
        self.config.validate()
        pts = groom.points if isinstance(groom, Groom) else np.asarray(groom)
        pts = np.asarray(pts, np.float64)
        if pts.ndim != 3 or pts.shape[2] != 3:
            raise SimulationError(f"HairSimulator needs strands [S, V, 3], got {list(pts.shape)}")
        if pts.shape[0] == 0 or pts.shape[1] < 2:
            raise SimulationError(f"HairSimulator needs at least one strand of 2+ vertices, got {list(pts.shape)}")
        if not np.isfinite(pts).all():
            raise SimulationError("HairSimulator: groom has non-finite positions")
        self.rest = np.ascontiguousarray(pts)
        self.collider = body_collider
        self.pivot = body_collider.pivot.copy() if body_collider is not None else np.asarray(DEFAULT_PIVOT, np.float64)
        S, V = pts.shape[:2]
        self.rest_len = np.linalg.norm(np.diff(pts, axis=1), axis=-1)  # [S, V-1]
        seg = self.rest_len
        floor = np.maximum(seg.mean(1, keepdims=True) * 1e-3, 1e-7)
        # vertex masses per unit linear density: half of each adjacent segment (floored for zero-length ones)
        mass = np.zeros((S, V))
        mass[:, :-1] += seg / 2
        mass[:, 1:] += seg / 2
        mass = np.maximum(mass, floor)
        self.inv_mass = 1.0 / mass
        self.inv_mass[:, :2] = 0.0
        # shape-matching weights: the kinematic vertices anchor the root window
        self.sm_mass = mass.copy()
        self.sm_mass[:, :2] = mass.max(1, keepdims=True) * 1e3
        self.window = int(min(self.config.shape_window, V))
        self.mean_seg = np.maximum(seg.mean(1), 1e-9)
        self.anchors = np.ascontiguousarray(pts[:, :2])
        self._alpha_cache: tuple[float, np.ndarray] | None = None
        self.x = np.empty_like(self.rest)
        self.v = np.zeros_like(self.rest)
        self.pose = HeadPose.identity(self.pivot)
        self.settled: np.ndarray | None = None
        self.reset()

    # ------------------------------------------------------------------ state
    @property
    def num_strands(self) -> int:
        return int(self.rest.shape[0])

    @property
    def num_vertices(self) -> int:
        return int(self.rest.shape[1])

    def points(self) -> np.ndarray:
        """Current positions [S, V, 3] float32 (world)."""
        return self.x.astype(np.float32)

    def reset(self, settled_points: np.ndarray | None = None, pose: HeadPose | None = None) -> None:
        """Start from ``settled_points`` (head frame; default: the last :meth:`settle` result, else
        the canonical groom) placed rigidly at ``pose`` (default identity), at rest."""
        pose = pose or HeadPose.identity(self.pivot)
        start = settled_points if settled_points is not None else (self.settled if self.settled is not None else self.rest)
        start = np.asarray(start, np.float64)
        if start.shape != self.rest.shape:
            raise SimulationError(f"reset: settled points {list(start.shape)} do not match the groom {list(self.rest.shape)}")
        self.x = np.ascontiguousarray(pose.apply(start).astype(np.float64))
        self.v = np.zeros_like(self.x)
        self.pose = pose

    def _alpha_bend(self, h: float) -> np.ndarray:
        B = self.config.bend_stiffness
        if self._alpha_cache is not None and self._alpha_cache[0] == (h, B):
            return self._alpha_cache[1]
        if B <= 0:
            a = np.full_like(self.rest_len, -1.0)  # disabled
        else:
            a = self.rest_len ** 3 / B / (h * h)
        self._alpha_cache = ((h, B), np.ascontiguousarray(a))
        return self._alpha_cache[1]

    # ------------------------------------------------------------------ stepping
    def step(self, pose: HeadPose, dt: float | None = None, damping: float | None = None) -> np.ndarray:
        """Advance one frame (``dt``, default ``1 / config.fps``) while the head moves from the
        previous pose to ``pose``. Returns positions [S, V, 3] float32."""
        cfg = self.config
        dt = 1.0 / cfg.fps if dt is None else float(dt)
        if not (np.isfinite(dt) and dt > 0):
            raise SimulationError(f"step: dt must be positive, got {dt}")
        n = int(cfg.substeps)
        h = dt / n
        Rs, Ts = substep_transforms(self.pose, pose, n)
        air = float(np.exp(-(cfg.damping if damping is None else damping) * h))
        internal = float(1.0 - np.exp(-cfg.internal_damping * h))
        status = np.zeros(self.num_strands, np.int32)
        cargs = self.collider.kernel_args() if self.collider is not None else (
            False, np.ones((2, 2, 2), np.float32), np.zeros(3), np.ones(3),
            False, np.ones((2, 2, 2), np.float32), np.zeros(3), np.ones(3))
        step_frame(self.x, self.v, self.anchors, self.rest_dir, self.rest_len, self.inv_mass,
                   self._alpha_bend(h), Rs, Ts, h, np.asarray(cfg.gravity, np.float64),
                   float(cfg.stretch_compliance) / (h * h), int(cfg.iterations), air, internal,
                   float(cfg.max_velocity), float(cfg.friction), float(cfg.collision_margin),
                   bool(cfg.strict_length), *cargs, status)
        if status.any():
            bad = np.nonzero(status)[0]
            raise SimulationError(f"simulation produced non-finite positions on {bad.size} strands "
                                  f"(first {bad[:5].tolist()}); check the groom and the settings")
        self.pose = pose
        return self.points()

    def settle(self, frames: int | None = None, pose: HeadPose | None = None, tolerance: float | None = None,
               progress: bool = False) -> np.ndarray:
        """Let the canonical (gravity-free) groom hang under gravity with the head still.

        Runs up to ``frames`` (default ``config.settle_frames``) with the strong ``settle_damping``,
        stopping early once no vertex moves more than ``tolerance`` metres per frame. Stores and
        returns the settled shape in the head's canonical frame [S, V, 3] float32; later
        :meth:`reset` calls start from it."""
        cfg = self.config
        frames = cfg.settle_frames if frames is None else int(frames)
        tol = cfg.settle_tolerance if tolerance is None else float(tolerance)
        pose = pose or HeadPose.identity(self.pivot)
        self.reset(self.rest, pose)
        it = range(frames)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="settle", unit="frame", leave=False)
        self.settle_frames_used = 0
        for _ in it:
            before = self.x.copy()
            self.step(pose, damping=cfg.settle_damping)
            self.settle_frames_used += 1
            if np.abs(self.x - before).max() < tol:
                break
        R, T = _pose_rt(pose)
        head_frame = (self.x - T) @ R  # R^T (x - T)
        self.settled = head_frame.astype(np.float32)
        self.reset(self.settled, pose)
        return self.settled.copy()

    def simulate(self, motion: HeadMotion, progress: bool = True, settled: np.ndarray | None = None,
                 desc: str = "simulate") -> SimResult:
        """Run a whole head motion from the settled state (``settled``, else the last :meth:`settle`,
        else the canonical groom) placed at the first pose; frame 0 is that initial state."""
        t0 = time.perf_counter()
        start = settled if settled is not None else self.settled
        self.reset(start, motion[0])
        T = len(motion)
        out = np.empty((T,) + self.rest.shape, np.float32)
        out[0] = self.points()
        dt = 1.0 / motion.fps
        it = range(1, T)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc=desc, unit="frame", leave=False)
        for t in it:
            out[t] = self.step(motion[t], dt=dt)
        cfg = dataclasses.replace(self.config, fps=float(motion.fps)).to_dict()
        return SimResult(out, motion.rotvecs.copy(), motion.translations.copy(), motion.pivot.copy(),
                         float(motion.fps), None if start is None else np.asarray(start, np.float32),
                         cfg, time.perf_counter() - t0)


def rigid_sequence(points: np.ndarray, motion: HeadMotion) -> np.ndarray:
    """The rigid baseline: head-frame ``points [S, V, 3]`` attached to the head -> [T, S, V, 3] float32."""
    p = np.asarray(points, np.float32)
    M = motion.matrices().astype(np.float32)
    return np.einsum("tij,svj->tsvi", M[:, :3, :3], p) + M[:, None, None, :3, 3]
