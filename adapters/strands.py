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
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from dgh_avatar.errors import DGHError
from dgh_avatar.groom import Groom, GroomError
from dgh_avatar.io_utils import atomic_write, read_npz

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

UpAxis = Literal["+y", "-y", "+z", "-z", "+x", "-x"]

_HAIR_MAGIC = b"HAIR"
_HAIR_HEADER_BYTES = 128
_HAIR_SEGMENTS, _HAIR_POINTS, _HAIR_THICKNESS, _HAIR_TRANSPARENCY, _HAIR_COLORS = 1, 2, 4, 8, 16
_BIN_FLOATS_PER_POINT = 7
_PLY_HEADER_MAX_BYTES = 1 << 20

# Proper rotations (det +1) taking the file's up axis to +y.
_UP_ROTATIONS = {
    "+y": np.eye(3),
    "-y": np.diag([1.0, -1.0, -1.0]),  # 180 degrees about x
    "+z": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),  # -90 degrees about x: (x, y, z) -> (x, z, -y)
    "-z": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),  # +90 degrees about x: (x, y, z) -> (x, -z, y)
    # beyond the four usual ones: the CT2Hair test groom hangs along -x
    "+x": np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]),  # +90 degrees about z: (x, y, z) -> (-y, x, z)
    "-x": np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]]),  # -90 degrees about z: (x, y, z) -> (y, -x, z)
}


class StrandFormatError(ValueError, DGHError):
    """A strand file that cannot be read or written as asked; ``path`` and ``problem`` say why."""

    def __init__(self, path: str | os.PathLike, problem: str | None = None):
        if problem is None:  # StrandFormatError("message") also works, without a path
            path, problem = "", str(path)
        super().__init__(str(path), problem)
        self.path = str(path)
        self.problem = problem

    def __str__(self) -> str:
        return f"{self.path}: {self.problem}" if self.path else self.problem


@dataclass
class _RawStrands:
    """What a parser found, before validation and unit conversion."""

    format: str
    counts: np.ndarray  # [S] int64
    points: np.ndarray  # [P, 3] float32, P = counts.sum()
    point_colors: np.ndarray | None = None  # [P, 3]
    point_thickness: np.ndarray | None = None  # [P]
    point_transparency: np.ndarray | None = None  # [P]
    colors: np.ndarray | None = None  # [S, 3]
    thickness: np.ndarray | None = None  # [S]
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # [S]
    name: str | None = None
    has_colors: bool = False  # per point or per strand values stored in the file
    has_thickness: bool = False
    meta: dict = field(default_factory=dict)  # JSON-serialisable header facts for strands_info


# ---------------------------------------------------------------------------------------- helpers
def _resolve_format(path: Path, format: str | None, allowed: tuple[str, ...]) -> str:
    ext = format if format is not None else path.suffix
    ext = ext.lower()
    if ext and not ext.startswith("."):
        ext = "." + ext
    if ext not in allowed:
        what = f"format {format!r}" if format is not None else f"extension {path.suffix!r}"
        extra = " (USD is written as text: .usda)" if ext in (".usdc", ".usd") else ""
        raise StrandFormatError(path, f"unknown strand {what}{extra}; expected one of {', '.join(allowed)}")
    return ext[1:]


def _short_strand(path: Path, i: int, n: int, how_many: int | None = None) -> StrandFormatError:
    more = f" ({how_many} such strands)" if how_many and how_many > 1 else ""
    return StrandFormatError(path, f"strand {i} has {n} {'vertex' if n == 1 else 'vertices'}; "
                                   f"a strand needs at least 2{more}")


def _read_counted_strands(path: Path, buf: bytes, floats_per_point: int, fmt: str) -> _RawStrands:
    """int32 S, then S x (int32 n, n x floats_per_point float32): .data and .bin."""
    size = len(buf)
    if size < 4:
        raise StrandFormatError(path, f"file has {size} bytes, too short for the int32 strand count")
    (S,) = struct.unpack_from("<i", buf, 0)
    if S < 0:
        raise StrandFormatError(path, f"negative strand count {S}")
    if S == 0:
        raise StrandFormatError(path, "the file holds 0 strands (empty groom)")
    # Each strand needs at least its int32 vertex count: bound S by the file size before looping.
    if 4 + 4 * S > size:
        raise StrandFormatError(path, f"truncated: strand count {S} needs at least {4 + 4 * S} bytes, "
                                      f"the file has {size}")
    stride = 4 * floats_per_point
    counts = np.empty(S, np.int64)
    offsets = np.empty(S, np.int64)
    off = 4
    for i in range(S):
        if off + 4 > size:
            raise StrandFormatError(path, f"truncated: file ends before the vertex count of strand {i} "
                                          f"(offset {off}, {size} bytes)")
        (n,) = struct.unpack_from("<i", buf, off)
        off += 4
        if n < 0:
            raise StrandFormatError(path, f"strand {i} has a negative vertex count {n}")
        if n < 2:  # fail fast: a file of empty strands would otherwise loop over all of them
            raise _short_strand(path, i, n)
        end = off + n * stride
        if end > size:
            raise StrandFormatError(path, f"truncated: strand {i} declares {n} vertices ({n * stride} bytes "
                                          f"from offset {off}), the file has {size} bytes")
        counts[i], offsets[i] = n, off
        off = end
    if off != size:
        raise StrandFormatError(path, f"{size - off} unexpected bytes after the last strand "
                                      f"(is this really a {fmt} file?)")
    parts = [np.frombuffer(buf, "<f4", int(n) * floats_per_point, int(o)).reshape(-1, floats_per_point)
             for n, o in zip(counts, offsets)]
    allp = np.concatenate(parts) if parts else np.zeros((0, floats_per_point), np.float32)
    points = np.ascontiguousarray(allp[:, :3], dtype=np.float32)
    meta = {}
    if floats_per_point > 3:
        meta["extra_values_nonzero"] = bool(np.any(allp[:, 3:] != 0))
    return _RawStrands(fmt, counts, points, meta=meta)


def _read_data(path: Path) -> _RawStrands:
    return _read_counted_strands(path, path.read_bytes(), 3, "data")


def _read_bin(path: Path) -> _RawStrands:
    return _read_counted_strands(path, path.read_bytes(), _BIN_FLOATS_PER_POINT, "bin")


def _read_hair(path: Path) -> _RawStrands:
    buf = path.read_bytes()
    size = len(buf)
    if size < _HAIR_HEADER_BYTES:
        raise StrandFormatError(path, f"file has {size} bytes, too short for the 128-byte HAIR header")
    if buf[:4] != _HAIR_MAGIC:
        raise StrandFormatError(path, f"wrong magic {bytes(buf[:4])!r}, expected b'HAIR'")
    S, P, flags, dseg = struct.unpack_from("<4I", buf, 4)
    dthick, dtransp = struct.unpack_from("<2f", buf, 20)
    dcolor = struct.unpack_from("<3f", buf, 28)
    info = bytes(buf[40:128]).split(b"\0", 1)[0].decode("latin-1")
    meta = {"flags": int(flags), "default_segments": int(dseg), "default_thickness": float(dthick),
            "default_transparency": float(dtransp), "default_color": [float(c) for c in dcolor], "info": info}
    if not flags & _HAIR_POINTS:
        raise StrandFormatError(path, f"HAIR flags {flags:#x} have no points array (bit 1)")
    if S == 0:
        raise StrandFormatError(path, "the file holds 0 strands (empty groom)")
    has_seg = bool(flags & _HAIR_SEGMENTS)
    layout = [("segments", 2 * S if has_seg else 0), ("points", 12 * P),
              ("thickness", 4 * P if flags & _HAIR_THICKNESS else 0),
              ("transparency", 4 * P if flags & _HAIR_TRANSPARENCY else 0),
              ("colors", 12 * P if flags & _HAIR_COLORS else 0)]
    need = _HAIR_HEADER_BYTES + sum(n for _, n in layout)
    if need > size:
        raise StrandFormatError(path, f"truncated: header declares {S} strands and {P} points "
                                      f"(flags {flags:#x}), which need {need} bytes; the file has {size}")
    if need < size:
        raise StrandFormatError(path, f"{size - need} unexpected bytes after the HAIR arrays "
                                      f"({S} strands, {P} points, flags {flags:#x})")
    off = _HAIR_HEADER_BYTES
    arrays: dict[str, np.ndarray] = {}
    for name, nbytes in layout:
        if nbytes:
            dt = "<u2" if name == "segments" else "<f4"
            arrays[name] = np.frombuffer(buf, dt, nbytes // np.dtype(dt).itemsize, off)
            off += nbytes
    if has_seg:
        counts = arrays["segments"].astype(np.int64) + 1
        total = int(counts.sum())
        if total != P:
            raise StrandFormatError(path, f"header point_count {P} disagrees with the segments array, "
                                          f"which sums to {total} points")
    else:
        if S * (dseg + 1) != P:
            raise StrandFormatError(path, f"no segments array: {S} strands x ({dseg} default segments + 1) = "
                                          f"{S * (dseg + 1)} points, but the header point_count is {P}")
        counts = np.full(S, dseg + 1, np.int64)
    raw = _RawStrands("hair", counts, arrays["points"].reshape(-1, 3).astype(np.float32), meta=meta)
    if "thickness" in arrays:
        raw.point_thickness, raw.has_thickness = arrays["thickness"], True
    else:
        raw.thickness = np.full(S, dthick, np.float32)
    if "colors" in arrays:
        raw.point_colors, raw.has_colors = arrays["colors"].reshape(-1, 3), True
    else:
        raw.colors = np.tile(np.asarray(dcolor, np.float32), (S, 1))
    if "transparency" in arrays:
        raw.point_transparency = arrays["transparency"]
    elif dtransp != 0:
        raw.extras["transparency"] = np.full(S, dtransp, np.float32)
    return raw


# ------------------------------------------------------------------------------------------ PLY
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


@dataclass
class _PlyElementHeader:
    name: str
    count: int
    props: list[tuple[str, str, str | None]] = field(default_factory=list)  # (name, value type, list count type)


@dataclass
class _PlyHeader:
    format: str
    elements: list[_PlyElementHeader]
    comments: list[str]
    data_start: int


def _parse_ply_header(path: Path, head: bytes) -> _PlyHeader:
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise StrandFormatError(path, "not a PLY file (no 'ply' magic or no 'end_header' in the first MiB)")
    nl = head.find(b"\n", end)
    fmt, elements, comments = None, [], []
    for ln in head[:end].decode("latin-1").splitlines()[1:]:
        tok = ln.split()
        if not tok:
            continue
        try:
            if tok[0] in ("comment", "obj_info"):
                comments.append(ln.split(None, 1)[1] if len(tok) > 1 else "")
            elif tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                count = int(tok[2])
                if count < 0:
                    raise StrandFormatError(path, f"PLY element {tok[1]!r} has a negative count {count}")
                elements.append(_PlyElementHeader(tok[1], count))
            elif tok[0] == "property" and elements:
                if tok[-1] in [name for name, _, _ in elements[-1].props]:
                    raise StrandFormatError(path, f"PLY property {tok[-1]!r} declared twice in element "
                                                  f"{elements[-1].name!r}")
                if tok[1] == "list":
                    elements[-1].props.append((tok[4], _PLY_TYPES[tok[3]], _PLY_TYPES[tok[2]]))
                else:
                    elements[-1].props.append((tok[2], _PLY_TYPES[tok[1]], None))
            else:
                raise ValueError(ln)
        except StrandFormatError:
            raise
        except (IndexError, ValueError, KeyError) as e:
            raise StrandFormatError(path, f"malformed PLY header line {ln!r}") from e
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise StrandFormatError(path, f"unknown PLY format {fmt!r}")
    return _PlyHeader(fmt, elements, comments, len(head) if nl < 0 else nl + 1)


def _check_ply_sizes(path: Path, hdr: _PlyHeader, size: int) -> None:
    """Element counts against the file size, before anything is allocated (plyfile allocates
    ``count`` rows up front)."""
    avail = size - hdr.data_start
    if hdr.format == "ascii":
        # every value is at least one character plus one separator (the very last maybe not)
        need = sum(2 * el.count * len(el.props) for el in hdr.elements) - 1
    else:
        # a list property costs at least its length field (an empty list)
        need = sum(el.count * sum(np.dtype(lt or vt).itemsize for _, vt, lt in el.props) for el in hdr.elements)
    if need > avail:
        desc = ", ".join(f"{el.name} {el.count}" for el in hdr.elements)
        raise StrandFormatError(path, f"truncated: PLY header declares {desc}, which needs at least {need} "
                                      f"data bytes; the file has {avail}")


def _read_ascii_scalar_ply(path: Path, hdr: _PlyHeader) -> dict[str, np.ndarray]:
    """ASCII PLY whose elements have only scalar properties, one row per line (as plyfile expects):
    each element's lines go to numpy's C parser at once (plyfile parses ASCII row by row in Python,
    about ten times slower)."""
    import io

    buf = path.read_bytes()
    body = np.frombuffer(buf, np.uint8, offset=hdr.data_start)
    ends = np.flatnonzero(body == 10) + hdr.data_start + 1  # one past each newline
    if len(buf) > hdr.data_start and buf[-1:] != b"\n":
        ends = np.append(ends, len(buf))  # last line without a newline
    out, line = {}, 0
    for el in hdr.elements:
        names = [name for name, _, _ in el.props]
        data = np.empty(el.count, dtype=[(name, vt) for name, vt, _ in el.props])
        if el.count:
            if line + el.count > len(ends):
                raise StrandFormatError(path, f"truncated: PLY element {el.name!r} declares {el.count} rows, "
                                              f"the file has {max(len(ends) - line, 0)} lines left for it")
            start = hdr.data_start if line == 0 else int(ends[line - 1])
            stop = int(ends[line + el.count - 1])
            try:
                with np.errstate(all="ignore"):
                    vals = np.loadtxt(io.BytesIO(buf[start:stop]), dtype=np.float64, ndmin=2, comments=None)
            except ValueError as e:
                raise StrandFormatError(path, f"malformed rows in PLY element {el.name!r}: {e}") from e
            if vals.shape != (el.count, len(names)):
                raise StrandFormatError(path, f"PLY element {el.name!r}: expected {el.count} rows of {len(names)} "
                                              f"values, found {list(vals.shape)} (blank or broken lines?)")
            for j, (name, vt, _) in enumerate(el.props):
                col = vals[:, j]
                if vt[0] in "iu":
                    info = np.iinfo(vt)
                    if (col != np.round(col)).any() or col.min() < info.min or col.max() > info.max:
                        raise StrandFormatError(path, f"PLY element {el.name!r} property {name!r}: values are not "
                                                      f"all integers in the range of {np.dtype(vt).name}")
                data[name] = col
            line += el.count
        out[el.name] = data
    rest = buf[int(ends[line - 1]) if line else hdr.data_start:]
    if rest.strip():
        raise StrandFormatError(path, f"unexpected data after the last PLY element ({len(rest)} bytes)")
    return out


def _read_ply_elements(path: Path, hdr: _PlyHeader) -> dict[str, np.ndarray]:
    if hdr.format == "ascii" and all(lt is None for el in hdr.elements for _, _, lt in el.props):
        return _read_ascii_scalar_ply(path, hdr)
    from plyfile import PlyData, PlyParseError

    try:
        # memory-mapped for binary files without list properties (plyfile's fast path); copied out
        # so that no map keeps the file open
        ply = PlyData.read(str(path))
        out = {el.name: np.array(el.data) for el in ply.elements}
    except (PlyParseError, ValueError, IndexError, EOFError, UnicodeDecodeError) as e:
        raise StrandFormatError(path, f"cannot parse PLY: {e}") from e
    del ply
    return out


def _ply_colors(path: Path, data: np.ndarray) -> np.ndarray | None:
    names = data.dtype.names or ()
    for trio in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if all(t in names for t in trio):
            cols = np.stack([np.asarray(data[t]) for t in trio], axis=1)
            if cols.dtype.kind in "iu":
                return (cols.astype(np.float64) / np.iinfo(cols.dtype).max).astype(np.float32)
            if cols.dtype.kind == "f":
                return cols.astype(np.float32)
            raise StrandFormatError(path, f"colour properties {trio} have unsupported type {cols.dtype}")
    return None


def _read_ply(path: Path) -> _RawStrands:
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(_PLY_HEADER_MAX_BYTES)
    hdr = _parse_ply_header(path, head)
    _check_ply_sizes(path, hdr, size)
    els = _read_ply_elements(path, hdr)
    names = list(els)
    if "vertex" not in names:
        raise StrandFormatError(path, f"strand PLY needs a 'vertex' element; found {names}")
    if "strand" not in names:
        raise StrandFormatError(path, f"strand PLY needs a 'strand' element with 'nsegs'; found {names} "
                                      "(a 3DGS PLY? use dgh_avatar.adapters.ply)")
    v = els["vertex"]
    vnames = v.dtype.names or ()
    for axis in "xyz":
        if axis not in vnames:
            raise StrandFormatError(path, f"vertex element lacks property {axis!r} (has {list(vnames)})")
    st = els["strand"]
    if "nsegs" not in (st.dtype.names or ()):
        raise StrandFormatError(path, f"strand element lacks property 'nsegs' (has {list(st.dtype.names or ())})")
    nsegs = np.asarray(st["nsegs"])
    if nsegs.dtype.kind not in "iu":
        raise StrandFormatError(path, f"strand 'nsegs' must be an integer property, got {nsegs.dtype}")
    S, P = len(nsegs), len(v)
    if S == 0:
        raise StrandFormatError(path, "the file holds 0 strands (empty groom)")
    counts = nsegs.astype(np.int64) + 1
    if (counts < 1).any():
        i = int(np.argmax(counts < 1))
        raise StrandFormatError(path, f"strand {i} has a negative nsegs {int(nsegs[i])}")
    if int(counts.sum()) != P:
        raise StrandFormatError(path, f"sum(nsegs + 1) over {S} strands is {int(counts.sum())}, "
                                      f"but the vertex element has {P} vertices")
    points = np.stack([np.asarray(v[a], dtype=np.float32) for a in "xyz"], axis=1)
    raw = _RawStrands("ply", counts, points, meta={"ply_format": hdr.format, "comments": hdr.comments})
    pc = _ply_colors(path, v)
    if pc is not None:
        raw.point_colors, raw.has_colors = pc, True
    else:
        sc = _ply_colors(path, st)
        if sc is not None:
            raw.colors, raw.has_colors = sc, True
    if "thickness" in vnames:
        raw.point_thickness, raw.has_thickness = np.array(v["thickness"], np.float32), True
    elif "thickness" in (st.dtype.names or ()):
        raw.thickness, raw.has_thickness = np.array(st["thickness"], np.float32), True
    return raw


# ------------------------------------------------------------------------------------------ NPZ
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


def _exception_text(e: BaseException) -> str:
    """The last line of an exception's message, never failing (pxr's ``Tf.ErrorException`` raises in
    ``str()`` when the message quotes invalid UTF-8 from the file)."""
    try:
        text = str(e)
    except Exception:
        text = f"{type(e).__name__} whose message is not valid UTF-8 (the file has bytes that are not text)"
    lines = text.strip().splitlines()
    return (lines[-1] if lines else type(e).__name__)[:200]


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
def _write_abc(path: Path, tmp: Path, groom: Groom, binary: bool) -> None:
    """:func:`dgh_avatar.adapters.alembic.write_groom_abc` without unit conversion (like every format here):
    metres, tagged ``dgh_meters_per_unit = 1`` so that :func:`read_strands` gets the same bits back."""
    from .alembic import AlembicError, write_groom_abc

    try:
        write_groom_abc(tmp, groom, units="m")
    except AlembicError as e:
        raise StrandFormatError(path, str(e).removeprefix(f"{tmp}: ")) from None


def _counted_bytes(path: Path, groom: Groom, floats_per_point: int) -> bytes:
    counts = groom.vertex_counts
    if counts.max() > np.iinfo(np.int32).max or groom.num_strands > np.iinfo(np.int32).max:
        raise StrandFormatError(path, "too many strands or vertices for int32 counts")
    parts = [struct.pack("<i", groom.num_strands)]
    for s in groom.strands:
        parts.append(struct.pack("<i", len(s)))
        if floats_per_point == 3:
            parts.append(np.ascontiguousarray(s, "<f4").tobytes())
        else:
            row = np.zeros((len(s), floats_per_point), "<f4")
            row[:, :3] = s
            parts.append(row.tobytes())
    return b"".join(parts)


def _write_data(path: Path, tmp: Path, groom: Groom, binary: bool) -> None:
    tmp.write_bytes(_counted_bytes(path, groom, 3))


def _write_bin(path: Path, tmp: Path, groom: Groom, binary: bool) -> None:
    tmp.write_bytes(_counted_bytes(path, groom, _BIN_FLOATS_PER_POINT))


def _write_hair(path: Path, tmp: Path, groom: Groom, binary: bool) -> None:
    counts = groom.vertex_counts
    if counts.max() - 1 > 0xFFFF:
        i = int(np.argmax(counts - 1 > 0xFFFF))
        raise StrandFormatError(path, f"strand {i} has {int(counts[i])} vertices; HAIR stores at most 65536")
    S, P = groom.num_strands, groom.num_points
    if P > 0xFFFFFFFF:
        raise StrandFormatError(path, f"{P} points do not fit the HAIR u32 point count")
    flags = _HAIR_SEGMENTS | _HAIR_POINTS | _HAIR_THICKNESS | _HAIR_COLORS
    transp = groom.extras.get("transparency")
    if transp is not None:
        flags |= _HAIR_TRANSPARENCY
    dseg = int(counts[0] - 1) if (counts == counts[0]).all() else 0
    dcolor = groom.colors.mean(0)
    info = b"Written by dgh-avatar".ljust(88, b"\0")
    header = (_HAIR_MAGIC + struct.pack("<4I", S, P, flags, dseg)
              + struct.pack("<2f", float(groom.thickness.mean()), 0.0)
              + struct.pack("<3f", *map(float, dcolor)) + info)
    assert len(header) == _HAIR_HEADER_BYTES
    parts = [header, (counts - 1).astype("<u2").tobytes(), groom.flat_points().astype("<f4").tobytes(),
             np.repeat(groom.thickness, counts).astype("<f4").tobytes()]
    if transp is not None:
        parts.append(np.repeat(np.asarray(transp, np.float32), counts).astype("<f4").tobytes())
    parts.append(np.repeat(groom.colors, counts, axis=0).astype("<f4").tobytes())
    tmp.write_bytes(b"".join(parts))


def _uchar_colors(colors: np.ndarray) -> np.ndarray:
    return np.clip(np.round(np.nan_to_num(colors.astype(np.float64)) * 255.0), 0, 255).astype(np.uint8)


def _write_ply(path: Path, tmp: Path, groom: Groom, binary: bool) -> None:
    from plyfile import PlyData, PlyElement

    counts = groom.vertex_counts
    P = groom.num_points
    pts = groom.flat_points()
    col = np.repeat(_uchar_colors(groom.colors), counts, axis=0)
    vert = np.empty(P, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                              ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vert["x"], vert["y"], vert["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    vert["red"], vert["green"], vert["blue"] = col[:, 0], col[:, 1], col[:, 2]
    nsegs_t = "<u2" if counts.max() - 1 <= 0xFFFF else "<u4"
    strand = np.empty(groom.num_strands, dtype=[("nsegs", nsegs_t), ("thickness", "<f4")])
    strand["nsegs"] = counts - 1
    strand["thickness"] = groom.thickness
    # Edges (i, i + 1) within each strand: every vertex except each strand's last one starts an edge.
    starts_edge = np.ones(P, bool)
    starts_edge[np.cumsum(counts) - 1] = False
    v1 = np.nonzero(starts_edge)[0]
    if P > np.iinfo(np.int32).max:
        raise StrandFormatError(path, f"{P} vertices do not fit int32 edge indices")
    edge = np.empty(len(v1), dtype=[("vertex1", "<i4"), ("vertex2", "<i4")])
    edge["vertex1"], edge["vertex2"] = v1, v1 + 1
    comment = f"dgh-avatar strands {groom.name}".replace("\n", " ")
    if not binary:
        # plyfile writes ASCII row by row through np.savetxt (minutes for a full groom)
        _write_ascii_ply(tmp, [("vertex", vert), ("strand", strand), ("edge", edge)], comment)
        return
    ply = PlyData([PlyElement.describe(vert, "vertex"), PlyElement.describe(strand, "strand"),
                   PlyElement.describe(edge, "edge")], text=False, byte_order="<", comments=[comment])
    with open(tmp, "wb") as f:
        ply.write(f)


_PLY_TYPE_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
                   "f4": "float", "f8": "double"}


def _format_rows(row: str, columns: list[np.ndarray], sep: str = "", chunk: int = 1 << 16):
    """Yield text for ``row % (c0[i], c1[i], ...)`` over all rows, joined by ``sep``, in chunks
    (one %-format per chunk instead of one per value)."""
    n = len(columns[0]) if columns else 0
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        # float64 holds every float32 and every PLY integer exactly; "%d" formats integral floats
        vals = np.column_stack([np.asarray(c[a:b], np.float64) for c in columns]).ravel().tolist()
        text = (row + sep) * (b - a) % tuple(vals)
        # every chunk but the last keeps its trailing separator, which joins it to the next one
        yield text if b < n or not sep else text[: len(text) - len(sep)]


def _write_ascii_ply(tmp: Path, elements: list[tuple[str, np.ndarray]], comment: str) -> None:
    lines = ["ply", "format ascii 1.0", f"comment {comment}"]
    for name, data in elements:
        lines.append(f"element {name} {len(data)}")
        lines += [f"property {_PLY_TYPE_NAMES[data.dtype[k].str[1:]]} {k}" for k in data.dtype.names]
    lines.append("end_header")
    with open(tmp, "w", encoding="ascii", newline="\n") as f:
        f.write("\n".join(lines) + "\n")
        for _, data in elements:
            names = data.dtype.names
            row = " ".join("%.9g" if data.dtype[k].kind == "f" else "%d" for k in names) + "\n"
            for text in _format_rows(row, [data[k] for k in names]):
                f.write(text)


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
