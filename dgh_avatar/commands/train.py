"""``dgh train coarse|fine|appearance``: training, resumable, torchrun-compatible.

torchrun starts the workers with ``python -m``; ``python -m dgh_avatar.cli train coarse ...`` is the
same command (the older ``python -m dgh_avatar.train.cli`` is gone)::

    torchrun --nproc_per_node=2 -m dgh_avatar.cli train coarse --data DATA --preset cpu --out c.pt
"""
from __future__ import annotations

import argparse
import os
import sys

from ._args import (add_run_options, add_stage1_data_args, nonnegative_int, positive_float, positive_int,
                    print_help_and_fail)

# = dgh_avatar.models.appearance.METHODS / PRESETS, spelled out so that building the parser imports
# no torch (tests/test_commands.py checks that they agree)
APPEARANCE_METHODS = ("full", "no_blend", "no_tangent_blend", "gs3d", "haircut")
APPEARANCE_PRESETS = ("toy", "cpu", "paper")


def register(sub) -> None:
    t = sub.add_parser("train", help="train the models (coarse, fine, ...); resumable, torchrun-compatible",
                       description="Train the DGH models. Checkpoints are resumed when --out exists.")
    stages = t.add_subparsers(dest="train_command", metavar="STAGE")
    t.set_defaults(func=print_help_and_fail(t))
    c = _stage1_parser(stages, "coarse", "Stage I coarse model: pose-driven deformation (U-Nets + MLP M)")
    c.add_argument("--no-sdf", action="store_true", help="train without the SDF penetration loss (ablation)")
    c.add_argument("--feature-pool", type=int, default=None, metavar="N",
                   help="decoder stage: freeze the U-Nets, cache their features for N training frames and train M "
                        "alone on --frames of them per step (about 2.5 MB per frame at the cpu preset; use after joint training, e.g. "
                        "with --init-from)")
    c.add_argument("--pe-head-frame", action="store_true",
                   help="M also gets E(H^-1 p), the point with the head at rest (its canonical position; default: the "
                        "paper's inputs; with --init-from a model without it starts from that model exactly)")
    c.add_argument("--motion-history", type=int, default=None, metavar="K",
                   help="M also gets the head's angular and linear velocity over the last K frames, so the coarse "
                        "stage sees how the head moved (default 0: the paper's quasi-static inputs; with --init-from "
                        "a model without them starts from that model exactly)")
    f = _stage1_parser(stages, "fine", "Stage I fine model: flow with latent cross-attention (MLP D*)")
    f.add_argument("--no-attention", action="store_true", help="without cross-attention (ablation)")
    f.add_argument("--anchor", choices=["none", "rigid", "coarse"], default=None,
                   help="per-point anchor input of D* (default: the preset's, 'coarse', which needs --coarse; 'none' is the paper's input set)")
    f.add_argument("--coarse", metavar="CKPT", help="coarse checkpoint (needed with --anchor coarse)")
    f.add_argument("--flow-base", choices=["zero", "previous", "anchor"], default=None,
                   help="what D* predicts on top of (default: the preset's, 'anchor'; 'previous' = an acceleration)")
    f.add_argument("--motion-history", type=int, default=None, metavar="K",
                   help="give D* the head's angular and linear velocity over the last K frames (default 0: the "
                        "paper's inputs; with --init-from a model without them starts from that model exactly)")
    f.add_argument("--history", choices=["own", "coarse"], default=None,
                   help="previous states: the model's own outputs (default, the paper's recurrence) or the coarse "
                        "model's outputs at the previous poses (no recurrence)")
    f.add_argument("--rollout-probability", type=float, default=None, metavar="P",
                   help="share of samples whose previous states are the model's own recurrent outputs (default 0)")
    f.add_argument("--rollout-length", type=positive_int, default=None, metavar="L",
                   help="1: one model step from ground truth; L > 1: persistent self-rollout chains of up to L frames")
    f.add_argument("--input-noise", type=float, default=None, metavar="X",
                   help="noise on the t-1 state, RMS in units of the data's per-frame change of flow (default 1.5)")
    _appearance_parser(stages)


def _stage1_parser(sub, stage: str, help_: str) -> argparse.ArgumentParser:
    p = sub.add_parser(stage, help=help_, description=help_)
    add_stage1_data_args(p)
    p.add_argument("--extra-data", metavar="DIR", action="append", default=[],
                   help="more training sequences of the same groom and body (repeatable; the train split of each, "
                        "e.g. a `dgh dataset geometry --first-sequence N` folder that extends --data)")
    p.add_argument("--preset", default="cpu", choices=["toy", "cpu", "paper"], help="model/training preset (default cpu)")
    p.add_argument("--out", required=True, metavar="CKPT", help="checkpoint path (resumed when it exists)")
    p.add_argument("--steps", type=positive_int, default=None, help="total training steps (default: the preset's)")
    p.add_argument("--lr", type=positive_float, default=None, help="Adam learning rate (default: the preset's; paper 1e-4)")
    p.add_argument("--lr-final-ratio", type=positive_float, default=None, metavar="R",
                   help="decay the learning rate exponentially to R x lr at the last step (default 1: constant, the paper's)")
    p.add_argument("--lr-decay-start", type=nonnegative_int, default=None, metavar="STEP",
                   help="step where the decay starts (default 0; a continued run can decay over its new steps only)")
    p.add_argument("--points", type=positive_int, default=None, help="hair points per step (default: the preset's; paper 200k)")
    p.add_argument("--frames", type=positive_int, default=None, help="frames per step (default: the preset's)")
    p.add_argument("--save-every", type=positive_int, default=None, help="checkpoint interval in steps (default: the preset's)")
    p.add_argument("--fresh", action="store_true", help="start over even if --out exists")
    p.add_argument("--init-from", metavar="CKPT", default=None,
                   help="start a new run from this checkpoint's weights (same groom and layer shapes; fine-tuning)")
    p.add_argument("--log", metavar="JSONL", help="metrics log (default: next to --out)")
    p.add_argument("--plot", metavar="PNG", help="loss curve (default: next to --out)")
    add_run_options(p)
    p.set_defaults(func=run_stage1, stage=stage, announce=True)  # announce: cli.main prints a stage line before torch loads
    return p


def _appearance_parser(sub) -> None:
    p = sub.add_parser("appearance", help="Stage II appearance model D (curvature blending) and baselines",
                       description="Train the dynamic hair appearance model on a `dgh dataset appearance` folder "
                                   "(L1 + 0.1 SSIM + 0.1 LPIPS when available; Adam; resumable).")
    p.add_argument("--data", required=True, metavar="DIR", help="appearance dataset (dgh dataset appearance)")
    p.add_argument("--method", default="full", choices=list(APPEARANCE_METHODS), help="model or baseline (default full)")
    p.add_argument("--preset", default="cpu", choices=list(APPEARANCE_PRESETS), help="model/training preset (default cpu)")
    p.add_argument("--out", required=True, metavar="CKPT", help="checkpoint path (resumed when it exists)")
    p.add_argument("--steps", type=positive_int, default=None, help="total training steps (default: the preset's)")
    p.add_argument("--lr", type=positive_float, default=None, help="Adam learning rate of D (default: the preset's)")
    p.add_argument("--lr-per-gaussian", type=positive_float, default=None,
                   help="Adam learning rate of the per-Gaussian baselines' parameters (default: the preset's, 5e-3)")
    p.add_argument("--lr-final-ratio", type=positive_float, default=None, metavar="R",
                   help="the rate decays exponentially to R x its start at the last step (default: the preset's, 0.1)")
    p.add_argument("--lr-decay-start", type=nonnegative_int, default=None, metavar="STEP",
                   help="step where the decay starts, at the full rate (default 0; a continued run with more --steps "
                        "and STEP = its old end runs a second cycle of the schedule over its new steps)")
    p.add_argument("--blend-scale", type=float, default=None, metavar="S",
                   help="full method: multiply the paper's curvature-blending weights by S in (0, 1] (default 1, the "
                        "paper; 0.5 caps the mix at an even average with the previous segment)")
    p.add_argument("--pe-root", type=int, default=None, metavar="L",
                   help="frequencies of D's canonical strand-root input (0: none, as in the paper; default: the preset's)")
    p.add_argument("--save-every", type=positive_int, default=None, help="checkpoint interval in steps (default: the preset's)")
    p.add_argument("--sample-every", type=positive_int, default=None, help="sample render PNG interval in steps (default: the preset's)")
    p.add_argument("--samples", metavar="DIR", default=None, help="sample PNG folder (default: next to --out)")
    p.add_argument("--no-lpips", action="store_true", help="train without the LPIPS term even if available")
    p.add_argument("--fresh", action="store_true", help="start over even if --out exists")
    p.add_argument("--log", metavar="JSONL", help="metrics log (default: next to --out)")
    p.add_argument("--export", metavar="CKPT", help="also write a small inference copy (no optimiser state; default: none)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--json", metavar="FILE", help="also write the reported numbers as JSON")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_appearance, announce=True)


def _stage1_config(kind: str, a):
    from ..models.config import preset

    given = (("steps", a.steps), ("lr", a.lr), ("lr_final_ratio", a.lr_final_ratio), ("lr_decay_start", a.lr_decay_start),
             ("points_per_step", a.points), ("frames_per_step", a.frames), ("save_every", a.save_every))
    over = {k: v for k, v in given if v is not None}
    if kind == "coarse" and a.no_sdf:
        over["lambda_sdf"] = 0.0
    if kind == "coarse" and a.feature_pool is not None:
        over["feature_pool"] = a.feature_pool
    if kind == "coarse" and a.pe_head_frame:
        over["pe_head_frame"] = True
    if kind == "coarse" and a.motion_history is not None:
        over["motion_history"] = a.motion_history
    if kind == "fine":
        if a.no_attention:
            over["use_attention"] = False
        if a.anchor is not None:
            over["anchor"] = a.anchor
        for k in ("rollout_probability", "rollout_length", "input_noise", "flow_base", "history", "motion_history"):
            if getattr(a, k, None) is not None:
                over[k] = getattr(a, k)
    return preset(a.preset, kind, **over)


def checkpoint_announcer(command: str, out: str, steps: int, save_every: int):
    """The ``on_step`` callback of ``dgh train``: after step 2 (step 1 when every step saves) it says
    how big the checkpoint is (the model's and the optimiser's state serialized into memory: the file
    adds the metadata) and how long the remaining steps take at step 2's time."""
    from ..announce import AfterFirst

    def size(model, opt):
        import io

        import torch

        b = io.BytesIO()
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict()}, b)
        n = sum(p.numel() for p in model.parameters())
        return len(b.getvalue()), False, (f"one checkpoint of {n:,} parameters with their Adam state, rewritten every "
                                          f"{save_every} steps, plus the metrics log and plots")

    return AfterFirst(command, out, steps, "step", size, at=1 if save_every == 1 else 2, end=True)


def run_stage1(a) -> int:
    from ..progress import Stage

    kind = a.stage
    with Stage(f"dgh train {kind}", "loading the trainer"):
        from ..io_utils import write_json
        from ..threads import set_threads
        from ..train.checkpoint import CheckpointError
        from ..train.stage1 import DataError, train_stage1
        from ._inputs import stage1_train_split

    set_threads(a.threads)
    try:
        cfg = _stage1_config(kind, a)
        with Stage(f"dgh train {kind}", f"reading the training data ({a.data})"):
            data = stage1_train_split(a, a.data, a.extra_data or [], a.limit_sequences)
        say_train_start(f"dgh train {kind}", a.out, cfg.steps)
        res = train_stage1(kind, data, cfg, a.out, seed=a.seed, resume=not a.fresh, progress=not a.quiet,
                           log=a.log, plot=a.plot, coarse_checkpoint=getattr(a, "coarse", None),
                           init_from=a.init_from,
                           on_step=checkpoint_announcer(f"dgh train {kind}", a.out, cfg.steps, cfg.save_every))
    except (CheckpointError, DataError, ValueError) as e:
        print(f"dgh train {kind}: {e}", file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", "0")) == 0:
        info = res.to_dict()
        info["config"] = cfg.to_dict()
        info["data"] = data.summary()
        print(f"{kind}: step {res.steps} ({res.steps - res.start_step} this run, {res.seconds_per_step:.3f} s/step), "
              f"loss {res.last.get('loss', float('nan')):.4g}; checkpoint {res.checkpoint}")
        write_json(a.json, info)
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        _exit_distributed_worker(0)
    return 0


def _exit_distributed_worker(rc: int) -> None:
    """End a torchrun worker without the interpreter's teardown. Even with the process group
    destroyed (``train.stage1._tears_down_its_process_group``), a rank intermittently aborts while
    the interpreter shuts down ("terminate called without an active exception", exit -6; seen about
    once in a few full-suite runs, after the checkpoint, its report and the log were all written).
    torchrun then reports the whole run as failed. Everything of the run is on disk by now (written
    atomically), so the worker flushes its streams and leaves with ``os._exit``."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def say_train_start(command: str, out: str, steps: int) -> None:
    """The line before the model is built: what is written, and that size and time follow step 2."""
    from ..announce import say

    say(f"{command}: building the model; training up to step {steps:,} into {out} (its size and the time follow the "
        f"second step) ...")


def run_appearance(a) -> int:
    from ..progress import Stage

    with Stage("dgh train appearance", "loading the trainer"):
        import json

        from ..io_utils import atomic_write
        from ..models.appearance import AppearanceConfigError, appearance_preset
        from ..threads import set_threads
        from ..train.appearance import AppearanceCheckpointError, export_appearance, train_appearance

    set_threads(a.threads)
    try:
        cfg = appearance_preset(a.preset, a.method, steps=a.steps, lr=a.lr, save_every=a.save_every,
                                sample_every=a.sample_every, pe_root=a.pe_root, blend_scale=a.blend_scale,
                                lr_final_ratio=a.lr_final_ratio,
                                lr_decay_start=a.lr_decay_start, lr_per_gaussian=a.lr_per_gaussian)
        if a.no_lpips:
            cfg = cfg.replace(lambda_lpips=0.0)
        say_train_start("dgh train appearance", a.out, cfg.steps)
        res = train_appearance(a.data, cfg, a.out, seed=a.seed, resume=not a.fresh, progress=not a.quiet, log=a.log,
                               samples=a.samples,
                               on_step=checkpoint_announcer("dgh train appearance", a.out, cfg.steps, cfg.save_every))
    except (AppearanceCheckpointError, AppearanceConfigError, ValueError) as e:
        print(f"dgh train appearance: {e}", file=sys.stderr)
        return 2
    print(f"appearance {res.method}: step {res.steps} ({res.steps - res.start_step} this run, {res.seconds_per_step:.3f} s/step), "
          f"loss {res.last.get('loss', float('nan')):.4g}, train PSNR in the loss box {res.last.get('psnr_box', float('nan')):.2f} dB; "
          f"checkpoint {res.checkpoint}")
    if a.export:
        export_appearance(res.checkpoint, a.export)
        print(f"exported {a.export}")
    if a.json:
        info = res.to_dict()
        info["config"] = cfg.to_dict()
        with atomic_write(a.json) as tmp:
            tmp.write_text(json.dumps(info, indent=2, default=str))
    return 0


def module_main(argv: list[str] | None = None) -> int:
    """``train|eval ...``: the ``train`` and ``eval`` groups alone, in a parser of their own (the torchrun
    command lines run the whole ``python -m dgh_avatar.cli``)."""
    from . import eval as eval_commands

    p = argparse.ArgumentParser(prog="dgh",
                                description="``dgh train coarse|fine`` and ``dgh eval deformation``.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    register(sub)
    eval_commands.register(sub)
    a = p.parse_args(argv)
    if not hasattr(a, "func"):
        p.print_help()
        return 2
    try:
        return int(a.func(a) or 0)
    except KeyboardInterrupt as e:  # Ctrl-C / SIGTERM: the training loops saved their checkpoint
        from ..train.loop import interrupt_exit

        return interrupt_exit(a, e)
