"""dgh-avatar: Dynamic Gaussian Hair (DGH) as a hair layer for 3D Gaussian Splatting avatars.

Frames and units are fixed once, here: metres, right-handed, y up, the avatar faces +z, the
head pivots about the neck joint. Cameras follow OpenCV / gsplat (see :mod:`dgh_avatar.camera`),
quaternions are wxyz, Gaussians are stored pre-activation as in Inria's 3DGS PLY
(see :mod:`dgh_avatar.gaussians`).
"""
from .camera import Camera
from .gaussians import GaussianCloud, merge_layers
from .groom import Groom, GroomError
from .motion import HeadMotion, HeadPose, MotionError, random_motion
from .physics_layer import PhysicsHairLayer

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
