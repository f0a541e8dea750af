"""A fast, dependency-free *preview* of a GaussianCloud: opaque depth-tested discs.

This is not the 3DGS rasterizer (no EWA footprint, no alpha compositing); it exists so that
commands can write a thumbnail in milliseconds. Colours are evaluated from the SH for the
camera's view directions, like the real renderer.
"""
from __future__ import annotations

import numpy as np
import torch

from ..camera import Camera
from ..gaussians import GaussianCloud
from ..io_utils import write_png
from ..sh import sh_to_rgb


def render_preview(cloud: GaussianCloud, camera: Camera, background=(1.0, 1.0, 1.0),
                   min_opacity: float = 0.05, max_radius_px: int = 6) -> np.ndarray:
    """Returns an ``[H, W, 3]`` uint8 image."""
    H, W = camera.height, camera.width
    img = np.empty((H, W, 3), np.float32)
    img[:] = np.asarray(background, np.float32)
    if len(cloud) == 0:
        return (img * 255 + 0.5).astype(np.uint8)
    with torch.no_grad():
        c = cloud.detach().to("cpu")
        keep = (c.opacities() >= min_opacity) & torch.isfinite(c.means).all(1)
        c = c.select(keep)
        uv, z = camera.project(c.means)
        dirs = torch.nn.functional.normalize(c.means - camera.position, dim=-1)
        rgb = sh_to_rgb(c.sh, dirs).clamp(0, 1).numpy()
        radius = (3.0 * c.scales().max(1).values * camera.K[0, 0] / z.clamp_min(1e-6)).numpy()
    uv, z = uv.numpy(), z.numpy()
    vis = (z > camera.near) & (uv[:, 0] > -max_radius_px) & (uv[:, 0] < W + max_radius_px) & \
          (uv[:, 1] > -max_radius_px) & (uv[:, 1] < H + max_radius_px)
    uv, z, rgb, radius = uv[vis], z[vis], rgb[vis], radius[vis]
    r_int = np.clip(np.round(radius), 0, max_radius_px).astype(np.int64)
    pix, dep, gid = [], [], []
    cx = np.floor(uv[:, 0]).astype(np.int64)
    cy = np.floor(uv[:, 1]).astype(np.int64)
    for r in np.unique(r_int):
        sel = np.nonzero(r_int == r)[0]
        oy, ox = np.mgrid[-r:r + 1, -r:r + 1]
        disc = (ox**2 + oy**2) <= r * r + r  # r = 0 is one pixel
        ox, oy = ox[disc], oy[disc]
        px = cx[sel, None] + ox[None]
        py = cy[sel, None] + oy[None]
        ok = (px >= 0) & (px < W) & (py >= 0) & (py < H)
        pix.append((py * W + px)[ok])
        dep.append(np.broadcast_to(z[sel, None], px.shape)[ok])
        gid.append(np.broadcast_to(sel[:, None], px.shape)[ok])
    if pix:
        pix, dep, gid = np.concatenate(pix), np.concatenate(dep), np.concatenate(gid)
        order = np.lexsort((dep, pix))  # by pixel, then nearest first
        pix, gid = pix[order], gid[order]
        first = np.ones(len(pix), bool)
        first[1:] = pix[1:] != pix[:-1]
        img.reshape(-1, 3)[pix[first]] = rgb[gid[first]]
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


save_png = write_png  # the name this module's callers use
