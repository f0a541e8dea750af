"""Strand readers and writers for the counted binary formats: ``.data``, ``.bin`` (CT2Hair) and
``.hair`` (Cem Yuksel); see :mod:`dgh_avatar.adapters.strands`."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from dgh_avatar.groom import Groom

from .strands_common import (
    StrandFormatError, _BIN_FLOATS_PER_POINT, _HAIR_COLORS, _HAIR_HEADER_BYTES, _HAIR_MAGIC, _HAIR_POINTS,
    _HAIR_SEGMENTS, _HAIR_THICKNESS, _HAIR_TRANSPARENCY, _RawStrands, _short_strand,
)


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
