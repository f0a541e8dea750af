"""Stage I training losses.

Convention:
    Coarse loss (paper eq. 2 and section 3.3): ``lambda_p * mean ||p_hat - p_gt||^2 + lambda_SDF *
    mean relu(-SDF_body(p_hat))`` with ``p_hat = rigid + M(...)``, lambda_p = 1, lambda_SDF = 0.01,
    metres; the body SDF at ``p_hat`` is the trilinear sample of the posed body volume
    (differentiable). Fine loss: ``mean ||flow_hat - (P^t - P^{t-1})||^2``. Both return the loss and
    a dict of plain floats for the metrics log, with the trivial baselines (rigid groom; zero flow,
    constant velocity, the anchor alone) beside the loss.
"""
from __future__ import annotations

import torch

from ..models.config import CoarseConfig
from ..volume import Grid, gather_features, sample_features


def sdf_at(body_volume: torch.Tensor, grid: Grid, points: torch.Tensor) -> torch.Tensor:
    """Trilinear body SDF of ``body_volume [B, R, R, R]`` at ``points [B, N, 3]`` -> [B, N] (differentiable)."""
    return sample_features(body_volume[:, None], grid, points, padding_mode="border")[..., 0]


def coarse_loss(model, batch: dict, cfg: CoarseConfig, grid: Grid) -> tuple[torch.Tensor, dict[str, float]]:
    disp = model(batch.get("hair"), batch.get("body"), batch["points"], batch["pose"], sampled=batch.get("sampled"),
                 motion=batch.get("motion"))
    p_hat = batch["points"] + disp
    point = (p_hat - batch["gt"]).square().sum(-1).mean()
    if "body_pool" in batch:  # decoder stage: the cached body volumes [N, R, R, R] of the batch's frames
        sdf = gather_features(batch["body_pool"][:, None], batch["frames"], grid, p_hat)[..., 0]
    else:
        sdf = sdf_at(batch["body"], grid, p_hat)
    sdf_pen = torch.relu(-sdf).mean()
    loss = cfg.lambda_point * point + (cfg.lambda_sdf * sdf_pen if cfg.lambda_sdf > 0 else 0.0)
    with torch.no_grad():
        rigid = (batch["points"] - batch["gt"]).square().sum(-1).mean()
        stats = {"loss": loss.item(), "point": point.item(), "sdf": sdf_pen.item(),
                 "penetration": (sdf < 0).float().mean().item(), "rigid_point": rigid.item()}
    return loss, stats


def fine_loss(model, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
    flow = model(batch["hair2"], batch["hair1"], batch["body"], batch["points"], batch["pose"], batch["prev_flow"],
                 batch.get("anchor"), batch.get("motion"))
    loss = (flow - batch["target"]).square().sum(-1).mean()
    with torch.no_grad():
        zero = batch["target"].square().sum(-1).mean()
        const = (batch["prev_flow"] - batch["target"]).square().sum(-1).mean()
        stats = {"loss": loss.item(), "flow": loss.item(), "zero_flow": zero.item(), "constant_velocity": const.item()}
        if batch.get("anchor") is not None:  # "jump to the anchor" (for the coarse anchor: the coarse model alone)
            stats["anchor_only"] = (batch["anchor"] - batch["target"]).square().sum(-1).mean().item()
    return loss, stats
