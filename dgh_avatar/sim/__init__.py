"""XPBD strand simulator: groom + body collider + head motion -> strand sequence.

Entry points: :class:`SimConfig` (all settings), :class:`BodyCollider` (posed body SDF from a
mesh, a :class:`~dgh_avatar.body.BodyModel`, SDF functions or an SDF grid), :class:`HairSimulator`
(``settle``, ``reset``, ``step``, ``simulate``) and :class:`SimResult` (sequence arrays, npz I/O).
The model is described in :mod:`dgh_avatar.sim.simulator`.
"""
from .collider import BodyCollider, SDFPart
from .config import SUBSTEP_RANGE, SimConfig, SimulationError
from .simulator import HairSimulator, SimResult, rigid_sequence, substep_transforms

__all__ = [
    "BodyCollider",
    "HairSimulator",
    "SDFPart",
    "SimConfig",
    "SimResult",
    "SimulationError",
    "SUBSTEP_RANGE",
    "rigid_sequence",
    "substep_transforms",
]
