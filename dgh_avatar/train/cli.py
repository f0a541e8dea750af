"""``dgh train coarse|fine`` and ``dgh eval deformation``.

``register(subparsers)`` adds the ``train`` and ``eval`` commands to the ``dgh`` parser; other
stages add their own subcommands through :func:`train_subparsers` / :func:`eval_subparsers`
(e.g. ``train appearance``, ``eval appearance``). Heavy imports happen inside the handlers so that
``dgh --help`` stays fast. This module also runs on its own (``python -m dgh_avatar.train.cli
train coarse ...``), which is what ``torchrun`` needs::

    torchrun --nproc_per_node=2 -m dgh_avatar.train.cli train coarse --data DATA --preset cpu --out c.pt
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from pathlib import Path

from ..cli_args import nonnegative_int, positive_float, positive_int

_TRAIN_SUB: argparse._SubParsersAction | None = None
_EVAL_SUB: argparse._SubParsersAction | None = None


def train_subparsers() -> argparse._SubParsersAction:
    """The ``dgh train`` subparsers object (after :func:`register`), for other stages to extend."""
    if _TRAIN_SUB is None:
        raise RuntimeError("dgh_avatar.train.cli.register() has not been called")
    return _TRAIN_SUB


def eval_subparsers() -> argparse._SubParsersAction:
    if _EVAL_SUB is None:
        raise RuntimeError("dgh_avatar.train.cli.register() has not been called")
    return _EVAL_SUB


from ..io_utils import write_json as _write_json  # noqa: E402


def _set_threads(n: int | None) -> None:
    from ..threads import set_threads

    set_threads(n)


def _load_data(spec: str, split: str, seed: int, test_sequences: int, limit: int | None, style: str):
    """``DIR`` (a geometry dataset) or ``synthetic[:spring|xpbd]`` (small built-in data for smoke runs)."""
    from .stage1 import load_geometry_data, split_data, synthetic_data

    if spec.startswith("synthetic"):
        dyn = spec.split(":", 1)[1] if ":" in spec else "spring"
        data = synthetic_data(num_sequences=max(8, test_sequences + 2), frames=40, seed=seed, dynamics=dyn, style=style)
        tr, te = split_data(data, test_sequences)
        return tr if split == "train" else te
    if not Path(spec).exists():
        raise SystemExit(f"dgh: dataset {spec} does not exist (make one with `dgh dataset geometry`)")
    return load_geometry_data(spec, split, limit)


def _config(kind: str, a):
    from ..models.config import preset

    over = {}
    if a.steps is not None:
        over["steps"] = a.steps
    if a.lr is not None:
        over["lr"] = a.lr
    if a.lr_final_ratio is not None:
        over["lr_final_ratio"] = a.lr_final_ratio
    if a.lr_decay_start is not None:
        over["lr_decay_start"] = a.lr_decay_start
    if a.points is not None:
        over["points_per_step"] = a.points
    if a.frames is not None:
        over["frames_per_step"] = a.frames
    if a.save_every is not None:
        over["save_every"] = a.save_every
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


def cmd_train(a) -> int:
    _set_threads(a.threads)
    from .checkpoint import CheckpointError
    from .stage1 import DataError, train_stage1

    kind = a.stage
    try:
        cfg = _config(kind, a)
        data = _train_split(a, a.data, a.extra_data or [], a.limit_sequences)
        res = train_stage1(kind, data, cfg, a.out, seed=a.seed, resume=not a.fresh, progress=not a.quiet,
                           log=a.log, plot=a.plot, coarse_checkpoint=getattr(a, "coarse", None),
                           init_from=a.init_from)
    except (CheckpointError, DataError, ValueError) as e:
        print(f"dgh train {kind}: {e}", file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", "0")) == 0:
        info = res.to_dict()
        info["config"] = cfg.to_dict()
        info["data"] = data.summary()
        print(f"{kind}: step {res.steps} ({res.steps - res.start_step} this run, {res.seconds_per_step:.3f} s/step), "
              f"loss {res.last.get('loss', float('nan')):.4g}; checkpoint {res.checkpoint}")
        _write_json(a.json, info)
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


def _train_split(a, spec: str, extra: list[str], limit: int | None = None):
    """The train split of ``spec`` (its first ``limit`` sequences) merged with those of the ``extra`` folders."""
    from .stage1 import merge_data

    data = _load_data(spec, "train", a.seed, a.test_sequences, limit, a.style)
    return merge_data([data] + [_load_data(d, "train", a.seed, a.test_sequences, None, a.style) for d in extra]) if extra else data


def _linear_train_data(a, spec: str, extra: list[str]):
    """The training sequences the ``linear`` / ``linear_motion`` references are fitted to (``--linear-baseline``), else None."""
    return _train_split(a, spec, extra) if a.linear_baseline else None


def cmd_eval_deformation(a) -> int:
    _set_threads(a.threads)
    from ..eval.deformation import Checkpoints, evaluate_deformation, write_reports

    if a.linear_motion_history < 1:
        print(f"dgh eval deformation: --linear-motion-history must be >= 1, got {a.linear_motion_history}", file=sys.stderr)
        return 2
    runs = {}
    if a.spec:
        spec = json.loads(Path(a.spec).read_text())
        for name, s in spec["grooms"].items():
            test = _load_data(s["data"], s.get("split", "test"), a.seed, a.test_sequences, s.get("limit"), a.style)
            train = _linear_train_data(a, s["data"], list(s.get("extra_data", [])))
            runs[name] = (test, Checkpoints(**{k: s.get(k) for k in ("coarse", "fine", "coarse_no_sdf", "fine_no_attention", "fine_no_sdf")}),
                          train)
    else:
        if not a.data or not a.coarse:
            print("dgh eval deformation: give --data and --coarse (and --fine ...), or --spec FILE", file=sys.stderr)
            return 2
        test = _load_data(a.data, a.split, a.seed, a.test_sequences, a.limit_sequences, a.style)
        runs[a.name or test.name] = (test, Checkpoints(a.coarse, a.fine, a.coarse_no_sdf, a.fine_no_attention, a.fine_no_sdf),
                                     _linear_train_data(a, a.data, []))
    report = evaluate_deformation(runs, chamfer_every=a.chamfer_every, max_sequences=a.max_sequences,
                                  max_frames=a.max_frames, progress=not a.quiet,
                                  linear_motion_history=a.linear_motion_history)
    command = "dgh " + " ".join(shlex.quote(x) for x in sys.argv[1:]) if sys.argv and sys.argv[0].endswith("dgh") else None
    paths = write_reports(report, a.out, command=command or a.command_note, json_path=a.json)
    def f(x, fmt):  # n/a: not measured (flow needs 2 frames)
        return "n/a" if x is None else format(x, fmt)

    for m, v in report["methods"].items():
        print(f"{m:15s} l2 {f(v['l2'], '.4f')}  chamfer {f(v['chamfer'], '.4f')}  flow {f(v['flow'], '.5f')}  "
              f"penetration {f(v['penetration'], '.2%')}")
    if report["ratios"]:
        print("full / rigid: " + ", ".join(f"{k.split('_')[1]} {v:.2f}" for k, v in report["ratios"].items()))
    print("wrote " + ", ".join(paths.values()))
    return 0


def _common(p: argparse.ArgumentParser, json_out: bool = True) -> None:
    p.add_argument("--seed", type=nonnegative_int, default=0, help="random seed (default 0)")
    if json_out:
        p.add_argument("--json", metavar="FILE", help="also write the reported numbers as JSON")
    p.add_argument("--threads", type=positive_int, default=None, help="torch / numba threads (default: all cores; torchrun sets 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _data_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", metavar="DIR", help="geometry dataset (`dgh dataset geometry`), or 'synthetic[:spring|xpbd]'")
    p.add_argument("--test-sequences", type=positive_int, default=2, help="held-out sequences of synthetic data (default 2)")
    p.add_argument("--limit-sequences", type=positive_int, default=None, help="use only the first N sequences of the split")
    p.add_argument("--style", default="straight", help="groom style of synthetic data (default straight)")


def _train_parser(sub, stage: str, help_: str) -> argparse.ArgumentParser:
    p = sub.add_parser(stage, help=help_, description=help_)
    _data_args(p)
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
    p.add_argument("--points", type=positive_int, default=None, help="hair points per step (paper 200k)")
    p.add_argument("--frames", type=positive_int, default=None, help="frames per step")
    p.add_argument("--save-every", type=positive_int, default=None, help="checkpoint interval in steps")
    p.add_argument("--fresh", action="store_true", help="start over even if --out exists")
    p.add_argument("--init-from", metavar="CKPT", default=None,
                   help="start a new run from this checkpoint's weights (same groom and layer shapes; fine-tuning)")
    p.add_argument("--log", metavar="JSONL", help="metrics log (default: next to --out)")
    p.add_argument("--plot", metavar="PNG", help="loss curve (default: next to --out)")
    _common(p)
    p.set_defaults(func=cmd_train, stage=stage)
    return p


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``train {coarse,fine}`` and ``eval {deformation}`` to the ``dgh`` parser."""
    global _TRAIN_SUB, _EVAL_SUB
    t = subparsers.add_parser("train", help="train the models (coarse, fine, ...); resumable, torchrun-compatible",
                              description="Train the DGH models. Checkpoints are resumed when --out exists.")
    _TRAIN_SUB = t.add_subparsers(dest="train_command", metavar="STAGE")
    t.set_defaults(func=lambda a: (t.print_help(), 2)[1])
    c = _train_parser(_TRAIN_SUB, "coarse", "Stage I coarse model: pose-driven deformation (U-Nets + MLP M)")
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
    f = _train_parser(_TRAIN_SUB, "fine", "Stage I fine model: flow with latent cross-attention (MLP D*)")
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
    from .appearance import add_train_parser as _add_train_appearance  # Stage II: dgh train appearance

    _add_train_appearance(_TRAIN_SUB)

    e = subparsers.add_parser("eval", help="evaluations: the paper's tables as JSON + Markdown (+ plots)",
                              description="Evaluate trained models on held-out data.")
    _EVAL_SUB = e.add_subparsers(dest="eval_command", metavar="WHAT")
    e.set_defaults(func=lambda a: (e.print_help(), 2)[1])
    d = _EVAL_SUB.add_parser("deformation", help="Stage I: L2, Chamfer, flow error, penetration (paper Tables 2, 3, Fig. 6)",
                             description="Evaluate rigid, coarse, full, no_attention, no_sdf (and xpbd) on held-out sequences.")
    _data_args(d)
    d.add_argument("--split", default="test", help="dataset split (default test)")
    d.add_argument("--name", help="groom name in the report (default: the dataset's)")
    d.add_argument("--coarse", metavar="CKPT")
    d.add_argument("--fine", metavar="CKPT")
    d.add_argument("--coarse-no-sdf", metavar="CKPT")
    d.add_argument("--fine-no-attention", metavar="CKPT")
    d.add_argument("--fine-no-sdf", metavar="CKPT")
    d.add_argument("--spec", metavar="JSON", help='several grooms: {"grooms": {NAME: {"data": DIR, "coarse": ..., "fine": ...}}}')
    d.add_argument("--out", default="results", metavar="DIR", help="where deformation.md / .json / _flow.png go (default results)")
    d.add_argument("--chamfer-every", type=positive_int, default=5, help="Chamfer on every N-th frame (default 5)")
    d.add_argument("--max-sequences", type=positive_int, default=None, help="evaluate only the first N test sequences")
    d.add_argument("--max-frames", type=positive_int, default=None, help="evaluate only the first N frames of each sequence")
    d.add_argument("--linear-baseline", action="store_true",
                   help="also fit and evaluate the pose-space linear references on the training split (and a spec "
                        "groom's extra_data folders): on the current pose, and on it plus the head's recent motion; "
                        "it holds the training data in memory")
    d.add_argument("--linear-motion-history", type=int, default=16, metavar="K",
                   help="frames of head motion the second linear reference sees (default 16)")
    d.add_argument("--command-note", default=None, help=argparse.SUPPRESS)
    _common(d)
    d.set_defaults(func=cmd_eval_deformation)
    from ..eval.appearance import add_eval_parser as _add_eval_appearance  # Stage II: dgh eval appearance

    _add_eval_appearance(_EVAL_SUB)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dgh_avatar.train.cli", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    register(sub)
    a = p.parse_args(argv)
    if not hasattr(a, "func"):
        p.print_help()
        return 2
    try:
        return int(a.func(a) or 0)
    except KeyboardInterrupt as e:  # Ctrl-C / SIGTERM: the training loops saved their checkpoint
        from .loop import interrupt_exit

        return interrupt_exit(a, e)


if __name__ == "__main__":
    sys.exit(main())
