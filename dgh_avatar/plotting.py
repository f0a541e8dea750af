"""Tiny line plots with Pillow (loss curves, flow error per time step) -- no matplotlib dependency."""
from __future__ import annotations

import math
import os
from typing import Mapping, Sequence

import numpy as np

PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127)]


def _ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=raw)
    start = math.ceil(lo / step) * step
    return [start + i * step for i in range(int((hi - start) / step + 1e-9) + 1)]


def _fmt(v: float) -> str:
    if v == 0:
        return "0"
    a = abs(v)
    return f"{v:.0e}" if a < 1e-2 or a >= 1e5 else f"{v:.3g}"


def line_plot(series: Mapping[str, tuple[Sequence[float], Sequence[float]]], path: str | os.PathLike,
              title: str = "", xlabel: str = "", ylabel: str = "", log_y: bool = False,
              size: tuple[int, int] = (800, 480)) -> None:
    """Write a PNG with one line per named series ``name -> (x, y)``."""
    from PIL import Image, ImageDraw

    from .io_utils import atomic_write

    W, H = size
    L, R, T, B = 80, 170, 40, 55
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    xs_all, ys_all = [], []
    clean = {}
    for name, (x, y) in series.items():
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        ok = np.isfinite(x) & np.isfinite(y) & ((y > 0) if log_y else True)
        clean[name] = (x[ok], np.log10(y[ok]) if log_y else y[ok])
        xs_all.append(clean[name][0])
        ys_all.append(clean[name][1])
    xs = np.concatenate(xs_all) if xs_all else np.zeros(0)
    ys = np.concatenate(ys_all) if ys_all else np.zeros(0)
    if xs.size == 0:
        xs, ys = np.array([0.0, 1.0]), np.array([0.0, 1.0])
    x0, x1 = float(xs.min()), float(xs.max())
    y0, y1 = float(ys.min()), float(ys.max())
    if x1 <= x0:
        x1 = x0 + 1
    if y1 <= y0:
        y0, y1 = y0 - 0.5, y1 + 0.5
    pad = 0.05 * (y1 - y0)
    y0, y1 = y0 - pad, y1 + pad

    def px(x, y):
        return L + (x - x0) / (x1 - x0) * (W - L - R), H - B - (y - y0) / (y1 - y0) * (H - T - B)

    d.rectangle([L, T, W - R, H - B], outline=(0, 0, 0))
    for tx in _ticks(x0, x1):
        X, _ = px(tx, y0)
        d.line([X, H - B, X, H - B + 4], fill=(0, 0, 0))
        d.text((X - 12, H - B + 6), _fmt(tx), fill=(0, 0, 0))
    yt = [float(v) for v in range(math.floor(y0), math.ceil(y1) + 1)] if log_y else _ticks(y0, y1)
    for ty in yt:
        if not y0 <= ty <= y1:
            continue
        _, Y = px(x0, ty)
        d.line([L - 4, Y, W - R, Y], fill=(225, 225, 225))
        d.text((4, Y - 6), _fmt(10 ** ty if log_y else ty), fill=(0, 0, 0))
    d.text((L, 12), title, fill=(0, 0, 0))
    d.text(((L + W - R) // 2 - 3 * len(xlabel), H - 20), xlabel, fill=(0, 0, 0))
    d.text((4, T - 22), ylabel + (" (log)" if log_y else ""), fill=(0, 0, 0))
    for i, (name, (x, y)) in enumerate(clean.items()):
        col = PALETTE[i % len(PALETTE)]
        pts = [px(a, b) for a, b in zip(x, y)]
        if len(pts) > 1:
            d.line(pts, fill=col, width=2)
        elif pts:
            d.ellipse([pts[0][0] - 2, pts[0][1] - 2, pts[0][0] + 2, pts[0][1] + 2], fill=col)
        ly = T + 8 + 16 * i
        d.line([W - R + 10, ly + 6, W - R + 30, ly + 6], fill=col, width=3)
        d.text((W - R + 35, ly), name, fill=(0, 0, 0))
    with atomic_write(path) as tmp:
        img.save(tmp, format="PNG")
