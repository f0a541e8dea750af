"""dgh-avatar: Dynamic Gaussian Hair (DGH) as a hair layer for 3D Gaussian Splatting avatars.

Frames and units are fixed once, here: metres, right-handed, y up, the avatar faces +z, the
head pivots about the neck joint. Cameras follow OpenCV / gsplat (see :mod:`dgh_avatar.camera`),
quaternions are wxyz, Gaussians are stored pre-activation as in Inria's 3DGS PLY
(see :mod:`dgh_avatar.gaussians`).
"""
from . import threads as _threads

_threads.configure_environment()  # before torch, numpy and numba load (see dgh_avatar.threads)

from .camera import Camera  # noqa: E402
from .gaussians import GaussianCloud, merge_layers  # noqa: E402
from .groom import Groom, GroomError  # noqa: E402
from .motion import HeadMotion, HeadPose, MotionError, random_motion  # noqa: E402
from .physics_layer import PhysicsHairLayer  # noqa: E402

_threads.configure()

__version__ = "0.1.0"

__all__ = [
    "Camera",
    "GaussianCloud",
    "Groom",
    "GroomError",
    "HeadMotion",
    "HeadPose",
    "MotionError",
    "PhysicsHairLayer",
    "merge_layers",
    "random_motion",
    "__version__",
]
