"""Stage I checkpoints, the training side: resume checks, exports for shipping, and the
edits of a trained checkpoint the experiments use (attention removed, correction zeroed).

The file format itself (:func:`save_checkpoint`, :func:`load_checkpoint`, :func:`build_model`,
``FORMAT`` / ``VERSION``, :class:`CheckpointError`) lives in :mod:`dgh_avatar.models.checkpoint`,
so that inference reads checkpoints without importing the trainers; it is re-exported here.
"""
from __future__ import annotations

import os
from pathlib import Path

import torch

from ..models.checkpoint import (FORMAT, VERSION, CheckpointError, build_model, load_checkpoint,  # noqa: F401
                                 read_torch_file, save_checkpoint)
from ..models.config import ConfigError, check_same_architecture, config_from_dict
from .loop import restore_rng, rng_state  # noqa: F401  (the shared RNG-state helpers, importable from here as before)


def check_compatible(ck: dict, cfg) -> None:
    """Raise :class:`CheckpointError` if ``cfg`` has another architecture than the checkpoint."""
    try:
        check_same_architecture(ck["config"], cfg)
    except ConfigError as e:
        raise CheckpointError(f"{ck.get('path', 'checkpoint')}: {e}\n(start a new run with another --out, or use the "
                              f"checkpoint's preset {ck['config'].get('preset')!r})") from e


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
