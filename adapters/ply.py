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

import os
from pathlib import Path

import numpy as np
import torch

from dgh_avatar.gaussians import GaussianCloud
from dgh_avatar.io_utils import atomic_write

__all__ = ["PlyError", "ply_info", "read_compressed_ply", "read_ply", "write_ply"]
# Split into rooms; every name below was defined here before and stays importable from this module.
from .ply_format import (C0, HEADER_CAP, CHUNK_SIZE, NONFINITE_EXAMPLES, _PLY_TYPES, _WRITE_TYPES, _FORMATS,
    _SH_REST_COUNTS, _BASE_NAMES, _NORMAL_NAMES, _F_REST_RE, _RESERVED_RE, _PACKED_NAMES, _CHUNK_NAMES,
    _CHUNK_COLOR_NAMES, _NonFinite, PlyError, _Prop, _Element, _Header, _parse_header, _element_dtype,
    _native, _read_elements, _read_elements_ascii, _Layout, _inria_layout, _fields, _nonfinite_rows,
    _cloud_from_columns, _is_compressed)  # noqa: F401  (re-exported)
from .compressed_ply_read import (_unorm, _read_compressed, read_compressed_ply)  # noqa: F401  (re-exported)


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
