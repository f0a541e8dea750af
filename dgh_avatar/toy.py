"""The procedural toy avatar: an upper-body proxy, its body Gaussians and procedural grooms.

Used by the tests, the demo and the dataset generator, so that everything runs with no assets.

Convention:
    Metres, right-handed, y up, the avatar faces +z, canonical pose; the neck joint (head pivot) is
    :data:`dgh_avatar.motion.DEFAULT_PIVOT` = (0, 1.50, 0). The body is a smooth union of analytic
    shapes (:func:`toy_sdf`): a head ellipsoid (half axes 7.5 x 10 x 9 cm, centre (0, 1.62, 0.01)), a
    neck capsule (radius 5 cm, axis y = 1.45 .. 1.56), a shoulder capsule (radius 6 cm, x = +-0.15 at
    y = 1.385, 0.42 m across) and a rounded chest box (y = 1.05 .. 1.41, 0.20 m deep), meshed by
    marching cubes (:func:`toy_body`). Grooms are canonical (unsimulated) strands rooted on the
    scalp, ``num_vertices`` points from root to tip, every vertex outside the body
    (``body.sdf >= 0``; non-root vertices at least :data:`HAIR_MARGIN`).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .body import BodyError, BodyModel
from .gaussians import GaussianCloud
from .groom import DEFAULT_THICKNESS, Groom, GroomError
from .motion import DEFAULT_PIVOT

HEAD_CENTER = (0.0, 1.62, 0.01)
HEAD_RADII = (0.075, 0.10, 0.09)
NECK_BAND = (1.44, 1.54)  # head weight 0 below, 1 above (smoothstep between)
HAIR_MARGIN = 0.002  # non-root hair vertices stay this far outside the body (metres)
ROOT_OFFSET = 0.001  # roots sit this far outside the scalp along its normal

SKIN_COLOR = (0.86, 0.66, 0.54)
SHIRT_COLOR = (0.18, 0.30, 0.52)
SCALP_COLOR = (0.55, 0.40, 0.32)
EYE_COLOR = (0.10, 0.08, 0.07)


# ---------------------------------------------------------------------- analytic SDF
def _smin(a, b, k):
    """Polynomial smooth minimum (blend radius ``k``)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1.0 - h) + a * h - k * h * (1.0 - h)


def _sd_ellipsoid(p, c, r):
    # first-order exact at the surface (unit gradient there); inside, the deeper of that estimate
    # and the bound (|q| - 1) * min(r), which is exact on the minor axis
    q = (p - c) / r
    k0 = np.linalg.norm(q, axis=-1)
    k1 = np.linalg.norm((p - c) / (r * r), axis=-1)
    d = k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)
    return np.where(k0 < 1.0, np.minimum(d, (k0 - 1.0) * r.min()), d)


def _sd_capsule(p, a, b, r):
    pa, ba = p - a, b - a
    h = np.clip((pa @ ba) / (ba @ ba), 0.0, 1.0)
    return np.linalg.norm(pa - h[..., None] * ba, axis=-1) - r


def _sd_round_box(p, c, half, r):
    q = np.abs(p - c) - (half - r)
    return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(-1), 0.0) - r


def toy_sdf(points: np.ndarray) -> np.ndarray:
    """Analytic signed distance of the toy upper body, canonical pose: ``[..., 3] -> [...]`` float32.

    Exact for the capsules and the box, first-order exact at the head surface; the smooth unions
    (blend radii 5, 3 and 2.5 cm) make it a slight under-estimate in the blends.
    """
    p = np.asarray(points, np.float64)
    if p.shape[-1] != 3:
        raise BodyError(f"toy_sdf: points must have shape [..., 3], got {list(p.shape)}")
    head = _sd_ellipsoid(p, np.array(HEAD_CENTER), np.array(HEAD_RADII))
    neck = _sd_capsule(p, np.array([0.0, 1.45, 0.0]), np.array([0.0, 1.56, 0.0]), 0.05)
    shoulders = _sd_capsule(p, np.array([-0.15, 1.385, -0.005]), np.array([0.15, 1.385, -0.005]), 0.06)
    chest = _sd_round_box(p, np.array([0.0, 1.23, 0.0]), np.array([0.155, 0.18, 0.10]), 0.07)
    d = _smin(chest, shoulders, 0.05)
    d = _smin(d, neck, 0.03)
    d = _smin(d, head, 0.025)
    return d.astype(np.float32)


TOY_BOUNDS = (np.array([-0.23, 1.03, -0.13]), np.array([0.23, 1.74, 0.13]))
"""A box that contains the toy body (metres)."""


def toy_body(resolution: int = 96) -> BodyModel:
    """The toy upper body as a closed mesh: :func:`toy_sdf` meshed by marching cubes with
    ``resolution`` cubic voxels along the body's height (96 -> 7.4 mm voxels, 13k vertices,
    26k faces).

    Cached: every call with the same resolution returns the same object, whose arrays are
    read-only; copy them before editing.
    """
    return _toy_body(int(resolution))


@functools.lru_cache(maxsize=4)
def _toy_body(resolution: int) -> BodyModel:
    import trimesh
    from skimage.measure import marching_cubes

    if resolution < 16:
        raise BodyError(f"toy_body: resolution must be at least 16, got {resolution}")
    lo, hi = TOY_BOUNDS
    h = float((hi - lo).max()) / resolution
    # two voxels of padding so that the iso-surface never touches the grid border (closed mesh)
    axes = [np.arange(lo[a] - 2 * h, hi[a] + 2 * h + 0.5 * h, h) for a in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    vol = toy_sdf(grid)
    verts, faces, _, _ = marching_cubes(vol, 0.0, spacing=(h, h, h))
    verts = verts + np.array([ax[0] for ax in axes])
    mesh = trimesh.Trimesh(verts, faces, process=False)
    if not mesh.is_watertight:
        raise BodyError(f"toy_body: marching cubes mesh at resolution {resolution} is not watertight")
    if mesh.volume < 0:
        faces = faces[:, ::-1]
    body = BodyModel.from_mesh(verts, faces, DEFAULT_PIVOT, neck_band=NECK_BAND, name="toy",
                               require_watertight=False)
    for a in (body.vertices, body.faces, body.head_weights):
        a.setflags(write=False)
    return body


# ---------------------------------------------------------------------- body Gaussians
def _sample_faces(body: BodyModel, faces: np.ndarray, count: int, rng: np.random.Generator):
    """Area-weighted points on the given faces: (points [n, 3], face ids [n], barycentrics [n, 3])."""
    areas = body.face_areas()[faces]
    if areas.sum() <= 0:
        raise BodyError("cannot sample points on faces of zero area")
    fi = faces[rng.choice(faces.size, size=count, p=areas / areas.sum())]
    r1, r2 = np.sqrt(rng.random(count)), rng.random(count)
    bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], 1)
    v = body.vertices.astype(np.float64)[body.faces[fi]]  # [n, 3, 3]
    return (bary[:, :, None] * v).sum(1), fi, bary


def _tangent_frames(n: np.ndarray) -> np.ndarray:
    """Rotation matrices [N, 3, 3] with columns (t1, t2, n), det +1."""
    helper = np.where((np.abs(n[:, 1]) < 0.9)[:, None], np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]))
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    return np.stack([t1, t2, n], -1)


def toy_body_gaussians(body: BodyModel | None = None, count: int = 20000, seed: int = 0,
                       sh_degree: int = 0) -> GaussianCloud:
    """Flat Gaussians on the body surface (a stand-in for a captured 3DGS avatar).

    Area-weighted samples of the mesh; each Gaussian is a disc in the tangent plane (two tangent
    standard deviations ~0.6 x the sample spacing ``sqrt(area / count)``, normal one 8 % of that),
    opacity 0.9 .. 0.99, skin colour on the head and neck, a shirt below a crew neckline, a
    darker scalp, two dark eyes, a little per-Gaussian colour noise. ``extras["head_weight"]``
    (float32) is the skinning weight interpolated from the mesh, used to move the head Gaussians.
    Higher ``sh_degree`` adds zero view-dependent bands. The colour regions are laid out for the
    toy body's proportions (neckline heights in metres).
    """
    from .sh import num_sh_bases, rgb_to_sh0
    import torch

    body = toy_body() if body is None else body
    if count < 1:
        raise BodyError(f"toy_body_gaussians: count must be positive, got {count}")
    rng = np.random.default_rng(seed)
    pts, fi, bary = _sample_faces(body, np.arange(body.num_faces), count, rng)
    tri = body.faces[fi]
    vn = body.vertex_normals().astype(np.float64)
    n = (bary[:, :, None] * vn[tri]).sum(1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    w = (bary * body.head_weights[tri]).sum(1).astype(np.float32)

    spacing = float(np.sqrt(body.face_areas().sum() / count))
    st = 0.6 * spacing * np.exp(rng.normal(0.0, 0.1, (count, 2)))
    scales = np.concatenate([st, 0.08 * st.mean(1, keepdims=True)], 1)
    opac = rng.uniform(0.9, 0.99, count)

    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    # crew neckline: lower at the front
    neckline = 1.445 - 0.03 * np.clip(z / 0.06, 0.0, 1.0) * np.exp(-(x / 0.07) ** 2)
    shirt = (y < neckline) & ~((y > 1.40) & (np.hypot(x, z) < 0.045))  # the neck itself is skin
    col = np.where(shirt[:, None], np.array(SHIRT_COLOR), np.array(SKIN_COLOR))
    scalp_v = body.scalp_mask()
    scalp = (bary * scalp_v[tri]).sum(1) > 0.5
    col = np.where(scalp[:, None], np.array(SCALP_COLOR), col)
    c, half = body.head_bounds()
    for sx in (-1.0, 1.0):
        eye = c + np.array([sx * 0.33 * half[0], 0.1 * half[1], half[2]])
        # a ~1 cm disc around each eye position on the face (depth counts less: the face curves away)
        d = np.linalg.norm((pts - eye) * np.array([1.0, 1.0, 0.3]), axis=1)
        col = np.where((d < 0.011)[:, None] & (z > c[2])[:, None], np.array(EYE_COLOR), col)
    col = col * np.exp(rng.normal(0.0, 0.04, (count, 1))) + rng.normal(0.0, 0.01, (count, 3))
    col = np.clip(col, 0.0, 1.0)

    R = _tangent_frames(n)
    K = num_sh_bases(sh_degree)
    sh = torch.zeros(count, K, 3)
    sh[:, 0] = rgb_to_sh0(torch.as_tensor(col, dtype=torch.float32))
    return GaussianCloud.from_activated(pts.astype(np.float32), torch.as_tensor(R, dtype=torch.float32),
                                        scales.astype(np.float32), opac.astype(np.float32), sh=sh,
                                        extras={"head_weight": w})


# ---------------------------------------------------------------------- grooms
@dataclass(frozen=True)
class GroomStyle:
    """Shape parameters of one procedural hairstyle (lengths in metres)."""

    length: float
    color: tuple[float, float, float]
    bend: float  # bending length: how far a strand travels while turning towards its target direction
    lift: tuple[float, float]  # range of the strand path's height above the scalp (hair volume)
    comb: float = 1.0  # weight of the combed-back direction on the head against gravity
    wave_amplitude: float = 0.0
    wave_length: float = 0.0
    curl_radius: float = 0.0
    curl_pitch: float = 0.0
    ponytail: bool = False


STYLES: dict[str, GroomStyle] = {
    "straight": GroomStyle(0.30, (0.23, 0.15, 0.09), bend=0.035, lift=(0.002, 0.010)),
    "short": GroomStyle(0.06, (0.09, 0.07, 0.05), bend=0.012, lift=(0.001, 0.005), comb=1.5),
    "wavy": GroomStyle(0.25, (0.33, 0.19, 0.10), bend=0.035, lift=(0.003, 0.012),
                       wave_amplitude=0.010, wave_length=0.06),
    "curly": GroomStyle(0.25, (0.10, 0.07, 0.05), bend=0.025, lift=(0.013, 0.030),
                        curl_radius=0.010, curl_pitch=0.025),
    "ponytail": GroomStyle(0.38, (0.62, 0.47, 0.27), bend=0.012, lift=(0.001, 0.004), ponytail=True),
}
GROOM_STYLES: tuple[str, ...] = tuple(STYLES)


def _normalize(v: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    out = v / np.maximum(n, 1e-12)
    if fallback is not None:
        out = np.where(n > 1e-9, out, fallback)
    return out


def sample_scalp_roots(body: BodyModel, num: int, rng: np.random.Generator,
                       oversample: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Roots ``[num, 3]`` on the scalp (:meth:`BodyModel.scalp_faces`), spread evenly (dart throwing
    over ``oversample x num`` area-weighted candidates), and unit surface normals ``[num, 3]``."""
    from scipy.spatial import cKDTree

    faces = body.scalp_faces()
    if faces.size == 0:
        raise GroomError(f"body {body.name!r} has no scalp faces to grow hair from")
    area = float(body.face_areas()[faces].sum())
    m = max(oversample * num, 64)
    cand, fi, bary = _sample_faces(body, faces, m, rng)
    r = 0.85 * np.sqrt(area / num)
    nbrs = cKDTree(cand).query_ball_point(cand, r, workers=-1)
    alive = np.ones(m, bool)
    keep = []
    for i in range(m):
        if alive[i]:
            keep.append(i)
            alive[nbrs[i]] = False
    keep = np.asarray(keep, np.int64)
    if keep.size >= num:
        keep = keep[:num]
    else:
        rest = np.setdiff1d(np.arange(m), keep)  # candidates in their (random) order
        keep = np.concatenate([keep, rest[: num - keep.size]])
    vn = body.vertex_normals().astype(np.float64)
    n = _normalize((bary[keep, :, None] * vn[body.faces[fi[keep]]]).sum(1))
    return cand[keep], n


def _resample_uniform(P: np.ndarray, num: int) -> np.ndarray:
    """Polylines [S, M, 3] -> [S, num, 3] at uniform arc length (root and tip kept)."""
    seg = np.linalg.norm(np.diff(P, axis=1), axis=-1)
    cum = np.concatenate([np.zeros((P.shape[0], 1)), np.cumsum(seg, 1)], 1)  # [S, M]
    tgt = np.linspace(0.0, 1.0, num)[None] * cum[:, -1:]  # [S, num]
    idx = np.clip((cum[:, None, :] <= tgt[:, :, None]).sum(-1) - 1, 0, P.shape[1] - 2)  # [S, num]
    c0 = np.take_along_axis(cum, idx, 1)
    c1 = np.take_along_axis(cum, idx + 1, 1)
    a = np.clip((tgt - c0) / np.maximum(c1 - c0, 1e-12), 0.0, 1.0)[..., None]
    p0 = np.take_along_axis(P, idx[..., None], 1)
    p1 = np.take_along_axis(P, idx[..., None] + 1, 1)
    out = p0 * (1 - a) + p1 * a
    out[:, 0], out[:, -1] = P[:, 0], P[:, -1]
    return out


def _follow_the_leader(P: np.ndarray, seg: np.ndarray) -> None:
    """In place: every segment gets length ``seg [S]``, keeping its direction, root to tip."""
    for k in range(1, P.shape[1]):
        P[:, k] = P[:, k - 1] + seg[:, None] * _normalize(P[:, k] - P[:, k - 1], P[:, k] - P[:, k - 1])


def _grow(body: BodyModel, roots: np.ndarray, normals: np.ndarray, path_length: np.ndarray,
          style: GroomStyle, lift: np.ndarray, n_steps: int, rng: np.random.Generator):
    """Grow guided paths from the roots: each step turns the direction towards a target direction
    (combed back along the upper head, then down; for a ponytail, first towards the tie point, then
    down as a tail), keeps the path out of the body along the SDF gradient at ``lift`` above the
    surface. Returns points [S, n_steps+1, 3] and the SDF normals along them."""
    S = roots.shape[0]
    c, half = body.head_bounds()
    focus = c + np.array([0.0, 0.0, 1.3 * half[2]])  # comb lines radiate from in front of the face
    down = np.array([0.0, -1.0, 0.0])
    back = np.array([0.0, 0.0, -1.0])
    h = path_length / n_steps  # [S]
    beta = np.clip(h / style.bend, 0.0, 1.0)[:, None]
    tail = np.zeros(S, bool)
    if style.ponytail:
        tie = c + np.array([0.0, -0.1 * half[1], -(half[2] + 0.012)])
        ang = rng.uniform(0, 2 * np.pi, S)
        rad = 0.006 * np.sqrt(rng.random(S))
        tie_i = tie + np.stack([rad * np.cos(ang), rad * np.sin(ang), np.zeros(S)], 1)
        # each tail strand leans slightly off the tail's axis, so the tail widens towards the tips
        ang = rng.uniform(0, 2 * np.pi, S)
        rad = 0.05 * np.sqrt(rng.random(S))
        lean = np.stack([rad * np.cos(ang), np.zeros(S), rad * np.sin(ang)], 1)
        tail_bend = np.clip(h / 0.03, 0.0, 1.0)[:, None]

    def target(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Target direction [S, 3] and how much it should hug the head [S] (0 .. 1)."""
        if style.ponytail:
            to_tie = tie_i - p
            dist = np.linalg.norm(to_tie, axis=1)
            tg = np.where(tail[:, None], _normalize(down + 0.08 * back + lean), _normalize(to_tie, down))
            hug = np.where(tail, 0.0, np.clip((dist - 0.03) / 0.03, 0.0, 1.0))
            return tg, hug
        hz = p - focus
        hz[:, 1] = 0.0
        hz = _normalize(hz, back)
        out = p - c
        out[:, 1] = 0.0
        out = _normalize(out, back)
        # on the upper head the comb direction leads (down would pull forehead hair over the
        # face), below the head's middle gravity does
        a = np.clip((p[:, 1] - c[1]) / (0.5 * half[1]), 0.0, 1.0)[:, None]
        return _normalize(style.comb * a * hz + (0.3 + 0.7 * (1.0 - a)) * down + 0.1 * (1.0 - a) * out), a[:, 0]

    P = np.zeros((S, n_steps + 1, 3))
    G = np.zeros((S, n_steps + 1, 3))
    p = roots.copy()
    g = normals.copy()
    sd = np.full(S, ROOT_OFFSET)
    P[:, 0], G[:, 0] = p, g
    t0, _ = target(p)
    t0 = t0 - (t0 * g).sum(1, keepdims=True) * g
    d = _normalize(g + 1.5 * _normalize(t0, g), g)  # strands leave the scalp at ~35 degrees
    for k in range(n_steps):
        tg, hug = target(p)
        dot = (tg * g).sum(1)
        near = sd < lift + 0.03
        # near the body: slide along it, not into it; on the upper head also not away from it
        # (combed hair lies on the scalp), with a pull back down to the strand's lift height
        flat = near & ((dot < 0) | (hug > 0))
        tg = np.where(flat[:, None], tg - (dot * np.where(dot < 0, 1.0, hug))[:, None] * g, tg)
        pull = (near * hug * np.clip((sd - lift) / 0.01, 0.0, 1.0))[:, None]
        tg = _normalize(tg - 0.5 * pull * g, d)
        rate = np.where(tail[:, None], tail_bend, beta) if style.ponytail else beta
        d = _normalize(d + rate * (tg - d), d)
        # above its layer on the upper head a strand does not move away from the scalp
        up = (d * g).sum(1)
        glue = (sd < lift + 0.04) & (sd >= lift - 1e-4) & (up > 0) & (hug > 0)
        d = np.where(glue[:, None], _normalize(d - (hug * up)[:, None] * g, d), d)
        q = p + h[:, None] * d
        # exact SDF only where the body may be within reach; elsewhere sd - h is a lower bound
        # (the SDF is 1-Lipschitz) and keeps the strand clear of the slide and push tests
        sdq, gq = sd - h, g.copy()
        near = sdq < lift + 0.02
        if near.any():
            dn, gn = body.sdf_and_normal(q[near])
            sdq[near], gq[near] = dn, gn
        push = np.clip(lift - sdq, 0.0, None)
        q = q + push[:, None] * gq
        q = p + h[:, None] * _normalize(q - p, d)
        d = _normalize(q - p, d)
        p, g, sd = q, gq, np.maximum(sdq + push, 0.0)
        P[:, k + 1], G[:, k + 1] = p, g
        if style.ponytail:
            arrive = ~tail & (np.linalg.norm(p - tie_i, axis=1) < np.maximum(1.5 * h, 0.01))
            tail |= arrive
            # out of the tie the tail leaves backwards, then bends down
            d = np.where(arrive[:, None], _normalize(np.array([0.0, -0.5, -1.0]) + lean), d)
    return P, G


def make_groom(style: str = "straight", num_strands: int = 300, num_vertices: int = 24,
               length: float | None = None, seed: int = 0, body: BodyModel | None = None) -> Groom:
    """A procedural canonical groom on ``body`` (default: the toy body).

    Styles (:data:`GROOM_STYLES`): ``straight`` (0.30 m, combed back, falling to the shoulders and
    upper back), ``short`` (0.06 m, lying on the head), ``wavy`` (0.25 m, side-to-side waves of
    ~1 cm amplitude and 6 cm wavelength), ``curly`` (0.25 m of strand in helical curls of ~1 cm
    radius and 2.5 cm pitch, standing off the head), ``ponytail`` (0.38 m, gathered to a tie behind
    the head, then a narrow tail hanging down). ``length`` overrides the style's strand length.

    Roots are spread evenly over the scalp; each strand leaves its root along the surface normal,
    is combed along the head and falls with a gravity-like droop; vertices are projected out of the
    body along the SDF gradient (non-root ones to :data:`HAIR_MARGIN`) while keeping segment lengths
    close to ``length / (num_vertices - 1)``. Per-strand colour varies a little around the style's
    colour; thickness ~70 um. Deterministic for a seed.
    """
    if style not in STYLES:
        raise GroomError(f"unknown groom style {style!r}; choose one of {', '.join(GROOM_STYLES)}")
    if num_strands < 1:
        raise GroomError(f"make_groom: num_strands must be positive, got {num_strands}")
    if num_vertices < 2:
        raise GroomError(f"make_groom: num_vertices must be at least 2, got {num_vertices}")
    spec = STYLES[style]
    L = float(spec.length if length is None else length)
    if not (np.isfinite(L) and L > 0):
        raise GroomError(f"make_groom: length must be positive, got {length}")
    body = toy_body() if body is None else body
    rng = np.random.default_rng(seed)
    S, V = int(num_strands), int(num_vertices)
    roots, normals = sample_scalp_roots(body, S, rng)
    roots = roots + ROOT_OFFSET * normals
    lift = rng.uniform(*spec.lift, S)
    n_steps = max(2 * (V - 1), 40)

    curl_r = curl_p = None
    if spec.curl_radius > 0:
        curl_r = spec.curl_radius * np.exp(rng.normal(0.0, 0.15, S))
        curl_p = spec.curl_pitch * np.exp(rng.normal(0.0, 0.15, S))
        path_len = L * curl_p / np.sqrt(curl_p ** 2 + (2 * np.pi * curl_r) ** 2)
    else:
        path_len = np.full(S, L)
    P, G = _grow(body, roots, normals, path_len, spec, lift, n_steps, rng)

    h = path_len / n_steps
    s = np.arange(n_steps + 1)[None] * h[:, None]  # arc length along the path [S, n+1]
    tangent = np.gradient(P, axis=1)
    tangent = _normalize(tangent, G)
    side = _normalize(np.cross(tangent, G), np.array([1.0, 0.0, 0.0]))  # along the surface, across the strand
    if spec.wave_amplitude > 0:
        phase = 2 * np.pi * (6.0 * roots[:, 0] + 4.0 * roots[:, 2]) + rng.normal(0.0, 0.4, S)
        amp = spec.wave_amplitude * np.exp(rng.normal(0.0, 0.15, S))
        ramp = np.clip(s / 0.04, 0.0, 1.0) ** 2
        P = P + (amp[:, None] * ramp * np.sin(2 * np.pi * s / spec.wave_length + phase[:, None]))[..., None] * side
    if curl_r is not None:
        up = _normalize(np.cross(side, tangent), G)
        hand = np.where(rng.random(S) < 0.5, -1.0, 1.0)
        theta = hand[:, None] * 2 * np.pi * s / curl_p[:, None] + rng.uniform(0, 2 * np.pi, S)[:, None]
        ramp = np.clip(s / 0.015, 0.0, 1.0)
        P = P + (curl_r[:, None] * ramp)[..., None] * (np.cos(theta)[..., None] * up + np.sin(theta)[..., None] * side)

    P = _resample_uniform(P, V)
    seg = np.full(S, L / (V - 1))
    _follow_the_leader(P, seg)
    P = _push_out(body, P, seg)

    base = np.asarray(spec.color)
    colors = np.clip(base * np.exp(rng.normal(0.0, 0.08, (S, 1))) + rng.normal(0.0, 0.008, (S, 3)), 0.0, 1.0)
    thickness = DEFAULT_THICKNESS * np.exp(rng.normal(0.0, 0.1, S))
    return Groom(list(P.astype(np.float32)), colors.astype(np.float32), thickness.astype(np.float32),
                 name=f"toy_{style}")


def _push_out(body: BodyModel, P: np.ndarray, seg: np.ndarray, iterations: int = 6) -> np.ndarray:
    """Alternate pushing non-root vertices out of the body (to the margin, along the SDF gradient)
    and restoring segment lengths (follow the leader), then push-only passes until every vertex is
    at least :data:`HAIR_MARGIN` outside; lengths stay within a few per cent."""
    S, V, _ = P.shape
    target = HAIR_MARGIN + 0.0005
    x = P[:, 1:].reshape(-1, 3).copy()
    sd = np.full(x.shape[0], -np.inf)  # lower bounds of the SDF at x
    g = np.zeros_like(x)
    for it in range(iterations + 10):  # the extra passes only push (no length restoration)
        # re-query only vertices that may be closer than the margin; sd is 1-Lipschitz, so a
        # vertex that moved by m keeps sd >= sd_before - m
        q = sd < target + 0.002
        if q.any():
            dq, gq = body.sdf_and_normal(x[q])
            sd[q], g[q] = dq, gq
        if not (sd < HAIR_MARGIN).any():
            break
        push = np.clip(target - sd, 0.0, None)
        x = x + push[:, None] * g
        sd = sd + push  # not a bound in concave places: pushed vertices are re-queried next pass
        if it < iterations - 1:
            P[:, 1:] = x.reshape(S, V - 1, 3)
            _follow_the_leader(P, seg)
            xn = P[:, 1:].reshape(-1, 3)
            sd = sd - np.linalg.norm(xn - x, axis=1)
            x = xn.copy()
    else:
        inside = int((body.sdf(x) < 0).sum())
        if inside:
            import warnings

            warnings.warn(f"make_groom: {inside} hair vertices are still inside the body after {it + 1} "
                          "collision passes", RuntimeWarning, stacklevel=3)
    P[:, 1:] = x.reshape(S, V - 1, 3)
    return P


class ToyAvatar(NamedTuple):
    body: BodyModel
    body_gaussians: GaussianCloud
    groom: Groom


def toy_avatar(seed: int = 0, body_gaussians: int = 20000, style: str = "straight",
               num_strands: int = 300, num_vertices: int = 24) -> ToyAvatar:
    """The toy body mesh, its Gaussians and a groom in one call."""
    body = toy_body()
    return ToyAvatar(body, toy_body_gaussians(body, body_gaussians, seed),
                     make_groom(style, num_strands, num_vertices, seed=seed, body=body))
