"""Hair deformation metrics (paper section 4 and appendix B.3).

Convention:
    Positions are world coordinates in metres, ``pred`` and ``gt`` in correspondence
    (``[..., 3]``, the same point order, e.g. ``[T, S, V, 3]``). Distances are reported **in units
    of the groom's bounding-box diagonal** (``diag``, metres; :func:`bbox_diagonal` of the
    canonical groom), so that numbers compare across grooms (the paper's "normalized subjects").

    * L2 error: mean over points of the Euclidean distance ``|pred - gt|``, divided by ``diag``.
    * Chamfer distance: the mean nearest-neighbour distance from pred to gt and from gt to pred,
      averaged (``0.5 * (a + b)``); **not squared** unless ``squared=True`` (then mean squared
      distances, divided by ``diag**2``). Computed per frame on the point sets (no correspondence).
    * Flow error at step t (appendix B.3): ``mean_i |(P_i^{t+1} - P_i^t) - (G_i^{t+1} - G_i^t)|``,
      divided by ``diag``; :func:`flow_error_per_step` returns it for t = 0 .. T-2.
    * Penetration: share of hair points with body SDF < 0 (inside the body), a fraction in [0, 1].
"""
from __future__ import annotations

from typing import Callable

import numpy as np

UNITS = {
    "l2": "mean per-point Euclidean distance / groom bounding-box diagonal",
    "chamfer": "0.5 * (mean NN distance pred->gt + gt->pred), not squared, / groom bounding-box diagonal",
    "flow": "mean over frames of mean_i |(P^{t+1}-P^t) - (G^{t+1}-G^t)| / groom bounding-box diagonal",
    "penetration": "share of hair points with body SDF < 0 (fraction of points)",
}


def _check_pair(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p, g = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if p.shape != g.shape or p.shape[-1] != 3:
        raise ValueError(f"pred and gt must have the same shape [..., 3], got {list(p.shape)} and {list(g.shape)}")
    return p, g


def _check_diag(diag: float) -> float:
    diag = float(diag)
    if not (np.isfinite(diag) and diag > 0):
        raise ValueError(f"diag must be a positive length, got {diag}")
    return diag


def bbox_diagonal(points: np.ndarray) -> float:
    """Length of the axis-aligned bounding-box diagonal of ``points [..., 3]`` (metres)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if p.shape[0] == 0:
        raise ValueError("bbox_diagonal of an empty point set")
    return float(np.linalg.norm(p.max(0) - p.min(0)))


def l2_error(pred: np.ndarray, gt: np.ndarray, diag: float = 1.0) -> float:
    """Mean per-point Euclidean distance / diag."""
    p, g = _check_pair(pred, gt)
    return float(np.linalg.norm(p - g, axis=-1).mean() / _check_diag(diag))


def chamfer_distance(a: np.ndarray, b: np.ndarray, diag: float = 1.0, squared: bool = False) -> float:
    """Symmetric Chamfer distance of point sets ``a [N, 3]`` and ``b [M, 3]`` (see module docstring)."""
    from scipy.spatial import cKDTree

    a = np.asarray(a, np.float64).reshape(-1, 3)
    b = np.asarray(b, np.float64).reshape(-1, 3)
    if a.shape[0] == 0 or b.shape[0] == 0:
        raise ValueError("chamfer_distance of an empty point set")
    da, _ = cKDTree(b).query(a, k=1)
    db, _ = cKDTree(a).query(b, k=1)
    diag = _check_diag(diag)
    if squared:
        return float(0.5 * ((da ** 2).mean() + (db ** 2).mean()) / diag ** 2)
    return float(0.5 * (da.mean() + db.mean()) / diag)


def chamfer_distance_reference(a: np.ndarray, b: np.ndarray, diag: float = 1.0, squared: bool = False) -> float:
    """Brute-force Chamfer distance (small inputs; the reference for tests)."""
    a = np.asarray(a, np.float64).reshape(-1, 3)
    b = np.asarray(b, np.float64).reshape(-1, 3)
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    if squared:
        return float(0.5 * ((d.min(1) ** 2).mean() + (d.min(0) ** 2).mean()) / diag ** 2)
    return float(0.5 * (d.min(1).mean() + d.min(0).mean()) / diag)


def chamfer_sequence(pred: np.ndarray, gt: np.ndarray, diag: float = 1.0, squared: bool = False) -> np.ndarray:
    """Per-frame Chamfer distance of ``[T, ..., 3]`` sequences -> [T]."""
    p, g = _check_pair(pred, gt)
    return np.array([chamfer_distance(p[t], g[t], diag, squared) for t in range(p.shape[0])])


def l2_per_frame(pred: np.ndarray, gt: np.ndarray, diag: float = 1.0) -> np.ndarray:
    """[T, ..., 3] -> [T] mean per-point distance per frame / diag."""
    p, g = _check_pair(pred, gt)
    d = np.linalg.norm(p - g, axis=-1)
    return d.reshape(d.shape[0], -1).mean(1) / _check_diag(diag)


def flow_error_per_step(pred: np.ndarray, gt: np.ndarray, diag: float = 1.0) -> np.ndarray:
    """[T, ..., 3] sequences -> [T-1]: ``f_t = mean_i |(P^{t+1}_i - P^t_i) - (G^{t+1}_i - G^t_i)| / diag``."""
    p, g = _check_pair(pred, gt)
    if p.shape[0] < 2:
        raise ValueError("flow error needs at least 2 frames")
    e = np.linalg.norm(np.diff(p, axis=0) - np.diff(g, axis=0), axis=-1)
    return e.reshape(e.shape[0], -1).mean(1) / _check_diag(diag)


def flow_error(pred: np.ndarray, gt: np.ndarray, diag: float = 1.0) -> float:
    return float(flow_error_per_step(pred, gt, diag).mean())


def penetration_rate(points: np.ndarray, sdf: Callable[[np.ndarray], np.ndarray] | np.ndarray) -> float:
    """Share of ``points [..., 3]`` with body SDF < 0; ``sdf`` is a function of points [N, 3] or precomputed values."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if p.shape[0] == 0:
        raise ValueError("penetration_rate of an empty point set")
    d = np.asarray(sdf(p) if callable(sdf) else sdf, np.float64).reshape(-1)
    if d.shape[0] != p.shape[0]:
        raise ValueError(f"{d.shape[0]} SDF values for {p.shape[0]} points")
    return float((d < 0).mean())


# ---------------------------------------------------------------------- image metrics (Stage II)
# Convention: images are float tensors or arrays [H, W, 3] (or [B, H, W, 3]) with values in [0, 1]
# (8-bit sRGB values / 255, as the appearance dataset stores them); ``data_range`` is 1.
IMAGE_UNITS = {
    "psnr": "dB, 10 log10(1 / MSE) over all pixels and channels of the full frame (background included)",
    "psnr_mask": "dB, the same MSE taken only over pixels whose ground-truth hair coverage is > 0.5 after a 3x3 dilation",
    "ssim": "SSIM (pytorch-msssim, 11x11 Gaussian window, sigma 1.5), full frame",
    "lpips": "LPIPS (AlexNet, v0.1 linear layers), lower is better; null when the weights are not installed",
}


def _image_tensor(x):
    import torch

    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x).float()
    if t.dim() == 3:
        t = t[None]
    if t.dim() != 4 or t.shape[-1] != 3:
        raise ValueError(f"images must be [H, W, 3] or [B, H, W, 3], got {list(t.shape)}")
    return t


def psnr(pred, gt, mask=None) -> float:
    """PSNR in dB of images in [0, 1]; ``mask [H, W]`` (bool or weights) restricts the MSE to those pixels."""
    import torch

    p, g = _image_tensor(pred), _image_tensor(gt)
    if p.shape != g.shape:
        raise ValueError(f"pred {list(p.shape)} and gt {list(g.shape)} differ")
    se = (p - g).pow(2)
    if mask is None:
        mse = float(se.mean())
    else:
        m = torch.as_tensor(np.asarray(mask) if not isinstance(mask, torch.Tensor) else mask).float()
        m = m.reshape(p.shape[:-1] if m.dim() == p.dim() - 1 else p.shape[1:-1]).expand(p.shape[:-1])
        if float(m.sum()) <= 0:
            raise ValueError("psnr: the mask is empty")
        mse = float((se * m[..., None]).sum() / (3 * m.sum()))
    return float("inf") if mse <= 0 else float(10.0 * np.log10(1.0 / mse))


def ssim(pred, gt) -> float:
    """SSIM of images in [0, 1] (pytorch-msssim, data_range 1)."""
    from pytorch_msssim import ssim as _ssim

    p, g = _image_tensor(pred), _image_tensor(gt)
    return float(_ssim(p.permute(0, 3, 1, 2), g.permute(0, 3, 1, 2), data_range=1.0, size_average=True))


def ssim_loss(pred, gt):
    """Differentiable ``1 - SSIM`` of [H, W, 3] tensors (the training term)."""
    from pytorch_msssim import ssim as _ssim

    return 1.0 - _ssim(pred.permute(2, 0, 1)[None], gt.permute(2, 0, 1)[None], data_range=1.0, size_average=True)


_LPIPS_CACHE: dict = {}


def lpips_weight_paths():
    """(AlexNet backbone, LPIPS linear layers) in the standard torch hub cache, or None for each missing one."""
    from pathlib import Path

    import torch.hub

    d = Path(torch.hub.get_dir()) / "checkpoints"
    alex = d / "alexnet-owt-7be5be79.pth"
    lin = next((d / n for n in ("lpips_alex.pth", "alex.pth", "lpips_v0.1_alex.pth") if (d / n).is_file()), None)
    return (alex if alex.is_file() else None), lin


def lpips_available() -> bool:
    a, b = lpips_weight_paths()
    return a is not None and b is not None


def _lpips_net():
    """AlexNet feature layers + LPIPS linear heads from local weights (no torchvision needed)."""
    import torch
    from torch import nn

    if "net" in _LPIPS_CACHE:
        return _LPIPS_CACHE["net"]
    alex_path, lin_path = lpips_weight_paths()
    if alex_path is None or lin_path is None:
        _LPIPS_CACHE["net"] = None
        return None
    convs = nn.ModuleList([nn.Conv2d(3, 64, 11, 4, 2), nn.Conv2d(64, 192, 5, 1, 2), nn.Conv2d(192, 384, 3, 1, 1),
                           nn.Conv2d(384, 256, 3, 1, 1), nn.Conv2d(256, 256, 3, 1, 1)])
    sd = torch.load(alex_path, map_location="cpu", weights_only=True)
    for conv, idx in zip(convs, (0, 3, 6, 8, 10)):  # torchvision alexnet.features indices
        conv.weight.data.copy_(sd[f"features.{idx}.weight"])
        conv.bias.data.copy_(sd[f"features.{idx}.bias"])
    lsd = torch.load(lin_path, map_location="cpu", weights_only=True)
    lins = [lsd[f"lin{i}.model.1.weight"].float() for i in range(5)]  # [1, C, 1, 1]
    net = (convs.eval(), lins)
    _LPIPS_CACHE["net"] = net
    return net


def lpips(pred, gt, differentiable: bool = False):
    """LPIPS (AlexNet) of images in [0, 1], or None when the weights are not in the torch hub cache."""
    import torch
    import torch.nn.functional as F

    net = _lpips_net()
    if net is None:
        return None
    convs, lins = net
    p, g = _image_tensor(pred), _image_tensor(gt)
    shift = torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1)
    scale = torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1)

    def feats(x):
        h = ((x.permute(0, 3, 1, 2) * 2 - 1) - shift) / scale
        out = []
        for i, conv in enumerate(convs):
            if i in (1, 2):
                h = F.max_pool2d(h, 3, 2)
            h = F.relu(conv(h))
            out.append(h)
        return out

    with torch.set_grad_enabled(differentiable):
        total = 0.0
        for a, b, w in zip(feats(p), feats(g), lins):
            a = a / (a.norm(dim=1, keepdim=True) + 1e-10)
            b = b / (b.norm(dim=1, keepdim=True) + 1e-10)
            total = total + ((a - b) ** 2 * w).sum(1).mean((1, 2))
        total = total.mean()
    return total if differentiable else float(total)
