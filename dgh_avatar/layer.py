"""The SDK surface: hair layers driven by head poses, and avatars made of layers.

Convention:
    A layer is a :class:`Layer`: ``reset()``, ``step(pose: HeadPose) -> LayerFrame`` and the
    attributes callers read (``num_strands``, ``canonical``, ``collider``, ``view_origin``,
    ``timings``). It keeps its own temporal state (a learned hair layer's recurrent state lives
    inside it), so frames must be stepped in order. :class:`LayeredAvatar` merges the body and every layer into one
    :class:`~dgh_avatar.gaussians.GaussianCloud` per frame with an int32 ``extras["layer"]``
    (ids in the order body = 0, then the layers as given).
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Literal, Mapping, NamedTuple, Protocol, runtime_checkable

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from .deprecation import renamed_keyword
from .gaussians import LAYER_KEY, GaussianCloud, merge_layers
from .groom import Groom
from .motion import HeadMotion, HeadPose
from .rotation import matrix_to_quat, quat_multiply
from .sh import rotate_sh
from .strand_gaussians import LengthRule, strands_to_gaussians

HEAD_WEIGHT_KEY = "head_weight"
"""Per-Gaussian skinning weight of the head (1 follows the head pose, 0 stays with the torso)."""


class LayerFrame(NamedTuple):
    strands: np.ndarray | None  # [S, V, 3] hair positions this frame (None for non-hair layers)
    gaussians: GaussianCloud


@runtime_checkable
class Layer(Protocol):
    """What :class:`LayeredAvatar`, ``dgh animate``, ``dgh demo`` and the viewer use of a layer.

    ``num_strands``: strands rendered per frame (0 for a layer without strands).
    ``canonical``: the canonical rendered strands ``[num_strands, V, 3]`` (head frame, metres) that
        ``step`` moves, or None for a layer without strands; the reference for rigid motion, segment
        lengths and the groom's size in reports.
    ``collider``: the body the layer's strands collide with (anything with ``sdf(points [N, 3], pose)
        -> [N]``, e.g. :class:`~dgh_avatar.sim.BodyCollider`), or None when the layer does not collide
        (the rigid layer); reports measure penetration against it.
    ``view_origin``: world ``[3]`` camera centre a view-dependent appearance is evaluated from, or None
        (the appearance model's default); a viewer sets it every frame, layers without view-dependent
        appearance keep it and ignore it.
    ``timings``: seconds of the last ``step`` by part (names are the layer's own).

    ``isinstance(obj, Layer)`` checks that these names exist (not their types).
    """

    num_strands: int
    canonical: np.ndarray | None  # [S, V, 3]
    collider: Any
    view_origin: np.ndarray | None  # [3]
    timings: dict[str, float]

    def reset(self) -> None: ...

    def step(self, pose: HeadPose) -> LayerFrame: ...


class RigidHairLayer:
    """The canonical groom rigidly attached to the head: the paper's lower-bound baseline, and
    the hair layer to use before a learned model is available.

    It does not collide (``collider`` is None) and its Gaussians are geometric, so ``view_origin`` is
    kept for the :class:`Layer` protocol but not used. ``timings``: ``appearance`` (the Gaussians)."""

    def __init__(self, groom: Groom, radius: float = 2.5e-4, length_rule: LengthRule = "half",
                 opacity: float = 0.9, sh_degree: int = 0):
        if not groom.is_uniform:
            groom = groom.resample(int(np.median(groom.vertex_counts)))
        self.groom = groom
        self._canonical = groom.points.astype(np.float32)
        self._kw = dict(radius=radius, length_rule=length_rule, opacity=opacity, sh_degree=sh_degree)
        self._colors = torch.from_numpy(groom.colors)
        self.collider = None
        self.view_origin: np.ndarray | None = None
        self.timings: dict[str, float] = {}

    @property
    def num_strands(self) -> int:
        return int(self._canonical.shape[0])

    @property
    def canonical(self) -> np.ndarray:
        """Canonical strands [S, V, 3] (head frame)."""
        return self._canonical

    def reset(self) -> None:  # stateless
        pass

    def step(self, pose: HeadPose) -> LayerFrame:
        pts = pose.apply(self._canonical).astype(np.float32)
        t0 = time.perf_counter()
        cloud = strands_to_gaussians(torch.from_numpy(pts), self._colors, **self._kw)
        self.timings = {"appearance": time.perf_counter() - t0}
        return LayerFrame(pts, cloud)


class HairLayer:
    """Learned dynamic hair: Stage I (:class:`~dgh_avatar.fast.FastHairDynamics`, the distilled
    model, by default from :meth:`from_checkpoints`; or the networks, :class:`~dgh_avatar.dynamics.HairDynamics`)
    moves the guide strands, Stage II (:class:`~dgh_avatar.appearance.HairAppearance`) gives their Gaussians a
    motion- and view-dependent appearance.

    ``reset()`` starts a sequence; ``step(pose)`` returns the frame's strands and hair cloud. The
    fine stage's recurrent state lives in ``dynamics``, so frames must come in order (call
    ``reset()`` to start over or after a jump).

    Render strands: by default the guides themselves are rendered. ``render_groom`` (a canonical
    ``[D, V, 3]`` array or :class:`Groom`, e.g. from :func:`dgh_avatar.guides.densify_guides`)
    renders a different groom that follows the guides through :class:`GuideInterpolation`; the
    models are implicit in position, so the appearance model takes any strand count.

    Without an appearance model the Gaussians are geometric only (groom colour as SH degree 0,
    fixed radius and opacity: :func:`strands_to_gaussians`), which is what :class:`RigidHairLayer`
    renders too.

    ``view_origin`` (world ``[3]``) is the camera centre the appearance model evaluates the view
    direction from; a viewer updates it every frame. ``None`` uses the appearance model's default.
    ``collider`` is the dynamics' (the body the Stage I models see and project out of).
    ``timings`` holds the seconds of the last step: the dynamics' parts, ``interpolate`` and ``appearance``.
    """

    def __init__(self, dynamics, appearance=None, render_groom: np.ndarray | Groom | None = None,
                 colors: np.ndarray | None = None, view_origin: np.ndarray | None = None,
                 interpolation_k: int = 4, radius: float = 2.5e-4, length_rule: LengthRule = "half",
                 opacity: float = 0.9, fast_appearance: bool = True):
        from .fast import FastHairDynamics
        from .guides import GuideInterpolation

        self.dynamics = dynamics
        self.appearance = getattr(appearance, "reference", appearance)  # a fast path is rebuilt for this groom
        self.interp = None
        self.device = torch.device(getattr(dynamics, "device", "cpu"))
        if render_groom is not None:
            dense = render_groom.points if isinstance(render_groom, Groom) else np.asarray(render_groom, np.float32)
            if colors is None and isinstance(render_groom, Groom):
                colors = render_groom.colors
            if isinstance(dynamics, FastHairDynamics):  # it interpolates from its guides itself, in one fused pass
                dynamics.set_groom(dense)
            else:
                self.interp = GuideInterpolation(dynamics.canonical, dense, k=interpolation_k)
        if isinstance(dynamics, FastHairDynamics) and self.device.type != "cpu":
            dynamics.return_tensor = True  # strands stay on the GPU through the appearance model
        S = self.num_strands
        if colors is None:
            from .groom import DEFAULT_COLOR

            colors = np.tile(np.asarray(DEFAULT_COLOR, np.float32), (S, 1))
        colors = np.asarray(colors, np.float32)
        if colors.shape != (S, 3):
            raise ValueError(f"HairLayer: colors must be [{S}, 3] (one per rendered strand), got {list(colors.shape)}")
        self._colors = torch.from_numpy(np.ascontiguousarray(colors)).to(self.device)
        self._roots = torch.as_tensor(self.canonical[:, 0], dtype=torch.float32, device=self.device)
        self._kw = dict(radius=radius, length_rule=length_rule, opacity=opacity, sh_degree=0)
        self.view_origin = None if view_origin is None else np.asarray(view_origin, np.float32)
        self.timings: dict[str, float] = {}
        if fast_appearance and self.appearance is not None and self.device.type == "cpu":
            from .fast_appearance import fast_appearance_for

            self.appearance = fast_appearance_for(self.appearance, self.canonical)  # the reference when it cannot

    @classmethod
    @renamed_keyword("body", "collider", hint=" (the same object: anything with sdf(points, pose))")
    def from_checkpoints(cls, coarse: str | os.PathLike, fine: str | os.PathLike | None = None,
                         appearance: str | os.PathLike | None = None, groom: np.ndarray | Groom | None = None,
                         collider=None, projection: str = "output", resample: bool = False, device: str = "cpu",
                         fast: bool | Literal["auto"] = "auto", **kw) -> "HairLayer":
        """Stage I checkpoints (coarse, optionally fine) + optional Stage II checkpoint.

        ``groom`` is the canonical guide groom (default: the training groom stored in the coarse
        checkpoint); ``resample=True`` resamples its strands to the checkpoints' vertex count (a
        groom read from a file usually has strands of different lengths); ``collider`` anything with
        ``sdf(points, pose)`` (default: the toy avatar's body, which the shipped checkpoints were
        trained with). ``projection`` as in :class:`~dgh_avatar.dynamics.HairDynamics`; the default
        ``"output"`` is the SDK's (:func:`~dgh_avatar.pretrained.load_hair_layer`): the returned
        strands are pushed out of the body and keep their segment lengths, the recurrent state
        stays the network's. Other keywords go to ``HairLayer``.

        ``fast``: Stage I on the fast model (:class:`~dgh_avatar.fast.FastHairDynamics`,
        ``stage1_<groom>_fast.pt`` beside the coarse checkpoint: since session 17 the latent
        dynamical system of :mod:`dgh_avatar.models.latent`, quasi-static coarse + recurrent fine
        stage in a per-groom basis, trained on XPBD frames, 10-30x faster than the simulator,
        full-protocol L2 in results/latent_<groom>.json; a distilled :class:`~dgh_avatar.models.fast.FastStage1`
        file works the same way) instead of the networks (:class:`~dgh_avatar.dynamics.HairDynamics`,
        the reference: coarse, and the fine stage when ``fine`` is given). ``"auto"`` (default): the
        distilled model when its file is there and ``collider`` is None (it was distilled with the default
        body; the networks see another body through their pose volume), else the networks; ``True``:
        the distilled model (error if missing); ``False``: the networks."""
        from .dynamics import DynamicsError, HairDynamics
        from .fast import FastHairDynamics, fast_checkpoint_for, load_fast_checkpoint

        if fast not in (True, False, "auto"):
            raise ValueError(f"fast must be True, False or 'auto', got {fast!r}")
        fpath = fast_checkpoint_for(coarse)
        use_fast = fast is True or (fast == "auto" and collider is None and fpath.exists())
        if use_fast:
            import hashlib

            teacher = load_fast_checkpoint(fpath).get("meta", {}).get("teacher_sha256")
            if teacher is not None and teacher != hashlib.sha256(Path(coarse).read_bytes()).hexdigest():
                raise DynamicsError(f"{fpath} was distilled from another coarse model than {coarse}: distil it again "
                                    "(scripts/distill_stage1.py) or pass fast=False")
            dyn = FastHairDynamics.from_checkpoint(fpath, groom=groom, collider=collider, projection=projection,
                                                   device=device, resample=resample)
        else:
            dyn = HairDynamics.from_checkpoints(coarse, fine, groom=groom, collider=collider, projection=projection,
                                                device=device, resample=resample)
        app = None
        if appearance is not None:
            from .appearance import HairAppearance

            app = HairAppearance.from_checkpoint(appearance, device=device)
            want_v = app.meta.get("num_vertices")
            if want_v is not None and int(want_v) != dyn.canonical.shape[1]:
                raise ValueError(f"{appearance}: trained on strands of {want_v} vertices, the Stage I groom has "
                                 f"{dyn.canonical.shape[1]}")
        return cls(dyn, app, **kw)

    @property
    def num_strands(self) -> int:
        """Rendered strands (the render groom's, else the guides')."""
        return self.interp.num_strands if self.interp is not None else self.dynamics.num_strands

    @property
    def canonical(self) -> np.ndarray:
        """Canonical rendered strands [S, V, 3] (head frame)."""
        return self.interp.dense if self.interp is not None else self.dynamics.canonical

    @property
    def collider(self):
        """The body the dynamics see and project out of (``sdf(points, pose)``)."""
        return self.dynamics.collider

    def reset(self) -> None:
        self.dynamics.reset()

    def step(self, pose: HeadPose) -> LayerFrame:
        """The frame's strands (numpy ``[S, V, 3]``; a tensor on the layer's device for a GPU layer) and
        hair cloud (on the layer's device)."""
        guides = self.dynamics.step(pose)
        tm = {k: float(v) for k, v in getattr(self.dynamics, "timings", {}).items()}
        t0 = time.perf_counter()
        pts = self.interp.apply(guides, pose) if self.interp is not None else guides
        tm["interpolate"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if self.appearance is not None:
            cloud = self.appearance.gaussians(pts, view_origin=self.view_origin, pose=pose,
                                              roots=self._roots)  # strand identity for D (pe_root models)
        else:
            cloud = strands_to_gaussians(pts if isinstance(pts, torch.Tensor) else torch.from_numpy(pts), self._colors,
                                         **self._kw)
        tm["appearance"] = time.perf_counter() - t0
        self.timings = tm
        return LayerFrame(pts, cloud)


def skin_head(cloud: GaussianCloud, pose: HeadPose, weights: np.ndarray | None = None) -> GaussianCloud:
    """Move the head part of a body cloud: each Gaussian gets the rotation ``slerp(I, R, w)``
    about the pivot and the translation ``w t``, with ``w`` its head weight (``extras
    ["head_weight"]`` unless given). Means, orientations and SH follow; ``w = 0`` rows are untouched."""
    raw = cloud.extras.get(HEAD_WEIGHT_KEY) if weights is None else weights
    if raw is None:
        raise ValueError(f"skin_head needs weights or extras[{HEAD_WEIGHT_KEY!r}] on the cloud")
    w = np.asarray(raw, np.float64)
    if w.shape != (len(cloud),):
        raise ValueError(f"skin_head needs a head weight per Gaussian ({len(cloud)}), got shape {w.shape}")
    moving = np.nonzero(w > 0)[0]
    if len(moving) == 0:
        return cloud
    rv = pose.rotvec
    Rw = torch.from_numpy(Rotation.from_rotvec(w[moving, None] * rv[None]).as_matrix()).float()  # [M, 3, 3]
    tw = torch.from_numpy(w[moving, None] * pose.translation[None]).float()
    pivot = torch.from_numpy(pose.pivot).float()
    idx = torch.from_numpy(moving)
    means, quats, sh = cloud.means.clone(), cloud.quats.clone(), cloud.sh
    means[idx] = torch.einsum("mij,mj->mi", Rw, cloud.means[idx] - pivot) + pivot + tw
    q = cloud.quats[idx]
    n = q.norm(dim=-1, keepdim=True)
    quats[idx] = quat_multiply(matrix_to_quat(Rw), q / n.clamp_min(1e-12)) * n
    if cloud.sh_degree > 0:
        sh = sh.clone()
        sh[idx] = rotate_sh(cloud.sh[idx], Rw)
    normals = None
    if cloud.normals is not None:
        normals = cloud.normals.clone()
        normals[idx] = torch.einsum("mij,mj->mi", Rw, cloud.normals[idx])
    return GaussianCloud(means, quats, cloud.log_scales, cloud.logit_opacities, sh, dict(cloud.extras), normals)


@dataclass
class ExportRecord:
    directory: Path
    files: list[Path]
    manifest: Path
    seconds: float


class LayeredAvatar:
    """A body GaussianCloud plus named layers (hair, ...), driven by head poses.

    The body's head and neck follow the pose through :func:`skin_head` when the body cloud has
    ``extras["head_weight"]``; otherwise the body stays still and only the layers move.
    """

    def __init__(self, body: GaussianCloud, layers: Mapping[str, Layer] | None = None):
        self.body = body
        self.layers: dict[str, Layer] = dict(layers or {})
        self.layer_ids = {"body": 0, **{name: i + 1 for i, name in enumerate(self.layers)}}
        self.timings: dict[str, float] = {}
        self._body_on: tuple[GaussianCloud, GaussianCloud] | None = None  # (CPU body, its copy on a GPU layer's device)

    def reset(self) -> None:
        for layer in self.layers.values():
            layer.reset()

    def step(self, pose: HeadPose) -> tuple[GaussianCloud, dict[str, LayerFrame]]:
        """Advance every layer one frame -> (merged cloud, each layer's frame). ``timings`` then
        holds the seconds spent on the body skinning, each layer and the merge."""
        t0 = time.perf_counter()
        body = skin_head(self.body, pose) if HEAD_WEIGHT_KEY in self.body.extras else self.body
        tm = {"body": time.perf_counter() - t0}
        frames = {}
        for name, layer in self.layers.items():
            t0 = time.perf_counter()
            frames[name] = layer.step(pose)
            tm[name] = time.perf_counter() - t0
        t0 = time.perf_counter()
        dev = next((f.gaussians.means.device for f in frames.values() if f.gaussians.means.device.type != "cpu"), None)
        if dev is not None and body.means.device != dev:  # a GPU hair layer: merge on its device
            if self._body_on is None or self._body_on[0] is not body:
                self._body_on = (body, body.to(dev))
            body = self._body_on[1]
        parts = [("body", body)] + [(name, f.gaussians.to(dev) if dev is not None else f.gaussians) for name, f in frames.items()]
        merged, _ = merge_layers(parts, self.layer_ids)
        tm["merge"] = time.perf_counter() - t0
        self.timings = tm
        return merged, frames

    def frame(self, pose: HeadPose) -> GaussianCloud:
        """One merged cloud for this pose (advances the layers' state by one frame)."""
        return self.step(pose)[0]

    def export_sequence(self, motion: HeadMotion, directory: str | os.PathLike, prefix: str = "frame",
                        writer: Callable[[Path, GaussianCloud], None] | None = None,
                        progress: bool = False, drop_extras: tuple[str, ...] = ("strand", "segment", HEAD_WEIGHT_KEY),
                        save_strands: bool = True,
                        on_frame: Callable[[int, GaussianCloud, dict], None] | None = None,
                        sh_degree: int | None = None) -> ExportRecord:
        """Write one Inria-layout PLY per frame (``layer`` id as an extra property) and a
        ``manifest.json``. Extras used only internally are dropped so that files stay small
        and open in any 3DGS viewer. With ``save_strands`` every layer that has strands also gets
        ``strands_<layer>.npz`` (``points [T, S, V, 3]``, ``fps``), named in the manifest. ``on_frame(i,
        merged, layer_frames)`` is called for every frame (with the full SH). ``sh_degree`` writes
        the files at that SH degree (lower: smaller files; higher: zero-padded). ``writer`` defaults to :func:`dgh_avatar.adapters.write_ply`
        (imported lazily: the core never imports the adapters at module level)."""
        if writer is None:
            from .adapters.ply import write_ply as writer  # noqa: N813
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        self.reset()
        files = []
        it = range(len(motion))
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="export", unit="frame")
        strands: dict[str, list[np.ndarray]] = {}
        for i in it:
            cloud, frames = self.step(motion[i])
            if on_frame is not None:  # e.g. render a video frame or measure, before extras are dropped
                on_frame(i, cloud, frames)
            for name, f in frames.items():
                if save_strands and f.strands is not None:
                    strands.setdefault(name, []).append(np.asarray(f.strands, np.float32))
            cloud.extras = {k: v for k, v in cloud.extras.items() if k not in drop_extras}
            if sh_degree is not None:
                cloud = cloud.with_sh_degree(sh_degree)
            path = out / f"{prefix}_{i:05d}.ply"
            writer(path, cloud)
            files.append(path)
        seconds = time.perf_counter() - t0
        from .io_utils import atomic_write

        strand_files = {}
        for name, seq in strands.items():
            spath = out / f"strands_{name}.npz"
            with atomic_write(spath) as tmp:
                with open(tmp, "wb") as fh:
                    np.savez(fh, points=np.stack(seq), fps=np.float32(motion.fps))
            strand_files[name] = spath.name

        manifest = out / "manifest.json"
        info = {
            "frames": [p.name for p in files], "fps": motion.fps, "layers": self.layer_ids,
            "layer_property": LAYER_KEY, "gaussians_per_frame": len(cloud) if files else 0,
            "sh_degree": cloud.sh_degree if files else 0, "pivot": motion.pivot.tolist(),
            "format": "3DGS PLY (Inria layout), one file per frame",
            "strands": strand_files,  # layer -> npz with points [T, S, V, 3] (world, metres) and fps
        }
        with atomic_write(manifest) as tmp:
            tmp.write_text(json.dumps(info, indent=2))
        return ExportRecord(out, files, manifest, seconds)
