"""Why a render came out empty: one line with the likely cause, instead of a silent blank image.

A render is *empty* when its alpha stays below :data:`EMPTY_ALPHA` (1 %) at every pixel although
Gaussians were given. The usual causes, checked in this order against the camera:

    - no finite means (NaN / inf everywhere);
    - every mean behind the camera (z <= 0): the camera looks away from the scene, or stands
      inside it (its centre lies within the scene's bounding box);
    - every mean culled by the clip planes: ``z <= near`` or ``z >= far`` (a far plane of 100 and
      a scene in millimetres, a near plane of 0.01 and a scene 0.001 units across);
    - nothing within the field of view (the scene is off to the side);
    - the Gaussians that are on screen are nearly transparent.

Each message also says where the scene is (its depth range and extent, in scene units) so that a
units mismatch (a capture in centimetres seen from a camera placed for metres) is visible.

Convention: depths are camera-space ``z`` (OpenCV, :mod:`dgh_avatar.camera`); "scene units" are
those of the means.
"""
from __future__ import annotations

import warnings

import numpy as np
import torch

from ..camera import Camera

EMPTY_ALPHA = 0.01  # a render whose alpha stays below this everywhere counts as empty


class EmptyRenderWarning(UserWarning):
    """A render of a non-empty set of Gaussians came out (nearly) blank; the message says why."""


def _numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double().numpy()
    return np.asarray(x, np.float64)


def _g(x: float) -> str:
    return f"{x:.3g}"


def is_empty(alpha, threshold: float = EMPTY_ALPHA) -> bool:
    """Whether ``alpha`` (``[H, W]`` or a batch ``[B, H, W]``) stays below ``threshold`` everywhere."""
    a = alpha.detach() if isinstance(alpha, torch.Tensor) else torch.as_tensor(np.asarray(alpha))
    return a.numel() == 0 or float(a.max()) < threshold


def explain_empty_render(means, camera: Camera, opacities=None) -> str:
    """The likely reason why ``means`` [N, 3] (world) show nothing in ``camera`` (one line).

    ``opacities`` [N] (activated, in [0, 1]) lets it name transparency as the cause. It does not
    render: call it when :func:`is_empty` says a render was blank (:func:`empty_render_message`
    does both)."""
    m = _numpy(means).reshape(-1, 3)
    n = len(m)
    if n == 0:
        return "no Gaussians were given"
    ok = np.isfinite(m).all(1)
    if not ok.any():
        return f"all {n} Gaussian means are non-finite (NaN or inf)"
    m = m[ok]
    V = camera.viewmat.double().numpy()
    z = m @ V[2, :3] + V[2, 3]
    lo, hi = m.min(0), m.max(0)
    ext = float(np.linalg.norm(hi - lo))
    eye = camera.position.double().numpy()
    inside = bool(np.all(eye >= lo) and np.all(eye <= hi))
    where = (f"the scene spans depth {_g(z.min())} to {_g(z.max())} and is {_g(ext)} across (scene units), "
             f"its centre {_g(float(np.linalg.norm(0.5 * (lo + hi) - eye)))} from the camera")
    behind = z <= 0
    if behind.all():
        if inside:
            return (f"the camera is inside the scene and all {len(m)} Gaussians are behind it ({where}); "
                    "the scene may be in other units than the camera assumes: frame it from its bounds")
        return f"all {len(m)} Gaussians are behind the camera: it looks away from the scene ({where})"
    near_cut = ~behind & (z <= camera.near)
    far_cut = z >= camera.far
    vis = ~(behind | near_cut | far_cut)
    on = np.zeros(len(m), bool)
    if vis.any():
        uv, _ = camera.project(torch.from_numpy(m[vis]).float())
        uv = uv.double().numpy()
        on[vis] = (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    off = vis & ~on
    inside_note = "; the camera is inside the scene" if inside else ""
    if not on.any():
        clipped = int(near_cut.sum() + far_cut.sum())
        parts = []
        if near_cut.any():
            parts.append(f"{int(near_cut.sum())} nearer than near={_g(camera.near)}")
        if far_cut.any():
            parts.append(f"{int(far_cut.sum())} beyond far={_g(camera.far)}")
        if behind.any():
            parts.append(f"{int(behind.sum())} behind the camera")
        if off.any():
            parts.append(f"{int(off.sum())} in front but outside the image")
        if not off.any():
            head = f"all {len(m)} Gaussians are culled by the clip planes"
        elif clipped == 0:
            head = "no Gaussian in front of the camera falls within the image: the scene is outside the field of view"
        else:
            head = f"no Gaussian is drawn: the clip planes cull {clipped} of {len(m)}, the rest are behind or out of view"
        if clipped >= int(off.sum()):
            hint = ("the scene may be in other units than the clip planes assume: set near/far from its bounds "
                    "(dgh render --near/--far, Camera.framing)")
        else:
            hint = "frame it (point the camera at its centre)"
        return f"{head} ({', '.join(parts)}; {where}{inside_note}); {hint}"
    note = inside_note
    if opacities is not None:
        op = _numpy(opacities).reshape(-1)[ok][on]
        op = op[np.isfinite(op)]
        if len(op) and float(op.max()) < 2 * EMPTY_ALPHA:
            return (f"the {int(on.sum())} Gaussians within the image are nearly transparent (opacity at most "
                    f"{_g(float(op.max()))}){note}")
    return (f"the {int(on.sum())} Gaussians within the image add up to alpha below {EMPTY_ALPHA:g} everywhere "
            f"(faint or tiny at this distance: {where}){note}")


def empty_render_message(alpha, means, camera: Camera, opacities=None,
                         threshold: float = EMPTY_ALPHA) -> str | None:
    """``None`` when the render has content (or no Gaussians were given), else one line:
    ``"empty render (alpha < 1% everywhere): <reason>"``."""
    if len(means) == 0 or not is_empty(alpha, threshold):
        return None
    return f"empty render (alpha < {100 * threshold:g}% everywhere): {explain_empty_render(means, camera, opacities)}"


def warn_if_empty(alpha, means, camera: Camera, opacities=None, stacklevel: int = 3) -> str | None:
    """:func:`empty_render_message`, also issued as an :class:`EmptyRenderWarning`."""
    msg = empty_render_message(alpha, means, camera, opacities)
    if msg is not None:
        warnings.warn(msg, EmptyRenderWarning, stacklevel=stacklevel)
    return msg
