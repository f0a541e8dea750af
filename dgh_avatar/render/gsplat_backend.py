"""Optional GPU backend: the same tensors through ``gsplat.rasterization`` (CUDA only).

Convention: identical inputs to :func:`dgh_avatar.render.rasterize.rasterize` (OpenCV camera,
``viewmat`` world -> camera, ``K``, activated scales and opacities, wxyz quaternions), rendered
in gsplat's ``classic`` mode with the same ``eps2d``, near/far planes and 16 px tiles. Colours
(SH already evaluated, labels and depth stacked as extra channels) are passed as an
``[N, C]`` feature tensor, so the compositing of every channel is gsplat's.

Known differences from the CPU backends, by gsplat's design: alpha is clamped at 0.999 (not
0.99) and a pixel stops when the transmittance would reach ``<= 1e-4`` (not ``< 1e-4``).
Images agree to about 1e-3 where no Gaussian saturates.
"""
from __future__ import annotations

import torch
from torch import Tensor

from ..errors import DGHError


class GsplatUnavailable(RuntimeError, DGHError):
    pass


def gsplat_available() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


def composite_gsplat(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4] wxyz
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    features: Tensor,  # [N, C] colours and extra channels, already evaluated
    viewmat: Tensor,  # [4, 4]
    K: Tensor,  # [3, 3]
    width: int,
    height: int,
    near: float,
    far: float,
    eps2d: float,
    tile_size: int,
    with_depth: bool,
) -> tuple[Tensor, Tensor]:
    """``(acc [H, W, C (+1 depth)], alpha [H, W])`` without background, like the CPU backends."""
    if not torch.cuda.is_available():
        raise GsplatUnavailable("backend='gsplat' needs a CUDA device (torch.cuda.is_available() is False); "
                                "use backend='fast' on CPU")
    try:
        from gsplat import rasterization
    except Exception as e:  # ImportError, or a broken CUDA extension build
        raise GsplatUnavailable(f"backend='gsplat' needs the gsplat package ({e}); pip install gsplat, "
                                "or use backend='fast'") from e
    dev = torch.device("cuda") if means.device.type != "cuda" else means.device
    colors, alphas, _meta = rasterization(
        means.to(dev), quats.to(dev), scales.to(dev), opacities.to(dev), features.to(dev),
        viewmat.to(dev)[None], K.to(dev)[None], width, height,
        near_plane=near, far_plane=far, eps2d=eps2d, sh_degree=None, packed=False, tile_size=tile_size,
        backgrounds=None, render_mode="RGB+D" if with_depth else "RGB", rasterize_mode="classic",
    )
    acc = colors[0].to(means.device)
    return acc, alphas[0, ..., 0].to(means.device)
