"""Stage II inference, fast by design: the shipped appearance model D evaluated with its per-groom parts
computed once, on a subset of each strand's segments.

:class:`FastHairAppearance` has the interface of :class:`~dgh_avatar.appearance.HairAppearance`
(``gaussians(strands, view_origin, pose, roots) -> GaussianCloud``) and wraps one; the wrapped
``HairAppearance`` (``reference``) stays the reference path. Where the time of the reference goes
(2k strands x 24 vertices = 46k Gaussians, ``cpu`` preset): the hair distance volume and the
E_hair U-Net (~1/3), the segment rotations (~1/4: 3x3 matrices -> quaternions), the positional
encodings and their concatenation (~1/6), the MLP D (~1/4).

What the fast path does, and what of it is exact:

- **Per groom, once** (exact): D's first layer is linear in its input ``[E_hair(V)(p), E(p), E(t),
  E(d), E(r)]``, so the part from the canonical strand roots ``E(r)`` (the same in every frame)
  and the bias are one precomputed ``[S, E, H]`` term.
- ``features="canonical"`` (an approximation, measured below; the default until session 17): the E_hair feature
  of each Gaussian is taken once per groom from the **canonical** hair volume (the groom at the
  identity pose) at the Gaussian's canonical position, and enters that precomputed term. This
  removes the per-frame distance volume, U-Net and grid sampling. It assumes the learned
  feature of a Gaussian follows the strand (its neighbourhood in the hair changes little with
  the pose); the tangent, position and view inputs still change every frame.
  ``features="frame"`` (the default since session 17): the reference's per-frame volume + U-Net
  (slower, closer). With the latent Stage I default, whose hair moves further from its canonical
  shape than the distilled model's did, ``"canonical"`` fell to 44.1 dB worst-case on the held-out
  check of tests/test_fast_appearance.py (96 px, 600 strands), ``"frame"`` holds 56.0 dB there.
- ``segment_stride=k`` (an approximation): D is evaluated on segments ``0, k, 2k, ...`` and the
  last of each strand, and its 50 raw outputs are interpolated linearly along the strand for the
  others (then activated and curvature-blended with every segment's own weights, as the
  reference). ``1`` evaluates every segment.
- Geometry of every segment (midpoints, tangents, lengths, quaternions) in one numba pass
  (:func:`~dgh_avatar.strand_gaussians.segment_geometry`; exact to float32 rounding).

Accuracy (``python benchmarks/bench_appearance.py --quick --fast-accuracy``, ``results/bench_appearance_fast.json``):
PSNR of software-rendered images (160 x 160) of the fast path against the reference path, shipped
straight model, 2k strands, 6 frames of a held-out motion each seen from another camera of an
orbit (-40..40 deg), bf16 hidden layers, float32 first and last layers; min / mean dB, the scene (toy body + hair) and the hair alone:

    segment_stride   scene          hair alone     CPU s / frame (load 12-13)
    1                53.7 / 56.0    52.4 / 55.0    0.152
    2 (default)      51.5 / 52.3    50.5 / 51.6    0.124
    3                46.8 / 47.5    46.3 / 47.2    0.096
    4                42.9 / 43.9    42.7 / 43.7    0.092

With ``features="canonical"`` the price of dropping the per-frame U-Net is small (stride 1: 56 dB);
bf16 vs float32 changes the stride-2 scene PSNR by 0.01 dB. The table's rows have float32 first and
last layers; in bf16 too (``outer_layers="precision"``, the default; the same protocol, both settings in one
run): stride 2 scene 51.51 / 52.35, hair 50.51 / 51.61 dB against 51.50 / 52.34 and 50.49 / 51.60, and D costs
25 instead of 41 ms a frame single-threaded (min of 12; ``gaussians()`` 42.5 instead of 59.1 ms). ``tests/test_fast_appearance.py`` asserts
>= 45 dB on another held-out motion. Speed (same run): 0.103 CPU s per frame against 0.587 for the
reference (``appearance_fast_infer_2k_strands``: 5.8x wall).

The fast path runs on the CPU (numba kernels, torch matrix products); a CUDA hair layer keeps the
reference path (:class:`~dgh_avatar.layer.HairLayer` chooses).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .appearance import HairAppearance
from .errors import DGHError
from .gaussians import GaussianCloud
from . import _fast_appearance_kernels as K
from .models.appearance import BLEND_EPS, NUM_SH
from .models.encodings import positional_encoding, positional_encoding_dim
from .strand_gaussians import segment_geometry, segment_scale

FeatureMode = Literal["canonical", "frame"]
Precision = Literal["float32", "bfloat16"]


class FastAppearanceError(ValueError, DGHError):
    """The appearance model cannot take the fast path (a baseline method, skip connections) or a bad setting."""


@dataclass
class FastAppearanceConfig:
    """Settings of :class:`FastHairAppearance` (module docstring: what each one approximates).

    features: ``"canonical"`` (E_hair features once per groom) or ``"frame"`` (every frame, as the reference).
    segment_stride: evaluate D on every ``segment_stride``-th segment (and the last), interpolate the rest; >= 1.
    precision: of D's hidden layers after the first (``"bfloat16"``: ~2.5x faster matrix products on CPUs
        with AVX-512 BF16, 8-bit mantissas, float32 accumulation). ``"auto"``: bfloat16 where the CPU has
        native bf16 (:func:`cpu_has_bf16`), else float32.
    outer_layers: ``"precision"`` (default: D's first and last layers in ``precision`` too; with bfloat16
        the per-frame first-layer product's inputs, weights and precomputed term and the last layer's
        weights and outputs are rounded to bf16, the same PSNR to 0.02 dB, module docstring) or
        ``"float32"`` (those two layers in float32).
    """

    features: FeatureMode = "frame"
    segment_stride: int = 2
    precision: Precision | Literal["auto"] = "auto"
    outer_layers: Literal["float32", "precision"] = "precision"

    def validate(self) -> None:
        if self.features not in ("canonical", "frame"):
            raise FastAppearanceError(f"features must be 'canonical' or 'frame', got {self.features!r}")
        if int(self.segment_stride) < 1:
            raise FastAppearanceError(f"segment_stride must be >= 1, got {self.segment_stride}")
        if self.outer_layers not in ("float32", "precision"):
            raise FastAppearanceError(f"outer_layers must be 'float32' or 'precision', got {self.outer_layers!r}")
        if self.precision not in ("float32", "bfloat16", "auto"):
            raise FastAppearanceError(f"precision must be 'float32' or 'bfloat16', got {self.precision!r}")


def cpu_has_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 natively (AVX-512 BF16 or AMX; Linux ``/proc/cpuinfo``)."""
    try:
        with open("/proc/cpuinfo") as fh:
            flags = next((line for line in fh if line.startswith("flags")), "")
    except OSError:
        return False
    return " avx512_bf16" in flags or " amx_bf16" in flags


def fast_appearance_for(reference: HairAppearance, canonical, config: FastAppearanceConfig | None = None):
    """The fast path of ``reference`` for the groom ``canonical [S, V, 3]``, or ``reference`` itself
    where the fast path does not apply (a per-Gaussian baseline, D with skip connections)."""
    try:
        return FastHairAppearance(reference, canonical, config)
    except FastAppearanceError:
        return reference


def evaluated_segments(num_segments: int, stride: int) -> np.ndarray:
    """Segment indices D is evaluated on: ``0, stride, 2 stride, ...`` and always the last one."""
    e = list(range(0, num_segments, stride))
    if e[-1] != num_segments - 1:
        e.append(num_segments - 1)
    return np.asarray(e, np.int64)


def interpolation_table(num_segments: int, evaluated: np.ndarray) -> tuple[Tensor, Tensor, Tensor]:
    """For every segment ``i``: the evaluated neighbours ``lo[i] <= i <= hi[i]`` (positions in
    ``evaluated``) and the weight ``a[i]`` of ``hi`` (linear in the segment index)."""
    lo = np.searchsorted(evaluated, np.arange(num_segments), side="right") - 1
    hi = np.minimum(lo + 1, len(evaluated) - 1)
    span = np.maximum(evaluated[hi] - evaluated[lo], 1)
    a = (np.arange(num_segments) - evaluated[lo]) / span
    a[hi == lo] = 0.0
    return torch.from_numpy(lo), torch.from_numpy(hi), torch.from_numpy(a.astype(np.float32))


class FastHairAppearance:
    """The fast Stage II path around a :class:`HairAppearance` (``reference``), for one groom.

    ``canonical [S, V, 3]``: the rendered groom at the identity head pose (head frame; what
    :attr:`HairLayer.canonical <dgh_avatar.layer.HairLayer.canonical>` holds); its roots are the
    canonical roots D takes (``pe_root`` models), and ``features="canonical"`` encodes its volume.
    Every frame must have the same strand and vertex counts.
    """

    def __init__(self, reference: HairAppearance, canonical, config: FastAppearanceConfig | None = None):
        self.reference = reference
        self.config = config or FastAppearanceConfig()
        self.config.validate()
        model, cfg = reference.model, reference.cfg
        if not cfg.neural:
            raise FastAppearanceError(f"the fast appearance path is for the neural methods, not {cfg.method!r}")
        if cfg.mlp_skips:
            raise FastAppearanceError("the fast appearance path does not support D with skip connections "
                                      f"(mlp_skips={cfg.mlp_skips}); use the reference HairAppearance")
        self.model, self.cfg, self.meta = model, cfg, reference.meta
        self.device = reference.device
        P = torch.as_tensor(np.asarray(canonical, np.float32)).to(self.device)
        if P.dim() != 3 or P.shape[-1] != 3 or P.shape[1] != reference.num_vertices:
            raise FastAppearanceError(f"canonical strands must be [S, {reference.num_vertices}, 3], got {list(P.shape)}")
        self.canonical = P
        S, V = P.shape[:2]
        M = V - 1
        self._eval = evaluated_segments(M, int(self.config.segment_stride))
        lo, hi, a = interpolation_table(M, self._eval)
        self._lo_np, self._hi_np, self._a_np = lo.numpy(), hi.numpy(), a.numpy()
        self._length_scale = float(segment_scale(torch.ones(1), cfg.length_rule))
        self._gmin = model.grid_min.detach().cpu().double().numpy()
        self._gmax = model.grid_max.detach().cpu().double().numpy()
        self._eval_t = torch.from_numpy(self._eval).to(self.device)
        # column blocks of D's first layer (input order of AppearanceModel.forward)
        first = model.mlp.layers[0]
        W = first.weight.detach()  # [H, in]
        sizes = [cfg.feature_channels, positional_encoding_dim(3, cfg.pe_pos)]
        if cfg.use_tangent:
            sizes.append(positional_encoding_dim(3, cfg.pe_tangent))
        sizes.append(positional_encoding_dim(3, cfg.pe_view))
        if cfg.uses_roots:
            sizes.append(positional_encoding_dim(3, cfg.pe_root))
        blocks = list(torch.split(W, sizes, dim=1))
        self._W_feat = blocks.pop(0)
        self._W_dyn = torch.cat(blocks[: 3 if cfg.use_tangent else 2], 1).T.contiguous()  # [pos+tan+view, H]
        self._W_root = blocks[-1] if cfg.uses_roots else None
        self._bias = first.bias.detach()
        # hidden layers (transposed for addmm), in the config's precision; the last layer's float32 copy
        prec = self.config.precision
        if prec == "auto":
            prec = "bfloat16" if cpu_has_bf16() else "float32"
        self.precision = prec
        dt = torch.bfloat16 if prec == "bfloat16" else torch.float32
        self._hidden = [(la.weight.detach().T.contiguous().to(dt), la.bias.detach().to(dt)) for la in model.mlp.layers[1:]]
        self._last = (model.mlp.last.weight.detach().T.contiguous(), model.mlp.last.bias.detach())
        # D's first and last layers in the hidden layers' precision (config.outer_layers); the precomputed
        # term's low-precision copy is made when it is first needed after a change (_outer_static)
        self._outer = dt if self.config.outer_layers == "precision" and dt != torch.float32 else None
        if self._outer is not None:
            self._W_dyn_lp = self._W_dyn.to(dt)
            self._last_lp = (self._last[0].to(dt), self._last[1].to(dt))
        self._static_lp: Tensor | None = None
        self._static_roots: Tensor | None = None
        self._static = self._static_term(P[:, 0])
        self._extras = {"strand": np.repeat(np.arange(S, dtype=np.int32), M),
                        "segment": np.tile(np.arange(M, dtype=np.int32), S)}
        self.timings: dict[str, float] = {}

    # ------------------------------------------------------------------ the HairAppearance interface
    @property
    def num_vertices(self) -> int:
        return self.reference.num_vertices

    @property
    def needs_roots(self) -> bool:
        return self.reference.needs_roots

    def default_view_origin(self) -> np.ndarray:
        return self.reference.default_view_origin()

    # ------------------------------------------------------------------ per groom
    def _sample_features(self, feature_grid: Tensor, means: Tensor) -> Tensor:  # [1, C, r, r, r], [N, 3] -> [N, C]
        g = self.model.normalized(means).flip(-1)
        return F.grid_sample(feature_grid, g[None, :, None, None, :], mode="bilinear", padding_mode="border",
                             align_corners=False)[0, :, :, 0, 0].T

    @torch.no_grad()
    def _static_term(self, roots: Tensor) -> Tensor:
        """``[S, E, H]``: bias + the canonical-root block (+ the canonical features) of D's first layer."""
        cfg, P = self.cfg, self.canonical
        S = P.shape[0]
        E = len(self._eval)
        out = self._bias.expand(S, E, -1).clone()
        if self._W_root is not None:
            r = positional_encoding(self.model.normalized(roots.to(self.device).float()), cfg.pe_root)  # [S, 51]
            out += (r @ self._W_root.T)[:, None]
        if self.config.features == "canonical":
            mid, _, _, _ = segment_geometry(P)
            means = mid.to(self.device)[:, self._eval_t].reshape(S * E, 3)
            fg = self.model.features(self.model.hair_volume(P))
            out += (self._sample_features(fg, means) @ self._W_feat.T).reshape(S, E, -1)
        self._static_roots = roots
        self._static_lp = None
        return out

    # ------------------------------------------------------------------ per frame
    @torch.no_grad()
    def gaussians(self, strands, view_origin=None, pose=None, roots=None) -> GaussianCloud:
        """Hair Gaussians of one frame, as :meth:`HairAppearance.gaussians` (``roots``: canonical
        roots ``[S, 3]``; by default those of ``canonical``, and the pose is not needed)."""
        cfg, model = self.cfg, self.model
        p = np.ascontiguousarray(strands.detach().float().cpu().numpy() if isinstance(strands, Tensor) else strands,
                                 np.float32)
        if p.ndim != 3 or p.shape[-1] != 3 or p.shape[1] < 2 or p.shape[0] < 1:
            raise ValueError(f"strands must be [S>=1, V>=2, 3] world positions, got shape {list(p.shape)}")
        if not np.isfinite(p).all():
            bad = np.nonzero(~np.isfinite(p).all(-1).all(-1))[0][:5].tolist()
            raise ValueError(f"strands contain NaN or inf (strands {bad}...)")
        S, V = p.shape[:2]
        if (S, V) != tuple(self.canonical.shape[:2]):
            raise ValueError(f"strands are {S} x {V}, the fast appearance path was set up for "
                             f"{self.canonical.shape[0]} x {self.canonical.shape[1]} (the layer's canonical groom)")
        if roots is not None and roots is not self._static_roots:
            r = torch.as_tensor(np.asarray(roots) if not isinstance(roots, Tensor) else roots, dtype=torch.float32)
            if r.shape != (S, 3):
                raise ValueError(f"roots must be [{S}, 3], got {list(r.shape)}")
            if not torch.equal(r.to(self.device), self._static_roots.to(self.device)):
                self._static = self._static_term(r)
            self._static_roots = roots
        M = V - 1
        E = len(self._eval)
        origin = np.asarray(self.default_view_origin() if view_origin is None else view_origin, np.float64).reshape(3)
        t0 = time.perf_counter()
        mid, tan, length, quats = segment_geometry(p)
        X = np.empty((S * E, self._W_dyn.shape[0]), np.float32)
        K.dynamic_inputs(mid.numpy(), tan.numpy(), self._eval, origin, self._gmin, self._gmax, cfg.pe_pos,
                         cfg.pe_tangent, cfg.pe_view, cfg.use_tangent, X)
        t1 = time.perf_counter()
        Xt = torch.from_numpy(X).to(self.device)
        if self._outer is not None:
            if self._static_lp is None:
                self._static_lp = self._static.reshape(S * E, -1).to(self._outer)
            h = torch.addmm(self._static_lp, Xt.to(self._outer), self._W_dyn_lp)
        else:
            h = torch.addmm(self._static.reshape(S * E, -1), Xt, self._W_dyn)
        if self.config.features == "frame":
            fg = model.features(model.hair_volume(p))
            h += self._sample_features(fg, mid.to(self.device)[:, self._eval_t].reshape(-1, 3)) @ self._W_feat.T
        slope = cfg.leaky_slope
        F.leaky_relu_(h, slope)
        if self._hidden:
            h = h.to(self._hidden[0][0].dtype)
        for W, b in self._hidden:
            h = F.leaky_relu_(torch.addmm(b, h, W), slope)
        if self._outer is not None:
            raw = torch.addmm(self._last_lp[1], h.to(self._outer), self._last_lp[0]).float()
        else:
            raw = torch.addmm(self._last[1], h.float(), self._last[0])
        raw = raw.reshape(S, E, -1).cpu().numpy()  # [S, E, 50]
        t2 = time.perf_counter()
        sh = np.empty((S, M, NUM_SH, 3), np.float32)
        log_scales = np.empty((S, M, 3), np.float32)
        logit = np.empty((S, M), np.float32)
        K.decode_outputs(raw, self._lo_np, self._hi_np, self._a_np, tan.numpy(), length.numpy(), NUM_SH,
                         cfg.min_length_factor, cfg.max_length_factor, self._length_scale, math.log(cfg.radius),
                         cfg.use_blend, cfg.blend_scale, BLEND_EPS, sh, log_scales, logit)
        N = S * M
        cloud = GaussianCloud(mid.reshape(N, 3), quats, torch.from_numpy(log_scales.reshape(N, 3)),
                              torch.from_numpy(logit.reshape(N)), torch.from_numpy(sh.reshape(N, NUM_SH, 3)),
                              dict(self._extras))
        self.timings = {"inputs": t1 - t0, "mlp": t2 - t1, "decode": time.perf_counter() - t2}
        return cloud.to(self.device) if self.device.type != "cpu" else cloud
