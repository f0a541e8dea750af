"""Alembic grooms for Unreal Engine: animated curves with the attributes of Unreal's "Alembic for Grooms"
specification, through ``alembic3d`` (the PyAlembic bindings on PyPI; PyPI's ``alembic`` is an unrelated
database tool). Optional: without ``alembic3d`` every function raises :class:`AlembicUnavailable` with one
line saying how to install it, and the rest of the SDK works.

Convention (the file, as Unreal's importer reads it):
    ``/<name>`` is an ``IXform`` whose user properties hold the groom-scope attributes: ``groom_version_major``
    (int16, 1), ``groom_version_minor`` (int16, 5), ``groom_tool`` (string), and this SDK's own
    ``dgh_meters_per_unit`` (float64) and ``dgh_up_axis`` (string ``"Y"``/``"Z"``), which Unreal ignores (its
    importer reads only ``groom_*`` names). Under it, one ``ICurves`` per curve set: ``strands`` (render
    strands, ``groom_guide = 0``) and, when given, ``guides`` (simulation guides, ``groom_guide = 1``).
    Curves are linear, non-periodic, the root first; positions are **one sample per frame** on a uniform
    time sampling (``1 / fps`` seconds per frame, the first at ``start_frame / fps``). The standard
    ``widths`` (vertex scope: the importer's tested path) hold each strand's diameter. Arbitrary geometry
    parameters (``.arbGeomParams``), written with the first sample:

    ===================  =========  =======  =====================================================
    name                 type       scope    meaning
    ===================  =========  =======  =====================================================
    ``groom_guide``      int32      uniform  1 for a guide curve, 0 for a render strand
    ``groom_group_id``   int32      uniform  hair group of the curve (Unreal makes one group per id)
    ``groom_id``         int32      uniform  strand id (guides and strands numbered separately)
    ``groom_width``      float32    uniform  strand diameter, file units
    ``groom_color``      float32x3  vertex   linear RGB (the strand's colour at each of its vertices)
    ``groom_root_uv``    float32x2  uniform  root UV on the scalp (only when given)
    ===================  =========  =======  =====================================================

    Units and axes: Alembic has no unit field; Unreal takes one file unit as one centimetre and, with its
    default import conversion, a y-up file. So files are written in **centimetres, y-up** by default
    (``units="cm"``: metres x 100); ``units="m"``/``"mm"`` and ``up="Z"`` (a proper rotation +90 degrees
    about x: ``(x, y, z) -> (x, -z, y)``, the avatar then faces -y as in Blender) are the switches.
    Widths scale with the positions. Reading converts back to the project frame (metres, y up) with the
    file's ``dgh_*`` properties, or with ``units``/``up`` given by the caller, or else assumes Unreal's
    convention (centimetres, y up).

Problems raise :class:`AlembicError` (a ``ValueError``) naming the file.
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from dgh_avatar.errors import DGHError
from dgh_avatar.io_utils import atomic_write

from .curve_sets import UNITS, CurveSet, Units, UpAxis, normalise_up, up_rotation

__all__ = ["AlembicError", "AlembicUnavailable", "AbcCurveSet", "AbcGroom", "UNITS", "alembic_available",
           "read_alembic_frame", "read_alembic_groom", "require_alembic", "write_alembic_groom", "write_groom_abc"]

GROOM_VERSION = (1, 5)
"""(major, minor) of Unreal's Alembic groom specification written to ``groom_version_major/minor``."""

_INSTALL = "pip install alembic3d"


class AlembicError(ValueError, DGHError):
    """An Alembic file that cannot be read or written as asked; the message names the file."""


class AlembicUnavailable(AlembicError, ImportError):
    """``alembic3d`` is not installed; the message is one line saying how to install it."""


def _abc():
    """The alembic3d modules (Abc, AbcGeom, AbcCoreAbstract) and imath, or one clear error."""
    try:
        import alembic3d  # noqa: F401
        import imath
        from alembic3d import Abc, AbcCoreAbstract, AbcGeom
    except ImportError as e:
        raise AlembicUnavailable(f"Alembic grooms need the alembic3d package ({_INSTALL}); "
                                 f"it could not be imported here ({e})") from None
    return Abc, AbcGeom, AbcCoreAbstract, imath


def require_alembic() -> None:
    """Raise :class:`AlembicUnavailable` (one line: how to install it) unless ``alembic3d`` imports."""
    _abc()


def alembic_available() -> bool:
    """Whether ``alembic3d`` can be imported (Alembic reading and writing work)."""
    try:
        _abc()
    except AlembicUnavailable:
        return False
    return True


AbcCurveSet = CurveSet  # one ICurves object (see :class:`.curve_sets.CurveSet`)


class AbcGroom(NamedTuple):
    curves: dict[str, AbcCurveSet]  # "strands", "guides" (as in the file)
    times: np.ndarray  # [T] seconds of the samples
    fps: float
    version: tuple[int, int] | None  # groom_version_major/minor, None when absent
    tool: str | None
    meters_per_unit: float  # of the file (as declared or assumed)
    up_axis: str  # of the file ("Y" or "Z")
    declared: bool  # whether units/up came from the file's dgh_* properties


@dataclass
class _Set:
    name: str
    points: np.ndarray  # [T, P, 3] float64, project frame
    counts: np.ndarray  # [C]
    guide: bool
    group_ids: np.ndarray
    ids: np.ndarray
    widths: np.ndarray
    colors: np.ndarray | None
    root_uv: np.ndarray | None


def _as_frames(where: str, what: str, strands) -> tuple[np.ndarray, np.ndarray]:
    """``[T, S, V, 3]`` / ``[S, V, 3]`` arrays or a list of ``[V_i, 3]`` (one frame) -> points [T, P, 3], counts."""
    if isinstance(strands, (list, tuple)):
        parts = [np.asarray(s, np.float64) for s in strands]
        if not parts or any(p.ndim != 2 or p.shape[1] != 3 for p in parts):
            raise AlembicError(f"{where}: {what} must be [T, S, V, 3], [S, V, 3] or a list of [V_i, 3] arrays")
        counts = np.array([len(p) for p in parts], np.int32)
        pts = np.concatenate(parts)[None]
    else:
        a = np.asarray(strands, np.float64)
        if a.ndim == 3:
            a = a[None]
        if a.ndim != 4 or a.shape[-1] != 3:
            raise AlembicError(f"{where}: {what} must be [T, S, V, 3] or [S, V, 3], got {list(np.shape(strands))}")
        counts = np.full(a.shape[1], a.shape[2], np.int32)
        pts = a.reshape(a.shape[0], -1, 3)
    if len(counts) == 0 or pts.shape[0] == 0:
        raise AlembicError(f"{where}: {what} has no curves or no frames")
    if (counts < 2).any():
        raise AlembicError(f"{where}: {what}: curve {int(np.argmax(counts < 2))} has fewer than 2 vertices")
    if not np.isfinite(pts).all():
        raise AlembicError(f"{where}: {what} has non-finite positions")
    return pts, counts


def _per_curve(where: str, what: str, value, n: int, width: int | None, dtype, default=None) -> np.ndarray | None:
    if value is None:
        if default is None:
            return None
        value = default
    a = np.asarray(value, dtype)
    shape = (n,) if width is None else (n, width)
    if a.ndim == (0 if width is None else 1):
        a = np.broadcast_to(a, shape)
    if a.shape != shape:
        raise AlembicError(f"{where}: {what} must be one value or one per curve {list(shape)}, got {list(a.shape)}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise AlembicError(f"{where}: {what} has non-finite values")
    return np.ascontiguousarray(a)


def _file_map(units: str, up: str, where: str) -> tuple[np.ndarray, float]:
    """(3x3 rotation project -> file, file units per metre)."""
    if units not in UNITS:
        raise AlembicError(f"{where}: units must be one of {sorted(UNITS)}, got {units!r}")
    try:
        return up_rotation(up), 1.0 / UNITS[units]
    except ValueError as e:
        raise AlembicError(f"{where}: {e}") from None


def write_alembic_groom(path: str | os.PathLike, strands, *, guides=None, fps: float = 30.0, start_frame: int = 0,
                        widths: float | np.ndarray = 7e-5, colors: np.ndarray | None = None,
                        root_uv: np.ndarray | None = None, group_ids: int | np.ndarray = 0,
                        strand_ids: np.ndarray | None = None, guide_widths: float | np.ndarray | None = None,
                        guide_colors: np.ndarray | None = None, guide_root_uv: np.ndarray | None = None,
                        guide_group_ids: int | np.ndarray = 0, guide_ids: np.ndarray | None = None,
                        units: Units = "cm", up: UpAxis = "Y", name: str = "hair",
                        tool: str = "dgh-avatar") -> Path:
    """Write render ``strands`` (and optional simulation ``guides``) as an Unreal groom Alembic file.

    Args:
        strands: ``[T, S, V, 3]`` (one sample per frame), ``[S, V, 3]`` or a list of ``[V_i, 3]`` arrays (one
            frame, vertex counts may differ), metres in the project frame (y up).
        guides: the same for guide curves (their own count), written as the ``guides`` object.
        widths / guide_widths: strand diameters in metres, one value or one per curve (guides default to the
            strands' mean width).
        colors / guide_colors: linear RGB ``[3]`` or ``[S, 3]``; root_uv: ``[S, 2]``; group_ids: the hair
            group (one value or per curve); strand_ids / guide_ids: ``groom_id`` (default 0..S-1).
        units, up: the file's convention (module docstring); default centimetres, y up (Unreal's).
    The file is written to a temporary and renamed into place. Returns the path.
    """
    Abc, AbcGeom, AbcCoreAbstract, imath = _abc()
    path = Path(path)
    where = str(path)
    if path.suffix.lower() != ".abc":
        raise AlembicError(f"{where}: an Alembic file needs the .abc extension")
    fps = float(fps)
    if not (np.isfinite(fps) and fps > 0):
        raise AlembicError(f"{where}: fps must be positive, got {fps}")
    R, k = _file_map(units, up, where)
    sets: list[_Set] = []
    pts, counts = _as_frames(where, "strands", strands)
    S = len(counts)
    w = _per_curve(where, "widths", widths, S, None, np.float64)
    sets.append(_Set("strands", pts, counts, False, _per_curve(where, "group_ids", group_ids, S, None, np.int32),
                     _per_curve(where, "strand_ids", strand_ids, S, None, np.int32, np.arange(S)), w,
                     _per_curve(where, "colors", colors, S, 3, np.float64),
                     _per_curve(where, "root_uv", root_uv, S, 2, np.float64)))
    if guides is not None:
        gp, gc = _as_frames(where, "guides", guides)
        if gp.shape[0] != pts.shape[0]:
            raise AlembicError(f"{where}: guides have {gp.shape[0]} frames, strands {pts.shape[0]}")
        G = len(gc)
        sets.append(_Set("guides", gp, gc, True, _per_curve(where, "guide_group_ids", guide_group_ids, G, None, np.int32),
                         _per_curve(where, "guide_ids", guide_ids, G, None, np.int32, np.arange(G)),
                         _per_curve(where, "guide_widths", guide_widths, G, None, np.float64, float(w.mean())),
                         _per_curve(where, "guide_colors", guide_colors, G, 3, np.float64),
                         _per_curve(where, "guide_root_uv", guide_root_uv, G, 2, np.float64)))
    for s in sets:
        if (s.widths < 0).any():
            raise AlembicError(f"{where}: {s.name} widths must be >= 0")
        if (s.group_ids < 0).any() or (s.ids < 0).any():
            raise AlembicError(f"{where}: {s.name} group ids and ids must be >= 0 (Unreal's range)")
    T = pts.shape[0]
    with atomic_write(path) as tmp:
        _write(str(tmp), sets, T, fps, start_frame, R, k, units, up, name, tool, Abc, AbcGeom, AbcCoreAbstract, imath)
    return path


def _write(tmp: str, sets: list[_Set], T: int, fps: float, start_frame: int, R: np.ndarray, k: float,
           units: str, up: str, name: str, tool: str, Abc, AbcGeom, AbcCoreAbstract, imath) -> None:
    """The archive itself; every Alembic object lives in this frame so the file is closed on return."""
    GS = AbcGeom.GeometryScope
    archive = Abc.OArchive(tmp)
    tsi = archive.addTimeSampling(AbcCoreAbstract.TimeSampling(1.0 / fps, start_frame / fps))
    xform = AbcGeom.OXform(archive.getTop(), _abc_name(name))
    props = xform.getSchema().getUserProperties()
    Abc.OInt16Property(props, "groom_version_major").setValue(GROOM_VERSION[0])
    Abc.OInt16Property(props, "groom_version_minor").setValue(GROOM_VERSION[1])
    Abc.OStringProperty(props, "groom_tool").setValue(tool)
    Abc.ODoubleProperty(props, "dgh_meters_per_unit").setValue(UNITS[units])
    Abc.OStringProperty(props, "dgh_up_axis").setValue(normalise_up(up))

    def f32(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(a, np.float32)

    for s in sets:
        obj = AbcGeom.OCurves(xform, s.name, tsi)
        schema = obj.getSchema()
        arb = schema.getArbGeomParams()
        C = len(s.counts)
        nverts = imath.IntArrayFromBuffer(np.ascontiguousarray(s.counts, np.int32))
        w_file = s.widths * k
        vertex_widths = AbcGeom.OFloatGeomParamSample(imath.FloatArrayFromBuffer(f32(np.repeat(w_file, s.counts))),
                                                      GS.kVertexScope)
        file_pts = s.points @ R.T * k  # [T, P, 3]
        for t in range(T):
            sample = AbcGeom.OCurvesSchemaSample(imath.V3fArrayFromBuffer(f32(file_pts[t])), nverts,
                                                 AbcGeom.CurveType.kLinear, AbcGeom.CurvePeriodicity.kNonPeriodic,
                                                 vertex_widths)
            schema.set(sample)
        params = [("groom_guide", "Int32", np.full(C, int(s.guide), np.int32), GS.kUniformScope),
                  ("groom_group_id", "Int32", s.group_ids, GS.kUniformScope),
                  ("groom_id", "Int32", s.ids, GS.kUniformScope),
                  ("groom_width", "Float", w_file, GS.kUniformScope)]
        if s.colors is not None:
            params.append(("groom_color", "V3f", np.repeat(s.colors, s.counts, axis=0), GS.kVertexScope))
        if s.root_uv is not None:
            params.append(("groom_root_uv", "V2f", s.root_uv, GS.kUniformScope))
        for pname, kind, values, scope in params:
            param = getattr(AbcGeom, f"O{kind}GeomParam")(arb, pname, False, scope, 1)
            if kind == "Int32":
                arr = imath.IntArrayFromBuffer(np.ascontiguousarray(values, np.int32))
            else:
                arr = getattr(imath, f"{kind}ArrayFromBuffer" if kind != "Float" else "FloatArrayFromBuffer")(f32(values))
            param.set(getattr(AbcGeom, f"O{kind}GeomParamSample")(arr, scope))


def _abc_name(name: str) -> str:
    n = "".join(ch if ch.isalnum() or ch == "_" else "_" for ch in name) or "hair"
    return n


# ====================================================================== reading
def _array(x) -> np.ndarray:
    return np.array(memoryview(x))


def read_alembic_groom(path: str | os.PathLike, units: Units | None = None, up: UpAxis | None = None) -> AbcGroom:
    """Read every ``ICurves`` of an Alembic file (any depth), every time sample, in the project frame.

    ``units``/``up`` override the file's convention (module docstring); by default the file's ``dgh_*``
    properties decide, else centimetres and y up (Unreal's). Curve sets come back under their object names
    (``strands``, ``guides`` for this SDK's files; a name seen twice gets a ``_<n>`` suffix). A curve set
    without ``groom_guide`` counts as render strands; without ``groom_width`` its ``widths`` are used;
    colours are read from ``groom_color`` (vertex or uniform scope). Parent ``IXform`` transforms are
    applied (their first sample; a ``UserWarning`` when they are animated), cubic curves are read as the
    polylines of their control points (with a ``UserWarning``), animated topology is refused.
    """
    Abc, AbcGeom, AbcCoreAbstract, imath = _abc()
    path = Path(path)
    if not path.is_file():
        raise AlembicError(f"{path}: no such file")
    try:
        archive = Abc.IArchive(str(path))
    except Exception as e:  # alembic3d raises RuntimeError for files it cannot parse
        raise AlembicError(f"{path}: not a readable Alembic file ({str(e).strip()[:200]})") from None
    top = archive.getTop()
    meta = {"version": [None, None], "tool": None, "mpu": None, "up": None}
    found: list = []

    def visit(obj, parent: np.ndarray) -> None:
        md = obj.getMetaData()
        world = parent
        if AbcGeom.IXform.matches(md):
            x = AbcGeom.IXform(obj, Abc.WrapExistingFlag.kWrapExisting)
            schema = x.getSchema()
            _groom_props(schema.getUserProperties(), meta, Abc)
            sample = schema.getValue()  # the first sample: animated transforms are not followed
            m = sample.getMatrix()
            local = np.array([[m[i][j] for j in range(4)] for i in range(4)], np.float64)
            # Alembic matrices act on row vectors (p' = p M): the child's matrix comes first
            world = local if not sample.getInheritsXforms() else local @ parent
            if not schema.isConstant() and not meta.get("warned_xform"):
                meta["warned_xform"] = True
                warnings.warn(f"{path}: animated Xform {obj.getFullName()}: its first sample is applied to every "
                              f"frame", UserWarning, stacklevel=4)
        elif AbcGeom.ICurves.matches(md):
            found.append((AbcGeom.ICurves(obj, Abc.WrapExistingFlag.kWrapExisting), parent))
        for child in obj.children:
            visit(child, world)

    try:
        return _read_groom(path, top, visit, found, meta, units, up, Abc, AbcGeom)
    except RuntimeError as e:  # alembic3d turns the library's exceptions (corrupt streams) into RuntimeError
        last = [ln for ln in str(e).strip().splitlines() if ln.strip()]
        raise AlembicError(f"{path}: corrupt Alembic data ({(last[-1] if last else 'unreadable')[:200]})") from None


def _read_groom(path: Path, top, visit, found: list, meta: dict, units, up, Abc, AbcGeom) -> AbcGroom:
    visit(top, np.eye(4))
    if not found:
        raise AlembicError(f"{path}: no curves (ICurves) in the file; a groom is stored as Alembic curves")
    declared = meta["mpu"] is not None and meta["up"] is not None
    if units is not None and units not in UNITS:
        raise AlembicError(f"{path}: units must be one of {sorted(UNITS)}, got {units!r}")
    mpu = UNITS[units] if units is not None else (meta["mpu"] if meta["mpu"] is not None else UNITS["cm"])
    if not (np.isfinite(mpu) and mpu > 0):
        raise AlembicError(f"{path}: dgh_meters_per_unit is {mpu}; it must be a positive number")
    up_axis = str(up if up is not None else (meta["up"] or "Y")).upper().lstrip("+")
    R, _ = _file_map("m", up_axis, str(path))
    curves: dict[str, AbcCurveSet] = {}
    times = None
    fps = 30.0
    for c, xf in found:
        cs, ts, f = _read_curves(path, c, xf, R, mpu, Abc, AbcGeom)
        key = cs.name
        n = 1
        while key in curves:
            n += 1
            key = f"{cs.name}_{n}"
        curves[key] = cs._replace(name=key)
        if times is None or len(ts) > len(times):
            times, fps = ts, f
    major, minor = meta["version"]
    version = (int(major), int(minor)) if major is not None and minor is not None else None
    return AbcGroom(curves, times, fps, version, meta["tool"], float(mpu), up_axis, declared)


def _groom_props(props, meta: dict, Abc) -> None:
    if not props or not props.valid():
        return
    for i in range(props.getNumProperties()):
        h = props.getPropertyHeader(i)
        nm = h.getName()
        if not h.isScalar():
            continue
        if nm in ("groom_version_major", "groom_version_minor") and meta["version"][nm.endswith("minor")] is None:
            dt = str(h.getDataType())
            cls = {"int16_t": Abc.IInt16Property, "int32_t": Abc.IInt32Property}.get(dt)
            if cls is not None:
                meta["version"][nm.endswith("minor")] = cls(props, nm).getValue()
        elif nm == "groom_tool" and meta["tool"] is None and str(h.getDataType()) == "string":
            meta["tool"] = Abc.IStringProperty(props, nm).getValue()
        elif nm == "dgh_meters_per_unit" and meta["mpu"] is None:
            meta["mpu"] = float(Abc.IDoubleProperty(props, nm).getValue())
        elif nm == "dgh_up_axis" and meta["up"] is None:
            meta["up"] = Abc.IStringProperty(props, nm).getValue()


def _read_curves(path: Path, curves, xform: np.ndarray, R: np.ndarray, mpu: float, Abc, AbcGeom):
    schema = curves.getSchema()
    name = curves.getName()
    n = schema.getNumSamples()
    ts = schema.getTimeSampling()
    times = np.array([ts.getSampleTime(i) for i in range(n)], np.float64)
    tpc = ts.getTimeSamplingType().getTimePerCycle()
    fps = 1.0 / tpc if tpc and np.isfinite(tpc) and tpc > 0 else 30.0
    frames, counts = [], None
    # ISampleSelector by time: alembic3d resolves a Python int to the time overload, not the index one
    first = Abc.ISampleSelector(float(times[0])) if n else Abc.ISampleSelector()
    first_type = []
    for i in range(n):
        s = schema.getValue(Abc.ISampleSelector(float(times[i])))
        if i == 0:
            first_type.append(s.getType())
        c = _array(s.getCurvesNumVertices()).astype(np.int32)
        if counts is None:
            counts = c
        elif not np.array_equal(c, counts):
            raise AlembicError(f"{path}: {name}: sample {i} changes the curve topology (animated topology "
                               f"is not a strand sequence)")
        p = _array(s.getPositions()).astype(np.float64).reshape(-1, 3)
        if len(p) != int(counts.sum()):
            raise AlembicError(f"{path}: {name}: sample {i} has {len(p)} points, the vertex counts say {int(counts.sum())}")
        frames.append(p)
    if counts is None or len(counts) == 0:
        raise AlembicError(f"{path}: {name}: no curves")
    C, P = len(counts), int(counts.sum())
    pts = np.stack(frames)
    if not np.array_equal(xform, np.eye(4)):  # the parents' transforms (none in this SDK's files)
        pts = pts @ xform[:3, :3] + xform[3, :3]
    pts = (pts * mpu) @ R  # file -> metres, then back to y up (R is project -> file)
    kind = str(first_type[0]) if first_type else "kLinear"
    if kind != "kLinear":
        warnings.warn(f"{path}: {name}: {kind} curves; their control points are read as polyline vertices",
                      UserWarning, stacklevel=4)
    arb = schema.getArbGeomParams()
    params = {}
    if arb and arb.valid():
        for i in range(arb.getNumProperties()):
            h = arb.getPropertyHeader(i)
            params[h.getName()] = h

    def read(pname: str, width: int | None):
        h = params.get(pname)
        if h is None:
            return None
        dt = h.getDataType()
        pod, extent = str(dt.getPod()), int(dt.getExtent())
        kind = {("kInt32POD", 1): "Int32", ("kInt16POD", 1): "Int16", ("kInt8POD", 1): "Char",
                ("kFloat32POD", 1): "Float", ("kFloat64POD", 1): "Double",
                ("kFloat32POD", 2): "V2f", ("kFloat64POD", 2): "V2d",
                ("kFloat32POD", 3): "V3f" if "rgb" not in str(h.getMetaData().get("interpretation")) else "C3f",
                ("kFloat64POD", 3): "V3d"}.get((pod, extent))
        if kind is None or (width or 1) != extent:
            raise AlembicError(f"{path}: {name}.{pname}: unsupported type {pod} x{extent}")
        p = getattr(AbcGeom, f"I{kind}GeomParam")(arb, pname)
        vals = p.getExpandedValue(first).getVals()
        a = np.array([tuple(v) for v in vals], np.float64) if kind == "C3f" else _array(vals)
        scope = str(p.getScope())
        return _to_curves(path, name, pname, a, scope, counts, C, P)

    guide = read("groom_guide", None)
    is_guide = bool(guide is not None and len(guide) and (guide > 0).all())
    gw = read("groom_width", None)
    if gw is None:
        wp = schema.getWidthsParam()
        if wp and wp.valid():
            wv = _array(wp.getExpandedValue(first).getVals()).astype(np.float64)
            gw = _to_curves(path, name, "widths", wv, str(wp.getScope()), counts, C, P)
    widths = (np.zeros(C) if gw is None else gw) * mpu
    group = read("groom_group_id", None)
    ids = read("groom_id", None)
    cs = AbcCurveSet(name, pts.astype(np.float32), counts, is_guide,
                     (np.zeros(C) if group is None else group).astype(np.int32),
                     (np.arange(C) if ids is None else ids).astype(np.int32), widths.astype(np.float32),
                     _maybe32(read("groom_color", 3)), _maybe32(read("groom_root_uv", 2)))
    return cs, times, fps


def _maybe32(a):
    return None if a is None else np.asarray(a, np.float32)


def _to_curves(path, name, pname, a: np.ndarray, scope: str, counts: np.ndarray, C: int, P: int) -> np.ndarray:
    """Values of any scope -> one per curve (vertex scope: the root vertex's value)."""
    if len(a) == C and scope != "kVertexScope":
        return a
    if len(a) == P:
        return a[np.concatenate([[0], np.cumsum(counts)[:-1]])]
    if len(a) == 1:
        return np.repeat(a, C, axis=0)
    raise AlembicError(f"{path}: {name}.{pname}: {len(a)} values ({scope}) for {C} curves of {P} points")


def groom_strands_of(groom: AbcGroom) -> AbcCurveSet:
    """The render strands of a groom file (the first non-guide set, else the first set)."""
    sets: Sequence[AbcCurveSet] = list(groom.curves.values())
    return next((c for c in sets if not c.guide), sets[0])


# ====================================================================== strand-file glue (adapters/strands.py)
GROOM_EXTRA_KEYS = ("group_id", "root_uv", "groom_id")
"""``Groom.extras`` keys that :func:`read_alembic_frame` fills and :func:`write_groom_abc` writes back."""


class AbcFrame(NamedTuple):
    """One frame of a groom file's render strands, for :func:`dgh_avatar.adapters.strands.read_strands`."""

    points: np.ndarray  # [P, 3] float32, metres, y up
    counts: np.ndarray  # [S] int64
    colors: np.ndarray | None  # [S, 3]
    widths: np.ndarray  # [S] metres
    extras: dict[str, np.ndarray]  # GROOM_EXTRA_KEYS present in the file, [S] or [S, 2]
    name: str | None
    meta: dict  # JSON-serialisable facts for strands_info


def read_alembic_frame(path: str | os.PathLike, frame: int = 0) -> AbcFrame:
    """The render strands (guides when the file has no strands) of sample ``frame``, in metres, y up."""
    g = read_alembic_groom(path)
    cs = groom_strands_of(g)
    if not -len(cs.points) <= frame < len(cs.points):
        raise AlembicError(f"{path}: frame {frame} of {len(cs.points)} samples")
    extras = {"group_id": cs.group_ids, "groom_id": cs.ids}
    if cs.root_uv is not None:
        extras["root_uv"] = cs.root_uv
    meta = {"curve_sets": {k: {"curves": len(c.counts), "guide": c.guide} for k, c in g.curves.items()},
            "read": cs.name, "samples": len(cs.points), "fps": g.fps,
            "groom_version": list(g.version) if g.version else None, "groom_tool": g.tool,
            "meters_per_unit": g.meters_per_unit, "up_axis": g.up_axis,
            "units_declared": g.declared, "converted_to": "metres, y up"}
    return AbcFrame(cs.points[frame], cs.counts.astype(np.int64), cs.colors, cs.widths, extras,
                    Path(path).stem, meta)


def write_groom_abc(path: str | os.PathLike, groom, units: Units = "cm", up: UpAxis = "Y") -> Path:
    """A :class:`~dgh_avatar.groom.Groom` as a one-sample groom file: its strands (any vertex counts),
    thickness as widths, colours, and ``extras`` ``group_id`` / ``groom_id`` / ``root_uv`` when present."""
    ex = groom.extras
    return write_alembic_groom(path, list(groom.strands), widths=groom.thickness, colors=groom.colors,
                               root_uv=ex.get("root_uv"), group_ids=ex.get("group_id", 0),
                               strand_ids=ex.get("groom_id"), units=units, up=up, name=groom.name)
