"""Stage I fine model (paper section 3.1, Alg. 1 lines 11-20; appendix B.1): temporal flow refinement.

Convention:
    Inputs (raw, metres, on the model's head-centric grid): ``hair_prev2``, ``hair_prev1``
    ``[B, R, R, R]`` distance volumes of the hair at frames t-2 and t-1; ``body_sdf [B, R, R, R]``
    the posed body at frame t; ``points [B, N, 3]`` hair points at frame t-1; ``pose [B, 6]`` H^t;
    ``prev_flow [B, N, 3]`` the flow of those points from t-2 to t-1 (zero at t = 1). Output: the
    flow ``[B, N, 3]`` (metres) so that ``P^t = P^{t-1} + flow``.

    E_hair is shared over both frames. Cross-attention runs in latent space at encoder level
    ``cfg.attention_level()`` (the first whose resolution is at most ``cfg.attention_resolution``:
    8^3 = 512 tokens by default, where full attention is cheap): queries from the t-2 encoding,
    keys and values from the t-1 encoding (the appendix's Q, K, V = V^{t-2}, V^{t-1}, V^{t-1}). The
    result is added to the t-1 features of that level (a residual whose output projection starts at
    zero, so training starts from the "w/o attention" model) and the t-1 encoder continues from the
    fused features; decoding with the t-1 skips gives V_flow. With ``use_attention=False`` only
    V^{t-1} is encoded ("Ours w/o atten.").

    Two deviations from the paper's D*, both options of :class:`~dgh_avatar.models.config.FineConfig`
    (``anchor="none", flow_base="zero"`` is the paper's literal model):

    * ``anchor``: D* also gets ``a = A^t - P^{t-1}``, the offset from each point to its anchor at
      frame t, where A^t is the coarse model's prediction for the current pose (``"coarse"``,
      default) or the rigidly attached canonical point (``"rigid"``). It tells every point where the
      pose-driven deformation wants it, a restoring signal that keeps the recurrence from drifting.
    * ``flow_base``: D* predicts the correction of the anchor (``"anchor"``, default: the flow is
      ``a + D*``, i.e. ``P^t = A^t + D*``, the dynamic correction of the pose-driven coarse
      deformation), the change of the previous flow (``"previous"``: an acceleration, as learned
      simulators do), or the flow itself (``"zero"``). The output is still the flow
      ``P^t = P^{t-1} + flow`` supervised by the flow MSE. On toy-scale runs (about 10 training
      sequences, 1000 steps) only ``"anchor"`` kept 60-frame rollouts near the coarse model;
      ``"zero"`` and ``"previous"`` integrate their per-frame errors and drift (see the issue note).
    * ``history`` (a third, opt-in deviation): ``"own"`` (default, the paper) feeds the model's own
      previous outputs back; ``"coarse"`` feeds the coarse model's outputs at the two previous poses
      instead, a non-recurrent model that cannot drift but sees the dynamics only through three poses.

    * ``motion_history`` (opt-in): D* also gets the head's motion over the last K frames,
      :func:`head_motion` ``[B, 6K]`` (angular and linear velocity per frame, in the head frame at
      t, divided by the buffer ``motion_scale``, the training data's RMS angular change per frame).
      The hair's inertia answers to how the head moved, which H^t alone does not tell.

    The recurrence's own drift is handled in training, not here: see the self-rollout chains of
    :mod:`dgh_avatar.train.stage1`. (A pilot on the straight groom: warm-started from the anchor
    model with ``flow_base="previous"``, the chains diverged to ~17 cm RMS within 75 steps; the
    anchor model trained on the chains improved.)
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..volume import Grid
from .coarse import POSE_DIM
from .config import FineConfig
from .encodings import positional_encoding, positional_encoding_dim
from .mlp import GridModule, ImplicitMLP


def frame_rotations(rotvecs: np.ndarray) -> np.ndarray:
    """Head rotation from each frame to the next, ``rotvecs [T, 3]`` -> rotation vectors of
    ``R^{t+1} (R^t)^T`` ``[T-1, 3]`` (world frame, radians per frame)."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(np.asarray(rotvecs, np.float64).reshape(-1, 3))
    return (R[1:] * R[:-1].inv()).as_rotvec()


def head_motion(rotvecs: np.ndarray, translations: np.ndarray, t: int, frames: int) -> np.ndarray:
    """The head's motion before frame ``t`` of a pose sequence (``rotvecs, translations [T, 3]``)
    -> ``[6 * frames]`` float32: for k = 0 .. frames-1 the rotation vector of ``R^{t-k} (R^{t-k-1})^T``
    and the translation change ``T^{t-k} - T^{t-k-1}`` (per frame, no fps), both expressed in the
    head frame at t (``(R^t)^T v``). Frames before the sequence start repeat its first pose (zero
    motion)."""
    from scipy.spatial.transform import Rotation

    idx = np.clip(np.arange(t - frames, t + 1), 0, None)  # frames t-K .. t, clamped at the start
    rv = np.asarray(rotvecs, np.float64)[idx]
    tr = np.asarray(translations, np.float64)[idx]
    w = frame_rotations(rv)  # world frame, oldest first
    v = tr[1:] - tr[:-1]
    Rt = Rotation.from_rotvec(rv[-1]).as_matrix()
    return np.concatenate([w[::-1] @ Rt, v[::-1] @ Rt], 1).reshape(-1).astype(np.float32)  # newest first


def _token_coords(shape: tuple[int, int, int], device, dtype) -> Tensor:
    """Voxel-centre coordinates in [-1, 1] of a [D, H, W] feature grid -> [D*H*W, 3]."""
    axes = [(torch.arange(n, device=device, dtype=dtype) + 0.5) / n * 2 - 1 for n in shape]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


class LatentCrossAttention(nn.Module):
    """Multi-head cross-attention between two feature grids of the same shape.

    query_grid, context_grid: [B, C, D, H, W] -> context_grid + attention output, [B, C, D, H, W].
    Positions enter through a fixed NeRF encoding of the voxel-centre coordinates, projected and
    added to queries and keys (attention itself is permutation invariant)."""

    def __init__(self, channels: int, dim: int = 32, heads: int = 2, pos_freqs: int = 4):
        super().__init__()
        if dim % heads:
            raise ValueError("dim must be divisible by heads")
        self.channels, self.dim, self.heads, self.pos_freqs = channels, dim, heads, pos_freqs
        self.norm_q = nn.LayerNorm(channels)
        self.norm_kv = nn.LayerNorm(channels)
        self.to_q = nn.Linear(channels, dim)
        self.to_k = nn.Linear(channels, dim)
        self.to_v = nn.Linear(channels, dim)
        self.pos = nn.Linear(positional_encoding_dim(3, pos_freqs), dim)
        self.out = nn.Linear(dim, channels)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, query_grid: Tensor, context_grid: Tensor) -> Tensor:
        if query_grid.shape != context_grid.shape:
            raise ValueError(f"query and context grids differ: {list(query_grid.shape)} vs {list(context_grid.shape)}")
        B, C, D, H, W = context_grid.shape
        q_tok = self.norm_q(query_grid.flatten(2).transpose(1, 2))  # [B, N, C]
        kv_tok = self.norm_kv(context_grid.flatten(2).transpose(1, 2))
        pos = self.pos(positional_encoding(_token_coords((D, H, W), q_tok.device, q_tok.dtype), self.pos_freqs))
        q = self.to_q(q_tok) + pos
        k = self.to_k(kv_tok) + pos
        v = self.to_v(kv_tok)

        def heads(x):  # [B, N, dim] -> [B, heads, N, dim/heads]
            return x.view(B, -1, self.heads, self.dim // self.heads).transpose(1, 2)

        a = F.scaled_dot_product_attention(heads(q), heads(k), heads(v))
        a = self.out(a.transpose(1, 2).reshape(B, -1, self.dim))  # [B, N, C]
        return context_grid + a.transpose(1, 2).reshape(B, C, D, H, W)


class FineModel(GridModule):
    def __init__(self, cfg: FineConfig, grid: Grid, flow_scale: float = 0.005, anchor_scale: float = 0.01,
                 output_scale: float | None = None, motion_scale: float = 0.02):
        super().__init__()
        self._init_stage(cfg, grid)
        C = cfg.feature_channels
        self.e_hair = self._encoder(cfg)
        self.e_pose = self._encoder(cfg) if cfg.pose_features else None
        self.attention_level = cfg.attention_level()
        self.attention = (LatentCrossAttention(self.e_hair.level_channels(self.attention_level), cfg.attention_dim,
                                               cfg.attention_heads) if cfg.use_attention else None)
        self.in_dim = (C * (2 if cfg.pose_features else 1) + POSE_DIM + positional_encoding_dim(3, cfg.flow_pe_freqs)
                       + positional_encoding_dim(3, cfg.pe_freqs)
                       + (positional_encoding_dim(3, cfg.flow_pe_freqs) if cfg.anchor != "none" else 0)
                       + 6 * cfg.motion_history)  # last, so init_from can add these inputs to a model without them
        self.mlp = ImplicitMLP(self.in_dim, cfg.mlp_hidden, 3, cfg.mlp_skips, cfg.leaky_slope)
        self.register_buffer("flow_scale", torch.tensor(float(flow_scale)))
        self.register_buffer("anchor_scale", torch.tensor(float(anchor_scale)))
        self.register_buffer("output_scale", torch.tensor(float(flow_scale if output_scale is None else output_scale)))
        if cfg.motion_history:  # only then, so that checkpoints without head motion keep their state dict
            self.register_buffer("motion_scale", torch.tensor(float(motion_scale)))

    def encode(self, hair_prev2: Tensor | None, hair_prev1: Tensor, body_sdf: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """-> (V_flow [B, C, R, R, R], E_pose(V_pose^t) [B, C, R, R, R] or None)."""
        x1 = self.normalize_volume(hair_prev1)
        if self.attention is not None:
            if hair_prev2 is None:
                raise ValueError("the attention model needs the t-2 hair volume (pass the t-1 volume at t = 1)")
            q = self.e_hair.encode(self.normalize_volume(hair_prev2), stop_at=self.attention_level)[-1]
            vflow = self.e_hair(x1, inject=(self.attention_level, lambda _lvl, h: self.attention(q, h)))
        else:
            vflow = self.e_hair(x1)
        vpose = None
        if self.e_pose is not None:
            if body_sdf is None:
                raise ValueError("this fine model samples pose features: body_sdf is required")
            vpose = self.e_pose(self.normalize_volume(body_sdf))
        return vflow, vpose

    def decode_points(self, vflow: Tensor, vpose: Tensor | None, points: Tensor, pose: Tensor, prev_flow: Tensor,
                      anchor: Tensor | None = None, motion: Tensor | None = None) -> Tensor:
        """-> flow [B, N, 3] (metres) for points at t-1; ``anchor [B, N, 3]`` is the offset to the
        anchor position at t (required unless ``cfg.anchor == "none"``); ``motion [B, 6K]`` the
        :func:`head_motion` at t (required when ``cfg.motion_history = K > 0``)."""
        feats = [self.sample(vflow, points)]
        if vpose is not None:
            feats.append(self.sample(vpose, points))
        h = pose[:, None, :].expand(-1, points.shape[1], -1)
        fl = positional_encoding(prev_flow / self.flow_scale, self.cfg.flow_pe_freqs)
        pe = positional_encoding(self.normalized_points(points), self.cfg.pe_freqs)
        parts = feats + [h, fl, pe]
        if self.cfg.anchor != "none":
            if anchor is None:
                raise ValueError(f"this fine model needs the {self.cfg.anchor!r} anchor offsets")
            parts.append(positional_encoding(anchor / self.anchor_scale, self.cfg.flow_pe_freqs))
        if self.cfg.motion_history:
            K = self.cfg.motion_history
            if motion is None or motion.shape[-1] != 6 * K:
                raise ValueError(f"this fine model needs the head motion of the last {K} frames ([B, {6 * K}]), got "
                                 f"{None if motion is None else list(motion.shape)}")
            parts.append((motion / self.motion_scale)[:, None, :].expand(-1, points.shape[1], -1))
        out = self.mlp(torch.cat(parts, -1)) * self.output_scale
        if self.cfg.flow_base == "previous":
            return prev_flow + out
        if self.cfg.flow_base == "anchor":
            return anchor + out
        return out

    def forward(self, hair_prev2: Tensor | None, hair_prev1: Tensor, body_sdf: Tensor | None, points: Tensor,
                pose: Tensor, prev_flow: Tensor, anchor: Tensor | None = None, motion: Tensor | None = None) -> Tensor:
        vflow, vpose = self.encode(hair_prev2, hair_prev1, body_sdf)
        return self.decode_points(vflow, vpose, points, pose, prev_flow, anchor, motion)
