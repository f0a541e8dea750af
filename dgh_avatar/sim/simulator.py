"""XPBD strand simulator (Macklin et al. 2016; "small steps", Macklin et al. 2019).

Model (per strand, all substeps of a frame in one numba thread):

1. **Kinematic root.** The root and the vertex after it follow the head transform interpolated
   within the frame (slerp of the rotation, linear translation), which clamps the root tangent
   (``root="clamped"``, a follicle); with ``root="pinned"`` only the root does (a hinge).
2. **Prediction** with gravity and a speed clamp (``max_velocity``).
3. **Stretch**: every segment length at once, one Newton step of the tridiagonal system (a direct
   solve, as Deul et al. 2018 do for rods), the corrections along the segment directions at the start
   of the substep (SHAKE, Ryckaert et al. 1977). PBD's projection along the current directions is
   implicit Euler on the constraint forces: it damped a swinging strand at ~omega^2 h (a 5 cm pendulum
   lost 60% of its energy per second at 16 substeps); SHAKE's keeps it within ~2%.
4. **Bending (discrete elastica)**: curvature vectors ``D x_i = e_i / l_i - e_{i-1} / l_{i-1}`` (the
   change of unit tangent; ``|D x|^2 / lbar^2`` is the squared curvature of an inextensible strand),
   energy ``sum_i B |D x_i - Q_i kappa0_i|^2 / (2 lbar_i)`` with ``B = bend_stiffness = EI / (rho A)``:
   the Euler-Bernoulli / elastica energy, no fitted constant. ``kappa0`` is the rest curvature (head
   frame) turned by the rotation ``Q`` of the curvature windows around vertex i (``shape_window - 2``
   curvature vectors per window, Mueller et al. 2016's rotation extraction, warm-started): the rotation
   that minimises the window's energy, so the force at fixed rotations is its exact gradient (envelope
   theorem), and curls keep their shape and handedness. Straight strands need no rotations (skipped).
   One Newton step of ``(M + h^2 K) dx = -(h^2 grad E + J^T lambda)`` per iteration, ``K = D^T diag(B /
   lbar) D`` constant (pentadiagonal, factored once per frame): a direct solve along the strand, so
   global bending converges in one step. (The Gauss-Seidel chain shape matching used before sagged
   ~10-40x the beam value on short or long strands at 16 substeps.) The stretch block runs before it
   (so a static strand settles at its exact equilibrium: clamped cantilevers are within 3% of
   Euler-Bernoulli measured from the middle of the kinematic root segment, 9% short of it from the root
   at 24 vertices) and again after it (with PBD directions), so that the velocities see consistent
   lengths. A rigidly moving strand feels no bending force (D x is invariant).
5. **Collision** with the posed body SDF (head part in the head frame, torso in the world; see
   :mod:`dgh_avatar.sim.collider`): vertices are pushed out to ``collision_margin`` along the SDF
   gradient, with Coulomb friction on the motion relative to the moving body surface.
6. **Velocities** ``(x - x_prev) / h``; internal damping pulls each shape window's velocities towards
   the window's best-fit rigid velocity (so deformation is damped, a rigid swing or turn is not);
   air drag ``exp(-damping h)`` on world velocities (a pendulum's amplitude then decays as
   ``exp(-damping t / 2)``, checked in tests/test_sim_physics.py).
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
        self.mass = np.ascontiguousarray(np.maximum(mass, floor))
        self.num_fixed = 1 if self.config.root == "pinned" else min(2, V)
        self.inv_mass = 1.0 / self.mass
        self.inv_mass[:, :self.num_fixed] = 0.0
        self.window = int(min(self.config.shape_window, V))
        self.mean_seg = np.maximum(seg.mean(1), 1e-9)
        self.anchors = np.ascontiguousarray(pts[:, :2])
        # discrete curvature D x_i = e_i / l_i - e_{i-1} / l_{i-1}: rest lengths floored like the masses
        # (zero-length segments), per-vertex length lbar_i (mean of the adjacent segments)
        seg_f = np.maximum(seg, floor)
        self.inv_len = np.ascontiguousarray(1.0 / seg_f)
        self.seg_mid = np.ones((S, V))
        self.seg_mid[:, 1:-1] = 0.5 * (seg_f[:, :-1] + seg_f[:, 1:])
        edges = np.diff(pts, axis=1) * self.inv_len[..., None]  # [S, V-1, 3] rest tangents (unit or shorter)
        self.kappa0 = np.zeros((S, V, 3))
        self.kappa0[:, 1:-1] = edges[:, 1:] - edges[:, :-1]
        # strands whose rest curvature is numerically zero skip the window rotations (they are not needed)
        self.curvature_rest = np.ascontiguousarray(np.abs(self.kappa0).max((1, 2)) > 1e-7, dtype=np.float64)
        self.curvature_rest = np.where(self.curvature_rest > 0, 1.0, 0.0)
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
            fit_rotations(self.x, self.inv_len, self.seg_mid, self.kappa0, self.window, self.qs, 100,
                          np.ascontiguousarray(pose.rotation), TWIST_REGULARISATION)
        self.pose = pose

    def _bend_weight(self, h: float) -> np.ndarray:
        """Per-strand ``B h^2`` (XPBD's inverse compliance scale; -1 disables bending)."""
        B = float(self.config.bend_stiffness)
        return np.full(self.num_strands, B * h * h if B > 0 else -1.0)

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
        # each free vertex is in up to W windows, each pass removing a share of its deformation velocity
        internal = float(1.0 - np.exp(-cfg.internal_damping * h / max(self.window, 1)))
        status = np.zeros(self.num_strands, np.int32)
        cargs = self.collider.kernel_args() if self.collider is not None else (
            False, np.ones((2, 2, 2), np.float32), np.zeros(3), np.ones(3),
            False, np.ones((2, 2, 2), np.float32), np.zeros(3), np.ones(3))
        step_frame(self.x, self.v, self.qs, self.anchors, self.num_fixed, self.rest, self.rest_len,
                   self.inv_len, self.seg_mid, self.inv_mass, self.mass, self._bend_weight(h), self.kappa0,
                   self.curvature_rest, self.window, int(cfg.rotation_iterations), TWIST_REGULARISATION,
                   Rs, Ts, h, np.asarray(cfg.gravity, np.float64),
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
