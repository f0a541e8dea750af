"""Settings of the XPBD strand simulator (one dataclass, saved with every sequence)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np


class SimulationError(ValueError, RuntimeError):
    """The simulation cannot run (bad settings or input) or produced non-finite values.

    A ``ValueError`` (bad settings are bad values: the command lines report those as one line) and,
    as before, a ``RuntimeError``."""


def open_npz(path, error=None, what: str = "npz"):
    """``np.load`` for npz files that fails with a clear ``error`` (default :class:`SimulationError`)
    naming the file for a missing file, a plain .npy or a damaged archive."""
    import zipfile

    error = error or SimulationError
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise error(f"{path}: cannot read {what}: {e}") from e
    if not hasattr(z, "files"):
        raise error(f"{path}: not a {what} (a single .npy array, not an npz archive)")
    return z


SUBSTEP_RANGE = (8, 64)
"""Supported substeps per frame: fewer lose stiffness and collisions, more cost time for little gain."""


@dataclass
class SimConfig:
    """XPBD strand simulation settings; defaults are tuned for 30 fps head motion.

    Units: metres, seconds. Masses are per unit linear density (a vertex weighs half of its two
    segments' lengths), so the stiffness below is a material constant independent of how many
    vertices a strand has.

    fps: frame rate of :meth:`HairSimulator.step` (``simulate`` uses the motion's own fps).
    substeps: XPBD substeps per frame (Macklin et al. 2019, "small steps": many substeps with one
        constraint iteration beat many iterations). Supported range :data:`SUBSTEP_RANGE`.
    iterations: constraint iterations per substep.
    gravity: acceleration [3] (y up).
    stretch_compliance: compliance of the segment-length constraints (0 = inextensible).
    bend_stiffness: bending stiffness over linear density, EI / rho, in m^4 / s^2, realised by the shape
        constraints (see :mod:`dgh_avatar.sim.simulator` for the calibration and its limits). A single
        human hair is about 1e-3 (E ~ 4 GPa, 70 um diameter: the gravity bending length
        (EI / rho g)^(1/3) is ~5 cm). Larger = stiffer; 0 disables bending (a chain).
    shape_window: vertices per shape-matching window (>= 3; 4 spans three segments, which fixes
        bending and torsion, so curls keep their handedness).
    rotation_iterations: warm-started rotation-extraction iterations per window and substep.
    damping: air drag on world velocities, 1/s (velocity decays as exp(-damping t)).
    internal_damping: damping of each vertex's velocity relative to its parent, 1/s (damps
        bending oscillation without slowing rigid motion).
    friction: Coulomb coefficient of hair against the body (static = kinetic).
    collision_margin: hair vertices are kept this far outside the body surface (metres), about a
        hair wisp's radius.
    max_velocity: speed clamp in m/s; a guard against explosions under extreme input.
    strict_length: after each substep, restore every segment's rest length from root to tip
        (positions only: a post-stabilisation that injects no energy; the direct stretch solve leaves
        a residual of ~0.1-1 %, this removes it), so lengths hold to float precision at every frame.
    settle_frames: frames of still head used by :meth:`HairSimulator.settle`.
    settle_damping: air drag during settling (1/s; high, to reach rest quickly).
    settle_tolerance: settling stops early when 99% of the vertices moved less than this (metres) in a frame.
    """

    fps: float = 30.0
    substeps: int = 16
    iterations: int = 1
    gravity: tuple[float, float, float] = (0.0, -9.81, 0.0)
    stretch_compliance: float = 0.0
    bend_stiffness: float = 2e-3
    shape_window: int = 4
    rotation_iterations: int = 1
    damping: float = 1.2
    internal_damping: float = 6.0
    friction: float = 0.3
    collision_margin: float = 0.002
    max_velocity: float = 25.0
    strict_length: bool = True
    settle_frames: int = 200
    settle_damping: float = 8.0
    settle_tolerance: float = 1e-4
    extra: dict = field(default_factory=dict)  # free-form notes saved with the config

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        def bad(msg: str) -> None:
            raise SimulationError(f"SimConfig: {msg}")

        if not (np.isfinite(self.fps) and self.fps > 0):
            bad(f"fps must be positive, got {self.fps}")
        lo, hi = SUBSTEP_RANGE
        if not (lo <= int(self.substeps) <= hi):
            bad(f"substeps must be in [{lo}, {hi}], got {self.substeps}")
        if not (1 <= int(self.iterations) <= 32):
            bad(f"iterations must be in [1, 32], got {self.iterations}")
        g = np.asarray(self.gravity, np.float64)
        if g.shape != (3,) or not np.isfinite(g).all():
            bad(f"gravity must be 3 finite numbers, got {self.gravity}")
        for name in ("stretch_compliance", "damping", "internal_damping", "friction", "collision_margin",
                     "settle_damping", "settle_tolerance"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                bad(f"{name} must be finite and >= 0, got {v}")
        if not (np.isfinite(self.bend_stiffness) and self.bend_stiffness >= 0):
            bad(f"bend_stiffness must be finite and >= 0 (0 disables bending), got {self.bend_stiffness}")
        if not (np.isfinite(self.max_velocity) and self.max_velocity > 0):
            bad(f"max_velocity must be positive, got {self.max_velocity}")
        if not (3 <= int(self.shape_window) <= 16):
            bad(f"shape_window must be in [3, 16], got {self.shape_window}")
        if not (1 <= int(self.rotation_iterations) <= 20):
            bad(f"rotation_iterations must be in [1, 20], got {self.rotation_iterations}")
        if int(self.settle_frames) < 0:
            bad("settle_frames must be >= 0")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["gravity"] = [float(x) for x in self.gravity]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SimConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise SimulationError(f"SimConfig: unknown settings {sorted(unknown)}")
        d = dict(d)
        if "gravity" in d:
            d["gravity"] = tuple(float(x) for x in d["gravity"])
        return cls(**d)

    def replace(self, **changes) -> "SimConfig":
        return dataclasses.replace(self, **changes)
