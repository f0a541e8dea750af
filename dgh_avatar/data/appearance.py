"""Multi-view appearance dataset: strand ground-truth renders of moving hair (paper appendix A.2).

For every frame of a training sequence, 24 cameras (12 evenly spaced on a horizontal ring, 12 at
seeded random positions on the upper hemisphere; the same 24 for the whole sequence, like a
capture rig) all look at the hair centre. The test split is a separate, unseen motion rendered
from one camera per frame moving along a horizontal orbit arc whose elevation rises from 0 to 45
degrees. Images come from :func:`dgh_avatar.render.strands.render_strands` (not from Gaussians).

Layout (``root/``)::

    manifest.json                      format, preset, config, fingerprint, per-split counts, complete
    train/sequence.npz                 points [T, S, V, 3] float32, colors [S, 3], head pose arrays if known
    train/cameras.json                 {"per_frame": false, "cameras": [24 Camera.to_dict()], "kinds": [...]}
    train/rgb/f00000_v00.png           8-bit sRGB
    train/mask/f00000_v00.png          8-bit hair coverage
    train/body/f00000_v00.png          8-bit body coverage (when a body is rendered)
    test/...                           the same; cameras.json has "per_frame": true, one list per frame

Every file is written atomically; a run that is stopped continues where it stopped (images already
on disk are kept) as long as the inputs and the config are the same (``fingerprint``); the
manifest's ``complete`` becomes true at the end.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import DGHError
from ..io_utils import read_npz, write_json, write_png

FORMAT = "dgh-appearance/1"
SPLITS = ("train", "test")


class AppearanceDatasetError(ValueError, DGHError):
    pass


@dataclass
class AppearanceConfig:
    preset: str = "cpu"
    resolution: int = 256
    train_frames: int = 60  # frames of the training sequence that are rendered (evenly subsampled)
    test_frames: int = 40
    ring_views: int = 12
    random_views: int = 12
    random_min_elevation_deg: float = 5.0
    random_max_elevation_deg: float = 80.0
    test_min_elevation_deg: float = 0.0
    test_max_elevation_deg: float = 45.0
    test_azimuth_span_deg: float = 360.0
    test_views_per_frame: int = 1
    fov_y_deg: float = 30.0
    framing: float = 1.15  # camera distance = framing x (hair bounding radius / sin(fov / 2))
    supersample: int = 3
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    body_mode: str = "shaded"  # see StrandRenderSettings.body_mode
    save_body_mask: bool = True
    seed: int = 0
    render: dict = field(default_factory=dict)  # extra StrandRenderSettings fields (e.g. {"hair": {...}})

    def to_dict(self) -> dict:
        d = asdict(self)
        d["background"] = list(self.background)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "AppearanceConfig":
        d = dict(d)
        if "background" in d:
            d["background"] = tuple(d["background"])
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in d.items() if k in known})


PRESETS: dict[str, AppearanceConfig] = {
    "toy": AppearanceConfig(preset="toy", resolution=64, train_frames=3, test_frames=3, supersample=2),
    "cpu": AppearanceConfig(preset="cpu", resolution=256, train_frames=60, test_frames=40, supersample=3),
    "paper": AppearanceConfig(preset="paper", resolution=1024, train_frames=500, test_frames=100, supersample=2),
}


def preset_config(name: str, **overrides) -> AppearanceConfig:
    if name not in PRESETS:
        raise AppearanceDatasetError(f"unknown preset {name!r}; use one of {', '.join(PRESETS)}")
    over = {k: v for k, v in overrides.items() if v is not None}
    return replace(PRESETS[name], **over)


# ---------------------------------------------------------------------- cameras
def hair_frame_bounds(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (mean over frames of the bounding-box centre) and bounding radius of a sequence [T, S, V, 3]."""
    P = np.asarray(points, np.float64)
    flat = P.reshape(P.shape[0], -1, 3)
    centre = (0.5 * (flat.min(1) + flat.max(1))).mean(0)
    radius = float(np.linalg.norm(flat - centre, axis=-1).max())
    return centre, max(radius, 1e-3)


def _camera(centre, distance, az, el, cfg: AppearanceConfig):
    from ..camera import Camera

    # clip planes follow the distance (near = 1e-3 x distance, no far culling): grooms in any units
    return Camera.orbit(centre, distance, az, el, width=cfg.resolution, height=cfg.resolution,
                        fov_y_deg=cfg.fov_y_deg)


def camera_distance(radius: float, cfg: AppearanceConfig) -> float:
    return cfg.framing * radius / math.sin(math.radians(cfg.fov_y_deg) / 2)


def rig_cameras(centre, distance: float, cfg: AppearanceConfig) -> tuple[list, list[str]]:
    """The fixed rig: ``ring_views`` at elevation 0 (evenly spaced, azimuth 0 = in front of the
    face), then ``random_views`` uniformly distributed (by area) on the upper hemisphere between
    the configured elevations. Seeded by ``cfg.seed``."""
    cams, kinds = [], []
    for i in range(cfg.ring_views):
        cams.append(_camera(centre, distance, 360.0 * i / cfg.ring_views, 0.0, cfg))
        kinds.append("ring")
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 24]))
    lo = math.sin(math.radians(cfg.random_min_elevation_deg))
    hi = math.sin(math.radians(cfg.random_max_elevation_deg))
    for _ in range(cfg.random_views):
        el = math.degrees(math.asin(rng.uniform(lo, hi)))
        az = rng.uniform(0.0, 360.0)
        cams.append(_camera(centre, distance, az, el, cfg))
        kinds.append("random")
    return cams, kinds


def orbit_cameras(centre, distance: float, frames: int, cfg: AppearanceConfig) -> list[list]:
    """One (or ``test_views_per_frame``) camera(s) per frame on a horizontal orbit arc; the
    elevation rises linearly from the minimum to the maximum over the sequence."""
    out = []
    nv = max(1, cfg.test_views_per_frame)
    for t in range(frames):
        s = t / max(frames - 1, 1)
        el = cfg.test_min_elevation_deg + s * (cfg.test_max_elevation_deg - cfg.test_min_elevation_deg)
        views = []
        for j in range(nv):
            az = cfg.test_azimuth_span_deg * (t / max(frames, 1)) + 360.0 * j / nv
            views.append(_camera(centre, distance, az % 360.0, el, cfg))
        out.append(views)
    return out


# ---------------------------------------------------------------------- helpers
def _frame_indices(total: int, wanted: int) -> np.ndarray:
    if wanted <= 0 or wanted >= total:
        return np.arange(total)
    return np.unique(np.round(np.linspace(0, total - 1, wanted)).astype(np.int64))


def _png_name(frame: int, view: int) -> str:
    return f"f{frame:05d}_v{view:02d}.png"




def _to_u8(x: np.ndarray) -> np.ndarray:
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)




def _hash_arrays(*arrays) -> str:
    h = hashlib.sha1()
    for a in arrays:
        if a is None:
            h.update(b"none")
            continue
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _render_settings(cfg: AppearanceConfig):
    from ..render.strands import HairShading, LightRig, StrandRenderSettings

    extra = dict(cfg.render)
    hair = HairShading(**extra.pop("hair", {}))
    lights = LightRig(**extra.pop("lights", {}))
    return StrandRenderSettings(supersample=cfg.supersample, background=tuple(cfg.background),
                                body_mode=cfg.body_mode, seed=cfg.seed, hair=hair, lights=lights, **extra)


class _Sequence(NamedTuple):
    points: np.ndarray  # [T, S, V, 3] float32, the rendered frames only
    frame_ids: np.ndarray  # [T] indices into the input sequence
    motion: object  # HeadMotion or None (already subsampled)


def _prepare(points, motion, wanted: int, split: str) -> _Sequence:
    P = np.asarray(points, np.float32)
    if P.ndim != 4 or P.shape[-1] != 3 or P.shape[2] < 2 or P.shape[0] < 1:
        raise AppearanceDatasetError(f"{split} sequence must be [T, S, V>=2, 3], got {list(P.shape)}")
    if not np.isfinite(P).all():
        raise AppearanceDatasetError(f"{split} sequence has non-finite positions")
    idx = _frame_indices(P.shape[0], wanted)
    m = None
    if motion is not None:
        if len(motion) != P.shape[0]:
            raise AppearanceDatasetError(f"{split}: motion has {len(motion)} poses for {P.shape[0]} frames")
        from ..motion import HeadMotion

        m = HeadMotion(motion.rotvecs[idx], motion.translations[idx], motion.pivot, motion.fps)
    return _Sequence(np.ascontiguousarray(P[idx]), idx, m)


# ---------------------------------------------------------------------- writer
def write_appearance_dataset(
    root: str | os.PathLike,
    train_points,  # [T, S, V, 3] world positions per frame
    test_points,  # [T', S, V, 3] an unseen motion
    colors=None,  # [S, 3] linear RGB per strand
    body=None,  # BodyModel (posed per frame when motions are given), (vertices, faces), or None
    train_motion=None,  # HeadMotion with T poses, or None (body static)
    test_motion=None,
    config: AppearanceConfig | None = None,
    progress: bool = True,
    overwrite: bool = False,
    info: dict | None = None,  # extra provenance stored in the manifest (groom name, sources, ...)
) -> Path:
    """Render (or finish rendering) the dataset; returns the manifest path."""
    from ..render.strands import render_strands

    cfg = config or PRESETS["cpu"]
    root = Path(root)
    train = _prepare(train_points, train_motion, cfg.train_frames, "train")
    test = _prepare(test_points, test_motion, cfg.test_frames, "test")
    S = train.points.shape[1]
    if test.points.shape[1:] != train.points.shape[1:]:
        raise AppearanceDatasetError(f"train strands {list(train.points.shape[1:])} and test strands "
                                     f"{list(test.points.shape[1:])} differ")
    if colors is None:
        from ..groom import DEFAULT_COLOR

        colors = np.tile(np.asarray(DEFAULT_COLOR, np.float32), (S, 1))
    colors = np.asarray(colors, np.float32).reshape(-1, 3)
    if colors.shape[0] == 1:
        colors = np.tile(colors, (S, 1))
    if colors.shape[0] != S:
        raise AppearanceDatasetError(f"{S} strands but {colors.shape[0]} colours")
    if isinstance(body, (tuple, list)):
        bverts, bfaces = (np.asarray(body[0], np.float32), np.asarray(body[1], np.int64))
    elif body is not None:
        bverts, bfaces = np.asarray(body.vertices, np.float32), np.asarray(body.faces, np.int64)
    else:
        bverts = bfaces = None
    use_body = bverts is not None and cfg.body_mode != "none"

    centre, radius = hair_frame_bounds(np.concatenate([train.points, test.points]))
    dist = camera_distance(radius, cfg)
    cams_train, kinds = rig_cameras(centre, dist, cfg)
    cams_test = orbit_cameras(centre, dist, test.points.shape[0], cfg)
    fingerprint = hashlib.sha1(json.dumps(cfg.to_dict(), sort_keys=True).encode() + _hash_arrays(
        train.points, test.points, colors, bverts, bfaces,
        None if train.motion is None else train.motion.rotvecs, None if test.motion is None else test.motion.rotvecs,
    ).encode()).hexdigest()

    mpath = root / "manifest.json"
    if mpath.exists():
        try:
            old = json.loads(mpath.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise AppearanceDatasetError(f"{mpath}: unreadable manifest ({e}); remove it or pass overwrite") from e
        if old.get("fingerprint") != fingerprint and not overwrite:
            raise AppearanceDatasetError(
                f"{root} holds an appearance dataset made from other inputs or settings "
                f"(fingerprint {old.get('fingerprint', '?')[:10]} != {fingerprint[:10]}); "
                "choose another folder or overwrite")
        if old.get("fingerprint") != fingerprint and overwrite:
            _remove_images(root)

    views_per = {"train": len(cams_train), "test": max(1, cfg.test_views_per_frame)}
    manifest = {
        "format": FORMAT,
        "preset": cfg.preset,
        "config": cfg.to_dict(),
        "fingerprint": fingerprint,
        "complete": False,
        "hair_center": centre.tolist(),
        "hair_radius": radius,
        "camera_distance": dist,
        "strands": int(S),
        "vertices": int(train.points.shape[2]),
        "body": bool(use_body),
        "splits": {
            name: {"frames": int(seq.points.shape[0]), "views": views_per[name],
                   "images": int(seq.points.shape[0]) * views_per[name],
                   "source_frames": seq.frame_ids.tolist(), "resolution": [cfg.resolution, cfg.resolution]}
            for name, seq in (("train", train), ("test", test))
        },
        "conventions": {"rgb": "8-bit sRGB over the background", "mask": "8-bit hair coverage (0..255)",
                        "body": "8-bit body coverage", "cameras": "Camera.to_dict (OpenCV, viewmat world->camera)"},
        "info": dict(info or {}),
    }
    write_json(mpath, manifest, indent=1)

    for name, seq, cams in (("train", train, None), ("test", test, cams_test)):
        d = root / name
        spath = d / "sequence.npz"
        if not spath.exists():
            arrays = {"points": seq.points, "colors": colors, "source_frames": seq.frame_ids}
            if seq.motion is not None:
                arrays.update(rotvecs=seq.motion.rotvecs, translations=seq.motion.translations,
                              pivot=seq.motion.pivot, fps=np.float64(seq.motion.fps))
            from ..io_utils import atomic_write

            with atomic_write(spath) as tmp:
                with open(tmp, "wb") as f:
                    np.savez(f, **arrays)
        if name == "train":
            cam_json = {"per_frame": False, "cameras": [c.to_dict() for c in cams_train], "kinds": kinds}
        else:
            cam_json = {"per_frame": True, "cameras": [[c.to_dict() for c in vs] for vs in cams]}
        write_json(d / "cameras.json", cam_json, indent=1)

    settings = _render_settings(cfg)
    jobs = []
    for name, seq in (("train", train), ("test", test)):
        for t in range(seq.points.shape[0]):
            views = cams_train if name == "train" else cams_test[t]
            for v in range(len(views)):
                jobs.append((name, t, v))
    todo = [j for j in jobs if not _done(root, *j, use_body and cfg.save_body_mask)]
    t0 = time.perf_counter()
    it = todo
    if progress and todo:
        from tqdm import tqdm

        it = tqdm(todo, desc="appearance renders", unit="img")
    posed_cache: dict = {}
    for name, t, v in it:
        seq = train if name == "train" else test
        cam = cams_train[v] if name == "train" else cams_test[t][v]
        bv = None
        if use_body:
            key = (name, t)
            if key not in posed_cache:
                posed_cache.clear()
                if seq.motion is not None and hasattr(body, "posed_vertices"):
                    posed_cache[key] = np.asarray(body.posed_vertices(seq.motion[t]), np.float32)
                else:
                    posed_cache[key] = bverts
            bv = posed_cache[key]
        r = render_strands(seq.points[t], cam, colors, body=(bv, bfaces) if use_body else None, settings=settings)
        fn = _png_name(t, v)
        write_png(root / name / "mask" / fn, _to_u8(r.mask))
        if use_body and cfg.save_body_mask:
            write_png(root / name / "body" / fn, _to_u8(r.body_mask))
        write_png(root / name / "rgb" / fn, _to_u8(r.rgb))  # last: its presence marks the image done
    manifest["complete"] = True
    manifest["render_seconds"] = time.perf_counter() - t0
    manifest["rendered_this_run"] = len(todo)
    write_json(mpath, manifest, indent=1)
    return mpath


def _done(root: Path, split: str, t: int, v: int, body_mask: bool) -> bool:
    fn = _png_name(t, v)
    ok = (root / split / "rgb" / fn).exists() and (root / split / "mask" / fn).exists()
    return ok and (not body_mask or (root / split / "body" / fn).exists())


def _remove_images(root: Path) -> None:
    for split in SPLITS:
        for sub in ("rgb", "mask", "body"):
            d = root / split / sub
            if d.is_dir():
                for f in d.glob("*.png"):
                    f.unlink()
        s = root / split / "sequence.npz"
        if s.exists():
            s.unlink()


# the reader lives in appearance_read; its names stay importable from here
from .appearance_read import AppearanceDataset, AppearanceSample, _reading  # noqa: E402


# ---------------------------------------------------------------------- CLI
def _load_sequence(path: str):
    """(points [T, S, V, 3], HeadMotion or None) from a simulated-sequence npz (``positions``) or
    an npz with ``points``."""
    from ..motion import HeadMotion

    p = Path(path)
    z = read_npz(p, AppearanceDatasetError, "sequence npz")
    key = "positions" if "positions" in z else "points" if "points" in z else None
    if key is None:
        raise AppearanceDatasetError(f"{p}: no 'positions' or 'points' array (has {sorted(z.files)})")
    pts = z[key]
    motion = None
    with _reading(p, "sequence npz"):
        if all(k in z for k in ("rotvecs", "translations", "pivot")):
            motion = HeadMotion(z["rotvecs"], z["translations"], z["pivot"], float(z["fps"]) if "fps" in z else 30.0)
    return pts, motion


def _generate_sequences(groom, body, frames: int, test_frames: int, seed: int, source: str, progress: bool):
    """Train and test sequences from the simulator (or the rigid baseline), two different motions."""
    from ..motion import random_motion

    m_train = random_motion(frames, fps=30.0, seed=seed)
    m_test = random_motion(test_frames, fps=30.0, seed=seed + 7919)
    pts = groom.points
    if source == "sim":
        from ..sim import BodyCollider, HairSimulator

        coll = None
        if body is not None:
            coll = BodyCollider.from_mesh(body.vertices, body.faces, getattr(body, "head_weights", None),
                                          pivot=getattr(body, "pivot", m_train.pivot))
        sim = HairSimulator(pts, coll)
        settled = sim.settle(progress=progress)
        tr = sim.simulate(m_train, progress=progress, settled=settled, desc="simulate train").positions
        te = sim.simulate(m_test, progress=progress, settled=settled, desc="simulate test").positions
        return tr, te, m_train, m_test
    from ..sim import rigid_sequence

    return rigid_sequence(pts, m_train), rigid_sequence(pts, m_test), m_train, m_test


def _from_geometry(root: str, train_frames: int, test_frames: int):
    """Train and test sequences from a geometry dataset (``dgh dataset geometry``): the training frames
    are spread evenly over the train-split sequences, the test frames over its first test sequence
    (an unseen motion). Returns (train points, test points, train motion, test motion, colours, body, info)."""
    from ..motion import HeadMotion
    from .geometry import GeometryDataset

    gd = GeometryDataset(root)
    train_ids, test_ids = gd.sequences("train"), gd.sequences("test")
    if not train_ids or not test_ids:
        raise AppearanceDatasetError(f"{root}: needs train and test sequences (has {len(train_ids)} and {len(test_ids)})")
    per = max(1, -(-max(train_frames, 1) // len(train_ids)))  # ceil
    pts, rv, tr, picked = [], [], [], []
    pivot, fps = None, 30.0
    for sid in train_ids:
        if sum(len(p) for p in pts) >= train_frames > 0:
            break
        seq = gd.load(sid)
        idx = _frame_indices(seq.positions.shape[0], per)
        pts.append(seq.positions[idx])
        rv.append(seq.rotvecs[idx])
        tr.append(seq.translations[idx])
        picked += [(int(sid), int(i)) for i in idx]
        pivot, fps = seq.pivot, seq.fps
    train_pts = np.concatenate(pts)[: train_frames or None]
    m_train = HeadMotion(np.concatenate(rv)[: len(train_pts)], np.concatenate(tr)[: len(train_pts)], pivot, fps)
    seq = gd.load(test_ids[0])
    idx = _frame_indices(seq.positions.shape[0], test_frames)
    m_test = HeadMotion(seq.rotvecs[idx], seq.translations[idx], seq.pivot, seq.fps)
    info = {"geometry_dataset": str(root), "train_frames_from": picked[: len(train_pts)],
            "test_sequence": int(test_ids[0]), "test_frames_from": idx.tolist()}
    body = gd.body()
    if not hasattr(body, "vertices"):  # a voxelized avatar's collider: render against a mesh of it
        from .appearance_body import collider_body_mesh

        body = collider_body_mesh(body)
    return train_pts, seq.positions[idx], m_train, m_test, gd.groom().colors, body, info


def _toy_body():
    """The toy body mesh when the toy module provides one, else None."""
    try:
        from .. import toy
    except Exception:
        return None
    for name in ("toy_body", "make_body", "toy_body_model"):
        fn = getattr(toy, name, None)
        if callable(fn):
            try:
                return fn()
            except TypeError:
                continue
    return None


def __getattr__(name: str):
    # ``dgh dataset appearance`` moved to dgh_avatar.commands.dataset; the old names stay importable
    if name in ("add_appearance_parser", "cmd_dataset_appearance"):
        from ..commands import dataset

        return dataset.add_appearance_parser if name == "add_appearance_parser" else dataset.run_appearance
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
