"""Stage II inference: hair strands of a frame -> a hair :class:`~dgh_avatar.gaussians.GaussianCloud`.

Convention:
    ``strands [S, V, 3]`` are world positions (metres, y up, avatar facing +z) in the frame the
    model was trained in (the strands the appearance dataset rendered). The model is implicit in
    position, so any strand count works for the neural methods (``full``, ``no_blend``,
    ``no_tangent_blend``); the vertex count must be the trained one (segment lengths and the
    curvature blending are per segment). The per-Gaussian baselines (``gs3d``, ``haircut``) need
    exactly the trained strands. The output has SH degree 3, pre-activation fields, and the extras
    ``"strand"`` and ``"segment"`` (int32) of every Gaussian, strand-major.

    ``view_origin`` is the camera centre the colour is predicted for (D is view dependent);
    ``None`` uses the front camera of the training rig: ``meta["default_view_origin"]``, the hair
    centre plus the rig's camera distance along +z (in front of the avatar's face). The hair
    volume carries the motion; ``pose`` (the frame's :class:`~dgh_avatar.motion.HeadPose`) is
    needed only by models with a canonical-root input (``cfg.pe_root > 0``, the shipped ``cpu``
    ones): they take ``roots [S, 3]``, each strand's root at the identity head pose, and derive
    them from ``pose`` when not given (roots are pinned to the scalp).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from .gaussians import GaussianCloud


class HairAppearance:
    def __init__(self, model, cfg, meta: dict, device="cpu"):
        self.model, self.cfg, self.meta = model.to(device), cfg, dict(meta)
        self.device = torch.device(device)
        self.meta.setdefault("preset", cfg.preset)
        self.meta.setdefault("method", cfg.method)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, device="cpu") -> "HairAppearance":
        """Load a ``dgh train appearance`` checkpoint (full training or exported copy)."""
        from .models.checkpoint import build_appearance_from_checkpoint, load_appearance_checkpoint

        ck = load_appearance_checkpoint(Path(path))
        model, cfg = build_appearance_from_checkpoint(ck)
        meta = {k: v for k, v in ck["meta"].items()}
        meta["step"] = int(ck["step"])
        meta["checkpoint"] = str(path)
        return cls(model, cfg, meta, device)

    @property
    def num_vertices(self) -> int:
        return int(self.meta["num_vertices"])

    def default_view_origin(self) -> np.ndarray:
        o = self.meta.get("default_view_origin")
        return np.asarray(o if o is not None else [0.0, 1.6, 2.0], np.float32)

    @property
    def needs_roots(self) -> bool:
        """Whether the model takes canonical strand roots (then pass ``pose`` or ``roots``)."""
        return self.cfg.uses_roots

    def gaussians(self, strands, view_origin=None, pose=None, roots=None) -> GaussianCloud:
        """Hair Gaussians of one frame (see the module docstring)."""
        from .models.appearance import _check_points, canonical_roots

        # tensors stay on their device (a GPU hair layer never copies its strands to the host)
        p = (strands.detach().float() if isinstance(strands, torch.Tensor) else torch.as_tensor(np.asarray(strands, np.float32))).to(self.device)
        p = _check_points(p)
        if p.shape[1] != self.num_vertices:
            raise ValueError(f"strands have {p.shape[1]} vertices but the appearance checkpoint was trained with "
                             f"{self.num_vertices} (resample the groom to {self.num_vertices} vertices)")
        origin = self.default_view_origin() if view_origin is None else view_origin
        if self.needs_roots and roots is None:
            if pose is None:
                raise ValueError("this appearance model takes the canonical strand roots: pass pose= (the frame's "
                                 "HeadPose) or roots= ([S, 3] roots at the identity pose)")
            roots = canonical_roots(p, pose)
        with torch.no_grad():
            out = self.model(p, torch.as_tensor(np.asarray(origin, np.float32)).to(self.device),
                             roots=roots)
        return out.to_cloud(p.shape[0], p.shape[1] - 1)
