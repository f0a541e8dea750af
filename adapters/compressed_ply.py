"""Compact Gaussian files: SuperSplat / PlayCanvas compressed PLY (writing), and layered sequences that
store the body once and every other layer per frame.

Convention (compressed PLY, the layout :func:`dgh_avatar.adapters.ply.read_compressed_ply` reads):
    Splats are sorted along a Morton (z-order) curve of their quantised means, as SuperSplat does (within
    each ``layer`` id first, when the cloud has that extra), and cut into chunks of 256 consecutive splats,
    so that each chunk covers a small box of one layer. Per chunk (element
    ``chunk``, float32): ``min_/max_x,y,z`` (the chunk's box of means), ``min_/max_scale_x,y,z`` (its box of
    **log** scales, clamped to [-20, 20]) and ``min_/max_r,g,b`` (its box of DC colours ``C0 f_dc + 0.5``).
    Per splat (element ``vertex``, uint32 each):

    - ``packed_position``: x, y, z in the chunk box as 11/10/11-bit fractions (bits 21-31, 11-20, 0-10);
    - ``packed_rotation``: the unit quaternion **wxyz** (``rot_0..3``) by its smallest three: bits 30-31 the
      index of the largest |component| (whose sign is made positive: q and -q are one rotation), then the
      other three in order, 10 bits each, mapping [-1/sqrt2, 1/sqrt2] to [0, 1023];
    - ``packed_scale``: the log scales in the chunk's log-scale box, 11/10/11 bits;
    - ``packed_color``: R, G, B in the chunk's colour box and alpha = sigmoid(opacity), 8 bits each
      (bits 24, 16, 8, 0).

    With SH degree > 0 an element ``sh`` holds uchar ``f_rest_0..`` (Inria's channel-major order), each
    ``clamp(floor((v / 8 + 0.5) * 256), 0, 255)``, i.e. values in [-4, 4] at 1/32 steps. Every value is
    rounded to the nearest level, so a decoded value is within half a level of the original (positions:
    chunk extent / 4094 per axis; colours: chunk range / 510; alpha: 1/510) except SH values outside [-4, 4]
    and log scales outside [-20, 20], which are clamped.

    PlayCanvas and SuperSplat accept a compressed PLY only when its elements are exactly ``chunk``,
    ``vertex`` (the four packed properties) and optionally ``sh``, so extras (e.g. ``layer``) are dropped by
    default; ``extras="keep"`` writes them after ``packed_color`` for this SDK's reader (other viewers then
    refuse the file). Normals are not stored.

Convention (layered sequence folder, ``manifest.json`` key ``"layout": "layered"``)::

    manifest.json        layout, format, fps, layer ids, frame files, SH degree, Gaussian counts
    body.compressed.ply  the body once, in its canonical pose (``body.ply`` when written uncompressed)
    body_skin.npz        ``head_weight [N]`` of the body file's rows (only when the body has head skinning)
    motion.npz           the head motion (``HeadMotion.save``): frame t's body is the body skinned by pose t
    hair_00000.compressed.ply ...  every non-body layer, one file per frame and layer
                         (``<layer>_<t:05d>.compressed.ply``, PlayCanvas' conventional suffix; ``.ply``
                         when uncompressed)
    strands_hair.npz     the hair strands ``points [T, S, V, 3]`` and ``fps`` (as ``export_sequence``)

    ``manifest["frames"]`` is a list with one ``{layer name: file name}`` dict per frame. Frame t is
    rebuilt by :func:`read_layered_sequence`: ``skin_head(body, pose_t, head_weight)`` merged with each
    layer's file of frame t (``extras["layer"]`` ids from ``manifest["layers"]``, body = 0), which is what
    ``LayeredAvatar.step`` merged when the sequence was written, up to the compression error.

Problems raise :class:`CompressedPlyError` (a ``ValueError``) naming the file.
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Callable, Literal, NamedTuple

import numpy as np
import torch

from dgh_avatar.gaussians import LAYER_KEY, GaussianCloud, merge_layers
from dgh_avatar.io_utils import atomic_write

from .ply import C0, CHUNK_SIZE, PlyError, _extra_column, _WRITE_TYPES, read_ply

__all__ = ["CompressedPlyError", "CompressedPlyResult", "LayeredSequence", "LAYERED_LAYOUT",
           "export_layered_sequence", "read_layered_sequence", "write_compressed_ply"]

LAYERED_LAYOUT = "layered"
"""``manifest.json`` ``layout`` value of a sequence that stores the body once."""

LOG_SCALE_LIMIT = 20.0
"""Log scales are clamped to [-20, 20] before quantisation (SuperSplat's limit; e^20 m is no real splat)."""

SH_RANGE = 4.0
"""Higher-band SH values are stored in [-4, 4] (SuperSplat's range)."""

_CHUNK_PROPS = ["min_x", "min_y", "min_z", "max_x", "max_y", "max_z",
                "min_scale_x", "min_scale_y", "min_scale_z", "max_scale_x", "max_scale_y", "max_scale_z",
                "min_r", "min_g", "min_b", "max_r", "max_g", "max_b"]
_VERTEX_PROPS = ["packed_position", "packed_rotation", "packed_scale", "packed_color"]

ExtrasMode = Literal["drop", "keep"]
SortMode = Literal["morton", "none"]


class CompressedPlyError(PlyError):
    """A cloud that cannot be written compressed, or a layered sequence folder that cannot be read."""


class CompressedPlyResult(NamedTuple):
    path: Path
    count: int  # splats written
    bytes: int  # file size
    order: np.ndarray  # [N] int64: file row i holds input splat order[i]


# ====================================================================== packing helpers
def _part1by2(v: np.ndarray) -> np.ndarray:
    """Spread the low 10 bits of ``v`` so that two zero bits follow each (Morton interleave)."""
    v = v.astype(np.uint64) & np.uint64(0x3FF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x030000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x0300F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x030C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x09249249)
    return v


def morton_order(means: np.ndarray) -> np.ndarray:
    """Indices sorting ``means [N, 3]`` along a z-order curve of their 10-bit quantised box coordinates."""
    m = np.asarray(means, np.float64)
    if len(m) == 0:
        return np.zeros(0, np.int64)
    lo, hi = m.min(0), m.max(0)
    ext = np.where(hi - lo > 0, hi - lo, 1.0)
    q = np.clip(np.floor((m - lo) / ext * 1023.0 + 0.5), 0, 1023).astype(np.uint64)
    code = (_part1by2(q[:, 0]) << np.uint64(2)) | (_part1by2(q[:, 1]) << np.uint64(1)) | _part1by2(q[:, 2])
    return np.argsort(code, kind="stable")


def layered_morton_order(means: np.ndarray, layers: np.ndarray | None = None) -> np.ndarray:
    """:func:`morton_order` within each layer id, layers one after the other (ascending id).

    Why: a chunk mixing body and hair splats spans both their scale and colour ranges, which makes every
    quantisation step of the chunk coarser (on a toy scene: 44 dB merged vs 58 dB grouped by layer)."""
    if layers is None:
        return morton_order(means)
    lay = np.asarray(layers).reshape(-1)
    parts = [np.nonzero(lay == v)[0] for v in np.unique(lay)]
    return np.concatenate([idx[morton_order(means[idx])] for idx in parts]) if parts else np.zeros(0, np.int64)


def _chunk_bounds(v: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-chunk min and max of ``v [N, C]`` (chunks start at ``starts``)."""
    return np.minimum.reduceat(v, starts, axis=0), np.maximum.reduceat(v, starts, axis=0)


def _quantise(v: np.ndarray, lo: np.ndarray, hi: np.ndarray, bits: int) -> np.ndarray:
    """``v`` in ``[lo, hi]`` (per row) as a ``bits``-bit fraction, rounded to the nearest level."""
    levels = (1 << bits) - 1
    ext = hi - lo
    t = np.where(ext > 0, (v - lo) / np.where(ext > 0, ext, 1.0), 0.0)
    return np.clip(np.floor(t * levels + 0.5), 0, levels).astype(np.uint32)


def _pack_11_10_11(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return ((_quantise(v[:, 0], lo[:, 0], hi[:, 0], 11) << np.uint32(21))
            | (_quantise(v[:, 1], lo[:, 1], hi[:, 1], 10) << np.uint32(11))
            | _quantise(v[:, 2], lo[:, 2], hi[:, 2], 11))


def _pack_rotation(quats: np.ndarray) -> np.ndarray:
    """Smallest-three 2-10-10-10 packing of wxyz quaternions (normalised here)."""
    q = np.asarray(quats, np.float64)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(norm > 0, q / np.where(norm > 0, norm, 1.0), np.array([1.0, 0.0, 0.0, 0.0]))
    largest = np.argmax(np.abs(q), axis=1)
    n = len(q)
    sign = np.sign(q[np.arange(n), largest])
    q = q * np.where(sign < 0, -1.0, 1.0)[:, None]
    keep = np.ones((n, 4), bool)
    keep[np.arange(n), largest] = False
    small = q[keep].reshape(n, 3)  # the other three, in wxyz order
    t = small * math.sqrt(0.5) + 0.5  # [-1/sqrt2, 1/sqrt2] -> [0, 1]
    b = np.clip(np.floor(t * 1023.0 + 0.5), 0, 1023).astype(np.uint32)
    return (largest.astype(np.uint32) << np.uint32(30)) | (b[:, 0] << np.uint32(20)) | (b[:, 1] << np.uint32(10)) | b[:, 2]


def _quantise_sh(v: np.ndarray) -> np.ndarray:
    return np.clip(np.floor((v * np.float32(1.0 / (2 * SH_RANGE)) + np.float32(0.5)) * np.float32(256.0)),
                   0, 255).astype(np.uint8)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().to("cpu", torch.float64).numpy()


# ====================================================================== writing
def write_compressed_ply(path: str | os.PathLike, cloud: GaussianCloud, sh_degree: int | None = None,
                         sort: SortMode = "morton", extras: ExtrasMode = "drop") -> CompressedPlyResult:
    """Write ``cloud`` as a SuperSplat compressed PLY (see the module docstring), atomically.

    Args:
        sh_degree: SH degree stored (default: the cloud's); lower degrees drop bands, higher pad zeros.
        sort: ``"morton"`` (default) reorders splats along a z-order curve so chunks are compact (smaller
            quantisation steps; grouped by the ``layer`` extra first when present); ``"none"`` keeps the
            input order (chunks are then as large as the input order makes them).
        extras: ``"drop"`` (default; the file opens in PlayCanvas/SuperSplat) or ``"keep"`` (written after
            ``packed_color`` with their dtype; only this SDK's reader accepts such a file).

    Returns the path, the splat count, the file size and the row order (file row i = input splat
    ``order[i]``). Raises :class:`CompressedPlyError` for a cloud with NaN/Inf values or unsupported extras.
    """
    path = Path(path)
    n = len(cloud)
    if sh_degree is not None:
        if sh_degree not in (0, 1, 2, 3):
            raise CompressedPlyError(f"{path}: sh_degree must be 0..3, got {sh_degree}")
        cloud = cloud.with_sh_degree(sh_degree)
    if sort not in ("morton", "none"):
        raise CompressedPlyError(f"{path}: sort must be 'morton' or 'none', got {sort!r}")
    if extras not in ("drop", "keep"):
        raise CompressedPlyError(f"{path}: extras must be 'drop' or 'keep', got {extras!r}")
    means, quats, log_scales = _np(cloud.means), _np(cloud.quats), _np(cloud.log_scales)
    opac = _np(cloud.logit_opacities)
    sh = cloud.sh.detach().to("cpu", torch.float32).numpy()  # float32 is exact enough for 8-bit levels
    finite = (np.isfinite(means).all(1) & np.isfinite(quats).all(1) & np.isfinite(log_scales).all(1)
              & np.isfinite(opac) & np.isfinite(sh.reshape(n, sh.shape[1] * 3)).all(1))
    if not finite.all():
        bad = np.nonzero(~finite)[0]
        raise CompressedPlyError(f"{path}: {len(bad)} splats have NaN/Inf values (first rows {bad[:10].tolist()}); "
                                 f"a compressed PLY cannot hold them")
    if sort == "morton":
        order = layered_morton_order(means, cloud.extras.get(LAYER_KEY))
    else:
        order = np.arange(n, dtype=np.int64)
    means, quats, log_scales, opac, sh = means[order], quats[order], log_scales[order], opac[order], sh[order]
    extra_cols = {}
    if extras == "keep":
        try:
            extra_cols = {k: _extra_column(path, k, np.asarray(v)[order], n) for k, v in cloud.extras.items()}
        except PlyError as e:
            raise CompressedPlyError(str(e)) from None

    n_chunks = -(-n // CHUNK_SIZE)
    starts = np.arange(n_chunks) * CHUNK_SIZE
    ci = np.arange(n) // CHUNK_SIZE
    log_scales = np.clip(log_scales, -LOG_SCALE_LIMIT, LOG_SCALE_LIMIT)
    rgb = sh[:, 0].astype(np.float64) * C0 + 0.5
    chunk = np.zeros(n_chunks, np.dtype([(p, "<f4") for p in _CHUNK_PROPS]))
    vertex = np.zeros(n, np.dtype([(p, "<u4") for p in _VERTEX_PROPS]
                                  + [(k, a.dtype.newbyteorder("<")) for k, a in extra_cols.items()]))
    if n:
        # Bounds are stored as float32: quantise against the stored (rounded) values, not the float64 ones,
        # so the reader's lerp reproduces the nearest level exactly.
        def bounds(v: np.ndarray, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
            lo, hi = _chunk_bounds(v, starts)
            for j, name in enumerate(names):
                chunk[f"min_{name}"], chunk[f"max_{name}"] = lo[:, j], hi[:, j]
            lo32 = np.stack([chunk[f"min_{nm}"] for nm in names], 1).astype(np.float64)
            hi32 = np.stack([chunk[f"max_{nm}"] for nm in names], 1).astype(np.float64)
            return lo32[ci], hi32[ci]

        plo, phi = bounds(means, ["x", "y", "z"])
        slo, shi = bounds(log_scales, ["scale_x", "scale_y", "scale_z"])
        clo, chi = bounds(rgb, ["r", "g", "b"])
        vertex["packed_position"] = _pack_11_10_11(means, plo, phi)
        vertex["packed_scale"] = _pack_11_10_11(log_scales, slo, shi)
        vertex["packed_rotation"] = _pack_rotation(quats)
        alpha = 1.0 / (1.0 + np.exp(-opac))
        col = [_quantise(rgb[:, j], clo[:, j], chi[:, j], 8) for j in range(3)]
        a8 = np.clip(np.floor(alpha * 255.0 + 0.5), 0, 255).astype(np.uint32)
        vertex["packed_color"] = (col[0] << np.uint32(24)) | (col[1] << np.uint32(16)) | (col[2] << np.uint32(8)) | a8
        for k, a in extra_cols.items():
            vertex[k] = a
    k = sh.shape[1]
    n_rest = 3 * (k - 1)
    sh_rows = None
    if n_rest:
        rest = sh[:, 1:, :].transpose(0, 2, 1).reshape(n, n_rest)  # channel-major: all R, then G, then B
        sh_rows = _quantise_sh(rest)

    header = ["ply", "format binary_little_endian 1.0", "comment SuperSplat compressed PLY written by dgh-avatar",
              f"element chunk {n_chunks}"]
    header += [f"property float {p}" for p in _CHUNK_PROPS]
    header += [f"element vertex {n}"] + [f"property uint {p}" for p in _VERTEX_PROPS]
    header += [f"property {_WRITE_TYPES[a.dtype.kind + str(a.dtype.itemsize)]} {nm}" for nm, a in extra_cols.items()]
    if sh_rows is not None:
        header += [f"element sh {n}"] + [f"property uchar f_rest_{i}" for i in range(n_rest)]
    header += ["end_header"]
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        chunk.tofile(f)
        vertex.tofile(f)
        if sh_rows is not None:
            np.ascontiguousarray(sh_rows).tofile(f)
    return CompressedPlyResult(path, n, path.stat().st_size, order)


# ====================================================================== layered sequences
def _write_cloud(path: Path, cloud: GaussianCloud, compress: bool, sh_degree: int | None) -> np.ndarray:
    """Write one file of a layered sequence -> its row order (identity for an Inria PLY)."""
    if compress:
        return write_compressed_ply(path, cloud, sh_degree=sh_degree).order
    from .ply import write_ply

    c = cloud if sh_degree is None else cloud.with_sh_degree(sh_degree)
    write_ply(path, GaussianCloud(c.means, c.quats, c.log_scales, c.logit_opacities, c.sh, {}, c.normals))
    return np.arange(len(cloud), dtype=np.int64)


def export_layered_sequence(avatar, motion, directory: str | os.PathLike, *, compress: bool = True,
                            sh_degree: int | None = None, progress: bool = False, save_strands: bool = True,
                            on_frame: Callable[[int, GaussianCloud, dict], None] | None = None):
    """Step ``avatar`` (a :class:`~dgh_avatar.layer.LayeredAvatar`) over ``motion`` and write a layered
    sequence folder (module docstring): the body once, each layer per frame, ``manifest.json`` last.

    ``compress`` picks compressed PLY files (default) or Inria PLYs; ``sh_degree`` the stored SH degree
    (default: each cloud's own). ``on_frame(i, merged, layer_frames)`` sees every frame as
    :meth:`LayeredAvatar.export_sequence` gives it. Returns a :class:`dgh_avatar.layer.ExportRecord`
    whose ``files`` are the body file then the per-frame files in order.
    """
    from dgh_avatar.layer import HEAD_WEIGHT_KEY, ExportRecord

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    body = avatar.body
    suffix = ".compressed.ply" if compress else ".ply"  # PlayCanvas' name for the format
    body_path = out / f"body{suffix}"
    order = _write_cloud(body_path, body, compress, sh_degree)
    files = [body_path]
    skin = None
    if HEAD_WEIGHT_KEY in body.extras:
        skin = out / "body_skin.npz"
        with atomic_write(skin) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, head_weight=np.asarray(body.extras[HEAD_WEIGHT_KEY], np.float32)[order])
    motion.save(out / "motion.npz")
    avatar.reset()
    it = range(len(motion))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="export", unit="frame")
    frames: list[dict[str, str]] = []
    strands: dict[str, list[np.ndarray]] = {}
    counts: dict[str, int] = {"body": len(body)}
    degree = body.sh_degree
    for i in it:
        merged, layer_frames = avatar.step(motion[i])
        if on_frame is not None:
            on_frame(i, merged, layer_frames)
        names = {}
        for name, f in layer_frames.items():
            p = out / f"{name}_{i:05d}{suffix}"
            _write_cloud(p, f.gaussians, compress, sh_degree)
            files.append(p)
            names[name] = p.name
            counts[name] = len(f.gaussians)
            degree = max(degree, f.gaussians.sh_degree)
            if save_strands and f.strands is not None:
                strands.setdefault(name, []).append(np.asarray(f.strands, np.float32))
        frames.append(names)
    strand_files = {}
    for name, seq in strands.items():
        spath = out / f"strands_{name}.npz"
        with atomic_write(spath) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, points=np.stack(seq), fps=np.float32(motion.fps))
        strand_files[name] = spath.name
    info = {
        "layout": LAYERED_LAYOUT,
        "format": ("SuperSplat compressed PLY" if compress else "3DGS PLY (Inria layout)")
                  + ": the body once (skinned per frame by motion.npz), every other layer per frame",
        "fps": motion.fps, "layers": avatar.layer_ids, "layer_property": LAYER_KEY,
        "body": body_path.name, "body_skinning": skin.name if skin else None, "motion": "motion.npz",
        "frames": frames, "gaussians": counts, "gaussians_per_frame": sum(counts.values()),
        "sh_degree": degree if sh_degree is None else sh_degree, "pivot": motion.pivot.tolist(),
        "strands": strand_files,
    }
    manifest = out / "manifest.json"
    with atomic_write(manifest) as tmp:
        tmp.write_text(json.dumps(info, indent=2))
    return ExportRecord(out, files, manifest, time.perf_counter() - t0)


def is_layered_sequence(folder: str | os.PathLike) -> bool:
    """Whether ``folder`` holds a manifest with ``"layout": "layered"``."""
    man = Path(folder) / "manifest.json"
    if not man.is_file():
        return False
    try:
        return json.loads(man.read_text()).get("layout") == LAYERED_LAYOUT
    except (OSError, ValueError, AttributeError):
        return False


class LayeredSequence:
    """A layered sequence folder opened for reading (see the module docstring); :meth:`frame` rebuilds the
    merged cloud of a frame (``extras["layer"]`` int32 ids), :meth:`layer` one layer's cloud."""

    def __init__(self, folder: str | os.PathLike):
        from dgh_avatar.motion import HeadMotion, MotionError

        from dgh_avatar.run_folder import check_complete

        self.folder = Path(folder)
        check_complete(self.folder)  # an interrupted run (INCOMPLETE marker): its frames are partial
        man = self.folder / "manifest.json"
        try:
            info = json.loads(man.read_text())
        except FileNotFoundError:
            raise CompressedPlyError(f"{man}: no manifest.json in the sequence folder") from None
        except (OSError, ValueError) as e:
            raise CompressedPlyError(f"{man}: not a readable JSON manifest ({e})") from None
        if not isinstance(info, dict) or info.get("layout") != LAYERED_LAYOUT:
            raise CompressedPlyError(f"{man}: not a layered sequence (needs \"layout\": \"{LAYERED_LAYOUT}\")")
        frames, layers = info.get("frames"), info.get("layers")
        if not isinstance(frames, list) or not frames or not all(isinstance(f, dict) for f in frames):
            raise CompressedPlyError(f"{man}: 'frames' must be a non-empty list of {{layer: file}} dicts")
        if not isinstance(layers, dict) or "body" not in layers:
            raise CompressedPlyError(f"{man}: 'layers' must map layer names to ids, with 'body'")
        self.manifest = info
        self.frames: list[dict[str, str]] = frames
        self.layer_ids: dict[str, int] = {str(k): int(v) for k, v in layers.items()}
        self.layers = {v: k for k, v in self.layer_ids.items()}  # id -> name, as the viewer wants
        self.num_frames = len(frames)
        self.fps = float(info.get("fps") or 30.0)
        for i, f in enumerate(frames):
            for name, fname in f.items():
                if name not in self.layer_ids:
                    raise CompressedPlyError(f"{man}: frame {i} names layer {name!r}, not in 'layers'")
                if not (self.folder / fname).is_file():
                    raise CompressedPlyError(f"{self.folder / fname}: missing (frame {i}, layer {name!r})")
        self.body = read_ply(self.folder / str(info.get("body", "body.ply")))
        self.head_weight = None
        if info.get("body_skinning"):
            sp = self.folder / info["body_skinning"]
            try:
                with np.load(sp, allow_pickle=False) as z:
                    self.head_weight = np.asarray(z["head_weight"], np.float64)
            except (OSError, ValueError, KeyError) as e:
                raise CompressedPlyError(f"{sp}: cannot read the body's head weights ({e})") from None
            if self.head_weight.shape != (len(self.body),):
                raise CompressedPlyError(f"{sp}: {self.head_weight.shape[0]} head weights for "
                                         f"{len(self.body)} body splats")
        self.motion = None
        if self.head_weight is not None:
            try:
                self.motion = HeadMotion.load(self.folder / str(info.get("motion", "motion.npz")))
            except MotionError as e:
                raise CompressedPlyError(str(e)) from None
            if len(self.motion) < self.num_frames:
                raise CompressedPlyError(f"{self.folder / 'motion.npz'}: {len(self.motion)} poses for "
                                         f"{self.num_frames} frames")

    def __len__(self) -> int:
        return self.num_frames

    def body_at(self, index: int) -> GaussianCloud:
        """The body of frame ``index``: the body file skinned by that frame's head pose (or as stored)."""
        if self.head_weight is None:
            return self.body
        from dgh_avatar.layer import skin_head

        return skin_head(self.body, self.motion[index], self.head_weight)

    def layer(self, index: int, name: str) -> GaussianCloud:
        if name == "body":
            return self.body_at(index)
        f = self.frames[index]
        if name not in f:
            raise CompressedPlyError(f"{self.folder}: frame {index} has no layer {name!r} (has {sorted(f)})")
        return read_ply(self.folder / f[name])

    def frame(self, index: int) -> GaussianCloud:
        """Merged cloud of frame ``index`` (body first, then the layers in id order)."""
        if not 0 <= index < self.num_frames:
            raise IndexError(f"{self.folder}: frame {index} of {self.num_frames}")
        names = sorted(self.frames[index], key=lambda k: self.layer_ids[k])
        parts = [("body", self.body_at(index))] + [(k, self.layer(index, k)) for k in names if k != "body"]
        parts = [(k, GaussianCloud(c.means, c.quats, c.log_scales, c.logit_opacities, c.sh, {}, c.normals))
                 for k, c in parts]
        degree = max(c.sh_degree for _, c in parts)
        parts = [(k, c if c.sh_degree == degree else c.with_sh_degree(degree)) for k, c in parts]
        return merge_layers(parts, self.layer_ids)[0]


def read_layered_sequence(folder: str | os.PathLike) -> LayeredSequence:
    """Open a layered sequence folder (checks the manifest, every frame file, the body and its skinning)."""
    return LayeredSequence(folder)
