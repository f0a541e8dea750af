"""Real-style captures made from the toy avatar, for the avatar-estimation tests.

Real 3DGS avatars differ from the toy in ways that broke the estimates: they come y-down or z-up,
in centimetres, a bust stands on a plinth, a full-body capture has hips and legs under the chest,
and a real face has a nose and a jaw that reach below the neck joint. Each helper adds one of
those to a *canonical* (y up, faces +z, metres) cloud; :func:`capture` then moves it into a
capture frame. Known answers stay those of the toy: neck joint (0, 1.5, 0), head 0.22 m tall.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from dgh_avatar.gaussians import GaussianCloud

R_YDOWN = Rotation.from_euler("x", 180, degrees=True).as_matrix()  # y down, facing -z (COLMAP style)
R_ZUP = Rotation.from_euler("x", 90, degrees=True).as_matrix()  # z up, facing -y (Blender style)
SHIFT = np.array([0.3, -2.0, 0.5])
PLINTH_COLOR = (0.6, 0.6, 0.58)
SKIN = (0.86, 0.66, 0.54)


def splats(points: np.ndarray, size: float, color=(0.5, 0.5, 0.5), head_weight: float | None = None) -> GaussianCloud:
    """Small round Gaussians at ``points`` (opacity 0.95)."""
    n = len(points)
    ex = {} if head_weight is None else {"head_weight": np.full(n, head_weight, np.float32)}
    return GaussianCloud.from_activated(points.astype(np.float32), torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                                        np.full((n, 3), size, np.float32), np.full(n, 0.95, np.float32),
                                        colors=np.tile(np.asarray(color, np.float32), (n, 1)), extras=ex)


def _box_surface(lo, hi, n, rng) -> np.ndarray:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    ext = hi - lo
    areas = np.array([ext[1] * ext[2], ext[1] * ext[2], ext[0] * ext[2], ext[0] * ext[2], ext[0] * ext[1], ext[0] * ext[1]])
    face = rng.choice(6, n, p=areas / areas.sum())
    p = lo + rng.random((n, 3)) * ext
    ax, side = face // 2, face % 2
    p[np.arange(n), ax] = np.where(side == 1, hi[ax], lo[ax])
    return p


def _cylinder_surface(centre_xz, y0, y1, r, n, rng) -> np.ndarray:
    t = rng.uniform(0, 2 * np.pi, n)
    y = rng.uniform(y0, y1, n)
    return np.stack([centre_xz[0] + r * np.cos(t), y, centre_xz[1] + r * np.sin(t)], 1)


def _ellipsoid_surface(c, r, n, rng) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(c) + d * np.asarray(r)


def with_plinth(cloud: GaussianCloud, seed: int = 0, count: int = 6000) -> GaussianCloud:
    """A stone plinth under the bust: a foot (0.30 x 0.08 x 0.20 m) under the chest's cut at
    y = 1.05, on a wider block (0.50 x 0.25 x 0.40 m): the width profile gets a narrowing under
    the bust (the old neck finder's trap) and a base wider than the shoulders."""
    rng = np.random.default_rng(seed)
    foot = _box_surface([-0.15, 0.97, -0.10], [0.15, 1.05, 0.10], count // 3, rng)
    block = _box_surface([-0.25, 0.72, -0.20], [0.25, 0.97, 0.20], count - count // 3, rng)
    return GaussianCloud.concat([cloud, splats(np.concatenate([foot, block]), 0.006, PLINTH_COLOR, 0.0)])


def with_full_body(cloud: GaussianCloud, seed: int = 0, count: int = 12000, t_pose: bool = False) -> GaussianCloud:
    """Hips, legs and arms hanging at the sides under the toy's chest (down to the floor at
    y = 0), a 1.74 m tall person; ``t_pose``: the arms stretched out sideways at shoulder height
    instead (1.70 m from hand to hand: as wide as tall)."""
    rng = np.random.default_rng(seed)
    hips = _box_surface([-0.17, 0.85, -0.11], [0.17, 1.06, 0.11], count // 6, rng)
    legs = [_cylinder_surface((sx * 0.09, 0.0), 0.0, 0.86, 0.07, count // 4, rng) for sx in (-1, 1)]
    if t_pose:  # a cylinder along x: swap the generator's y (axis) and x
        arms = [_cylinder_surface((1.37, 0.0), 0.2, 0.85, 0.045, count // 6, rng)[:, [1, 0, 2]] * [sx, 1, 1]
                for sx in (-1, 1)]
    else:
        arms = [_cylinder_surface((sx * 0.25, 0.0), 0.80, 1.38, 0.045, count // 6, rng) for sx in (-1, 1)]
    pts = np.concatenate([hips, *legs, *arms])
    return GaussianCloud.concat([cloud, splats(pts, 0.008, (0.3, 0.3, 0.35), 0.0)])


def with_face(cloud: GaussianCloud, seed: int = 0, count: int | None = None) -> GaussianCloud:
    """A nose and a jaw/chin in front of the toy's face; the chin reaches 1.5 cm below the neck
    joint (as on a real head, whose rotation centre is level with the mouth, not the chin), where
    a height-only weight leaves it half behind. Points inside the toy body are dropped; the head
    weight extra is 1 (they belong to the skull). ``count`` defaults to the toy's splat density
    (the jaw and nose are ~5 % of the toy's surface before the points inside are dropped)."""
    from dgh_avatar.toy import toy_sdf

    count = int(0.05 * len(cloud)) if count is None else count
    rng = np.random.default_rng(seed)
    nose = _ellipsoid_surface([0.0, 1.61, 0.095], [0.015, 0.025, 0.02], count // 5, rng)
    jaw = _ellipsoid_surface([0.0, 1.535, 0.05], [0.05, 0.05, 0.045], count - count // 5, rng)
    pts = np.concatenate([nose, jaw])
    pts = pts[toy_sdf(pts) > -0.002]
    return GaussianCloud.concat([cloud, splats(pts, 0.004, SKIN, 1.0)])


def capture(cloud: GaussianCloud, R: np.ndarray, s: float) -> GaussianCloud:
    """The canonical cloud seen by a capture with rotation ``R`` and ``s`` units per metre."""
    return cloud.transform(R, t=SHIFT * s, scale=s)
