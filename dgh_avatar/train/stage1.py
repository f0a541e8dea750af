"""Stage I training loops: the coarse model (pose -> displacement) and the fine model (flow).

Convention:
    :func:`train_stage1` trains one stage on a :class:`~dgh_avatar.train.stage1_data.Stage1Data`:
    each step draws a batch (:mod:`dgh_avatar.train.stage1_batches`: random frames and points, the
    head-centric volumes built on the fly), takes the stage's loss
    (:mod:`dgh_avatar.train.stage1_losses`) and one Adam step at the config's learning rate
    (paper: 1e-4).

    Runs are resumable: a checkpoint (see :mod:`dgh_avatar.train.checkpoint`) is written every
    ``save_every`` steps, at the end and on Ctrl-C or SIGTERM, with the optimiser and the per-rank RNG state,
    so that a resumed run draws the same batches as an uninterrupted one. The metrics log (JSONL,
    one line per ``log_every`` steps) is cut back to the checkpoint's step on resume, and a loss
    curve PNG is drawn from it. Under ``torchrun`` (``WORLD_SIZE`` > 1) the model is wrapped in
    DistributedDataParallel over gloo (:mod:`dgh_avatar.train.distributed`); each rank draws its own
    batches, rank 0 writes the files, and the run ends by checking that all replicas hold the same
    parameters.

    The data, batch, loss and distributed names this module had before its split stay importable
    from here (``from dgh_avatar.train.stage1 import Stage1Data, coarse_predict, ...``).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from ..host import record_host
from ..models.config import CoarseConfig, FineConfig, preset
from ..models.encodings import positional_encoding_dim
from ..models.mlp import count_parameters
from ..volume import Grid
from .checkpoint import (CheckpointError, build_model, check_compatible, load_checkpoint, restore_rng, rng_state,
                         save_checkpoint)
from .distributed import gather, init_dist, replica_difference, dist_env, tears_down_its_process_group
from .loop import exponential_lr, optimizer_step, stop_between_steps, truncate_log
# the rooms this module was split into; their names stay importable from here
from .stage1_batches import (FeaturePool, RolloutChains, VolumeMaker, coarse_batch, coarse_predict,  # noqa: F401
                             data_grid, data_scales, decoder_batch, fine_batch, fine_step_all, motion_input,
                             motion_scale, residual_scales)
from .stage1_data import (DataError, Sequence, Stage1Data, _plain, groom_hash, load_geometry_data,  # noqa: F401
                          merge_data, split_data, synthetic_data)
from .stage1_losses import coarse_loss, fine_loss, sdf_at  # noqa: F401

Kind = Literal["coarse", "fine"]
_tears_down_its_process_group = tears_down_its_process_group  # the old private name (commands/train.py cites it)


@dataclass
class TrainResult:
    kind: str
    checkpoint: str
    steps: int
    start_step: int
    seconds: float
    seconds_per_step: float
    parameters: int
    last: dict[str, float]
    log: str | None
    plot: str | None
    world_size: int = 1
    replica_max_difference: float = 0.0
    # mean step time over the whole run's metrics log, resumed parts included (``seconds_per_step``
    # is this call's only: 0 when a finished run is called again)
    log_seconds_per_step: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def plot_log(log: str | os.PathLike, png: str | os.PathLike, title: str = "") -> None:
    """Loss curve PNG from a metrics JSONL (training loss and the trivial baseline)."""
    from .plotting import line_plot

    rows = [json.loads(x) for x in Path(log).read_text().splitlines() if x.strip()]
    rows = [r for r in rows if "step" in r and "loss" in r]
    if not rows:
        return
    steps = [r["step"] for r in rows]
    series = {"loss": (steps, [r["loss"] for r in rows])}
    for k, name in (("rigid_point", "rigid baseline"), ("zero_flow", "zero flow"), ("constant_velocity", "constant velocity"),
                    ("anchor_only", "anchor only")):
        if k in rows[0]:
            series[name] = (steps, [r.get(k, float("nan")) for r in rows])
    line_plot(series, png, title=title, xlabel="step", ylabel="loss (m^2)", log_y=True)


@tears_down_its_process_group
def train_stage1(kind: Kind, data: Stage1Data, cfg: CoarseConfig | FineConfig, out: str | os.PathLike, *,
                 seed: int = 0, resume: bool = True, progress: bool = True, log: str | os.PathLike | None = None,
                 plot: str | os.PathLike | None = None, stop_after: int | None = None,
                 coarse_checkpoint: str | os.PathLike | None = None,
                 init_from: str | os.PathLike | None = None, on_step=None) -> TrainResult:
    """Train (or continue training) a Stage I model; the checkpoint is written to ``out``.

    ``resume``: continue from ``out`` when it exists (its architecture must match ``cfg`` and its
    groom the data's); otherwise start over (the old file is replaced at the first save).
    ``log`` / ``plot``: metrics JSONL and loss-curve PNG paths (default: next to ``out``).
    ``stop_after``: stop after this many steps of this call (tests of kill-and-resume).
    ``coarse_checkpoint``: the coarse model that gives the anchors of a fine model with
    ``anchor="coarse"`` (it must come from the same groom).
    ``init_from``: a new run starts from this checkpoint's weights and head-centric grid (same stage,
    groom and layer shapes; fine-tuning, e.g. a fine model with another ``flow_base``). Its scale buffers are
    recomputed for ``cfg``; when the fine stage's ``flow_base`` differs, the MLP's output layer is
    zeroed, so the new model starts from its base flow alone (for ``"previous"``: constant
    velocity). Ignored when ``out`` is resumed.
    ``on_step``: called as ``on_step(step, step_seconds, model, optimizer)`` after every step (rank 0;
    ``dgh train`` announces the checkpoint's size and the time from the first steps)."""
    if kind not in ("coarse", "fine"):
        raise ValueError(f"kind must be 'coarse' or 'fine', got {kind!r}")
    if cfg.kind != kind:
        raise ValueError(f"a {cfg.kind!r} config was given for {kind!r} training")
    out = Path(out)
    log_path = Path(log) if log is not None else out.with_suffix(".metrics.jsonl")
    png_path = Path(plot) if plot is not None else out.with_suffix(".loss.png")
    rank, world = dist_env()
    distributed = init_dist(world)
    t_start = time.perf_counter()

    ck = None
    if resume and out.exists():
        ck = load_checkpoint(out, kind)
        check_compatible(ck, cfg)
        if ck["meta"].get("groom_hash") != data.groom_hash:
            raise CheckpointError(f"{out}: checkpoint was trained on groom {ck['meta'].get('groom_hash')} but the data "
                                  f"come from groom {data.groom_hash} (a dataset from another groom)")
    coarse = None
    coarse_meta = None
    if kind == "fine" and cfg.anchor == "coarse":
        if coarse_checkpoint is None:
            raise ValueError("a fine model with anchor='coarse' needs the coarse model whose predictions are its anchors "
                             "(coarse_checkpoint; on the command line --coarse CKPT)")
        cck = load_checkpoint(coarse_checkpoint, "coarse")
        if cck["meta"].get("groom_hash") != data.groom_hash:
            raise CheckpointError(f"{coarse_checkpoint}: coarse checkpoint was trained on another groom "
                                  f"({cck['meta'].get('groom_hash')}, data {data.groom_hash})")
        coarse = build_model(cck)
        coarse_meta = {"path": str(coarse_checkpoint), "step": int(cck["step"])}
    torch.manual_seed(seed)
    rng = np.random.default_rng([seed, rank])
    if ck is not None:
        model = build_model(ck)
        grid = model.grid
        scales = {k: ck["meta"].get(k) for k in ("displacement_scale", "flow_scale", "acceleration_scale")}
        step0 = int(ck["step"])
    else:
        init_ck = load_checkpoint(init_from, kind) if init_from is not None else None
        if coarse is not None:  # the anchors come from the coarse model: share its grid exactly
            if coarse.resolution != (cfg.volume.resolution,) * 3:
                raise CheckpointError(f"{coarse_checkpoint}: coarse volumes are {coarse.resolution[0]}^3, this fine config "
                                      f"uses {cfg.volume.resolution}^3; train both stages with the same preset")
            grid = coarse.grid
        elif init_ck is not None:  # fine-tuning keeps the source's grid, as a resumed run does (with more data, too)
            grid = Grid.from_dict(init_ck["meta"]["grid"])
        else:
            grid = data_grid(data, cfg.volume.resolution, cfg.volume.padding)
        scales = data_scales(data, seed=seed)
        if kind == "coarse":
            from ..models.coarse import CoarseModel

            if cfg.motion_history:
                scales["motion_scale"] = motion_scale(data)
            model = CoarseModel(cfg, grid, scales["displacement_scale"], tuple(data.sequences[0].pivot),
                                scales.get("motion_scale", 0.02))
        else:
            from ..models.fine import FineModel

            if cfg.anchor == "coarse":
                scales.update(residual_scales(data, coarse, VolumeMaker(grid, data.collider, cfg.volume.truncation_voxels), seed))
            anchor_scale = scales.get("anchor_scale", scales["displacement_scale"] + scales["flow_scale"])
            noise = 2.0 * cfg.input_noise * scales["acceleration_scale"]  # targets also undo the input noise
            output_scale = {"zero": scales["flow_scale"],
                            "previous": math.hypot(scales["acceleration_scale"], noise),
                            "anchor": math.hypot(scales.get("residual_scale", scales["displacement_scale"]), noise)}[cfg.flow_base]
            scales["output_scale"] = output_scale
            if cfg.motion_history:
                scales["motion_scale"] = motion_scale(data)
            model = FineModel(cfg, grid, scales["flow_scale"], anchor_scale, output_scale,
                              scales.get("motion_scale", 0.02))
        if init_ck is not None:
            _init_weights(model, init_ck, init_from, kind, cfg, data)
        step0 = 0
    model.train()
    vm = VolumeMaker(grid, data.collider, cfg.volume.truncation_voxels)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    if ck is not None and ck.get("optimizer"):
        opt.load_state_dict(ck["optimizer"])
    if ck is not None and ck.get("rng"):
        states = ck["rng"]
        if len(states) == world:
            restore_rng(states[rank], rng)
        else:  # another world size: continue with fresh, still deterministic streams
            rng = np.random.default_rng([seed, rank, step0])
    chains = None
    if kind == "fine" and cfg.rollout_length > 1 and cfg.rollout_probability > 0:
        chains = RolloutChains(cfg.frames_per_step, cfg.rollout_length)
        saved = (ck or {}).get("train_state") or {}
        if len(saved.get("rollout_chains") or []) == world:
            chains.load(saved["rollout_chains"][rank])
    pool = None
    if kind == "coarse" and cfg.feature_pool > 0:  # decoder stage: frozen U-Nets, M on many pooled frames per step
        for enc in (model.e_hair, model.e_pose):
            enc.requires_grad_(False)
        pool = FeaturePool(model, data, vm, cfg.feature_pool, seed, progress and rank == 0)
    net = model
    if distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        net = DDP(model)

    meta = dict(ck["meta"]) if ck is not None else {
        "grid": grid.to_dict(), "groom_hash": data.groom_hash, "num_strands": int(data.canonical.shape[0]),
        "num_vertices": int(data.canonical.shape[1]), "bbox_diagonal": data.bbox_diagonal(),
        "canonical": torch.from_numpy(np.ascontiguousarray(data.canonical)), "pivot": data.sequences[0].pivot.tolist(),
        "fps": float(data.sequences[0].fps), "data": _plain(data.summary()), "seed": int(seed),
        **{k: float(v) for k, v in scales.items()},
    }
    if coarse_meta is not None:
        meta["coarse_checkpoint"] = coarse_meta
    if ck is None and init_from is not None:
        meta["initialised_from"] = {"path": str(init_from)}
    if ck is not None and meta.get("data") != _plain(data.summary()):
        # a continued run on other (e.g. more) data: record what each stretch of steps saw
        history = list(meta.get("data_history") or [{"from_step": 0, "data": meta.get("data")}])
        history.append({"from_step": step0, "data": _plain(data.summary())})
        meta["data_history"] = history
        meta["data"] = _plain(data.summary())
    meta["world_size"] = world
    meta["torch"] = str(torch.__version__)
    record_host(meta, step0)

    def save(step: int, last: dict) -> None:
        states = gather(rng_state(rng), world)
        extra = {"rollout_chains": gather(chains.state(), world)} if chains is not None else None
        if rank == 0:
            save_checkpoint(out, kind=kind, config=cfg.to_dict(), model=model.state_dict(), optimizer=opt.state_dict(),
                            step=step, rng=states, meta=meta, metrics=last, train_state=extra)

    if rank == 0:
        if ck is not None:
            truncate_log(log_path, step0)
        elif log_path.exists():
            log_path.unlink()
        log_path.parent.mkdir(parents=True, exist_ok=True)
    end = cfg.steps if stop_after is None else min(cfg.steps, step0 + stop_after)
    bar = None
    if progress and rank == 0:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step0, desc=f"train {kind} ({cfg.preset})", unit="step", dynamic_ncols=True)
    acc: dict[str, list[float]] = {}
    last: dict[str, float] = dict(ck["metrics"]) if ck is not None and ck.get("metrics") else {}
    step = step0
    t_loop = time.perf_counter()
    noise_scale = float(scales.get("acceleration_scale") or scales["flow_scale"])

    def save_finished() -> int:
        save(step, last)
        return step

    # Ctrl-C / kill: finish the step, save, stop (TrainingStopped)
    with stop_between_steps(save_finished, str(out), bar, world) as stop:
        while step < end and not stop():
            t0 = time.perf_counter()
            lr = exponential_lr(cfg.lr, cfg.lr_final_ratio, step, cfg.steps, cfg.lr_decay_start)
            for g in opt.param_groups:  # the config's schedule, also over a resumed optimiser's saved rate
                g["lr"] = lr
            if kind == "coarse":
                batch = coarse_batch(data, vm, cfg, rng) if pool is None else decoder_batch(data, pool, cfg, rng)
                t_data = time.perf_counter() - t0
                loss, m = coarse_loss(net, batch, cfg, grid)
            else:
                batch = fine_batch(data, vm, cfg, rng, noise_scale, coarse, model, chains)
                share = float(batch.pop("rollout_share"))
                t_data = time.perf_counter() - t0
                loss, m = fine_loss(net, batch)
                m["rollout_share"] = share
            optimizer_step(opt, model, loss, cfg.grad_clip, step, m)
            step += 1
            m["data_s"] = t_data
            m["step_s"] = time.perf_counter() - t0
            if on_step is not None and rank == 0:
                on_step(step, m["step_s"], model, opt)
            for k, v in m.items():
                acc.setdefault(k, []).append(v)
            # rows at multiples of log_every and at the very end, so that a resumed run writes the
            # same rows as an uninterrupted one
            if step % cfg.log_every == 0 or step == cfg.steps:
                last = {k: float(np.mean(v)) for k, v in acc.items()}
                acc = {}
                if rank == 0:
                    with open(log_path, "a") as f:
                        f.write(json.dumps({"step": step, **last, "lr": lr, "time": time.time()}) + "\n")
                    if bar is not None:
                        bar.set_postfix(loss=f"{last['loss']:.3g}", s_step=f"{last['step_s']:.2f}")
            if bar is not None:
                bar.update(1)
            if step % cfg.save_every == 0 and step < end:
                save(step, last)
    if bar is not None:
        bar.close()
    loop_s = time.perf_counter() - t_loop
    save(step, last)
    diff = replica_difference(model, world)
    if rank == 0 and log_path.exists():
        try:
            plot_log(log_path, png_path, title=f"{kind} ({cfg.preset}) on {data.name}")
        except Exception as e:  # a plot must never lose a training run
            print(f"warning: loss plot failed: {e}")
    done = step - step0
    log_step_s = None
    if rank == 0 and log_path.exists():
        times = [r["step_s"] for r in map(json.loads, filter(str.strip, log_path.read_text().splitlines())) if "step_s" in r]
        log_step_s = float(np.mean(times)) if times else None
    return TrainResult(kind, str(out), step, step0, time.perf_counter() - t_start, loop_s / max(done, 1),
                       count_parameters(model), last, str(log_path), str(png_path) if png_path.exists() else None,
                       world, diff, log_step_s)


def _init_weights(model, src: dict, path, kind: str, cfg, data: Stage1Data) -> None:
    """Copy the weights of another checkpoint ``src`` (loaded from ``path``) into a freshly built ``model``
    (see ``init_from``)."""
    if src["meta"].get("groom_hash") != data.groom_hash:
        raise CheckpointError(f"{path}: init checkpoint was trained on groom {src['meta'].get('groom_hash')}, "
                              f"the data come from groom {data.groom_hash}")
    if Grid.from_dict(src["meta"]["grid"]).to_dict() != model.grid.to_dict():
        raise CheckpointError(f"{path}: init checkpoint uses another head-centric grid than this run")
    own = model.state_dict()
    weights = {k: v for k, v in src["model"].items() if not k.endswith("_scale")}
    if kind == "fine":
        added = 6 * (cfg.motion_history - int(src["config"].get("motion_history", 0)))
    else:
        src_head, src_motion = bool(src["config"].get("pe_head_frame", False)), int(src["config"].get("motion_history", 0))
        if cfg.pe_head_frame and not src_head and src_motion:
            # E(H^-1 p) sits before the head motion in M's input: new columns would land in the middle
            raise CheckpointError(f"{path}: cannot add the head-frame input to a model that already has head motion")
        added = ((int(cfg.pe_head_frame) - int(src_head)) * positional_encoding_dim(3, cfg.pe_freqs)
                 + 6 * (cfg.motion_history - src_motion))
    if added > 0:  # head-motion / head-frame inputs come last: copy the old columns, the new ones start at 0
        for k in [k for k in weights if k.startswith("mlp.layers.") and k.endswith(".weight")]:
            w, o = weights[k], own[k]
            if o.shape[0] == w.shape[0] and o.shape[1] == w.shape[1] + added:
                weights[k] = torch.cat([w, torch.zeros(w.shape[0], added, dtype=w.dtype)], 1)
    bad = [k for k, v in weights.items() if k not in own or own[k].shape != v.shape]
    if bad or set(own) - set(weights) - {k for k in own if k.endswith("_scale")}:
        raise CheckpointError(f"{path}: init checkpoint's layers do not fit this config ({', '.join(bad[:4]) or 'missing layers'})")
    model.load_state_dict(weights, strict=False)
    if kind == "fine" and src["config"].get("flow_base") != cfg.flow_base:
        torch.nn.init.zeros_(model.mlp.last.weight)
        torch.nn.init.zeros_(model.mlp.last.bias)


def default_config(kind: Kind, name: str = "toy", **overrides):
    return preset(name, kind, **overrides)
