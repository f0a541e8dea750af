"""Strand sequences out: USD BasisCurves with time samples (Blender, Houdini, Unreal) and ``.npz``.

Convention:
    One ``UsdGeom.BasisCurves`` prim (``/<name>/strands`` under an Xform default prim), linear,
    nonperiodic, one curve per strand, ``points`` **time-sampled: one sample per frame** at time
    codes ``start_frame + t``; ``timeCodesPerSecond = framesPerSecond = fps``; start/end time codes
    set; ``metersPerUnit = 1``, ``upAxis = "Y"`` by default (the project frame: metres, y up;
    ``units``/``up`` switch to cm/mm and z-up, converting positions and widths). ``widths`` are
    strand diameters (constant, per strand "uniform" or per vertex "vertex"), authored both as the
    schema attribute (Blender, Unreal) and as ``primvars:widths`` (Hydra reads that first);
    ``primvars:displayColor`` linear RGB (constant or per strand "uniform"). ``extent`` is
    time-sampled with the points. The format follows the extension: ``.usda`` text, ``.usdc``
    crate, ``.usd`` crate (USD's default). Files are written atomically (temp file, then rename).

    Groom schemas: usd-core has no hair schema. The root Xform gets ``kind = component``
    (``Usd.ModelAPI``) and Unreal's ``GroomAPI`` applied by name (Unreal's own schema, registered by
    its USD plugin, not by usd-core: usd-core keeps the name in ``apiSchemas`` without knowing it),
    which marks the prim as one groom asset for Unreal's USD importer. Not applied: Unreal's
    ``GroomBindingAPI`` (it needs a skeletal mesh target, which this file has none of) and
    ``UsdSkelBindingAPI`` (no skeleton). Groom attributes ride as primvars named like Unreal's
    Alembic ones: ``groom_guide`` (int, constant: 1 on the ``guides`` prim, 0 on ``strands``),
    ``groom_group_id`` and ``groom_id`` (int, uniform), ``groom_root_uv`` (texCoord2f, uniform).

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

from dgh_avatar.errors import DGHError
from dgh_avatar.io_utils import atomic_write, read_npz

__all__ = ["GROOM_API", "StrandSequence", "UsdCurves", "UsdCurvesError", "UsdGroom", "read_strands_npz_sequence",
           "read_usd_curves", "read_usd_groom", "write_strands_npz_sequence", "write_usd_curves"]

_USD_SUFFIXES = (".usd", ".usda", ".usdc")


class UsdCurvesError(ValueError, DGHError):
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


GROOM_API = "GroomAPI"
"""Unreal's USD groom schema (its own plugin; not in usd-core): an Xform with it applied is one groom asset."""


def _curve_widths(where: str, widths, S: int, V: int, what: str = "widths"):
    from pxr import UsdGeom

    w = np.asarray(widths, np.float32)
    if w.ndim == 0:
        w, interp = w.reshape(1), UsdGeom.Tokens.constant
    elif w.shape == (S,):
        interp = UsdGeom.Tokens.uniform
    elif w.shape == (S, V):
        w, interp = w.reshape(-1), UsdGeom.Tokens.vertex
    else:
        raise UsdCurvesError(f"{where}: {what} must be a number, [S={S}] or [S, V={V}], got {list(w.shape)}")
    if not (np.isfinite(w).all() and (w >= 0).all()):
        raise UsdCurvesError(f"{where}: {what} must be finite and >= 0")
    return w, interp


def _per_curve(where: str, what: str, value, S: int, width: int, dtype) -> np.ndarray | None:
    if value is None:
        return None
    a = np.asarray(value, dtype)
    if a.ndim == 0 and width == 1:
        a = np.full(S, a, dtype)
    if a.shape != ((S,) if width == 1 else (S, width)):
        raise UsdCurvesError(f"{where}: {what} must be {'one value or ' if width == 1 else ''}"
                             f"[S={S}{'' if width == 1 else f', {width}'}], got {list(a.shape)}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise UsdCurvesError(f"{where}: {what} has non-finite values")
    return a


def write_usd_curves(path: str | os.PathLike, strands: np.ndarray, fps: float = 30.0,
                     widths: float | np.ndarray = 7e-5, colors: np.ndarray | None = None,
                     name: str = "hair", start_frame: int = 0, *, guides: np.ndarray | None = None,
                     guide_widths: float | np.ndarray | None = None, root_uv: np.ndarray | None = None,
                     group_ids: int | np.ndarray | None = None, strand_ids: np.ndarray | None = None,
                     units: str = "m", up: str = "Y", groom_api: bool = True) -> Path:
    """Write ``strands [T, S, V, 3]`` (or one frame ``[S, V, 3]``, written without time samples) as
    a time-sampled BasisCurves (see the module docstring). ``widths``: a diameter in metres, ``[S]``
    or ``[S, V]``; ``colors``: ``[3]`` or ``[S, 3]`` linear RGB. Returns the path.

    Groom extras: ``guides [T, G, V', 3]`` (or ``[G, V', 3]``) become a second BasisCurves ``guides`` with
    ``primvars:groom_guide = 1`` (``guide_widths`` default: the mean strand width); ``root_uv [S, 2]``,
    ``group_ids`` (one or ``[S]``) and ``strand_ids [S]`` become the uniform primvars ``groom_root_uv``
    (texCoord2f), ``groom_group_id`` and ``groom_id`` (int), as in Unreal's groom attributes. ``units``
    (``"m"``, ``"cm"``, ``"mm"``) and ``up`` (``"Y"``, ``"Z"``) choose the stage's ``metersPerUnit`` /
    ``upAxis``; positions and widths are converted to them. ``groom_api`` applies Unreal's ``GroomAPI``
    schema (by name) to the root Xform.
    """
    from pxr import Sdf, Usd, UsdGeom

    from .curve_sets import UNITS, normalise_up, up_rotation

    path = Path(path)
    where = str(path)
    if path.suffix.lower() not in _USD_SUFFIXES:
        raise UsdCurvesError(f"{where}: USD output needs a .usd, .usda or .usdc extension")
    single = np.ndim(strands) == 3
    pts = _check_strands(strands, where)
    fps = _check_fps(fps, where)
    if units not in UNITS:
        raise UsdCurvesError(f"{where}: units must be one of {sorted(UNITS)}, got {units!r}")
    try:
        R, up_token = up_rotation(up), normalise_up(up)
    except ValueError as e:
        raise UsdCurvesError(f"{where}: {e}") from None
    k = 1.0 / UNITS[units]
    T, S, V, _ = pts.shape
    w, w_interp = _curve_widths(where, widths, S, V)
    c = None
    if colors is not None:
        c = np.asarray(colors, np.float32)
        if c.shape == (3,):
            c, c_interp = c.reshape(1, 3), UsdGeom.Tokens.constant
        elif c.shape == (S, 3):
            c_interp = UsdGeom.Tokens.uniform
        else:
            raise UsdCurvesError(f"{where}: colors must be [3] or [S={S}, 3], got {list(c.shape)}")
    sets = [("strands", pts, w, w_interp, c, c_interp if c is not None else None, 0,
             _per_curve(where, "root_uv", root_uv, S, 2, np.float32),
             _per_curve(where, "group_ids", group_ids, S, 1, np.int32),
             _per_curve(where, "strand_ids", strand_ids, S, 1, np.int32))]
    if guides is not None:
        gp = _check_strands(guides, where + " (guides)")
        if gp.shape[0] != T:
            raise UsdCurvesError(f"{where}: guides have {gp.shape[0]} frames, strands {T}")
        G, GV = gp.shape[1:3]
        gw, gw_interp = _curve_widths(where, float(w.mean()) if guide_widths is None else guide_widths, G, GV,
                                      "guide_widths")
        sets.append(("guides", gp, gw, gw_interp, None, None, 1, None,
                     None if group_ids is None else np.zeros(G, np.int32), np.arange(G, dtype=np.int32)))
    for bad in (x for x in (group_ids, strand_ids) if x is not None):
        if (np.asarray(bad) < 0).any():
            raise UsdCurvesError(f"{where}: group and strand ids must be >= 0 (Unreal's range)")

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, UNITS[units])
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if up_token == "Y" else UsdGeom.Tokens.z)
    root = UsdGeom.Xform.Define(stage, Sdf.Path("/" + _usd_name(name)))
    stage.SetDefaultPrim(root.GetPrim())
    Usd.ModelAPI(root.GetPrim()).SetKind("component")  # an asset engines reference as one unit
    if groom_api:
        root.GetPrim().AddAppliedSchema(GROOM_API)
    if not single:
        stage.SetTimeCodesPerSecond(fps)
        stage.SetFramesPerSecond(fps)
        stage.SetStartTimeCode(float(start_frame))
        stage.SetEndTimeCode(float(start_frame + T - 1))
    convert = not (k == 1.0 and up_token == "Y")  # keep the float32 bits when nothing changes
    for cname, cp, cw, cw_interp, cc, cc_interp, guide, uv, gid, sid in sets:
        file_pts = (cp.astype(np.float64) @ R.T * k).astype(np.float32) if convert else cp
        _define_curves(stage, root.GetPath().AppendChild(cname), file_pts, single, start_frame,
                       (cw * k).astype(np.float32) if convert else cw, cw_interp, cc, cc_interp, guide, uv, gid, sid)
    stage.GetRootLayer().documentation = "Hair strands written by dgh-avatar"
    with atomic_write(path) as tmp:
        if not stage.GetRootLayer().Export(str(tmp)):
            raise UsdCurvesError(f"{where}: USD could not write the file")
    return path


def _define_curves(stage, prim_path, pts: np.ndarray, single: bool, start_frame: int, w: np.ndarray, w_interp,
                   c, c_interp, guide: int, uv, gid, sid) -> None:
    """One linear BasisCurves: ``pts [T, C, V, 3]`` in file units, widths, colour and groom primvars."""
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    T, C, V, _ = pts.shape
    curves = UsdGeom.BasisCurves.Define(stage, prim_path)
    curves.CreateTypeAttr(UsdGeom.Tokens.linear)
    curves.CreateWrapAttr(UsdGeom.Tokens.nonperiodic)
    curves.CreateCurveVertexCountsAttr(Vt.IntArray([V] * C))
    curves.CreateWidthsAttr(Vt.FloatArray.FromNumpy(w))
    curves.SetWidthsInterpolation(w_interp)
    pv_api = UsdGeom.PrimvarsAPI(curves.GetPrim())
    # the same widths as a primvar too: Hydra and primvar-driven importers read primvars:widths first
    pv_api.CreatePrimvar("widths", Sdf.ValueTypeNames.FloatArray, w_interp).Set(Vt.FloatArray.FromNumpy(w))
    if c is not None:
        curves.CreateDisplayColorPrimvar(c_interp).Set(Vt.Vec3fArray.FromNumpy(c))
    pv_api.CreatePrimvar("groom_guide", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.constant).Set(Vt.IntArray([guide]))
    if gid is not None:
        pv_api.CreatePrimvar("groom_group_id", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.uniform).Set(
            Vt.IntArray.FromNumpy(np.ascontiguousarray(gid, np.int32)))
    if sid is not None:
        pv_api.CreatePrimvar("groom_id", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.uniform).Set(
            Vt.IntArray.FromNumpy(np.ascontiguousarray(sid, np.int32)))
    if uv is not None:
        pv_api.CreatePrimvar("groom_root_uv", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.uniform).Set(
            Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(uv, np.float32)))
    pattr = curves.CreatePointsAttr()
    eattr = curves.CreateExtentAttr()
    rmax = 0.5 * float(w.max())
    flat = pts.reshape(T, C * V, 3)
    for t in range(T):
        tc = Usd.TimeCode.Default() if single else Usd.TimeCode(float(start_frame + t))
        pattr.Set(Vt.Vec3fArray.FromNumpy(flat[t]), tc)
        lo, hi = flat[t].min(0) - rmax, flat[t].max(0) + rmax
        eattr.Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]), tc)


def read_usd_curves(path: str | os.PathLike, prim_path: str | None = None) -> UsdCurves:
    """Read the first BasisCurves prim (or ``prim_path``) back: points per time sample.

    Raises :class:`UsdCurvesError` naming the file for anything USD cannot parse (also a corrupt value
    of a crate file, which USD reports only when it is read), non-finite points, or curves that are not
    one strand sequence (different vertex counts, a sample of another size)."""
    from pxr import Tf

    path = Path(path)
    if not path.is_file():
        raise UsdCurvesError(f"{path}: no such file")
    try:
        curves = _read_usd_curves(path, prim_path)
    except (Tf.ErrorException, ValueError, TypeError, RuntimeError, OverflowError) as e:
        if isinstance(e, UsdCurvesError):
            raise
        from .strands import _exception_text

        raise UsdCurvesError(f"{path}: not a readable USD file ({_exception_text(e)})") from None
    if not np.isfinite(curves.points).all():
        raise UsdCurvesError(f"{path}: the curve points hold NaN or Inf")
    return curves


def _read_usd_curves(path: Path, prim_path: str | None) -> UsdCurves:
    from pxr import Usd, UsdGeom

    from .strands import check_usd_crate

    check_usd_crate(path, UsdCurvesError)  # usd-core trusts a crate's counts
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
    counts = np.asarray(curves.GetCurveVertexCountsAttr().Get() or [], np.int64).reshape(-1)
    if len(counts) == 0 or (counts != counts[0]).any() or counts[0] < 1:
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
            got = f.shape[0] if f.ndim else 0  # a sample that is not an array of points (0-d)
            raise UsdCurvesError(f"{path}: a points sample has {got} points, the counts say {S * V}")
    pts = np.stack(frames).reshape(len(frames), S, V, 3)
    w = curves.GetWidthsAttr().Get()
    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
    col = pv.Get() if pv and pv.HasValue() else None
    return UsdCurves(pts, times, float(stage.GetTimeCodesPerSecond()),
                     None if w is None else np.asarray(w, np.float32),
                     None if col is None else np.asarray(col, np.float32).reshape(-1, 3),
                     float(UsdGeom.GetStageMetersPerUnit(stage)), str(UsdGeom.GetStageUpAxis(stage)))


class UsdGroom(NamedTuple):
    curves: dict  # prim name -> CurveSet (project frame: metres, y up), "strands" / "guides" for this SDK's files
    time_codes: np.ndarray  # [T] (empty for a file without time samples)
    fps: float
    meters_per_unit: float
    up_axis: str
    applied_schemas: list[str]  # API schemas on the root prim (e.g. "GroomAPI")


def read_usd_groom(path: str | os.PathLike) -> UsdGroom:
    """Every linear BasisCurves under the default prim (or the whole stage) as a
    :class:`~dgh_avatar.adapters.curve_sets.CurveSet` in the project frame (``metersPerUnit`` and
    ``upAxis`` undone), with the groom primvars :func:`write_usd_curves` writes (absent ones default:
    ids 0..C-1, group 0, no colour / root UV; widths per curve, the root vertex's for vertex widths)."""
    from pxr import Tf

    from .strands import _exception_text

    path = Path(path)
    if not path.is_file():
        raise UsdCurvesError(f"{path}: no such file")
    try:  # USD reports a corrupt crate value only when it is read; messages may quote invalid UTF-8
        groom = _read_usd_groom(path)
    except (Tf.ErrorException, ValueError, TypeError, RuntimeError, OverflowError) as e:
        if isinstance(e, UsdCurvesError):
            raise
        raise UsdCurvesError(f"{path}: not a readable USD groom ({_exception_text(e)})") from None
    for name, c in groom.curves.items():
        if not (np.isfinite(c.points).all() and np.isfinite(c.widths).all()):
            raise UsdCurvesError(f"{path}: curves {name!r} hold NaN or Inf points or widths")
    return groom


def _read_usd_groom(path: Path) -> UsdGroom:
    from pxr import Usd, UsdGeom

    from .curve_sets import CurveSet, up_rotation
    from .strands import check_usd_crate

    check_usd_crate(path, UsdCurvesError)  # usd-core trusts a crate's counts
    stage = Usd.Stage.Open(str(path))
    root = stage.GetDefaultPrim()
    prims = [p for p in (Usd.PrimRange(root) if root else stage.Traverse()) if p.IsA(UsdGeom.BasisCurves)]
    if not prims:
        raise UsdCurvesError(f"{path}: no BasisCurves prim in the file")
    mpu = float(UsdGeom.GetStageMetersPerUnit(stage))
    up = str(UsdGeom.GetStageUpAxis(stage))
    R = up_rotation(up)
    out, times = {}, np.zeros(0)
    for prim in prims:
        curves = UsdGeom.BasisCurves(prim)
        counts = np.asarray(curves.GetCurveVertexCountsAttr().Get() or [], np.int32)
        C, P = len(counts), int(counts.sum())
        pattr = curves.GetPointsAttr()
        ts = np.asarray(pattr.GetTimeSamples(), np.float64)
        raw = [pattr.Get(Usd.TimeCode(t)) for t in ts] if len(ts) else [pattr.Get()]
        frames = [np.asarray(f if f is not None else [], np.float64).reshape(-1, 3) for f in raw]
        if any(len(f) != P for f in frames):
            raise UsdCurvesError(f"{path}: {prim.GetPath()}: a points sample does not match curveVertexCounts ({P})")
        pts = (np.stack(frames) * mpu) @ R  # file units -> metres, file axes -> y up
        roots = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        pv = UsdGeom.PrimvarsAPI(prim)

        def per_curve(name: str, width: int):
            p = pv.GetPrimvar(name)
            if not p or not p.HasValue():
                return None
            v = np.asarray(p.Get(), np.float64 if width > 1 or name == "widths" else np.int64)
            v = v.reshape(-1, width) if width > 1 else v.reshape(-1)
            interp = str(p.GetInterpolation())
            if interp == "constant" or len(v) == 1:
                return np.repeat(v[:1], C, axis=0)
            if interp == "uniform" and len(v) == C:
                return v
            if interp in ("vertex", "varying") and len(v) == P:
                return v[roots]
            raise UsdCurvesError(f"{path}: {prim.GetPath()}: primvar {name} has {len(v)} values ({interp}) "
                                 f"for {C} curves of {P} points")

        w = per_curve("widths", 1)
        if w is None:
            wa = curves.GetWidthsAttr().Get()
            if wa is not None and len(wa):
                wa = np.asarray(wa, np.float64)
                w = np.repeat(wa[:1], C) if len(wa) == 1 else wa if len(wa) == C else wa[roots]
        guide = per_curve("groom_guide", 1)
        gid, sid = per_curve("groom_group_id", 1), per_curve("groom_id", 1)
        col, uv = per_curve("displayColor", 3), per_curve("groom_root_uv", 2)
        out[prim.GetName()] = CurveSet(
            prim.GetName(), pts.astype(np.float32), counts, bool(guide is not None and (guide > 0).all()),
            (np.zeros(C) if gid is None else gid).astype(np.int32), (np.arange(C) if sid is None else sid).astype(np.int32),
            ((np.zeros(C) if w is None else w) * mpu).astype(np.float32),
            None if col is None else col.astype(np.float32), None if uv is None else uv.astype(np.float32))
        if len(ts) > len(times):
            times = ts
    # the authored list, not GetAppliedSchemas(): that one drops schemas usd-core has no definition of
    listop = root.GetMetadata("apiSchemas") if root else None
    applied = [str(x) for x in listop.ApplyOperations([])] if listop else []
    return UsdGroom(out, times, float(stage.GetTimeCodesPerSecond()), mpu, up, applied)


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
    z = read_npz(path, UsdCurvesError, "strand sequence npz")  # bounded memory; damaged archives named
    key = "positions" if "positions" in z else "points"
    if key not in z or "fps" not in z:
        raise UsdCurvesError(f"{path}: not a strand sequence npz (needs 'positions' or 'points', and 'fps'; "
                             f"has {sorted(z.files)})")
    try:
        pos = _check_strands(z[key], str(path))
        fps = _check_fps(float(z["fps"]), str(path))
        T, S = pos.shape[:2]
        times = np.asarray(z["times"], np.float64).reshape(-1) if "times" in z else np.arange(T) / fps
        colors = np.asarray(z["colors"], np.float32).reshape(-1, 3) if "colors" in z else None
        thick = np.asarray(z["thickness"], np.float32).reshape(-1) if "thickness" in z else None
    except (TypeError, ValueError) as e:  # a non-scalar fps, text where numbers belong, colours not [S, 3]
        if isinstance(e, UsdCurvesError):
            raise
        raise UsdCurvesError(f"{path}: malformed strand sequence: {e}") from None
    if len(times) != T:
        raise UsdCurvesError(f"{path}: {len(times)} times for {T} frames")
    for what, a in (("colors", colors), ("thickness", thick)):
        if a is not None and len(a) != S:
            raise UsdCurvesError(f"{path}: {len(a)} {what} rows for {S} strands")
    return StrandSequence(pos, fps, times, colors, thick)
