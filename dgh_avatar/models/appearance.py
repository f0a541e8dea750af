"""Stage II: the dynamic hair appearance model D (paper section 3.2, appendix B.2) and its baselines.

Convention:
    Input of every model: the hair strands of one frame ``points [S, V, 3]`` (world metres, the
    same frame as the training strands) and a camera centre ``view_origin [3]``. Output: one
    cylindrical Gaussian per segment, strand-major (Gaussian ``s * (V - 1) + i`` is segment ``i``
    of strand ``s``), with the geometry rule of :mod:`dgh_avatar.strand_gaussians` (mean at the
    midpoint, local x along the tangent, ``scale_x = length_factor * rule(length)``,
    ``scale_y = scale_z = radius``) and SH degree 3 colour in the world frame.

    Hair volume: ``V_hair^t`` is the unsigned distance from each voxel centre of a **fixed
    world-space cube** (chosen from all training frames, grown by ``volume_padding``; stored in the
    model as buffers) to the nearest hair vertex of frame ``t`` (:func:`hair_distance_volume`),
    clamped at ``truncation_voxels`` voxels and scaled to [-1, 1]. The grid does not follow the
    head: motion shows as the hair moving through it. ``E_hair`` (a :class:`UNet3D`, trained with
    D) encodes it; its features are sampled trilinearly at each Gaussian mean.

    D's input per Gaussian: ``[E_hair(V)(p), E(p_norm), E(t), E(d)]`` where ``p_norm`` is the
    mean in grid-normalised [-1, 1] coordinates, ``t`` the unit segment tangent and ``d`` the
    unit view direction from the camera centre to the mean (NeRF encodings, with the input).
    With ``pe_root > 0`` (the ``cpu`` preset; not in the paper, 0 for ``paper`` and ``toy``)
    ``E(r_norm)`` is appended: ``r`` is the **canonical root** of the Gaussian's strand (its
    root in the head frame, i.e. at the identity head pose; roots are pinned to the scalp, so
    this is the same in every frame), grid-normalised like ``p``. It tells D *which* strand a
    Gaussian belongs to, so per-strand colour (which every real groom and the ground-truth
    renderer have) can be learned as a smooth function on the scalp, while everything that
    moves still comes from the volume feature, tangent and view inputs. The caller passes
    ``roots [S, 3]``; :meth:`HairAppearance.gaussians` derives them from the head pose.
    Output (``(K + ... )``): 48 SH coefficients (16 per channel), the length scale factor (squashed
    into ``[min_length_factor, max_length_factor]``) and the opacity (a sigmoid); 50 numbers, the
    paper's last layer. The ``paper`` preset has the paper's widths [169, 256, 256, 256, 128, 50]
    (16 features + E(p) with 10 frequencies + E(t), E(d) with 7).

    Curvature blending (the paper's equations): for strand segments ``i = 0..V-2`` with tangents
    ``t_i``, ``kappa_i = |t_i - t_{i-1}|`` (``kappa_0 = 0``), ``w_i = kappa_i / (max_i kappa_i +
    eps)`` per strand, then ``SH_i <- (1 - w_i) SH_i + w_i SH_{i-1}`` and the same for the
    *activated* opacity, both from the unblended values of the neighbours. The weights depend only
    on the geometry; gradients of the loss reach D through both blended terms.
    ``blend_scale`` (not in the paper; 1 = the paper) multiplies every ``w_i``: the paper's weight
    reaches 1 at each strand's sharpest joint, where the segment then shows its predecessor's values
    instead of a mix; 0.5 caps the mix at an even average.

    Methods (:data:`METHODS`):
    ``full`` (the paper), ``no_blend`` (no curvature blending), ``no_tangent_blend`` (no E(t) input
    and no blending), and two per-Gaussian baselines trained on the canonical (first training)
    frame and propagated to other frames by the tracked strands (same Gaussian index = same
    segment; SH rotated by each segment's rotation from the canonical frame):
    ``gs3d`` (3DGS-style: free SH and three free log scales per Gaussian, fixed opacity, mean at the
    segment midpoint, orientation from the tangent) and ``haircut`` (Gaussian-Haircut-style:
    per-Gaussian SH and opacity, scale_x tied to the segment length by a per-Gaussian factor).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from ..errors import DGHError
from ..sh import C0
from ..strand_gaussians import segment_frames, segment_scale, tangent_rotations
from ..volume import Grid
from .encodings import positional_encoding, positional_encoding_dim

Method = Literal["full", "no_blend", "no_tangent_blend", "gs3d", "haircut"]
METHODS: tuple[str, ...] = ("full", "no_blend", "no_tangent_blend", "gs3d", "haircut")
NEURAL_METHODS: tuple[str, ...] = ("full", "no_blend", "no_tangent_blend")
SH_DEGREE = 3
NUM_SH = (SH_DEGREE + 1) ** 2  # 16 per channel
OUT_DIM = 3 * NUM_SH + 2  # 50: SH, length factor, opacity
BLEND_EPS = 1e-6


class AppearanceConfigError(ValueError, DGHError):
    """Unknown preset or method, invalid fields, or a config that does not match a checkpoint."""


@dataclass
class AppearanceModelConfig:
    """Stage II model and training settings (plain values: stored inside every checkpoint).

    ========  =======  ==============  =================  ============================  =====
    preset    volume   U-Net levels    PE p / t / d / r   D widths                      lr
    ========  =======  ==============  =================  ============================  =====
    toy       16^3     2 (feat. 8^3)   4 / 2 / 2 / -      in, 32, 32, 50                3e-3
    cpu       32^3     3 (feat. 16^3)  6 / 4 / 4 / 8      160, 128, 128, 128, 50        3e-3
    paper     128^3    4 (full res.)   10 / 7 / 7 / -     169, 256, 256, 256, 128, 50   1e-4
    ========  =======  ==============  =================  ============================  =====

    (``r``: the canonical-root input, ``pe_root``. The shipped ``cpu`` checkpoints made before it
    existed were 109, 64, 64, 64, 50 without roots; their configs still load.)

    ``toy`` and ``cpu`` use a higher learning rate than the paper's 1e-4 (and an exponential decay
    to ``lr_final_ratio`` of it) because they train for minutes, not 26 hours: a documented
    deviation. Per-Gaussian baselines use ``lr_per_gaussian`` (3DGS uses 2.5e-3 for colour).
    """

    preset: str = "toy"
    method: str = "full"
    # architecture
    volume_resolution: int = 16
    volume_padding: float = 0.05
    truncation_voxels: float = 4.0
    unet_base: int = 4
    unet_levels: int = 2
    unet_output_level: int = 1
    feature_channels: int = 16
    pe_pos: int = 4
    pe_tangent: int = 2
    pe_view: int = 2
    pe_root: int = 0  # frequencies of E(canonical strand root); 0 = no root input (the paper)
    mlp_hidden: tuple[int, ...] = (32, 32)
    mlp_skips: tuple[int, ...] = ()
    leaky_slope: float = 0.2
    radius: float = 2.5e-4  # fixed strand radius (scale_y = scale_z), metres
    length_rule: str = "half"
    min_length_factor: float = 0.25
    max_length_factor: float = 2.0
    init_opacity: float = 0.9  # also the fixed opacity of gs3d
    # scales the paper's blending weights (``full`` only): 1 is the paper; 0.5 caps the mix at an even
    # average of a segment and its predecessor, where the paper's w -> 1 copies the predecessor
    blend_scale: float = 1.0
    # training
    lr: float = 3e-3
    lr_per_gaussian: float = 5e-3
    lr_final_ratio: float = 0.1
    lr_decay_start: int = 0  # the decay runs from this step to the last (a continued run: a second cycle)
    steps: int = 60
    lambda_l1: float = 1.0
    lambda_ssim: float = 0.1
    lambda_lpips: float = 0.1
    grad_clip: float = 1.0
    log_every: int = 10
    save_every: int = 50
    sample_every: int = 50

    ARCH_FIELDS = ("method", "volume_resolution", "volume_padding", "truncation_voxels", "unet_base", "unet_levels",
                   "unet_output_level", "feature_channels", "pe_pos", "pe_tangent", "pe_view", "pe_root", "mlp_hidden",
                   "mlp_skips", "leaky_slope", "radius", "length_rule", "min_length_factor", "max_length_factor",
                   "init_opacity", "blend_scale")

    def __post_init__(self) -> None:
        self.mlp_hidden = tuple(int(v) for v in self.mlp_hidden)
        self.mlp_skips = tuple(int(v) for v in self.mlp_skips)

    @property
    def neural(self) -> bool:
        return self.method in NEURAL_METHODS

    @property
    def use_tangent(self) -> bool:
        return self.method != "no_tangent_blend"

    @property
    def use_blend(self) -> bool:
        return self.method == "full"

    def input_dim(self) -> int:
        d = self.feature_channels + positional_encoding_dim(3, self.pe_pos) + positional_encoding_dim(3, self.pe_view)
        d += positional_encoding_dim(3, self.pe_root) if self.uses_roots else 0
        return d + (positional_encoding_dim(3, self.pe_tangent) if self.use_tangent else 0)

    @property
    def uses_roots(self) -> bool:
        """Whether D takes the canonical strand roots (``pe_root > 0``, neural methods only)."""
        return self.neural and self.pe_root > 0

    def validate(self) -> None:
        if self.method not in METHODS:
            raise AppearanceConfigError(f"unknown method {self.method!r}; use one of {', '.join(METHODS)}")
        if not 1 <= self.unet_levels <= 16:  # before 2 ** levels: 1e30 levels would compute for ever
            raise AppearanceConfigError(f"unet_levels must be in [1, 16], got {self.unet_levels!r}")
        if self.volume_resolution % (2 ** self.unet_levels):
            raise AppearanceConfigError(f"volume_resolution {self.volume_resolution} must be divisible by "
                                        f"2**unet_levels = {2 ** self.unet_levels}")
        if not 0 <= self.unet_output_level < self.unet_levels:
            raise AppearanceConfigError(f"unet_output_level must be in [0, {self.unet_levels - 1}]")
        if not self.mlp_hidden or any(s <= 0 or s >= len(self.mlp_hidden) for s in self.mlp_skips):
            raise AppearanceConfigError(f"mlp_hidden needs a layer and mlp_skips {self.mlp_skips} must index 1..{len(self.mlp_hidden) - 1}")
        if not 0 < self.min_length_factor < 1 < self.max_length_factor:
            raise AppearanceConfigError("need 0 < min_length_factor < 1 < max_length_factor")
        if self.pe_root < 0:
            raise AppearanceConfigError("pe_root must be >= 0 (0: no canonical root input)")
        if not 0 < self.blend_scale <= 1:
            raise AppearanceConfigError(f"blend_scale must be in (0, 1] (1: the paper's weights), got {self.blend_scale}")
        if self.blend_scale != 1 and not self.use_blend:
            raise AppearanceConfigError(f"blend_scale applies to the 'full' method only, not {self.method!r}")
        if not 0 < self.init_opacity < 1 or self.radius <= 0:
            raise AppearanceConfigError("init_opacity must be in (0, 1) and radius > 0")
        segment_scale(torch.ones(1), self.length_rule)  # raises for an unknown rule
        if self.lr <= 0 or self.lr_per_gaussian <= 0 or self.steps < 0 or not 0 < self.lr_final_ratio <= 1:
            raise AppearanceConfigError("lr, lr_per_gaussian must be > 0, steps >= 0, lr_final_ratio in (0, 1]")
        if self.lr_decay_start < 0:
            raise AppearanceConfigError(f"lr_decay_start must be >= 0, got {self.lr_decay_start}")
        if min(self.lambda_l1, self.lambda_ssim, self.lambda_lpips) < 0:
            raise AppearanceConfigError("loss weights must be >= 0")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["mlp_hidden"], d["mlp_skips"] = list(self.mlp_hidden), list(self.mlp_skips)
        d["kind"] = "appearance"
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "AppearanceModelConfig":
        d = dict(d)
        kind = d.pop("kind", "appearance")
        if kind != "appearance":
            raise AppearanceConfigError(f"config is for the {kind!r} stage, not appearance")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise AppearanceConfigError(f"unknown AppearanceModelConfig fields: {sorted(unknown)}")
        cfg = cls(**d)
        cfg.validate()
        return cfg

    def replace(self, **changes) -> "AppearanceModelConfig":
        out = dataclasses.replace(self, **changes)
        out.validate()
        return out

    # what shapes a per-Gaussian baseline (it has no E_hair and no D)
    BASELINE_ARCH_FIELDS = ("method", "radius", "length_rule", "min_length_factor", "max_length_factor", "init_opacity")

    def arch_dict(self) -> dict[str, Any]:
        d = self.to_dict()
        return {k: d[k] for k in (self.ARCH_FIELDS if self.neural else self.BASELINE_ARCH_FIELDS)}


_PRESETS: dict[str, dict[str, Any]] = {
    "toy": dict(),
    "cpu": dict(volume_resolution=32, unet_levels=3, unet_output_level=1, pe_pos=6, pe_tangent=4, pe_view=4,
                pe_root=8, mlp_hidden=(128, 128, 128), mlp_skips=(), lr=3e-3, steps=500, log_every=25, save_every=250,
                sample_every=250),
    "paper": dict(volume_resolution=128, unet_levels=4, unet_output_level=0, pe_pos=10, pe_tangent=7, pe_view=7,
                  mlp_hidden=(256, 256, 256, 128), mlp_skips=(), lr=1e-4, lr_final_ratio=1.0, steps=200_000,
                  log_every=100, save_every=2000, sample_every=2000),
}
PRESETS: tuple[str, ...] = tuple(_PRESETS)


def appearance_preset(name: str, method: str = "full", **overrides) -> AppearanceModelConfig:
    if name not in _PRESETS:
        raise AppearanceConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    cfg = AppearanceModelConfig(preset=name, method=method, **_PRESETS[name])
    cfg = dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if v is not None})
    cfg.__post_init__()
    cfg.validate()
    return cfg


def check_same_architecture(saved: dict[str, Any], cfg: AppearanceModelConfig) -> None:
    want = cfg.arch_dict()
    try:  # fields added since the checkpoint was written take their defaults (what it was built with)
        saved = {**saved, **AppearanceModelConfig.from_dict(saved).arch_dict()}
    except (AppearanceConfigError, TypeError):
        pass
    diffs = [f"{k}: checkpoint {saved.get(k)!r} vs requested {want[k]!r}" for k in want if saved.get(k) != want[k]]
    if diffs:
        raise AppearanceConfigError("checkpoint was made with a different appearance configuration:\n  " + "\n  ".join(diffs))


# ---------------------------------------------------------------------- curvature blending
def curvature_weights(tangents: Tensor, eps: float = BLEND_EPS) -> Tensor:
    """Blending weights ``w = kappa / (max kappa + eps)`` per strand (see the module docstring).

    tangents: Tensor  # [S, M, 3] unit segment tangents (M = V - 1)
    returns: Tensor  # [S, M] in [0, 1), w[:, 0] = 0
    """
    if tangents.dim() != 3 or tangents.shape[-1] != 3:
        raise ValueError(f"tangents must be [S, M, 3], got {list(tangents.shape)}")
    kappa = torch.zeros(tangents.shape[:2], dtype=tangents.dtype, device=tangents.device)
    if tangents.shape[1] > 1:
        kappa[:, 1:] = (tangents[:, 1:] - tangents[:, :-1]).norm(dim=-1)
    return kappa / (kappa.amax(dim=1, keepdim=True) + eps)


def blend_with_previous(values: Tensor, weights: Tensor) -> Tensor:
    """``out_i = (1 - w_i) v_i + w_i v_{i-1}`` along axis 1 (``v_{-1} := v_0``; ``w_0`` is 0 anyway).

    values: Tensor   # [S, M, ...]
    weights: Tensor  # [S, M]
    """
    prev = torch.cat([values[:, :1], values[:, :-1]], 1)
    w = weights.reshape(weights.shape + (1,) * (values.dim() - 2)).to(values.dtype)
    return values * (1 - w) + prev * w


def curvature_weights_reference(tangents: Tensor, eps: float = BLEND_EPS) -> Tensor:
    """Loop version of :func:`curvature_weights` (tests compare the two)."""
    S, M = tangents.shape[:2]
    out = torch.zeros(S, M, dtype=tangents.dtype)
    for s in range(S):
        kap = [0.0] + [float(torch.linalg.norm(tangents[s, i] - tangents[s, i - 1])) for i in range(1, M)]
        kmax = max(kap)
        for i in range(M):
            out[s, i] = kap[i] / (kmax + eps)
    return out


def blend_reference(values: Tensor, weights: Tensor) -> Tensor:
    """Loop version of :func:`blend_with_previous`."""
    out = values.clone()
    for s in range(values.shape[0]):
        for i in range(1, values.shape[1]):
            out[s, i] = values[s, i] * (1 - weights[s, i]) + values[s, i - 1] * weights[s, i]
    return out


# ---------------------------------------------------------------------- outputs
class AppearanceOutput(NamedTuple):
    means: Tensor  # [N, 3]
    quats: Tensor  # [N, 4] wxyz
    log_scales: Tensor  # [N, 3]
    opacities: Tensor  # [N] activated, in (0, 1)
    sh: Tensor  # [N, 16, 3]
    blend_weights: Tensor | None  # [S, V-1] or None (no blending)

    def to_cloud(self, num_strands: int, num_segments: int):
        from ..gaussians import GaussianCloud

        extras = {"strand": np.repeat(np.arange(num_strands, dtype=np.int32), num_segments),
                  "segment": np.tile(np.arange(num_segments, dtype=np.int32), num_strands)}
        o = self.opacities.clamp(1e-6, 1 - 1e-6)
        return GaussianCloud(self.means, self.quats, self.log_scales, torch.logit(o), self.sh, extras)


def _check_points(points: Tensor) -> Tensor:
    if not isinstance(points, Tensor):
        points = torch.as_tensor(np.asarray(points), dtype=torch.float32)
    if points.dim() != 3 or points.shape[-1] != 3 or points.shape[1] < 2 or points.shape[0] < 1:
        raise ValueError(f"strands must be [S>=1, V>=2, 3] world positions, got shape {list(points.shape)}")
    if not torch.isfinite(points).all():
        bad = (~torch.isfinite(points)).any(-1).any(-1).nonzero().flatten()[:5].tolist()
        raise ValueError(f"strands contain NaN or inf (strands {bad}...)")
    return points.float()


def _check_origin(view_origin, device) -> Tensor:
    o = torch.as_tensor(np.asarray(view_origin) if not isinstance(view_origin, Tensor) else view_origin,
                        dtype=torch.float32, device=device).reshape(-1)
    if o.shape != (3,) or not torch.isfinite(o).all():
        raise ValueError(f"view_origin must be 3 finite numbers, got {o.tolist()}")
    return o


def _geometry(points: Tensor, cfg: AppearanceModelConfig):
    mid, tan, length = segment_frames(points)
    S, M = mid.shape[:2]
    R = tangent_rotations(tan.reshape(S * M, 3))
    from ..rotation import matrix_to_quat

    return mid, tan, length, R, matrix_to_quat(R)


def _check_roots(roots, S: int, device) -> Tensor:
    if roots is None:
        raise ValueError("this appearance model takes the canonical strand roots (pe_root > 0): pass roots=[S, 3] "
                         "(each strand's root at the identity head pose; HairAppearance.gaussians derives them from the pose)")
    r = torch.as_tensor(np.asarray(roots) if not isinstance(roots, Tensor) else roots, dtype=torch.float32).to(device)
    if r.shape != (S, 3) or not torch.isfinite(r).all():
        raise ValueError(f"roots must be [{S}, 3] finite canonical root positions (one per strand), got {list(r.shape)}")
    return r


def canonical_roots(points, pose=None) -> np.ndarray:
    """Canonical (head-frame) roots ``[S, 3]`` of posed strands ``points [S, V, 3]``: the roots
    moved back by the inverse of ``pose`` (a :class:`~dgh_avatar.motion.HeadPose`; ``None`` = the
    identity). Exact for roots pinned to the scalp, which every frame of the simulator has."""
    r = np.asarray(points.detach().cpu() if isinstance(points, Tensor) else points, np.float64)[:, 0]
    return (r if pose is None else pose.apply_inverse(r)).astype(np.float32)


def _view_dirs(means: Tensor, origin: Tensor) -> Tensor:
    d = means - origin
    return d / d.norm(dim=-1, keepdim=True).clamp_min(1e-9)


# ---------------------------------------------------------------------- the neural model D
class AppearanceModel(nn.Module):
    """E_hair + D (+ curvature blending): see the module docstring. ``init_color`` is the
    linear-sRGB-agnostic image colour the SH DC term starts at (the mean hair pixel colour)."""

    def __init__(self, cfg: AppearanceModelConfig, grid: Grid, init_color=(0.4, 0.3, 0.2)):
        super().__init__()
        from .mlp import ImplicitMLP
        from .unet3d import UNet3D

        cfg.validate()
        if not cfg.neural:
            raise AppearanceConfigError(f"AppearanceModel is for {NEURAL_METHODS}; use PerGaussianAppearance for {cfg.method!r}")
        if tuple(grid.resolution) != (cfg.volume_resolution,) * 3:
            raise ValueError(f"grid resolution {grid.resolution} does not match config volume_resolution {cfg.volume_resolution}")
        self.cfg = cfg
        self.register_buffer("grid_min", torch.as_tensor(grid.min, dtype=torch.float32))
        self.register_buffer("grid_max", torch.as_tensor(grid.max, dtype=torch.float32))
        self.encoder = UNet3D(1, cfg.feature_channels, cfg.unet_base, cfg.unet_levels, cfg.leaky_slope, cfg.unet_output_level)
        self.mlp = ImplicitMLP(cfg.input_dim(), cfg.mlp_hidden, OUT_DIM, cfg.mlp_skips, cfg.leaky_slope, last_gain=0.1)
        with torch.no_grad():
            b = self.mlp.last.bias
            c = torch.as_tensor(init_color, dtype=torch.float32).reshape(3)
            b[:3] = (c - 0.5) / C0  # SH DC of channel r, g, b (coefficient-major: [k, c] -> k * 3 + c)
            lo, hi = cfg.min_length_factor, cfg.max_length_factor
            b[3 * NUM_SH] = math.log((1 - lo) / (hi - 1))  # factor 1 at start
            b[3 * NUM_SH + 1] = math.log(cfg.init_opacity / (1 - cfg.init_opacity))

    @property
    def grid(self) -> Grid:
        return Grid(self.grid_min.double().numpy(), self.grid_max.double().numpy(), (self.cfg.volume_resolution,) * 3)

    @property
    def truncation(self) -> float:
        return self.cfg.truncation_voxels * float((self.grid_max - self.grid_min).max()) / self.cfg.volume_resolution

    def hair_volume(self, points) -> Tensor:
        """Raw distance volume [R, R, R] (metres) of one frame's strands (numpy; no gradient)."""
        from .volumes import hair_distance_volume

        p = points.detach().cpu().numpy() if isinstance(points, Tensor) else np.asarray(points)
        return torch.from_numpy(hair_distance_volume(p.reshape(-1, 3), self.grid, self.truncation))

    def normalized(self, x: Tensor) -> Tensor:
        return 2.0 * (x - self.grid_min) / (self.grid_max - self.grid_min) - 1.0

    def features(self, volume: Tensor) -> Tensor:
        """[R, R, R] distances -> E_hair feature grid [1, C, r, r, r]."""
        t = self.truncation
        v = volume.to(self.grid_min.device).float().clamp(-t, t)[None, None] / t
        return self.encoder(v)

    def forward(self, points, view_origin, volume: Tensor | None = None, feature_grid: Tensor | None = None,
                roots=None) -> AppearanceOutput:
        """``roots [S, 3]``: canonical strand roots, needed when ``cfg.pe_root > 0`` (else ignored)."""
        import torch.nn.functional as F

        cfg = self.cfg
        points = _check_points(points).to(self.grid_min.device)
        origin = _check_origin(view_origin, points.device)
        S, V = points.shape[:2]
        M = V - 1
        if cfg.uses_roots:
            roots = _check_roots(roots, S, points.device)
        mid, tan, length, R, quats = _geometry(points, cfg)
        if feature_grid is None:
            feature_grid = self.features(self.hair_volume(points) if volume is None else volume)
        means = mid.reshape(S * M, 3)
        g = self.normalized(means).flip(-1)  # grid_sample indexes (z, y, x) of a [D, H, W] = [x, y, z] volume
        feat = F.grid_sample(feature_grid, g[None, :, None, None, :], mode="bilinear", padding_mode="border",
                             align_corners=False)[0, :, :, 0, 0].T  # [N, C]
        d = _view_dirs(means, origin)
        parts = [feat, positional_encoding(self.normalized(means), cfg.pe_pos)]
        if cfg.use_tangent:
            parts.append(positional_encoding(tan.reshape(S * M, 3), cfg.pe_tangent))
        parts.append(positional_encoding(d, cfg.pe_view))
        if cfg.uses_roots:
            r = self.normalized(roots)[:, None].expand(S, M, 3).reshape(S * M, 3)
            parts.append(positional_encoding(r, cfg.pe_root))
        out = self.mlp(torch.cat(parts, -1))  # [N, 50]
        sh = out[:, : 3 * NUM_SH].reshape(S * M, NUM_SH, 3)
        lo, hi = cfg.min_length_factor, cfg.max_length_factor
        factor = lo + (hi - lo) * torch.sigmoid(out[:, 3 * NUM_SH])
        opacity = torch.sigmoid(out[:, 3 * NUM_SH + 1])
        weights = None
        if cfg.use_blend:
            weights = curvature_weights(tan) * cfg.blend_scale
            sh = blend_with_previous(sh.reshape(S, M, NUM_SH, 3), weights).reshape(S * M, NUM_SH, 3)
            opacity = blend_with_previous(opacity.reshape(S, M), weights).reshape(S * M)
        sx = (segment_scale(length.reshape(S * M), cfg.length_rule) * factor).clamp_min(1e-7)
        log_scales = torch.stack([sx.log(), torch.full_like(sx, math.log(cfg.radius)), torch.full_like(sx, math.log(cfg.radius))], -1)
        return AppearanceOutput(means, quats, log_scales, opacity, sh, weights)


# ---------------------------------------------------------------------- per-Gaussian baselines
def strand_rotations(canonical: Tensor, points: Tensor) -> Tensor:
    """Best rigid rotation of every strand from ``canonical`` to ``points`` (Kabsch over its vertices).

    canonical, points: Tensor  # [S, V, 3]
    returns: Tensor  # [S, 3, 3]
    """
    a = canonical - canonical.mean(1, keepdim=True)
    b = points - points.mean(1, keepdim=True)
    H = a.transpose(1, 2).double() @ b.double()  # [S, 3, 3]
    U, _, Vh = torch.linalg.svd(H)
    V = Vh.transpose(1, 2)
    d = torch.sign(torch.det(V @ U.transpose(1, 2)))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), torch.where(d == 0, torch.ones_like(d), d)], -1))
    return (V @ D @ U.transpose(1, 2)).to(points.dtype)


def minimal_rotations(a: Tensor, b: Tensor) -> Tensor:
    """Smallest rotations taking unit vectors ``a [N, 3]`` to ``b [N, 3]`` -> [N, 3, 3] (Rodrigues)."""
    v = torch.cross(a, b, dim=-1)
    c = (a * b).sum(-1)
    K = torch.zeros(a.shape[0], 3, 3, dtype=a.dtype, device=a.device)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    K = K - K.transpose(1, 2)
    eye = torch.eye(3, dtype=a.dtype, device=a.device).expand_as(K)
    R = eye + K + (K @ K) / (1 + c).clamp_min(1e-6)[:, None, None]
    # opposite vectors: a half turn about any axis orthogonal to a
    flip = c < -1 + 1e-6
    if flip.any():
        ax = torch.cross(a[flip], torch.tensor([1.0, 0, 0], dtype=a.dtype).expand_as(a[flip]), dim=-1)
        small = ax.norm(dim=-1) < 1e-3
        ax[small] = torch.cross(a[flip][small], torch.tensor([0.0, 1, 0], dtype=a.dtype).expand_as(a[flip][small]), dim=-1)
        ax = ax / ax.norm(dim=-1, keepdim=True)
        R[flip] = 2 * ax[:, :, None] * ax[:, None, :] - eye[: int(flip.sum())]
    return R


def segment_rotations(canonical: Tensor, points: Tensor) -> Tensor:
    """Rotation of every segment from the canonical frame: the strand's rigid rotation, then the
    smallest rotation taking the rigidly moved canonical tangent onto the current one. Exact for a
    rigid motion; the roll about the tangent follows the strand (a tangent alone cannot give it).

    returns: Tensor  # [S * (V - 1), 3, 3], strand-major
    """
    S, V = points.shape[:2]
    Rs = strand_rotations(canonical, points)  # [S, 3, 3]
    _, t0, _ = segment_frames(canonical)
    _, t1, _ = segment_frames(points)
    Rs_seg = Rs[:, None].expand(S, V - 1, 3, 3).reshape(-1, 3, 3)
    moved = (Rs_seg @ t0.reshape(-1, 3, 1))[..., 0]
    return minimal_rotations(moved, t1.reshape(-1, 3)) @ Rs_seg


class PerGaussianAppearance(nn.Module):
    """The ``gs3d`` and ``haircut`` baselines: free parameters per Gaussian of the canonical groom
    (``canonical [S, V, 3]``, the first training frame), propagated to any frame of the same groom by
    the tracked strands. Needs exactly the canonical strand and vertex counts."""

    def __init__(self, cfg: AppearanceModelConfig, canonical, init_color=(0.4, 0.3, 0.2)):
        super().__init__()
        cfg.validate()
        if cfg.method not in ("gs3d", "haircut"):
            raise AppearanceConfigError(f"PerGaussianAppearance is for gs3d / haircut, not {cfg.method!r}")
        self.cfg = cfg
        P = _check_points(torch.as_tensor(np.asarray(canonical) if not isinstance(canonical, Tensor) else canonical))
        S, V = P.shape[:2]
        N = S * (V - 1)
        self.register_buffer("canonical", P.clone())
        _, _, length, _, _ = _geometry(P, cfg)
        c = torch.as_tensor(init_color, dtype=torch.float32).reshape(3)
        sh = torch.zeros(N, NUM_SH, 3)
        sh[:, 0] = (c - 0.5) / C0
        self.sh = nn.Parameter(sh)
        if cfg.method == "gs3d":
            sx = segment_scale(length.reshape(N), cfg.length_rule).clamp_min(1e-7)
            self.log_scales = nn.Parameter(torch.stack([sx.log(), torch.full_like(sx, math.log(cfg.radius)),
                                                        torch.full_like(sx, math.log(cfg.radius))], -1))
        else:
            lo, hi = cfg.min_length_factor, cfg.max_length_factor
            self.factor_logit = nn.Parameter(torch.full((N,), math.log((1 - lo) / (hi - 1))))
            self.opacity_logit = nn.Parameter(torch.full((N,), math.log(cfg.init_opacity / (1 - cfg.init_opacity))))

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.canonical.shape[0]), int(self.canonical.shape[1])

    def forward(self, points, view_origin, volume=None, feature_grid=None, roots=None) -> AppearanceOutput:
        """``volume``, ``feature_grid`` and ``roots`` are accepted for the neural model's signature and unused."""
        from ..sh import rotate_sh

        cfg = self.cfg
        points = _check_points(points).to(self.sh.device)
        _check_origin(view_origin, points.device)
        if tuple(points.shape[:2]) != self.shape:
            raise ValueError(f"the {cfg.method} baseline has per-Gaussian parameters for {self.shape[0]} strands x "
                             f"{self.shape[1]} vertices; got {points.shape[0]} x {points.shape[1]} (it cannot change strand count)")
        S, V = self.shape
        N = S * (V - 1)
        mid, tan, length, R, quats = _geometry(points, cfg)
        R_rel = segment_rotations(self.canonical, points)
        sh = self.sh
        if (R_rel - torch.eye(3)).abs().max() > 1e-6:
            sh = rotate_sh(sh, R_rel)  # colour follows each segment's rotation from the canonical frame
        if cfg.method == "gs3d":
            log_scales = self.log_scales
            opacity = torch.full((N,), cfg.init_opacity, device=points.device)
        else:
            lo, hi = cfg.min_length_factor, cfg.max_length_factor
            factor = lo + (hi - lo) * torch.sigmoid(self.factor_logit)
            sx = (segment_scale(length.reshape(N), cfg.length_rule) * factor).clamp_min(1e-7)
            log_scales = torch.stack([sx.log(), torch.full_like(sx, math.log(cfg.radius)), torch.full_like(sx, math.log(cfg.radius))], -1)
            opacity = torch.sigmoid(self.opacity_logit)
        return AppearanceOutput(mid.reshape(N, 3), quats, log_scales, opacity, sh, None)


def build_appearance_model(cfg: AppearanceModelConfig, grid: Grid, canonical=None, init_color=(0.4, 0.3, 0.2)) -> nn.Module:
    """The model of ``cfg.method`` (``canonical [S, V, 3]`` is needed by the per-Gaussian baselines)."""
    if cfg.neural:
        return AppearanceModel(cfg, grid, init_color)
    if canonical is None:
        raise AppearanceConfigError(f"the {cfg.method} baseline needs the canonical strands")
    return PerGaussianAppearance(cfg, canonical, init_color)
