"""Pieces shared by the training loops (Stage I and Stage II)."""
from __future__ import annotations

import contextlib
import signal
import threading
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


@contextlib.contextmanager
def sigterm_as_interrupt():
    """Within the block, SIGTERM raises KeyboardInterrupt, so that the training loops' Ctrl-C path
    (save a checkpoint, then stop) also serves ``kill`` and job schedulers; background jobs started
    from a script ignore SIGINT, so SIGTERM is their way to stop a run without losing steps.
    Outside the main thread it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


@contextlib.contextmanager
def saved_on_interrupt(save: Callable[[], None], bar=None):
    """The training loop's body: on Ctrl-C or SIGTERM call ``save()`` (a checkpoint of the current
    step), close the progress ``bar`` and stop with KeyboardInterrupt, so that no step is lost."""
    try:
        with sigterm_as_interrupt():
            yield
    except KeyboardInterrupt:
        save()
        if bar is not None:
            bar.close()
        raise
