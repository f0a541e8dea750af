"""One training stage of a ``dgh fit`` folder as a torchrun worker (``dgh fit --nproc N``).

``dgh fit`` starts ``python -m torch.distributed.run --standalone --nproc_per_node=N -m
dgh_avatar.fit_worker DIR STAGE`` for the coarse and fine stages. Every worker rebuilds the
:class:`~dgh_avatar.fit.FitRun` from ``DIR/work/plan.json`` (the same config, so the same
fingerprint and paths) and runs the stage's function; the trainer wraps the model in
DistributedDataParallel over gloo (:mod:`dgh_avatar.train.distributed`) and rank 0 writes the
checkpoint. Rank 0 then writes the stage's marker info to ``DIR/work/<stage>.worker.json``
(atomically) for the parent, which writes the done-marker. A worker killed mid-stage leaves the
trainer's last checkpoint, which the rerun continues from.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

DISTRIBUTED_STAGES = ("coarse", "fine")


def worker_result_path(work: Path, stage: str) -> Path:
    return Path(work) / f"{stage}.worker.json"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dgh_avatar.fit_worker",
                                description="one training stage of a dgh fit folder (started by dgh fit --nproc N)")
    p.add_argument("out", help="the dgh fit folder (its work/plan.json holds the config)")
    p.add_argument("stage", choices=DISTRIBUTED_STAGES, help="the stage to run")
    p.add_argument("--stop-after", type=int, default=None,
                   help="stop after this many optimiser steps, as a kill would (tests; default: run to the end)")
    a = p.parse_args(argv)

    from .fit import FitConfig, FitError, FitRun
    from .fit_stages import STAGE_FUNCTIONS
    from .io_utils import write_json

    rank = int(os.environ.get("RANK", "0"))
    plan = Path(a.out) / "work" / "plan.json"
    try:
        conf = json.loads(plan.read_text())["config"]
    except (OSError, ValueError, KeyError) as e:
        print(f"dgh fit worker: {plan}: unreadable plan ({e})", file=sys.stderr)
        return 2
    if conf.get("pivot") is not None:
        conf["pivot"] = tuple(conf["pivot"])
    cfg = FitConfig(**conf)
    run = FitRun(cfg, message=print if rank == 0 else (lambda _s: None), progress=False)
    saved = json.loads(plan.read_text()).get("fingerprint")
    if saved != run.fingerprint:
        raise FitError(f"{plan}: the plan's fingerprint does not match its config (inputs changed since the plan)")
    kw = {} if a.stop_after is None else {"stop_after": a.stop_after}
    info = STAGE_FUNCTIONS[a.stage](run, **kw)
    if rank == 0:
        write_json(worker_result_path(run.work, a.stage), {"stage": a.stage, "info": info})
    sys.stdout.flush()
    sys.stderr.flush()
    # leave without the interpreter's teardown (see commands/train._exit_distributed_worker: a gloo
    # rank can abort at exit after everything was written, and torchrun would call the run failed)
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        os._exit(0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
