"""``dgh eval deformation|appearance|dynamics``: the paper's tables and the dynamics table as JSON + Markdown (+ plots)."""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from ._args import add_run_options, add_stage1_data_args, positive_int, print_help_and_fail
from .train import APPEARANCE_METHODS


def register(sub) -> None:
    e = sub.add_parser("eval", help="evaluations: the paper's tables as JSON + Markdown (+ plots)",
                       description="Evaluate trained models on held-out data.")
    whats = e.add_subparsers(dest="eval_command", metavar="WHAT")
    e.set_defaults(func=print_help_and_fail(e))
    d = whats.add_parser("deformation", help="Stage I: L2, Chamfer, flow error, penetration (paper Tables 2, 3, Fig. 6)",
                         description="Evaluate rigid, coarse, full, no_attention, no_sdf (and xpbd) on held-out sequences.")
    add_stage1_data_args(d)
    d.add_argument("--split", default="test", help="dataset split (default test)")
    d.add_argument("--name", help="groom name in the report (default: the dataset's)")
    d.add_argument("--coarse", metavar="CKPT", help="Stage I coarse checkpoint (dgh train coarse)")
    d.add_argument("--fine", metavar="CKPT", help="Stage I fine checkpoint (dgh train fine; default: no full model)")
    d.add_argument("--coarse-no-sdf", metavar="CKPT", help="coarse checkpoint trained with --no-sdf (ablation; optional)")
    d.add_argument("--fine-no-attention", metavar="CKPT", help="fine checkpoint trained with --no-attention (ablation; optional)")
    d.add_argument("--fine-no-sdf", metavar="CKPT", help="fine checkpoint on the --no-sdf coarse model (ablation; optional)")
    d.add_argument("--spec", metavar="JSON", help='several grooms: {"grooms": {NAME: {"data": DIR, "coarse": ..., "fine": ...}}}')
    d.add_argument("--out", default="out/eval", metavar="DIR", help="where deformation.md / .json / _flow.png go (default out/eval)")
    d.add_argument("--chamfer-every", type=positive_int, default=5, help="Chamfer on every N-th frame (default 5)")
    d.add_argument("--max-sequences", type=positive_int, default=None, help="evaluate only the first N test sequences (default: all)")
    d.add_argument("--max-frames", type=positive_int, default=None, help="evaluate only the first N frames of each sequence (default: all)")
    d.add_argument("--linear-baseline", action="store_true",
                   help="also fit and evaluate the pose-space linear references on the training split (and a spec "
                        "groom's extra_data folders): on the current pose, and on it plus the head's recent motion; "
                        "it holds the training data in memory")
    d.add_argument("--linear-motion-history", type=int, default=16, metavar="K",
                   help="frames of head motion the second linear reference sees (default 16)")
    d.add_argument("--command-note", default=None, help=argparse.SUPPRESS)
    add_run_options(d)
    d.set_defaults(func=run_deformation, announce=True)  # announce: cli.main prints a stage line before torch loads

    p = whats.add_parser("appearance", help="Stage II: PSNR / SSIM / LPIPS on unseen motion and views (Tables 1 and 3)",
                         description="Evaluate appearance checkpoints on an appearance dataset's test split.")
    p.add_argument("--data", metavar="DIR", help="appearance dataset (dgh dataset appearance)")
    p.add_argument("--name", default=None, help="groom name in the report (default: the dataset folder's name)")
    for m in APPEARANCE_METHODS:
        p.add_argument(f"--{m.replace('_', '-')}", dest=m, metavar="CKPT", help=f"{m} checkpoint (dgh train appearance --method {m})")
    p.add_argument("--spec", metavar="JSON", help='several grooms: {"grooms": {NAME: {"data": DIR, "checkpoints": {METHOD: CKPT}}}}')
    p.add_argument("--split", default="test", choices=["test", "train"], help="dataset split (default test)")
    p.add_argument("--max-images", type=positive_int, default=None, help="evaluate only N evenly spaced images (default: all)")
    p.add_argument("--out", default="out/eval", metavar="DIR", help="appearance.md / .json / _strip.png (default out/eval)")
    p.add_argument("--json", metavar="FILE", help="JSON path (default OUT/appearance.json)")
    p.add_argument("--seed", type=int, default=0, help="random seed, for the common interface: evaluation draws no random numbers (default 0)")
    p.add_argument("--threads", type=positive_int, default=None, help="torch / numba threads (default: all cores)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--command-note", default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=run_appearance, announce=True)

    y = whats.add_parser("dynamics", help="tip overshoot and settling time after the head stops (XPBD vs rigid, coarse, full)",
                         description="For the nod_stop, shake_stop and slow_turn motions: overshoot (mm) and settling "
                                     "time (s) of the 20 farthest-reaching tips in the head frame, and L2 to XPBD, for "
                                     "the default simulator, rigid hair and the shipped (or given) Stage I models. "
                                     "Definitions: dgh_avatar/eval/dynamics.py.")
    y.add_argument("--json", default="out/eval/dynamics.json", metavar="FILE",
                   help="report path; dynamics.md and one dynamics_MOTION.png per motion go beside it (default out/eval/dynamics.json)")
    y.add_argument("--grooms", default=None, metavar="LIST",
                   help="comma-separated shipped groom styles (default: every style with a shipped checkpoint)")
    y.add_argument("--motions", default=",".join(DYN_MOTIONS), metavar="LIST",
                   help=f"comma-separated motions (default {','.join(DYN_MOTIONS)})")
    y.add_argument("--methods", default=",".join(DYN_METHODS), metavar="LIST",
                   help=f"comma-separated methods (default {','.join(DYN_METHODS)})")
    y.add_argument("--seed", type=int, default=0, help="random seed, for the common interface: the motions and the simulator draw no random numbers (default 0)")
    y.add_argument("--threads", type=positive_int, default=None, help="torch / numba threads (default: all cores)")
    y.add_argument("--quiet", action="store_true", help="no progress bar")
    y.set_defaults(func=run_dynamics, announce=True)


# spelled out so that `dgh --help` does not import the evaluation (tests/test_eval_dynamics.py checks them)
DYN_MOTIONS = ("nod_stop", "shake_stop", "slow_turn")
DYN_METHODS = ("xpbd", "rigid", "coarse", "full")


def announce_reports(command: str, out, write) -> None:
    """Write the reports once into a temporary folder (``write(folder)``), then announce their exact
    sizes and the measured time before they are written to ``out``."""
    import tempfile
    import time

    from ..announce import announce

    with tempfile.TemporaryDirectory(prefix="dgh-estimate-") as tmp:
        t0 = time.perf_counter()
        write(Path(tmp))
        seconds = time.perf_counter() - t0
        files = sorted(f for f in Path(tmp).rglob("*") if f.is_file())
        sizes = {f.name: f.stat().st_size for f in files}
    announce(command, out, sum(sizes.values()), exact=True, detail=", ".join(sizes), units=1, unit="set of reports",
             unit_seconds=seconds, measured="written once into a temporary folder")


def run_dynamics(a) -> int:
    from ..progress import Stage

    with Stage("dgh eval dynamics", "loading the evaluation"):
        from ..eval.dynamics import dynamics_report, markdown_table, write_dynamics_report
        from ..pretrained import available

    def _list(text, allowed, what):
        items = [x.strip() for x in text.split(",") if x.strip()]
        bad = [x for x in items if x not in allowed]
        if bad or not items:
            print(f"dgh eval dynamics: unknown {what} {bad or text!r}; choose from {','.join(allowed)}", file=sys.stderr)
            return None
        return items

    have = list(available())
    grooms = _list(a.grooms, have, "grooms") if a.grooms else have
    motions = _list(a.motions, list(DYN_MOTIONS), "motions")
    methods = _list(a.methods, list(DYN_METHODS), "methods")
    if not grooms or motions is None or methods is None:
        if not have:
            print("dgh eval dynamics: no shipped Stage I checkpoints found", file=sys.stderr)
        return 2
    if a.threads:
        import numba
        import torch

        torch.set_num_threads(a.threads)
        numba.set_num_threads(min(a.threads, numba.config.NUMBA_NUM_THREADS))
    from ..announce import say

    say(f"dgh eval dynamics: {len(grooms)} groom(s) x {len(motions)} motion(s) x {len(methods)} method(s) (the bar "
        f"shows the rate; the reports' size follows before they are written) ...")
    report = dynamics_report(grooms, motions, methods, progress=not a.quiet)
    report["command"] = "dgh " + " ".join(shlex.quote(x) for x in sys.argv[1:])
    announce_reports("dgh eval dynamics", Path(a.json).parent,
                     lambda d: write_dynamics_report(report, d / Path(a.json).name))
    paths = write_dynamics_report(report, a.json)
    print(markdown_table(report), end="")
    print(f"wrote {', '.join(paths.values())}")
    return 0


def _linear_train_data(a, spec: str, extra: list[str]):
    """The training sequences the ``linear`` / ``linear_motion`` references are fitted to (``--linear-baseline``), else None."""
    from ._inputs import stage1_train_split

    return stage1_train_split(a, spec, extra) if a.linear_baseline else None


def run_deformation(a) -> int:
    from ..progress import Stage

    with Stage("dgh eval deformation", "loading the evaluation"):
        from ..eval.deformation import Checkpoints, evaluate_deformation, write_reports
        from ..threads import set_threads
        from ._inputs import stage1_data

    set_threads(a.threads)
    if a.linear_motion_history < 1:
        print(f"dgh eval deformation: --linear-motion-history must be >= 1, got {a.linear_motion_history}", file=sys.stderr)
        return 2
    runs = {}
    if a.spec:
        spec = json.loads(Path(a.spec).read_text())
        for name, s in spec["grooms"].items():
            test = stage1_data(s["data"], s.get("split", "test"), a.seed, a.test_sequences, s.get("limit"), a.style)
            train = _linear_train_data(a, s["data"], list(s.get("extra_data", [])))
            runs[name] = (test, Checkpoints(**{k: s.get(k) for k in ("coarse", "fine", "coarse_no_sdf", "fine_no_attention", "fine_no_sdf")}),
                          train)
    else:
        if not a.data or not a.coarse:
            print("dgh eval deformation: give --data and --coarse (and --fine ...), or --spec FILE", file=sys.stderr)
            return 2
        test = stage1_data(a.data, a.split, a.seed, a.test_sequences, a.limit_sequences, a.style)
        runs[a.name or test.name] = (test, Checkpoints(a.coarse, a.fine, a.coarse_no_sdf, a.fine_no_attention, a.fine_no_sdf),
                                     _linear_train_data(a, a.data, []))
    from ..announce import say

    n_seq = sum(len(r[0].sequences) if a.max_sequences is None else min(a.max_sequences, len(r[0].sequences))
                for r in runs.values())
    say(f"dgh eval deformation: evaluating {n_seq} held-out sequence(s) per method (the bar shows the rate; the "
        f"reports' size follows before they are written) ...")
    report = evaluate_deformation(runs, chamfer_every=a.chamfer_every, max_sequences=a.max_sequences,
                                  max_frames=a.max_frames, progress=not a.quiet,
                                  linear_motion_history=a.linear_motion_history)
    command = "dgh " + " ".join(shlex.quote(x) for x in sys.argv[1:]) if sys.argv and sys.argv[0].endswith("dgh") else None
    announce_reports("dgh eval deformation", a.out,
                     lambda d: write_reports(report, d, command=command or a.command_note))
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


def run_appearance(a) -> int:
    from ..progress import Stage

    with Stage("dgh eval appearance", "loading the evaluation"):
        from ..eval.appearance import _fmt, evaluate_appearance, write_reports
        from ..threads import set_threads

    set_threads(a.threads)
    if a.spec:
        spec = json.loads(Path(a.spec).read_text())
        runs = spec["grooms"]
    else:
        if not a.data or not a.full:
            print("dgh eval appearance: give --data and --full (and --gs3d ...), or --spec FILE", file=sys.stderr)
            return 2
        cks = {m: getattr(a, m) for m in APPEARANCE_METHODS if getattr(a, m)}
        runs = {a.name or Path(a.data).resolve().name: {"data": a.data, "checkpoints": cks}}
    from ..announce import say

    say(f"dgh eval appearance: evaluating {len(runs)} groom(s) on the {a.split} split (the bar shows the rate; the "
        f"reports' size follows before they are written) ...")
    try:
        report, strips = evaluate_appearance(runs, a.split, a.max_images, progress=not a.quiet)
    except ValueError as e:
        print(f"dgh eval appearance: {e}", file=sys.stderr)
        return 2
    command = a.command_note or ("dgh " + " ".join(shlex.quote(x) for x in sys.argv[1:]))
    announce_reports("dgh eval appearance", a.out, lambda d: write_reports(dict(report), strips, d, command=command))
    paths = write_reports(report, strips, a.out, command=command, json_path=a.json)
    for k, v in report["methods"].items():
        print(f"{k:17s} PSNR {_fmt(v['psnr'])}  SSIM {_fmt(v['ssim'], 4)}  LPIPS {_fmt(v['lpips'], 4)}  PSNR(mask) {_fmt(v['psnr_mask'])}")
    if not report["lpips_available"]:
        print("LPIPS unavailable (no AlexNet / LPIPS weights in the torch hub cache)")
    print("wrote " + ", ".join(paths.values()))
    return 0
