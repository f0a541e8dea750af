"""Grooms on an avatar: fit the strands to the scalp, keep them outside the body, and deal with
the avatar's own (baked) hair.

Convention:
    Canonical frame for both (metres, y up, faces +z). The body is a signed distance volume
    (negative inside) from :func:`~.avatar_voxel.voxelize`. "Inside" for hair means ``sdf < 0``;
    :func:`fit_groom_to_head` leaves roots ``offset`` outside (1 mm) and every other vertex at
    least ``margin`` outside (2 mm), strand lengths kept.
"""
from __future__ import annotations

from typing import Literal, NamedTuple, Sequence

import numpy as np

from dgh_avatar.gaussians import GaussianCloud
from dgh_avatar.groom import Groom
from dgh_avatar.volume import Grid, sample_trilinear

from .avatar_frames import AvatarError, FrameTransform, check_cloud, unit
from .avatar_pivot import estimate_pivot
from .avatar_voxel import voxelize


def _sphere_fit(p: np.ndarray) -> tuple[np.ndarray, float]:
    A = np.concatenate([2 * p, np.ones((len(p), 1))], 1)
    b = (p ** 2).sum(1)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = x[:3]
    r2 = x[3] + c @ c
    return c, float(np.sqrt(max(r2, 0.0)))


def _dense_groom_points(groom: Groom, step: float) -> np.ndarray:
    pts = []
    for s in groom.strands:
        s = s.astype(np.float64)
        seg = np.linalg.norm(np.diff(s, axis=0), axis=1)
        n = np.maximum(np.ceil(seg / step).astype(int), 1)
        for a, b, k in zip(s[:-1], s[1:], n):
            t = np.arange(k)[:, None] / k
            pts.append(a + t * (b - a))
        pts.append(s[-1:])
    return np.concatenate(pts)


def remove_baked_hair(cloud: GaussianCloud, groom: Groom, margin: float = 0.01,
                      skin_offset: float = 0.003) -> tuple[GaussianCloud, np.ndarray]:
    """Drop the avatar's own (baked) hair Gaussians where the new groom will be.

    Rule: a Gaussian is removed when it is within ``margin`` of the groom (distance to the strand
    polylines, densified to ``margin / 2`` steps) **and** more than ``skin_offset`` above the scalp,
    where "above" is measured at the nearest root along the scalp normal (the direction from the
    centre of a sphere fitted to the roots; the first segment's direction when the roots do not
    define a sphere). Skin, face and scalp Gaussians (at or under the roots) are kept, and baked
    hair outside the new groom's region is kept too. Returns ``(kept cloud, removed mask [N])``.
    """
    from scipy.spatial import cKDTree

    check_cloud(cloud)
    if margin <= 0:
        raise AvatarError(f"remove_baked_hair: margin must be positive, got {margin}")
    m = cloud.means.detach().cpu().numpy().astype(np.float64)
    dense = _dense_groom_points(groom, margin / 2)
    d_hair, _ = cKDTree(dense).query(m, distance_upper_bound=margin)
    near = np.isfinite(d_hair) & (d_hair < margin)
    roots = groom.roots.astype(np.float64)
    first = np.stack([s[1] - s[0] for s in groom.strands]).astype(np.float64)
    first /= np.maximum(np.linalg.norm(first, axis=1, keepdims=True), 1e-12)
    normals = first
    if len(roots) >= 10:
        c, r = _sphere_fit(roots)
        res = np.abs(np.linalg.norm(roots - c, axis=1) - r)
        if 0.02 < r < 1.0 and np.median(res) < 0.2 * r:
            normals = roots - c
            normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    removed = np.zeros(len(m), bool)
    cand = np.nonzero(near)[0]
    if len(cand):
        _, ri = cKDTree(roots).query(m[cand])
        h = ((m[cand] - roots[ri]) * normals[ri]).sum(1)
        removed[cand[h > skin_offset]] = True
    return cloud.select(~removed), removed


class GroomFit(NamedTuple):
    groom: Groom  # fitted strands (canonical avatar frame)
    transform: FrameTransform  # similarity applied before the per-root projection
    root_sdf_before: float  # mean |sdf| of the roots after the similarity, metres
    root_sdf_after: float  # ... after projecting each root to the zero level (+ offset)
    max_root_shift: float  # largest per-root projection move, metres
    inside_before: float = 0.0  # share of the hair points inside the body (sdf < 0) before the push-out
    inside_after: float = 0.0  # ... after it (what the simulator and the renders see)


def _sdf_target(target, voxel_size: float):
    if isinstance(target, tuple) and len(target) == 2 and isinstance(target[1], Grid):
        return np.asarray(target[0], np.float32), target[1], None
    if hasattr(target, "sdf_volume") and hasattr(target, "grid"):
        return target.sdf_volume, target.grid, target.cloud
    if isinstance(target, GaussianCloud):
        vol, g = voxelize(target, voxel_size=voxel_size)
        return vol, g, target
    raise AvatarError("fit_groom_to_head: target must be a GaussianCloud, a PreparedAvatar or (volume, Grid)")


def fit_groom_to_head(groom: Groom, target, pivot: Sequence[float] | None = None,
                      scale: float | Literal["fit"] = 1.0, rotation: np.ndarray | None = None,
                      refine: bool = True, project: bool = True, offset: float = 0.001,
                      voxel_size: float = 0.004, push_out: bool = True, margin: float = 0.002) -> GroomFit:
    """Put a groom's roots on the avatar's head surface (canonical frames for both).

    1. the avatar's cranium (surface points above the pivot by half the pivot-to-crown height:
       opaque splat centres, or voxel centres on the zero level) and the groom's roots are each
       fitted with a sphere; ``scale="fit"`` takes the radius ratio, a number keeps that scale
       (1: the groom is already metric); ``rotation [3, 3]`` is applied about the root centre;
       the translation puts the root sphere's centre on the cranium's;
    2. ``refine``: Gauss-Newton on the translation (and the scale with ``"fit"``) minimising the
       squared SDF at the roots minus ``offset``;
    3. ``project``: each root moved along the SDF gradient to ``sdf = offset`` (1 mm outside), its
       strand translated with it (strand shapes kept);
    4. ``push_out``: every other vertex closer than ``margin`` to the body (or inside it) is moved
       out along the SDF gradient, then the strand is walked from the root restoring each
       segment's length (follow the leader), 8 rounds: hair that a different head shape put
       through the skin lies on it instead. ``inside_before/after`` report the share of points
       with ``sdf < 0`` before and after.

    ``target``: a canonical GaussianCloud (voxelised at ``voxel_size``), a :class:`PreparedAvatar`
    or ``(sdf volume, Grid)``. ``pivot``: found with :func:`find_head_pivot` when missing.
    """
    vol, grid, cloud = _sdf_target(target, voxel_size)
    h = float(grid.size.min())
    if cloud is not None:
        o = cloud.opacities().detach().cpu().numpy()
        surf = cloud.means.detach().cpu().numpy().astype(np.float64)[o >= 0.5]
    else:
        surf = grid.points(np.float64)[np.abs(vol) < 0.75 * h]
    if len(surf) < 20:
        raise AvatarError("fit_groom_to_head: too few surface points on the avatar")
    if pivot is None:
        est = estimate_pivot(surf)
        if est.pivot is None:
            raise AvatarError("fit_groom_to_head: no neck found on the avatar; pass pivot=")
        pv = est.pivot
    else:
        pv = np.asarray(pivot, np.float64)
    crown = float(np.quantile(surf[:, 1], 0.999))
    cran = surf[surf[:, 1] > pv[1] + 0.5 * (crown - pv[1])]
    if len(cran) < 20:
        raise AvatarError("fit_groom_to_head: no head surface above the pivot; check the pivot")
    c_h, r_h = _sphere_fit(cran)
    roots = groom.roots.astype(np.float64)
    c_r, r_r = _sphere_fit(roots) if len(roots) >= 4 else (roots.mean(0), 0.0)
    sphere_ok = 0.2 * r_h < r_r < 5 * r_h
    if not sphere_ok:  # a small patch of roots (bangs): use its centroid, sphere fits are unstable
        c_r = roots.mean(0)
    R = np.eye(3) if rotation is None else np.asarray(rotation, np.float64)
    if scale == "fit":
        if not sphere_ok:
            raise AvatarError("fit_groom_to_head: scale='fit' needs roots covering the scalp (a sphere fit)")
        s = r_h / r_r
    else:
        s = float(scale)
    q = (roots - c_r) @ R.T  # rotated roots about their centre
    if sphere_ok:
        t = c_h
    else:  # patch: put its centroid on the cranium sphere in the patch's direction
        t = c_h + r_h * unit(roots.mean(0) - c_h)
    free_scale = scale == "fit"
    if refine:
        for _ in range(15):
            p = s * q + t
            d, g = sample_trilinear(vol, grid, p, gradient=True, outside="extrapolate")
            r = d.astype(np.float64) - offset
            J = g.astype(np.float64)
            if free_scale:
                J = np.concatenate([J, (g * q).sum(1, keepdims=True)], 1)
            A = J.T @ J + 1e-9 * np.eye(J.shape[1])
            step = -np.linalg.solve(A, J.T @ r)
            step[:3] = np.clip(step[:3], -2 * h, 2 * h)
            t = t + step[:3]
            if free_scale:
                s = float(np.clip(s + step[3], 0.5 * s, 2.0 * s))
            if np.abs(step[:3]).max() < 1e-5:
                break
    # whole map: x -> s R (x - c_r) + t
    T = FrameTransform(R, s, t - s * R @ c_r)
    fitted = [T.apply(st.astype(np.float64)) for st in groom.strands]
    new_roots = np.stack([f[0] for f in fitted])
    before = float(np.abs(sample_trilinear(vol, grid, new_roots, outside="extrapolate")).mean())
    shift = np.zeros_like(new_roots)
    if project:
        p = new_roots.copy()
        for _ in range(4):
            d, g = sample_trilinear(vol, grid, p, gradient=True, outside="extrapolate")
            n = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
            p = p - (d.astype(np.float64) - offset)[:, None] * n
        shift = p - new_roots
        fitted = [f + shift[i] for i, f in enumerate(fitted)]
    after_roots = np.stack([f[0] for f in fitted])
    after = float(np.abs(sample_trilinear(vol, grid, after_roots, outside="extrapolate") - offset).mean())
    inside0 = inside_share(fitted, vol, grid)
    if push_out:
        fitted = push_strands_out(fitted, vol, grid, margin)
    out = Groom([f.astype(np.float32) for f in fitted], groom.colors, groom.thickness * s, groom.name,
                dict(groom.extras))
    return GroomFit(out, T, before, after, float(np.linalg.norm(shift, axis=1).max()), inside0,
                    inside_share(fitted, vol, grid))


def inside_share(strands: Sequence[np.ndarray], vol: np.ndarray, grid: Grid) -> float:
    """Share of all strand points with ``sdf < 0`` (the project's penetration metric)."""
    pts = np.concatenate([np.asarray(s, np.float64) for s in strands])
    return float((sample_trilinear(vol, grid, pts, outside="extrapolate") < 0).mean())


def push_strands_out(strands: Sequence[np.ndarray], vol: np.ndarray, grid: Grid, margin: float = 0.002,
                     rounds: int = 8) -> list[np.ndarray]:
    """Non-root vertices within ``margin`` of the body moved out along the SDF gradient, strand
    lengths restored root to tip after each round (see :func:`fit_groom_to_head`, step 4)."""
    n = np.array([len(s) for s in strands])
    V = int(n.max())
    P = np.zeros((len(strands), V, 3))
    for i, st in enumerate(strands):
        P[i, :len(st)] = st
        P[i, len(st):] = st[-1]  # padding repeats the tip (zero-length segments)
    valid = np.arange(V)[None] < n[:, None]  # [S, V]
    seg = np.linalg.norm(np.diff(P, axis=1), axis=-1)  # [S, V-1] lengths to keep
    for _ in range(rounds):
        q = P[:, 1:].reshape(-1, 3)
        d, g = sample_trilinear(vol, grid, q, gradient=True, outside="extrapolate")
        d = d.astype(np.float64)
        bad = (d < margin) & valid[:, 1:].reshape(-1)
        if not bad.any():
            break
        nrm = g[bad] / np.maximum(np.linalg.norm(g[bad], axis=1, keepdims=True), 1e-12)
        q[bad] += (margin - d[bad])[:, None] * nrm
        P[:, 1:] = q.reshape(len(strands), V - 1, 3)
        for j in range(1, V):  # follow the leader: keep every segment's length
            v = P[:, j] - P[:, j - 1]
            ln = np.linalg.norm(v, axis=1, keepdims=True)
            P[:, j] = P[:, j - 1] + np.where(ln > 1e-12, v / np.maximum(ln, 1e-12), 0.0) * seg[:, j - 1:j]
    return [P[i, :k].copy() for i, k in enumerate(n)]


BakedHair = Literal["keep", "recolour", "remove"]


def treat_baked_hair(cloud: GaussianCloud, groom: Groom, mode: BakedHair = "remove", margin: float = 0.01,
                     skin_offset: float = 0.003) -> tuple[GaussianCloud, np.ndarray]:
    """The avatar's baked hair where the new groom goes (the Gaussians :func:`remove_baked_hair`
    selects): ``"remove"`` drops them, ``"recolour"`` keeps them with the groom's mean colour
    (view-independent: higher SH bands zeroed), an under-layer that no longer shows its old colour
    through the new hair; ``"keep"`` changes nothing. Returns ``(cloud, selected mask [N])``."""
    import torch

    from dgh_avatar.sh import rgb_to_sh0

    if mode not in ("keep", "recolour", "remove"):
        raise AvatarError(f"baked hair: mode must be 'keep', 'recolour' or 'remove', got {mode!r}")
    kept, mask = remove_baked_hair(cloud, groom, margin, skin_offset)
    if mode == "remove":
        return kept, mask
    if mode == "keep" or not mask.any():
        return cloud, mask
    sh = cloud.sh.clone()
    idx = torch.from_numpy(np.nonzero(mask)[0])
    rgb = torch.as_tensor(np.asarray(groom.colors, np.float32).mean(0))
    sh[idx] = 0.0
    sh[idx, 0] = rgb_to_sh0(rgb[None].expand(len(idx), 3))
    return GaussianCloud(cloud.means, cloud.quats, cloud.log_scales, cloud.logit_opacities, sh, dict(cloud.extras),
                         cloud.normals), mask


class PlacedGroom(NamedTuple):
    groom: Groom  # fitted to the scalp, outside the body (canonical frame)
    prepared: object  # the PreparedAvatar with its baked hair kept, recoloured or removed (SDF, collider rebuilt after a removal)
    baked: np.ndarray  # [N] bool: the avatar's Gaussians taken for baked hair (of the input cloud)
    report: dict  # fit numbers (root SDF, inside shares), baked-hair count, preview path


def place_groom_on_avatar(groom: Groom, prepared, baked_hair: BakedHair = "remove", preview=None,
                          scale: float | Literal["fit"] = 1.0, margin: float = 0.01) -> PlacedGroom:
    """Everything a command does with a groom and a :class:`~.avatar.PreparedAvatar`: the groom
    fitted to the scalp (:func:`fit_groom_to_head`: roots 1 mm out, strands pushed outside the
    body), then the avatar's baked hair under it kept, recoloured or removed
    (:func:`treat_baked_hair`, ``margin`` metres around the new strands placed by their root sphere
    alone: the SDF's surface is the old hair's, not the scalp), and with ``preview`` a
    before/after PNG (:func:`~.avatar_preview.before_after_preview`). A removal changes the body:
    it is voxelized again on the same grid (and its collider rebuilt) and the groom fitted again,
    so the roots sit on the scalp that was under the baked hair, not on top of the old hair."""
    from .avatar_preview import before_after_preview
    from .avatar_voxel import avatar_collider

    before = prepared.cloud
    # where the baked hair is: the groom placed by its root sphere alone (no SDF refinement), so its
    # roots sit at the groom's own scalp radius, under the old hair's outer surface that the SDF sees
    rough = fit_groom_to_head(groom, prepared, pivot=prepared.pivot, scale=scale, refine=False, project=False,
                              push_out=False)
    cloud, baked = treat_baked_hair(prepared.cloud, rough.groom, baked_hair, margin)
    fit = fit_groom_to_head(groom, prepared, pivot=prepared.pivot, scale=scale)
    if baked_hair == "remove" and baked.any():
        vol, grid = voxelize(cloud, grid=prepared.grid)
        col = avatar_collider(cloud, prepared.pivot, grid=prepared.grid) if prepared.collider is not None else None
        prepared = prepared._replace(cloud=cloud, sdf_volume=vol, collider=col)
        fit = fit_groom_to_head(groom, (vol, grid), pivot=prepared.pivot, scale=scale)
    else:
        prepared = prepared._replace(cloud=cloud)
    report = {"root_sdf_before_m": fit.root_sdf_before, "root_sdf_after_m": fit.root_sdf_after,
              "max_root_shift_m": fit.max_root_shift, "inside_before_push": fit.inside_before,
              "inside": fit.inside_after, "baked_hair": baked_hair, "baked_hair_gaussians": int(baked.sum()),
              "transform": fit.transform.to_dict()}
    if preview is not None:
        before_after_preview(preview, before, cloud, fit.groom.strands, title=f"baked hair: {baked_hair}")
        report["preview"] = str(preview)
    return PlacedGroom(fit.groom, prepared, baked, report)
