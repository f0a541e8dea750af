"""Strand (hair polyline) files: read and write the formats other hair tools exchange.

Formats (chosen by extension, case-insensitive, unless ``format`` is given; the binary layouts are
little endian; PLY is read in any of its three encodings and written binary little endian or ASCII):

=========  ======  =====  =========================================================================
extension  read    write  layout
=========  ======  =====  =========================================================================
``.data``  yes     yes    USC-HairSalon: int32 S, then per strand int32 n and n x 3 float32
``.hair``  yes     yes    Cem Yuksel HAIR: 128-byte header, then the flagged arrays (segments u16,
                          points f32 xyz, thickness f32, transparency f32, colour f32 rgb)
``.bin``   yes     yes    CT2Hair: int32 S, then per strand int32 n and n x 7 float32 (xyz + 4 values
                          that hairutil treats as unused; read and dropped, written as zeros)
``.ply``   yes     yes    strand PLY (hapPLY / hairutil layout): ``vertex`` x y z [red green blue],
                          ``strand`` nsegs (vertices per strand = nsegs + 1, in order), ``edge``
``.npz``   yes     yes    this project's own: ``points`` [P, 3] f32, ``counts`` [S], optional
                          ``colors`` [S, 3], ``thickness`` [S], ``name``, ``extra_<key>`` [S]
``.usda``  yes     yes    text USD ``BasisCurves`` (linear), per-curve widths and displayColor;
                          ``.usdc`` / ``.usd`` (crate) are read too (usd-core), see :func:`_read_usd`
``.abc``   yes     yes    Alembic curves with Unreal's groom attributes (needs alembic3d): read in
                          metres, y up (file units from its ``dgh_*`` tags, else Unreal's cm);
                          written unconverted, tagged as metres (for Unreal's centimetres use
                          ``alembic.write_groom_abc(units="cm")``; :mod:`.alembic`)
=========  ======  =====  =========================================================================

Convention:
    Positions are returned in the file's units times ``scale``; the reader keeps each strand's
    vertex count (``Groom.strands`` is a list of ``[V_i, 3]`` float32 arrays). With ``scale=1``,
    no ``transform`` and ``up`` in (None, '+y') the float32 coordinates are the file's bits.
    Unit/axis options are applied in this order: ``x' = T(U(scale * x))`` where ``U`` is the
    proper rotation taking the file's ``up`` axis to +y and ``T`` the (3x3 or affine 4x4)
    ``transform``, which is therefore expressed in the y-up frame. Per-point thickness and colour
    in a file are averaged per strand (``Groom.colors`` [S, 3] in 0..1, ``Groom.thickness`` [S]
    diameters, multiplied by the same scale as the positions, ``|det|^(1/3)`` of the linear map).
    A file with no thickness/colour gets :class:`Groom`'s defaults (metres, not scaled). For
    ``.hair`` files without thickness/colour arrays the header defaults apply to every strand, as
    the format specifies. Integer PLY colours are divided by the type's maximum (uchar -> /255);
    colours are stored without any sRGB/linear conversion.

Every problem with a file's content raises :class:`StrandFormatError` naming the file. Sizes are
checked against the file length before anything is allocated, so a corrupt count cannot trigger a
huge allocation or a long loop. Writers go through :func:`dgh_avatar.io_utils.atomic_write`.
"""

from __future__ import annotations

import math
import os
import re  # noqa: F401  (re-exported: these module names were importable from here before the split)
import struct  # noqa: F401
from dataclasses import dataclass, field  # noqa: F401
from pathlib import Path
from typing import Literal  # noqa: F401

import numpy as np

from dgh_avatar.errors import DGHError  # noqa: F401
from dgh_avatar.groom import Groom, GroomError
from dgh_avatar.io_utils import atomic_write, read_npz

from .strands_common import (  # noqa: F401  re-exported: importable from here as before
    StrandFormatError,
    UpAxis,
    _BIN_FLOATS_PER_POINT,
    _HAIR_COLORS,
    _HAIR_HEADER_BYTES,
    _HAIR_MAGIC,
    _HAIR_POINTS,
    _HAIR_SEGMENTS,
    _HAIR_THICKNESS,
    _HAIR_TRANSPARENCY,
    _PLY_HEADER_MAX_BYTES,
    _RawStrands,
    _UP_ROTATIONS,
    _exception_text,
    _resolve_format,
    _short_strand,
)
from .strands_binary import (  # noqa: F401  re-exported: importable from here as before
    _counted_bytes,
    _read_bin,
    _read_counted_strands,
    _read_data,
    _read_hair,
    _write_bin,
    _write_data,
    _write_hair,
)
from .strands_ply import (  # noqa: F401  re-exported: importable from here as before
    _PLY_TYPES,
    _PLY_TYPE_NAMES,
    _PlyElementHeader,
    _PlyHeader,
    _check_ply_sizes,
    _format_rows,
    _parse_ply_header,
    _ply_colors,
    _read_ascii_scalar_ply,
    _read_ply,
    _read_ply_elements,
    _uchar_colors,
    _write_ascii_ply,
    _write_ply,
)
from .strands_scene import (  # noqa: F401  re-exported: importable from here as before
    _CRATE_COUNTED,
    _CRATE_MAX_PER_BYTE,
    _floats,
    _read_abc,
    _read_usd,
    _read_usd_stage,
    _tuples,
    _usd_name,
    _write_abc,
    _write_usda,
    check_usd_crate,
)

__all__ = [
    "STRAND_EXTENSIONS",
    "STRAND_WRITE_EXTENSIONS",
    "StrandFormatError",
    "read_strands",
    "read_strands_with_info",
    "strands_info",
    "write_strands",
]

#: Formats that :func:`read_strands` reads.
STRAND_EXTENSIONS: tuple[str, ...] = (".data", ".hair", ".bin", ".ply", ".npz", ".usda", ".usdc", ".usd", ".abc")
#: Formats that :func:`write_strands` writes (USD as text ``.usda`` only).
STRAND_WRITE_EXTENSIONS: tuple[str, ...] = (".data", ".hair", ".bin", ".ply", ".npz", ".usda", ".abc")


def _read_npz(path: Path) -> _RawStrands:
    # bounded memory, every failure named; StrandFormatError keeps the path apart from the problem
    arrs = read_npz(path, lambda msg: StrandFormatError(path, msg.removeprefix(f"{path}: ")), "npz groom")
    if "points" not in arrs:
        raise StrandFormatError(path, f"npz lacks 'points' (has {sorted(arrs)})")
    pts = arrs["points"]
    if pts.dtype.kind not in "fiu":
        raise StrandFormatError(path, f"'points' has non-numeric dtype {pts.dtype}")
    if "counts" in arrs:
        counts = arrs["counts"]
        if counts.ndim != 1 or counts.dtype.kind not in "iu":
            raise StrandFormatError(path, f"'counts' must be a 1-D integer array, got {counts.dtype} "
                                          f"{list(counts.shape)}")
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise StrandFormatError(path, f"'points' must be [P, 3], got {list(pts.shape)}")
        counts = counts.astype(np.int64)
        if (counts < 0).any():
            i = int(np.argmax(counts < 0))
            raise StrandFormatError(path, f"strand {i} has a negative vertex count {int(counts[i])}")
        if int(counts.sum()) != len(pts):
            raise StrandFormatError(path, f"sum(counts) = {int(counts.sum())} but 'points' has {len(pts)} rows")
    elif pts.ndim == 3 and pts.shape[2] == 3:  # dense [S, V, 3]
        counts = np.full(pts.shape[0], pts.shape[1], np.int64)
        pts = pts.reshape(-1, 3)
    else:
        raise StrandFormatError(path, f"npz needs 'counts' with flat [P, 3] points, or dense [S, V, 3] points; "
                                      f"got points {list(pts.shape)}")
    S = len(counts)
    if S == 0:
        raise StrandFormatError(path, "the file holds 0 strands (empty groom)")
    raw = _RawStrands("npz", counts, np.ascontiguousarray(pts, np.float32))
    if "colors" in arrs:
        c = arrs["colors"]
        if c.shape != (S, 3) or c.dtype.kind not in "fiu":
            raise StrandFormatError(path, f"'colors' must be numeric [{S}, 3], got {c.dtype} {list(c.shape)}")
        raw.colors, raw.has_colors = c.astype(np.float32), True
    if "thickness" in arrs:
        t = arrs["thickness"]
        if t.shape != (S,) or t.dtype.kind not in "fiu":
            raise StrandFormatError(path, f"'thickness' must be numeric [{S}], got {t.dtype} {list(t.shape)}")
        raw.thickness, raw.has_thickness = t.astype(np.float32), True
    if "name" in arrs:
        raw.name = str(arrs["name"])
    for k, val in arrs.items():
        if k.startswith("extra_"):
            if val.ndim < 1 or val.shape[0] != S:
                raise StrandFormatError(path, f"{k!r} must have {S} rows, got {list(val.shape)}")
            raw.extras[k[len("extra_"):]] = val
    return raw


_READERS = {"data": _read_data, "hair": _read_hair, "bin": _read_bin, "ply": _read_ply, "npz": _read_npz,
            "usda": _read_usd, "usdc": _read_usd, "usd": _read_usd, "abc": _read_abc}


# ------------------------------------------------------------------------------------- validation
def _validate(path: Path, raw: _RawStrands) -> None:
    counts = raw.counts
    short = counts < 2
    if short.any():
        i = int(np.argmax(short))
        raise _short_strand(path, i, int(counts[i]), int(short.sum()))
    bad = ~np.isfinite(raw.points).all(axis=1)
    if bad.any():
        p = int(np.argmax(bad))
        i = int(np.searchsorted(np.cumsum(counts), p, side="right"))
        raise StrandFormatError(path, f"strand {i} has non-finite coordinates (NaN or Inf) at vertex "
                                      f"{p - int(counts[:i].sum())}")


def _per_strand_mean(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Average per-point values per strand; float64 sums so that constant strands stay exact."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    v = values.astype(np.float64)
    sums = np.add.reduceat(v, starts, axis=0)
    c = counts.astype(np.float64).reshape((-1,) + (1,) * (v.ndim - 1))
    return (sums / c).astype(np.float32)


def _normalise_up(up: str | None) -> str:
    if up is None:
        return "+y"
    u = up.strip().lower()
    if len(u) == 1:
        u = "+" + u
    if u not in _UP_ROTATIONS:
        raise ValueError(f"up must be one of {sorted(_UP_ROTATIONS)}, got {up!r}")
    return u


_UnitMap = tuple[np.ndarray, np.ndarray, float]  # (A [3, 3], t [3], thickness factor)


def _unit_map(scale: float, transform: np.ndarray | None, up: str | None) -> _UnitMap | None:
    """(A [3,3], t [3], thickness factor) of ``x' = A x + t``; None when it is the identity."""
    scale = float(scale)
    if not math.isfinite(scale) or scale == 0:
        raise ValueError(f"scale must be finite and non-zero, got {scale}")
    R = _UP_ROTATIONS[_normalise_up(up)]
    A = scale * R
    t = np.zeros(3)
    if transform is not None:
        T = np.asarray(transform, dtype=np.float64)
        if T.shape == (4, 4):
            if not np.allclose(T[3], [0, 0, 0, 1]):
                raise ValueError(f"transform must be affine (last row 0 0 0 1), got last row {T[3].tolist()}")
            L, tt = T[:3, :3], T[:3, 3]
        elif T.shape == (3, 3):
            L, tt = T, np.zeros(3)
        else:
            raise ValueError(f"transform must be 3x3 or 4x4, got shape {list(T.shape)}")
        if not np.isfinite(T).all():
            raise ValueError("transform has non-finite entries")
        A, t = L @ A, tt
    det = float(np.linalg.det(A))
    if det == 0:
        raise ValueError("the combined scale/up/transform map is singular")
    if np.array_equal(A, np.eye(3)) and not t.any():
        return None
    return A, t, abs(det) ** (1.0 / 3.0)


def _to_groom(path: Path, raw: _RawStrands, unit_map: _UnitMap | None) -> Groom:
    _validate(path, raw)
    counts = raw.counts
    colors = raw.colors if raw.point_colors is None else _per_strand_mean(raw.point_colors, counts)
    thickness = raw.thickness if raw.point_thickness is None else _per_strand_mean(raw.point_thickness, counts)
    extras = dict(raw.extras)
    if raw.point_transparency is not None:
        extras["transparency"] = _per_strand_mean(raw.point_transparency, counts)
    points = raw.points
    if unit_map is not None:
        A, t, factor = unit_map
        points = (points.astype(np.float64) @ A.T + t).astype(np.float32)
        if thickness is not None:
            thickness = (np.asarray(thickness, np.float64) * factor).astype(np.float32)
    strands = np.split(points, np.cumsum(counts)[:-1])
    name = raw.name if raw.name else path.stem
    try:
        return Groom(strands, colors, thickness, name, extras)
    except GroomError as e:
        raise StrandFormatError(path, str(e)) from e


def _load_raw(path: str | os.PathLike, format: str | None) -> tuple[Path, _RawStrands]:
    path = Path(path)
    fmt = _resolve_format(path, format, STRAND_EXTENSIONS)
    if path.stat().st_size == 0:
        raise StrandFormatError(path, "file is empty")
    return path, _READERS[fmt](path)


# -------------------------------------------------------------------------------------- public API
def read_strands(path: str | os.PathLike, format: str | None = None, scale: float = 1.0,
                 transform: np.ndarray | None = None, up: UpAxis | None = None) -> Groom:
    """Read a strand file into a :class:`Groom` (variable vertex counts kept).

    Args:
        path: the file; its extension picks the format unless ``format`` is given.
        format: one of ``data hair bin ply npz usda usdc usd abc`` (with or without a dot).
        scale: multiplies positions and file thickness (``0.001`` for millimetre files -> metres).
        transform: ``[3, 3]`` or affine ``[4, 4]`` matrix applied after scaling and the up-axis turn.
        up: the file's up axis (``'+y' '-y' '+z' '-z'``, also ``'+x' '-x'``), turned to +y by a proper
            rotation (about x for the z and -y cases, about z for the x cases).

    Raises:
        StrandFormatError: the file's content is not a valid groom of that format.
        FileNotFoundError: no such file. ValueError: invalid ``scale``/``transform``/``up``.
    """
    unit_map = _unit_map(scale, transform, up)  # argument errors before any file work
    path, raw = _load_raw(path, format)
    return _to_groom(path, raw, unit_map)


def strands_info(path: str | os.PathLike, format: str | None = None) -> dict:
    """JSON-serialisable summary of a strand file, in the file's own units."""
    path, raw = _load_raw(path, format)
    return _info(path, raw, _to_groom(path, raw, None))


def read_strands_with_info(path: str | os.PathLike, format: str | None = None, scale: float = 1.0,
                           transform: np.ndarray | None = None, up: UpAxis | None = None) -> tuple[Groom, dict]:
    """:func:`read_strands` and :func:`strands_info` of one file, which is read once."""
    unit_map = _unit_map(scale, transform, up)
    path, raw = _load_raw(path, format)
    native = _to_groom(path, raw, None)
    return (native if unit_map is None else _to_groom(path, raw, unit_map)), _info(path, raw, native)


def _info(path: Path, raw: _RawStrands, g: Groom) -> dict:
    counts = g.vertex_counts
    lengths = g.strand_lengths()
    lo, hi = g.bounds()
    info = {
        "path": str(path),
        "format": raw.format,
        "file_bytes": path.stat().st_size,
        "name": g.name,
        "strands": g.num_strands,
        "points": g.num_points,
        "vertices_per_strand": {"min": int(counts.min()), "max": int(counts.max()), "mean": float(counts.mean())},
        "mean_length": float(lengths.mean()),
        "min_length": float(lengths.min()),
        "max_length": float(lengths.max()),
        "bounds": {"min": [float(x) for x in lo], "max": [float(x) for x in hi]},
        "has_colors": raw.has_colors,
        "has_thickness": raw.has_thickness,
        "extras": sorted(g.extras),
    }
    if raw.meta:
        info["header"] = raw.meta
    return info


def write_strands(path: str | os.PathLike, groom: Groom, format: str | None = None, binary: bool = True) -> Path:
    """Write ``groom`` atomically in the format of ``path``'s extension (or ``format``).

    ``binary`` applies to ``.ply`` only (False writes ASCII PLY). Positions are written as they are
    in the groom (no unit conversion). Returns the path written.
    """
    path = Path(path)
    fmt = _resolve_format(path, format, STRAND_WRITE_EXTENSIONS)
    writer = {"data": _write_data, "hair": _write_hair, "bin": _write_bin, "ply": _write_ply,
              "npz": _write_npz, "usda": _write_usda, "abc": _write_abc}[fmt]
    with atomic_write(path) as tmp:
        writer(path, tmp, groom, binary)
    return path


# ----------------------------------------------------------------------------------------- writers


def _write_npz(path: Path, tmp: Path, groom: Groom, binary: bool) -> None:
    arrays = {"points": groom.flat_points().astype(np.float32), "counts": groom.vertex_counts,
              "colors": groom.colors.astype(np.float32), "thickness": groom.thickness.astype(np.float32),
              "name": np.array(groom.name)}
    for k, v in groom.extras.items():
        v = np.asarray(v)
        if v.dtype == object:
            raise StrandFormatError(path, f"extra {k!r} is an object array; npz stores plain arrays only")
        arrays[f"extra_{k}"] = v
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
