"""Strand sequences out: USD BasisCurves with time samples (Blender, Houdini, Unreal) and ``.npz``.

Convention:
    One ``UsdGeom.BasisCurves`` prim (``/<name>/strands`` under an Xform default prim), linear,
    nonperiodic, one curve per strand, ``points`` **time-sampled: one sample per frame** at time
    codes ``start_frame + t``; ``timeCodesPerSecond = framesPerSecond = fps``; start/end time codes
    set; ``metersPerUnit = 1``, ``upAxis = "Y"`` (the project frame: metres, y up). ``widths`` are
    strand diameters in metres (constant, per strand "uniform" or per vertex "vertex");
    ``primvars:displayColor`` linear RGB (constant or per strand "uniform"). ``extent`` is
    time-sampled with the points. The format follows the extension: ``.usda`` text, ``.usdc``
    crate, ``.usd`` crate (USD's default). Files are written atomically (temp file, then rename).

    The ``.npz`` sequence holds ``positions [T, S, V, 3]`` float32 and ``fps`` (the same keys as a
    simulator result, :class:`dgh_avatar.sim.simulator.SimResult`, so either reads the other's
    positions), plus ``times [T]`` seconds and optional ``colors [S, 3]``, ``thickness [S]``. The
    reader also takes the key ``points`` of the exported sequences' ``strands_<layer>.npz``.

Problems raise :class:`UsdCurvesError` (a ``ValueError``) naming the file.
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import NamedTuple

import numpy as np

from dgh_avatar.io_utils import atomic_write

__all__ = ["StrandSequence", "UsdCurves", "UsdCurvesError", "read_strands_npz_sequence", "read_usd_curves",
           "write_strands_npz_sequence", "write_usd_curves"]

_USD_SUFFIXES = (".usd", ".usda", ".usdc")


class UsdCurvesError(ValueError):
    """Bad strand arrays for USD/npz export, or an unreadable file."""


class UsdCurves(NamedTuple):
    points: np.ndarray  # [T, S, V, 3] float32 (T = 1 for a file without time samples)
    time_codes: np.ndarray  # [T] float64 (empty for a file without time samples)
    fps: float
    widths: np.ndarray | None  # as stored: [1], [S] or [S * V]
    colors: np.ndarray | None  # as stored: [1, 3] or [S, 3]
    meters_per_unit: float
    up_axis: str


class StrandSequence(NamedTuple):
    positions: np.ndarray  # [T, S, V, 3] float32
    fps: float
    times: np.ndarray  # [T] seconds
    colors: np.ndarray | None  # [S, 3]
    thickness: np.ndarray | None  # [S]


def _check_strands(strands: np.ndarray, where: str) -> np.ndarray:
    a = np.asarray(strands, np.float32)
    if a.ndim == 3:
        a = a[None]
    if a.ndim != 4 or a.shape[-1] != 3:
        raise UsdCurvesError(f"{where}: strands must be [T, S, V, 3] or [S, V, 3], got {list(np.shape(strands))}")
    if a.shape[0] < 1 or a.shape[1] < 1 or a.shape[2] < 2:
        raise UsdCurvesError(f"{where}: need at least 1 frame, 1 strand and 2 vertices per strand, got {list(a.shape)}")
    if not np.isfinite(a).all():
        bad = np.nonzero(~np.isfinite(a).all(axis=(1, 2, 3)))[0]
        raise UsdCurvesError(f"{where}: non-finite positions in frames {bad[:10].tolist()}")
    return a


def _check_fps(fps: float, where: str) -> float:
    f = float(fps)
    if not np.isfinite(f) or f <= 0:
        raise UsdCurvesError(f"{where}: fps must be positive, got {fps}")
    return f


def _usd_name(name: str) -> str:
    n = re.sub(r"[^A-Za-z0-9_]", "_", name) or "hair"
    return "_" + n if n[0].isdigit() else n


def write_usd_curves(path: str | os.PathLike, strands: np.ndarray, fps: float = 30.0,
                     widths: float | np.ndarray = 7e-5, colors: np.ndarray | None = None,
                     name: str = "hair", start_frame: int = 0) -> Path:
    """Write ``strands [T, S, V, 3]`` (or one frame ``[S, V, 3]``, written without time samples) as
    a time-sampled BasisCurves (see the module docstring). ``widths``: a diameter in metres, ``[S]``
    or ``[S, V]``; ``colors``: ``[3]`` or ``[S, 3]`` linear RGB. Returns the path."""
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    path = Path(path)
    where = str(path)
    if path.suffix.lower() not in _USD_SUFFIXES:
        raise UsdCurvesError(f"{where}: USD output needs a .usd, .usda or .usdc extension")
    single = np.ndim(strands) == 3
    pts = _check_strands(strands, where)
    fps = _check_fps(fps, where)
    T, S, V, _ = pts.shape

    w = np.asarray(widths, np.float32)
    if w.ndim == 0:
        w, w_interp = w.reshape(1), UsdGeom.Tokens.constant
    elif w.shape == (S,):
        w_interp = UsdGeom.Tokens.uniform
    elif w.shape == (S, V):
        w, w_interp = w.reshape(-1), UsdGeom.Tokens.vertex
    else:
        raise UsdCurvesError(f"{where}: widths must be a number, [S={S}] or [S, V={V}], got {list(w.shape)}")
    if not (np.isfinite(w).all() and (w >= 0).all()):
        raise UsdCurvesError(f"{where}: widths must be finite and >= 0")
    c = None
    if colors is not None:
        c = np.asarray(colors, np.float32)
        if c.shape == (3,):
            c, c_interp = c.reshape(1, 3), UsdGeom.Tokens.constant
        elif c.shape == (S, 3):
            c_interp = UsdGeom.Tokens.uniform
        else:
            raise UsdCurvesError(f"{where}: colors must be [3] or [S={S}, 3], got {list(c.shape)}")

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    root = UsdGeom.Xform.Define(stage, Sdf.Path("/" + _usd_name(name)))
    stage.SetDefaultPrim(root.GetPrim())
    curves = UsdGeom.BasisCurves.Define(stage, root.GetPath().AppendChild("strands"))
    curves.CreateTypeAttr(UsdGeom.Tokens.linear)
    curves.CreateWrapAttr(UsdGeom.Tokens.nonperiodic)
    curves.CreateCurveVertexCountsAttr(Vt.IntArray([V] * S))
    curves.CreateWidthsAttr(Vt.FloatArray.FromNumpy(w))
    curves.SetWidthsInterpolation(w_interp)
    if c is not None:
        pv = curves.CreateDisplayColorPrimvar(c_interp)
        pv.Set(Vt.Vec3fArray.FromNumpy(c))
    pattr = curves.CreatePointsAttr()
    eattr = curves.CreateExtentAttr()
    rmax = 0.5 * float(w.max())
    flat = pts.reshape(T, S * V, 3)
    if single:
        pattr.Set(Vt.Vec3fArray.FromNumpy(flat[0]))
        lo, hi = flat[0].min(0) - rmax, flat[0].max(0) + rmax
        eattr.Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))
    else:
        stage.SetTimeCodesPerSecond(fps)
        stage.SetFramesPerSecond(fps)
        stage.SetStartTimeCode(float(start_frame))
        stage.SetEndTimeCode(float(start_frame + T - 1))
        for t in range(T):
            tc = Usd.TimeCode(float(start_frame + t))
            pattr.Set(Vt.Vec3fArray.FromNumpy(flat[t]), tc)
            lo, hi = flat[t].min(0) - rmax, flat[t].max(0) + rmax
            eattr.Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]), tc)
    stage.GetRootLayer().documentation = "Hair strands written by dgh-avatar"
    with atomic_write(path) as tmp:
        if not stage.GetRootLayer().Export(str(tmp)):
            raise UsdCurvesError(f"{where}: USD could not write the file")
    return path


def read_usd_curves(path: str | os.PathLike, prim_path: str | None = None) -> UsdCurves:
    """Read the first BasisCurves prim (or ``prim_path``) back: points per time sample."""
    from pxr import Usd, UsdGeom

    path = Path(path)
    if not path.is_file():
        raise UsdCurvesError(f"{path}: no such file")
    stage = Usd.Stage.Open(str(path))
    if stage is None:
        raise UsdCurvesError(f"{path}: not a USD file")
    prim = None
    if prim_path is not None:
        prim = stage.GetPrimAtPath(prim_path)
        if not prim or not prim.IsA(UsdGeom.BasisCurves):
            raise UsdCurvesError(f"{path}: no BasisCurves prim at {prim_path}")
    else:
        prim = next((p for p in stage.Traverse() if p.IsA(UsdGeom.BasisCurves)), None)
        if prim is None:
            raise UsdCurvesError(f"{path}: no BasisCurves prim in the file")
    curves = UsdGeom.BasisCurves(prim)
    counts = np.asarray(curves.GetCurveVertexCountsAttr().Get(), np.int64)
    if len(counts) == 0 or (counts != counts[0]).any():
        raise UsdCurvesError(f"{path}: curves with different vertex counts are not a strand sequence")
    S, V = len(counts), int(counts[0])
    pattr = curves.GetPointsAttr()
    times = np.asarray(pattr.GetTimeSamples(), np.float64)
    if len(times):
        frames = [np.asarray(pattr.Get(Usd.TimeCode(t)), np.float32) for t in times]
    else:
        frames = [np.asarray(pattr.Get(), np.float32)]
    for f in frames:
        if f.shape != (S * V, 3):
            raise UsdCurvesError(f"{path}: a points sample has {f.shape[0]} points, the counts say {S * V}")
    pts = np.stack(frames).reshape(len(frames), S, V, 3)
    w = curves.GetWidthsAttr().Get()
    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
    col = pv.Get() if pv and pv.HasValue() else None
    return UsdCurves(pts, times, float(stage.GetTimeCodesPerSecond()),
                     None if w is None else np.asarray(w, np.float32),
                     None if col is None else np.asarray(col, np.float32).reshape(-1, 3),
                     float(UsdGeom.GetStageMetersPerUnit(stage)), str(UsdGeom.GetStageUpAxis(stage)))


def write_strands_npz_sequence(path: str | os.PathLike, strands: np.ndarray, fps: float = 30.0,
                               colors: np.ndarray | None = None, thickness: np.ndarray | None = None) -> Path:
    """``strands [T, S, V, 3]`` (or ``[S, V, 3]``) with ``fps`` as an ``.npz`` (see the module docstring)."""
    path = Path(path)
    where = str(path)
    if path.suffix.lower() != ".npz":
        raise UsdCurvesError(f"{where}: the strand sequence needs a .npz extension")
    pts = _check_strands(strands, where)
    fps = _check_fps(fps, where)
    T, S = pts.shape[:2]
    arrays = {"positions": pts, "fps": np.float64(fps), "times": np.arange(T, dtype=np.float64) / fps}
    if colors is not None:
        c = np.asarray(colors, np.float32).reshape(-1, 3)
        if c.shape[0] != S:
            raise UsdCurvesError(f"{where}: {c.shape[0]} colours for {S} strands")
        arrays["colors"] = c
    if thickness is not None:
        th = np.asarray(thickness, np.float32).reshape(-1)
        if th.shape[0] != S:
            raise UsdCurvesError(f"{where}: {th.shape[0]} thickness values for {S} strands")
        arrays["thickness"] = th
    with atomic_write(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    return path


def read_strands_npz_sequence(path: str | os.PathLike) -> StrandSequence:
    """Read :func:`write_strands_npz_sequence` output, a simulator result npz, or the
    ``strands_<layer>.npz`` that ``dgh animate`` / ``LayeredAvatar.export_sequence`` write (the same
    ``[T, S, V, 3]`` array under the key ``points``)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            key = "positions" if "positions" in z else "points"
            if key not in z or "fps" not in z:
                raise UsdCurvesError(f"{path}: not a strand sequence npz (needs 'positions' or 'points', and 'fps'; "
                                     f"has {sorted(z.files)})")
            pos = _check_strands(z[key], str(path))
            fps = _check_fps(float(z["fps"]), str(path))
            times = np.asarray(z["times"], np.float64) if "times" in z else np.arange(len(pos)) / fps
            colors = np.asarray(z["colors"], np.float32) if "colors" in z else None
            thick = np.asarray(z["thickness"], np.float32) if "thickness" in z else None
    except UsdCurvesError:
        raise
    except (OSError, ValueError, EOFError) as e:
        raise UsdCurvesError(f"{path}: cannot read strand sequence: {e}") from e
    return StrandSequence(pos, fps, times, colors, thick)
