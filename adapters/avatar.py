"""Avatar adapters: any 3DGS avatar -> dgh-avatar's canonical frame, head pivot, head weights,
signed distance volume and collider, baked-hair removal and groom fitting.

Convention:
    The project frame is metres, right-handed, **y up, the avatar faces +z** (so +x is the
    avatar's left hand), head pivot = neck joint (:data:`dgh_avatar.motion.DEFAULT_PIVOT` for the
    toy avatar). A capture in another frame comes in through :func:`canonicalize` with the
    capture's own ``up`` and ``front`` directions (axis strings ``"+y" "-y" "+z" ...`` or 3-vectors,
    given *in the capture's coordinates*; 3DGS/COLMAP captures are often y-down: ``up="-y"``),
    a unit ``scale`` (0.01 for centimetres) and a ``translate`` added last. The canonicalising map
    is a similarity ``x' = scale * R x + translate`` (:class:`FrameTransform`), and the whole
    Gaussian follows it (orientation, log-scales, SH bands; see
    :meth:`dgh_avatar.gaussians.GaussianCloud.transform`).

    Estimates (:func:`estimate_frame`, :func:`find_head_pivot`, :func:`estimate_scale`) are
    heuristics for upper-body avatars; every one can be overridden, and :func:`prepare_avatar`
    reports what was estimated and what was given.

    Signed distance volumes are float32 ``[Rx, Ry, Rz]`` on a :class:`dgh_avatar.volume.Grid`
    (values at voxel centres, first axis x), metres, **negative inside**, built from the Gaussians
    alone (no mesh), see :func:`voxelize`.

Every problem with the input raises :class:`AvatarError` (a ``ValueError``) saying what is wrong
(and naming the file when there is one).
"""
from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, NamedTuple, Sequence, Union

import numba
import numpy as np

from dgh_avatar.gaussians import GaussianCloud
from dgh_avatar.groom import Groom
from dgh_avatar.motion import DEFAULT_PIVOT
from dgh_avatar.volume import Grid, sample_trilinear

__all__ = [
    "AvatarError",
    "FrameEstimate",
    "FrameTransform",
    "GroomFit",
    "PreparedAvatar",
    "VoxelizeSettings",
    "avatar_collider",
    "canonicalize",
    "crop_upper_body",
    "estimate_frame",
    "estimate_scale",
    "find_head_pivot",
    "fit_groom_to_head",
    "head_weights",
    "parse_axis",
    "prepare_avatar",
    "remove_baked_hair",
    "splat_density",
    "splat_density_reference",
    "voxelize",
    "with_head_weights",
]

HEAD_WEIGHT_KEY = "head_weight"  # == dgh_avatar.layer.HEAD_WEIGHT_KEY (not imported: layer pulls in torch models)
TYPICAL_HEAD_HEIGHT = 0.22
"""Neck joint to crown of an adult head, metres (the toy avatar: 1.72 - 1.50). Used only to guess units."""
HEAD_HEIGHT_RANGE = (0.12, 0.40)
"""Neck-to-crown heights (metres) accepted as already metric by :func:`estimate_scale`."""

AxisSpec = Union[str, Sequence[float], np.ndarray]
CloudOrPath = Union[GaussianCloud, str, os.PathLike]


class AvatarError(ValueError):
    """Bad avatar input (empty cloud, NaN means, bad axis strings, no neck found, ...)."""


# ====================================================================== frames
_AXIS_RE = re.compile(r"^\s*([+-]?)\s*([xyz])\s*$", re.IGNORECASE)


def parse_axis(spec: AxisSpec, name: str = "axis") -> np.ndarray:
    """``"+y"``, ``"-z"``, ``"x"`` (= ``"+x"``) or a 3-vector -> unit float64 ``[3]``."""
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


def _check_cloud(cloud: GaussianCloud, what: str = "avatar") -> None:
    if not isinstance(cloud, GaussianCloud):
        raise AvatarError(f"{what}: expected a GaussianCloud, got {type(cloud).__name__}")
    if len(cloud) == 0:
        raise AvatarError(f"{what}: the cloud is empty (0 Gaussians)")
    bad = cloud.nonfinite_rows()
    if len(bad):
        raise AvatarError(f"{what}: {len(bad)} of {len(cloud)} Gaussians have NaN/Inf values (first rows "
                          f"{bad[:10].tolist()}); drop them first (read_ply(..., drop_nonfinite=True))")


def canonicalize(cloud: GaussianCloud, up: AxisSpec = "+y", front: AxisSpec = "+z", scale: float = 1.0,
                 translate: Sequence[float] | None = None) -> tuple[GaussianCloud, FrameTransform]:
    """Rotate/scale/translate a capture into the project frame (see the module docstring).

    ``up``/``front``: the capture's up and facing directions (in its own coordinates); ``scale``:
    capture units -> metres; ``translate [3]``: added after rotating and scaling. Returns the
    transformed cloud (extras kept) and the :class:`FrameTransform` applied.
    """
    _check_cloud(cloud)
    T = FrameTransform(frame_rotation(up, front), scale, np.zeros(3) if translate is None else translate)
    return T.apply_cloud(cloud), T


class FrameEstimate(NamedTuple):
    up: np.ndarray  # [3] unit, capture coordinates
    front: np.ndarray  # [3] unit, orthogonal to up
    up_axis: str | None  # "+y" etc. when snapped to a coordinate axis
    front_axis: str | None
    confidence: dict  # {"up": 0..1, "front": 0..1, "up_sign": 0..1, "front_sign": 0..1}


def _points_weights(cloud: GaussianCloud, min_opacity: float = 0.1, max_points: int = 200_000,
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


def _snap(v: np.ndarray, tol_deg: float) -> tuple[np.ndarray, str | None]:
    a = int(np.argmax(np.abs(v)))
    if abs(v[a]) >= np.cos(np.radians(tol_deg)):
        s = np.zeros(3)
        s[a] = np.sign(v[a])
        return s, axis_name(s)
    return v, None


def estimate_frame(cloud: GaussianCloud, snap_degrees: float = 5.0, slab: float = 0.2,
                   seed: int = 0) -> FrameEstimate:
    """Guess the capture's up and front directions from the splat distribution.

    Method (for upper-body / bust avatars):

    1. opacity-weighted PCA of the means (Gaussians with opacity >= 0.1): the axis of largest
       variance is the body's height (up to sign), the second the shoulders' left-right axis, the
       third the front-back depth axis; ``confidence["up"]`` / ``["front"]`` are the relative
       eigenvalue gaps ``1 - l1/l0`` and ``1 - l2/l1`` (0: the axes are interchangeable);
    2. up's sign: the head end is the narrower end: the RMS distance from the long axis in the
       top ``slab`` (20 %) of the height is compared with the bottom one; ``confidence["up_sign"]``
       = ``1 - narrow/wide``;
    3. front's sign: the head sits forward of the body's centre along the depth axis (face, chin,
       forward head carriage); ``confidence["front_sign"]`` = ``|offset| / depth RMS`` clipped at 1
       (small: the sign is a guess, pass ``front=`` explicitly);
    4. directions within ``snap_degrees`` of a coordinate axis are snapped to it (captures are
       usually axis-aligned, y-down or z-up) and named in ``up_axis`` / ``front_axis``.
    """
    _check_cloud(cloud)
    p, w = _points_weights(cloud, seed=seed)
    if len(p) < 10:
        raise AvatarError(f"estimate_frame needs at least 10 Gaussians, got {len(p)}")
    c = (w[:, None] * p).sum(0) / w.sum()
    q = p - c
    cov = (w[:, None, None] * q[:, :, None] * q[:, None, :]).sum(0) / w.sum()
    lam, vec = np.linalg.eigh(cov)
    lam, vec = lam[::-1], vec[:, ::-1]
    if lam[0] <= 1e-18:
        raise AvatarError("estimate_frame: the Gaussians' means are all (nearly) at one point")
    up, side, depth = vec[:, 0], vec[:, 1], vec[:, 2]
    t = q @ up
    lo_q, hi_q = np.quantile(t, [slab, 1 - slab])
    perp = q - t[:, None] * up

    def rms(mask):
        if mask.sum() < 3:
            return np.inf
        pm = perp[mask] - np.average(perp[mask], axis=0, weights=w[mask])
        return float(np.sqrt(np.average((pm ** 2).sum(1), weights=w[mask])))

    top, bottom = rms(t >= hi_q), rms(t <= lo_q)
    if top > bottom:
        up = -up
        t = -t
        top, bottom = bottom, top
    head = t >= np.quantile(t, 1 - slab)
    d = q @ depth
    offset = float(np.average(d[head], weights=w[head]) - np.average(d, weights=w))
    if offset < 0:
        depth = -depth
    depth_rms = float(np.sqrt(max(lam[2], 1e-30)))
    conf = {"up": float(1 - lam[1] / lam[0]), "front": float(1 - lam[2] / max(lam[1], 1e-30)),
            "up_sign": float(1 - top / bottom) if np.isfinite(bottom) and bottom > 0 else 0.0,
            "front_sign": float(min(abs(offset) / depth_rms, 1.0))}
    up_s, up_name = _snap(up, snap_degrees)
    fr = depth - (depth @ up_s) * up_s
    fr /= max(np.linalg.norm(fr), 1e-12)
    fr_s, fr_name = _snap(fr, snap_degrees)
    if fr_name is not None and abs(fr_s @ up_s) > 1e-9:  # snapped onto the up axis: keep it unsnapped
        fr_s, fr_name = fr, None
    return FrameEstimate(up_s, fr_s, up_name, fr_name, conf)


# ====================================================================== head pivot, crop, weights
def _width_profile(p: np.ndarray, bins: int, min_count: int):
    y = p[:, 1]
    edges = np.linspace(y.min(), y.max(), bins + 1)
    idx = np.clip(np.searchsorted(edges, y, side="right") - 1, 0, bins - 1)
    order = np.argsort(idx, kind="stable")
    counts = np.bincount(idx, minlength=bins)
    starts = np.concatenate([[0], np.cumsum(counts)])
    width = np.full(bins, np.nan)
    for b in range(bins):
        if counts[b] >= min_count:
            xs = p[order[starts[b]:starts[b + 1]], 0]
            lo, hi = np.quantile(xs, [0.02, 0.98])
            width[b] = hi - lo
    return edges, idx, width


def _find_pivot_points(p: np.ndarray, bins: int = 120, shoulder_ratio: float = 0.7,
                       plateau: float = 0.1) -> tuple[np.ndarray, dict]:
    """Neck joint from canonical (y-up) points; see :func:`find_head_pivot`."""
    if len(p) < 50:
        raise AvatarError(f"find_head_pivot needs at least 50 Gaussians, got {len(p)}")
    edges, idx, width = _width_profile(p, bins, max(5, len(p) // (bins * 20)))
    valid = np.isfinite(width)
    if valid.sum() < 10:
        raise AvatarError("find_head_pivot: too few populated height slices; pass pivot=(x, y, z)")
    wmax = np.nanmax(width)
    wide = np.nonzero(valid & (width > shoulder_ratio * wmax))[0]
    s = int(wide.max())  # highest slice as wide as the shoulders
    above = np.arange(s + 1, bins)
    above = above[valid[above]]
    if len(above) < 4:
        raise AvatarError("find_head_pivot: nothing narrow above the widest part (no head found); "
                          "check up/front or pass pivot=(x, y, z)")
    # walk up from the shoulders while the width stays near its running minimum (shoulder slope,
    # then the neck); the head is the widest slice above that, the neck the narrowest in between
    tol = 0.02 * wmax
    k, run_min = 0, width[above[0]]
    while k + 1 < len(above) and width[above[k + 1]] <= run_min + tol:
        k += 1
        run_min = min(run_min, width[above[k]])
    rest = above[k + 1:]
    if len(rest) == 0:
        raise AvatarError("find_head_pivot: the avatar only narrows towards the top (no head above a neck); "
                          "check up/front or pass pivot=(x, y, z)")
    hm = int(rest[np.argmax(width[rest])])
    between = above[above < hm]
    if len(between) == 0:
        raise AvatarError("find_head_pivot: no neck between the shoulders and the head; pass pivot=(x, y, z)")
    wmin = float(width[between].min())
    whead = float(width[hm])
    if wmin > 0.95 * whead:
        raise AvatarError(f"find_head_pivot: no narrowing under the head (neck {wmin:.4g} vs head {whead:.4g} wide); "
                          "pass pivot=(x, y, z)")
    neck = between[width[between] <= wmin + plateau * (whead - wmin)]
    yb = 0.5 * (edges[neck] + edges[neck + 1])
    y = float(np.median(yb))
    sel = np.isin(idx, neck)
    x = float(np.median(p[sel, 0]))
    zlo, zhi = np.quantile(p[sel, 2], [0.02, 0.98])
    info = {"neck_width": wmin, "head_width": whead, "shoulder_width": float(wmax),
            "neck_slices": [float(yb.min()), float(yb.max())], "crown": float(p[:, 1].max())}
    return np.array([x, y, 0.5 * (zlo + zhi)]), info


def find_head_pivot(cloud: GaussianCloud, pivot: Sequence[float] | None = None, bins: int = 120,
                    return_info: bool = False):
    """The neck joint (head pivot) of a canonical (y up, faces +z) upper-body cloud.

    An explicit ``pivot`` is checked and returned unchanged. Otherwise: the left-right width
    (2..98 % quantiles of x) of ``bins`` horizontal slices; the shoulders are the highest slice at
    least 70 % as wide as the widest one, the head the widest slice above them, and the neck the
    narrowest slices in between (all slices within 10 % of the head-neck width difference from the
    minimum: the neck is a plateau). The pivot is the median height of those slices, the median x
    and the middle of the depth range there. Raises :class:`AvatarError` when the profile has no
    head above a neck (then pass ``pivot``). ``return_info`` also returns the widths found.
    """
    if pivot is not None:
        pv = np.asarray(pivot, np.float64).reshape(-1)
        if pv.shape != (3,) or not np.isfinite(pv).all():
            raise AvatarError(f"pivot must be 3 finite numbers, got {pivot!r}")
        return (pv, {"given": True}) if return_info else pv
    _check_cloud(cloud)
    p, _ = _points_weights(cloud)
    pv, info = _find_pivot_points(p, bins)
    return (pv, info) if return_info else pv


def estimate_scale(cloud: GaussianCloud, pivot: Sequence[float]) -> tuple[float, str]:
    """Capture units -> metres from the head's height (neck pivot to crown) of a y-up cloud.

    Already metric when that height is in :data:`HEAD_HEIGHT_RANGE`; else centimetres or
    millimetres when those put it in range; else the scale that makes it
    :data:`TYPICAL_HEAD_HEIGHT`. Returns ``(scale, how)``."""
    p, _ = _points_weights(cloud)
    hh = float(np.quantile(p[:, 1], 0.999) - float(np.asarray(pivot)[1]))
    if not hh > 0:
        raise AvatarError(f"estimate_scale: the pivot is above the top of the avatar (head height {hh:.4g})")
    for s, how in ((1.0, "metres"), (0.01, "centimetres"), (0.001, "millimetres")):
        if HEAD_HEIGHT_RANGE[0] <= hh * s <= HEAD_HEIGHT_RANGE[1]:
            return s, how
    return TYPICAL_HEAD_HEIGHT / hh, f"head height {hh:.4g} normalised to {TYPICAL_HEAD_HEIGHT} m"


def crop_upper_body(cloud: GaussianCloud, pivot: Sequence[float], below: float = 0.5,
                    radius: float | None = None) -> GaussianCloud:
    """Keep the Gaussians at most ``below`` metres under the pivot (canonical frame) and, with
    ``radius``, at most that far horizontally from the vertical axis through the pivot."""
    _check_cloud(cloud)
    pv = np.asarray(pivot, np.float64)
    m = cloud.means.detach().cpu().numpy()
    keep = m[:, 1] >= pv[1] - below
    if radius is not None:
        keep &= np.hypot(m[:, 0] - pv[0], m[:, 2] - pv[2]) <= radius
    if not keep.any():
        raise AvatarError(f"crop_upper_body: no Gaussian within {below} m below the pivot {pv.tolist()}")
    return cloud.select(keep)


def head_weights(cloud: GaussianCloud, pivot: Sequence[float], blend: float = 0.10,
                 lift: float = -0.01) -> np.ndarray:
    """Head skinning weight per Gaussian, float32 ``[N]``: 0 below the neck band, 1 above, a C1
    smoothstep in height over the band ``[pivot_y + lift - blend/2, pivot_y + lift + blend/2]``
    (defaults: 6 cm under to 4 cm over the pivot, as the toy body). Monotone in y."""
    if blend <= 0:
        raise AvatarError(f"blend must be positive, got {blend}")
    y = cloud.means.detach().cpu().numpy()[:, 1].astype(np.float64)
    u = np.clip((y - (float(pivot[1]) + lift - 0.5 * blend)) / blend, 0.0, 1.0)
    return (u * u * (3 - 2 * u)).astype(np.float32)


def with_head_weights(cloud: GaussianCloud, pivot: Sequence[float], blend: float = 0.10,
                      lift: float = -0.01) -> GaussianCloud:
    """The cloud with ``extras["head_weight"]`` from :func:`head_weights` (what LayeredAvatar skins by)."""
    ex = dict(cloud.extras)
    ex[HEAD_WEIGHT_KEY] = head_weights(cloud, pivot, blend, lift)
    return GaussianCloud(cloud.means, cloud.quats, cloud.log_scales, cloud.logit_opacities, cloud.sh, ex,
                         cloud.normals)


# ====================================================================== voxelize
@dataclass
class VoxelizeSettings:
    """How Gaussians become occupancy (see :func:`voxelize`).

    threshold: occupied where the summed opacity-weighted Gaussian footprints reach it (0.5: a
        point is covered when the splats there would stop half of the light).
    smoothing: the footprints are blurred by a Gaussian of ``smoothing * voxel`` std, so thin
        (flat) splats cannot fall between voxel centres.
    min_opacity: Gaussians below this opacity are ignored (floaters, transparent fringe).
    max_radius: footprint cut at 3 sigma, at most this many voxels (huge splats are floaters).
    closing: binary closing iterations before filling (closes pinholes between splats).
    cap: fill the lowest and highest occupied horizontal slices (2-D) before the 3-D fill, which
        closes a cropped body's open cut (y is up in the canonical frame).
    votes: a voxel is also inside when rays along at least this many of the 6 axis directions
        hit the shell (7 disables). The 3-D hole filling alone leaks through any gap in the shell
        (sparse splats); the vote does not, and 5 of 6 still holds under an open cut. Outside
        points in deep concavities (ear canal, mouth) count as inside: harmless for collisions.
    offset: ``"median"`` moves the zero level so that the median signed distance at the opaque
        splat centres (opacity >= 0.5) is 0 (the splats sit on the skin; the occupied shell
        around them is thicker); a number is an explicit shift in metres; 0 disables.
    padding_voxels: empty voxels around the Gaussians' bounds (for automatic grids).
    """

    threshold: float = 0.5
    smoothing: float = 0.5
    min_opacity: float = 0.05
    max_radius: int = 8
    closing: int = 1
    cap: bool = True
    offset: Literal["median"] | float = "median"
    padding_voxels: int = 5
    votes: int = 5


@numba.njit(cache=True, parallel=True)
def _splat_kernel(means, icov, amp, rad, lo, inv_h, out):  # pragma: no cover - compiled
    # parallel over slabs of x: every thread owns its voxels (no write races); each slab visits
    # the Gaussians whose 3-sigma box overlaps it
    rx, ry, rz = out.shape
    slab = 4
    nslab = (rx + slab - 1) // slab
    for sb in numba.prange(nslab):
        xa = sb * slab
        xb = min(xa + slab, rx) - 1
        for g in range(means.shape[0]):
            cx = (means[g, 0] - lo[0]) * inv_h[0]
            i0 = max(int(np.ceil(cx - rad[g, 0])), xa)
            i1 = min(int(np.floor(cx + rad[g, 0])), xb)
            if i1 < i0:
                continue
            cy = (means[g, 1] - lo[1]) * inv_h[1]
            cz = (means[g, 2] - lo[2]) * inv_h[2]
            j0 = max(int(np.ceil(cy - rad[g, 1])), 0)
            j1 = min(int(np.floor(cy + rad[g, 1])), ry - 1)
            k0 = max(int(np.ceil(cz - rad[g, 2])), 0)
            k1 = min(int(np.floor(cz + rad[g, 2])), rz - 1)
            a = icov[g]
            for i in range(i0, i1 + 1):
                dx = (i - cx) / inv_h[0]
                for j in range(j0, j1 + 1):
                    dy = (j - cy) / inv_h[1]
                    for k in range(k0, k1 + 1):
                        dz = (k - cz) / inv_h[2]
                        m = (a[0, 0] * dx * dx + a[1, 1] * dy * dy + a[2, 2] * dz * dz
                             + 2.0 * (a[0, 1] * dx * dy + a[0, 2] * dx * dz + a[1, 2] * dy * dz))
                        out[i, j, k] += amp[g] * np.exp(-0.5 * m)


def _footprints(cloud: GaussianCloud, grid: Grid, settings: VoxelizeSettings):
    o = cloud.opacities().detach().cpu().numpy().astype(np.float64)
    keep = o >= settings.min_opacity
    cov = cloud.covariances().detach().cpu().numpy().astype(np.float64)[keep]
    means = cloud.means.detach().cpu().numpy().astype(np.float64)[keep]
    h = grid.size
    cov_eff = cov + (settings.smoothing * float(h.min())) ** 2 * np.eye(3)
    icov = np.linalg.inv(cov_eff)
    sd = np.sqrt(np.diagonal(cov_eff, axis1=1, axis2=2))  # [M, 3] marginal std per axis
    rad = np.minimum(3.0 * sd / h, settings.max_radius)
    # voxel-centre index coordinates: centre (i, j, k) sits at min + (i + 0.5) h
    lo = grid.min + 0.5 * h
    return (np.ascontiguousarray(means), np.ascontiguousarray(icov), np.ascontiguousarray(o[keep]),
            np.ascontiguousarray(rad), lo, 1.0 / h)


def splat_density(cloud: GaussianCloud, grid: Grid, settings: VoxelizeSettings | None = None) -> np.ndarray:
    """Opacity-weighted Gaussian footprints summed at the voxel centres, float32 ``[Rx, Ry, Rz]``:
    ``sum_i o_i exp(-d^T (S_i + s^2 I)^-1 d / 2)`` over the Gaussians with ``o_i >= min_opacity``,
    each cut to its 3-sigma box (at most ``max_radius`` voxels); numba kernel, parallel over x slabs."""
    st = settings or VoxelizeSettings()
    out = np.zeros(grid.shape, np.float64)
    args = _footprints(cloud, grid, st)
    if len(args[0]):
        _splat_kernel(*args, out)
    return out.astype(np.float32)


def splat_density_reference(cloud: GaussianCloud, grid: Grid, settings: VoxelizeSettings | None = None) -> np.ndarray:
    """Plain numpy :func:`splat_density` (every Gaussian against every voxel), for tests on small inputs."""
    st = settings or VoxelizeSettings()
    means, icov, amp, rad, lo, inv_h = _footprints(cloud, grid, st)
    idx = np.stack(np.meshgrid(*[np.arange(r) for r in grid.shape], indexing="ij"), -1).reshape(-1, 3)
    out = np.zeros(idx.shape[0])
    for g in range(len(means)):
        cidx = (means[g] - lo) * inv_h
        inbox = (np.abs(idx - cidx) <= rad[g] + 1e-12).all(1)  # the kernel's ceil/floor box
        d = (idx - cidx) / inv_h
        m = np.einsum("ni,ij,nj->n", d, icov[g], d)
        out += np.where(inbox, amp[g] * np.exp(-0.5 * m), 0.0)
    return out.reshape(grid.shape).astype(np.float32)


def _fill_solid(shell: np.ndarray, settings: VoxelizeSettings) -> np.ndarray:
    from scipy import ndimage

    occ = shell
    if settings.closing > 0:
        occ = ndimage.binary_closing(occ, ndimage.generate_binary_structure(3, 1), iterations=settings.closing)
    occ = occ | shell
    if settings.cap:
        ys = np.nonzero(occ.any((0, 2)))[0]
        if len(ys):
            occ = occ.copy()
            for j in {int(ys.min()), int(ys.max())}:
                occ[:, j, :] = ndimage.binary_fill_holes(occ[:, j, :])
    solid = ndimage.binary_fill_holes(occ)
    if settings.votes <= 6:
        solid |= _blocked_directions(occ) >= settings.votes
        solid = ndimage.binary_fill_holes(solid)
    return solid


def _blocked_directions(occ: np.ndarray) -> np.ndarray:
    """For every voxel, in how many of the 6 axis directions a ray meets an occupied voxel (0..6)."""
    votes = np.zeros(occ.shape, np.uint8)
    for ax in range(3):
        votes += np.logical_or.accumulate(occ, axis=ax)
        votes += np.flip(np.logical_or.accumulate(np.flip(occ, ax), axis=ax), ax)
    return votes


def _signed_distance(inside: np.ndarray, grid: Grid) -> np.ndarray:
    """Signed EDT of a voxel mask in metres (negative inside), the surface half a voxel outside the
    outermost inside voxel centres."""
    from scipy import ndimage

    h = grid.size
    half = 0.5 * float(h.min())
    if not inside.any():
        raise AvatarError("voxelize: no voxel is occupied (lower VoxelizeSettings.threshold or check the scale)")
    if inside.all():
        raise AvatarError("voxelize: every voxel is occupied (the grid is inside the body; enlarge it)")
    d_out = ndimage.distance_transform_edt(~inside, sampling=h)
    d_in = ndimage.distance_transform_edt(inside, sampling=h)
    return np.where(inside, -(d_in - half), d_out - half).astype(np.float32)


def auto_grid(cloud: GaussianCloud, voxel_size: float | None = None, resolution: int | None = None,
              padding_voxels: int = 5, max_voxels: int = 64_000_000, min_opacity: float = 0.05) -> Grid:
    """Cubic-voxel grid around the Gaussians (opacity >= ``min_opacity``) with padding.

    The box is robust to stray floaters: per axis the 0.2 / 99.8 % quantiles of the means, grown
    by 5 % of their span, never beyond the extreme means (Gaussians outside the grid are ignored).
    ``voxel_size`` in the cloud's units, or ``resolution`` = voxels along the longest side
    (default 128)."""
    m = cloud.means.detach().cpu().numpy().astype(np.float64)
    o = cloud.opacities().detach().cpu().numpy()
    if (o >= min_opacity).sum() > 0:
        m = m[o >= min_opacity]
    q_lo, q_hi = np.quantile(m, [0.002, 0.998], axis=0)
    grow = 0.05 * (q_hi - q_lo)
    lo, hi = np.maximum(m.min(0), q_lo - grow), np.minimum(m.max(0), q_hi + grow)
    ext = float((hi - lo).max())
    if ext <= 0:
        raise AvatarError("voxelize: the Gaussians span no volume")
    if voxel_size is None:
        res = 128 if resolution is None else int(resolution)
        if res <= 2 * padding_voxels + 2:
            raise AvatarError(f"voxelize: resolution {res} is too small (needs > {2 * padding_voxels + 2})")
        voxel_size = ext / (res - 2 * padding_voxels)
    elif resolution is not None:
        raise AvatarError("voxelize: give voxel_size or resolution, not both")
    if not voxel_size > 0:
        raise AvatarError(f"voxelize: voxel_size must be positive, got {voxel_size}")
    pad = padding_voxels * voxel_size
    g = Grid.with_voxel_size(lo - pad, hi + pad, voxel_size)
    n = int(np.prod(g.shape))
    if n > max_voxels:
        raise AvatarError(f"voxelize: {list(g.shape)} = {n} voxels is too many (max {max_voxels}); "
                          f"use a larger voxel_size (now {voxel_size:.4g}) or check the scale")
    return g


class _Solid(NamedTuple):
    solid: np.ndarray
    offset: float
    stats: dict


def _solid(cloud: GaussianCloud, grid: Grid, st: VoxelizeSettings) -> _Solid:
    t0 = time.perf_counter()
    dens = splat_density(cloud, grid, st)
    t1 = time.perf_counter()
    shell = dens >= st.threshold
    solid = _fill_solid(shell, st)
    t2 = time.perf_counter()
    stats = {"splat_seconds": t1 - t0, "fill_seconds": t2 - t1, "shell_voxels": int(shell.sum()),
             "solid_voxels": int(solid.sum()), "filled_share": float(1 - shell.sum() / max(solid.sum(), 1))}
    return _Solid(solid, 0.0, stats)


def _median_offset(sdf: np.ndarray, grid: Grid, cloud: GaussianCloud) -> float:
    m = cloud.means.detach().cpu().numpy()
    o = cloud.opacities().detach().cpu().numpy()
    sel = (o >= 0.5) & grid.contains(m)
    if sel.sum() < 10:
        return 0.0
    v = sample_trilinear(sdf, grid, m[sel])
    # bounded: the shell is at most a few voxels thick; a larger value means interior splats
    h = float(grid.size.min())
    return float(np.clip(np.median(v), -3 * h, h))


def voxelize(cloud: GaussianCloud, grid: Grid | None = None, voxel_size: float | None = None,
             resolution: int | None = None, settings: VoxelizeSettings | None = None,
             return_stats: bool = False):
    """Signed distance volume of a Gaussian avatar from its Gaussians (no mesh).

    1. opacity-weighted Gaussian density at the voxel centres (:func:`splat_density`, footprints
       blurred by half a voxel);
    2. occupancy = density >= ``threshold`` (0.5): a shell around the splatted surface;
    3. pinholes closed (binary closing), the cut slices of a cropped body capped, interior filled
       (``scipy.ndimage.binary_fill_holes``);
    4. signed distance by ``scipy.ndimage.distance_transform_edt`` both ways (metres, negative
       inside), then shifted so the zero level passes through the opaque splat centres
       (``offset="median"``, see :class:`VoxelizeSettings`).

    ``grid`` (a :class:`Grid`), else an automatic cubic grid of ``voxel_size`` (cloud units) or
    ``resolution`` voxels along the longest side (default 128), padded. Returns ``(volume
    [Rx, Ry, Rz] float32, grid)`` (and a stats dict with ``return_stats``).
    """
    _check_cloud(cloud)
    st = settings or VoxelizeSettings()
    t0 = time.perf_counter()
    if grid is None:
        grid = auto_grid(cloud, voxel_size, resolution, st.padding_voxels, min_opacity=st.min_opacity)
    elif voxel_size is not None or resolution is not None:
        raise AvatarError("voxelize: give a grid or voxel_size/resolution, not both")
    s = _solid(cloud, grid, st)
    raw = _signed_distance(s.solid, grid)
    off = _median_offset(raw, grid, cloud) if st.offset == "median" else float(st.offset)
    sdf = (raw - off).astype(np.float32)
    stats = dict(s.stats, offset=off, seconds=time.perf_counter() - t0, grid=grid.to_dict(),
                 voxel_size=float(grid.size.min()))
    if return_stats == "internal":
        return sdf, grid, stats, (s.solid, raw, off)
    return (sdf, grid, stats) if return_stats else (sdf, grid)


def avatar_collider(cloud: GaussianCloud, pivot: Sequence[float] | None = None, voxel_size: float = 0.006,
                    settings: VoxelizeSettings | None = None, grid: Grid | None = None):
    """A :class:`dgh_avatar.sim.collider.BodyCollider` from a canonical avatar cloud.

    The body solid of :func:`voxelize` is split in two: each inside voxel goes to the part of its
    nearest Gaussian (head where ``extras["head_weight"] > 0.5``, computed with
    :func:`head_weights` from ``pivot`` when missing); each part gets its own signed distance (same
    zero-level shift as the whole body). The head part moves with the pose about ``pivot``, the
    torso part stays: ready for the simulator and for Stage I (``sdf(points, pose)``).
    """
    _check_cloud(cloud)
    pv = find_head_pivot(cloud, pivot)
    w = cloud.extras.get(HEAD_WEIGHT_KEY)
    w = head_weights(cloud, pv) if w is None else np.asarray(w, np.float64)
    st = settings or VoxelizeSettings()
    if grid is None:
        grid = auto_grid(cloud, voxel_size, None, st.padding_voxels, min_opacity=st.min_opacity)
    s = _solid(cloud, grid, st)
    full = _signed_distance(s.solid, grid)
    off = _median_offset(full, grid, cloud) if st.offset == "median" else float(st.offset)
    return _collider_from_solid(cloud, pv, w, grid, s.solid, full, off)


def _collider_from_solid(cloud: GaussianCloud, pv: np.ndarray, w: np.ndarray, grid: Grid, solid: np.ndarray,
                         full: np.ndarray, off: float):
    from scipy.spatial import cKDTree

    from dgh_avatar.sim.collider import BodyCollider, SDFPart

    is_head_g = w > 0.5
    if is_head_g.all() or not is_head_g.any():
        part = "head" if is_head_g.all() else "torso"
        return BodyCollider.from_grid(full - off, grid, part, pv)
    m = cloud.means.detach().cpu().numpy()
    inside = np.nonzero(solid.reshape(-1))[0]
    _, nn = cKDTree(m).query(grid.points(np.float64).reshape(-1, 3)[inside], workers=-1)
    head_mask = np.zeros(solid.size, bool)
    head_mask[inside[is_head_g[nn]]] = True
    head_mask = head_mask.reshape(solid.shape)
    torso_mask = solid & ~head_mask
    parts = []
    for mask in (head_mask, torso_mask):
        parts.append(SDFPart(_signed_distance(mask, grid) - off, grid) if mask.any() else None)
    return BodyCollider(parts[0], parts[1], pv)


# ====================================================================== hair
def _sphere_fit(p: np.ndarray) -> tuple[np.ndarray, float]:
    A = np.concatenate([2 * p, np.ones((len(p), 1))], 1)
    b = (p ** 2).sum(1)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = x[:3]
    r2 = x[3] + c @ c
    return c, float(np.sqrt(max(r2, 0.0)))


def _dense_groom_points(groom: Groom, step: float) -> np.ndarray:
    pts = []
    for s in groom.strands:
        s = s.astype(np.float64)
        seg = np.linalg.norm(np.diff(s, axis=0), axis=1)
        n = np.maximum(np.ceil(seg / step).astype(int), 1)
        for a, b, k in zip(s[:-1], s[1:], n):
            t = np.arange(k)[:, None] / k
            pts.append(a + t * (b - a))
        pts.append(s[-1:])
    return np.concatenate(pts)


def remove_baked_hair(cloud: GaussianCloud, groom: Groom, margin: float = 0.01,
                      skin_offset: float = 0.003) -> tuple[GaussianCloud, np.ndarray]:
    """Drop the avatar's own (baked) hair Gaussians where the new groom will be.

    Rule: a Gaussian is removed when it is within ``margin`` of the groom (distance to the strand
    polylines, densified to ``margin / 2`` steps) **and** more than ``skin_offset`` above the scalp,
    where "above" is measured at the nearest root along the scalp normal (the direction from the
    centre of a sphere fitted to the roots; the first segment's direction when the roots do not
    define a sphere). Skin, face and scalp Gaussians (at or under the roots) are kept, and baked
    hair outside the new groom's region is kept too. Returns ``(kept cloud, removed mask [N])``.
    """
    from scipy.spatial import cKDTree

    _check_cloud(cloud)
    if margin <= 0:
        raise AvatarError(f"remove_baked_hair: margin must be positive, got {margin}")
    m = cloud.means.detach().cpu().numpy().astype(np.float64)
    dense = _dense_groom_points(groom, margin / 2)
    d_hair, _ = cKDTree(dense).query(m, distance_upper_bound=margin)
    near = np.isfinite(d_hair) & (d_hair < margin)
    roots = groom.roots.astype(np.float64)
    first = np.stack([s[1] - s[0] for s in groom.strands]).astype(np.float64)
    first /= np.maximum(np.linalg.norm(first, axis=1, keepdims=True), 1e-12)
    normals = first
    if len(roots) >= 10:
        c, r = _sphere_fit(roots)
        res = np.abs(np.linalg.norm(roots - c, axis=1) - r)
        if 0.02 < r < 1.0 and np.median(res) < 0.2 * r:
            normals = roots - c
            normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    removed = np.zeros(len(m), bool)
    cand = np.nonzero(near)[0]
    if len(cand):
        _, ri = cKDTree(roots).query(m[cand])
        h = ((m[cand] - roots[ri]) * normals[ri]).sum(1)
        removed[cand[h > skin_offset]] = True
    return cloud.select(~removed), removed


class GroomFit(NamedTuple):
    groom: Groom  # fitted strands (canonical avatar frame)
    transform: FrameTransform  # similarity applied before the per-root projection
    root_sdf_before: float  # mean |sdf| of the roots after the similarity, metres
    root_sdf_after: float  # ... after projecting each root to the zero level (+ offset)
    max_root_shift: float  # largest per-root projection move, metres


def _sdf_target(target, voxel_size: float):
    if isinstance(target, tuple) and len(target) == 2 and isinstance(target[1], Grid):
        return np.asarray(target[0], np.float32), target[1], None
    if hasattr(target, "sdf_volume") and hasattr(target, "grid"):
        return target.sdf_volume, target.grid, target.cloud
    if isinstance(target, GaussianCloud):
        vol, g = voxelize(target, voxel_size=voxel_size)
        return vol, g, target
    raise AvatarError("fit_groom_to_head: target must be a GaussianCloud, a PreparedAvatar or (volume, Grid)")


def fit_groom_to_head(groom: Groom, target, pivot: Sequence[float] | None = None,
                      scale: float | Literal["fit"] = 1.0, rotation: np.ndarray | None = None,
                      refine: bool = True, project: bool = True, offset: float = 0.001,
                      voxel_size: float = 0.004) -> GroomFit:
    """Put a groom's roots on the avatar's head surface (canonical frames for both).

    1. the avatar's cranium (surface points above the pivot by half the pivot-to-crown height:
       opaque splat centres, or voxel centres on the zero level) and the groom's roots are each
       fitted with a sphere; ``scale="fit"`` takes the radius ratio, a number keeps that scale
       (1: the groom is already metric); ``rotation [3, 3]`` is applied about the root centre;
       the translation puts the root sphere's centre on the cranium's;
    2. ``refine``: Gauss-Newton on the translation (and the scale with ``"fit"``) minimising the
       squared SDF at the roots minus ``offset``;
    3. ``project``: each root moved along the SDF gradient to ``sdf = offset`` (1 mm outside), its
       strand translated with it (strand shapes kept).

    ``target``: a canonical GaussianCloud (voxelised at ``voxel_size``), a :class:`PreparedAvatar`
    or ``(sdf volume, Grid)``. ``pivot``: found with :func:`find_head_pivot` when missing.
    """
    vol, grid, cloud = _sdf_target(target, voxel_size)
    h = float(grid.size.min())
    if cloud is not None:
        o = cloud.opacities().detach().cpu().numpy()
        surf = cloud.means.detach().cpu().numpy().astype(np.float64)[o >= 0.5]
    else:
        surf = grid.points(np.float64)[np.abs(vol) < 0.75 * h]
    if len(surf) < 20:
        raise AvatarError("fit_groom_to_head: too few surface points on the avatar")
    pv = np.asarray(pivot, np.float64) if pivot is not None else _find_pivot_points(surf)[0]
    crown = float(np.quantile(surf[:, 1], 0.999))
    cran = surf[surf[:, 1] > pv[1] + 0.5 * (crown - pv[1])]
    if len(cran) < 20:
        raise AvatarError("fit_groom_to_head: no head surface above the pivot; check the pivot")
    c_h, r_h = _sphere_fit(cran)
    roots = groom.roots.astype(np.float64)
    c_r, r_r = _sphere_fit(roots) if len(roots) >= 4 else (roots.mean(0), 0.0)
    sphere_ok = 0.2 * r_h < r_r < 5 * r_h
    if not sphere_ok:  # a small patch of roots (bangs): use its centroid, sphere fits are unstable
        c_r = roots.mean(0)
    R = np.eye(3) if rotation is None else np.asarray(rotation, np.float64)
    if scale == "fit":
        if not sphere_ok:
            raise AvatarError("fit_groom_to_head: scale='fit' needs roots covering the scalp (a sphere fit)")
        s = r_h / r_r
    else:
        s = float(scale)
    q = (roots - c_r) @ R.T  # rotated roots about their centre
    if sphere_ok:
        t = c_h
    else:  # patch: put its centroid on the cranium sphere in the patch's direction
        t = c_h + r_h * _unit(roots.mean(0) - c_h)
    free_scale = scale == "fit"
    if refine:
        for _ in range(15):
            p = s * q + t
            d, g = sample_trilinear(vol, grid, p, gradient=True, outside="extrapolate")
            r = d.astype(np.float64) - offset
            J = g.astype(np.float64)
            if free_scale:
                J = np.concatenate([J, (g * q).sum(1, keepdims=True)], 1)
            A = J.T @ J + 1e-9 * np.eye(J.shape[1])
            step = -np.linalg.solve(A, J.T @ r)
            step[:3] = np.clip(step[:3], -2 * h, 2 * h)
            t = t + step[:3]
            if free_scale:
                s = float(np.clip(s + step[3], 0.5 * s, 2.0 * s))
            if np.abs(step[:3]).max() < 1e-5:
                break
    # whole map: x -> s R (x - c_r) + t
    T = FrameTransform(R, s, t - s * R @ c_r)
    fitted = [T.apply(st.astype(np.float64)) for st in groom.strands]
    new_roots = np.stack([f[0] for f in fitted])
    before = float(np.abs(sample_trilinear(vol, grid, new_roots, outside="extrapolate")).mean())
    shift = np.zeros_like(new_roots)
    if project:
        p = new_roots.copy()
        for _ in range(4):
            d, g = sample_trilinear(vol, grid, p, gradient=True, outside="extrapolate")
            n = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
            p = p - (d.astype(np.float64) - offset)[:, None] * n
        shift = p - new_roots
        fitted = [f + shift[i] for i, f in enumerate(fitted)]
    after_roots = np.stack([f[0] for f in fitted])
    after = float(np.abs(sample_trilinear(vol, grid, after_roots, outside="extrapolate") - offset).mean())
    out = Groom([f.astype(np.float32) for f in fitted], groom.colors, groom.thickness * s, groom.name,
                dict(groom.extras))
    return GroomFit(out, T, before, after, float(np.linalg.norm(shift, axis=1).max()))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-12)


# ====================================================================== all in one
class PreparedAvatar(NamedTuple):
    cloud: GaussianCloud  # canonical frame, cropped, extras["head_weight"]
    pivot: np.ndarray  # [3] neck joint, canonical frame
    transform: FrameTransform  # capture -> canonical (what was applied to the input)
    sdf_volume: np.ndarray  # [Rx, Ry, Rz] float32, metres, negative inside
    grid: Grid
    collider: object  # dgh_avatar.sim.collider.BodyCollider (head part + torso part)
    report: dict  # what was given vs estimated, confidences, timings


def _load(path_or_cloud: CloudOrPath, drop_nonfinite: bool = False) -> tuple[GaussianCloud, str]:
    if isinstance(path_or_cloud, GaussianCloud):
        return path_or_cloud, "<GaussianCloud>"
    from .ply import read_ply

    p = Path(path_or_cloud)
    if not p.is_file():
        raise AvatarError(f"{p}: no such avatar file")
    return read_ply(p, drop_nonfinite=drop_nonfinite), str(p)


def prepare_avatar(path_or_cloud: CloudOrPath, up: AxisSpec | None = None, front: AxisSpec | None = None,
                   scale: float | None = None, pivot: Sequence[float] | None = None,
                   translate: Sequence[float] | None = None, crop: bool = True, crop_below: float = 0.5,
                   voxel_size: float | None = 0.006, resolution: int | None = None, blend: float = 0.10,
                   collider: bool = True, settings: VoxelizeSettings | None = None, seed: int = 0,
                   drop_nonfinite: bool = False) -> PreparedAvatar:
    """Any 3DGS avatar (PLY path or cloud) -> canonical frame, pivot, head weights, SDF, collider.

    ``up``/``front``: the capture's directions (estimated with :func:`estimate_frame` when None);
    ``scale``: capture units -> metres (:func:`estimate_scale` when None); ``pivot``: the neck joint
    **in the capture's coordinates** (found with :func:`find_head_pivot` when None);
    ``translate``: added after rotation and scale (default: the pivot goes to
    :data:`~dgh_avatar.motion.DEFAULT_PIVOT`, where the shipped models expect the neck). Then
    :func:`crop_upper_body` (``crop``), :func:`with_head_weights`, :func:`voxelize` at
    ``voxel_size`` metres (or ``resolution`` voxels along the longest side) and
    :func:`avatar_collider` (``collider``). ``seed``: the subsampling of very large clouds in the
    estimates. ``drop_nonfinite``: a PLY's Gaussians with NaN/Inf values are dropped (with a
    warning) instead of refused.
    """
    t0 = time.perf_counter()
    cloud, source = _load(path_or_cloud, drop_nonfinite)
    _check_cloud(cloud, source)
    report: dict = {"source": source, "gaussians_in": len(cloud), "given": {}, "estimated": {}}
    if up is None or front is None:
        est = estimate_frame(cloud, seed=seed)
        report["estimated"]["frame_confidence"] = est.confidence
        if up is None:
            up = est.up_axis or est.up
            report["estimated"]["up"] = est.up_axis or est.up.tolist()
        if front is None:
            u = parse_axis(up, "up")
            fr = est.front - (est.front @ u) * u
            if np.linalg.norm(fr) < 1e-3:  # the given up is the estimate's front: take the depth axis left
                fr = np.cross(u, est.up)
            fr = _unit(fr)
            front = axis_name(fr) or fr
            report["estimated"]["front"] = front if isinstance(front, str) else fr.tolist()
    for k, v in (("up", up), ("front", front)):
        if k not in report["estimated"]:
            report["given"][k] = v if isinstance(v, str) else parse_axis(v, k).tolist()
    R = frame_rotation(up, front)
    rot = FrameTransform(R, 1.0, np.zeros(3))
    rotated = rot.apply_cloud(cloud)
    if pivot is not None:
        pv_r = rot.apply(find_head_pivot(cloud, pivot))
        report["given"]["pivot"] = list(map(float, pivot))
    else:
        pv_r, info = find_head_pivot(rotated, return_info=True)
        report["estimated"]["neck"] = info
    if scale is None:
        scale, how = estimate_scale(rotated, pv_r)
        report["estimated"]["scale"] = scale
        report["estimated"]["units"] = how
    else:
        report["given"]["scale"] = float(scale)
    if translate is None:
        translate = np.asarray(DEFAULT_PIVOT, np.float64) - scale * pv_r
        report["estimated"]["translate"] = "pivot -> DEFAULT_PIVOT"
    else:
        report["given"]["translate"] = list(map(float, translate))
    T = FrameTransform(R, scale, translate)
    canon = T.apply_cloud(cloud)
    pv = T.apply(find_head_pivot(cloud, pivot)) if pivot is not None else scale * pv_r + np.asarray(translate)
    if crop:
        canon = crop_upper_body(canon, pv, crop_below)
    canon = with_head_weights(canon, pv, blend)
    st = settings or VoxelizeSettings()
    if resolution is not None:
        voxel_size = None
    grid = auto_grid(canon, voxel_size, resolution, st.padding_voxels, min_opacity=st.min_opacity)
    vol, grid, vstats, (solid, raw, off) = voxelize(canon, grid, settings=st, return_stats="internal")
    col = None
    if collider:
        t1 = time.perf_counter()
        col = _collider_from_solid(canon, pv, canon.extras[HEAD_WEIGHT_KEY], grid, solid, raw, off)
        vstats["collider_seconds"] = time.perf_counter() - t1
    report.update({"gaussians_out": len(canon), "pivot": pv.tolist(), "transform": T.to_dict(),
                   "voxelize": vstats, "seconds": time.perf_counter() - t0})
    return PreparedAvatar(canon, pv, T, vol, grid, col, report)
