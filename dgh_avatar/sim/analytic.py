"""Analytic test scene for the simulator: a sphere head on capsule shoulders, and simple grooms.

Small, exact and fast: the physical checks and the benchmark use it so that they do not depend on
mesh tooling. (The toy avatar of :mod:`dgh_avatar.toy` is the user-facing one.)
Frame: metres, y up, the avatar faces +z, head pivot (neck joint) at ``DEFAULT_PIVOT``.
"""
from __future__ import annotations

from typing import Literal

import numpy as np

from ..motion import DEFAULT_PIVOT
from .collider import BodyCollider

HEAD_CENTRE = np.array([0.0, 1.63, 0.0])
HEAD_RADIUS = 0.095
SHOULDER_A = np.array([-0.17, 1.40, 0.0])
SHOULDER_B = np.array([0.17, 1.40, 0.0])
SHOULDER_RADIUS = 0.07
CHEST_A = np.array([0.0, 1.40, 0.0])
CHEST_B = np.array([0.0, 1.05, 0.0])
CHEST_RADIUS = 0.14
NECK_A = np.array([0.0, 1.44, -0.01])
NECK_B = np.array([0.0, 1.56, -0.01])
NECK_RADIUS = 0.05


def sphere_sdf(p: np.ndarray, c: np.ndarray, r: float) -> np.ndarray:
    return np.linalg.norm(np.asarray(p, np.float64) - c, axis=-1) - r


def capsule_sdf(p: np.ndarray, a: np.ndarray, b: np.ndarray, r: float) -> np.ndarray:
    p = np.asarray(p, np.float64)
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1) - r


def head_sdf(p: np.ndarray) -> np.ndarray:
    """Head part, canonical frame."""
    return sphere_sdf(p, HEAD_CENTRE, HEAD_RADIUS)


def torso_sdf(p: np.ndarray) -> np.ndarray:
    """Torso part (static): shoulders, chest and neck."""
    return np.minimum.reduce([capsule_sdf(p, SHOULDER_A, SHOULDER_B, SHOULDER_RADIUS),
                              capsule_sdf(p, CHEST_A, CHEST_B, CHEST_RADIUS),
                              capsule_sdf(p, NECK_A, NECK_B, NECK_RADIUS)])


def posed_sdf(p: np.ndarray, pose=None) -> np.ndarray:
    """Exact posed body SDF: min(head part in the head frame, torso in the world)."""
    p = np.asarray(p, np.float64)
    ph = p if pose is None else pose.apply_inverse(p)
    return np.minimum(head_sdf(ph), torso_sdf(p))


def analytic_collider(voxel_size: float = 0.004, padding: float = 0.04) -> BodyCollider:
    r = HEAD_RADIUS + padding
    head_b = (HEAD_CENTRE - r, HEAD_CENTRE + r)
    torso_b = (np.array([-0.24 - padding, 0.91 - padding, -0.14 - padding]),
               np.array([0.24 + padding, 1.56 + padding, 0.14 + padding]))
    col = BodyCollider.from_sdf_functions(head_sdf, torso_sdf, head_b, torso_b, voxel_size, DEFAULT_PIVOT)
    col.padding = padding
    return col


Style = Literal["straight", "curly", "wavy", "spiky"]


def scalp_roots(num: int, seed: int = 0, min_polar_deg: float = 0.0, max_polar_deg: float = 75.0) -> np.ndarray:
    """Roots spread over the top of the head sphere (avoiding the face, +z), [num, 3]."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < num:
        v = rng.normal(size=(num * 3, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        polar = np.degrees(np.arccos(np.clip(v[:, 1], -1, 1)))
        ok = (polar >= min_polar_deg) & (polar <= max_polar_deg) & ~((v[:, 2] > 0.55) & (v[:, 1] < 0.75))
        out.extend(v[ok].tolist())
    n = np.asarray(out[:num])
    return HEAD_CENTRE + HEAD_RADIUS * n


def make_strands(num_strands: int = 100, num_vertices: int = 16, length: float = 0.25, style: Style = "straight",
                 seed: int = 0, curl_radius: float = 0.012, curl_period: float = 0.04) -> np.ndarray:
    """Canonical (gravity-free) strands [S, V, 3]: out of the scalp along the normal, bending over
    the head and down, kept 6 mm off the sphere; ``curly`` / ``wavy`` add a helix / planar wave
    around that path; ``spiky`` goes straight out along the normal."""
    rng = np.random.default_rng(seed + 1)
    roots = scalp_roots(num_strands, seed)
    V = num_vertices
    fine = 8 * V
    out = np.empty((num_strands, V, 3))
    down = np.array([0.0, -1.0, 0.0])
    for s in range(num_strands):
        r0 = roots[s]
        n = (r0 - HEAD_CENTRE) / HEAD_RADIUS
        L = length * rng.uniform(0.85, 1.15)
        ds = L / (fine - 1)
        path = [r0.copy()]
        p = r0.copy()
        for i in range(1, fine):
            u = i * ds
            if style == "spiky":
                d = n
            else:
                w = min(1.0, u / 0.06)
                d = (1 - w) * n + w * down
                d /= np.linalg.norm(d)
            p = p + d * ds
            off = p - HEAD_CENTRE
            rr = np.linalg.norm(off)
            if style != "spiky" and rr < HEAD_RADIUS + 0.006 and i > 2:
                p = HEAD_CENTRE + off / rr * (HEAD_RADIUS + 0.006)
            path.append(p.copy())
        path = np.asarray(path)
        if style in ("curly", "wavy"):
            t = np.gradient(path, axis=0)
            t /= np.linalg.norm(t, axis=1, keepdims=True)
            a = np.cross(t, [1.0, 0.0, 0.0] if abs(t[0, 0]) < 0.9 else [0.0, 0.0, 1.0])
            a /= np.linalg.norm(a, axis=1, keepdims=True)
            b = np.cross(t, a)
            arc = np.arange(fine) * ds
            ramp = np.clip(arc / 0.03, 0, 1)  # curls start a little away from the root
            ph = 2 * np.pi * arc / curl_period + rng.uniform(0, 2 * np.pi)
            if style == "curly":
                path = path + ramp[:, None] * curl_radius * (np.cos(ph)[:, None] * a + np.sin(ph)[:, None] * b)
            else:
                path = path + ramp[:, None] * curl_radius * np.sin(ph)[:, None] * a
        # resample uniformly by arc length to V vertices
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        cum = np.concatenate([[0], np.cumsum(seg)])
        uu = np.linspace(0, cum[-1], V)
        out[s] = np.stack([np.interp(uu, cum, path[:, k]) for k in range(3)], -1)
    return out.astype(np.float32)
