"""Differentiable 3D Gaussian Splatting rasterizer: the public API.

``rasterize`` takes raw tensors (so gradients flow to them) and a :class:`~dgh_avatar.camera.Camera`;
``render_cloud`` takes a :class:`~dgh_avatar.gaussians.GaussianCloud`. Both return a
:class:`RenderOutput`. The math is 3DGS's (Inria / gsplat ``classic``), stated once in
:mod:`dgh_avatar.render.reference`; backends:

    - ``"reference"``: plain PyTorch, autograd; for tests and small images.
    - ``"fast"``: numba tile kernels with a hand-written backward (:mod:`dgh_avatar.render.fast`);
      same values as the reference to float rounding. The CPU default.
    - ``"gsplat"``: ``gsplat.rasterization`` on CUDA (:mod:`dgh_avatar.render.gsplat_backend`).
    - ``"auto"``: gsplat when the inputs live on a CUDA device and gsplat imports, else fast.

Convention:
    - Camera: OpenCV (x right, y down, z forward), ``viewmat`` world -> camera, ``K`` pixel
      intrinsics, pixel centres at ``+0.5`` (the tensors gsplat takes).
    - Inputs are *activated*: ``scales`` are standard deviations, ``opacities`` in [0, 1],
      ``quats`` wxyz of any norm (normalised inside). Colour is ``sh`` [N, K, 3] evaluated as
      ``max(SH(dir) + 0.5, 0)`` or ``colors`` [N, 3] used as they are.
    - ``rgb = sum_i c_i w_i + T_final * background`` with ``w_i = alpha_i T_i``;
      ``alpha = 1 - T_final = sum_i w_i``.
    - ``depth``: camera-space z of the means composited with the same weights.
      ``depth_mode="expected"`` (default) divides by ``alpha`` (``sum w_i z_i / sum w_i``, gsplat's
      ``ED``; 0 where ``alpha`` = 0); ``"accumulated"`` returns ``sum w_i z_i`` (gsplat's ``D``).
    - ``label``: per-Gaussian label channels composited with the same weights and no background,
      e.g. the hair mask ``sum_{i in hair} w_i``. ``labels`` may be ``[N, L]`` floats (used as
      they are), ``[N]`` floats or bools (one channel), or ``[N]`` integer ids (one-hot with
      ``L = max id + 1`` channels).
    - A list of cameras renders each and stacks the outputs along a new first axis.
    - Culling by the camera's clip planes, in scene units (:mod:`dgh_avatar.camera`: the default
      far plane is 1e10, as gsplat's). ``render_cloud`` warns (``EmptyRenderWarning``, with the
      likely cause) when a non-empty cloud gives alpha below 1 % everywhere; ``rasterize``, the
      tensor API that training calls, stays silent (:mod:`dgh_avatar.render.diagnose`).
"""
from __future__ import annotations

from typing import Literal, NamedTuple, Sequence

import torch
from torch import Tensor

from ..camera import Camera
from .reference import EPS2D, TILE_SIZE, composite_reference, gaussian_colors, project_gaussians

Backend = Literal["auto", "reference", "fast", "gsplat"]
DepthMode = Literal["expected", "accumulated"]
_BACKENDS = ("auto", "reference", "fast", "gsplat")


class RenderOutput(NamedTuple):
    rgb: Tensor  # [H, W, 3]  ([B, H, W, 3] for a list of cameras)
    alpha: Tensor  # [H, W]
    depth: Tensor | None  # [H, W]
    label: Tensor | None  # [H, W, L]


def _labels_tensor(labels, n: int, dtype, device) -> Tensor | None:
    if labels is None:
        return None
    lab = torch.as_tensor(labels, device=device)
    if lab.shape[0] != n:
        raise ValueError(f"rasterize: labels has {lab.shape[0]} rows for {n} Gaussians")
    if lab.dim() == 1:
        if lab.dtype == torch.bool or torch.is_floating_point(lab):
            return lab.to(dtype)[:, None]
        if (lab < 0).any():
            raise ValueError("rasterize: integer labels must be >= 0")
        L = int(lab.max().item()) + 1 if n else 1
        return torch.nn.functional.one_hot(lab.long(), L).to(dtype)
    if lab.dim() == 2:
        return lab.to(dtype)
    raise ValueError(f"rasterize: labels must be [N] or [N, L], got {list(lab.shape)}")


def _background(background, dtype, device) -> Tensor:
    if background is None:
        return torch.zeros(3, dtype=dtype, device=device)
    bg = torch.as_tensor(background, device=device)
    if not torch.is_floating_point(bg):
        bg = bg.to(dtype)
    bg = bg.to(dtype)
    if bg.dim() == 0:
        bg = bg.expand(3)
    if bg.shape != (3,):
        raise ValueError(f"rasterize: background must be a scalar or 3 values, got shape {list(bg.shape)}")
    return bg


def _check(name: str, t: Tensor, tail: tuple[int, ...], n: int) -> None:
    if t.dim() != 1 + len(tail) or tuple(t.shape[1:]) != tail or t.shape[0] != n:
        want = ", ".join([str(n)] + [str(s) for s in tail])
        raise ValueError(f"rasterize: {name} must have shape [{want}], got {list(t.shape)}")


def resolve_backend(backend: str, device: torch.device) -> str:
    if backend not in _BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; use one of {', '.join(_BACKENDS)}")
    if backend != "auto":
        return backend
    if device.type == "cuda":
        from .gsplat_backend import gsplat_available

        if gsplat_available():
            return "gsplat"
        return "reference"
    return "fast"


def rasterize(
    means,  # [N, 3] world, or a GaussianCloud (then the next three arguments are not given)
    quats: Tensor | None = None,  # [N, 4] wxyz
    scales: Tensor | None = None,  # [N, 3] activated
    opacities: Tensor | None = None,  # [N] activated
    sh: Tensor | None = None,  # [N, K, 3]
    colors: Tensor | None = None,  # [N, 3]
    *,
    camera: Camera | Sequence[Camera],
    background=None,  # [3] or scalar; default black
    sh_degree: int | None = None,
    backend: Backend = "auto",
    return_depth: bool = True,
    labels=None,  # [N], [N, L]
    depth_mode: DepthMode = "expected",
    eps2d: float = EPS2D,
    tile_size: int = TILE_SIZE,
) -> RenderOutput:
    """Render Gaussians into ``camera`` (see the module docstring for every convention)."""
    from ..gaussians import GaussianCloud

    if isinstance(means, GaussianCloud):
        return render_cloud(means, camera, background=background, sh_degree=sh_degree, backend=backend,
                            return_depth=return_depth, labels=labels, depth_mode=depth_mode, eps2d=eps2d,
                            tile_size=tile_size, warn_empty=False)
    if not isinstance(camera, Camera):
        cams = list(camera)
        if not cams:
            raise ValueError("rasterize: empty camera list")
        outs = [rasterize(means, quats, scales, opacities, sh, colors, camera=c, background=background,
                          sh_degree=sh_degree, backend=backend, return_depth=return_depth, labels=labels,
                          depth_mode=depth_mode, eps2d=eps2d, tile_size=tile_size) for c in cams]
        return RenderOutput(
            torch.stack([o.rgb for o in outs]), torch.stack([o.alpha for o in outs]),
            None if outs[0].depth is None else torch.stack([o.depth for o in outs]),
            None if outs[0].label is None else torch.stack([o.label for o in outs]),
        )
    if quats is None or scales is None or opacities is None:
        raise ValueError("rasterize: pass means, quats, scales and opacities (or a GaussianCloud)")
    if (sh is None) == (colors is None):
        raise ValueError("rasterize: pass exactly one of sh [N, K, 3] and colors [N, 3]")
    means = torch.as_tensor(means)
    dtype = means.dtype if torch.is_floating_point(means) else torch.float32
    means = means.to(dtype)
    n = means.shape[0] if means.dim() == 2 else -1
    _check("means", means, (3,), n)
    _check("quats", quats, (4,), n)
    _check("scales", scales, (3,), n)
    _check("opacities", opacities, (), n)
    if sh is not None:
        if sh.dim() != 3 or sh.shape[0] != n or sh.shape[2] != 3:
            raise ValueError(f"rasterize: sh must have shape [{n}, K, 3], got {list(sh.shape)}")
    else:
        _check("colors", colors, (3,), n)
    if depth_mode not in ("expected", "accumulated"):
        raise ValueError(f"unknown depth_mode {depth_mode!r}; use 'expected' or 'accumulated'")
    if tile_size <= 0:
        raise ValueError("rasterize: tile_size must be positive")
    dev = means.device
    quats, scales, opacities = quats.to(dtype), scales.to(dtype), opacities.to(dtype)
    sh = None if sh is None else sh.to(dtype)
    colors = None if colors is None else colors.to(dtype)
    W, H = camera.width, camera.height
    viewmat = camera.viewmat.to(device=dev, dtype=dtype)
    K = camera.K.to(device=dev, dtype=dtype)
    campos = -viewmat[:3, :3].T @ viewmat[:3, 3]
    bg = _background(background, dtype, dev)
    lab = _labels_tensor(labels, n, dtype, dev)
    L = 0 if lab is None else lab.shape[1]
    which = resolve_backend(backend, dev)

    rgb = gaussian_colors(means, campos, sh, colors, sh_degree)
    if which == "gsplat":
        from .gsplat_backend import composite_gsplat

        feats = rgb if lab is None else torch.cat([rgb, lab], 1)
        acc, alpha = composite_gsplat(means, quats, scales, opacities, feats, viewmat, K, W, H,
                                      camera.near, camera.far, eps2d, tile_size, return_depth)
    else:
        if which == "fast":
            from .fast import project_fast

            proj = project_fast(means, quats, scales, viewmat, K, W, H, camera.near, camera.far, eps2d)
        else:
            proj = project_gaussians(means, quats, scales, viewmat, K, W, H, camera.near, camera.far, eps2d)
        feats = [rgb]
        if lab is not None:
            feats.append(lab)
        if return_depth:
            feats.append(proj.depths[:, None])
        f = torch.cat(feats, 1)
        if which == "fast":
            from .fast import composite_fast

            acc, alpha = composite_fast(proj.means2d, proj.conics, opacities, f, proj.depths, proj.radii, W, H,
                                        tile_size)
        else:
            acc, alpha = composite_reference(proj.means2d, proj.conics, opacities, f, proj.depths, proj.radii,
                                             W, H, tile_size)
    out_rgb = acc[..., :3] + (1.0 - alpha)[..., None] * bg
    label = acc[..., 3:3 + L] if L else None
    depth = None
    if return_depth:
        d = acc[..., 3 + L]
        depth = d / alpha.clamp_min(1e-10) if depth_mode == "expected" else d
    return RenderOutput(out_rgb, alpha, depth, label)


def render_cloud(
    cloud,  # GaussianCloud
    camera: Camera | Sequence[Camera],
    background=None,
    sh_degree: int | None = None,
    backend: Backend = "auto",
    return_depth: bool = True,
    labels=None,  # [N], [N, L], or the name of an int extra of the cloud (e.g. "layer")
    depth_mode: DepthMode = "expected",
    eps2d: float = EPS2D,
    tile_size: int = TILE_SIZE,
    warn_empty: bool = True,
) -> RenderOutput:
    """Render a :class:`~dgh_avatar.gaussians.GaussianCloud` (activations applied here, differentiably).

    ``warn_empty``: when the cloud is not empty but a camera's image is (alpha below 1 % at every
    pixel), issue an :class:`~dgh_avatar.render.diagnose.EmptyRenderWarning` with the likely reason
    (clip planes, camera behind or inside the scene, field of view, transparency)."""
    if isinstance(labels, str):
        if labels not in cloud.extras:
            raise ValueError(f"render_cloud: the cloud has no extra {labels!r} (has {sorted(cloud.extras)})")
        labels = torch.as_tensor(cloud.extras[labels]).long()
    opacities = cloud.opacities()
    out = rasterize(cloud.means, cloud.quats, cloud.scales(), opacities, sh=cloud.sh, camera=camera,
                    background=background, sh_degree=sh_degree, backend=backend, return_depth=return_depth,
                    labels=labels, depth_mode=depth_mode, eps2d=eps2d, tile_size=tile_size)
    if warn_empty and len(cloud):
        from .diagnose import warn_if_empty

        cams = [camera] if isinstance(camera, Camera) else list(camera)
        alphas = [out.alpha] if isinstance(camera, Camera) else list(out.alpha)
        for a, c in zip(alphas, cams):
            warn_if_empty(a, cloud.means, c, opacities, stacklevel=3)
    return out


def to_uint8(rgb: Tensor):
    """[..., 3] float image in [0, 1] -> numpy uint8 (clipped, rounded)."""
    import numpy as np

    a = rgb.detach().cpu().clamp(0, 1).numpy()
    return (a * 255.0 + 0.5).astype(np.uint8)
