"""Stage I inference, fast by design: the distilled model (:mod:`dgh_avatar.models.fast`) streamed frame by frame.

:class:`FastHairDynamics` has the streaming interface of :class:`~dgh_avatar.dynamics.HairDynamics`
(``reset``, ``step(pose) -> [S, V, 3]``, ``run``, ``canonical``, ``timings``) and is what
:class:`~dgh_avatar.layer.HairLayer` runs by default when a distilled model ships beside the coarse
checkpoint (``stage1_<groom>_fast.pt``). ``HairDynamics`` (the networks) stays the reference.

Convention:
    The distilled model knows its guide groom (the coarse model's training groom). The animated
    groom (``groom=``, default the guides) may be any groom near it: each of its strands follows its
    ``k`` nearest guides by root position (:class:`dgh_avatar.guides.GuideInterpolation`'s weights:
    its own rigid motion plus the weighted non-rigid part of its guides), so a strand rooted on a
    guide is that guide exactly, and only the guides some strand uses are evaluated. Per frame:
    head-motion features -> coefficients -> guide displacements -> interpolation -> rigid transform ->
    projection (``"output"`` by default, as the SDK's reference layer). All of it is torch on
    ``device`` (numba for the CPU projection), with one host copy of the result per frame; with
    ``return_tensor=True`` the result stays on the device (the GPU path of the hair layer).

    ``timings`` after each step: ``features`` (head motion and coefficients), ``points`` (guide
    displacements, interpolation, rigid transform), ``projection``.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

from .deprecation import renamed_keyword
from .dynamics import DynamicsError, Projection, default_body
from .groom import Groom
from .motion import HeadMotion, HeadPose
from .models.fast import FORMAT, FastStage1
from .models.latent import FORMAT as LATENT_FORMAT, KIN_FRAMES, LatentDynamics


def fast_checkpoint_for(coarse_ckpt: str | os.PathLike) -> Path:
    """Where the distilled model of a coarse checkpoint lives: ``stage1_<groom>_coarse.pt`` ->
    ``stage1_<groom>_fast.pt`` in the same folder (any other name: ``<stem>_fast.pt``)."""
    p = Path(coarse_ckpt)
    stem = p.stem[:-len("_coarse")] if p.stem.endswith("_coarse") else p.stem
    return p.with_name(f"{stem}_fast.pt")


def load_fast_checkpoint(path: str | os.PathLike) -> dict:
    """Read a distilled-model file (``torch.load(weights_only=True)``), checking its format."""
    p = Path(path)
    if not p.is_file():
        raise DynamicsError(f"{p}: no such distilled-model file")
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, not a torch file, or holding objects weights-only loading refuses
        first = (str(e).strip().splitlines() or [""])[0][:200]
        raise DynamicsError(f"{p}: cannot read the distilled model ({type(e).__name__}: {first})") from None
    if not isinstance(ck, dict) or ck.get("format") not in (FORMAT, LATENT_FORMAT):
        raise DynamicsError(f"{path}: not a fast Stage I model (format {FORMAT!r} or {LATENT_FORMAT!r})")
    return ck


def model_from_checkpoint(ck: dict, device: str | torch.device = "cpu") -> "FastStage1 | LatentDynamics":
    """The model of a file read by :func:`load_fast_checkpoint`."""
    try:
        if ck["format"] == LATENT_FORMAT:
            return LatentDynamics.from_state(ck["state"], device=device)
        return FastStage1.from_state(ck["state"], device=device)
    except (KeyError, ValueError, RuntimeError, TypeError) as e:
        raise DynamicsError(f"fast Stage I model: its state is incomplete or inconsistent ({type(e).__name__}: {e})") from None


class FastHairDynamics:
    """Streams a fast model: the distilled :class:`~dgh_avatar.models.fast.FastStage1` (no state) or
    the latent dynamical system :class:`~dgh_avatar.models.latent.LatentDynamics` (quasi-static coarse
    stage + recurrent fine stage; ``use_fine=False`` runs its coarse stage alone)."""

    @renamed_keyword("body", "collider", hint=" (the same object: anything with sdf(points, pose))")
    def __init__(self, model: FastStage1, groom: np.ndarray | Groom | None = None, collider=None,
                 projection: Projection = "output", device: str | torch.device = "cpu", interpolation_k: int = 4,
                 meta: dict | None = None, return_tensor: bool = False, resample: bool = False, use_fine: bool = True):
        if projection not in ("none", "output", "state"):
            raise DynamicsError(f"projection must be 'none', 'output' or 'state', got {projection!r}")
        self.device = torch.device(device)
        self.model = model.to(self.device) if model.device != self.device else model
        self.meta = dict(meta or {})
        self.collider = collider if collider is not None else default_body()
        self.projection: Projection = projection  # "state" = "output" here: the model has no recurrent state
        self.interpolation_k = int(interpolation_k)
        self.return_tensor = bool(return_tensor)
        self._torch_collider = None
        self.recurrent = isinstance(self.model, LatentDynamics)
        self.use_fine = bool(use_fine)
        # the streaming interface of HairDynamics: the fine stage, where the model has one
        self.fine = self.model.flow if self.recurrent and self.use_fine else None
        self.set_groom(self.model.canonical if groom is None else groom, resample=resample)
        self.timings: dict[str, float] = {}
        self.reset()

    @classmethod
    @renamed_keyword("body", "collider", hint=" (the same object: anything with sdf(points, pose))")
    def from_checkpoint(cls, path: str | os.PathLike, groom=None, collider=None, **kw) -> "FastHairDynamics":
        ck = load_fast_checkpoint(path)
        dev = kw.get("device", "cpu")
        try:
            model = model_from_checkpoint(ck, dev)
        except DynamicsError as e:
            raise DynamicsError(f"{path}: {e}") from None
        return cls(model, groom, collider, meta=ck.get("meta", {}), **kw)

    @property
    def body(self):
        """The former name of :attr:`collider` (kept so that older code reads and sets it)."""
        return self.collider

    @body.setter
    def body(self, value) -> None:
        self.collider = value

    # ------------------------------------------------------------------ groom
    def set_groom(self, groom: np.ndarray | Groom, resample: bool = False) -> None:
        """The canonical groom to animate (any strand count; its strands follow the nearest guides)."""
        from .guides import GuideInterpolation

        V = self.model.canonical.shape[1]
        if isinstance(groom, Groom):
            if not groom.is_uniform or groom.points.shape[1] != V:
                if not resample:
                    raise DynamicsError(f"the groom's strands must have {V} vertices (the distilled model's); pass resample=True")
                groom = groom.resample(V)
            pts = groom.points
        else:
            pts = np.asarray(groom, np.float32)
        if pts.ndim != 3 or pts.shape[-1] != 3 or pts.shape[0] == 0:
            raise DynamicsError(f"groom must be [S, V, 3], got {list(pts.shape)}")
        if pts.shape[1] != V:
            if not resample:
                raise DynamicsError(f"the distilled model has strands of {V} vertices, the groom {pts.shape[1]}; pass resample=True")
            pts = Groom.from_points(pts).resample(V).points
        if not np.isfinite(pts).all():
            raise DynamicsError("groom contains NaN or inf")
        self.canonical = np.ascontiguousarray(pts, np.float32)
        self.rest_len = np.linalg.norm(np.diff(self.canonical.astype(np.float64), axis=1), axis=-1)  # [S, V-1]
        guides = self.model.canonical
        same = pts.shape == guides.shape and np.array_equal(pts, guides)
        if same:  # the guides themselves: each strand is its guide
            self._rows, self._index, self._weights = None, None, None
            self._index_np = np.arange(len(pts), dtype=np.int64)[:, None]
            self._weights_np = np.ones((len(pts), 1), np.float32)
        else:
            gi = GuideInterpolation(guides, pts, k=self.interpolation_k)
            used, inv = np.unique(gi.index, return_inverse=True)  # evaluate only the guides some strand follows
            self._index_np = np.ascontiguousarray(inv.reshape(gi.index.shape), np.int64)  # [D, k] into the used guides
            self._weights_np = np.ascontiguousarray(gi.weights, np.float32)  # [D, k]
            self._rows = torch.as_tensor(used, device=self.device)
            self._index = torch.as_tensor(self._index_np, device=self.device)
            self._weights = torch.as_tensor(self._weights_np, device=self.device)
        self._sub = self.model.restrict(self._rows if self._rows is None or len(self._rows) < len(guides) else None)
        if self._rows is not None and len(self._rows) == len(guides):
            self._rows = None  # every guide is used: index the full basis (no copy)
        dev = self.device
        self._canon_t = torch.as_tensor(self.canonical, device=dev)
        self._rest_t = torch.as_tensor(self.rest_len.astype(np.float32), device=dev)

    @property
    def num_strands(self) -> int:
        return int(self.canonical.shape[0])

    # ------------------------------------------------------------------ streaming
    def reset(self) -> None:
        self.t = 0
        self._poses: list[tuple[np.ndarray, np.ndarray]] = []
        if self.recurrent:
            self.model.reset()

    def _history(self) -> int:
        return KIN_FRAMES if self.recurrent else self.model.motion_history

    def _head_motion(self) -> np.ndarray | None:
        from .models.fine import head_motion

        K = self._history()
        if not K:
            return None
        rv, tr = (np.stack(x) for x in zip(*self._poses))
        return head_motion(rv, tr, len(rv) - 1, K)

    @torch.no_grad()
    def step(self, pose: HeadPose):
        """Hair of the next frame ``[S, V, 3]`` float32 (world; a device tensor with ``return_tensor``)."""
        if not isinstance(pose, HeadPose):
            raise DynamicsError(f"step expects a HeadPose, got {type(pose).__name__}")
        if not (np.isfinite(pose.rotation).all() and np.isfinite(pose.translation).all()):
            raise DynamicsError("pose has NaN or inf")
        tm = {"features": 0.0, "points": 0.0, "projection": 0.0}
        t0 = time.perf_counter()
        rv = pose.rotvec
        self._poses = (self._poses + [(rv, np.asarray(pose.translation, np.float64))])[-(self._history() + 1):]
        if self.recurrent:
            c = self.model.step(rv, pose.translation, self._head_motion(), fine=self.use_fine)
        else:
            c = self.model.coefficients(self.model.features(rv, pose.translation, self._head_motion()))
        t1 = time.perf_counter()
        tm["features"] = t1 - t0
        M = pose.matrix()  # x -> R x + (pivot + t - R pivot)
        g = self.model.displacement(c, *self._sub)  # [G, V, 3] the guides some strand follows
        if self.recurrent:  # head-frame displacements -> world
            g = g @ torch.as_tensor(M[:3, :3].T, dtype=g.dtype, device=g.device)
        if self.device.type == "cpu":  # one fused pass: interpolation + rigid transform
            from .projection import interpolate_posed

            pts = torch.empty(self._canon_t.shape, dtype=torch.float32)
            interpolate_posed(self.canonical, self._index_np, self._weights_np, g.numpy(),
                              np.ascontiguousarray(M[:3], np.float32), pts.numpy())
        else:
            Mt = torch.as_tensor(M, dtype=torch.float32, device=self.device)
            disp = g if self._index is None else torch.einsum("dk,dkvc->dvc", self._weights, g[self._index])
            pts = self._canon_t @ Mt[:3, :3].T + Mt[:3, 3] + disp
        t2 = time.perf_counter()
        tm["points"] = t2 - t1
        if self.projection != "none":
            roots = self._canon_t[:, 0] @ torch.as_tensor(M[:3, :3].T, dtype=torch.float32, device=self.device) + \
                torch.as_tensor(M[:3, 3], dtype=torch.float32, device=self.device)  # the rigid roots, pinned to the scalp
            pts = self._project(pts, roots, pose)
        tm["projection"] = time.perf_counter() - t2
        self.t += 1
        self.timings = tm
        if self.return_tensor:
            return pts
        out = pts.cpu().numpy() if pts.device.type != "cpu" else pts.numpy()
        if not np.isfinite(out).all():
            raise DynamicsError(f"the distilled model produced non-finite positions at frame {self.t - 1}")
        return out

    def _project(self, pts: torch.Tensor, roots: torch.Tensor, pose: HeadPose) -> torch.Tensor:
        from .projection import TorchCollider, project_strands, project_strands_torch
        from .sim import BodyCollider

        if self.device.type == "cpu":
            return torch.from_numpy(project_strands(pts.numpy(), roots.numpy(), self.rest_len, self.collider, pose))
        if not isinstance(self.collider, BodyCollider):
            raise DynamicsError("the projection on a GPU needs a BodyCollider body (SDF grids); pass projection='none' "
                                "or a collider (dgh_avatar.sim.BodyCollider.from_body / BodyCollider.load)")
        if self._torch_collider is None:
            self._torch_collider = TorchCollider(self.collider, self.device)
        return project_strands_torch(pts, roots, self._rest_t, self._torch_collider, pose)

    def run(self, motion: HeadMotion, progress: bool = False) -> np.ndarray:
        """A whole motion from a reset -> ``[T, S, V, 3]``."""
        self.reset()
        it = range(len(motion))
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="hair dynamics (fast)", unit="frame")
        frames = [self.step(motion[i]) for i in it]
        if self.return_tensor:
            return torch.stack(frames).cpu().numpy()
        return np.stack(frames)

    def project(self, points: np.ndarray, pose: HeadPose) -> np.ndarray:
        """The output projection alone (roots of the canonical groom at ``pose``)."""
        from .projection import project_strands

        roots = pose.apply(self.canonical[:, 0].astype(np.float64)).astype(np.float32)
        return project_strands(points, roots, self.rest_len, self.collider, pose)
