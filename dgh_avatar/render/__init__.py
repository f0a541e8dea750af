"""Rendering: the differentiable Gaussian rasterizer (:mod:`.rasterize`, with a plain torch
reference in :mod:`.reference` and numba kernels in :mod:`.fast`), the strand ground-truth
renderer (:mod:`.strands`), a quick preview (:mod:`.preview`) and the empty-render diagnosis
(:mod:`.diagnose`).

``rasterize`` itself is imported from its module (``from dgh_avatar.render.rasterize import
rasterize``): the package attribute of that name is the submodule. Names are loaded lazily so that ``import dgh_avatar.render.preview`` does not compile kernels.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "render_cloud": ".rasterize",
    "RenderOutput": ".rasterize",
    "render_strands": ".strands",
    "render_preview": ".preview",
    "explain_empty_render": ".diagnose",
    "empty_render_message": ".diagnose",
    "EmptyRenderWarning": ".diagnose",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
