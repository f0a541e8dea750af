"""dgh-avatar: Dynamic Gaussian Hair (DGH) as a hair layer for 3D Gaussian Splatting avatars.

Frames and units are fixed once, here: metres, right-handed, y up, the avatar faces +z, the
head pivots about the neck joint. Cameras follow OpenCV / gsplat (see :mod:`dgh_avatar.camera`),
quaternions are wxyz, Gaussians are stored pre-activation as in Inria's 3DGS PLY
(see :mod:`dgh_avatar.gaussians`).

The names below load their modules on first use (PEP 562): ``import dgh_avatar`` itself imports
neither torch nor numba, so ``dgh --help`` answers at once. The thread policy
(:mod:`dgh_avatar.threads`) sets its environment here, before any of those libraries loads, and is
applied to torch and numba when a name below is first used (``dgh`` applies it before running a
command).
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from . import threads as _threads

_threads.configure_environment()  # environment variables only: before torch, numpy and numba load

__version__ = "0.1.0"

_EXPORTS = {
    "Camera": ".camera",
    "GaussianCloud": ".gaussians",
    "merge_layers": ".gaussians",
    "Groom": ".groom",
    "GroomError": ".groom",
    "HeadMotion": ".motion",
    "HeadPose": ".motion",
    "MotionError": ".motion",
    "random_motion": ".motion",
    "PhysicsHairLayer": ".physics_layer",
    "HairLayer": ".layer",
    "LayeredAvatar": ".layer",
    "RigidHairLayer": ".layer",
    "load_hair_layer": ".pretrained",
    "load_demo_avatar": ".pretrained",
    "DGHError": ".errors",
}

__all__ = [*_EXPORTS, "__version__"]

if TYPE_CHECKING:
    from .camera import Camera
    from .errors import DGHError
    from .gaussians import GaussianCloud, merge_layers
    from .groom import Groom, GroomError
    from .layer import HairLayer, LayeredAvatar, RigidHairLayer
    from .motion import HeadMotion, HeadPose, MotionError, random_motion
    from .physics_layer import PhysicsHairLayer
    from .pretrained import load_demo_avatar, load_hair_layer


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name], __name__), name)
        if _threads._configured is None:  # torch and numba are loaded by now; a set_threads() call stays
            _threads.configure()
        globals()[name] = value  # later lookups skip this function
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
