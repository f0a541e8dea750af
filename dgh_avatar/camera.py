"""Pinhole cameras in the OpenCV / gsplat convention.

Convention:
    Camera space: x right, y down, z forward (looking along +z). ``viewmat`` is the 4x4
    world-to-camera matrix, ``K`` the 3x3 pixel intrinsics; a camera-space point ``(x, y, z)``
    lands at pixel ``(fx x / z + cx, fy y / z + cy)`` where pixel ``(i, j)`` covers
    ``[i, i+1) x [j, j+1)`` so its centre is at ``(i + 0.5, j + 0.5)``. These are the tensors
    gsplat's ``rasterization(viewmats=..., Ks=...)`` takes.

    Clip planes: a Gaussian whose mean has camera-space depth ``z <= near`` or ``z >= far`` is
    culled. They are in scene units, which need not be metres (3DGS captures come in
    centimetres, millimetres or arbitrary units), so none is a fixed distance:

    - ``Camera(...)``: gsplat's ``near = 0.01``, ``far = 1e10`` (no far culling).
    - ``look_at`` / ``orbit`` without ``bounds``: ``near = 1e-3 x`` the eye-target distance,
      ``far = 1e10``.
    - with ``bounds`` (the points they frame): :func:`clip_planes` of those points, which
      brackets every one of them with a margin of one bounding-box diagonal.
    - :meth:`Camera.framing` fits an orbit camera to points (robust bounds, :func:`frame_points`)
      and sets the planes from all of them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor


FAR_NONE = 1e10  # gsplat's default far plane: effectively no far culling
NEAR_PER_DISTANCE = 1e-3  # near plane of look_at / orbit without bounds, per unit eye-target distance
CLIP_MARGIN = 1.0  # clip_planes' margin in bounding-box diagonals on either side of the points
NEAR_FLOOR = 1e-3  # clip_planes' smallest near, per bounding-box diagonal (camera inside the points)


def _finite_points(points) -> np.ndarray:  # [M, 3] float64
    if isinstance(points, torch.Tensor):
        points = points.detach().cpu().double().numpy()
    p = np.asarray(points, np.float64).reshape(-1, 3)
    return p[np.isfinite(p).all(1)]


def clip_planes(viewmat, points, margin: float = CLIP_MARGIN) -> tuple[float, float]:
    """``(near, far)`` that keep every finite point of ``points`` [N, 3] (world) between the planes.

    Convention: with ``z`` the camera-space depths of the points and ``e`` the diagonal of their
    bounding box, ``far = max(z) + margin e`` and ``near = min(z) - margin e`` clamped below at
    ``1e-3 e`` (a camera inside or right at the points keeps near > 0). The margin leaves room
    for content that moves (a sequence framed on its first frame). Points behind the camera give
    a far plane in front of it anyway (``far > near`` always). Scale-covariant: scaling the scene
    and the camera position by ``s`` scales both planes by ``s``. No points: the defaults
    ``(0.01, 1e10)``.
    """
    p = _finite_points(points)
    if len(p) == 0:
        return 0.01, FAR_NONE
    V = np.asarray(viewmat.detach().cpu().double().numpy() if isinstance(viewmat, torch.Tensor) else viewmat,
                   np.float64).reshape(4, 4)
    z = p @ V[2, :3] + V[2, 3]
    ext = float(np.linalg.norm(p.max(0) - p.min(0)))
    if ext <= 0.0:  # one point (or all equal): its distance is the only length there is
        ext = max(float(np.abs(z).max()), 1e-30)
    near = max(float(z.min()) - margin * ext, NEAR_FLOOR * ext)
    far = max(float(z.max()) + margin * ext, 2.0 * near)
    return near, far


def frame_points(points, fov_y_deg: float, aspect: float = 1.0) -> tuple[np.ndarray, float]:
    """``(target, distance)`` of an orbit camera that fits the robust bounds of ``points`` [N, 3].

    Convention: the bounds are the 1st-99th percentiles per axis (a few floaters do not shrink
    the subject); the camera at ``distance`` from the box centre sees the sphere around the box,
    enlarged by 10 %, within the vertical field of view (and the horizontal one, ``aspect`` =
    width / height, when that is narrower). Scale-covariant. No finite points: ``(0, 1.0)``; all
    points equal: a sphere of radius ``1e-3 x`` their distance from the origin (or 1e-3)."""
    m = _finite_points(points)
    if len(m) == 0:
        return np.zeros(3), 1.0
    lo, hi = np.percentile(m, 1, axis=0), np.percentile(m, 99, axis=0)
    centre = 0.5 * (lo + hi)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    if radius <= 0.0:
        radius = 1e-3 * max(float(np.linalg.norm(centre)), 1.0)
    half = math.radians(fov_y_deg) / 2
    if aspect < 1.0:  # the horizontal field of view is the narrower one
        half = math.atan(math.tan(half) * aspect)
    return centre, 1.1 * radius / math.sin(half)


@dataclass
class Camera:
    viewmat: Tensor  # [4, 4] world -> camera
    K: Tensor  # [3, 3]
    width: int
    height: int
    near: float = 0.01  # cull means with depth z <= near (scene units)
    far: float = FAR_NONE  # cull means with z >= far; the default culls nothing real (as gsplat)

    def __post_init__(self) -> None:
        self.viewmat = torch.as_tensor(self.viewmat, dtype=torch.float32).reshape(4, 4)
        self.K = torch.as_tensor(self.K, dtype=torch.float32).reshape(3, 3)
        self.width, self.height = int(self.width), int(self.height)
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"Camera size must be positive, got {self.width}x{self.height}")
        self.near, self.far = float(self.near), float(self.far)
        if not (math.isfinite(self.near) and self.near >= 0.0 and self.far > self.near):
            raise ValueError(f"Camera clip planes need 0 <= near < far, got near={self.near}, far={self.far}")

    # ------------------------------------------------------------------ constructors
    @staticmethod
    def intrinsics(width: int, height: int, fov_y_deg: float) -> Tensor:
        fy = 0.5 * height / math.tan(math.radians(fov_y_deg) / 2)
        return torch.tensor([[fy, 0, width / 2], [0, fy, height / 2], [0, 0, 1]], dtype=torch.float32)

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 1.0, 0.0), width: int = 256, height: int = 256,
                fov_y_deg: float = 40.0, near: float | None = None, far: float | None = None,
                bounds=None) -> "Camera":
        """Camera at ``eye`` looking at ``target``; world ``up`` appears up in the image (-y).

        ``near`` / ``far`` left out follow what is framed: :func:`clip_planes` of ``bounds``
        (points [N, 3], e.g. the scene's means or its box corners) when given, else
        ``near = 1e-3 x |eye - target|`` and ``far = 1e10`` (see the module docstring)."""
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
        if near is None or far is None:
            if bounds is not None:
                auto_near, auto_far = clip_planes(V, bounds)
            else:
                auto_near, auto_far = NEAR_PER_DISTANCE * float(np.linalg.norm(target - eye)), FAR_NONE
            near = auto_near if near is None else near
            far = auto_far if far is None else far
        return cls(torch.from_numpy(V).float(), cls.intrinsics(width, height, fov_y_deg), width, height,
                   float(near), float(far))

    @classmethod
    def orbit(cls, target, radius: float, azimuth_deg: float, elevation_deg: float = 0.0, **kw) -> "Camera":
        """On a sphere around ``target``; azimuth 0 looks at the avatar's face (camera on +z)."""
        az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
        t = np.asarray(target, np.float64)
        eye = t + radius * np.array([math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])
        return cls.look_at(eye, t, **kw)

    @classmethod
    def framing(cls, points, width: int = 256, height: int = 256, fov_y_deg: float = 40.0,
                azimuth_deg: float = 0.0, elevation_deg: float = 0.0, target=None, distance: float | None = None,
                near: float | None = None, far: float | None = None) -> "Camera":
        """An orbit camera that frames ``points`` [N, 3] (:func:`frame_points`; ``target`` /
        ``distance`` override it) with the clip planes of all of them (:func:`clip_planes`;
        ``near`` / ``far`` override them). The same view of a scene in any units."""
        t, d = frame_points(points, fov_y_deg, width / height)
        t = t if target is None else np.asarray(target, np.float64)
        d = d if distance is None else float(distance)
        return cls.orbit(t, d, azimuth_deg, elevation_deg, width=width, height=height, fov_y_deg=fov_y_deg,
                         near=near, far=far, bounds=points)

    def with_clip(self, near: float | None = None, far: float | None = None) -> "Camera":
        """A copy with other clip planes (``None`` keeps the current one)."""
        near = self.near if near is None else float(near)
        far = self.far if far is None else float(far)
        if not (0.0 < near < far):
            raise ValueError(f"Camera: need 0 < near < far, got near={near}, far={far}")
        return replace(self, viewmat=self.viewmat.clone(), K=self.K.clone(), near=near, far=far)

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
                   d.get("near", 0.01), d.get("far", FAR_NONE))
