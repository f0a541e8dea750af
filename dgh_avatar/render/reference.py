"""Plain-PyTorch reference of the 3DGS rasterizer: slow, obviously right, differentiable by autograd.

Every rule of the fast kernels (:mod:`dgh_avatar.render.fast`) is written here once, in the most
direct form, so that tests can compare the two on random scenes (values and gradients) and
``torch.autograd.gradcheck`` this one in float64.

Convention (the same as Inria's 3DGS and gsplat's ``classic`` mode):
    - Camera: OpenCV, ``viewmat`` world -> camera, ``K`` pixel intrinsics, pixel ``(i, j)`` has its
      centre at ``(i + 0.5, j + 0.5)`` (see :mod:`dgh_avatar.camera`).
    - Projection (EWA): ``cov2d = J W Sigma W^T J^T + eps2d * I`` with ``Sigma = R S S^T R^T``
      (``R`` from the normalised wxyz quaternion), ``W`` the camera rotation and ``J`` the Jacobian
      of the pinhole projection at the mean, whose ``x/z`` and ``y/z`` are clamped to the
      frustum widened by 30% (``1.3 x tan(fov/2)`` for a centred principal point; gsplat's
      general form for an off-centre one). ``eps2d = 0.3`` px^2 is the low-pass filter; no
      antialiasing compensation of the opacity.
    - Culling: ``z <= near`` or ``z >= far`` (camera-space depth of the mean), a non-positive
      determinant, or a bounding square entirely off-screen -> radius 0, the Gaussian is skipped.
    - Radius: ``ceil(3 sqrt(lambda_max))`` with ``lambda_max = b + sqrt(max(b^2 - det, 0.01))``,
      ``b = (cov_xx + cov_yy) / 2`` (gsplat's ``_torch_impl``).
    - Tiles: 16 x 16 pixels. A Gaussian is evaluated at every pixel of every tile its bounding
      square touches (tile range ``[floor((m - r) / 16), ceil((m + r) / 16))``, clipped to the
      image); nowhere else. That tile granularity is part of the image (a pixel just outside the
      radius but inside a touched tile still gets the Gaussian's tail), so the reference applies
      the same mask.
    - Order: increasing depth, ties by index (a stable sort), front to back.
    - Per pixel and Gaussian: ``sigma = 0.5 d^T Q d`` with ``d`` the pixel centre minus the
      projected mean and ``Q`` the conic (inverse of ``cov2d``); ``alpha = min(0.99, o exp(-sigma))``;
      skipped when ``sigma < 0`` or ``alpha < 1/255``; the pixel stops *before* the Gaussian that
      would take the transmittance below ``1e-4`` (Inria's ``test_T < 0.0001``).
    - Output per pixel: ``acc = sum_i f_i alpha_i T_i`` for every feature channel (colour, labels,
      depth), ``alpha = 1 - T_final``, ``rgb = acc_rgb + T_final * background``.
    - Colour: ``max(SH(dir) + 0.5, 0)`` with ``dir`` = normalised ``mean - camera centre``
      (:mod:`dgh_avatar.sh`, Inria constants), or given colours as they are.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ..rotation import quat_to_matrix
from ..sh import num_sh_bases, sh_basis, sh_degree_from_bases

TILE_SIZE = 16
EPS2D = 0.3
ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4
FRUSTUM_CLAMP = 1.3  # J is evaluated with x/z, y/z clamped to 1.3x the half field of view
RADIUS_SIGMAS = 3.0
DET_MIN = 1e-10  # gsplat's clamp of the determinant before the conic


class Projection(NamedTuple):
    """Screen-space Gaussians of one camera (differentiable except ``radii``)."""

    means2d: Tensor  # [N, 2] pixels
    conics: Tensor  # [N, 3] (A, B, C) of the inverse 2D covariance [[A, B], [B, C]]
    depths: Tensor  # [N] camera-space z of the mean
    radii: Tensor  # [N] int32 pixels; 0 = culled
    cov2d: Tensor  # [N, 2, 2] with eps2d on the diagonal


def project_gaussians(
    means: Tensor,  # [N, 3] world
    quats: Tensor,  # [N, 4] wxyz, any norm
    scales: Tensor,  # [N, 3] activated standard deviations
    viewmat: Tensor,  # [4, 4] world -> camera
    K: Tensor,  # [3, 3]
    width: int,
    height: int,
    near: float = 0.01,
    far: float = 1e10,
    eps2d: float = EPS2D,
) -> Projection:
    """EWA projection of 3D Gaussians (see the module docstring for the rules)."""
    Wr = viewmat[:3, :3]  # W, world -> camera rotation
    t = viewmat[:3, 3]
    mc = means @ Wr.T + t  # [N, 3]
    rot = quat_to_matrix(quats)  # [N, 3, 3]

    tx, ty, tz = mc.unbind(-1)
    depth_ok = (tz > near) & (tz < far)
    # Culled Gaussians get a harmless z so that nothing below divides by zero (their values are
    # never used, but NaNs would leak into the gradients through torch.where).
    tzs = torch.where(depth_ok, tz, torch.ones_like(tz))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    extra = FRUSTUM_CLAMP - 1.0
    lim_x_pos = (width - cx) / fx + extra * tan_fovx
    lim_x_neg = cx / fx + extra * tan_fovx
    lim_y_pos = (height - cy) / fy + extra * tan_fovy
    lim_y_neg = cy / fy + extra * tan_fovy
    txc = tzs * torch.maximum(torch.minimum(tx / tzs, lim_x_pos), -lim_x_neg)
    tyc = tzs * torch.maximum(torch.minimum(ty / tzs, lim_y_pos), -lim_y_neg)
    # J = [[fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]] (x, y clamped). cov2d = J W Sigma W^T J^T with
    # Sigma = (R S)(R S)^T is computed as B B^T, B = J W R S ([N, 2, 3]); written with broadcasting
    # instead of batched 3x3 matmuls, which are slow on CPU for millions of tiny matrices.
    j0 = torch.stack([fx / tzs, torch.zeros_like(tzs), -fx * txc / tzs**2], -1)  # [N, 3]
    j1 = torch.stack([torch.zeros_like(tzs), fy / tzs, -fy * tyc / tzs**2], -1)
    JW = torch.stack([j0 @ Wr, j1 @ Wr], 1)  # [N, 2, 3]
    B = (JW[:, :, :, None] * rot[:, None, :, :]).sum(2) * scales[:, None, :]  # [N, 2, 3]
    a = (B[:, 0] * B[:, 0]).sum(-1) + eps2d
    b = (B[:, 0] * B[:, 1]).sum(-1)
    c = (B[:, 1] * B[:, 1]).sum(-1) + eps2d
    cov2d = torch.stack([a, b, b, c], -1).reshape(-1, 2, 2)
    det_raw = a * c - b * b
    det = det_raw.clamp_min(DET_MIN)
    conics = torch.stack([c / det, -b / det, a / det], -1)
    means2d = torch.stack([fx * tx / tzs + cx, fy * ty / tzs + cy], -1)

    with torch.no_grad():
        half = 0.5 * (a + c)
        lam = half + torch.sqrt(torch.clamp_min(half * half - det, 0.01))
        radius = torch.ceil(RADIUS_SIGMAS * torch.sqrt(lam))
        valid = depth_ok & (det_raw > 0) & torch.isfinite(radius)
        radius = torch.where(valid, radius, torch.zeros_like(radius))
        inside = ((means2d[:, 0] + radius > 0) & (means2d[:, 0] - radius < width)
                  & (means2d[:, 1] + radius > 0) & (means2d[:, 1] - radius < height))
        radius = torch.where(inside, radius, torch.zeros_like(radius))
        radii = radius.to(torch.int32)
    return Projection(means2d, conics, tz, radii, cov2d)


def gaussian_colors(
    means: Tensor,  # [N, 3]
    campos: Tensor,  # [3] camera centre, world
    sh: Tensor | None = None,  # [N, K, 3]
    colors: Tensor | None = None,  # [N, 3]
    sh_degree: int | None = None,
) -> Tensor:  # [N, 3]
    """Per-Gaussian RGB: ``max(SH(dir) + 0.5, 0)`` (``dir`` from the camera to the mean), or ``colors``."""
    if colors is not None:
        return colors
    if sh is None:
        raise ValueError("gaussian_colors: pass sh [N, K, 3] or colors [N, 3]")
    deg_avail = sh_degree_from_bases(sh.shape[1])
    deg = deg_avail if sh_degree is None else int(sh_degree)
    if deg > deg_avail:
        raise ValueError(f"sh_degree={deg} but sh has only {sh.shape[1]} coefficients (degree {deg_avail})")
    k = num_sh_bases(deg)
    dirs = means - campos.to(means.dtype)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    basis = sh_basis(dirs, deg)  # [N, k]
    return torch.clamp_min((basis[..., None] * sh[:, :k]).sum(1) + 0.5, 0.0)


@torch.no_grad()
def tile_ranges(
    means2d: Tensor,  # [N, 2]
    radii: Tensor,  # [N]
    width: int,
    height: int,
    tile_size: int = TILE_SIZE,
) -> tuple[Tensor, Tensor]:
    """Tile rectangle ``[min, max)`` (tile units, x then y) touched by each Gaussian's bounding square.

    Culled Gaussians (radius 0) get an empty rectangle.
    """
    tw = (width + tile_size - 1) // tile_size
    th = (height + tile_size - 1) // tile_size
    m = means2d.detach().to(torch.float64) / tile_size
    r = radii.to(torch.float64)[:, None] / tile_size
    lo = torch.floor(m - r).to(torch.int64)
    hi = torch.ceil(m + r).to(torch.int64)
    lim = torch.tensor([tw, th], dtype=torch.int64, device=m.device)
    lo = torch.minimum(torch.clamp_min(lo, 0), lim)
    hi = torch.minimum(torch.clamp_min(hi, 0), lim)
    dead = (radii <= 0)[:, None]
    lo = torch.where(dead, torch.zeros_like(lo), lo)
    hi = torch.where(dead, torch.zeros_like(hi), hi)
    return lo, hi


def composite_reference(
    means2d: Tensor,  # [N, 2]
    conics: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    features: Tensor,  # [N, C]
    depths: Tensor,  # [N] (sort key only)
    radii: Tensor,  # [N]
    width: int,
    height: int,
    tile_size: int = TILE_SIZE,
) -> tuple[Tensor, Tensor]:
    """Front-to-back alpha compositing of every pixel with every Gaussian whose tile rectangle covers it.

    Returns ``(acc [H, W, C], alpha [H, W])``; no background. Pixels are processed one tile at a
    time only to bound memory: each tile's pair matrix is ``[pixels, candidates]`` where the
    candidates are exactly the Gaussians whose rectangle contains the tile (the tile-granular
    mask of the module docstring), so the result is that of the all-pairs formula.
    """
    N, C = features.shape
    dtype = features.dtype
    dev = features.device
    acc = torch.zeros(height, width, C, dtype=dtype, device=dev)
    alpha = torch.zeros(height, width, dtype=dtype, device=dev)
    if N == 0:
        return acc, alpha
    lo, hi = tile_ranges(means2d, radii, width, height, tile_size)
    order = torch.argsort(depths.detach(), stable=True)  # front to back, ties by index
    lo_o, hi_o = lo[order], hi[order]
    tw = (width + tile_size - 1) // tile_size
    th = (height + tile_size - 1) // tile_size
    rows_acc = []
    rows_alpha = []
    for ty in range(th):
        y0, y1 = ty * tile_size, min(height, (ty + 1) * tile_size)
        in_row = (lo_o[:, 1] <= ty) & (ty < hi_o[:, 1])
        cols_acc = []
        cols_alpha = []
        for tx in range(tw):
            x0, x1 = tx * tile_size, min(width, (tx + 1) * tile_size)
            sel = order[in_row & (lo_o[:, 0] <= tx) & (tx < hi_o[:, 0])]
            h, w = y1 - y0, x1 - x0
            if sel.numel() == 0:
                cols_acc.append(torch.zeros(h, w, C, dtype=dtype, device=dev))
                cols_alpha.append(torch.zeros(h, w, dtype=dtype, device=dev))
                continue
            ys, xs = torch.meshgrid(torch.arange(y0, y1, device=dev), torch.arange(x0, x1, device=dev), indexing="ij")
            px = xs.reshape(-1).to(dtype) + 0.5
            py = ys.reshape(-1).to(dtype) + 0.5
            a_t, acc_t = _composite_pixels(px, py, means2d[sel], conics[sel], opacities[sel], features[sel])
            cols_acc.append(acc_t.reshape(h, w, C))
            cols_alpha.append(a_t.reshape(h, w))
        rows_acc.append(torch.cat(cols_acc, 1))
        rows_alpha.append(torch.cat(cols_alpha, 1))
    acc = torch.cat(rows_acc, 0)
    alpha = torch.cat(rows_alpha, 0)
    return acc, alpha


def _composite_pixels(px: Tensor, py: Tensor, m2d: Tensor, conic: Tensor, opac: Tensor, feat: Tensor):
    """Pixels [P] against depth-ordered Gaussians [M]: (alpha [P], acc [P, C])."""
    dx = px[:, None] - m2d[None, :, 0]  # [P, M]
    dy = py[:, None] - m2d[None, :, 1]
    sigma = 0.5 * (conic[None, :, 0] * dx * dx + conic[None, :, 2] * dy * dy) + conic[None, :, 1] * dx * dy
    raw = opac[None, :] * torch.exp(-sigma)
    a = torch.clamp_max(raw, ALPHA_MAX)
    with torch.no_grad():
        use = (sigma >= 0) & (a >= ALPHA_MIN)
    a = torch.where(use, a, torch.zeros_like(a))
    with torch.no_grad():
        # Transmittance after each Gaussian if it were composited; once it would fall below
        # T_MIN the pixel is done and neither that Gaussian nor any later one is added.
        keep = torch.cumprod(1.0 - a, dim=1) >= T_MIN
    a = torch.where(keep, a, torch.zeros_like(a))
    one_minus = 1.0 - a
    T_incl = torch.cumprod(one_minus, dim=1)
    T = torch.cat([torch.ones_like(T_incl[:, :1]), T_incl[:, :-1]], 1)  # before each Gaussian
    w = a * T
    return 1.0 - T_incl[:, -1], w @ feat
