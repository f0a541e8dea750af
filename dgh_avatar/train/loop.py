"""Pieces shared by the training loops (Stage I and Stage II)."""
from __future__ import annotations

import torch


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
