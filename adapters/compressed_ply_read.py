"""SuperSplat / PlayCanvas compressed PLY reader (:func:`read_compressed_ply`).

Split out of ``ply.py`` unchanged (``ply.py`` re-exports it); the writer lives in ``compressed_ply.py``."""
from __future__ import annotations

import math
import os

import numpy as np

from dgh_avatar.gaussians import GaussianCloud

from .ply_format import (C0, CHUNK_SIZE, _PACKED_NAMES, _CHUNK_NAMES, _CHUNK_COLOR_NAMES, _NonFinite,
    _Header, _parse_header, _native, _read_elements, _cloud_from_columns)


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
