"""Avatar frames: axis strings, the capture -> project similarity, input checks.

Convention:
    The project frame is metres, right-handed, **y up, the avatar faces +z** (so +x is the
    avatar's left hand). A capture in another frame comes in through :func:`canonicalize` with the
    capture's own ``up`` and ``front`` directions (axis strings ``"+x" "-x" "+y" "-y" "+z" "-z"``
    or 3-vectors, given *in the capture's coordinates*; 3DGS/COLMAP captures are often y-down:
    ``up="-y"``), a unit ``scale`` (0.01 for centimetres) and a ``translate`` added last. The map
    is a similarity ``x' = scale * R x + translate`` (:class:`FrameTransform`), and the whole
    Gaussian follows it (orientation, log-scales, SH bands; see
    :meth:`dgh_avatar.gaussians.GaussianCloud.transform`).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Sequence, Union

import numpy as np

from dgh_avatar.errors import DGHError
from dgh_avatar.gaussians import GaussianCloud

AXES = ("+x", "-x", "+y", "-y", "+z", "-z")
"""Every axis string :func:`parse_axis` takes (a bare ``x`` means ``+x``)."""
AxisSpec = Union[str, Sequence[float], np.ndarray]


class AvatarError(ValueError, DGHError):
    """Bad avatar input (empty cloud, NaN means, bad axis strings, no neck found, ...)."""


_AXIS_RE = re.compile(r"^\s*([+-]?)\s*([xyz])\s*$", re.IGNORECASE)


def parse_axis(spec: AxisSpec, name: str = "axis") -> np.ndarray:
    """``"+y"``, ``"-z"``, ``"x"`` (= ``"+x"``), a 3-vector or its text ``"0.1,0.99,0"`` -> unit
    float64 ``[3]``."""
    if isinstance(spec, str) and spec.count(",") == 2:
        try:
            spec = [float(v) for v in spec.split(",")]
        except ValueError:
            raise AvatarError(f"{name}: {spec!r} is not an axis; use one of +x -x +y -y +z -z (or x,y,z numbers)") from None
    if isinstance(spec, str):
        m = _AXIS_RE.match(spec)
        if not m:
            raise AvatarError(f"{name}: {spec!r} is not an axis; use one of +x -x +y -y +z -z (or a 3-vector)")
        v = np.zeros(3)
        v["xyz".index(m.group(2).lower())] = -1.0 if m.group(1) == "-" else 1.0
        return v
    v = np.asarray(spec, np.float64).reshape(-1)
    if v.shape != (3,) or not np.isfinite(v).all() or np.linalg.norm(v) < 1e-9:
        raise AvatarError(f"{name}: expected an axis string or a finite non-zero 3-vector, got {spec!r}")
    return v / np.linalg.norm(v)


def axis_name(v: np.ndarray, tol_deg: float = 1e-3) -> str | None:
    """The axis string of a unit vector when it is within ``tol_deg`` of a coordinate axis, else None."""
    v = np.asarray(v, np.float64)
    a = int(np.argmax(np.abs(v)))
    if abs(v[a]) >= np.cos(np.radians(tol_deg)):
        return ("+" if v[a] > 0 else "-") + "xyz"[a]
    return None


def frame_rotation(up: AxisSpec, front: AxisSpec) -> np.ndarray:
    """Rotation ``R [3, 3]`` with ``R up = +y`` and ``R front = +z`` (capture coordinates -> project).

    ``front`` is made orthogonal to ``up`` (Gram-Schmidt); parallel directions are an error."""
    u = parse_axis(up, "up")
    f = parse_axis(front, "front")
    f = f - (f @ u) * u
    if np.linalg.norm(f) < 1e-3:
        raise AvatarError(f"up {up!r} and front {front!r} are parallel; front must be a horizontal direction")
    f /= np.linalg.norm(f)
    return np.stack([np.cross(u, f), u, f])  # rows: the capture's left, up, front


@dataclass
class FrameTransform:
    """Similarity ``x' = scale * rotation @ x + translation`` (capture -> project frame)."""

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))  # [3, 3]
    scale: float = 1.0
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [3]

    def __post_init__(self) -> None:
        self.rotation = np.asarray(self.rotation, np.float64).reshape(3, 3)
        self.translation = np.asarray(self.translation, np.float64).reshape(3)
        self.scale = float(self.scale)
        if not (np.isfinite(self.rotation).all() and np.isfinite(self.translation).all() and np.isfinite(self.scale)):
            raise AvatarError("FrameTransform has non-finite values")
        if self.scale <= 0:
            raise AvatarError(f"scale must be positive, got {self.scale}")
        if not np.allclose(self.rotation @ self.rotation.T, np.eye(3), atol=1e-6) or np.linalg.det(self.rotation) < 0:
            raise AvatarError("FrameTransform.rotation is not a proper rotation")

    def matrix(self) -> np.ndarray:  # [4, 4]
        M = np.eye(4)
        M[:3, :3] = self.scale * self.rotation
        M[:3, 3] = self.translation
        return M

    def apply(self, points: np.ndarray) -> np.ndarray:  # [..., 3] -> [..., 3] float64
        return self.scale * np.asarray(points, np.float64) @ self.rotation.T + self.translation

    def inverse(self) -> "FrameTransform":
        Ri = self.rotation.T
        return FrameTransform(Ri, 1.0 / self.scale, -(Ri @ self.translation) / self.scale)

    def then(self, other: "FrameTransform") -> "FrameTransform":
        """``other`` after ``self``."""
        return FrameTransform(other.rotation @ self.rotation, other.scale * self.scale,
                              other.scale * other.rotation @ self.translation + other.translation)

    def apply_cloud(self, cloud: GaussianCloud) -> GaussianCloud:
        return cloud.transform(self.rotation, self.translation, self.scale)

    def to_dict(self) -> dict:
        return {"rotation": self.rotation.tolist(), "scale": self.scale, "translation": self.translation.tolist(),
                "matrix": self.matrix().tolist()}


def check_cloud(cloud: GaussianCloud, what: str = "avatar") -> None:
    if not isinstance(cloud, GaussianCloud):
        raise AvatarError(f"{what}: expected a GaussianCloud, got {type(cloud).__name__}")
    if len(cloud) == 0:
        raise AvatarError(f"{what}: the cloud is empty (0 Gaussians)")
    bad = cloud.nonfinite_rows()
    if len(bad):
        raise AvatarError.naming(f"{what}: {len(bad)} of {len(cloud)} Gaussians have NaN/Inf values (first rows "
                                 f"{bad[:10].tolist()})", "drop them first ({drop_nonfinite})",
                                 drop_nonfinite="read_ply(..., drop_nonfinite=True)")


def canonicalize(cloud: GaussianCloud, up: AxisSpec = "+y", front: AxisSpec = "+z", scale: float = 1.0,
                 translate: Sequence[float] | None = None) -> tuple[GaussianCloud, FrameTransform]:
    """Rotate/scale/translate a capture into the project frame (see the module docstring).

    ``up``/``front``: the capture's up and facing directions (in its own coordinates); ``scale``:
    capture units -> metres; ``translate [3]``: added after rotating and scaling. Returns the
    transformed cloud (extras kept) and the :class:`FrameTransform` applied.
    """
    check_cloud(cloud)
    T = FrameTransform(frame_rotation(up, front), scale, np.zeros(3) if translate is None else translate)
    return T.apply_cloud(cloud), T


def points_weights(cloud: GaussianCloud, min_opacity: float = 0.1, max_points: int = 200_000,
                    seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    p = cloud.means.detach().cpu().numpy().astype(np.float64)
    w = cloud.opacities().detach().cpu().numpy().astype(np.float64)
    keep = w >= min_opacity
    if keep.sum() >= 16:
        p, w = p[keep], w[keep]
    if len(p) > max_points:
        idx = np.random.default_rng(seed).choice(len(p), max_points, replace=False)
        p, w = p[idx], w[idx]
    return p, w


def unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-12)
