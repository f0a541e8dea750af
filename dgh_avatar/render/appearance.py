"""Rendering a trained appearance model frame by frame: its output through the rasterizer, the
hair volumes it needs per frame (computed once), and image strips for reports. Shared by the
Stage II trainer and its evaluation."""
from __future__ import annotations

import numpy as np


def render_output(out, camera, background, backend: str = "auto"):
    """Rasterize an :class:`~dgh_avatar.models.appearance.AppearanceOutput` -> RenderOutput."""
    from .rasterize import rasterize

    return rasterize(out.means, out.quats, out.log_scales.exp(), out.opacities, sh=out.sh, camera=camera,
                     background=background, backend=backend, return_depth=False)


class VolumeCache:
    """Hair distance volumes per (split, frame), computed once (they do not depend on the weights)."""

    def __init__(self, model):
        self.model, self.cache = model, {}

    def get(self, key, points):
        if not hasattr(self.model, "hair_volume"):
            return None
        if key not in self.cache:
            self.cache[key] = self.model.hair_volume(points)
        return self.cache[key]


def image_strip(images) -> np.ndarray:
    """[H, W, 3] float images -> one uint8 row with 2-pixel grey gaps."""
    rows = []
    for i, im in enumerate(images):
        a = (np.clip(np.asarray(im, np.float32), 0, 1) * 255 + 0.5).astype(np.uint8)
        if i:
            rows.append(np.full((a.shape[0], 2, 3), 128, np.uint8))
        rows.append(a)
    return np.concatenate(rows, 1)
