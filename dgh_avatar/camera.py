"""Pinhole cameras in the OpenCV / gsplat convention.

Convention:
    Camera space: x right, y down, z forward (looking along +z). ``viewmat`` is the 4x4
    world-to-camera matrix, ``K`` the 3x3 pixel intrinsics; a camera-space point ``(x, y, z)``
    lands at pixel ``(fx x / z + cx, fy y / z + cy)`` where pixel ``(i, j)`` covers
    ``[i, i+1) x [j, j+1)`` so its centre is at ``(i + 0.5, j + 0.5)``. These are the tensors
    gsplat's ``rasterization(viewmats=..., Ks=...)`` takes.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor


@dataclass
class Camera:
    viewmat: Tensor  # [4, 4] world -> camera
    K: Tensor  # [3, 3]
    width: int
    height: int
    near: float = 0.01
    far: float = 100.0

    def __post_init__(self) -> None:
        self.viewmat = torch.as_tensor(self.viewmat, dtype=torch.float32).reshape(4, 4)
        self.K = torch.as_tensor(self.K, dtype=torch.float32).reshape(3, 3)
        self.width, self.height = int(self.width), int(self.height)
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"Camera size must be positive, got {self.width}x{self.height}")

    # ------------------------------------------------------------------ constructors
    @staticmethod
    def intrinsics(width: int, height: int, fov_y_deg: float) -> Tensor:
        fy = 0.5 * height / math.tan(math.radians(fov_y_deg) / 2)
        return torch.tensor([[fy, 0, width / 2], [0, fy, height / 2], [0, 0, 1]], dtype=torch.float32)

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 1.0, 0.0), width: int = 256, height: int = 256,
                fov_y_deg: float = 40.0, near: float = 0.01, far: float = 100.0) -> "Camera":
        """Camera at ``eye`` looking at ``target``; world ``up`` appears up in the image (-y)."""
        eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
        z = target - eye
        if np.linalg.norm(z) < 1e-12:
            raise ValueError("look_at: eye and target coincide")
        z /= np.linalg.norm(z)
        x = np.cross(z, up)  # right = forward x up  (y down)
        if np.linalg.norm(x) < 1e-8:
            x = np.cross(z, np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0]))
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])  # rows: camera axes in world
        V = np.eye(4)
        V[:3, :3] = R
        V[:3, 3] = -R @ eye
        return cls(torch.from_numpy(V).float(), cls.intrinsics(width, height, fov_y_deg), width, height, near, far)

    @classmethod
    def orbit(cls, target, radius: float, azimuth_deg: float, elevation_deg: float = 0.0, **kw) -> "Camera":
        """On a sphere around ``target``; azimuth 0 looks at the avatar's face (camera on +z)."""
        az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
        t = np.asarray(target, np.float64)
        eye = t + radius * np.array([math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])
        return cls.look_at(eye, t, **kw)

    # ------------------------------------------------------------------ views
    @property
    def R(self) -> Tensor:  # [3, 3] world -> camera rotation
        return self.viewmat[:3, :3]

    @property
    def t(self) -> Tensor:  # [3]
        return self.viewmat[:3, 3]

    @property
    def position(self) -> Tensor:  # [3] camera centre in world
        return -self.R.T @ self.t

    def world_to_camera(self, points: Tensor) -> Tensor:  # [N, 3] -> [N, 3]
        return points @ self.R.T.to(points.dtype) + self.t.to(points.dtype)

    def project(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """World points [N, 3] -> (pixels [N, 2], depth z [N])."""
        pc = self.world_to_camera(torch.as_tensor(points, dtype=torch.float32))
        z = pc[:, 2]
        uv = pc[:, :2] / z.clamp_min(1e-9)[:, None] * torch.stack([self.K[0, 0], self.K[1, 1]]) + self.K[:2, 2]
        return uv, z

    def to_dict(self) -> dict:
        return {"viewmat": self.viewmat.tolist(), "K": self.K.tolist(), "width": self.width,
                "height": self.height, "near": self.near, "far": self.far}

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        return cls(torch.tensor(d["viewmat"]), torch.tensor(d["K"]), d["width"], d["height"],
                   d.get("near", 0.01), d.get("far", 100.0))

    def to_json(self) -> str:
        return json.dumps(self.to_dict())
