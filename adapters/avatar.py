"""Avatar adapters: any 3DGS avatar -> dgh-avatar's canonical frame, head pivot, head weights,
signed distance volume and collider, baked-hair handling and groom fitting.

Convention:
    The project frame is metres, right-handed, **y up, the avatar faces +z** (so +x is the
    avatar's left hand), head pivot = neck joint (:data:`dgh_avatar.motion.DEFAULT_PIVOT` for the
    toy avatar). A capture in another frame comes in through :func:`canonicalize` with the
    capture's own ``up`` and ``front`` directions (any of ``+x -x +y -y +z -z`` or 3-vectors, in the
    capture's coordinates), a unit ``scale`` and a ``translate`` (see :mod:`.avatar_frames`).

    Estimates (:func:`estimate_frame`, :func:`find_head_pivot`, :func:`estimate_scale`) each report
    a confidence in 0..1; :func:`prepare_avatar` refuses (:class:`UnsureEstimateError`) when an
    estimate it needed is below :data:`CONFIDENCE_THRESHOLDS`, with what it found, the options to
    pass and, on request, a preview image. Head weights come from the body's geometry
    (:mod:`.avatar_weights`); SDF volumes are float32, metres, **negative inside**.

The rooms: :mod:`.avatar_frames` (axes, transforms), :mod:`.avatar_estimate` (up/front),
:mod:`.avatar_pivot` (neck, units), :mod:`.avatar_weights` (skinning, face shear),
:mod:`.avatar_voxel` (SDF, collider), :mod:`.avatar_groom` (groom fitting, baked hair),
:mod:`.avatar_preview` (images); this module re-exports them and runs them in order.

Every problem with the input raises :class:`AvatarError` (a ``ValueError``) saying what is wrong
(and naming the file when there is one).
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Literal, Mapping, NamedTuple, Sequence, Union

import numpy as np

from dgh_avatar.gaussians import GaussianCloud
from dgh_avatar.motion import DEFAULT_PIVOT
from dgh_avatar.volume import Grid

from .avatar_estimate import CONFIDENCE_THRESHOLDS, FrameEstimate, estimate_frame, front_cues
from .avatar_frames import (AXES, AvatarError, AxisSpec, FrameTransform, axis_name, canonicalize, check_cloud,
                            frame_rotation, parse_axis, points_weights, unit)
from .avatar_groom import (BakedHair, GroomFit, PlacedGroom, fit_groom_to_head, inside_share, place_groom_on_avatar,
                           push_strands_out, remove_baked_hair, treat_baked_hair)
from .avatar_pivot import (TYPICAL_HEAD_HEIGHT, PivotEstimate, ScaleEstimate, crop_upper_body, estimate_pivot,
                           estimate_scale, find_head_pivot, width_profile)
from .avatar_preview import before_after_preview, estimate_preview
from .avatar_voxel import (VoxelizeSettings, _collider_from_solid, auto_grid, avatar_collider, body_solid,
                           splat_density, splat_density_reference, voxelize)
from .avatar_weights import (HEAD_WEIGHT_KEY, FaceShear, WeightMode, face_shear, head_weight_volume, head_weights,
                             with_head_weights)

__all__ = [
    "AXES", "AvatarError", "BakedHair", "CONFIDENCE_THRESHOLDS", "FaceShear", "FrameEstimate", "FrameTransform",
    "GroomFit", "PlacedGroom", "PivotEstimate", "PreparedAvatar", "ScaleEstimate", "UnsureEstimateError", "VoxelizeSettings",
    "avatar_collider", "axis_name", "before_after_preview", "body_solid", "canonicalize", "crop_upper_body",
    "estimate_frame", "estimate_pivot", "estimate_preview", "estimate_scale", "face_shear", "find_head_pivot",
    "fit_groom_to_head", "frame_rotation", "front_cues", "head_weight_volume", "head_weights", "inside_share",
    "parse_axis", "place_groom_on_avatar", "prepare_avatar", "push_strands_out", "remove_baked_hair", "splat_density",
    "splat_density_reference", "treat_baked_hair", "voxelize", "width_profile", "with_head_weights",
    "HEAD_WEIGHT_KEY", "TYPICAL_HEAD_HEIGHT", "WeightMode", "auto_grid", "check_cloud", "points_weights", "unit",
]

CloudOrPath = Union[GaussianCloud, str, os.PathLike]
UnsureMode = Literal["raise", "warn", "ignore"]


class UnsureEstimateError(AvatarError):
    """An estimate :func:`prepare_avatar` needed is below its confidence threshold.

    ``found``: the values it would have used (capture coordinates), ``confidence``: every
    confidence, ``unsure``: the names under threshold, ``flags``: the command-line options that
    pin the values (``{"--up": "-y", "--pivot": "0.1,2.3,0.4", ...}``), ``preview``: the image
    written, or None."""

    def __init__(self, message: str, found: dict, confidence: dict, unsure: list, flags: dict,
                 preview: str | None):
        super().__init__(message)
        self.found, self.confidence, self.unsure, self.flags, self.preview = found, confidence, unsure, flags, preview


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
    if p.is_dir():
        raise AvatarError(f"{p}: is a folder; the avatar is one 3DGS PLY file (e.g. {p / 'point_cloud.ply'})")
    if not p.is_file():
        raise AvatarError(f"{p}: no such avatar file")
    return read_ply(p, drop_nonfinite=drop_nonfinite), str(p)


def _fmt(v) -> str:
    return ",".join(f"{float(x):.6g}" for x in np.asarray(v).reshape(-1))


def _axis_text(v) -> str:
    return v if isinstance(v, str) else (axis_name(parse_axis(v)) or _fmt(parse_axis(v)))


def _thresholds(min_confidence) -> dict:
    if min_confidence is None:
        return dict(CONFIDENCE_THRESHOLDS)
    if isinstance(min_confidence, Mapping):
        bad = set(min_confidence) - set(CONFIDENCE_THRESHOLDS)
        if bad:
            raise AvatarError(f"min_confidence: unknown estimates {sorted(bad)}; known: {sorted(CONFIDENCE_THRESHOLDS)}")
        return {**CONFIDENCE_THRESHOLDS, **{k: float(v) for k, v in min_confidence.items()}}
    return {k: float(min_confidence) for k in CONFIDENCE_THRESHOLDS}


def prepare_avatar(path_or_cloud: CloudOrPath, up: AxisSpec | None = None, front: AxisSpec | None = None,
                   scale: float | None = None, pivot: Sequence[float] | None = None,
                   translate: Sequence[float] | None = None, crop: bool = True, crop_below: float = 0.5,
                   voxel_size: float | None = 0.006, resolution: int | None = None, blend: float = 0.10,
                   collider: bool = True, settings: VoxelizeSettings | None = None, seed: int = 0,
                   drop_nonfinite: bool = False, weights: WeightMode = "geometry",
                   min_confidence: float | Mapping[str, float] | None = None, on_unsure: UnsureMode = "raise",
                   preview: str | os.PathLike | None = None,
                   preview_when: Literal["always", "unsure"] = "always") -> PreparedAvatar:
    """Any 3DGS avatar (PLY path or cloud) -> canonical frame, pivot, head weights, SDF, collider.

    ``up``/``front``: the capture's directions (estimated with :func:`estimate_frame` when None);
    ``scale``: capture units -> metres (:func:`estimate_scale` when None); ``pivot``: the neck joint
    **in the capture's coordinates** (found with :func:`find_head_pivot` when None);
    ``translate``: added after rotation and scale (default: the pivot goes to
    :data:`~dgh_avatar.motion.DEFAULT_PIVOT`, where the shipped models expect the neck). Then
    :func:`crop_upper_body` (``crop``), :func:`voxelize` at ``voxel_size`` metres (or ``resolution``
    voxels along the longest side), :func:`head_weights` (``weights``: ``"geometry"`` from the
    voxelized body, ``"height"`` the old height blend; ``blend`` metres) and :func:`avatar_collider`
    (``collider``). ``seed``: the subsampling of very large clouds in the estimates.
    ``drop_nonfinite``: a PLY's Gaussians with NaN/Inf values are dropped (with a warning).

    Confidence: every estimate made is checked against ``min_confidence`` (a number for all, or
    per name ``up up_sign front front_sign scale pivot``; default :data:`CONFIDENCE_THRESHOLDS`).
    Below it, ``on_unsure="raise"`` stops with :class:`UnsureEstimateError` (what was found, the
    options to pass, with a suggested pivot from the measured profile), ``"warn"`` goes on with a
    warning, ``"ignore"`` goes on. ``preview``: a PNG of the estimate (front and side views, pivot,
    neck band, width profile) written before the check, so it exists when the call refuses
    (``preview_when="unsure"``: only when an estimate is under its threshold).
    ``report["confidence"]`` holds every confidence (1.0 for given values).
    """
    t0 = time.perf_counter()
    thresholds = _thresholds(min_confidence)
    if on_unsure not in ("raise", "warn", "ignore"):
        raise AvatarError(f"on_unsure must be 'raise', 'warn' or 'ignore', got {on_unsure!r}")
    cloud, source = _load(path_or_cloud, drop_nonfinite)
    check_cloud(cloud, source)
    report: dict = {"source": source, "gaussians_in": len(cloud), "given": {}, "estimated": {}}
    conf: dict = {}
    if up is None or front is None:
        est = estimate_frame(cloud, seed=seed)
        report["estimated"]["frame_confidence"] = est.confidence
        report["estimated"]["frame_cues"] = est.info
        if up is None:
            up = est.up_axis or est.up
            report["estimated"]["up"] = est.up_axis or est.up.tolist()
            conf["up"], conf["up_sign"] = est.confidence["up"], est.confidence["up_sign"]
        if front is None:
            u = parse_axis(up, "up")
            fr = est.front - (est.front @ u) * u
            if np.linalg.norm(fr) < 1e-3:  # the given up is the estimate's front: take the depth axis left
                fr = np.cross(u, est.up)
            fr = unit(fr)
            front = axis_name(fr) or fr
            report["estimated"]["front"] = front if isinstance(front, str) else fr.tolist()
            conf["front"], conf["front_sign"] = est.confidence["front"], est.confidence["front_sign"]
    for k, v in (("up", up), ("front", front)):
        if k not in report["estimated"]:
            report["given"][k] = v if isinstance(v, str) else parse_axis(v, k).tolist()
    R = frame_rotation(up, front)
    rot = FrameTransform(R, 1.0, np.zeros(3))
    rotated = rot.apply_cloud(cloud)
    if pivot is not None:
        pv_r = rot.apply(find_head_pivot(cloud, pivot))
        report["given"]["pivot"] = list(map(float, pivot))
        pinfo: dict = {}
    else:
        pe = estimate_pivot(points_weights(rotated, seed=seed)[0])
        pv_r, pinfo = pe.pivot, pe.info
        conf["pivot"] = pe.confidence
        report["estimated"]["neck"] = {k: v for k, v in pinfo.items() if k != "profile"}
    if scale is None:
        if pv_r is not None:
            se = estimate_scale(rotated, pv_r, pinfo.get("head_width"))
            scale = se.scale
            report["estimated"]["scale"], report["estimated"]["units"] = se.scale, se.how
            conf["scale"] = se.confidence
        else:
            conf["scale"] = 0.0
    else:
        report["given"]["scale"] = float(scale)
    report["confidence"] = {**{k: 1.0 for k in ("up", "up_sign", "front", "front_sign", "scale", "pivot")}, **conf}
    report["thresholds"] = thresholds
    unsure = [k for k, v in conf.items() if v < thresholds[k]]
    if preview_when not in ("always", "unsure"):
        raise AvatarError(f"preview_when must be 'always' or 'unsure', got {preview_when!r}")
    if preview is not None and (preview_when == "always" or unsure):
        band = None if pv_r is None else [pv_r[1] + (-0.01 - 0.05) / (scale or 1.0), pv_r[1] + (-0.01 + 0.05) / (scale or 1.0)]
        estimate_preview(preview, rotated, pv_r, pinfo.get("profile"), band,
                         title=f"{source}: up {_axis_text(up)} front {_axis_text(front)}"
                               + (f" scale {scale:.4g}" if scale else "") + (f"; unsure: {', '.join(unsure)}" if unsure else ""))
        report["preview"] = str(preview)
    if unsure:
        _unsure(source, unsure, conf, thresholds, up, front, scale, None if pv_r is None else rot.inverse().apply(pv_r),
                report.get("preview"), on_unsure, report)
    if pv_r is None:
        raise AvatarError.naming(f"{source}: find_head_pivot: no neck candidate in the width profile", "pass {pivot}",
                                 pivot="pivot=(x, y, z)")
    if translate is None:
        translate = np.asarray(DEFAULT_PIVOT, np.float64) - scale * pv_r
        report["estimated"]["translate"] = "pivot -> DEFAULT_PIVOT"
    else:
        report["given"]["translate"] = list(map(float, translate))
    T = FrameTransform(R, scale, translate)
    canon = T.apply_cloud(cloud)
    pv = scale * pv_r + np.asarray(translate, np.float64)
    if crop:
        canon = crop_upper_body(canon, pv, crop_below)
    st = settings or VoxelizeSettings()
    if resolution is not None:
        voxel_size = None
    grid = auto_grid(canon, voxel_size, resolution, st.padding_voxels, min_opacity=st.min_opacity)
    vol, grid, vstats, (solid, raw, off) = voxelize(canon, grid, settings=st, return_stats="internal")
    t1 = time.perf_counter()
    w, winfo = head_weights(canon, pv, blend, mode=weights, solid=solid, grid=grid, return_info=True)
    ex = dict(canon.extras)
    ex[HEAD_WEIGHT_KEY] = w
    canon = GaussianCloud(canon.means, canon.quats, canon.log_scales, canon.logit_opacities, canon.sh, ex, canon.normals)
    report["head_weights"] = dict(winfo, seconds=time.perf_counter() - t1)
    col = None
    if collider:
        t1 = time.perf_counter()
        col = _collider_from_solid(canon, pv, w, grid, solid, raw, off)
        vstats["collider_seconds"] = time.perf_counter() - t1
    report.update({"gaussians_out": len(canon), "pivot": pv.tolist(), "transform": T.to_dict(),
                   "voxelize": vstats, "seconds": time.perf_counter() - t0})
    return PreparedAvatar(canon, pv, T, vol, grid, col, report)


def _unsure(source, unsure, conf, thresholds, up, front, scale, pivot_capture, preview, on_unsure, report) -> None:
    found = {"up": _axis_text(up), "front": _axis_text(front), "scale": scale,
             "pivot": None if pivot_capture is None else [float(v) for v in pivot_capture]}
    flags = {"--up": found["up"], "--front": found["front"]}
    if scale is not None:
        flags["--scale"] = f"{scale:.6g}"
    if pivot_capture is not None:
        flags["--pivot"] = _fmt(pivot_capture)
    what = ", ".join(f"{k} {conf[k]:.2f} < {thresholds[k]:.2f}" for k in unsure)
    pv_text = "none found" if pivot_capture is None else f"({_fmt(pivot_capture)}) in the file's coordinates"
    msg = (f"{source}: not sure of the avatar's {', '.join(unsure)} (confidence {what}). Found: up {found['up']}, "
           f"front {found['front']}, scale {'none' if scale is None else f'{scale:.6g}'}, neck pivot {pv_text}"
           + (f"; see the preview {preview}" if preview is not None else "")
           + ". If these are right (or after correcting them), pass them: "
           + " ".join(f"{k}={v}" for k, v in flags.items())
           + " (Python: " + ", ".join(f"{k}={v!r}" for k, v in found.items() if v is not None) + ")")
    report["unsure"] = {"estimates": unsure, "flags": flags, "found": found}
    if on_unsure == "raise":
        raise UnsureEstimateError(msg, found, dict(conf), list(unsure), flags, None if preview is None else str(preview))
    if on_unsure == "warn":
        import warnings

        warnings.warn(msg, stacklevel=3)
