"""Pieces shared by the training loops (Stage I and Stage II)."""
from __future__ import annotations

import contextlib
import json
import signal
import threading
from pathlib import Path
from typing import Callable

import torch


def exponential_lr(lr: float, final_ratio: float, step: int, steps: int, start: int = 0) -> float:
    """Learning rate of the step that starts at ``step`` (0-based): ``lr`` before ``start``, then
    exponential to ``lr * final_ratio`` at ``steps`` (Stage II decays from step 0; Stage I is
    constant unless its config sets a ratio below 1, and may start late to decay a continued run)."""
    if step < start or steps <= start:
        return lr
    return lr * final_ratio ** ((step - start) / (steps - start))


def optimizer_step(opt: torch.optim.Optimizer, model: torch.nn.Module, loss: torch.Tensor, grad_clip: float,
                   step: int, metrics: dict) -> None:
    """One Adam step on ``loss``; a non-finite loss stops the run (naming the step and its metrics)
    before it can reach the weights. ``grad_clip`` > 0 clips the global gradient norm."""
    if not torch.isfinite(loss):
        raise FloatingPointError(f"non-finite loss at step {step}: {metrics}")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    opt.step()


def truncate_log(path: Path, step: int) -> None:
    """Cut a metrics JSONL back to its rows of steps ``<= step`` (a resumed run appends the same
    rows an uninterrupted one writes); a line cut by a kill is dropped."""
    path = Path(path)
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                keep.append(line)
        except json.JSONDecodeError:
            continue  # a line cut by a kill
    path.write_text("".join(s + "\n" for s in keep))


def rng_state(np_rng, numpy_as_json: bool = False) -> dict:
    """torch + numpy Generator state as plain values (``weights_only``-loadable). The appearance
    checkpoints store the numpy state as a JSON string (``numpy_as_json=True``), Stage I as a dict;
    :func:`restore_rng` reads both."""
    state = np_rng.bit_generator.state
    return {"torch": torch.get_rng_state(), "numpy": json.dumps(state) if numpy_as_json else state}


def restore_rng(state: dict, np_rng) -> None:
    torch.set_rng_state(state["torch"])
    s = state["numpy"]
    np_rng.bit_generator.state = json.loads(s) if isinstance(s, str) else s


class TrainingStopped(KeyboardInterrupt):
    """A run stopped by Ctrl-C / SIGTERM at a step boundary, after saving its checkpoint."""

    def __init__(self, step: int, checkpoint: str, signum: int) -> None:
        super().__init__(f"stopped at step {step} by signal {signum}; checkpoint {checkpoint} saved")
        self.step, self.checkpoint, self.signum = step, checkpoint, signum


class _StopRequest:
    """Set by the first SIGINT/SIGTERM; ``__call__`` asks whether to stop before the next step."""

    def __init__(self, world: int) -> None:
        self.signum: int | None = None
        self.world = world

    def __call__(self) -> bool:
        flag = self.signum is not None
        if self.world > 1:  # every rank stops at the same step, or the others would wait in all-reduce
            import torch.distributed as dist

            t = torch.tensor([1.0 if flag else 0.0])
            dist.all_reduce(t, op=dist.ReduceOp.MAX)
            flag = bool(t.item() > 0)
            if flag and self.signum is None:
                self.signum = int(signal.SIGTERM)  # another rank was signalled
        return flag


@contextlib.contextmanager
def stop_between_steps(save: Callable[[], int], checkpoint: str, bar=None, world: int = 1):
    """The training loop's body: the first Ctrl-C or SIGTERM asks the loop to stop before its next
    step (``while ... and not stop():``); then ``save()`` writes the checkpoint of the finished
    steps (and returns their count) and :class:`TrainingStopped` is raised. Stopping between steps keeps weights, optimiser,
    RNG and rollout state consistent, so the resumed run continues exactly as an uninterrupted
    one. A second signal stops at once, without saving (the last periodic checkpoint stays).
    Background jobs started from a script ignore SIGINT, so SIGTERM (``kill``, job schedulers)
    is their way to stop. Outside the main thread no handler is installed."""
    import sys

    stop = _StopRequest(world)
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, frame):
        if stop.signum is not None:
            raise KeyboardInterrupt(f"signal {signum} (second): stopped without saving")
        stop.signum = signum
        msg = f"signal {signum}: stopping after this step and saving {checkpoint} (again: stop now, without saving)"
        if bar is not None:
            bar.write(msg, file=sys.stderr)
        else:
            print(msg, file=sys.stderr)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if stop.signum is not None:
        step = save()
        if bar is not None:
            bar.close()
        raise TrainingStopped(step, checkpoint, stop.signum)


def interrupt_exit(args, e: KeyboardInterrupt) -> int:
    """A command line's answer to Ctrl-C / SIGTERM: one line on stderr, exit status 130. ``args``:
    the parsed command line (its ``command`` and, for ``dgh train``, ``stage`` name the command)."""
    import sys

    command = " ".join(["dgh", args.command] + ([args.stage] if getattr(args, "stage", None) else []))

    if isinstance(e, TrainingStopped):
        print(f"\n{command}: stopped at step {e.step}; {e.checkpoint} saved: rerun the same command to continue",
              file=sys.stderr)
    else:
        print(f"\n{command}: interrupted ({str(e) or 'Ctrl-C'})", file=sys.stderr)
    return 130
