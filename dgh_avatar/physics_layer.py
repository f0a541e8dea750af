"""The physics hair layer: the XPBD strand simulator as an SDK layer, beside the learned ``HairLayer``.

Any groom on any avatar gets dynamics at once, with no training: the guide strands are simulated by
:class:`~dgh_avatar.sim.HairSimulator` against the avatar's body collider (for a 3DGS avatar the
voxelized body of ``dgh_avatar.adapters.avatar.prepare_avatar(...).collider``: a head part that
turns with the pose about the neck pivot and a static torso part, no mesh needed), and a denser
render groom follows them through :class:`~dgh_avatar.guides.GuideInterpolation`.

Convention:
    The layer contract of :mod:`dgh_avatar.layer`: ``reset()`` starts a sequence, ``step(pose)``
    returns a :class:`~dgh_avatar.layer.LayerFrame` (rendered strands ``[D, V, 3]`` world metres
    and their hair Gaussians); frames must come in order at ``sim_config.fps`` (the simulator's
    state lives in the layer). The first ``step`` after ``reset()`` returns the settled groom
    placed rigidly at that pose, at rest (frame 0 of a sequence, as :meth:`HairSimulator.simulate`);
    later steps advance the simulation by ``1 / fps`` while the head moves to the new pose.

    Settling: the canonical guides are the gravity-free rest shape in the head frame; the settled
    shape (hanging under gravity, resting on the body) is computed once, at the first ``reset()``
    (or given as ``settled``), and every sequence starts from it.

    Rendered strands: interpolated from the simulated guides (a dense strand takes its own rigid
    motion plus the weighted non-rigid part of its nearest guides, settling sag included); with
    ``project=True`` (default) rendered points that the interpolation put inside the body are
    moved out along the collider's SDF gradient to ``sim_config.collision_margin`` (the guides
    themselves are collided by the simulator).

    Gaussians: the appearance model's when one is given (:class:`~dgh_avatar.appearance.HairAppearance`,
    e.g. from ``dgh fit``), else geometric (:func:`~dgh_avatar.strand_gaussians.strands_to_gaussians`:
    the groom's colours as SH degree 0, fixed radius and opacity), as :class:`HairLayer` does.

Everything is deterministic: the same groom, body, settings and poses give bitwise the same frames.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from .errors import DGHError
from .groom import Groom
from .guides import GuideInterpolation
from .layer import LayerFrame
from .motion import HeadPose
from .sim import BodyCollider, HairSimulator, SimConfig
from .strand_gaussians import DEFAULT_OPACITY, DEFAULT_RADIUS, LengthRule, strands_to_gaussians


PROJECTION_STEPS = 4  # SDF projections of the rendered points per frame (see PhysicsHairLayer._push_out)


class PhysicsLayerError(ValueError, DGHError):
    """The physics layer cannot be built from the given groom, body or settings."""


def pick_guides(num_strands: int, max_guides: int | None) -> np.ndarray:
    """Indices of evenly spaced guide strands (all of them when ``max_guides`` is None or enough);
    the same rule as the geometry dataset writer, so a layer and a dataset pick the same guides."""
    if max_guides is None or num_strands <= max_guides:
        return np.arange(num_strands)
    if max_guides < 1:
        raise PhysicsLayerError(f"max_guides must be >= 1, got {max_guides}")
    return np.unique(np.linspace(0, num_strands - 1, max_guides).round().astype(int))


class PhysicsHairLayer:
    """XPBD-simulated hair as a layer (see the module docstring).

    guides: canonical guide strands (a :class:`Groom`, resampled to its median vertex count when the
        strands differ, or ``[S, V, 3]``), head frame, metres; the simulated rest shape.
    collider: the body (:class:`~dgh_avatar.sim.BodyCollider`; None: no collisions).
    render_groom: the dense canonical groom to render (``[D, V, 3]`` or a :class:`Groom` with the
        guides' vertex count); default: the guides themselves.
    colors: ``[D, 3]`` per rendered strand (default: the render groom's, else the guides').
    appearance: optional :class:`~dgh_avatar.appearance.HairAppearance`.
    sim_config: simulator settings (default :class:`SimConfig`); ``fps`` is the frame rate of ``step``.
    settled: the settled guides ``[S, V, 3]`` (head frame) when already known; else settled at reset.
    project: push rendered points out of the body (see the module docstring).
    ``timings`` holds the seconds of the last step: ``simulate``, ``interpolate``, ``project``, ``appearance``.
    """

    def __init__(self, guides: Groom | np.ndarray, collider: BodyCollider | None = None,
                 render_groom: Groom | np.ndarray | None = None, colors: np.ndarray | None = None,
                 appearance=None, sim_config: SimConfig | None = None, settled: np.ndarray | None = None,
                 project: bool = True, interpolation_k: int = 4, view_origin: np.ndarray | None = None,
                 radius: float = DEFAULT_RADIUS, length_rule: LengthRule = "half", opacity: float = DEFAULT_OPACITY):
        guide_colors = None
        if isinstance(guides, Groom):
            if not guides.is_uniform:
                guides = guides.resample(int(np.median(guides.vertex_counts)))
            guide_colors = guides.colors
            guides = guides.points
        g = np.asarray(guides, np.float32)
        if g.ndim != 3 or g.shape[-1] != 3 or g.shape[0] == 0 or g.shape[1] < 2:
            raise PhysicsLayerError(f"guides must be [S>0, V>=2, 3], got {list(g.shape)}")
        self.sim = HairSimulator(g, collider, sim_config)
        self.collider = collider
        self.guides = g
        dense = None
        if render_groom is not None:
            if isinstance(render_groom, Groom):
                if colors is None:
                    colors = render_groom.colors
                if not render_groom.is_uniform or render_groom.vertex_counts[0] != g.shape[1]:
                    render_groom = render_groom.resample(g.shape[1])
                render_groom = render_groom.points
            dense = np.asarray(render_groom, np.float32)
        self.interp = GuideInterpolation(g, dense, k=interpolation_k) if dense is not None else None
        if colors is None:
            colors = guide_colors if self.interp is None and guide_colors is not None else None
        if colors is None:
            from .groom import DEFAULT_COLOR

            colors = np.tile(np.asarray(DEFAULT_COLOR, np.float32), (self.num_strands, 1))
        colors = np.asarray(colors, np.float32)
        if colors.shape != (self.num_strands, 3):
            raise PhysicsLayerError(f"colors must be [{self.num_strands}, 3] (one per rendered strand), "
                                    f"got {list(colors.shape)}")
        self._colors = torch.from_numpy(np.ascontiguousarray(colors))
        self.appearance = appearance
        if appearance is not None and appearance.num_vertices != g.shape[1]:
            raise PhysicsLayerError(f"the appearance model was trained on strands of {appearance.num_vertices} "
                                    f"vertices, the guides have {g.shape[1]}")
        self.project = bool(project)
        self.view_origin = None if view_origin is None else np.asarray(view_origin, np.float32)
        self._kw = dict(radius=radius, length_rule=length_rule, opacity=opacity, sh_degree=0)
        if settled is not None:
            s = np.asarray(settled, np.float32)
            if s.shape != g.shape:
                raise PhysicsLayerError(f"settled guides {list(s.shape)} do not match the guides {list(g.shape)}")
            self.sim.settled = s.copy()
        self.timings: dict[str, float] = {}
        self.settle_seconds = 0.0
        self._fresh = True
        self.reset()

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def from_groom(cls, groom: Groom, collider: BodyCollider | None = None, max_guides: int | None = 1000,
                   num_vertices: int | None = None, **kw) -> "PhysicsHairLayer":
        """Simulate at most ``max_guides`` evenly spaced strands of ``groom`` and render all of it.

        ``num_vertices``: resample every strand to this count (default: the median count)."""
        V = int(num_vertices or np.median(groom.vertex_counts))
        full = groom if groom.is_uniform and groom.vertex_counts[0] == V else groom.resample(V)
        idx = pick_guides(full.num_strands, max_guides)
        guides = full.select(idx)
        render = None if len(idx) == full.num_strands else full
        return cls(guides, collider, render_groom=render, colors=None if render is not None else full.colors, **kw)

    # ------------------------------------------------------------------ views
    @property
    def num_strands(self) -> int:
        """Rendered strands (the render groom's, else the guides')."""
        return self.interp.num_strands if self.interp is not None else int(self.guides.shape[0])

    @property
    def canonical(self) -> np.ndarray:
        """Canonical rendered strands ``[D, V, 3]`` (head frame, gravity-free)."""
        return self.interp.dense if self.interp is not None else self.guides

    @property
    def settled(self) -> np.ndarray:
        """Settled guides ``[S, V, 3]`` (head frame)."""
        return self.sim.settled.copy()

    @property
    def config(self) -> SimConfig:
        return self.sim.config

    # ------------------------------------------------------------------ the layer contract
    def reset(self) -> None:
        """Start a sequence: settle once (the first time), then the next ``step`` places the settled
        groom at its pose."""
        if self.sim.settled is None:
            t0 = time.perf_counter()
            self.sim.settle()
            self.settle_seconds = time.perf_counter() - t0
        self._fresh = True

    def step(self, pose: HeadPose) -> LayerFrame:
        t0 = time.perf_counter()
        fresh = self._fresh
        if fresh:
            self.sim.reset(self.sim.settled, pose)
            guides = self.sim.points()
            self._fresh = False
        else:
            guides = self.sim.step(pose)
        if fresh and self.project and self.collider is not None:
            # the first frame is the settled groom rigidly posed, before any collision step: at a pose
            # far from rest (a clip's first frame) it can lie inside the body (17% of the points on the
            # Mixamo test clip), so its guides are projected out with their lengths kept (the
            # simulator's own collision clears its state from the next step on)
            from .projection import project_strands

            rest = np.linalg.norm(np.diff(guides.astype(np.float64), axis=1), axis=-1)
            guides = project_strands(guides, guides[:, 0], rest, self.collider, pose, rounds=4,
                                     margin=float(self.config.collision_margin))
        tm = {"simulate": time.perf_counter() - t0}
        t0 = time.perf_counter()
        pts = self.interp.apply(guides, pose) if self.interp is not None else guides
        tm["interpolate"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if self.project and self.interp is not None and self.collider is not None:
            pts = self._push_out(pts, pose)
        tm["project"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if self.appearance is not None:
            cloud = self.appearance.gaussians(pts, view_origin=self.view_origin, pose=pose, roots=self.canonical[:, 0])
        else:
            cloud = strands_to_gaussians(torch.from_numpy(pts), self._colors, **self._kw)
        tm["appearance"] = time.perf_counter() - t0
        self.timings = tm
        return LayerFrame(pts, cloud)

    def _push_out(self, pts: np.ndarray, pose: HeadPose) -> np.ndarray:
        return push_out_of_body(pts, self.collider, pose, float(self.config.collision_margin))


def push_out_of_body(pts: np.ndarray, collider: BodyCollider, pose: HeadPose, margin: float = 0.002,
                     pinned: int = 2) -> np.ndarray:
    """Strand points ``[S, V, 3]`` inside the posed body -> on its surface plus ``margin`` (metres),
    along the SDF gradient. The first ``pinned`` vertices of each strand are left alone: they are
    pinned to the scalp (kinematic in the simulator too), where a voxelized body's surface may sit a
    voxel off the groom's."""
    free = np.ascontiguousarray(pts[:, pinned:], np.float32).reshape(-1, 3)
    moved = False
    # a few projections: one step along the gradient of a voxel SDF can land short where the
    # field bends (creases between the head and the shoulders)
    for _ in range(PROJECTION_STEPS):
        d, n = collider.sdf(free, pose, normals=True)
        bad = np.nonzero(d < 0)[0]
        if len(bad) == 0:
            break
        free[bad] += ((margin - d[bad])[:, None] * n[bad]).astype(np.float32)
        moved = True
    if not moved:
        return pts
    out = np.array(pts, np.float32)
    out[:, pinned:] = free.reshape(pts.shape[0], -1, 3)
    return out


class BodyProjectedInterpolation:
    """A :class:`~dgh_avatar.guides.GuideInterpolation` whose dense strands are pushed out of the body
    (:func:`push_out_of_body`): interpolating between guides that each clear the body can still put a
    dense strand inside it (between two guides wrapped around the neck). Same ``apply``; the other
    attributes are the wrapped interpolation's."""

    def __init__(self, interp: GuideInterpolation, collider: BodyCollider, margin: float = 0.002):
        self.interp, self.collider, self.margin = interp, collider, float(margin)

    def __getattr__(self, name):
        return getattr(self.interp, name)

    def apply(self, guides_t: np.ndarray, pose: HeadPose) -> np.ndarray:
        return push_out_of_body(self.interp.apply(guides_t, pose), self.collider, pose, self.margin)


__all__ = ["BodyProjectedInterpolation", "PhysicsHairLayer", "PhysicsLayerError", "pick_guides", "push_out_of_body"]
