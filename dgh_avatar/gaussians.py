"""GaussianCloud: a set of 3D Gaussians in the 3DGS (Inria) parameterisation.

Convention:
    Every field is stored *pre-activation*, exactly as an Inria 3DGS PLY stores it:

    - ``means``            float32 ``[N, 3]``, world units (metres in dgh-avatar's frame).
    - ``quats``            float32 ``[N, 4]``, **wxyz**, not necessarily unit length (files often hold
      unnormalised quaternions; they are normalised only in :meth:`rotations`).
    - ``log_scales``       float32 ``[N, 3]``, natural log of the standard deviations along the local axes.
    - ``logit_opacities``  float32 ``[N]``, ``opacity = sigmoid(logit)``.
    - ``sh``               float32 ``[N, K, 3]``, coefficient-major, ``K = (degree + 1) ** 2`` (degree 0..3),
      ``sh[:, 0]`` is the DC term (``f_dc``), colour = ``SH(dir) + 0.5`` clamped at 0 (see :mod:`dgh_avatar.sh`).
    - ``normals``          optional float32 ``[N, 3]`` (Inria writes zeros; kept for a lossless round trip).
    - ``extras``           name -> numpy ``[N]`` array of any dtype (e.g. ``"layer"`` ids); kept through
      select/concat and written after ``rot_3`` by the PLY writer.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from .rotation import matrix_to_quat, quat_multiply, quat_to_matrix
from .sh import num_sh_bases, rotate_sh, sh_degree_from_bases

LAYER_KEY = "layer"
"""Name of the per-Gaussian layer id extra written by :func:`merge_layers`."""


def _as_f32(x, name: str, shape_tail: tuple[int, ...]) -> Tensor:
    t = torch.as_tensor(x)
    if not torch.is_floating_point(t):
        t = t.float()
    t = t.to(torch.float32)
    if t.shape[1:] != shape_tail:
        raise ValueError(f"GaussianCloud.{name}: expected shape [N, {', '.join(map(str, shape_tail))}], got {list(t.shape)}")
    return t


@dataclass(repr=False)
class GaussianCloud:
    means: Tensor  # [N, 3]
    quats: Tensor  # [N, 4] wxyz
    log_scales: Tensor  # [N, 3]
    logit_opacities: Tensor  # [N]
    sh: Tensor  # [N, K, 3]
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    normals: Tensor | None = None  # [N, 3]

    def __post_init__(self) -> None:
        self.means = _as_f32(self.means, "means", (3,))
        self.quats = _as_f32(self.quats, "quats", (4,))
        self.log_scales = _as_f32(self.log_scales, "log_scales", (3,))
        lo = torch.as_tensor(self.logit_opacities).to(torch.float32)
        if lo.dim() == 2 and lo.shape[1] == 1:
            lo = lo[:, 0]
        if lo.dim() != 1:
            raise ValueError(f"GaussianCloud.logit_opacities: expected shape [N], got {list(lo.shape)}")
        self.logit_opacities = lo
        sh = torch.as_tensor(self.sh).to(torch.float32)
        if sh.dim() != 3 or sh.shape[2] != 3:
            raise ValueError(f"GaussianCloud.sh: expected shape [N, K, 3], got {list(sh.shape)}")
        sh_degree_from_bases(sh.shape[1])
        self.sh = sh
        if self.normals is not None:
            self.normals = _as_f32(self.normals, "normals", (3,))
        n = self.means.shape[0]
        for name, t in (("quats", self.quats), ("log_scales", self.log_scales),
                        ("logit_opacities", self.logit_opacities), ("sh", self.sh)):
            if t.shape[0] != n:
                raise ValueError(f"GaussianCloud.{name} has {t.shape[0]} rows, means has {n}")
        if self.normals is not None and self.normals.shape[0] != n:
            raise ValueError(f"GaussianCloud.normals has {self.normals.shape[0]} rows, means has {n}")
        ex = {}
        for k, v in dict(self.extras).items():
            a = np.asarray(v)
            if a.shape != (n,):
                raise ValueError(f"GaussianCloud.extras[{k!r}]: expected shape [{n}], got {list(a.shape)}")
            ex[k] = a
        self.extras = ex

    # ------------------------------------------------------------------ basic properties
    def __len__(self) -> int:
        return int(self.means.shape[0])

    def __repr__(self) -> str:  # a summary: the dataclass repr printed every tensor
        extras = f", extras={sorted(self.extras)}" if self.extras else ""
        normals = ", normals" if self.normals is not None else ""
        return f"GaussianCloud({len(self)} Gaussians, SH degree {self.sh_degree}, {self.device}{normals}{extras})"

    @property
    def sh_degree(self) -> int:
        return sh_degree_from_bases(self.sh.shape[1])

    @property
    def device(self) -> torch.device:
        return self.means.device

    # ------------------------------------------------------------------ activated views
    def scales(self) -> Tensor:  # [N, 3]
        return torch.exp(self.log_scales)

    def opacities(self) -> Tensor:  # [N]
        return torch.sigmoid(self.logit_opacities)

    def unit_quats(self) -> Tensor:  # [N, 4]
        return self.quats / self.quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    def rotations(self) -> Tensor:  # [N, 3, 3]
        return quat_to_matrix(self.quats)

    def covariances(self) -> Tensor:  # [N, 3, 3]
        R = self.rotations()
        S = self.scales()
        M = R * S[:, None, :]
        return M @ M.transpose(-1, -2)

    def base_colors(self) -> Tensor:  # [N, 3], view-independent DC colour
        from .sh import C0

        return torch.clamp_min(self.sh[:, 0] * C0 + 0.5, 0.0)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_activated(
        cls,
        means,  # [N, 3]
        rotations_or_quats,  # [N, 3, 3] or [N, 4] wxyz
        scales,  # [N, 3], > 0
        opacities,  # [N], in (0, 1)
        colors=None,  # [N, 3] RGB in [0, 1] (DC only) ...
        sh=None,  # ... or [N, K, 3] SH coefficients
        extras: Mapping[str, np.ndarray] | None = None,
    ) -> "GaussianCloud":
        r = torch.as_tensor(rotations_or_quats, dtype=torch.float32)
        quats = matrix_to_quat(r) if r.dim() == 3 else r
        s = torch.as_tensor(scales, dtype=torch.float32)
        o = torch.as_tensor(opacities, dtype=torch.float32).clamp(1e-6, 1 - 1e-6)
        if sh is None:
            if colors is None:
                raise ValueError("from_activated needs colors or sh")
            from .sh import rgb_to_sh0

            sh = rgb_to_sh0(torch.as_tensor(colors, dtype=torch.float32))[:, None, :]
        return cls(torch.as_tensor(means, dtype=torch.float32), quats, torch.log(s), torch.logit(o),
                   torch.as_tensor(sh, dtype=torch.float32), dict(extras or {}))

    @classmethod
    def empty(cls, sh_degree: int = 0) -> "GaussianCloud":
        k = num_sh_bases(sh_degree)
        return cls(torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, k, 3))

    # ------------------------------------------------------------------ editing
    def to(self, device) -> "GaussianCloud":
        return GaussianCloud(self.means.to(device), self.quats.to(device), self.log_scales.to(device),
                             self.logit_opacities.to(device), self.sh.to(device), dict(self.extras),
                             None if self.normals is None else self.normals.to(device))

    def detach(self) -> "GaussianCloud":
        return GaussianCloud(self.means.detach(), self.quats.detach(), self.log_scales.detach(),
                             self.logit_opacities.detach(), self.sh.detach(), dict(self.extras),
                             None if self.normals is None else self.normals.detach())

    def select(self, index) -> "GaussianCloud":
        """Rows by boolean mask or integer index (numpy or torch)."""
        idx = torch.as_tensor(np.asarray(index) if not isinstance(index, Tensor) else index)
        if idx.dtype == torch.bool and idx.shape != (len(self),):
            raise ValueError(f"select: mask has shape {list(idx.shape)}, cloud has {len(self)} rows")
        idx_np = idx.cpu().numpy()
        idx = idx.to(self.device)
        return GaussianCloud(
            self.means[idx], self.quats[idx], self.log_scales[idx], self.logit_opacities[idx], self.sh[idx],
            {k: v[idx_np] for k, v in self.extras.items()},
            None if self.normals is None else self.normals[idx],
        )

    def with_sh_degree(self, degree: int) -> "GaussianCloud":
        """Pad higher bands with zeros (colour unchanged) or truncate them."""
        k = num_sh_bases(degree)
        cur = self.sh.shape[1]
        if k == cur:
            sh = self.sh
        elif k < cur:
            sh = self.sh[:, :k]
        else:
            sh = torch.cat([self.sh, self.sh.new_zeros(len(self), k - cur, 3)], 1)
        return GaussianCloud(self.means, self.quats, self.log_scales, self.logit_opacities, sh,
                             dict(self.extras), self.normals)

    @staticmethod
    def concat(clouds: Sequence["GaussianCloud"], fill_extras: Mapping[str, object] | None = None) -> "GaussianCloud":
        """Stack clouds. SH degrees are unified to the highest (zero-padded, colour unchanged).

        An extra present in only some inputs is filled with ``fill_extras[name]`` (default 0) in the
        others; normals are kept only when every input has them.
        """
        clouds = list(clouds)
        if not clouds:
            raise ValueError("concat needs at least one GaussianCloud")
        bands = num_sh_bases(max(c.sh_degree for c in clouds))
        names: list[str] = []
        for c in clouds:
            names += [k for k in c.extras if k not in names]
        fill = dict(fill_extras or {})
        extras = {}
        for k in names:
            parts = []
            ref = next(c.extras[k] for c in clouds if k in c.extras)
            for c in clouds:
                parts.append(c.extras[k] if k in c.extras else np.full(len(c), fill.get(k, 0), dtype=ref.dtype))
            extras[k] = np.concatenate(parts)
        normals = None
        if all(c.normals is not None for c in clouds):
            normals = torch.cat([c.normals for c in clouds])
        # one zero-filled SH block, each cloud copied into its rows and bands (no padded copy per cloud)
        sh = clouds[0].sh.new_zeros(sum(len(c) for c in clouds), bands, 3)
        row = 0
        for c in clouds:
            sh[row:row + len(c), : c.sh.shape[1]] = c.sh
            row += len(c)
        return GaussianCloud(
            torch.cat([c.means for c in clouds]), torch.cat([c.quats for c in clouds]),
            torch.cat([c.log_scales for c in clouds]), torch.cat([c.logit_opacities for c in clouds]),
            sh, extras, normals,
        )

    def transform(self, R, t=None, scale: float = 1.0, pivot=None) -> "GaussianCloud":
        """Similarity transform ``x' = scale * R (x - pivot) + pivot + t``.

        Means, orientations (quaternions are left-multiplied by ``R``, keeping their norm), scales
        (``log_scales += log(scale)``) and view-dependent colour (SH bands rotated by ``R`` so the
        Gaussian looks from ``R d`` as it looked from ``d``) all follow. Normals rotate with ``R``.

        R: [3, 3] rotation matrix; t: [3]; pivot: [3].
        """
        R = torch.as_tensor(np.asarray(R) if not isinstance(R, Tensor) else R, dtype=torch.float32, device=self.device)
        if R.shape != (3, 3):
            raise ValueError(f"transform: R must be 3x3, got {list(R.shape)}")
        if not torch.allclose(R @ R.T, torch.eye(3, device=self.device), atol=1e-4) or torch.det(R) < 0:
            raise ValueError("transform: R is not a proper rotation (orthonormal, det +1)")
        t = torch.zeros(3, device=self.device) if t is None else torch.as_tensor(t, dtype=torch.float32, device=self.device)
        p = torch.zeros(3, device=self.device) if pivot is None else torch.as_tensor(pivot, dtype=torch.float32, device=self.device)
        means = scale * (self.means - p) @ R.T + p + t
        qR = matrix_to_quat(R)
        norms = self.quats.norm(dim=-1, keepdim=True)
        quats = quat_multiply(qR.expand_as(self.quats), self.quats / norms.clamp_min(1e-12)) * norms
        log_scales = self.log_scales + float(np.log(scale))
        sh = rotate_sh(self.sh, R)
        normals = None if self.normals is None else self.normals @ R.T
        return GaussianCloud(means, quats, log_scales, self.logit_opacities.clone(), sh, dict(self.extras), normals)

    def nonfinite_rows(self) -> np.ndarray:
        """Indices of rows with a NaN or Inf in any float field."""
        bad = ~torch.isfinite(self.means).all(1)
        bad |= ~torch.isfinite(self.quats).all(1)
        bad |= ~torch.isfinite(self.log_scales).all(1)
        bad |= ~torch.isfinite(self.logit_opacities)
        bad |= ~torch.isfinite(self.sh).all(2).all(1)
        return torch.nonzero(bad).flatten().cpu().numpy()

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        m = self.means.detach().cpu().numpy()
        m = m[np.isfinite(m).all(1)]
        if len(m) == 0:
            return np.zeros(3), np.zeros(3)
        return m.min(0), m.max(0)


def merge_layers(layers: Mapping[str, GaussianCloud] | Sequence[tuple[str, GaussianCloud]],
                 layer_ids: Mapping[str, int] | None = None) -> tuple[GaussianCloud, dict[str, int]]:
    """Merge named clouds into one scene with an int32 ``extras["layer"]`` per Gaussian.

    Ids default to the order of the layers (0, 1, ...). Returns the cloud and the name -> id map.
    """
    items = list(layers.items()) if isinstance(layers, Mapping) else list(layers)
    ids = dict(layer_ids) if layer_ids is not None else {name: i for i, (name, _) in enumerate(items)}
    parts = []
    for name, c in items:
        ex = dict(c.extras)
        ex[LAYER_KEY] = np.full(len(c), ids[name], dtype=np.int32)
        parts.append(GaussianCloud(c.means, c.quats, c.log_scales, c.logit_opacities, c.sh, ex, c.normals))
    return GaussianCloud.concat(parts), ids
