"""Low-level PLY format for :mod:`dgh_avatar.adapters.ply`: constants, header parsing, element reading,
the Inria vertex layout and the shared column-to-:class:`GaussianCloud` step (non-finite row handling).

Split out of ``ply.py`` unchanged; ``ply.py`` re-exports every name defined here."""
from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from dgh_avatar.errors import DGHError
from dgh_avatar.gaussians import GaussianCloud


C0 = 0.28209479177387814
"""SH DC constant (colour = C0 * f_dc + 0.5)."""

HEADER_CAP = 64 * 1024
"""Largest header accepted, in bytes. Real 3DGS headers are ~2 KiB; a bigger one is corrupt or not a PLY."""

CHUNK_SIZE = 256
"""Splats per chunk in the compressed format."""

NONFINITE_EXAMPLES = 10
"""How many bad row indices error messages and :func:`ply_info` list."""

# PLY scalar type name -> numpy dtype code (without byte order).
_PLY_TYPES = {
    "char": "i1", "int8": "i1",
    "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4",
    "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}
# numpy dtype code -> the PLY type name we write (Inria / plyfile spelling).
_WRITE_TYPES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
                "f4": "float", "f8": "double"}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}

_SH_REST_COUNTS = {0: 0, 9: 1, 24: 2, 45: 3}
_BASE_NAMES = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
               "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
_NORMAL_NAMES = ["nx", "ny", "nz"]
_F_REST_RE = re.compile(r"f_rest_(\d+)$")
# Names an extra may not take when writing: they would be read back as part of the layout.
_RESERVED_RE = re.compile(r"(x|y|z|nx|ny|nz|opacity|f_dc_\d+|f_rest_\d+|scale_\d+|rot_\d+)$")
_PACKED_NAMES = ["packed_position", "packed_rotation", "packed_scale", "packed_color"]
_CHUNK_NAMES = ["min_x", "min_y", "min_z", "max_x", "max_y", "max_z",
                "min_scale_x", "min_scale_y", "min_scale_z", "max_scale_x", "max_scale_y", "max_scale_z"]
_CHUNK_COLOR_NAMES = ["min_r", "min_g", "min_b", "max_r", "max_g", "max_b"]

_NonFinite = Literal["raise", "drop", "ignore"]


class PlyError(ValueError, DGHError):
    """A PLY file that cannot be read (or a cloud that cannot be written); the message names the file."""


# ====================================================================== header
@dataclass
class _Prop:
    name: str
    type: str  # numpy code, e.g. "f4"; for a list property the item type
    ply_type: str  # as spelled in the file
    count_type: str | None = None  # numpy code of the list length; None for a scalar property

    @property
    def is_list(self) -> bool:
        return self.count_type is not None


@dataclass
class _Element:
    name: str
    count: int
    props: list[_Prop] = field(default_factory=list)

    def prop(self, name: str) -> _Prop | None:
        return next((p for p in self.props if p.name == name), None)

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.props]

    @property
    def has_lists(self) -> bool:
        return any(p.is_list for p in self.props)


@dataclass
class _Header:
    path: Path
    format: str
    elements: list[_Element]
    data_offset: int  # first byte after the header
    file_size: int

    def element(self, name: str) -> _Element | None:
        return next((e for e in self.elements if e.name == name), None)

    def err(self, msg: str) -> PlyError:
        return PlyError(f"{self.path}: {msg}")


def _parse_header(path: str | os.PathLike) -> _Header:
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(HEADER_CAP + 2)
    except FileNotFoundError:
        raise PlyError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise PlyError(f"{path}: is a directory, not a PLY file") from None
    except OSError as e:
        raise PlyError(f"{path}: cannot read ({e.strerror or e})") from None

    def err(msg: str) -> PlyError:
        return PlyError(f"{path}: {msg}")

    if not head.startswith((b"ply\n", b"ply\r\n")):
        raise err("not a PLY file (it does not start with the 'ply' magic line)")
    m = re.search(rb"(?:^|\n)end_header[ \t]*(\r?\n|$)", head)
    if m is None or m.end() > HEADER_CAP:
        if size > HEADER_CAP:
            raise err(f"no 'end_header' in the first {HEADER_CAP // 1024} KiB: the header is larger than the "
                      f"{HEADER_CAP // 1024} KiB cap or the file is corrupt")
        raise err("header has no 'end_header' line (truncated or corrupt file)")
    try:
        text = head[: m.end()].decode("ascii")
    except UnicodeDecodeError as e:
        raise err(f"header contains non-ASCII bytes (at byte {e.start}): not a valid PLY header") from None

    fmt: str | None = None
    elements: list[_Element] = []
    lines = text.replace("\r\n", "\n").split("\n")
    for lineno, raw in enumerate(lines[1:], start=2):
        toks = raw.split()
        if not toks:
            continue
        kw = toks[0]
        if kw in ("comment", "obj_info"):
            continue
        if kw == "end_header":
            break
        if kw == "format":
            if fmt is not None:
                raise err(f"header line {lineno}: second 'format' line")
            if len(toks) != 3 or toks[1] not in _FORMATS:
                raise err(f"header line {lineno}: bad format line {raw.strip()!r} (expected 'format "
                          f"ascii|binary_little_endian|binary_big_endian 1.0')")
            if not toks[2].startswith("1"):
                raise err(f"header line {lineno}: unsupported PLY version {toks[2]!r}")
            fmt = toks[1]
        elif kw == "element":
            if len(toks) != 3:
                raise err(f"header line {lineno}: bad element line {raw.strip()!r}")
            try:
                count = int(toks[2])
            except ValueError:
                raise err(f"header line {lineno}: element {toks[1]!r} count {toks[2]!r} is not an integer") from None
            if count < 0:
                raise err(f"header line {lineno}: element {toks[1]!r} has a negative count {count}")
            if any(e.name == toks[1] for e in elements):
                raise err(f"header line {lineno}: element {toks[1]!r} declared twice")
            elements.append(_Element(toks[1], count))
        elif kw == "property":
            if not elements:
                raise err(f"header line {lineno}: property before any element")
            el = elements[-1]
            if len(toks) >= 2 and toks[1] == "list":
                if len(toks) != 5:
                    raise err(f"header line {lineno}: bad list property line {raw.strip()!r}")
                ct, it, name = toks[2], toks[3], toks[4]
                for t in (ct, it):
                    if t not in _PLY_TYPES:
                        raise err(f"header line {lineno}: unknown PLY type {t!r} in {raw.strip()!r}")
                if _PLY_TYPES[ct][0] == "f":
                    raise err(f"header line {lineno}: list count type {ct!r} is not an integer type")
                prop = _Prop(name, _PLY_TYPES[it], it, _PLY_TYPES[ct])
            else:
                if len(toks) != 3:
                    raise err(f"header line {lineno}: bad property line {raw.strip()!r}")
                if toks[1] not in _PLY_TYPES:
                    raise err(f"header line {lineno}: unknown PLY type {toks[1]!r} for property {toks[2]!r}")
                prop = _Prop(toks[2], _PLY_TYPES[toks[1]], toks[1])
            if el.prop(prop.name) is not None:
                raise err(f"header line {lineno}: property {prop.name!r} declared twice in element {el.name!r}")
            el.props.append(prop)
        else:
            snippet = raw.strip()[:60]
            raise err(f"header line {lineno}: unexpected line {snippet!r} (garbage or not a PLY header)")
    if fmt is None:
        raise err("header has no 'format' line")
    return _Header(path, fmt, elements, m.end(), size)


def _element_dtype(el: _Element, order: str) -> np.dtype:
    return np.dtype([(p.name, order + p.type) for p in el.props])


def _native(a: np.ndarray) -> np.ndarray:
    """``a`` in native byte order (a copy only when it is not)."""
    return a.astype(a.dtype.newbyteorder("="), copy=False)


# ====================================================================== element data
def _read_elements(h: _Header, wanted: list[str]) -> dict[str, np.ndarray]:
    """Structured arrays (one field per property) for the ``wanted`` elements.

    Elements are laid out one after the other; every element up to the last wanted one must fit in the
    file, which is checked from the header alone before anything is allocated.
    """
    if h.format == "ascii":
        return _read_elements_ascii(h, wanted)
    order = _FORMATS[h.format]
    out: dict[str, np.ndarray] = {}
    offset = h.data_offset
    remaining = set(wanted)
    with open(h.path, "rb") as f:
        for el in h.elements:
            if not remaining:
                break
            if el.has_lists:
                lists = [p.name for p in el.props if p.is_list]
                if el.name in remaining:
                    raise h.err(f"element {el.name!r} has list properties {lists}; 3DGS data must be scalar")
                raise h.err(f"element {el.name!r} with list properties {lists} comes before "
                            f"{sorted(remaining)}; cannot locate the data behind it in a binary file")
            dt = _element_dtype(el, order)
            nbytes = el.count * dt.itemsize
            left = h.file_size - offset
            if nbytes > left:
                raise h.err(f"element {el.name!r} declares {el.count} rows of {dt.itemsize} bytes "
                            f"({nbytes} bytes) but only {max(left, 0)} bytes remain in the file: truncated "
                            f"data or a corrupt count")
            if el.name in remaining:
                # A read-only map: callers copy what they keep, so no view of the file outlives the read,
                # and the data are never copied twice (np.fromfile would be ~3x slower here).
                out[el.name] = (np.memmap(f, dtype=dt, mode="r", offset=offset, shape=(el.count,))
                                if el.count else np.empty(0, dt))
                remaining.discard(el.name)
            offset += nbytes
    return out


def _read_elements_ascii(h: _Header, wanted: list[str]) -> dict[str, np.ndarray]:
    with open(h.path, "rb") as f:
        f.seek(h.data_offset)
        body = f.read()
    # Every token takes at least one character and one separator: a cheap bound before splitting.
    # (every property, a list one too, has at least one token per row).
    budget = (len(body) + 1) // 2
    need = 0
    left = set(wanted)
    for el in h.elements:
        if not left:
            break
        need += el.count * len(el.props)
        if need > budget:
            raise h.err(f"element {el.name!r} declares {el.count} rows but the {len(body)} bytes of ASCII "
                        f"data cannot hold that many values: truncated data or a corrupt count")
        left.discard(el.name)
    toks = body.split()
    pos = 0
    out: dict[str, np.ndarray] = {}
    remaining = set(wanted)
    for el in h.elements:
        if not remaining:
            break
        if el.has_lists:
            if el.name in remaining:
                lists = [p.name for p in el.props if p.is_list]
                raise h.err(f"element {el.name!r} has list properties {lists}; 3DGS data must be scalar")
            for _ in range(el.count):  # skip it row by row; bounded by the token count
                for p in el.props:
                    if pos >= len(toks):
                        raise h.err(f"ASCII data ends inside element {el.name!r} (truncated)")
                    if p.is_list:
                        try:
                            n = int(toks[pos])
                        except ValueError:
                            raise h.err(f"element {el.name!r}: bad list length {toks[pos][:20]!r}") from None
                        if n < 0:
                            raise h.err(f"element {el.name!r}: negative list length {n}")
                        pos += 1 + n
                    else:
                        pos += 1
            if pos > len(toks):
                raise h.err(f"ASCII data ends inside element {el.name!r} (truncated)")
            continue
        nprop = len(el.props)
        ntok = el.count * nprop
        if pos + ntok > len(toks):
            raise h.err(f"element {el.name!r} declares {el.count} rows of {nprop} values but the ASCII data "
                        f"holds only {max(len(toks) - pos, 0)} values: truncated data or a corrupt count")
        if el.name in remaining:
            dt = _element_dtype(el, "=")
            arr = np.empty(el.count, dt)
            if ntok:
                block = np.array(toks[pos: pos + ntok], dtype=bytes).reshape(el.count, nprop)
                for j, p in enumerate(el.props):
                    col = block[:, j]
                    try:
                        if p.type[0] == "f":
                            arr[p.name] = col.astype(np.float64)
                        else:
                            v = col.astype(np.int64)
                            info = np.iinfo(p.type)
                            if v.size and (v.min() < info.min or v.max() > info.max):
                                raise h.err(f"element {el.name!r}: property {p.name!r} ({p.ply_type}) has "
                                            f"ASCII values outside its range")
                            arr[p.name] = v
                    except (ValueError, OverflowError):
                        raise h.err(f"element {el.name!r}: property {p.name!r} ({p.ply_type}) has ASCII "
                                    f"values that do not parse as {p.ply_type}") from None
            out[el.name] = arr
            remaining.discard(el.name)
        pos += ntok
    return out


# ====================================================================== Inria layout: reading
@dataclass
class _Layout:
    """Where the Inria fields live in a vertex element."""

    degree: int
    rest: list[str]
    has_normals: bool
    extras: list[str]


def _inria_layout(h: _Header, vertex: _Element) -> _Layout:
    lists = [p.name for p in vertex.props if p.is_list]
    if lists:
        raise h.err(f"vertex element has list properties {lists}; a 3DGS vertex holds scalars only")
    names = vertex.names
    rest_idx = sorted(int(m.group(1)) for n in names if (m := _F_REST_RE.match(n)))
    n_rest = len(rest_idx)
    if n_rest not in _SH_REST_COUNTS:
        raise h.err(f"{n_rest} f_rest properties is no SH degree (expected 0, 9, 24 or 45 for degree 0..3)")
    missing = [n for n in _BASE_NAMES if n not in names]
    missing += [f"f_rest_{i}" for i in range(n_rest) if f"f_rest_{i}" not in names]
    if missing:
        raise h.err(f"missing required vertex properties: {', '.join(missing)}")
    normals = [n for n in _NORMAL_NAMES if n in names]
    if normals and len(normals) != 3:
        raise h.err(f"vertex has only some normal properties ({', '.join(normals)}); need all of nx ny nz or none")
    rest = [f"f_rest_{i}" for i in range(n_rest)]
    floats = _BASE_NAMES + rest + normals
    bad = [f"{n} ({vertex.prop(n).ply_type})" for n in floats if vertex.prop(n).type[0] != "f"]
    if bad:
        raise h.err(f"vertex properties must be float or double, got: {', '.join(bad)}")
    known = set(floats)
    extras = [n for n in names if n not in known]
    return _Layout(_SH_REST_COUNTS[n_rest], rest, bool(normals), extras)


def _fields(arr: np.ndarray, names: list[str]) -> np.ndarray:
    """Fields ``names`` of a structured array as a float32 ``[N, len(names)]`` array.

    When they are consecutive native float32 fields (the Inria case) this is a strided *view* of ``arr``
    (no copy); otherwise a float32 copy, converting byte order and doubles.
    """
    n = len(arr)
    fields = arr.dtype.fields
    f32 = np.dtype("=f4")
    off0 = fields[names[0]][1]
    if n and all(fields[nm][0] == f32 and fields[nm][1] == off0 + 4 * j for j, nm in enumerate(names)):
        return arr.view(np.uint8).reshape(n, arr.dtype.itemsize)[:, off0: off0 + 4 * len(names)].view(f32)
    out = np.empty((n, len(names)), np.float32)
    for j, nm in enumerate(names):
        out[:, j] = arr[nm]
    return out


def _nonfinite_rows(*arrays: np.ndarray) -> np.ndarray:
    """Rows with a NaN/Inf in any of ``arrays`` (all ``[N, ...]``)."""
    n = len(arrays[0])
    bad = np.zeros(n, bool)
    for a in arrays:
        a = a.reshape(n, int(np.prod(a.shape[1:])))
        # A row sum is NaN/Inf whenever a value is (and, rarely, when finite values overflow): a cheap
        # filter, confirmed by the exact test on the few candidate rows.
        with np.errstate(over="ignore", invalid="ignore"):
            cand = np.flatnonzero(~np.isfinite(a.sum(1)))
        if len(cand):
            bad[cand[~np.isfinite(a[cand]).all(1)]] = True
    return np.flatnonzero(bad)


def _cloud_from_columns(h: _Header | Path, means, quats, log_scales, opac, sh, normals, extras: dict,
                        nonfinite: _NonFinite) -> GaussianCloud:
    path = h.path if isinstance(h, _Header) else h
    if nonfinite != "ignore":
        bad = _nonfinite_rows(means, quats, log_scales, opac, sh)
        if len(bad):
            ex = ", ".join(map(str, bad[:NONFINITE_EXAMPLES].tolist()))
            more = ", ..." if len(bad) > NONFINITE_EXAMPLES else ""
            if nonfinite == "raise":
                raise PlyError.naming(f"{path}: {len(bad)} of {len(means)} Gaussians have NaN/Inf values (rows {ex}{more})",
                                      "pass {drop_nonfinite} to drop them", drop_nonfinite="drop_nonfinite=True")
            warnings.warn(f"{path}: dropped {len(bad)} of {len(means)} Gaussians with NaN/Inf values "
                          f"(rows {ex}{more})", RuntimeWarning, stacklevel=3)
            keep = np.ones(len(means), bool)
            keep[bad] = False
            means, quats, log_scales, opac, sh = (a[keep] for a in (means, quats, log_scales, opac, sh))
            normals = None if normals is None else normals[keep]
            extras = {k: v[keep] for k, v in extras.items()}
    t = torch.from_numpy
    return GaussianCloud(t(np.ascontiguousarray(means)), t(np.ascontiguousarray(quats)),
                         t(np.ascontiguousarray(log_scales)), t(np.ascontiguousarray(opac)),
                         t(np.ascontiguousarray(sh)), extras,
                         None if normals is None else t(np.ascontiguousarray(normals)))


def _is_compressed(h: _Header) -> bool:
    v = h.element("vertex")
    return h.element("chunk") is not None and v is not None and any(n.startswith("packed_") for n in v.names)
