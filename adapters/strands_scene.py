"""Strand readers and writers for scene formats: USD (``.usda``/``.usdc``/``.usd``) and Alembic
(``.abc``); see :mod:`dgh_avatar.adapters.strands`."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np

from dgh_avatar.groom import Groom

from .strands_common import StrandFormatError, _RawStrands, _exception_text
from .strands_ply import _format_rows


def _read_usd(path: Path) -> _RawStrands:
    """:func:`_read_usd_stage`, with USD's own failures (``Tf.ErrorException`` of a corrupt crate value,
    which comes only when the value is read, or a text layer's bad UTF-8) as :class:`StrandFormatError`."""
    try:
        from pxr import Tf
    except ImportError as e:  # the optional `usd` extra
        raise StrandFormatError(path, "reading USD needs the usd-core package (pip install usd-core)") from e
    try:
        return _read_usd_stage(path)
    except (Tf.ErrorException, ValueError, TypeError, RuntimeError, OverflowError) as e:
        if isinstance(e, StrandFormatError):
            raise
        raise StrandFormatError(path, f"not a readable USD file ({_exception_text(e)})") from None


_CRATE_COUNTED = (b"TOKENS", b"FIELDS", b"FIELDSETS", b"PATHS", b"SPECS", b"STRINGS")
_CRATE_MAX_PER_BYTE = 1024
"""Entries a crate section can hold per byte: USD's integer coding takes >= 2 bits an entry, and LZ4 on top
expands at most ~255x; a count beyond that is a corrupt file."""


def check_usd_crate(path: Path, error) -> None:
    """Bound a ``.usdc`` crate file's section counts by their sizes before USD opens it: usd-core trusts
    them, and one flipped bit in the SPECS count (16.7M specs in a 69-byte section of a 1.4 KB file) kept
    it busy for 99 s allocating. Text layers and other files pass through (USD checks those itself)."""
    with open(path, "rb") as f:
        head = f.read(24)
        if len(head) < 24 or head[:8] != b"PXR-USDC":
            return
        size = path.stat().st_size
        (toc,) = struct.unpack_from("<q", head, 16)
        if not 24 <= toc <= size - 8:
            raise error(f"{path}: corrupt USD crate file (table of contents at {toc} in a {size}-byte file)")
        f.seek(toc)
        (n,) = struct.unpack("<q", f.read(8))
        if not 0 <= n <= (size - toc - 8) // 32:
            raise error(f"{path}: corrupt USD crate file ({n} sections in the table of contents)")
        sections = [struct.unpack("<16sqq", f.read(32)) for _ in range(n)]
        for name, start, nbytes in sections:
            name = name.rstrip(b"\0")
            if start < 0 or nbytes < 0 or start + nbytes > size:
                raise error(f"{path}: corrupt USD crate file (section {name!r} at {start}+{nbytes} of {size} bytes)")
            if name in _CRATE_COUNTED and nbytes >= 8:
                f.seek(start)
                (count,) = struct.unpack("<Q", f.read(8))
                if count > _CRATE_MAX_PER_BYTE * nbytes:
                    raise error(f"{path}: corrupt USD crate file (section {name.decode(errors='replace')} declares "
                                f"{count} entries in {nbytes} bytes)")


def _read_usd_stage(path: Path) -> _RawStrands:
    """The first ``BasisCurves`` prim of a USD file (``.usda`` text, ``.usdc``/``.usd`` crate), at its
    earliest time sample. Curves keep their own vertex counts; ``widths`` and
    ``primvars:displayColor`` are read at any interpolation (constant, uniform = per curve, vertex
    or varying = per point). Cubic curves are read as the polylines of their control points (a
    ``UserWarning`` says so). ``metersPerUnit``, ``upAxis`` and the curve type go to the meta that
    :func:`strands_info` shows; positions stay in the file's units (``scale`` converts, as for
    every format)."""
    try:
        from pxr import Usd, UsdGeom
    except ImportError as e:  # the optional `usd` extra
        raise StrandFormatError(path, "reading USD needs the usd-core package (pip install usd-core)") from e
    check_usd_crate(path, lambda msg: StrandFormatError(path, msg.removeprefix(f"{path}: ")))
    try:
        stage = Usd.Stage.Open(str(path))
    except Exception as e:  # pxr raises Tf.ErrorException for unparsable layers
        raise StrandFormatError(path, f"not a readable USD file ({_exception_text(e)})") from None
    if stage is None:
        raise StrandFormatError(path, "not a readable USD file")
    prim = next((q for q in stage.Traverse() if q.IsA(UsdGeom.BasisCurves)), None)
    if prim is None:
        raise StrandFormatError(path, "no BasisCurves prim in the file (hair curves are exported as BasisCurves)")
    curves = UsdGeom.BasisCurves(prim)
    counts = np.asarray(curves.GetCurveVertexCountsAttr().Get() or [], np.int64)
    if len(counts) == 0:
        raise StrandFormatError(path, f"{prim.GetPath()}: the file holds 0 curves (empty groom)")
    if (counts < 0).any():
        i = int(np.argmax(counts < 0))
        raise StrandFormatError(path, f"{prim.GetPath()}: curve {i} has a negative vertex count {int(counts[i])}")
    pattr = curves.GetPointsAttr()
    samples = pattr.GetTimeSamples()
    tc = Usd.TimeCode(samples[0]) if samples else Usd.TimeCode.Default()
    raw_pts = pattr.Get(tc)
    pts = np.asarray(raw_pts if raw_pts is not None else [], np.float32).reshape(-1, 3)
    if len(pts) != int(counts.sum()):
        raise StrandFormatError(path, f"{prim.GetPath()}: curveVertexCounts sum to {int(counts.sum())} points, "
                                      f"'points' has {len(pts)}")
    S, P = len(counts), len(pts)
    raw = _RawStrands("usd", counts, np.ascontiguousarray(pts))
    kind = str(curves.GetTypeAttr().Get() or "cubic")  # USD's fallback type is cubic
    raw.meta = {"prim": str(prim.GetPath()), "type": kind, "metersPerUnit": float(UsdGeom.GetStageMetersPerUnit(stage)),
                "upAxis": str(UsdGeom.GetStageUpAxis(stage)), "time_samples": len(samples)}
    if kind != "linear":
        import warnings

        basis = str(curves.GetBasisAttr().Get() or "bezier")
        raw.meta["basis"] = basis
        warnings.warn(f"{path}: {kind} {basis} curves; their control points are read as polyline vertices",
                      UserWarning, stacklevel=4)

    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
    found = [("thickness", curves.GetWidthsAttr().Get(tc), str(curves.GetWidthsInterpolation()), "widths", 1)]
    if pv and pv.HasValue():
        found.append(("colors", pv.Get(tc), str(pv.GetInterpolation()), "displayColor", 3))
    for attr, value, interp, what, width in found:
        if value is None or not len(value):
            continue
        v = np.asarray(value, np.float32).reshape((-1, width) if width > 1 else (-1,))
        if interp in ("vertex", "varying") and len(v) == P:
            setattr(raw, f"point_{attr}", v)
        elif interp == "constant" or len(v) == 1:
            setattr(raw, attr, np.repeat(v[:1], S, axis=0))
        elif interp == "uniform" and len(v) == S:
            setattr(raw, attr, v)
        else:
            raise StrandFormatError(path, f"{prim.GetPath()}: {len(v)} {what} values with {interp!r} interpolation "
                                          f"for {S} curves of {P} points")
        setattr(raw, f"has_{attr}", True)
    raw.name = prim.GetParent().GetName() if prim.GetParent() and prim.GetParent().GetName() else None
    return raw


def _read_abc(path: Path) -> _RawStrands:
    """Alembic curves (alembic3d): :func:`dgh_avatar.adapters.alembic.read_alembic_frame`, frame 0 of the
    render strands, already in metres and y up (Alembic has no unit field; see that module)."""
    from .alembic import AlembicError, read_alembic_frame

    try:
        f = read_alembic_frame(path)
    except AlembicError as e:
        raise StrandFormatError(path, str(e).removeprefix(f"{path}: ")) from None
    return _RawStrands("abc", f.counts, f.points, colors=f.colors, thickness=f.widths, extras=f.extras,
                       name=f.name, has_colors=f.colors is not None, has_thickness=True, meta=f.meta)


def _write_abc(path: Path, tmp: Path, groom: Groom, binary: bool) -> None:
    """:func:`dgh_avatar.adapters.alembic.write_groom_abc` without unit conversion (like every format here):
    metres, tagged ``dgh_meters_per_unit = 1`` so that :func:`read_strands` gets the same bits back."""
    from .alembic import AlembicError, write_groom_abc

    try:
        write_groom_abc(tmp, groom, units="m")
    except AlembicError as e:
        raise StrandFormatError(path, str(e).removeprefix(f"{tmp}: ")) from None


def _usd_name(name: str) -> str:
    n = re.sub(r"[^A-Za-z0-9_]", "_", name) or "groom"
    return "_" + n if n[0].isdigit() else n


def _floats(a: np.ndarray) -> str:
    # %.9g round-trips float32
    return "".join(_format_rows("%.9g", [np.asarray(a, np.float32).reshape(-1)], ", "))


def _tuples(a: np.ndarray) -> str:
    a = np.asarray(a, np.float32).reshape(-1, 3)
    return "".join(_format_rows("(%.9g, %.9g, %.9g)", [a[:, 0], a[:, 1], a[:, 2]], ", "))


def _write_usda(path: Path, tmp: Path, groom: Groom, binary: bool) -> None:
    name = _usd_name(groom.name)
    lo, hi = groom.bounds()
    r = 0.5 * float(np.max(groom.thickness))  # extent includes the curve widths (as UsdGeom computes it)
    lo, hi = lo - r, hi + r
    counts = ", ".join(map(str, groom.vertex_counts.tolist()))
    widths = _floats(groom.thickness)
    text = f"""#usda 1.0
(
    defaultPrim = "{name}"
    doc = "Hair strands written by dgh-avatar"
    metersPerUnit = 1
    upAxis = "Y"
)

def Xform "{name}"
{{
    def BasisCurves "strands"
    {{
        uniform token type = "linear"
        uniform token wrap = "nonperiodic"
        int[] curveVertexCounts = [{counts}]
        point3f[] points = [{_tuples(groom.flat_points())}]
        float3[] extent = [{_tuples(np.stack([lo, hi]))}]
        float[] widths = [{widths}] (
            interpolation = "uniform"
        )
        color3f[] primvars:displayColor = [{_tuples(groom.colors)}] (
            interpolation = "uniform"
        )
    }}
}}
"""
    tmp.write_text(text, encoding="utf-8")
