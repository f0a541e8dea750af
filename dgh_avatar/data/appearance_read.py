"""Reader of one split of an appearance dataset (layout in :mod:`dgh_avatar.data.appearance`):
:class:`AppearanceDataset` and its :class:`AppearanceSample`."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..io_utils import read_npz, reading


class AppearanceSample(NamedTuple):
    image: np.ndarray  # [H, W, 3] float32 in [0, 1] (sRGB values)
    mask: np.ndarray  # [H, W] float32 hair coverage
    camera: object  # Camera
    frame: int  # index within the split
    view: int
    points: np.ndarray  # [S, V, 3] float32 hair positions of the frame
    body_mask: np.ndarray | None  # [H, W] float32 or None


def _reading(path: Path, what: str):
    """:func:`dgh_avatar.io_utils.reading` with this reader's error type."""
    return reading(path, what, AppearanceDatasetError)


class AppearanceDataset:
    """Reader of one split. ``ds[i]`` is frame ``i // views``, view ``i % views``."""

    def __init__(self, root: str | os.PathLike, split: str = "train", require_complete: bool = True) -> None:
        from ..camera import Camera

        if split not in SPLITS:
            raise AppearanceDatasetError(f"split must be one of {SPLITS}, got {split!r}")
        self.root = Path(root)
        mpath = self.root / "manifest.json"
        if not mpath.exists():
            raise AppearanceDatasetError(f"{self.root}: no manifest.json (not an appearance dataset)")
        with _reading(mpath, "manifest"):
            try:
                self.manifest = json.loads(mpath.read_text())
            except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
                raise AppearanceDatasetError(f"{mpath}: unreadable manifest ({e})") from None
            if not isinstance(self.manifest, dict):
                raise AppearanceDatasetError(f"{mpath}: the manifest is a JSON {type(self.manifest).__name__}, "
                                             "not an object")
            if self.manifest.get("format") != FORMAT:
                raise AppearanceDatasetError(f"{mpath}: format {self.manifest.get('format')!r}, expected {FORMAT!r}")
            if require_complete and not self.manifest.get("complete"):
                raise AppearanceDatasetError(f"{self.root}: dataset is incomplete (rendering was interrupted); "
                                             "run the writer again to finish it")
            self.split = split
            self.config = AppearanceConfig.from_dict(self.manifest["config"])
            info = self.manifest["splits"][split]
            self.num_frames = int(info["frames"])
            self.num_views = int(info["views"])
            if self.num_frames < 1 or self.num_views < 1:
                raise AppearanceDatasetError(f"{mpath}: split {split!r} has {self.num_frames} frames of "
                                             f"{self.num_views} views")
        d = self.root / split
        spath = d / "sequence.npz"
        z = read_npz(spath, AppearanceDatasetError, "split strands npz")
        with _reading(spath, "split strands npz"):
            self.points = z["points"]  # [T, S, V, 3]
            self.colors = z["colors"]
            self.source_frames = z["source_frames"]
            self._motion_arrays = {k: z[k] for k in ("rotvecs", "translations", "pivot", "fps") if k in z}
            T = self.points.shape[0] if self.points.ndim == 4 else -1
            if T < self.num_frames or self.points.shape[1:2] == (0,) or self.points.shape[-1] != 3:
                raise AppearanceDatasetError(f"{spath}: points {list(self.points.shape)}, expected "
                                             f"[T >= {self.num_frames}, S, V, 3]")
            if not np.isfinite(self.points).all():
                raise AppearanceDatasetError(f"{spath}: points hold NaN or Inf")
            self.roots = self._canonical_roots()
        cpath = d / "cameras.json"
        with _reading(cpath, "camera list"):
            try:
                cj = json.loads(cpath.read_text())
            except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
                raise AppearanceDatasetError(f"{cpath}: cannot read the cameras ({e})") from None
            self.per_frame_cameras = bool(cj["per_frame"])
            if self.per_frame_cameras:
                self._cams = [[Camera.from_dict(c) for c in vs] for vs in cj["cameras"]]
                counts = {len(vs) for vs in self._cams}
                if len(self._cams) < self.num_frames or min(counts, default=0) < self.num_views:
                    raise AppearanceDatasetError(f"{cpath}: {len(self._cams)} frames of {sorted(counts)} cameras "
                                                 f"for {self.num_frames} frames of {self.num_views} views")
            else:
                self._cams = [Camera.from_dict(c) for c in cj["cameras"]]
                if len(self._cams) < self.num_views:
                    raise AppearanceDatasetError(f"{cpath}: {len(self._cams)} cameras for {self.num_views} views")
            self.kinds = cj.get("kinds")

    def _canonical_roots(self) -> np.ndarray:
        """Canonical strand roots [S, 3]: frame 0's roots moved back by its head pose (the roots are
        pinned to the scalp), or frame 0's roots as they are when the sequence has no poses."""
        from ..models.appearance import canonical_roots

        m = self.motion()
        return canonical_roots(self.points[0], None if m is None else m[0])

    def __len__(self) -> int:
        return self.num_frames * self.num_views

    def motion(self):
        """HeadMotion of the rendered frames, or None when the sequence had no poses."""
        if not self._motion_arrays:
            return None
        from ..motion import HeadMotion

        a = self._motion_arrays
        return HeadMotion(a["rotvecs"], a["translations"], a["pivot"], float(a["fps"]))

    def camera(self, frame: int, view: int):
        return self._cams[frame][view] if self.per_frame_cameras else self._cams[view]

    def cameras(self, frame: int = 0) -> list:
        return list(self._cams[frame]) if self.per_frame_cameras else list(self._cams)

    def paths(self, frame: int, view: int) -> dict[str, Path]:
        fn = _png_name(frame, view)
        d = self.root / self.split
        return {"rgb": d / "rgb" / fn, "mask": d / "mask" / fn, "body": d / "body" / fn}

    def __getitem__(self, i: int) -> AppearanceSample:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} images")
        return self.sample(i // self.num_views, i % self.num_views)

    def sample(self, frame: int, view: int) -> AppearanceSample:
        from PIL import Image

        p = self.paths(frame, view)

        def read(key: str, mode: str) -> np.ndarray:
            try:
                with Image.open(p[key]) as im:
                    return np.asarray(im.convert(mode), np.float32) / 255.0
            except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:  # missing, truncated,
                # not an image, or a header declaring a huge size (SyntaxError: some PIL decoders' broken files)
                raise AppearanceDatasetError(f"{p[key]}: cannot read the {key} image ({e})") from None

        img, mask = read("rgb", "RGB"), read("mask", "L")
        body = read("body", "L") if p["body"].exists() else None
        return AppearanceSample(img, mask, self.camera(frame, view), frame, view, self.points[frame], body)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]


# last, so that either module can be imported first: appearance imports this one at its end, after these names
from .appearance import FORMAT, SPLITS, AppearanceConfig, AppearanceDatasetError, _png_name  # noqa: E402
