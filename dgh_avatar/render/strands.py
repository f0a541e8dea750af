"""Strand ground-truth renderer: the "real" hair the appearance model learns from.

Hair is drawn as thin screen-space ribbons (capsules around each segment), anti-aliased by
supersampling, shaded with Kajiya-Kay (diffuse plus two specular lobes on tangents shifted along
the strand normal: a white-ish primary and a secondary tinted by the hair colour), with per-strand
colour variation and self-shadowing through a deep opacity volume built from the hair in light
space; the body mesh is rasterised into the same z-buffer (Lambert shading, and it casts and
receives shadows through a light-space shadow map). This is deliberately a different model of
hair than Gaussians: tangents, occlusion and shadows change with motion, so a static
per-Gaussian colour cannot reproduce it.

Convention:
    - Camera: :class:`~dgh_avatar.camera.Camera` (OpenCV, pixel centres at +0.5); world metres,
      y up (see :mod:`dgh_avatar`).
    - Strands ``[S, V, 3]`` root first; colours linear RGB ``[S, 3]``.
    - Lighting is fixed in the world (:class:`LightRig`): one directional key light and an
      ambient term, the same for every frame and camera (the paper's "constant lighting").
    - Output ``rgb`` is display-referred: shading is done in linear RGB, then sRGB-encoded
      (``settings.srgb``) and clipped to [0, 1] over the background colour (given in the output
      space). ``mask`` is the hair coverage (share of a pixel's samples whose nearest surface is
      hair), ``body_mask`` the same for the body, ``depth`` the camera-space z averaged over the
      covered samples (0 where nothing is covered).
    - Deterministic: no randomness except the per-strand colour variation, drawn from
      ``settings.seed`` and the strand index (so it is the same in every frame).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ..camera import Camera
from .strand_kernels import (_raster_segments, _raster_triangles, _resolve, _shade_body, _shade_hair,  # numba kernels
                             _splat_density, _trilinear)

# numba's OpenMP pool and torch's are separate; with the default (active) wait policy the idle
# pool keeps spinning on the cores the other needs, which on a 2-core machine more than doubles
# wall time. Passive waiting costs a few microseconds per parallel region. setdefault: a user's
# own setting wins; it only affects an OpenMP runtime loaded after this point (numba's is loaded
# lazily at the first parallel kernel call).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

KIND_NONE, KIND_HAIR, KIND_BODY = 0, 1, 2


@dataclass
class LightRig:
    """The fixed light set-up: a directional key light and ambient light (linear RGB)."""

    key_direction: tuple[float, float, float] = (0.45, 0.75, 0.55)  # towards the light
    key_color: tuple[float, float, float] = (1.1, 1.06, 1.0)
    ambient: tuple[float, float, float] = (0.14, 0.145, 0.16)


@dataclass
class HairShading:
    """Kajiya-Kay parameters (Scheuermann's two shifted lobes)."""

    diffuse: float = 0.85
    primary_strength: float = 0.45
    primary_exponent: float = 90.0
    primary_shift: float = -0.10  # along the strand normal; primary moves towards the tip
    primary_color: tuple[float, float, float] = (1.0, 0.97, 0.92)
    secondary_strength: float = 0.6
    secondary_exponent: float = 22.0
    secondary_shift: float = 0.12  # secondary lobe, tinted by the hair colour
    color_variation: float = 0.18  # std of the per-strand log brightness
    hue_variation: float = 0.04  # std of the per-strand per-channel log tint
    width: float = 5e-4  # ribbon width in metres (a wisp; real hairs are thinner than a pixel)
    min_width_px: float = 0.75  # never thinner than this (output pixels), so strands do not break up
    shadow_absorption: float = 2.0  # optical depth per unit of projected ribbon coverage (a ribbon stands for a wisp)
    shadow_bias_voxels: float = 1.0  # look up the hair shadow this far towards the light


@dataclass
class StrandRenderSettings:
    supersample: int = 3  # samples per pixel along each axis
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    body_color: tuple[float, float, float] = (0.62, 0.47, 0.38)  # linear albedo
    body_mode: str = "shaded"  # "shaded", "holdout" (occludes, drawn as background), "none"
    srgb: bool = True
    shadow_grid: int = 64  # deep-opacity volume resolution (per axis)
    shadow_map: int = 256  # body shadow map resolution
    body_shadow: bool = True
    seed: int = 0
    lights: LightRig = field(default_factory=LightRig)
    hair: HairShading = field(default_factory=HairShading)


class StrandRender(NamedTuple):
    rgb: np.ndarray  # [H, W, 3] float32 in [0, 1]
    mask: np.ndarray  # [H, W] float32 hair coverage
    depth: np.ndarray  # [H, W] float32, 0 where empty
    body_mask: np.ndarray  # [H, W] float32 body coverage


# ---------------------------------------------------------------------- helpers
def _normalize(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), eps)


def strand_colors(base: np.ndarray, hair: HairShading, seed: int) -> np.ndarray:
    """Per-strand colour variation: [S, 3] linear RGB, the same for a seed in every frame."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED]))
    S = base.shape[0]
    bright = np.exp(hair.color_variation * rng.standard_normal(S))[:, None]
    tint = np.exp(hair.hue_variation * rng.standard_normal((S, 3)))
    return np.clip(base * bright * tint, 0.0, 1.0)


def vertex_tangents(points: np.ndarray) -> np.ndarray:
    """Per-vertex unit tangents [S, V, 3] (central differences, one-sided at the ends)."""
    d = np.empty_like(points)
    d[:, 1:-1] = points[:, 2:] - points[:, :-2]
    d[:, 0] = points[:, 1] - points[:, 0]
    d[:, -1] = points[:, -1] - points[:, -2]
    t = _normalize(d)
    bad = np.linalg.norm(d, axis=-1) < 1e-12
    t[bad] = (0.0, -1.0, 0.0)
    return t


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals of a triangle mesh [V, 3]."""
    v = vertices[faces]
    fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return _normalize(n)


def sphere_mesh(center=(0.0, 1.62, 0.0), radius: float = 0.095, rings: int = 16, segments: int = 24):
    """A UV sphere (vertices [V, 3], faces [F, 3]): a stand-in head for tests and benchmarks."""
    c = np.asarray(center, np.float64)
    th = np.linspace(0, np.pi, rings + 1)
    ph = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    verts = [c + radius * np.array([0, 1.0, 0])]
    for t in th[1:-1]:
        for p in ph:
            verts.append(c + radius * np.array([np.sin(t) * np.sin(p), np.cos(t), np.sin(t) * np.cos(p)]))
    verts.append(c + radius * np.array([0, -1.0, 0]))
    verts = np.array(verts)
    faces = []
    for j in range(segments):
        faces.append([0, 1 + j, 1 + (j + 1) % segments])
    for r in range(rings - 2):
        a0, b0 = 1 + r * segments, 1 + (r + 1) * segments
        for j in range(segments):
            j1 = (j + 1) % segments
            faces.append([a0 + j, b0 + j, b0 + j1])
            faces.append([a0 + j, b0 + j1, a0 + j1])
    last = len(verts) - 1
    base = 1 + (rings - 2) * segments
    for j in range(segments):
        faces.append([base + j, last, base + (j + 1) % segments])
    return verts.astype(np.float32), np.array(faces, np.int64)


def _body_arrays(body, body_vertices):
    if body is None:
        return None, None
    if isinstance(body, (tuple, list)):
        verts, faces = body
    else:
        verts, faces = body.vertices, body.faces
    if body_vertices is not None:
        verts = body_vertices
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    if verts.ndim != 2 or verts.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"body: vertices must be [V, 3] and faces [F, 3], got {list(verts.shape)} and {list(faces.shape)}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(verts)):
        raise ValueError("body: face indices out of range")
    return verts, faces


class _LightSpace:
    """Orthonormal frame of the key light: (u, v) across the beam, s = depth away from the light."""

    def __init__(self, direction) -> None:
        w = _normalize(np.asarray(direction, np.float64))
        a = np.array([0.0, 0.0, 1.0]) if abs(w[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        u = _normalize(np.cross(a, w))
        v = np.cross(w, u)
        self.M = np.stack([u, v, -w])  # rows; third coordinate grows away from the light

    def __call__(self, p: np.ndarray) -> np.ndarray:
        return p @ self.M.T


def _hair_shadow_volume(pts_l: np.ndarray, seg_len: np.ndarray, width: float, res: int, absorption: float):
    """Deep opacity volume in light space: transmittance grid, its origin and cell size."""
    flat = pts_l.reshape(-1, 3)
    lo = flat.min(0)
    hi = flat.max(0)
    pad = 0.05 * (hi - lo).max() + 1e-3
    lo, hi = lo - pad, hi + pad
    cell = (hi - lo) / res
    # Two samples per segment, each carrying half its projected area (length x width); divided by
    # the voxel cross-section this is the share of a light ray's area the hair covers.
    mids_a = 0.75 * pts_l[:, :-1] + 0.25 * pts_l[:, 1:]
    mids_b = 0.25 * pts_l[:, :-1] + 0.75 * pts_l[:, 1:]
    samples = np.concatenate([mids_a.reshape(-1, 3), mids_b.reshape(-1, 3)])
    w = np.concatenate([seg_len.reshape(-1), seg_len.reshape(-1)]) * (0.5 * width / (cell[0] * cell[1]))
    grid = np.zeros((res, res, res))
    _splat_density(samples, w, lo, cell, res, grid)
    od = np.cumsum(grid, axis=2) - 0.5 * grid  # optical depth from the light to each voxel centre
    return np.exp(-absorption * od), lo, cell


# ---------------------------------------------------------------------- renderer
def render_strands(
    points,  # [S, V, 3] world, root first
    camera: Camera,
    colors=None,  # [S, 3] linear RGB (default: dgh_avatar.groom.DEFAULT_COLOR)
    body=None,  # object with .vertices [Vb, 3] and .faces [F, 3], or a (vertices, faces) tuple
    body_vertices=None,  # [Vb, 3] posed vertices overriding body.vertices
    settings: StrandRenderSettings | None = None,
) -> StrandRender:
    """Render strands (and the body) into ``camera``. See the module docstring."""
    st = settings or StrandRenderSettings()
    hs = st.hair
    P = np.asarray(points, np.float64)
    if P.ndim != 3 or P.shape[2] != 3 or P.shape[1] < 2:
        raise ValueError(f"render_strands: points must be [S, V>=2, 3], got {list(P.shape)}")
    if not np.isfinite(P).all():
        raise ValueError("render_strands: points contain NaN or Inf")
    S, V = P.shape[:2]
    if colors is None:
        from ..groom import DEFAULT_COLOR

        colors = np.tile(np.asarray(DEFAULT_COLOR, np.float64), (S, 1))
    base = np.asarray(colors, np.float64).reshape(-1, 3)
    if base.shape[0] == 1:
        base = np.tile(base, (S, 1))
    if base.shape[0] != S:
        raise ValueError(f"render_strands: {S} strands but {base.shape[0]} colours")
    if st.body_mode not in ("shaded", "holdout", "none"):
        raise ValueError(f"unknown body_mode {st.body_mode!r}; use 'shaded', 'holdout' or 'none'")
    bverts, bfaces = _body_arrays(body if st.body_mode != "none" else None, body_vertices)
    ss = int(st.supersample)
    if ss < 1:
        raise ValueError("supersample must be >= 1")
    W, H = camera.width, camera.height
    Ws, Hs = W * ss, H * ss
    Rc = camera.R.double().numpy()
    tc = camera.t.double().numpy()
    Kc = camera.K.double().numpy()
    fx, fy, cx, cy = Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]
    campos = -Rc.T @ tc
    near = float(camera.near)
    band = max(8, ss * 8)

    zbuf = np.full((Hs, Ws), np.inf)
    kind = np.zeros((Hs, Ws), np.int8)
    prim = np.full((Hs, Ws), -1, np.int64)
    param = np.zeros((Hs, Ws, 2))

    def to_screen(p):
        pc = p @ Rc.T + tc
        z = pc[..., 2]
        zs = np.where(z > near, z, 1.0)
        return (fx * pc[..., 0] / zs + cx) * ss, (fy * pc[..., 1] / zs + cy) * ss, z

    # hair
    u, v, z = to_screen(P)
    zmid = 0.5 * (z[:, 1:] + z[:, :-1])
    f_ss = 0.5 * (fx + fy) * ss
    hw = np.maximum(0.5 * hs.width * f_ss / np.maximum(zmid, near), 0.5 * hs.min_width_px * ss)
    _raster_segments(u[:, :-1].ravel(), v[:, :-1].ravel(), z[:, :-1].ravel(), u[:, 1:].ravel(), v[:, 1:].ravel(),
                     z[:, 1:].ravel(), hw.ravel(), Ws, Hs, band, near, zbuf, kind, prim, param)
    # body
    if bverts is not None and len(bfaces):
        bu, bv, bz = to_screen(bverts)
        _raster_triangles(bu, bv, bz, bfaces, Ws, Hs, band, near, True, KIND_BODY, zbuf, kind, prim, param)

    # ------------------------------------------------------------------ shading (linear RGB)
    lights = st.lights
    Ldir = _normalize(np.asarray(lights.key_direction, np.float64))
    key = np.asarray(lights.key_color, np.float64)
    amb = np.asarray(lights.ambient, np.float64)
    ls = _LightSpace(Ldir)
    P_l = ls(P)
    seg_len = np.linalg.norm(P[:, 1:] - P[:, :-1], axis=-1)
    T_grid, g_lo, g_cell = _hair_shadow_volume(P_l, seg_len, hs.width, st.shadow_grid, hs.shadow_absorption)
    bias = np.array([0.0, 0.0, hs.shadow_bias_voxels]) * g_cell

    def hair_shadow(points_world):
        pl = ls(points_world) - bias
        return _trilinear(T_grid, (pl - g_lo) / g_cell - 0.5)

    body_sm = None
    if st.body_shadow and bverts is not None and len(bfaces):
        body_sm = _body_shadow_map(ls, bverts, bfaces, P_l, st.shadow_map)

    def body_shadow(points_world):
        if body_sm is None:
            return np.ones(len(points_world))
        return _lookup_shadow_map(body_sm, ls(points_world))

    # Light reaching each strand vertex (hair volume x body shadow map), interpolated along segments.
    vis_v = (hair_shadow(P.reshape(-1, 3)) * body_shadow(P.reshape(-1, 3))).reshape(S, V)
    hair_params = np.array([hs.diffuse, hs.primary_strength, hs.primary_exponent, hs.primary_shift,
                            hs.secondary_strength, hs.secondary_exponent, hs.secondary_shift], np.float64)
    color = np.zeros((Hs, Ws, 3))
    _shade_hair(kind, prim, param, P, vertex_tangents(P), vis_v, strand_colors(base, hs, st.seed), P[:, 0].mean(0),
                campos, Ldir, key, amb, np.asarray(hs.primary_color, np.float64), hair_params, color)
    if bverts is not None and len(bfaces) and st.body_mode == "shaded":
        vn = vertex_normals(bverts, bfaces)
        # per-vertex shadows: the body mesh is fine enough, and it keeps the lookups O(vertices)
        bvis = hair_shadow(bverts) * body_shadow(bverts + 2e-3 * vn)
        _shade_body(kind, prim, param, bfaces, bverts, vn, bvis, campos, Ldir, key, amb,
                    np.asarray(st.body_color, np.float64), color)

    # ------------------------------------------------------------------ resolve
    out_c = np.zeros((H, W, 3), np.float32)
    hair_cov = np.zeros((H, W), np.float32)
    body_cov = np.zeros((H, W), np.float32)
    depth = np.zeros((H, W), np.float32)
    bg = np.asarray(st.background, np.float64)
    holdout = st.body_mode == "holdout"
    _resolve(kind, zbuf, color, ss, bg, bool(st.srgb), holdout, out_c, hair_cov, body_cov, depth)
    return StrandRender(out_c, hair_cov, depth, body_cov)


def _body_shadow_map(ls: _LightSpace, bverts: np.ndarray, bfaces: np.ndarray, hair_l: np.ndarray, res: int):
    """Orthographic depth map of the body seen from the key light, over the hair and body extent."""
    bl = ls(bverts)
    allp = np.concatenate([bl, hair_l.reshape(-1, 3)])
    lo = allp[:, :2].min(0)
    hi = allp[:, :2].max(0)
    pad = 0.02 * (hi - lo).max() + 1e-3
    lo, hi = lo - pad, hi + pad
    cell = (hi - lo).max() / res
    su = (bl[:, 0] - lo[0]) / cell
    sv = (bl[:, 1] - lo[1]) / cell
    zb = np.full((res, res), np.inf)
    kind = np.zeros((res, res), np.int8)
    prim = np.full((res, res), -1, np.int64)
    param = np.zeros((res, res, 2))
    # Light-space depth may be negative; shift it so the near test (z > near) never rejects.
    off = bl[:, 2].min() - 1.0
    _raster_triangles(su, sv, bl[:, 2] - off, bfaces, res, res, 16, 0.0, False, KIND_BODY, zb, kind, prim, param)
    return zb + off, lo, cell


def _lookup_shadow_map(sm, pl: np.ndarray) -> np.ndarray:
    """Percentage-closer filtered (3 x 3) visibility of light-space points."""
    zb, lo, cell = sm
    res = zb.shape[0]
    bias = 1.5 * cell
    gx = (pl[:, 0] - lo[0]) / cell - 0.5
    gy = (pl[:, 1] - lo[1]) / cell - 0.5
    vis = np.zeros(len(pl))
    for ox in (-1, 0, 1):
        for oy in (-1, 0, 1):
            ix = np.clip(np.round(gx + ox).astype(np.int64), 0, res - 1)
            iy = np.clip(np.round(gy + oy).astype(np.int64), 0, res - 1)
            vis += (pl[:, 2] <= zb[iy, ix] + bias)
    return vis / 9.0
