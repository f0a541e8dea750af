"""What the viewer shows: a PLY, a sequence folder of PLYs, or a live :class:`LayeredAvatar`.

Every source answers :meth:`frame` with a :class:`ViewFrame`: the merged cloud (``extras
["layer"]`` int32 ids, body = 0; a PLY without it counts as all body), the layer names, and the
hair polylines for the strands render mode.

Convention:
    - Strands of a live avatar are the hair layers' ``LayerFrame.strands`` ([S, V, 3]).
    - A PLY has no strands: each non-body Gaussian becomes a line segment along its local x axis,
      ``mean +- scale_x * x_axis``, which is the segment it was made from under the ``"half"``
      length rule (DESIGN section 4); other length rules draw shorter or longer segments.
"""
from __future__ import annotations

import json
import time
from collections import OrderedDict
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from dgh_avatar.gaussians import LAYER_KEY


class ViewFrame(NamedTuple):
    cloud: object  # GaussianCloud, extras["layer"] int32 [N]
    segments: np.ndarray | None  # [M, 2, 3] hair line segments (None: derive from hair Gaussians)
    key: tuple  # identity of this frame's content (the renderer caches on it)


def layer_ids(cloud) -> np.ndarray:
    lab = cloud.extras.get(LAYER_KEY)
    if lab is None:
        return np.zeros(len(cloud), np.int32)
    return np.asarray(lab.cpu().numpy() if isinstance(lab, torch.Tensor) else lab).astype(np.int32).reshape(-1)


def gaussian_segments(cloud, mask: np.ndarray | None = None) -> np.ndarray:
    """``[M, 2, 3]`` segments ``mean +- scale_x * x_axis`` of the (masked) Gaussians."""
    idx = np.nonzero(mask)[0] if mask is not None else np.arange(len(cloud))
    if len(idx) == 0:
        return np.zeros((0, 2, 3), np.float32)
    t = torch.from_numpy(idx)
    with torch.no_grad():
        means = cloud.means[t].float()
        axis = cloud.rotations()[t][:, :, 0].float()  # local x in world
        half = cloud.scales()[t][:, :1].float()
    return torch.stack([means - half * axis, means + half * axis], 1).numpy().astype(np.float32)


def strand_segments(strands: np.ndarray) -> np.ndarray:
    """Polylines [S, V, 3] -> segments [S (V-1), 2, 3]."""
    P = np.asarray(strands, np.float32)
    return np.stack([P[:, :-1], P[:, 1:]], 2).reshape(-1, 2, 3)


class PlySource:
    """One 3DGS PLY (one frame)."""

    live = False

    def __init__(self, path):
        from dgh_avatar.adapters.ply import read_ply

        self.path = Path(path)
        self.cloud = read_ply(self.path, drop_nonfinite=True)
        self.num_frames, self.fps = 1, 30.0
        self.layers = {0: "body", 1: "hair"} if (layer_ids(self.cloud) > 0).any() else {0: "body"}

    def frame(self, index: int = 0, pose=None) -> ViewFrame:
        return ViewFrame(self.cloud, None, ("ply", str(self.path)))


class SequenceSource:
    """A folder of per-frame PLYs (``manifest.json`` from :meth:`LayeredAvatar.export_sequence` or
    ``dgh animate`` gives the order, fps and layer names; otherwise the sorted ``*.ply``), or a layered
    folder (``"layout": "layered"``: the body once, the hair per frame; ``adapters/compressed_ply.py``)."""

    live = False

    def __init__(self, folder, cache: int = 8):
        from dgh_avatar.run_folder import check_complete

        folder = Path(folder)
        check_complete(folder)  # an interrupted run's frames are partial (INCOMPLETE marker)
        self.folder = folder
        self.fps = 30.0
        names = None
        ids = None
        man = folder / "manifest.json"
        self._layered = None
        if man.exists():
            info = json.loads(man.read_text())
            if isinstance(info, dict) and info.get("layout") == "layered":  # body once + layers per frame
                from dgh_avatar.adapters.compressed_ply import read_layered_sequence

                self._layered = read_layered_sequence(folder)
                info = {**info, "frames": [f"frame {i}" for i in range(self._layered.num_frames)]}
            names = info.get("frames")
            self.fps = float(info.get("fps") or 30.0)
            ids = info.get("layers")
        self.files = [folder / n for n in names] if names else sorted(folder.glob("*.ply"))
        if not self.files:
            raise ValueError(f"{folder}: no .ply frames")
        self.num_frames = len(self.files)
        self.layers = {int(v): str(k) for k, v in ids.items()} if isinstance(ids, dict) else {0: "body", 1: "hair"}
        self._cache: OrderedDict[int, object] = OrderedDict()
        self._cache_size = max(int(cache), 1)

    def cloud(self, index: int):
        from dgh_avatar.adapters.ply import read_ply

        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        c = self._layered.frame(index) if self._layered is not None else read_ply(self.files[index], drop_nonfinite=True)
        self._cache[index] = c
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return c

    def frame(self, index: int = 0, pose=None) -> ViewFrame:
        index = int(np.clip(index, 0, self.num_frames - 1))
        return ViewFrame(self.cloud(index), None, ("seq", str(self.folder), index))


# The live viewer keeps the canonical hair-volume features of the fast appearance path (one volume per
# groom, not per frame): about 0.12 s a frame less at 2k strands, for 44.1 dB worst-case against the
# per-frame features on tests/test_fast_appearance.py's held-out check (the library default is "frame").
LIVE_APPEARANCE_FEATURES = "canonical"


def set_appearance_features(avatar, features: str) -> int:
    """Rebuild the fast appearance path of every hair layer of ``avatar`` with ``features``
    (:class:`~dgh_avatar.fast_appearance.FastAppearanceConfig`); returns how many layers changed."""
    import dataclasses

    from dgh_avatar.fast_appearance import FastHairAppearance

    changed = 0
    for layer in getattr(avatar, "layers", {}).values():
        app = getattr(layer, "appearance", None)
        if isinstance(app, FastHairAppearance) and app.config.features != features:
            cfg = dataclasses.replace(app.config, features=features)
            layer.appearance = FastHairAppearance(app.reference, app.canonical.cpu().numpy(), cfg)
            changed += 1
    return changed


class LiveSource:
    """A :class:`~dgh_avatar.layer.LayeredAvatar` stepped once per displayed frame.

    The pose comes from ``motion[index]`` (a :class:`~dgh_avatar.motion.HeadMotion`) or from the
    caller (mouse / keys). Recurrent hair layers see the poses in display order, so the hair keeps
    moving while the head is held still.
    """

    live = True

    def __init__(self, avatar, motion=None, appearance_features: str | None = LIVE_APPEARANCE_FEATURES):
        self.avatar = avatar
        if appearance_features is not None:
            set_appearance_features(avatar, appearance_features)
        self.motion = motion
        self.num_frames = len(motion) if motion is not None else 1
        self.fps = float(motion.fps) if motion is not None else 30.0
        self.layers = {int(v): str(k) for k, v in avatar.layer_ids.items()}
        self.step_seconds = 0.0
        self._count = 0
        avatar.reset()

    def pose_for(self, index: int, pose=None):
        from dgh_avatar.motion import HeadPose

        if pose is not None:
            return pose
        if self.motion is not None:
            return self.motion[int(np.clip(index, 0, self.num_frames - 1))]
        return HeadPose.identity()

    def frame(self, index: int = 0, pose=None) -> ViewFrame:
        t = time.perf_counter()
        with torch.no_grad():
            cloud, frames = self.avatar.step(self.pose_for(index, pose))
        strands = [f.strands for f in frames.values() if f.strands is not None]
        segs = np.concatenate([strand_segments(s) for s in strands]) if strands else np.zeros((0, 2, 3), np.float32)
        self.step_seconds = time.perf_counter() - t
        self._count += 1
        return ViewFrame(cloud, segs, ("live", self._count))


def open_source(path=None, avatar=None, motion=None):
    """A source for a PLY file, a sequence folder, or (``avatar`` given) a live avatar."""
    if avatar is not None:
        return LiveSource(avatar, motion)
    if path is None:
        raise ValueError("open_source: give a path or an avatar")
    p = Path(path)
    if p.is_dir():
        return SequenceSource(p)
    if p.is_file():
        return PlySource(p)
    raise FileNotFoundError(f"{p}: no such file or folder")


def toy_live_avatar(strands: int = 300, body_gaussians: int = 20000, style: str = "straight", seed: int = 0,
                    vertices: int = 24):
    """The built-in toy avatar with the rigid hair layer (used until a learned model is available)."""
    from dgh_avatar.layer import LayeredAvatar, RigidHairLayer
    from dgh_avatar.toy import make_groom, toy_body, toy_body_gaussians

    body = toy_body()
    groom = make_groom(style, strands, vertices, seed=seed, body=body)
    return LayeredAvatar(toy_body_gaussians(body, body_gaussians, seed), {"hair": RigidHairLayer(groom)})
