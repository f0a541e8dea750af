"""Stage I inference: learned hair dynamics, streamed frame by frame.

Convention:
    :class:`HairDynamics` holds a coarse model, optionally a fine model, the canonical groom
    (settled, head frame, ``[S, V, 3]``, any strand count: the models are implicit functions of
    position) and the collider. ``reset()`` starts a sequence; ``step(pose)`` returns the hair of the
    next frame ``[S, V, 3]`` float32 (world, metres). As the paper (section 3.3): at t = 0 the
    coarse model alone; at t = 1 the fine model with V^{t-2} = V^{t-1} (self-attention over the
    t = 0 result) and previous flow 0; after that the fine model recurrently on its own outputs.
    Without a fine model every frame is the coarse model's (the "coarse only" ablation).

    ``collider``: the body the hair sees and collides with, anything with ``sdf(points [N, 3], pose)
    -> [N]`` (negative inside; :class:`~dgh_avatar.sim.BodyCollider`, or a callable with that
    signature). Its posed SDF volume is built once per frame and shared by the coarse and the fine
    stage (the fine model anchored on the coarse one runs both at the same pose).

    ``projection`` (optional, off by default, reported separately in the evaluation): after the
    network, pin the roots to the head, push points out of the body along the SDF gradient and
    restore every segment's rest length from root to tip (follow-the-leader), a few rounds.
    ``"output"`` projects only what is returned; ``"state"`` also feeds the projected points back
    into the recurrence.

    ``timings`` after each step: seconds spent on the volumes (hair distance + body SDF), the
    U-Net encoders, the per-point MLP, and the projection.

    This is the reference path (the paper's networks). The SDK's hair layer runs the coarse model
    distilled into a per-groom displacement basis by default (:mod:`dgh_avatar.fast`, 10-100x faster,
    the same held-out L2: results/stage1_fast.json); ``HairLayer.from_checkpoints(..., fast=False)``
    runs this one.
"""
from __future__ import annotations

import os
import time
from typing import Literal

import numpy as np
import torch

from .deprecation import renamed_keyword
from .errors import DGHError
from .groom import Groom
from .motion import HeadMotion, HeadPose
from .models.fine import head_motion
from .models.mlp import pose_vector
from .models.volumes import BodyLike, body_sdf, body_sdf_volume, hair_distance_volume

_COLLIDER_HINT = " (the same object: anything with sdf(points, pose))"

Projection = Literal["none", "output", "state"]


class DynamicsError(ValueError, DGHError):
    """Incompatible checkpoints, grooms or inputs."""


_DEFAULT_BODY = None


def default_body():
    """The body the shipped checkpoints were trained with: the toy avatar (:func:`dgh_avatar.toy.toy_body`)
    as the simulator's collider (SDF grids, fast to query), built once per process (a few seconds)."""
    global _DEFAULT_BODY
    if _DEFAULT_BODY is None:
        from .sim import BodyCollider
        from .toy import toy_body

        _DEFAULT_BODY = BodyCollider.from_body(toy_body(), voxel_size=0.006)
    return _DEFAULT_BODY


class HairDynamics:
    """Stage I networks streamed frame by frame (see the module docstring)."""

    @renamed_keyword("body", "collider", hint=_COLLIDER_HINT)
    def __init__(self, coarse, fine=None, canonical: np.ndarray | Groom | None = None, collider: BodyLike | None = None,
                 meta: dict | None = None, projection: Projection = "none", chunk: int = 65536,
                 resample: bool = False, device: str | torch.device = "cpu"):
        self.coarse = coarse.eval()
        self.fine = fine.eval() if fine is not None else None
        self.meta = meta or {}
        self.device = torch.device(device)
        self.coarse.to(self.device)
        if self.fine is not None:
            self.fine.to(self.device)
            if not np.allclose(self.fine.grid.min, self.coarse.grid.min) or not np.allclose(self.fine.grid.max, self.coarse.grid.max):
                raise DynamicsError("coarse and fine checkpoints use different head-centric grids (trained on different data)")
        self.collider = collider if collider is not None else default_body()
        self.chunk = int(chunk)
        if projection not in ("none", "output", "state"):
            raise DynamicsError(f"projection must be 'none', 'output' or 'state', got {projection!r}")
        self.projection: Projection = projection
        self.grid = self.coarse.grid
        self.truncation = float(self.coarse.truncation)
        if canonical is None:
            canonical = self.meta.get("canonical")
            if canonical is None:
                raise DynamicsError("no canonical groom given and the checkpoint does not carry one")
            canonical = np.asarray(canonical, np.float32)
        self.set_groom(canonical, resample=resample)
        self.timings: dict[str, float] = {}
        self.reset()

    # ------------------------------------------------------------------ construction
    @classmethod
    @renamed_keyword("body", "collider", hint=_COLLIDER_HINT)
    def from_checkpoints(cls, coarse_ckpt: str | os.PathLike, fine_ckpt: str | os.PathLike | None = None,
                         groom: np.ndarray | Groom | None = None, collider: BodyLike | None = None,
                         **kw) -> "HairDynamics":
        """Load the coarse (and fine) checkpoints; ``groom`` defaults to the training groom stored in the
        coarse checkpoint; ``collider`` as in the module docstring (default: :func:`default_body`)."""
        from .models.checkpoint import build_model, load_checkpoint

        ck = load_checkpoint(coarse_ckpt, "coarse")
        coarse = build_model(ck)
        fine = None
        if fine_ckpt is not None:
            fk = load_checkpoint(fine_ckpt, "fine")
            if fk["meta"].get("groom_hash") != ck["meta"].get("groom_hash"):
                raise DynamicsError(f"{fine_ckpt} was trained on groom {fk['meta'].get('groom_hash')}, {coarse_ckpt} on "
                                    f"{ck['meta'].get('groom_hash')}: use checkpoints of the same training data")
            fine = build_model(fk)
        return cls(coarse, fine, groom, collider, meta=ck["meta"], **kw)

    def set_groom(self, groom: np.ndarray | Groom, resample: bool = False) -> None:
        """The canonical (settled, head-frame) groom to animate; any number of strands."""
        if isinstance(groom, Groom):
            if not groom.is_uniform:
                if not resample:
                    raise DynamicsError("the groom's strands have different vertex counts; pass resample=True")
                groom = groom.resample(int(self.meta.get("num_vertices", int(np.median(groom.vertex_counts)))))
            pts = groom.points
        else:
            pts = np.asarray(groom, np.float32)
        if pts.ndim != 3 or pts.shape[-1] != 3 or pts.shape[0] == 0 or pts.shape[1] < 2:
            raise DynamicsError(f"groom must be [S, V>=2, 3], got {list(pts.shape)}")
        if not np.isfinite(pts).all():
            raise DynamicsError("groom contains NaN or inf")
        want_v = self.meta.get("num_vertices")
        if want_v is not None and pts.shape[1] != int(want_v):
            if not resample:
                raise DynamicsError(f"the checkpoints were trained on strands of {want_v} vertices, the groom has {pts.shape[1]}; "
                                    f"resample it (Groom.resample({want_v})) or pass resample=True")
            pts = Groom.from_points(pts).resample(int(want_v)).points
        inside = ~self.grid.contains(pts.reshape(-1, 3))
        if inside.mean() > 0.05:
            raise DynamicsError(f"{inside.mean():.0%} of the groom lies outside the checkpoint's head-centric grid "
                                f"{self.grid.min.round(3).tolist()}..{self.grid.max.round(3).tolist()}: another avatar or units?")
        self.canonical = np.ascontiguousarray(pts, np.float32)
        self.rest_len = np.linalg.norm(np.diff(self.canonical.astype(np.float64), axis=1), axis=-1)  # [S, V-1]

    @property
    def num_strands(self) -> int:
        return int(self.canonical.shape[0])

    @property
    def body(self) -> BodyLike:
        """The former name of :attr:`collider` (kept so that older code reads and sets it)."""
        return self.collider

    @body.setter
    def body(self, value) -> None:
        self.collider = value

    # ------------------------------------------------------------------ streaming
    def reset(self) -> None:
        self.t = 0
        self._prev1: np.ndarray | None = None  # P^{t-1} [N, 3]
        self._prev2: np.ndarray | None = None
        self._flow: np.ndarray | None = None
        self._coarse_hist: list[np.ndarray] = []  # C^{t-2}, C^{t-1}: the fine stage's states when history="coarse"
        self._poses: list[tuple[np.ndarray, np.ndarray]] = []  # (rotvec, translation) of the frames so far (the last K + 1)

    def _check_pose(self, pose: HeadPose) -> None:
        if not isinstance(pose, HeadPose):
            raise DynamicsError(f"step expects a HeadPose, got {type(pose).__name__}")
        if not (np.isfinite(pose.rotation).all() and np.isfinite(pose.translation).all()):
            raise DynamicsError("pose has NaN or inf")

    def _head_motion(self, frames: int) -> torch.Tensor | None:
        """:func:`head_motion` over the last ``frames`` frames ending at this one ([1, 6K]), or None for 0.
        ``self._poses`` ends with this frame's pose (:meth:`step` appends it first)."""
        if not frames:
            return None
        rv, tr = (np.stack(x) for x in zip(*self._poses))
        return torch.from_numpy(head_motion(rv, tr, len(rv) - 1, frames))[None].to(self.device)

    @torch.no_grad()
    def _coarse(self, pose: HeadPose, tm: dict, body_volume: np.ndarray | None = None) -> np.ndarray:
        """The coarse model at ``pose`` -> [N, 3]; ``body_volume``: the posed body SDF volume at this
        pose when the caller built it already (the fine stage), else built here."""
        rigid = pose.apply(self.canonical).reshape(-1, 3).astype(np.float32)
        t0 = time.perf_counter()
        hv = hair_distance_volume(rigid, self.grid, self.truncation)
        bv = body_volume if body_volume is not None else body_sdf_volume(self.collider, self.grid, pose)
        tm["volumes"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        f = lambda a: torch.from_numpy(a)[None].to(self.device)  # noqa: E731
        feats = self.coarse.encode(f(hv), f(bv))
        tm["encode"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        pv = pose_vector(pose.rotvec, pose.translation)[None].to(self.device)
        piv = torch.from_numpy(pose.pivot)
        motion = self._head_motion(self.coarse.cfg.motion_history)
        out = np.empty_like(rigid)
        for s in range(0, rigid.shape[0], self.chunk):
            p = torch.from_numpy(rigid[s:s + self.chunk])[None].to(self.device)
            out[s:s + self.chunk] = (p + self.coarse.decode_points(feats, p, pv, pivot=piv, motion=motion))[0].cpu().numpy()
        tm["points"] += time.perf_counter() - t0
        return out

    @torch.no_grad()
    def _fine(self, pose: HeadPose, tm: dict) -> tuple[np.ndarray, np.ndarray]:
        p1, p2, flow = self._prev1, self._prev2, self._flow
        if self.fine.cfg.history == "coarse":  # the coarse model's outputs for the two previous poses
            p1 = self._coarse_hist[-1]
            p2 = self._coarse_hist[-2] if len(self._coarse_hist) > 1 else None
            flow = p1 - p2 if p2 is not None else np.zeros_like(p1)
        t0 = time.perf_counter()
        hv1 = hair_distance_volume(p1, self.grid, self.truncation)
        hv2 = hv1 if p2 is None else hair_distance_volume(p2, self.grid, self.truncation)
        mode = self.fine.cfg.anchor
        # one posed body volume per frame: the pose features and the coarse anchor see the same pose
        need_body = self.fine.e_pose is not None or mode == "coarse"
        bv = body_sdf_volume(self.collider, self.grid, pose) if need_body else None
        tm["volumes"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        f = lambda a: None if a is None else torch.from_numpy(a)[None].to(self.device)  # noqa: E731
        vflow, vpose = self.fine.encode(f(hv2), f(hv1), f(bv) if self.fine.e_pose is not None else None)
        tm["encode"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        pv = pose_vector(pose.rotvec, pose.translation)[None].to(self.device)
        anchor = None
        if mode == "rigid":
            anchor = pose.apply(self.canonical).reshape(-1, 3).astype(np.float32) - p1
        tm["points"] += time.perf_counter() - t0
        if mode == "coarse":
            c = self._coarse(pose, tm, body_volume=bv)
            self._coarse_hist = (self._coarse_hist + [c])[-2:]
            anchor = c - p1
        t0 = time.perf_counter()
        motion = self._head_motion(self.fine.cfg.motion_history)
        new_flow = np.empty_like(p1)
        for s in range(0, p1.shape[0], self.chunk):
            p = torch.from_numpy(p1[s:s + self.chunk])[None].to(self.device)
            fl = torch.from_numpy(flow[s:s + self.chunk])[None].to(self.device)
            an = None if anchor is None else torch.from_numpy(np.ascontiguousarray(anchor[s:s + self.chunk]))[None].to(self.device)
            new_flow[s:s + self.chunk] = self.fine.decode_points(vflow, vpose, p, pv, fl, an, motion)[0].cpu().numpy()
        tm["points"] += time.perf_counter() - t0
        return p1 + new_flow, new_flow

    def step(self, pose: HeadPose) -> np.ndarray:
        """Hair of the next frame [S, V, 3] float32 (world)."""
        self._check_pose(pose)
        tm = {"volumes": 0.0, "encode": 0.0, "points": 0.0, "projection": 0.0}
        S, V = self.canonical.shape[:2]
        keep = max(self.fine.cfg.motion_history if self.fine is not None else 0, self.coarse.cfg.motion_history) + 1
        self._poses = (self._poses + [(pose.rotvec, np.asarray(pose.translation, np.float64))])[-keep:]
        if self.t == 0 or self.fine is None:
            pts = self._coarse(pose, tm)
            flow = np.zeros_like(pts)
            self._coarse_hist = [pts]
            if self.fine is not None:  # t = 1 uses the t = 0 result for both past frames
                self._prev2 = None
        else:
            pts, flow = self._fine(pose, tm)
        out = pts
        if self.projection != "none":
            t0 = time.perf_counter()
            out = self.project(pts.reshape(S, V, 3), pose).reshape(-1, 3)
            tm["projection"] += time.perf_counter() - t0
            if self.projection == "state":
                flow = flow + (out - pts) if self._prev1 is not None else flow
                pts = out
        if not np.isfinite(pts).all():
            raise DynamicsError(f"the model produced non-finite positions at frame {self.t}")
        self._prev2 = None if self.t == 0 else self._prev1
        self._prev1 = np.ascontiguousarray(pts, np.float32)
        self._flow = np.ascontiguousarray(flow, np.float32)
        self.t += 1
        self.timings = tm
        return np.ascontiguousarray(out.reshape(S, V, 3), np.float32)

    def run(self, motion: HeadMotion, progress: bool = False) -> np.ndarray:
        """A whole motion from a reset -> [T, S, V, 3]."""
        self.reset()
        it = range(len(motion))
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="hair dynamics", unit="frame")
        return np.stack([self.step(motion[i]) for i in it])

    # ------------------------------------------------------------------ projection
    def project(self, points: np.ndarray, pose: HeadPose, rounds: int = 2, margin: float = 1e-3) -> np.ndarray:
        """Roots pinned to the head, points pushed out of the body, segment lengths restored."""
        x = np.asarray(points, np.float64).copy()  # [S, V, 3]
        roots = pose.apply(self.canonical[:, 0].astype(np.float64))
        for _ in range(rounds):
            x[:, 0] = roots
            flat = x[:, 1:].reshape(-1, 3)  # roots sit on the scalp and stay there
            d = body_sdf(self.collider, flat, pose).astype(np.float64)
            inside = d < margin
            if inside.any():
                n = _sdf_gradient(self.collider, flat[inside], pose)
                flat[inside] += (margin - d[inside])[:, None] * n
                x[:, 1:] = flat.reshape(x.shape[0], -1, 3)
            x = restore_lengths(x, self.rest_len)
        return x.astype(np.float32)


def _sdf_gradient(collider: BodyLike, points: np.ndarray, pose: HeadPose, h: float = 1e-3) -> np.ndarray:
    """Unit SDF gradient by central differences (works for any collider with an sdf)."""
    g = np.zeros_like(points)
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        g[:, a] = body_sdf(collider, points + e, pose) - body_sdf(collider, points - e, pose)
    n = np.linalg.norm(g, axis=1, keepdims=True)
    return g / np.maximum(n, 1e-12)


def restore_lengths(points: np.ndarray, rest_len: np.ndarray) -> np.ndarray:
    """Follow-the-leader: from root to tip, keep each segment's direction and set its rest length.
    points [S, V, 3], rest_len [S, V-1] -> [S, V, 3]."""
    x = np.asarray(points, np.float64).copy()
    for i in range(1, x.shape[1]):
        d = x[:, i] - x[:, i - 1]
        n = np.linalg.norm(d, axis=1, keepdims=True)
        d = np.where(n > 1e-12, d / np.maximum(n, 1e-12), 0.0)
        x[:, i] = x[:, i - 1] + d * rest_len[:, i - 1:i]
    return x
