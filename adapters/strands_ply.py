"""Strand PLY (vertex + strand elements) reader and writer; see :mod:`dgh_avatar.adapters.strands`."""

from __future__ import annotations

from pathlib import Path
from dataclasses import dataclass, field

import numpy as np

from dgh_avatar.groom import Groom

from .strands_common import StrandFormatError, _PLY_HEADER_MAX_BYTES, _RawStrands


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
