"""3DGS PLY files: the Inria layout (read, write, inspect) and SuperSplat / PlayCanvas compressed PLY (read).

Convention:
    The Inria layout, as written by the original 3DGS trainer and read by every 3DGS viewer:

    - one ``vertex`` element, one row per Gaussian, scalar properties only;
    - ``x y z`` (mean), optional ``nx ny nz`` (Inria writes zeros), ``f_dc_0..2`` (SH DC term per RGB
      channel), ``f_rest_0..(3(K-1)-1)`` (higher SH bands), ``opacity`` (logit), ``scale_0..2`` (natural log
      of the standard deviations), ``rot_0..3`` (quaternion **wxyz**, not necessarily unit length);
    - every value stored pre-activation, float32;
    - ``f_rest`` is **channel-major**: ``f_rest_{c*(K-1)+j}`` is SH coefficient ``j+1`` of channel ``c``
      (all R coefficients of bands 1.., then all G, then all B). In memory, :class:`GaussianCloud.sh`
      is coefficient-major ``[N, K, 3]`` with ``sh[:, 0] = f_dc``;
    - the SH degree follows from the ``f_rest`` count: 0, 9, 24, 45 -> degree 0, 1, 2, 3.

    Reading (:func:`read_ply`) matches properties by name, so their order in the file does not matter.
    Every other vertex property (e.g. ``layer`` from :func:`dgh_avatar.gaussians.merge_layers`, mip-splatting's
    ``filter_3D``) is kept in ``cloud.extras[name]`` with its PLY dtype (native byte order), in file order.
    ``binary_little_endian``, ``binary_big_endian`` and ``ascii`` are read. Required properties stored as
    ``double`` are accepted and converted to float32 (Inria files are float32; the conversion rounds);
    integer-typed required properties are rejected. Quaternions are kept exactly as stored (normalised only
    in :meth:`GaussianCloud.rotations` / :meth:`GaussianCloud.unit_quats`).

    Writing (:func:`write_ply`) produces exactly the Inria layout (normals are ``cloud.normals`` or zeros),
    float32, binary little endian, one ``vertex`` element, extras after ``rot_3``. Reading back what was
    written gives bit-identical float32 values and identical extras (a ``bool`` extra comes back as
    ``uint8``, ``int64``/``uint64`` as ``int32``/``uint32``, ``float16`` as ``float32``).

Every problem with a file raises :class:`PlyError` (a ``ValueError``) whose message starts with the path.
Reading is vectorised (numpy structured arrays read straight from the file) and never allocates more than
the file can hold: element sizes are checked against the file size before any data is read.
"""
from __future__ import annotations

import math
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
from dgh_avatar.io_utils import atomic_write

__all__ = ["PlyError", "ply_info", "read_compressed_ply", "read_ply", "write_ply"]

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
                raise PlyError(f"{path}: {len(bad)} of {len(means)} Gaussians have NaN/Inf values (rows {ex}{more}); "
                               f"pass drop_nonfinite=True to drop them")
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


def _read_inria(h: _Header, nonfinite: _NonFinite) -> GaussianCloud:
    vertex = h.element("vertex")
    if vertex is None:
        raise h.err(f"no 'vertex' element (elements: {[e.name for e in h.elements] or 'none'})")
    lay = _inria_layout(h, vertex)
    arr = _read_elements(h, ["vertex"])["vertex"]
    n = len(arr)
    k = (lay.degree + 1) ** 2
    means = np.array(_fields(arr, ["x", "y", "z"]))
    quats = np.array(_fields(arr, ["rot_0", "rot_1", "rot_2", "rot_3"]))
    log_scales = np.array(_fields(arr, ["scale_0", "scale_1", "scale_2"]))
    opac = np.array(_fields(arr, ["opacity"])[:, 0])
    sh = np.empty((n, k, 3), np.float32)
    sh[:, 0] = _fields(arr, ["f_dc_0", "f_dc_1", "f_dc_2"])
    if k > 1:
        # channel-major file order [N, 3, K-1] -> coefficient-major [N, K, 3]
        sh[:, 1:] = _fields(arr, lay.rest).reshape(n, 3, k - 1).transpose(0, 2, 1)
    normals = np.array(_fields(arr, _NORMAL_NAMES)) if lay.has_normals else None
    extras = {name: np.array(_native(arr[name]), copy=True) for name in lay.extras}
    del arr  # drop the file mapping
    return _cloud_from_columns(h, means, quats, log_scales, opac, sh, normals, extras, nonfinite)


def read_ply(path: str | os.PathLike, drop_nonfinite: bool = False) -> GaussianCloud:
    """Read an Inria-layout 3DGS PLY (or a SuperSplat compressed PLY) into a :class:`GaussianCloud`.

    Properties are matched by name; normals are kept when present (``cloud.normals``, else ``None``);
    unknown vertex properties go to ``cloud.extras`` with their dtype, in file order. Required properties
    may be ``float`` or ``double`` (doubles are rounded to float32). A file with a ``chunk`` element and
    ``packed_*`` vertex properties is read with :func:`read_compressed_ply`.

    Rows with a NaN or Inf in the mean, quaternion, scale, opacity or SH raise :class:`PlyError` (naming the
    first bad rows and the count); with ``drop_nonfinite=True`` they are dropped and a ``RuntimeWarning``
    is issued. Normals and extras are not checked.
    """
    h = _parse_header(path)
    if _is_compressed(h):
        return _read_compressed(h, "drop" if drop_nonfinite else "raise")
    return _read_inria(h, "drop" if drop_nonfinite else "raise")


# ====================================================================== compressed PLY
def _unorm(v: np.ndarray, shift: int, bits: int) -> np.ndarray:
    mask = (1 << bits) - 1
    return ((v >> np.uint32(shift)) & np.uint32(mask)).astype(np.float64) / mask


def _read_compressed(h: _Header, nonfinite: _NonFinite) -> GaussianCloud:
    chunk_el, vertex_el, sh_el = h.element("chunk"), h.element("vertex"), h.element("sh")
    if chunk_el is None:
        raise h.err("compressed PLY has no 'chunk' element")
    if vertex_el is None:
        raise h.err(f"no 'vertex' element (elements: {[e.name for e in h.elements]})")
    for el in (chunk_el, vertex_el) + ((sh_el,) if sh_el is not None else ()):
        lists = [p.name for p in el.props if p.is_list]
        if lists:
            raise h.err(f"element {el.name!r} has list properties {lists}; compressed PLY data must be scalar")
    has_color = any(chunk_el.prop(n) is not None for n in _CHUNK_COLOR_NAMES)
    need_chunk = _CHUNK_NAMES + (_CHUNK_COLOR_NAMES if has_color else [])
    missing = [n for n in need_chunk if chunk_el.prop(n) is None] + \
              [n for n in _PACKED_NAMES if vertex_el.prop(n) is None]
    if missing:
        raise h.err(f"compressed PLY is missing properties: {', '.join(missing)}")
    bad = [f"{n} ({chunk_el.prop(n).ply_type})" for n in need_chunk if chunk_el.prop(n).type[0] != "f"]
    bad += [f"{n} ({vertex_el.prop(n).ply_type})" for n in _PACKED_NAMES
            if vertex_el.prop(n).type not in ("u4", "i4")]
    if bad:
        raise h.err(f"compressed PLY properties have the wrong type (chunk: float, packed_*: uint): {', '.join(bad)}")
    n = vertex_el.count
    n_chunks = -(-n // CHUNK_SIZE)
    if chunk_el.count != n_chunks:
        raise h.err(f"compressed PLY has {chunk_el.count} chunks for {n} splats; expected {n_chunks} "
                    f"(one per {CHUNK_SIZE})")
    n_rest = 0
    if sh_el is not None:
        rest_names = [p.name for p in sh_el.props]
        n_rest = len(rest_names)
        if n_rest not in (9, 24, 45):
            raise h.err(f"compressed PLY 'sh' element has {n_rest} properties; expected 9, 24 or 45 f_rest_*")
        if rest_names != [f"f_rest_{i}" for i in range(n_rest)] or any(p.type != "u1" for p in sh_el.props):
            raise h.err("compressed PLY 'sh' element must hold uchar f_rest_0.. in order")
        if sh_el.count != n:
            raise h.err(f"compressed PLY 'sh' element has {sh_el.count} rows for {n} splats")
    wanted = ["chunk", "vertex"] + (["sh"] if sh_el is not None else [])
    data = _read_elements(h, wanted)
    ch = data["chunk"]
    vx = data["vertex"]
    ci = np.arange(n) // CHUNK_SIZE

    def chunk_col(name: str) -> np.ndarray:
        return ch[name].astype(np.float64)[ci]

    def lerp(lo: str, hi: str, t: np.ndarray) -> np.ndarray:
        a, b = chunk_col(lo), chunk_col(hi)
        return a * (1.0 - t) + b * t

    pos = _native(vx["packed_position"]).view(np.uint32)
    means = np.stack([lerp("min_x", "max_x", _unorm(pos, 21, 11)),
                      lerp("min_y", "max_y", _unorm(pos, 11, 10)),
                      lerp("min_z", "max_z", _unorm(pos, 0, 11))], 1)
    # Scales: the chunk bounds are log scales already (the packer quantises Inria's scale_* directly).
    sc = _native(vx["packed_scale"]).view(np.uint32)
    log_scales = np.stack([lerp("min_scale_x", "max_scale_x", _unorm(sc, 21, 11)),
                           lerp("min_scale_y", "max_scale_y", _unorm(sc, 11, 10)),
                           lerp("min_scale_z", "max_scale_z", _unorm(sc, 0, 11))], 1)
    # Rotation: 2-bit index of the largest |component| (made positive), then the other three in order,
    # 10 bits each, mapping [-1/sqrt2, 1/sqrt2] to [0, 1]. Components are in file order rot_0..3 = wxyz.
    rot = _native(vx["packed_rotation"]).view(np.uint32)
    abc = np.stack([(_unorm(rot, s, 10) - 0.5) * math.sqrt(2.0) for s in (20, 10, 0)], 1)
    largest = (rot >> np.uint32(30)).astype(np.int64)
    big = np.sqrt(np.maximum(0.0, 1.0 - (abc * abc).sum(1)))
    quats = np.empty((n, 4))
    slot = np.arange(4)[None, :]
    # the three small components fill the slots other than `largest`, keeping their order
    small_slot = np.where(slot[:, :3] < largest[:, None], slot[:, :3], slot[:, :3] + 1)
    quats[np.arange(n)[:, None], small_slot] = abc
    quats[np.arange(n), largest] = big
    # Colour: RGBA8; RGB relative to the chunk colour bounds when present, absolute otherwise.
    col = _native(vx["packed_color"]).view(np.uint32)
    rgb_t = [_unorm(col, 24, 8), _unorm(col, 16, 8), _unorm(col, 8, 8)]
    if has_color:
        rgb = np.stack([lerp(f"min_{c}", f"max_{c}", t) for c, t in zip("rgb", rgb_t)], 1)
    else:
        rgb = np.stack(rgb_t, 1)
    # alpha 0 or 1 would be an infinite logit: clamp to half a quantisation step inside (0, 1)
    alpha = np.clip(_unorm(col, 0, 8), 0.5 / 255, 1.0 - 0.5 / 255)
    opac = np.log(alpha) - np.log1p(-alpha)
    k = {0: 1, 9: 4, 24: 9, 45: 16}[n_rest]
    sh = np.empty((n, k, 3), np.float32)
    sh[:, 0] = (rgb - 0.5) / C0
    if n_rest:
        q = np.stack([data["sh"][f"f_rest_{i}"] for i in range(n_rest)], 1).astype(np.float64)
        # byte -> [0, 1] at bin centres, with the end bins pinned to the ends; value range [-4, 4]
        u = np.where(q == 0, 0.0, np.where(q == 255, 1.0, (q + 0.5) / 256.0))
        rest = ((u - 0.5) * 8.0).astype(np.float32)
        sh[:, 1:] = rest.reshape(n, 3, k - 1).transpose(0, 2, 1)
    known = set(_PACKED_NAMES)
    extras = {p.name: np.array(_native(vx[p.name]), copy=True) for p in vertex_el.props if p.name not in known}
    f32 = np.float32
    return _cloud_from_columns(h, means.astype(f32), quats.astype(f32), log_scales.astype(f32),
                               opac.astype(f32), sh, None, extras, nonfinite)


def read_compressed_ply(path: str | os.PathLike, drop_nonfinite: bool = False) -> GaussianCloud:
    """Read a SuperSplat / PlayCanvas compressed PLY into Inria pre-activation values.

    Format (as written by SuperSplat and ``splat-transform``): a ``chunk`` element (one row per 256 splats:
    float ``min_/max_x,y,z``, ``min_/max_scale_x,y,z`` which are **log** scales, optionally
    ``min_/max_r,g,b`` colour bounds), a ``vertex`` element of uint ``packed_position`` (11/10/11 bits,
    lerp in the chunk box), ``packed_rotation`` (2-bit index of the largest component, then the other three
    of ``rot_0..3`` = wxyz in order as 10-bit values of ``[-1/sqrt2, 1/sqrt2]``), ``packed_scale`` (11/10/11,
    lerp in the chunk log-scale box) and ``packed_color`` (8/8/8/8: RGB colour, then alpha = sigmoid of the
    opacity), and an optional ``sh`` element of uchar ``f_rest_i`` (channel-major, value ``8 * (b/256 - 0.5)``
    at bin centres, range [-4, 4]).

    Output: ``f_dc = (colour - 0.5) / C0``, ``opacity = logit(alpha)`` with alpha clamped to
    ``[0.5/255, 1 - 0.5/255]`` (bytes 0 and 255 would be infinite), unit quaternions wxyz (the sign may
    differ from the original: q and -q are the same rotation), no normals. Unknown vertex properties are
    kept in ``extras``. NaN/Inf rows are handled as in :func:`read_ply`.
    """
    h = _parse_header(path)
    return _read_compressed(h, "drop" if drop_nonfinite else "raise")


# ====================================================================== writing
def _extra_column(path: Path, name: str, values: np.ndarray, n: int) -> np.ndarray:
    a = np.asarray(values)
    if not isinstance(name, str) or not name or not name.isascii() or any(c.isspace() for c in name):
        raise PlyError(f"{path}: extra {name!r} is not a valid PLY property name (ASCII, no spaces)")
    if _RESERVED_RE.match(name) or name.startswith("packed_"):
        raise PlyError(f"{path}: extra {name!r} clashes with a 3DGS property name; rename it")
    if a.shape != (n,):
        raise PlyError(f"{path}: extra {name!r} has shape {list(a.shape)}, expected [{n}]")
    kind, size = a.dtype.kind, a.dtype.itemsize
    if kind == "b":
        return a.astype(np.uint8)
    if kind in "iu" and size == 8:
        target = np.int32 if kind == "i" else np.uint32
        info = np.iinfo(target)
        if n and (a.min() < info.min or a.max() > info.max):
            raise PlyError(f"{path}: extra {name!r} ({a.dtype}) has values in [{a.min()}, {a.max()}], outside "
                           f"the {np.dtype(target).name} range a PLY property can hold")
        return a.astype(target)
    if kind == "f" and size == 2:
        return a.astype(np.float32)
    code = f"{kind}{size}"
    if code not in _WRITE_TYPES:
        raise PlyError(f"{path}: extra {name!r} has dtype {a.dtype}, which has no PLY type "
                       f"(use bool, int8..int64, uint8..uint64, float16/32/64)")
    return a


def _t2np(t: torch.Tensor | None) -> np.ndarray | None:
    return None if t is None else t.detach().to("cpu", torch.float32).numpy()


WRITE_CHUNK_ROWS = 1 << 16
"""Rows packed per write: a reused ~16 MiB buffer instead of one file-sized array (fresh memory is slow to
touch, and a 1M-Gaussian file is ~250 MB)."""


def write_ply(path: str | os.PathLike, cloud: GaussianCloud, binary: bool = True) -> None:
    """Write ``cloud`` in the Inria layout (``binary=False``: the same layout as ASCII).

    Properties, in order: ``x y z nx ny nz f_dc_0..2 f_rest_* opacity scale_0..2 rot_0..3`` as float32
    (normals are ``cloud.normals`` or zeros), then every extra in ``cloud.extras`` order with its dtype
    (bool -> uchar; int64/uint64 -> int/uint with a range check; float16 -> float). Binary files are
    ``binary_little_endian 1.0`` with one ``vertex`` element. The file is written to a temporary and
    renamed into place. ASCII floats use 9 significant digits (float32 round-trips exactly).
    Problems with the cloud (an extra that has no PLY type, clashes with a 3DGS name, or is out of
    range) raise :class:`PlyError` before anything is written.
    """
    path = Path(path)
    n = len(cloud)
    k = cloud.sh.shape[1]
    nrest = 3 * (k - 1)
    names = (["x", "y", "z"] + _NORMAL_NAMES + ["f_dc_0", "f_dc_1", "f_dc_2"]
             + [f"f_rest_{i}" for i in range(nrest)] + ["opacity", "scale_0", "scale_1", "scale_2",
                                                          "rot_0", "rot_1", "rot_2", "rot_3"])
    nf = len(names)
    extras = {name: _extra_column(path, name, v, n) for name, v in cloud.extras.items()}
    dtype = np.dtype([(nm, "<f4") for nm in names] + [(nm, a.dtype.newbyteorder("<")) for nm, a in extras.items()])
    means, normals, sh = _t2np(cloud.means), _t2np(cloud.normals), _t2np(cloud.sh)
    opac, log_scales, quats = _t2np(cloud.logit_opacities), _t2np(cloud.log_scales), _t2np(cloud.quats)

    def rows(s: int, e: int, buf: np.ndarray) -> np.ndarray:
        """Rows s:e packed into ``buf``."""
        arr = buf[: e - s]
        # the float block is the first nf*4 bytes of each row: fill it through one strided [m, nf] view
        block = arr.view(np.uint8).reshape(e - s, dtype.itemsize)[:, : 4 * nf].view("<f4")
        block[:, 0:3] = means[s:e]
        block[:, 3:6] = 0.0 if normals is None else normals[s:e]
        block[:, 6:9] = sh[s:e, 0]
        for c in range(3 if nrest else 0):  # coefficient-major -> channel-major: all R, then G, then B
            block[:, 9 + c * (k - 1): 9 + (c + 1) * (k - 1)] = sh[s:e, 1:, c]
        o = 9 + nrest
        block[:, o] = opac[s:e]
        block[:, o + 1: o + 4] = log_scales[s:e]
        block[:, o + 4: o + 8] = quats[s:e]
        for nm, a in extras.items():
            arr[nm] = a[s:e]
        return arr

    fmt = "binary_little_endian" if binary else "ascii"
    header = ["ply", f"format {fmt} 1.0", f"element vertex {n}"]
    header += [f"property float {nm}" for nm in names]
    header += [f"property {_WRITE_TYPES[a.dtype.kind + str(a.dtype.itemsize)]} {nm}" for nm, a in extras.items()]
    header += ["end_header"]
    head = ("\n".join(header) + "\n").encode("ascii")
    step = WRITE_CHUNK_ROWS
    buf = np.empty(min(n, step), dtype)
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        f.write(head)
        for s in range(0, n, step):
            chunk = rows(s, min(n, s + step), buf)
            if binary:
                chunk.tofile(f)
            else:
                _write_ascii_rows(f, chunk)


def _write_ascii_rows(f, arr: np.ndarray) -> None:
    fmts, cols = [], []
    for nm in arr.dtype.names:
        dt = arr.dtype.fields[nm][0]
        fmts.append("%.9g" if dt.kind == "f" and dt.itemsize == 4 else "%.17g" if dt.kind == "f" else "%d")
        cols.append(arr[nm].tolist())
    line = " ".join(fmts) + "\n"
    f.write("".join(line % r for r in zip(*cols)).encode("ascii"))


# ====================================================================== info
def ply_info(path: str | os.PathLike) -> dict:
    """Summary of a 3DGS PLY for ``dgh avatar info`` (JSON-serialisable).

    Keys: ``path``, ``format``, ``count``, ``sh_degree``, ``compressed``, ``properties`` (vertex property
    names in file order), ``bounds`` (``min``/``max`` of the finite means), ``nonfinite_rows`` (count of
    rows with NaN/Inf in a Gaussian field), ``nonfinite_examples`` (first row indices), ``extras`` (names).
    Files with NaN/Inf rows are summarised, not rejected; any other problem raises :class:`PlyError`.
    """
    h = _parse_header(path)
    compressed = _is_compressed(h)
    cloud = _read_compressed(h, "ignore") if compressed else _read_inria(h, "ignore")
    bad = cloud.nonfinite_rows()
    lo, hi = cloud.bounds()
    vertex = h.element("vertex")
    return {
        "path": str(h.path),
        "format": h.format,
        "count": len(cloud),
        "sh_degree": cloud.sh_degree,
        "compressed": compressed,
        "properties": vertex.names,
        "bounds": {"min": [float(v) for v in lo], "max": [float(v) for v in hi]},
        "nonfinite_rows": len(bad),
        "nonfinite_examples": [int(i) for i in bad[:NONFINITE_EXAMPLES]],
        "extras": list(cloud.extras),
    }
