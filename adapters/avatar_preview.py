"""Preview images of what the avatar adapter estimated or changed (PNG, written atomically).

Convention:
    Orthographic views of canonical clouds (metres, y up, faces +z): ``front`` looks along -z (the
    avatar's left hand on the image's right), ``side`` along -x (the face on the right). Each
    Gaussian is a depth-tested square of 2 px at its SH colour (degree 0, view independent):
    a thumbnail for checking axes, pivot and hair at a glance, not a render.
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from dgh_avatar.gaussians import GaussianCloud

MARK = (230, 30, 30)
GUIDE = (30, 120, 230)


def _colours(cloud: GaussianCloud) -> np.ndarray:
    from dgh_avatar.sh import C0

    c = cloud.sh[:, 0].detach().cpu().numpy().astype(np.float64) * C0 + 0.5
    return (np.clip(c, 0, 1) * 255).astype(np.uint8)


def ortho_view(points: np.ndarray, colours: np.ndarray, view: str, lo: np.ndarray, hi: np.ndarray,
               size: int = 320, background=(255, 255, 255)) -> tuple[np.ndarray, callable]:
    """``[size, size, 3]`` uint8 view of ``points [N, 3]`` inside the box ``lo..hi``, and the
    function mapping world points to pixel (col, row)."""
    a, depth_axis, sign = {"front": (0, 2, 1.0), "side": (2, 0, 1.0)}[view]
    ext = float(max(hi[a] - lo[a], hi[1] - lo[1])) * 1.05
    ca, cy = 0.5 * (lo[a] + hi[a]), 0.5 * (lo[1] + hi[1])

    def to_px(p: np.ndarray) -> np.ndarray:
        p = np.atleast_2d(p)
        u = ((p[:, a] - ca) * sign / ext + 0.5) * (size - 1)
        v = (0.5 - (p[:, 1] - cy) / ext) * (size - 1)
        return np.stack([u, v], 1)

    img = np.empty((size, size, 3), np.uint8)
    img[:] = background
    uv = np.round(to_px(points)).astype(np.int64)
    order = np.argsort(points[:, depth_axis])  # far first, near last (painter's order)
    for du in (0, 1):
        for dv in (0, 1):
            u, v = uv[order, 0] + du, uv[order, 1] + dv
            ok = (u >= 0) & (u < size) & (v >= 0) & (v < size)
            img[v[ok], u[ok]] = colours[order][ok]
    return img, to_px


def _cross(img: np.ndarray, uv: np.ndarray, colour=MARK, r: int = 6) -> None:
    u, v = int(round(uv[0])), int(round(uv[1]))
    H, W = img.shape[:2]
    for d in range(-r, r + 1):
        for du, dv in ((d, 0), (0, d)):
            x, y = u + du, v + dv
            if 0 <= x < W and 0 <= y < H:
                img[max(y - 1, 0):y + 1, max(x - 1, 0):x + 1] = colour


def _hline(img: np.ndarray, row: float, colour=GUIDE) -> None:
    r = int(round(row))
    if 0 <= r < img.shape[0]:
        img[r, ::3] = colour


def estimate_preview(path: str | os.PathLike, cloud: GaussianCloud, pivot: Sequence[float] | None,
                     profile: dict | None = None, band: Sequence[float] | None = None, title: str = "") -> None:
    """Front and side views of a canonical cloud with the pivot (red cross), the neck band (blue
    dotted lines) and, when given, the measured width profile (``{"y": [...], "width": [...]}``)
    as a third panel (width to the right, same heights). Written atomically as PNG."""
    from PIL import Image, ImageDraw

    from dgh_avatar.io_utils import atomic_write

    m = cloud.means.detach().cpu().numpy().astype(np.float64)
    o = cloud.opacities().detach().cpu().numpy()
    keep = o >= 0.05
    m, col = m[keep], _colours(cloud)[keep]
    lo, hi = np.quantile(m, 0.002, axis=0), np.quantile(m, 0.998, axis=0)
    panels = []
    for view in ("front", "side"):
        img, to_px = ortho_view(m, col, view, lo, hi)
        if band is not None:
            for y in band:
                _hline(img, to_px(np.array([[0.0, y, 0.0]]))[0, 1])
        if pivot is not None:
            _cross(img, to_px(np.asarray(pivot, np.float64)[None])[0])
        panels.append((img, to_px))
    if profile is not None:
        img = np.full_like(panels[0][0], 255)
        to_px = panels[0][1]
        ys = np.asarray(profile["y"], np.float64)
        ws = np.array([np.nan if w is None else w for w in profile["width"]], np.float64)
        wmax = np.nanmax(ws) if np.isfinite(ws).any() else 1.0
        rows = to_px(np.stack([np.zeros_like(ys), ys, np.zeros_like(ys)], 1))[:, 1]
        for r, w in zip(rows, ws):
            if np.isfinite(w) and 0 <= int(r) < img.shape[0]:
                img[int(r), :max(1, int(w / wmax * (img.shape[1] - 10)))] = (90, 90, 90)
        if pivot is not None:
            _hline(img, to_px(np.asarray(pivot, np.float64)[None])[0, 1], MARK)
        panels.append((img, to_px))
    out = np.concatenate([p[0] for p in panels], 1)
    im = Image.fromarray(out)
    if title:
        ImageDraw.Draw(im).text((4, 4), title, fill=(0, 0, 0))
    with atomic_write(path) as tmp:
        im.save(tmp, format="PNG")


def before_after_preview(path: str | os.PathLike, before: GaussianCloud, after: GaussianCloud,
                         strands: Sequence[np.ndarray] | None = None, title: str = "") -> None:
    """Front and side views of the head before (left pair) and after (right pair, with the new
    groom's strand points in their colours, or dark brown) a baked-hair change. PNG, atomic."""
    from PIL import Image, ImageDraw

    from dgh_avatar.io_utils import atomic_write

    mb = before.means.detach().cpu().numpy().astype(np.float64)
    top = np.quantile(mb[:, 1], 0.999)
    head = mb[:, 1] > top - 0.35  # the head and shoulders
    lo, hi = np.quantile(mb[head], 0.002, axis=0), np.quantile(mb[head], 0.998, axis=0)
    views = []
    for cloud, hair in ((before, None), (after, strands)):
        m = cloud.means.detach().cpu().numpy().astype(np.float64)
        col = _colours(cloud)
        if hair is not None and len(hair):
            hp = np.concatenate([np.asarray(s, np.float64) for s in hair])
            m = np.concatenate([m, hp])
            col = np.concatenate([col, np.tile(np.array([[70, 45, 30]], np.uint8), (len(hp), 1))])
        for view in ("front", "side"):
            views.append(ortho_view(m, col, view, lo, hi, size=260)[0])
    im = Image.fromarray(np.concatenate(views, 1))
    d = ImageDraw.Draw(im)
    d.text((4, 4), "before", fill=(0, 0, 0))
    d.text((2 * 260 + 4, 4), "after" + (f": {title}" if title else ""), fill=(0, 0, 0))
    with atomic_write(path) as tmp:
        im.save(tmp, format="PNG")
