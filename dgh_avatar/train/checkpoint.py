"""Stage I checkpoints: model weights, config, optimiser, step and RNG state in one file.

Convention:
    A checkpoint is a ``torch.save`` dict of tensors and plain Python values only, so it loads
    with ``torch.load(..., weights_only=True)`` (no pickled code is ever executed)::

        {"format": "dgh-stage1", "version": 1, "kind": "coarse" | "fine",
         "config": CoarseConfig/FineConfig.to_dict(), "model": state_dict, "optimizer": state_dict | None,
         "step": int, "rng": [per-rank RNG state] | None, "meta": {...}, "metrics": {...},
         "train_state": {...} | None}

    ``train_state`` holds what else a resumed run needs to continue exactly (the fine stage's
    per-rank self-rollout chains).

    ``meta`` holds what inference needs besides the weights: the head-centric grid, the training
    groom's hash, strand and vertex counts and bounding-box diagonal, the settled canonical groom
    (``canonical``, a float32 tensor), and a record of the data and run. Writes are atomic (a
    temporary file renamed over the target), so a kill during a save leaves the previous file.
"""
from __future__ import annotations

import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import torch

from ..io_utils import atomic_write
from ..models.config import ConfigError, check_same_architecture, config_from_dict
from ..volume import Grid

FORMAT = "dgh-stage1"
VERSION = 1


class CheckpointError(ValueError):
    """Missing, corrupt or incompatible checkpoint."""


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


def read_torch_file(path: Path, error: type[Exception]) -> Any:
    """``torch.load(path, weights_only=True)`` on CPU, its failures as one line of ``error`` naming
    the file: empty, not a torch file (or truncated), or holding more than tensors and plain
    containers (which weights-only loading refuses; such a file is not one of ours)."""
    if path.stat().st_size == 0:
        raise error(f"{path}: empty file, not a checkpoint")
    if not zipfile.is_zipfile(path):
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


def load_checkpoint(path: str | os.PathLike, kind: str | None = None) -> dict[str, Any]:
    """Read and validate a checkpoint (``weights_only=True``); ``kind`` checks the stage."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    ck = read_torch_file(path, CheckpointError)
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a dgh Stage I checkpoint (format {ck.get('format') if isinstance(ck, dict) else type(ck).__name__!r})")
    if int(ck.get("version", 0)) > VERSION:
        raise CheckpointError(f"{path}: checkpoint version {ck['version']} is newer than this dgh-avatar ({VERSION})")
    for key in ("kind", "config", "model", "meta"):
        if key not in ck:
            raise CheckpointError(f"{path}: checkpoint lacks {key!r}")
    if kind is not None and ck["kind"] != kind:
        raise CheckpointError(f"{path}: this is a {ck['kind']!r} checkpoint, expected a {kind!r} one")
    try:
        config_from_dict(ck["config"])
    except (ConfigError, TypeError) as e:
        raise CheckpointError(f"{path}: checkpoint config is invalid: {e}") from e
    ck["path"] = str(path)
    return ck


def check_compatible(ck: dict, cfg) -> None:
    """Raise :class:`CheckpointError` if ``cfg`` has another architecture than the checkpoint."""
    try:
        check_same_architecture(ck["config"], cfg)
    except ConfigError as e:
        raise CheckpointError(f"{ck.get('path', 'checkpoint')}: {e}\n(start a new run with another --out, or use the "
                              f"checkpoint's preset {ck['config'].get('preset')!r})") from e


def build_model(ck: dict):
    """The model of a loaded checkpoint (eval mode, weights loaded)."""
    from ..models.coarse import CoarseModel
    from ..models.fine import FineModel

    cfg = config_from_dict(ck["config"])
    meta = ck["meta"]
    if "grid" not in meta:
        raise CheckpointError(f"{ck.get('path', 'checkpoint')}: meta has no grid")
    grid = Grid.from_dict(meta["grid"])
    if cfg.kind == "coarse":
        if getattr(cfg, "pe_head_frame", False) and "pivot" not in meta:
            raise CheckpointError(f"{ck.get('path', 'checkpoint')}: a model with the head-frame input needs the "
                                  "training data's head pivot (meta 'pivot'), which this checkpoint lacks")
        model = CoarseModel(cfg, grid, head_pivot=tuple(meta.get("pivot", (0.0, 0.0, 0.0))))
    else:
        model = FineModel(cfg, grid)
    try:
        model.load_state_dict(ck["model"])
    except RuntimeError as e:
        raise CheckpointError(f"{ck.get('path', 'checkpoint')}: weights do not fit the config: {e}") from e
    model.eval()
    return model


# ---------------------------------------------------------------------- RNG state
def rng_state(np_rng) -> dict:
    """torch + numpy Generator state as plain values (weights_only-loadable)."""
    return {"torch": torch.get_rng_state(), "numpy": np_rng.bit_generator.state}


def restore_rng(state: dict, np_rng) -> None:
    torch.set_rng_state(state["torch"])
    np_rng.bit_generator.state = state["numpy"]


def export_for_inference(src: str | os.PathLike, dst: str | os.PathLike, keep_canonical: bool = True) -> Path:
    """A smaller copy of a checkpoint for shipping: weights, config, step, meta and metrics; no
    optimiser or RNG state (it can no longer be resumed). ``keep_canonical=False`` drops the stored
    training groom (the fine stage does not need it)."""
    ck = load_checkpoint(src)
    meta = dict(ck["meta"])
    if not keep_canonical:
        meta.pop("canonical", None)
    meta["exported_from"] = {"path": str(src), "step": int(ck["step"])}
    model = {k: v.detach().clone().contiguous() for k, v in ck["model"].items()}
    return save_checkpoint(dst, kind=ck["kind"], config=ck["config"], model=model, optimizer=None, step=ck["step"],
                           rng=None, meta=meta, metrics=ck.get("metrics") or {})


def without_attention(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """A fine checkpoint with its latent cross-attention removed: the "w/o atten." architecture
    (``use_attention=False``) holding every other weight of ``src``.

    The attention is a residual on the t-1 encoding (:class:`~dgh_avatar.models.fine.LatentCrossAttention`
    returns ``context + out(...)``), so the result computes exactly what ``src`` computes with the
    attention's output set to zero. Continuing it (a resumed run with ``--no-attention``) gives an
    ablation that shares the full model's training up to ``src`` and then trains the same steps
    without attention. The optimiser state is dropped (its moments belong to the old parameter
    list); step, scales, meta and RNG state are kept."""
    ck = load_checkpoint(src, "fine")
    if not ck["config"].get("use_attention", True):
        raise CheckpointError(f"{src}: this fine model has no attention to remove")
    config = {**ck["config"], "use_attention": False}
    config_from_dict(config)  # still a valid config
    model = {k: v for k, v in ck["model"].items() if not k.startswith("attention.")}
    meta = {**ck["meta"], "attention_removed_from": {"path": str(src), "step": int(ck["step"])}}
    return save_checkpoint(dst, kind="fine", config=config, model=model, optimizer=None, step=ck["step"],
                           rng=ck.get("rng"), meta=meta, metrics=ck.get("metrics") or {}, train_state=ck.get("train_state"))


def without_correction(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """A fine checkpoint whose D* predicts no correction: the last layer of D* set to zero, so with
    ``flow_base="anchor"`` (``P^t = A^t + D*``) the model returns its anchor exactly: the coarse
    model's prediction for ``anchor="coarse"`` (the default), the rigid groom for ``"rigid"``.

    What for: a fine model trained around older anchors carries the correction those anchors
    needed; continued on a better coarse model it starts by adding that stale correction. Zeroed,
    it starts as the coarse-only model and training adds only what the flow loss finds (the layers
    below keep their features, and only the last layer has a gradient at first). The optimiser
    state is dropped; step, scales, meta and RNG state are kept, so the checkpoint resumes, or
    seeds a new run through ``--init-from``."""
    ck = load_checkpoint(src, "fine")
    if ck["config"].get("flow_base") != "anchor":
        raise CheckpointError(f"{src}: flow_base is {ck['config'].get('flow_base')!r}; a zero correction returns the "
                              "anchor only when D* predicts the correction of the anchor (flow_base='anchor')")
    model = dict(ck["model"])
    for k in ("mlp.last.weight", "mlp.last.bias"):
        if k not in model:
            raise CheckpointError(f"{src}: no {k} in this fine checkpoint")
        model[k] = torch.zeros_like(model[k])
    meta = {**ck["meta"], "correction_zeroed_from": {"path": str(src), "step": int(ck["step"])}}
    return save_checkpoint(dst, kind="fine", config=ck["config"], model=model, optimizer=None, step=ck["step"],
                           rng=ck.get("rng"), meta=meta, metrics=ck.get("metrics") or {}, train_state=ck.get("train_state"))
