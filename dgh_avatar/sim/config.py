"""Settings of the XPBD strand simulator (one dataclass, saved with every sequence)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..errors import DGHError

RootMode = Literal["clamped", "pinned"]


class SimulationError(ValueError, RuntimeError, DGHError):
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


HAIR_RADIUS = 40e-6
"""Radius of a human scalp hair, metres: diameters are 50-120 um, about 80 um on average (Robbins,
"Chemical and Physical Behavior of Human Hair", 5th ed. 2012, ch. 9; Caucasian hair ~70-80 um)."""
HAIR_DENSITY = 1300.0
"""Density of hair keratin, kg/m^3 (1.3 g/cm^3, Robbins 2012)."""
HAIR_YOUNG_MODULUS = 3.5e9
"""Young's modulus of human hair, Pa (3-4 GPa in tension and bending at ~50-65% humidity; Robbins
2012, ch. 9; Wortmann & Schwan-Jonczyk 2006)."""


def hair_bend_stiffness(radius: float = HAIR_RADIUS, young_modulus: float = HAIR_YOUNG_MODULUS,
                        density: float = HAIR_DENSITY) -> float:
    """Bending stiffness over linear density ``B = E I / (rho A) = E r^2 / (4 rho)`` (m^4/s^2) of a
    solid round fibre (I = pi r^4 / 4, A = pi r^2). Human hair: ~1.1e-3 (bending length
    (B / g)^(1/3) ~ 4.8 cm: a hair held horizontally droops over a few centimetres)."""
    return float(young_modulus) * float(radius) ** 2 / (4.0 * float(density))


SUBSTEP_RANGE = (8, 64)
"""Supported substeps per frame: fewer lose stiffness and collisions, more cost time for little gain."""


@dataclass
class SimConfig:
    """XPBD strand simulation settings; defaults are human hair at 30 fps head motion.

    Units: metres, seconds. Masses are per unit linear density (a vertex weighs half of its two
    segments' lengths), so the stiffness below is a material constant independent of how many
    vertices a strand has.

    fps: frame rate of :meth:`HairSimulator.step` (``simulate`` uses the motion's own fps).
    root: ``"clamped"`` (default: the root and the next vertex follow the head, fixing the root tangent
        as a follicle does) or ``"pinned"`` (only the root follows the head: a hinge).
    substeps: XPBD substeps per frame (Macklin et al. 2019, "small steps": many substeps with one
        constraint iteration beat many iterations). Supported range :data:`SUBSTEP_RANGE`.
    iterations: constraint iterations per substep.
    gravity: acceleration [3] (y up).
    stretch_compliance: compliance of the segment-length constraints (0 = inextensible).
    bend_stiffness: bending stiffness over linear density, B = EI / (rho A), in m^4 / s^2, of the discrete
        elastica (see :mod:`dgh_avatar.sim.simulator`); default :func:`hair_bend_stiffness` of a human hair
        (radius 40 um, E = 3.5 GPa, 1.3 g/cm^3: ~1.1e-3, bending length (B / g)^(1/3) ~ 4.8 cm). A guide
        strand stands for a wisp; hairs that slide freely along each other bend like one hair (B is per
        unit mass), clumped or styled hair is stiffer (up to the wisp's hair count times). 0 disables bending.
    shape_window: vertices per rotation window (>= 3; 4 = two curvature vectors, which fixes a curl's
        orientation and handedness).
    rotation_iterations: warm-started rotation-extraction iterations per window and substep.
    damping: drag on world velocities, 1/s (velocity decays as exp(-damping t); a swinging strand's
        amplitude as exp(-damping t / 2)). Air drag on a single hair is large (Lamb's low-Reynolds drag on
        an 80 um cylinder at 0.5 m/s: ~30/s: a lone hair floats), but a guide strand is a wisp of
        thousands of hairs moving together, whose air drag per mass is ~0.05-0.5/s (a 1 cm bundle, drag
        coefficient ~1); most of the damping of a swinging groom is hair-hair friction with the
        neighbouring wisps, which is not modelled and is lumped here. Default 2/s: a damping ratio of
        ~0.15 on a 1 Hz swing (a long ponytail), i.e. two or three visible swings after a stop (chosen
        to look like hair, not measured).
    internal_damping: damping of deformation, 1/s (approximately the decay rate of bending velocities):
        each window's velocities are pulled towards its best-fit rigid velocity, which removes no
        momentum, so rigid swinging and turning are not damped. Stands for the internal friction of
        keratin and the friction between the hairs of a wisp.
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
    bend_stiffness: float = field(default_factory=hair_bend_stiffness)
    shape_window: int = 4
    rotation_iterations: int = 1
    damping: float = 2.0
    internal_damping: float = 6.0
    friction: float = 0.3
    collision_margin: float = 0.002
    max_velocity: float = 25.0
    strict_length: bool = True
    root: RootMode = "clamped"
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
        if self.root not in ("clamped", "pinned"):
            bad(f"root must be 'clamped' or 'pinned', got {self.root!r}")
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
