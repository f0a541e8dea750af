"""Stage I coarse model (paper section 3.1, Alg. 1 lines 1-10): pose-driven deformation, time-independent
unless ``cfg.motion_history`` gives M the head's recent motion (an opt-in deviation).

Convention:
    Inputs are raw volumes in metres on the head-centric :class:`~dgh_avatar.volume.Grid` the model
    was built with: ``hair_dist [B, R, R, R]`` = distance to the nearest point of the *rigidly
    transformed* canonical hair, ``body_sdf [B, R, R, R]`` = signed distance to the posed body
    (negative inside); ``points [B, N, 3]`` = rigidly transformed canonical hair points (world,
    metres); ``pose [B, 6]`` = H (axis-angle, translation) about the head pivot (``head_pivot``,
    the training data's, kept in the checkpoint's meta; only read when ``cfg.pe_head_frame``);
    ``motion [B, 6K]`` = :func:`~dgh_avatar.models.fine.head_motion` at this frame, required when
    ``cfg.motion_history = K > 0`` (scaled inside by the buffer ``motion_scale``, the training data's
    RMS angular change per frame). The output is the displacement ``[B, N, 3]`` (metres) so that the
    deformed hair is ``points + displacement``.

    ``V = cat(E_pose(V_pose), E_hair(V_hair))`` is computed once per frame (:meth:`encode`);
    :meth:`decode_points` then runs M on any number of points (chunk them for large grooms), which
    is what makes the model work for any strand count.
"""
from __future__ import annotations

import torch
from torch import Tensor

from ..rotation import axis_angle_to_matrix
from ..volume import Grid
from .config import CoarseConfig
from .encodings import positional_encoding, positional_encoding_dim
from .mlp import GridModule, ImplicitMLP

POSE_DIM = 6


class CoarseModel(GridModule):
    def __init__(self, cfg: CoarseConfig, grid: Grid, displacement_scale: float = 0.01,
                 head_pivot: tuple[float, float, float] = (0.0, 0.0, 0.0), motion_scale: float = 0.02):
        super().__init__()
        self._init_stage(cfg, grid)
        C = cfg.feature_channels
        self.e_hair = self._encoder(cfg)
        self.e_pose = self._encoder(cfg)
        pe_dim = positional_encoding_dim(3, cfg.pe_freqs)
        # E(H^-1 p) and the head motion come last, so that init_from can add them to a model without
        # them (zero columns)
        self.in_dim = 2 * C + pe_dim + POSE_DIM + (pe_dim if cfg.pe_head_frame else 0) + 6 * cfg.motion_history
        self.mlp = ImplicitMLP(self.in_dim, cfg.mlp_hidden, 3, cfg.mlp_skips, cfg.leaky_slope)
        # network outputs are in units of a data scale (RMS displacement of the training data)
        self.register_buffer("displacement_scale", torch.tensor(float(displacement_scale)))
        # not a buffer: the checkpoint's meta already holds the data's pivot (build_model passes it)
        self.head_pivot = torch.tensor([float(v) for v in head_pivot], dtype=torch.float64)
        if cfg.motion_history:  # only then, so that checkpoints without head motion keep their state dict
            self.register_buffer("motion_scale", torch.tensor(float(motion_scale)))

    def head_frame_points(self, points: Tensor, pose: Tensor, pivot: Tensor | None = None) -> Tensor:
        """``H^-1 p``: world ``points [B, N, 3]`` moved back by the head pose ``pose [B, 6]``
        (the inverse of :meth:`dgh_avatar.motion.HeadPose.apply`, ``R (x - pivot) + pivot + t``)
        about ``pivot [3]`` (default: the training data's, ``head_pivot``)."""
        R = axis_angle_to_matrix(pose[:, :3].to(points.dtype))  # [B, 3, 3]
        c = (self.head_pivot if pivot is None else torch.as_tensor(pivot)).to(points.device, points.dtype)
        # row vectors: (R^T (p - c - t))^T = (p - c - t) R
        return torch.einsum("bni,bij->bnj", points - c - pose[:, None, 3:].to(points.dtype), R) + c

    def encode(self, hair_dist: Tensor, body_sdf: Tensor) -> Tensor:
        """-> feature grid V [B, 2C, R, R, R]."""
        return torch.cat([self.e_pose(self.normalize_volume(body_sdf)), self.e_hair(self.normalize_volume(hair_dist))], 1)

    def decode_points(self, features: Tensor | None, points: Tensor, pose: Tensor, sampled: Tensor | None = None,
                      pivot: Tensor | None = None, motion: Tensor | None = None) -> Tensor:
        """features [B, 2C, R, R, R], points [B, N, 3], pose [B, 6] -> displacement [B, N, 3].
        ``sampled [B, N, 2C]``: the features already sampled at ``points`` (then ``features`` is not used).
        ``pivot [3]``: the head pivot of ``pose`` when it is not the training data's (only read with
        ``cfg.pe_head_frame``). ``motion [B, 6K]``: the head motion (required when ``cfg.motion_history``)."""
        v = self.sample(features, points) if sampled is None else sampled
        pe = positional_encoding(self.normalized_points(points), self.cfg.pe_freqs)
        h = pose[:, None, :].expand(-1, points.shape[1], -1)
        parts = [v, pe, h]
        if self.cfg.pe_head_frame:
            parts.append(positional_encoding(self.normalized_points(self.head_frame_points(points, pose, pivot)), self.cfg.pe_freqs))
        if self.cfg.motion_history:
            K = self.cfg.motion_history
            if motion is None or motion.shape[-1] != 6 * K or motion.shape[0] != points.shape[0]:
                raise ValueError(f"this coarse model needs the head motion of the last {K} frames ([B, {6 * K}]), got "
                                 f"{None if motion is None else list(motion.shape)}")
            parts.append((motion.to(points.dtype) / self.motion_scale)[:, None, :].expand(-1, points.shape[1], -1))
        return self.mlp(torch.cat(parts, -1)) * self.displacement_scale

    def forward(self, hair_dist: Tensor | None, body_sdf: Tensor | None, points: Tensor, pose: Tensor,
                sampled: Tensor | None = None, motion: Tensor | None = None) -> Tensor:
        """Displacement of ``points``; ``sampled``: V already sampled at the points (then the volumes
        are not used; the decoder stage, with frozen encoders and cached features, calls it this way
        so that DistributedDataParallel sees the call)."""
        features = self.encode(hair_dist, body_sdf) if sampled is None else None
        return self.decode_points(features, points, pose, sampled, motion=motion)
