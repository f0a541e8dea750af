"""Configurations of the Stage I models (coarse and fine), with the presets ``toy``, ``cpu`` and ``paper``.

Convention:
    One dataclass per stage (:class:`CoarseConfig`, :class:`FineConfig`), plain values only, so that
    ``to_dict()`` can be stored inside every checkpoint and loaded with ``torch.load(weights_only=True)``.
    Fields are split into *architecture* fields (they decide the parameter shapes and the meaning of
    the inputs; a checkpoint can only be loaded into a model with the same ones) and *training*
    fields (learning rate, steps, batch sizes; they may change on resume, e.g. to train longer).

    Presets (DESIGN.md section 4):

    ========  =======  ========  ==========================  ========  ===================================
    preset    volume   features  MLP hidden widths           PE freqs  points per step
    ========  =======  ========  ==========================  ========  ===================================
    toy       32^3     16^3      64, 64, 64, 32              6         4096   (tests, seconds)
    cpu       64^3     32^3      256, 256, 128, 64           8         8192 over 2 frames (shipped)
    paper     128^3    128^3     512, 512, 256, 128          10        200000 (the paper's B.1 sizes)
    ========  =======  ========  ==========================  ========  ===================================

    All presets use the paper's U-Net encoder (four blocks F, 2F, 4F, 8F with F = 4, 16 output
    channels). ``toy`` and ``cpu`` leave out the last, full-resolution decoder block and sample the
    feature grid at R/2 (``unet_output_level = 1``): on CPU that block costs about 80% of the U-Net's
    time (oneDNN has no fast path for 3D convolutions with 4-5 input channels), and the exact point
    position still reaches the MLPs through E(p). The ``paper`` preset decodes to full resolution.
    All presets use
    Adam, and the paper's loss weights (lambda_p = 1, lambda_SDF = 0.01). The learning rate is the
    paper's 1e-4 for ``cpu`` and ``paper``; ``toy`` uses 1e-3 so that tests converge in a few hundred
    steps (a documented deviation for the test preset only).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

from ..errors import DGHError

Preset = Literal["toy", "cpu", "paper"]
PRESETS: tuple[str, ...] = ("toy", "cpu", "paper")


class ConfigError(ValueError, DGHError):
    """Unknown preset, unknown or invalid config fields, or a config that does not match a checkpoint."""


@dataclass
class VolumeConfig:
    """The head-centric grid: a fixed world-space cube around the head and all hair positions of the
    training data (grown by ``padding`` times its size on every side), ``resolution`` voxels per axis.
    Distances fed to the U-Nets are clamped to ``truncation_voxels`` voxels and divided by it."""

    resolution: int = 32
    padding: float = 0.05
    truncation_voxels: float = 6.0


@dataclass
class _Stage1Base:
    preset: str = "toy"
    volume: VolumeConfig = field(default_factory=VolumeConfig)
    unet_base: int = 4  # F
    unet_levels: int = 4
    unet_output_level: int = 0  # 0: features at the volume resolution (paper); 1: at R/2 (CPU presets)
    feature_channels: int = 16  # U-Net output channels
    pe_freqs: int = 6  # NeRF frequencies of the position encoding E(p)
    mlp_hidden: tuple[int, ...] = (64, 64, 64, 32)
    mlp_skips: tuple[int, ...] = (2,)  # hidden layers whose input is concatenated with the MLP input
    leaky_slope: float = 0.2
    # training
    lr: float = 1e-3
    # learning-rate decay: constant ``lr`` (the paper) until step ``lr_decay_start``, then exponential
    # to ``lr * lr_final_ratio`` at ``steps`` (train.loop.exponential_lr); ratio 1 = no decay
    lr_final_ratio: float = 1.0
    lr_decay_start: int = 0
    points_per_step: int = 4096
    frames_per_step: int = 1
    steps: int = 300
    log_every: int = 10
    save_every: int = 100
    grad_clip: float = 1.0  # max gradient norm (0 disables)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["kind"] = self.kind  # type: ignore[attr-defined]
        return _lists(d)

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        d = dict(d)
        kind = d.pop("kind", cls.kind)  # type: ignore[attr-defined]
        if kind != cls.kind:  # type: ignore[attr-defined]
            raise ConfigError(f"config is for the {kind!r} stage, expected {cls.kind!r}")  # type: ignore[attr-defined]
        names = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = set(d) - names
        if unknown:
            raise ConfigError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
        vol = d.pop("volume", {})
        vol = vol if isinstance(vol, VolumeConfig) else VolumeConfig(**vol)
        for k in ("mlp_hidden", "mlp_skips"):
            if k in d:
                d[k] = tuple(int(v) for v in d[k])
        cfg = cls(volume=vol, **d)
        cfg.validate()
        return cfg

    def replace(self, **changes):
        vol = changes.pop("volume", None)
        out = dataclasses.replace(self, **changes)
        if vol is not None:
            out.volume = vol if isinstance(vol, VolumeConfig) else dataclasses.replace(self.volume, **vol)
        out.validate()
        return out

    def arch_dict(self) -> dict[str, Any]:
        d = self.to_dict()
        return {k: d[k] for k in self.arch_fields()}

    @classmethod
    def arch_fields(cls) -> tuple[str, ...]:
        return ("kind", "volume", "unet_base", "unet_levels", "unet_output_level", "feature_channels", "pe_freqs", "mlp_hidden",
                "mlp_skips", "leaky_slope") + cls._extra_arch

    kind: ClassVar[str] = ""
    _extra_arch: ClassVar[tuple[str, ...]] = ()

    def validate(self) -> None:
        r = self.volume.resolution
        if not 1 <= self.unet_levels <= 16:  # before 2 ** levels: 1e30 levels would compute for ever
            raise ConfigError(f"unet_levels must be in [1, 16], got {self.unet_levels!r}")
        if r % (2 ** self.unet_levels):
            raise ConfigError(f"volume resolution {r} must be divisible by 2**unet_levels = {2 ** self.unet_levels}")
        if not 0 <= self.unet_output_level < self.unet_levels:
            raise ConfigError(f"unet_output_level must be in [0, {self.unet_levels - 1}]")
        if self.unet_base < 1 or self.feature_channels < 1 or self.pe_freqs < 0:
            raise ConfigError("unet_base and feature_channels must be >= 1, pe_freqs >= 0")
        if not self.mlp_hidden:
            raise ConfigError("mlp_hidden needs at least one hidden layer")
        if any(s <= 0 or s >= len(self.mlp_hidden) for s in self.mlp_skips):
            raise ConfigError(f"mlp_skips {self.mlp_skips} must index hidden layers 1..{len(self.mlp_hidden) - 1}")
        if self.lr <= 0 or self.points_per_step < 1 or self.frames_per_step < 1 or self.steps < 0:
            raise ConfigError("lr, points_per_step and frames_per_step must be positive, steps >= 0")
        if not 0 < self.lr_final_ratio <= 1 or self.lr_decay_start < 0:
            raise ConfigError("lr_final_ratio must be in (0, 1] and lr_decay_start >= 0")
        if self.volume.truncation_voxels <= 0 or self.volume.padding < 0:
            raise ConfigError("volume.truncation_voxels must be > 0 and volume.padding >= 0")


@dataclass
class CoarseConfig(_Stage1Base):
    """Coarse stage: E_hair(rigid hair) ++ E_pose(posed body SDF) -> sampled features, with E(p) and
    the pose H -> MLP M -> displacement of each rigidly transformed hair point."""

    kind: ClassVar[str] = "coarse"
    lambda_point: float = 1.0
    lambda_sdf: float = 0.01  # 0 gives the "trained without the SDF loss" ablation
    # decoder stage (training only; the model is unchanged): with ``feature_pool = N > 0`` the U-Nets
    # are frozen, their feature grids V for N training frames (drawn once from the seed) are computed
    # at the start and kept in memory (float16), and each step trains M alone on
    # ``frames_per_step`` frames of the pool with ``points_per_step / frames_per_step`` points each.
    # Why: a step of joint training sees only 2 poses (every frame costs two U-Net passes), and on
    # this data M's fit is limited by that pose diversity, not by the point count (see
    # dgh_avatar/train/stage1.py, decoder_batch). Memory per pooled frame at the cpu preset: 2 MB of
    # features + 0.5 MB of SDF (from the shapes).
    feature_pool: int = 0
    # head-frame position input (a deviation from the paper's inputs, opt-in): M also gets E(H^-1 p),
    # the point moved back by the inverse head pose, i.e. where it sits with the head at rest. For
    # the rigidly transformed groom that is the canonical position: an identity of the point that
    # E(p) of the posed point gives only through the pose (diagnostic, scripts/mlp_pose_diversity.py
    # --pe canonical: M alone fitted 9% better; in the decoder stage from the shipped coarse
    # weights, 2000 steps, held-out L2 -3% on the straight groom and -0.6% on the ponytail; 4000
    # steps, straight: -4%; README).
    # It stays an implicit function of position, so any groom and strand count still work.
    pe_head_frame: bool = False
    # head-motion input (a deviation from the paper, opt-in): M also gets the head's angular and linear
    # velocity over the last ``motion_history`` frames (:func:`dgh_avatar.models.fine.head_motion`, as
    # the fine stage's option of the same name), so the coarse stage is no longer quasi-static.
    # Why: hair displacement is largely a causal filter of how the head moved; a per-point linear fit
    # on the current pose plus 16 frames of head motion reaches 0.31x rigid L2 on the ponytail where
    # the pose alone reaches 0.61x (dgh_avatar/eval/pose_space.py, README). Unlike the recurrent fine
    # stage it sees no state of its own, so there is nothing to drift.
    motion_history: int = 0

    _extra_arch: ClassVar[tuple[str, ...]] = ("pe_head_frame", "motion_history")

    def validate(self) -> None:
        super().validate()
        if self.lambda_point < 0 or self.lambda_sdf < 0:
            raise ConfigError("loss weights must be >= 0")
        if self.feature_pool < 0:
            raise ConfigError("feature_pool must be >= 0")
        if self.motion_history < 0:
            raise ConfigError(f"motion_history must be >= 0, got {self.motion_history}")


@dataclass
class FineConfig(_Stage1Base):
    """Fine stage: E_hair shared over frames t-2 and t-1, cross-attention in latent space (queries
    from t-2, keys and values from t-1) at the encoder level whose resolution is at most
    ``attention_resolution``, decoded to V_flow; MLP D* on sampled V_flow and E_pose(V_pose^t)
    features, the pose H^t, E(previous flow / flow scale) and E(p) -> flow of each hair point."""

    kind: ClassVar[str] = "fine"
    use_attention: bool = True  # False: the "w/o attention" ablation (only V^{t-1} is encoded)
    attention_resolution: int = 8
    attention_heads: int = 2
    attention_dim: int = 32
    flow_pe_freqs: int = 2
    pose_features: bool = True  # sample E_pose(V_pose^t) for D* (the appendix keeps E_pose in the fine stage)
    # per-point anchor given to D* (a deviation from the paper's input set): the offset from the point
    # at t-1 to the coarse model's prediction at t ("coarse") or to its rigidly attached position at t
    # ("rigid"); "none" gives the paper's literal inputs. flow_base: what D* predicts on top of,
    # "anchor" (default: D* is the correction of the anchor), "zero" (the paper: D* is the flow) or
    # "previous" (D* is the change of flow, an acceleration added to the previous flow).
    anchor: str = "coarse"
    flow_base: str = "anchor"
    # where the t-2 / t-1 states come from at inference (and in training): "own" (the paper: the
    # model's previous outputs, a recurrence) or "coarse" (the coarse model's outputs for the two
    # previous poses, a deviation: no recurrence, so nothing to drift and no exposure bias, but the
    # hair's dynamic state is seen only through the last three poses)
    history: str = "own"
    # head motion given to D* (a deviation: the paper's D* sees the pose H^t only): the head's angular
    # and linear velocity over the last ``motion_history`` frames, in the head frame at t (0 = off)
    motion_history: int = 0
    # training
    input_noise: float = 1.5  # RMS of noise added to the t-1 state, in units of the data's RMS change of flow per frame
    t1_probability: float = 0.1  # share of training samples drawn as the t = 1 case (t-2 := t-1, flow 0)
    # self-rollout training (a deviation from the paper, against exposure bias): a share
    # rollout_probability of the samples takes its t-2 / t-1 states from the model's own recurrence.
    # rollout_length = 1: the t-1 state is one model step from ground-truth t-3, t-2. L > 1: every
    # batch slot keeps a persistent chain of the model's outputs that runs up to L frames before it
    # restarts (at frame 0 as inference does, or from ground truth at a random frame); a chain
    # advances one frame each time it is used, so either way a rollout sample costs one extra
    # no-grad step over all points.
    rollout_probability: float = 0.0
    rollout_length: int = 1

    _extra_arch: ClassVar[tuple[str, ...]] = ("use_attention", "attention_resolution", "attention_heads", "attention_dim", "flow_pe_freqs",
                   "pose_features", "anchor", "flow_base", "history", "motion_history")

    def validate(self) -> None:
        super().validate()
        if self.anchor not in ("none", "rigid", "coarse"):
            raise ConfigError(f"anchor must be 'none', 'rigid' or 'coarse', got {self.anchor!r}")
        if self.flow_base not in ("zero", "previous", "anchor"):
            raise ConfigError(f"flow_base must be 'zero', 'previous' or 'anchor', got {self.flow_base!r}")
        if self.history not in ("own", "coarse"):
            raise ConfigError(f"history must be 'own' or 'coarse', got {self.history!r}")
        if self.history == "coarse" and self.anchor != "coarse":
            raise ConfigError("history='coarse' needs anchor='coarse' (both come from the coarse model)")
        if self.history == "coarse" and self.rollout_probability > 0:
            raise ConfigError("history='coarse' has no recurrence to roll out: set rollout_probability to 0")
        if self.anchor == "none" and self.flow_base == "anchor":
            raise ConfigError("flow_base='anchor' needs an anchor ('coarse' or 'rigid')")
        if self.attention_dim % self.attention_heads:
            raise ConfigError("attention_dim must be divisible by attention_heads")
        if self.input_noise < 0 or not (0 <= self.t1_probability <= 1) or not (0 <= self.rollout_probability <= 1):
            raise ConfigError("input_noise must be >= 0, t1_probability and rollout_probability in [0, 1]")
        if self.motion_history < 0:
            raise ConfigError(f"motion_history must be >= 0, got {self.motion_history}")
        if self.rollout_length < 1:
            raise ConfigError(f"rollout_length must be >= 1, got {self.rollout_length}")

    def attention_level(self) -> int:
        """Encoder level (1-based) where cross-attention runs: the first whose resolution is <= attention_resolution."""
        r = self.volume.resolution
        for lvl in range(1, self.unet_levels + 1):
            if r // 2 ** lvl <= self.attention_resolution:
                return lvl
        return self.unet_levels


def _lists(d):
    if isinstance(d, dict):
        return {k: _lists(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_lists(v) for v in d]
    return d


_PRESET_VALUES: dict[str, dict[str, Any]] = {
    "toy": dict(volume=VolumeConfig(32), unet_output_level=1, pe_freqs=6, mlp_hidden=(64, 64, 64, 32), mlp_skips=(2,), lr=1e-3,
                points_per_step=4096, steps=300, log_every=10, save_every=100),
    "cpu": dict(volume=VolumeConfig(64), unet_output_level=1, pe_freqs=8, mlp_hidden=(256, 256, 128, 64), mlp_skips=(2,), lr=1e-4,
                points_per_step=8192, frames_per_step=2, steps=3000, log_every=25, save_every=250),
    "paper": dict(volume=VolumeConfig(128), pe_freqs=10, mlp_hidden=(512, 512, 256, 128), mlp_skips=(2,), lr=1e-4,
                  points_per_step=200_000, steps=200_000, log_every=100, save_every=2000),
}
_FINE_PRESET_VALUES: dict[str, dict[str, Any]] = {
    "toy": dict(attention_resolution=8, attention_dim=16, attention_heads=2, flow_pe_freqs=2),
    "cpu": dict(attention_resolution=8, attention_dim=32, attention_heads=2, flow_pe_freqs=4),
    "paper": dict(attention_resolution=8, attention_dim=64, attention_heads=4, flow_pe_freqs=10),
}


def preset(name: str, kind: Literal["coarse", "fine"] = "coarse", **overrides):
    """The config of stage ``kind`` for preset ``name`` (``toy``, ``cpu``, ``paper``), with overrides."""
    if name not in _PRESET_VALUES:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    values = dict(_PRESET_VALUES[name])
    values["volume"] = dataclasses.replace(values["volume"])
    if kind == "coarse":
        cls = CoarseConfig
    elif kind == "fine":
        cls = FineConfig
        values.update(_FINE_PRESET_VALUES[name])
    else:
        raise ConfigError(f"unknown stage {kind!r}; expected 'coarse' or 'fine'")
    cfg = cls(preset=name, **values)
    return cfg.replace(**overrides) if overrides else (cfg.validate() or cfg)


def config_from_dict(d: dict[str, Any]):
    kind = d.get("kind")
    if kind == "coarse":
        return CoarseConfig.from_dict(d)
    if kind == "fine":
        return FineConfig.from_dict(d)
    raise ConfigError(f"config has unknown kind {kind!r}")


def check_same_architecture(saved: dict[str, Any], cfg) -> None:
    """Raise :class:`ConfigError` naming every architecture field where ``saved`` (a checkpoint's
    config dict) differs from ``cfg``."""
    want = cfg.arch_dict()
    if saved.get("kind") == cfg.kind:  # fields added since the checkpoint was written take their defaults
        try:
            saved = {**saved, **type(cfg).from_dict(saved).arch_dict()}
        except (ConfigError, TypeError):
            pass
    diffs = [f"{k}: checkpoint {saved.get(k)!r} vs requested {want[k]!r}" for k in want if saved.get(k) != want[k]]
    if diffs:
        raise ConfigError("checkpoint was made with a different model configuration:\n  " + "\n  ".join(diffs))
