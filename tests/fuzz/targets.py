"""The readers under fuzz: how each is called, which error it may raise, what a valid result is, and its
seed files (tiny, written by the project's own writers; plus the real files of ``../shared/data``).

A mutant passes when the reader either returns a result that :attr:`Target.check` accepts or raises one of
:attr:`Target.errors` whose message contains the file's path (for folder readers: the folder's path).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data"
CHECKPOINTS = Path(__file__).resolve().parents[2] / "dgh_avatar" / "checkpoints"


@dataclass
class Target:
    name: str
    kinds: list[str]  # mutator kinds for its files (folder targets: chosen per file, see folder_kinds)
    suffix: str  # of the mutant file ("" for a folder)
    errors: str  # dotted paths of the allowed error classes, comma separated (imported in the worker)
    real: list[str] = field(default_factory=list)  # file names in SHARED used as extra seeds
    folder: bool = False


def _finite(name: str, a) -> None:
    a = np.asarray(a)
    if a.dtype.kind in "fc" and not np.isfinite(a).all():
        raise AssertionError(f"{name} has non-finite values")


# ====================================================================== readers (run in the worker)
def read_ply(p):
    from dgh_avatar.adapters.ply import read_ply

    c = read_ply(p)
    n = len(c)
    k = c.sh.shape[1]
    assert c.means.shape == (n, 3) and c.quats.shape == (n, 4) and c.log_scales.shape == (n, 3)
    assert c.logit_opacities.shape == (n,) and c.sh.shape == (n, k, 3) and k in (1, 4, 9, 16)
    assert len(c.nonfinite_rows()) == 0, "read_ply returned non-finite rows without drop_nonfinite"
    for name, a in c.extras.items():
        assert np.asarray(a).shape == (n,), f"extra {name} has shape {np.asarray(a).shape}"
    return c


def ply_info(p):
    import json

    from dgh_avatar.adapters.ply import ply_info

    info = ply_info(p)
    json.dumps(info, allow_nan=True)
    return info


def read_strands(p):
    from dgh_avatar.adapters.strands import read_strands_with_info

    g, info = read_strands_with_info(p)
    S = len(g.strands)
    assert S >= 1 and all(s.ndim == 2 and s.shape[0] >= 2 and s.shape[1] == 3 for s in g.strands)
    for s in g.strands:
        _finite("strand", s)
    assert g.colors.shape == (S, 3) and g.thickness.shape == (S,)
    return g


def read_usd_curves(p):
    from dgh_avatar.adapters.usd import read_usd_curves

    c = read_usd_curves(p)
    assert c.points.ndim == 4 and c.points.shape[-1] == 3
    _finite("points", c.points)
    return c


def read_usd_groom(p):
    from dgh_avatar.adapters.usd import read_usd_groom

    g = read_usd_groom(p)
    for c in g.curves.values():
        _finite("points", c.points)
        assert c.points.shape[1] == int(c.counts.sum()) and len(c.widths) == len(c.counts)
    return g


def read_strand_sequence(p):
    from dgh_avatar.adapters.usd import read_strands_npz_sequence

    s = read_strands_npz_sequence(p)
    assert s.positions.ndim == 4 and s.positions.shape[-1] == 3
    _finite("positions", s.positions)
    assert math.isfinite(s.fps) and s.fps > 0
    return s


def _check_motion(m) -> None:
    T = len(m)
    assert T >= 1 and m.rotvecs.shape == (T, 3) and m.translations.shape == (T, 3)
    for name in ("rotvecs", "translations", "pivot"):
        _finite(name, getattr(m, name))
    assert math.isfinite(m.fps) and m.fps > 0


def read_motion(p):
    from dgh_avatar.motion import HeadMotion

    m = HeadMotion.load(p)
    _check_motion(m)
    return m


def read_bvh(p):
    from dgh_avatar.adapters.bvh import read_bvh_head_motion

    m = read_bvh_head_motion(p)
    _check_motion(m)
    return m


def _check_weights(model) -> None:
    for name, t in model.state_dict().items():
        _finite(name, t.detach().numpy())


def read_stage1(p):
    from dgh_avatar.models.checkpoint import build_model, load_checkpoint

    model = build_model(load_checkpoint(p))
    _check_weights(model)
    return model


def read_appearance(p):
    from dgh_avatar.models.checkpoint import build_appearance_from_checkpoint, load_appearance_checkpoint

    model, _ = build_appearance_from_checkpoint(load_appearance_checkpoint(p))
    _check_weights(model)
    return model


def read_geometry_dataset(p):
    from dgh_avatar.data.geometry import GeometryDataset

    ds = GeometryDataset(p)
    for i in ds.sequences("all"):
        s = ds.load(i)
        _finite("positions", s.positions)
        _check_motion(s.motion())
    ds.groom()
    return ds


def read_appearance_dataset(p):
    from dgh_avatar.data.appearance import AppearanceDataset

    for split in ("train", "test"):
        ds = AppearanceDataset(p, split)
        _finite("points", ds.points)
        for i in (0, len(ds) - 1):
            s = ds[i]
            assert s.image.ndim == 3 and s.image.shape[2] == 3 and s.mask.shape == s.image.shape[:2]
    return ds


# ====================================================================== the table
TARGETS: dict[str, tuple[Target, Callable[[str], Any]]] = {}


def _add(t: Target, fn: Callable[[str], Any]) -> None:
    TARGETS[t.name] = (t, fn)


_PLY = "dgh_avatar.adapters.ply.PlyError"
_STR = "dgh_avatar.adapters.strands.StrandFormatError"
_add(Target("ply_binary", ["bytes", "nan", "ply_header"], ".ply", _PLY,
            ["gs_sh0_mipsplatting_donut_45624_nonormals.ply"]), read_ply)
_add(Target("ply_ascii", ["bytes", "text", "ply_header"], ".ply", _PLY), read_ply)
_add(Target("ply_compressed", ["bytes", "nan", "ply_header"], ".ply", _PLY), read_ply)
_add(Target("ply_info", ["bytes", "nan", "ply_header"], ".ply", _PLY), ply_info)
_add(Target("strands_data", ["bytes", "nan"], ".data", _STR, ["hair_ct2hair_bangs_100.data"]), read_strands)
_add(Target("strands_hair", ["bytes", "nan"], ".hair", _STR, ["hair_ct2hair_bangs_100.hair"]), read_strands)
_add(Target("strands_bin", ["bytes", "nan"], ".bin", _STR, ["hair_ct2hair_bangs_100.bin"]), read_strands)
_add(Target("strands_ply", ["bytes", "nan", "ply_header"], ".ply", _STR,
            ["hair_ct2hair_bangs_100_strands_binary.ply"]), read_strands)
_add(Target("strands_ply_ascii", ["bytes", "text", "ply_header"], ".ply", _STR,
            ["hair_ct2hair_bangs_100_strands_ascii.ply"]), read_strands)
_add(Target("strands_npz", ["bytes", "npz"], ".npz", _STR), read_strands)
_add(Target("strands_usda", ["bytes", "text"], ".usda", _STR), read_strands)
_add(Target("strands_usdc", ["bytes", "nan"], ".usdc", _STR), read_strands)
_add(Target("usd_curves", ["bytes", "text"], ".usda", "dgh_avatar.adapters.usd.UsdCurvesError"), read_usd_curves)
_add(Target("usd_groom", ["bytes", "text"], ".usda", "dgh_avatar.adapters.usd.UsdCurvesError"), read_usd_groom)
_add(Target("strand_sequence", ["bytes", "npz"], ".npz", "dgh_avatar.adapters.usd.UsdCurvesError"),
     read_strand_sequence)
_add(Target("motion_npz", ["bytes", "npz"], ".npz", "dgh_avatar.motion.MotionError"), read_motion)
_add(Target("bvh", ["bytes", "text"], ".bvh", "dgh_avatar.adapters.bvh.BvhError",
            ["bvh_mixamo_rig_test_freebvh.bvh"]), read_bvh)
_add(Target("checkpoint_stage1", ["bytes", "ckpt", "ckpt"], ".pt", "dgh_avatar.models.checkpoint.CheckpointError"),
     read_stage1)
_add(Target("checkpoint_appearance", ["bytes", "ckpt", "ckpt"], ".pt",
            "dgh_avatar.models.checkpoint.AppearanceCheckpointError"), read_appearance)
_add(Target("geometry_dataset", [], "", "dgh_avatar.data.geometry.GeometryDatasetError", folder=True),
     read_geometry_dataset)
_add(Target("appearance_dataset", [], "", "dgh_avatar.data.appearance.AppearanceDatasetError", folder=True),
     read_appearance_dataset)


def folder_kinds(path: Path) -> list[str]:
    """Mutator kinds for one file inside a dataset folder."""
    ext = path.suffix.lower()
    return {".json": ["json", "json", "bytes"], ".npz": ["npz", "npz", "bytes"]}.get(ext, ["bytes"])
