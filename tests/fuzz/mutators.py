"""Seeded mutators for the reader fuzz tests: byte-level damage plus format-aware edits.

Every mutant is a pure function of ``(seed bytes, kind, case key)``: :func:`mutate` seeds a
``random.Random`` with the case key, so a failing case is reproduced from its key alone
(``run_fuzz.py --target T --case N``).

Kinds (the targets in :mod:`targets` say which apply to their format):

- ``bytes``: bit flips, interesting byte values, truncation, deletion, insertion, duplication, and
  aligned int32/int64 overwrites with boundary values (counts of 0, -1, 2^31-1, 2^62 ...).
- ``nan``: float32 / float64 payload words (in the data after the header) set to NaN, +-Inf, 1e38.
- ``ply_header``: PLY header edits: element counts (0, -1, +-1, 2^31, 2^63, garbage), property types,
  property lists (delete, duplicate, swap, rename, turn into a list), the format line, end_header.
- ``text``: token edits of text formats (BVH, USDA, ASCII PLY): numbers to NaN/Inf/huge/negative/
  garbage, lines deleted or duplicated, truncation at a line.
- ``json``: a parsed JSON document with one node replaced (wrong type, NaN, huge, deleted key).
- ``npz``: an npz rebuilt with one array changed (dtype, shape, NaN/Inf, object dtype, missing, a
  scalar) or its ``.npy`` header edited (shape, dtype, order) with a valid zip CRC.
"""
from __future__ import annotations

import io
import json
import math
import random
import re
import struct
import zipfile

import numpy as np

INTERESTING_BYTES = [0x00, 0x01, 0x7F, 0x80, 0xFF, 0x20, 0x0A, 0x2D]
INTERESTING_INTS = [0, 1, -1, 2, 3, 255, 256, 65535, 65536, 2**31 - 1, -2**31, 2**30, 10**9, 2**24 + 1]
INTERESTING_COUNTS = ["0", "-1", "1", "2", "2147483647", "2147483648", "4294967295", "9223372036854775807",
                      "99999999999999999999", "1e6", "0x10", "abc", "", "3.5"]
NONFINITE_F32 = [struct.pack("<f", v) for v in (math.nan, math.inf, -math.inf)] + [struct.pack("<f", 1e38)]
NONFINITE_F64 = [struct.pack("<d", v) for v in (math.nan, math.inf, -math.inf, 1e308)]
TEXT_NUMBERS = ["nan", "NaN", "inf", "-inf", "1e39", "-1e309", "1e308", "0", "-1", "-0", "99999999999",
                "2147483648", "4294967296", "1e-45", "abc", "", "1.5.2", "++1", "0x1F"]
PLY_TYPES = ["char", "uchar", "short", "ushort", "int", "uint", "float", "double", "int8", "float64",
             "list uchar float", "list int int", "banana"]
JSON_VALUES = [None, "", "x", -1, 0, 1, 2**63, 10**30, 1e308, -1e308, math.nan, math.inf, True, [], {}, [1, 2],
               {"a": 1}, "../../etc/passwd", "\u00e9\u4e2d"]


def mutate(data: bytes, kinds: list[str], key: str) -> bytes:
    """One mutant of ``data``: one to three operations of the given ``kinds``, chosen by ``key``."""
    rng = random.Random(key)
    out = data
    for _ in range(rng.choice([1, 1, 1, 2, 3])):
        kind = rng.choice(kinds)
        out = _OPS[kind](out, rng)
    return out


# ---------------------------------------------------------------------------------- bytes
def header_end(data: bytes) -> int:
    """Offset just past a text header (PLY ``end_header``, npy header) or 0 when there is none."""
    m = re.search(rb"end_header\r?\n", data[:1 << 16])
    return m.end() if m else 0


def _bytes(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data)
    n = len(b)
    op = rng.randrange(9)
    if n == 0:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 16)))
    pos = rng.randrange(n)
    if op == 0:  # bit flips
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(n)
            b[i] ^= 1 << rng.randrange(8)
    elif op == 1:
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(n)] = rng.choice(INTERESTING_BYTES)
    elif op == 2:  # truncation: often inside the first bytes (headers), else anywhere
        cut = rng.randrange(min(n, 256)) if rng.random() < 0.3 else rng.randrange(n)
        return bytes(b[:cut])
    elif op == 3:
        del b[pos: pos + rng.randint(1, max(1, min(64, n // 4)))]
    elif op == 4:
        b[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 32)))
    elif op == 5:  # duplicate a chunk (repeated headers, records)
        e = min(n, pos + rng.randint(1, 64))
        b[pos:pos] = b[pos:e]
    elif op in (6, 7):  # aligned integer overwrite: counts and sizes of binary formats
        width = 4 if op == 6 else 8
        if n >= width:
            start = header_end(data)
            lo = start if start < n - width and rng.random() < 0.5 else 0
            i = rng.randrange(lo, n - width + 1)
            i -= (i - lo) % width
            v = rng.choice(INTERESTING_INTS) if width == 4 else rng.choice(INTERESTING_INTS + [2**62, -2**63])
            fmt = "<i" if width == 4 else "<q"
            v = max(min(v, 2**(8 * width - 1) - 1), -2**(8 * width - 1))
            b[i:i + width] = struct.pack(fmt, v)
    else:  # zero or 0xFF a run
        e = min(n, pos + rng.randint(1, 16))
        b[pos:e] = bytes([rng.choice([0, 0xFF])]) * (e - pos)
    return bytes(b)


def _nan(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data)
    start = header_end(data)
    for _ in range(rng.randint(1, 4)):
        width = 4 if rng.random() < 0.8 else 8
        if len(b) - start < width:
            return bytes(b)
        i = rng.randrange(start, len(b) - width + 1)
        if rng.random() < 0.7:
            i -= (i - start) % width
        b[i:i + width] = rng.choice(NONFINITE_F32 if width == 4 else NONFINITE_F64)
    return bytes(b)


# ---------------------------------------------------------------------------------- text
def _split_header(data: bytes) -> tuple[list[str], bytes] | None:
    end = header_end(data)
    if not end:
        return None
    try:
        text = data[:end].decode("ascii")
    except UnicodeDecodeError:
        return None
    return text.splitlines(), data[end:]


def _ply_header(data: bytes, rng: random.Random) -> bytes:
    parts = _split_header(data)
    if parts is None:
        return _bytes(data, rng)
    lines, body = parts
    idx_el = [i for i, ln in enumerate(lines) if ln.startswith("element ")]
    idx_pr = [i for i, ln in enumerate(lines) if ln.startswith("property ")]
    op = rng.randrange(10)
    if op <= 2 and idx_el:  # element counts: the most dangerous edit
        i = rng.choice(idx_el)
        t = lines[i].split()
        old = int(t[2]) if len(t) > 2 and t[2].lstrip("-").isdigit() else 0
        t[2:] = [rng.choice(INTERESTING_COUNTS + [str(old + 1), str(old - 1), str(old * 2), str(old * 256)])]
        lines[i] = " ".join(t)
    elif op == 3 and idx_pr:
        i = rng.choice(idx_pr)
        t = lines[i].split()
        lines[i] = f"property {rng.choice(PLY_TYPES)} {t[-1]}"
    elif op == 4 and idx_pr:
        del lines[rng.choice(idx_pr)]
    elif op == 5 and idx_pr:
        i = rng.choice(idx_pr)
        lines.insert(i, lines[i] if rng.random() < 0.5 else f"property float extra_{rng.randrange(99)}")
    elif op == 6 and len(idx_pr) > 1:
        i, j = rng.sample(idx_pr, 2)
        lines[i], lines[j] = lines[j], lines[i]
    elif op == 7 and idx_pr:
        i = rng.choice(idx_pr)
        t = lines[i].split()
        t[-1] = rng.choice(["x", "nsegs", "f_rest_0", "rot_0", "opacity", "packed_position", "", "a b"])
        lines[i] = " ".join(t)
    elif op == 8:
        fi = next((i for i, ln in enumerate(lines) if ln.startswith("format")), 1)
        lines[fi] = rng.choice(["format ascii 1.0", "format binary_big_endian 1.0", "format binary_little_endian 1.0",
                                "format binary_little_endian 2.0", "format foo 1.0", "format", ""])
    else:
        pos = rng.randrange(1, len(lines) + 1)
        lines.insert(pos, rng.choice(["element extra 3", "element vertex 1", "property float x", "comment x",
                                      "end_header", "garbage line", "element strand 99999999999"]))
    return ("\n".join(lines) + "\n").encode("ascii", "replace") + body


_NUM_RE = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def _text(data: bytes, rng: random.Random) -> bytes:
    op = rng.randrange(6)
    nums = list(_NUM_RE.finditer(data[: 1 << 20]))
    if op <= 2 and nums:
        for _ in range(rng.randint(1, 3)):
            m = rng.choice(nums)
            new = rng.choice(TEXT_NUMBERS).encode()
            data = data[: m.start()] + new + data[m.end():]
            nums = list(_NUM_RE.finditer(data[: 1 << 20]))
            if not nums:
                break
        return data
    lines = data.split(b"\n")
    if len(lines) < 2:
        return _bytes(data, rng)
    i = rng.randrange(len(lines))
    if op == 3:
        del lines[i]
    elif op == 4:
        lines.insert(i, lines[rng.randrange(len(lines))])
    else:
        lines = lines[:i]
    return b"\n".join(lines)


# ---------------------------------------------------------------------------------- json
def _json(data: bytes, rng: random.Random) -> bytes:
    try:
        doc = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        return _bytes(data, rng)
    nodes: list[tuple[object, object]] = []  # (container, key)

    def walk(o):
        if isinstance(o, dict):
            for k, v in o.items():
                nodes.append((o, k))
                walk(v)
        elif isinstance(o, list):
            for k, v in enumerate(o):
                nodes.append((o, k))
                walk(v)

    walk(doc)
    if not nodes:
        return json.dumps(rng.choice(JSON_VALUES)).encode()
    for _ in range(rng.randint(1, 2)):
        parent, k = rng.choice(nodes)
        try:
            if isinstance(parent, dict) and rng.random() < 0.25:
                del parent[k]
            elif isinstance(parent, list) and rng.random() < 0.15:
                parent.append(parent[k])  # a list one longer (a sequence more than the counts say)
            else:
                parent[k] = rng.choice(JSON_VALUES)
        except (KeyError, IndexError):
            pass
    if rng.random() < 0.05:
        doc = rng.choice([[doc], "text", 3, None])
    return json.dumps(doc).encode()  # NaN/Infinity as Python's json writes them


# ---------------------------------------------------------------------------------- npz
def _npz_members(data: bytes) -> dict[str, bytes] | None:
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            return {n: zf.read(n) for n in zf.namelist()}
    except Exception:  # a damaged seed (an earlier operation): fall back to bytes
        return None


def _zip(members: dict[str, bytes], compress: bool) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as zf:
        for n, b in members.items():
            zf.writestr(n, b)
    return buf.getvalue()


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=True)
    return buf.getvalue()


def _npz(data: bytes, rng: random.Random) -> bytes:
    members = _npz_members(data)
    if not members:
        return _bytes(data, rng)
    name = rng.choice(sorted(members))
    raw = members[name]
    op = rng.randrange(10)
    if op == 0:  # npy header edit with a valid CRC: shape / dtype / order lie about the data
        m = re.search(rb"\{.*?\}", raw[:4096])
        if m:
            hdr = m.group(0)
            edit = rng.randrange(4)
            if edit == 0:
                hdr = re.sub(rb"'shape': \([^)]*\)", rng.choice(
                    [b"'shape': (1099511627776,)", b"'shape': (4294967296, 3)", b"'shape': (0,)", b"'shape': ()",
                     b"'shape': (-1,)", b"'shape': (3, 1000000, 1000000)", b"'shape': (2, 2)"]), hdr)
            elif edit == 1:
                hdr = re.sub(rb"'descr': '[^']*'", rng.choice(
                    [b"'descr': '<f8'", b"'descr': '|u1'", b"'descr': '|O'", b"'descr': '<U10'", b"'descr': '>i4'",
                     b"'descr': '|V1000000000'", b"'descr': 'zz'"]), hdr)
            elif edit == 2:
                hdr = hdr.replace(b"False", b"True") if b"False" in hdr else hdr.replace(b"True", b"False")
            else:
                hdr = hdr[: rng.randrange(len(hdr))]
            raw = raw[: m.start()] + hdr + raw[m.end():]
        members[name] = raw
        return _zip(members, compress=False)
    try:
        a = np.load(io.BytesIO(raw), allow_pickle=False)
    except Exception:
        return _bytes(data, rng)
    if op == 1:
        del members[name]
    elif op == 2 and a.size and a.dtype.kind == "f":
        a = a.copy()
        flat = a.reshape(-1)
        for _ in range(rng.randint(1, 3)):
            flat[rng.randrange(flat.size)] = rng.choice([np.nan, np.inf, -np.inf])
        members[name] = _npy(a)
    elif op == 3:
        try:
            members[name] = _npy(a.astype(rng.choice([np.float64, np.int64, np.uint8, np.bool_, np.float16,
                                                      np.complex64, np.str_])))
        except (ValueError, TypeError):
            members[name] = _npy(np.zeros(a.shape, np.int8))
    elif op == 4:
        shp = rng.choice([(0,), (), (1,), (a.size,), a.shape[::-1], a.shape + (1,), a.shape[1:]])
        try:
            members[name] = _npy(np.resize(a, shp) if shp != () else np.asarray(a.reshape(-1)[:1]).reshape(()))
        except (ValueError, IndexError):
            members[name] = _npy(np.zeros(shp, a.dtype))
    elif op == 5:
        members[name] = _npy(np.array([{"x": 1}, None], dtype=object))
    elif op == 6:
        members[name] = _npy(np.array(rng.choice(["text", 1e308, -1, np.nan, 0])))
    elif op == 7 and a.size:
        cut = rng.randrange(a.shape[0]) if a.ndim else 0
        members[name] = _npy(a[:cut] if a.ndim else a)
    elif op == 8 and a.size and a.dtype.kind in "iu":
        a = a.copy()
        a.reshape(-1)[rng.randrange(a.size)] = rng.choice([-1, 0, 2**31 - 1, np.iinfo(a.dtype).max, np.iinfo(a.dtype).min])
        members[name] = _npy(a)
    else:
        members[name.replace(".npy", "") + "_x.npy" if rng.random() < 0.5 else name] = _npy(np.zeros(3))
    return _zip(members, compress=rng.random() < 0.3)


_OPS = {"bytes": _bytes, "nan": _nan, "ply_header": _ply_header, "text": _text, "json": _json, "npz": _npz}
KINDS = tuple(_OPS)


# ---------------------------------------------------------------------------------- torch checkpoints
def _ckpt(data: bytes, rng: random.Random) -> bytes:
    """A checkpoint dict re-saved with one value changed (types, NaN weights, shapes, missing keys)."""
    import torch

    try:
        obj = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception:
        return _bytes(data, rng)
    nodes: list[tuple[object, object]] = []

    def walk(o, depth=0):
        if depth > 6:
            return
        items = o.items() if isinstance(o, dict) else enumerate(o) if isinstance(o, (list,)) else ()
        for k, v in list(items):
            nodes.append((o, k))
            walk(v, depth + 1)

    walk(obj)
    if not nodes:
        return _bytes(data, rng)
    tensors = [(p, k) for p, k in nodes if isinstance(p[k], torch.Tensor)]
    for _ in range(rng.randint(1, 2)):
        parent, k = rng.choice(tensors) if tensors and rng.random() < 0.5 else rng.choice(nodes)
        if (k not in parent) if isinstance(parent, dict) else (k >= len(parent)):
            continue  # the first change deleted it (or shortened its list): nothing left to change there
        v = parent[k]
        if isinstance(v, torch.Tensor):
            op = rng.randrange(6)
            if op == 0 and v.is_floating_point() and v.numel():
                v = v.clone()
                v.view(-1)[rng.randrange(v.numel())] = rng.choice([math.nan, math.inf, -math.inf])
            elif op == 1:
                v = v.reshape(-1)[: max(0, v.numel() - 1)]
            elif op == 2:
                v = v.to(rng.choice([torch.float64, torch.int64, torch.bool, torch.float16, torch.uint8]))
            elif op == 3:
                v = torch.empty(0)
            elif op == 4:
                v = v.reshape(-1).repeat(2)
            else:
                v = rng.choice([None, 3, "x"])
        elif isinstance(parent, dict) and rng.random() < 0.3:
            del parent[k]
            continue
        else:
            v = rng.choice(JSON_VALUES + [torch.zeros(2), (1, 2)])
        parent[k] = v
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


_OPS["ckpt"] = _ckpt
KINDS = tuple(_OPS)
