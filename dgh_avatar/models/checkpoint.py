"""Checkpoint file formats of the models: Stage I (coarse, fine) and Stage II (appearance).

Reading, validating, writing and building a model from a checkpoint live here, beside the models,
so that inference (:mod:`dgh_avatar.dynamics`, :mod:`dgh_avatar.appearance`,
:mod:`dgh_avatar.pretrained`, :mod:`dgh_avatar.eval`) never imports the trainers. What only a
training run needs (RNG state, resume checks, exports, ablation surgery) stays in
:mod:`dgh_avatar.train.checkpoint`.

Convention:
    A checkpoint is a ``torch.save`` dict of tensors and plain Python values only, so it loads
    with ``torch.load(..., weights_only=True)`` (no pickled code is ever executed). Stage I::

        {"format": "dgh-stage1", "version": 1, "kind": "coarse" | "fine",
         "config": CoarseConfig/FineConfig.to_dict(), "model": state_dict, "optimizer": state_dict | None,
         "step": int, "rng": [per-rank RNG state] | None, "meta": {...}, "metrics": {...},
         "train_state": {...} | None}

    ``train_state`` holds what else a resumed run needs to continue exactly (the fine stage's
    per-rank self-rollout chains). ``meta`` holds what inference needs besides the weights: the
    head-centric grid, the training groom's hash, strand and vertex counts and bounding-box
    diagonal, the settled canonical groom (``canonical``, a float32 tensor), and a record of the
    data and run. Stage II (appearance)::

        {"format": "dgh-appearance", "version": 1, "config": AppearanceModelConfig.to_dict(),
         "model": state_dict, "optimizer": state_dict | None, "step": int, "rng": {...} | None,
         "meta": {...}, "metrics": {...}}

    Writes are atomic (a temporary file renamed over the target), so a kill during a save leaves
    the previous file. A file of a newer ``version`` than this package knows is refused.
"""
from __future__ import annotations

import hashlib
import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import DGHError
from ..io_utils import atomic_write
from ..volume import Grid
from .config import ConfigError, config_from_dict

FORMAT = "dgh-stage1"
VERSION = 1
APPEARANCE_FORMAT = "dgh-appearance"
APPEARANCE_VERSION = 1


class CheckpointError(ValueError, DGHError):
    """Missing, corrupt or incompatible Stage I checkpoint."""


class AppearanceCheckpointError(ValueError, DGHError):
    """Missing, corrupt or incompatible appearance checkpoint."""


def read_torch_file(path: Path, error: type[Exception]) -> Any:
    """``torch.load(path, weights_only=True)`` on CPU, its failures as one line of ``error`` naming
    the file: empty, not a torch file (or truncated), or holding more than tensors and plain
    containers (which weights-only loading refuses; such a file is not one of ours)."""
    if path.stat().st_size == 0:
        raise error(f"{path}: empty file, not a checkpoint")
    try:
        is_zip = zipfile.is_zipfile(path)
    except zipfile.BadZipFile:  # is_zipfile itself raises on some damaged end records ("span multiple disks")
        is_zip = False
    if not is_zip:
        raise error(f"{path}: not a checkpoint (not a torch zip file: truncated, corrupt or another format)")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:  # weights_only refused an object
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(e))
        what = f"a {found.group(1)} object" if found else "objects other than tensors and plain containers"
        raise error(f"{path}: not a dgh checkpoint: it holds {what}, which weights-only loading refuses "
                    "(dgh checkpoints never do)") from None
    except Exception as e:  # a damaged archive member, a torch version problem
        first = (str(e).strip().splitlines() or [""])[0][:200]
        raise error(f"{path}: cannot read checkpoint ({type(e).__name__}: {first}); the file is truncated or corrupt") from None


def check_fields(path: Path, ck: dict, error: type[Exception], keys: tuple[str, ...], version: int) -> None:
    """The top level of a loaded checkpoint: an integer version this package knows, ``keys`` present,
    ``config``/``meta`` dicts and ``model`` a dict of tensors (a damaged file fails here, naming it,
    not deep inside model building)."""
    v = ck.get("version", 0)
    if isinstance(v, bool) or not isinstance(v, int):
        raise error(f"{path}: checkpoint version {v!r} is not an integer")
    if v > version:
        raise error(f"{path}: checkpoint version {v} is newer than this dgh-avatar ({version})")
    for key in keys:
        if key not in ck:
            raise error(f"{path}: checkpoint lacks {key!r}")
    if not isinstance(ck["meta"], dict) or not isinstance(ck["config"], dict):
        raise error(f"{path}: checkpoint 'meta' and 'config' must be dicts")
    if not isinstance(ck["model"], dict) or not all(isinstance(t, torch.Tensor) for t in ck["model"].values()):
        raise error(f"{path}: checkpoint 'model' must be a dict of tensors")
    bad = _not_plain(ck["config"], "config")
    if bad:
        raise error(f"{path}: checkpoint {bad} (a config holds only numbers, strings, booleans, None, lists and dicts)")


_PLAIN = (str, int, float, bool, type(None))


def _not_plain(value: Any, where: str, depth: int = 0) -> str:
    """Where a config value is not plain (a tensor in a config made ``if x <= 0`` raise RuntimeError deep
    inside validation: fuzz case checkpoint_stage1:121) -> a description, or '' when all is plain."""
    if isinstance(value, _PLAIN):
        return ""
    if depth > 8:
        return f"{where} is nested too deeply"
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                return f"{where} has a key {k!r} that is not a string"
            bad = _not_plain(v, f"{where}[{k!r}]", depth + 1)
            if bad:
                return bad
        return ""
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            bad = _not_plain(v, f"{where}[{i}]", depth + 1)
            if bad:
                return bad
        return ""
    return f"{where} is a {type(value).__name__}"


def _load_weights(where: str, model, state, error: type[Exception]):
    """``state`` into ``model`` (strict), checked finite (:func:`check_weights`) -> the model in eval mode;
    a mismatch raises ``error`` naming ``where``."""
    try:
        model.load_state_dict(state)
    except (RuntimeError, TypeError, AttributeError) as e:
        raise error(f"{where}: weights do not fit the config: {e}") from e
    check_weights(where, model, error)
    model.eval()
    return model


def check_weights(where, model: torch.nn.Module, error: type[Exception]) -> None:
    """Refuse NaN/Inf weights: a damaged checkpoint would otherwise animate NaN hair."""
    bad = [n for n, t in model.state_dict().items() if t.is_floating_point() and not torch.isfinite(t).all()]
    if bad:
        raise error(f"{where}: checkpoint weights hold NaN or Inf ({len(bad)} tensors, first {bad[0]!r})")


_BUILD_ERRORS = (ValueError, TypeError, KeyError, AttributeError, IndexError, RuntimeError, ArithmeticError)
"""What a damaged grid/pivot/colour/canonical value raises while a model is built from a checkpoint."""


# ---------------------------------------------------------------------- Stage I
def save_checkpoint(path: str | os.PathLike, *, kind: str, config: dict, model: dict, optimizer: dict | None = None,
                    step: int = 0, rng: list | None = None, meta: dict | None = None, metrics: dict | None = None,
                    train_state: dict | None = None) -> Path:
    path = Path(path)
    obj = {"format": FORMAT, "version": VERSION, "kind": kind, "config": config, "model": model,
           "optimizer": optimizer, "step": int(step), "rng": rng, "meta": meta or {}, "metrics": metrics or {},
           "train_state": train_state}
    with atomic_write(path) as tmp:
        torch.save(obj, tmp)
    return path


def load_checkpoint(path: str | os.PathLike, kind: str | None = None) -> dict[str, Any]:
    """Read and validate a Stage I checkpoint (``weights_only=True``); ``kind`` checks the stage."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    ck = read_torch_file(path, CheckpointError)
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a dgh Stage I checkpoint (format {ck.get('format') if isinstance(ck, dict) else type(ck).__name__!r})")
    check_fields(path, ck, CheckpointError, ("kind", "config", "model", "meta"), VERSION)
    if kind is not None and ck["kind"] != kind:
        raise CheckpointError(f"{path}: this is a {ck['kind']!r} checkpoint, expected a {kind!r} one")
    try:
        config_from_dict(ck["config"])
    except (ConfigError, TypeError, ValueError, AttributeError, ArithmeticError) as e:  # damaged values
        # (ArithmeticError: unet_levels -1e308 made 2 ** levels 0.0 and ``r % 0.0`` ZeroDivisionError, fuzz case 4061)
        raise CheckpointError(f"{path}: checkpoint config is invalid: {e}") from e
    ck["path"] = str(path)
    return ck


def build_model(ck: dict):
    """The model of a loaded Stage I checkpoint (eval mode, weights loaded)."""
    from .coarse import CoarseModel
    from .fine import FineModel

    where = ck.get("path", "checkpoint")
    cfg = config_from_dict(ck["config"])
    meta = ck["meta"]
    if "grid" not in meta:
        raise CheckpointError(f"{where}: meta has no grid")
    try:
        grid = Grid.from_dict(meta["grid"])
        if cfg.kind == "coarse":
            if getattr(cfg, "pe_head_frame", False) and "pivot" not in meta:
                raise CheckpointError(f"{where}: a model with the head-frame input needs the "
                                      "training data's head pivot (meta 'pivot'), which this checkpoint lacks")
            model = CoarseModel(cfg, grid, head_pivot=tuple(float(v) for v in meta.get("pivot", (0.0, 0.0, 0.0))))
        else:
            model = FineModel(cfg, grid)
    except _BUILD_ERRORS as e:
        if isinstance(e, CheckpointError):
            raise
        raise CheckpointError(f"{where}: checkpoint meta does not fit its config ({type(e).__name__}: {e})") from None
    return _load_weights(where, model, ck["model"], CheckpointError)


# ---------------------------------------------------------------------- Stage II
def save_appearance_checkpoint(path, *, config: dict, model: dict, optimizer: dict | None = None, step: int = 0,
                               rng: dict | None = None, meta: dict | None = None, metrics: dict | None = None) -> Path:
    path = Path(path)
    obj = {"format": APPEARANCE_FORMAT, "version": APPEARANCE_VERSION, "config": config, "model": model,
           "optimizer": optimizer, "step": int(step), "rng": rng, "meta": meta or {}, "metrics": metrics or {}}
    with atomic_write(path) as tmp:
        torch.save(obj, tmp)
    return path


def load_appearance_checkpoint(path) -> dict[str, Any]:
    """Read and validate an appearance checkpoint (``weights_only=True``)."""
    from .appearance import AppearanceConfigError, AppearanceModelConfig

    path = Path(path)
    if not path.is_file():
        raise AppearanceCheckpointError(f"{path}: no such appearance checkpoint file")
    ck = read_torch_file(path, AppearanceCheckpointError)
    fmt = ck.get("format") if isinstance(ck, dict) else type(ck).__name__
    if fmt != APPEARANCE_FORMAT:
        hint = " (a Stage I deformation checkpoint: load it with HairDynamics)" if fmt == FORMAT else ""
        raise AppearanceCheckpointError(f"{path}: not a dgh appearance checkpoint (format {fmt!r}){hint}")
    check_fields(path, ck, AppearanceCheckpointError, ("config", "model", "meta"), APPEARANCE_VERSION)
    try:
        AppearanceModelConfig.from_dict(ck["config"])
    except (AppearanceConfigError, TypeError, ValueError, AttributeError, RuntimeError, ArithmeticError) as e:
        raise AppearanceCheckpointError(f"{path}: checkpoint config is invalid: {e}") from e
    ck["path"] = str(path)
    return ck


def build_appearance_from_checkpoint(ck: dict):
    """(model in eval mode, config) of a loaded appearance checkpoint."""
    from .appearance import AppearanceModelConfig, build_appearance_model

    where = ck.get("path", "checkpoint")
    cfg = AppearanceModelConfig.from_dict(ck["config"])
    meta = ck["meta"]
    if "grid" not in meta:
        raise AppearanceCheckpointError(f"{where}: meta has no grid")
    canonical = ck["model"].get("canonical")
    try:
        model = build_appearance_model(cfg, Grid.from_dict(meta["grid"]), canonical=canonical,
                                       init_color=meta.get("init_color", (0.4, 0.3, 0.2)))
    except _BUILD_ERRORS as e:
        raise AppearanceCheckpointError(f"{where}: checkpoint meta does not fit its config "
                                        f"({type(e).__name__}: {e})") from None
    return _load_weights(where, model, ck["model"], AppearanceCheckpointError), cfg


def strands_hash(points: np.ndarray) -> str:
    """The appearance checkpoints' ``meta["groom_hash"]``: 16 hex digits of SHA-256 over the
    ``[S, V, 3]`` float32 strands (shape included), so evaluation can check it renders the groom
    the model was trained on."""
    c = np.ascontiguousarray(np.asarray(points, np.float32))
    return hashlib.sha256(np.asarray(c.shape, np.int64).tobytes() + c.tobytes()).hexdigest()[:16]
