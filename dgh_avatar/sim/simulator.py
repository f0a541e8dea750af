"""XPBD strand simulator (Macklin et al. 2016; "small steps", Macklin et al. 2019).

Model (per strand, all substeps of a frame in one numba thread):

1. **Kinematic root.** The root and the vertex after it follow the head transform interpolated
   within the frame (slerp of the rotation, linear translation), which clamps the root tangent.
2. **Prediction** with gravity and a speed clamp (``max_velocity``).
3. **Shape (bending + torsion)**: chain shape matching (Rungjiratananon et al. 2012, made for curly
   hairstyles) as XPBD constraints. Overlapping windows of ``shape_window`` consecutive vertices
   (default 4, i.e. three segments: enough to fix curvature *and* torsion, so a curl keeps its
   handedness) are pulled towards their rest shape moved by the window's best-fit rigid motion;
   the rotation comes from Mueller et al. 2016's iteration, warm-started from the previous substep.
   Because that rotation minimises the window's misfit, the pull is the gradient of a genuine
   elastic energy (envelope theorem), which makes the model stable for any rest shape.
   *Why not rest edges in a frame transported from the root?* We built that first (discrete Bishop
   frames, and a local minimal-rotation variant): the frame's dependence on upstream positions is
   not in the constraint gradient, so the forces are not conservative, and curly strands gained
   energy (a 24-vertex curl never came to rest); straight strands were fine.
   Compliance per window ``SHAPE_CALIBRATION * (W - 2) * L^4 / bend_stiffness`` (L the mean segment
   length), which sets the order of magnitude only. Caveat (as any Gauss-Seidel PBD, e.g. Houdini
   Vellum hair): global bending of long strands converges slowly, so what you get depends on the
   solver budget. A clamped horizontal 10 cm, 24-vertex strand sags ~40x the beam-theory value at
   the default 16 substeps x 1 iteration, 0.4x at 64 x 32. Local shape (curls, waves) is held well
   at the defaults; raise ``iterations`` for stiffer-looking long hair.
   A small pull of each window's rotation towards its root-ward neighbour's
   (``TWIST_REGULARISATION``) fixes the twist of straight windows, which their shape leaves free;
   :meth:`HairSimulator.reset` fits all window rotations to the start shape, so a settled groom is
   at rest from the first substep.
4. **Stretch**: every segment length at once, one Newton step of the tridiagonal system
   ``(J W J^T + alpha) dlambda = -C`` per iteration (a direct solver, as Deul et al. 2018 do for
   rods): no Gauss-Seidel stretch residual, no root bias.
5. **Collision** with the posed body SDF (head part in the head frame, torso in the world; see
   :mod:`dgh_avatar.sim.collider`): vertices are pushed out to ``collision_margin`` along the SDF
   gradient, with Coulomb friction on the motion relative to the moving body surface.
6. **Velocities** ``(x - x_prev) / h``, internal damping (relative to the parent vertex), air drag.
7. **Length post-stabilisation** (``strict_length``): every rest length restored from root to tip
   (positions only, velocities untouched, so no energy is injected; moves stay on the free side of
   this substep's contact planes). Lengths then hold to float precision at every frame.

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
from .config import SimConfig, SimulationError, open_npz
from .kernels import fit_rotations, step_frame

SEQUENCE_FORMAT = "dgh-sequence/1"
SHAPE_CALIBRATION = 0.15
TWIST_REGULARISATION = 0.02  # pull of a window's rotation towards its root-ward neighbour's (see kernels)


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
            with open_npz(path, what="simulated sequence") as z:
                missing = [k for k in ("positions", "rotvecs", "translations", "pivot", "fps") if k not in z]
                if missing:
                    raise SimulationError(f"{path}: not a simulated sequence (missing {missing})")
                pos = z["positions"]
                r = cls(pos, z["rotvecs"], z["translations"], z["pivot"], float(z["fps"]),
                        z["settled"] if "settled" in z else None,
                        json.loads(str(z["sim_config"])) if "sim_config" in z else {},
                        float(z["seconds"]) if "seconds" in z else 0.0)
        except SimulationError:
            raise
        except (OSError, ValueError, KeyError, EOFError) as e:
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
        floor = np.maximum(seg.mean(1, keepdims=True) * 0.25, 1e-7)
        # vertex masses per unit linear density: half of each adjacent segment (floored for zero-length ones)
        mass = np.zeros((S, V))
        mass[:, :-1] += seg / 2
        mass[:, 1:] += seg / 2
        mass = np.maximum(mass, floor)
        self.inv_mass = 1.0 / mass
        self.inv_mass[:, :2] = 0.0
        # shape-matching weights: the kinematic vertices anchor the root window (x10; much more makes
        # the window's best-fit rotation ill-conditioned: slow to track and to fit)
        self.sm_mass = mass.copy()
        self.sm_mass[:, :2] = mass.max(1, keepdims=True) * 10
        self.window = int(min(self.config.shape_window, V))
        self.mean_seg = np.maximum(seg.mean(1), 1e-9)
        self.anchors = np.ascontiguousarray(pts[:, :2])
        self._alpha_cache: tuple[float, np.ndarray] | None = None
        self.x = np.empty_like(self.rest)
        self.v = np.zeros_like(self.rest)
        self.qs = np.zeros((S, V - self.window + 1, 4))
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
        if not np.isfinite(start).all():
            raise SimulationError("reset: the start positions have non-finite values")
        self.x = np.ascontiguousarray(pose.apply(start).astype(np.float64))
        self.v = np.zeros_like(self.x)
        self.qs[:] = Rotation.from_matrix(pose.rotation).as_quat(scalar_first=True)
        if self.window >= 3:
            # the windows' rotations for this (possibly deformed) start, so that it is at rest at once
            fit_rotations(self.x, self.rest, self.sm_mass, self.window, self.qs, 100,
                          np.ascontiguousarray(pose.rotation), TWIST_REGULARISATION)
        self.pose = pose

    def _alpha_shape(self, h: float) -> np.ndarray:
        """Per-strand shape compliance over h^2 (-1 disables). A window of W vertices resists bending
        like a rod of stiffness B = EI / rho when alpha = SHAPE_CALIBRATION * (W - 2) * L^4 / B
        (L the mean segment length); the constant is fitted on the small-deflection cantilever
        (see tests/test_sim.py::test_cantilever_matches_beam_theory)."""
        B = self.config.bend_stiffness
        key = (h, B)
        if self._alpha_cache is not None and self._alpha_cache[0] == key:
            return self._alpha_cache[1]
        if B <= 0 or self.window < 3:
            a = np.full(self.num_strands, -1.0)
        else:
            a = SHAPE_CALIBRATION * (self.window - 2) * self.mean_seg ** 4 / B / (h * h)
        self._alpha_cache = (key, np.ascontiguousarray(a))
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
        step_frame(self.x, self.v, self.qs, self.anchors, self.rest, self.rest_len, self.inv_mass, self.sm_mass,
                   self._alpha_shape(h), self.window, int(cfg.rotation_iterations), TWIST_REGULARISATION, Rs, Ts, h, np.asarray(cfg.gravity, np.float64),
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
        stopping early once 99% of the vertices move less than ``tolerance`` metres per frame. Stores and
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
            # robust stop: a few tips sliding on the shoulders must not keep the whole groom settling
            if np.percentile(np.linalg.norm(self.x - before, axis=-1), 99) < tol:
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
