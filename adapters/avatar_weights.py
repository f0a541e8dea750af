"""Head skinning weights of an avatar from its geometry, and the face-shear measure.

Convention:
    Canonical frame (metres, y up, faces +z). A weight is 1 where a Gaussian turns rigidly with
    the head about the pivot, 0 where it stays (torso, shoulders, a plinth, the rest of a full
    body), in between only on the neck. :func:`dgh_avatar.layer.skin_head` applies them: rotation
    ``slerp(I, R, w)`` about the pivot.

    ``mode="geometry"`` (default) reads the weights off the voxelized body:

    1. the **neck column**: an elliptic cylinder around the vertical axis through the pivot, its
       radii 1.2 x the half of the smallest width and depth of the band's slices plus a voxel,
       over the band ``[pivot_y + lift - blend / 2, pivot_y + lift + blend / 2]``;
    2. the body solid minus the column falls apart into the **head** (the part holding the crown:
       skull, face, jaw and chin, even where they reach below the pivot) and the **torso** (everything
       else: shoulders, chest, a plinth, legs); head voxels get 1, torso voxels 0;
    3. on the column the weight is **harmonic** (discrete Laplace equation on the voxels, 6-neighbours,
       head and torso as boundary values, the air as a free boundary), so it runs smoothly from the
       chin's underside and the occiput down to the shoulders, then a C1 smoothstep flattens its
       ends;
    4. when the head stays joined to the torso outside the column (long baked hair on the
       shoulders, a hand on the cheek), thin parts (:data:`THIN`) are opened away and, if that
       separates them, get the harmonic blend along their length (hair on the shoulders stays,
       hair at the scalp turns); otherwise the joined part is split by height: above the band 1,
       under it 0, in the band free (harmonic), a height blend there, never worse;
    5. each Gaussian takes its voxel's value (voxels outside the solid copy their nearest solid
       voxel), trilinearly interpolated where that voxel is on the neck blend, so the head is
       exactly 1 and the torso exactly 0.

    ``mode="height"``: the old rule, a smoothstep in height over the band (ignores the shape).
"""
from __future__ import annotations

from typing import Literal, NamedTuple, Sequence

import numpy as np

from dgh_avatar.gaussians import GaussianCloud
from dgh_avatar.volume import Grid, sample_trilinear

from .avatar_frames import AvatarError, check_cloud, points_weights
from .avatar_pivot import width_profile

HEAD_WEIGHT_KEY = "head_weight"  # == dgh_avatar.layer.HEAD_WEIGHT_KEY (not imported: layer pulls in torch models)
THIN = 0.012
"""Parts thinner than about twice this (metres) are opened away when head and torso stay joined
(strands of baked hair, fingers touching the face); they get the harmonic blend along them."""
WeightMode = Literal["geometry", "height"]


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def height_weights(y: np.ndarray, pivot_y: float, blend: float, lift: float) -> np.ndarray:
    """The height rule: C1 smoothstep over ``[pivot_y + lift - blend/2, pivot_y + lift + blend/2]``."""
    return _smoothstep((np.asarray(y, np.float64) - (pivot_y + lift - 0.5 * blend)) / blend)


class HeadWeightVolume(NamedTuple):
    weights: np.ndarray  # [Rx, Ry, Rz] float32 in 0..1, defined everywhere (air copies the nearest solid voxel)
    grid: Grid
    blended: np.ndarray  # [Rx, Ry, Rz] bool: the voxel's value comes from the neck's harmonic blend
    info: dict  # column radii, voxel counts of head/torso/column, whether the split worked


def head_weight_volume(cloud: GaussianCloud, pivot: Sequence[float], solid: np.ndarray, grid: Grid,
                       blend: float = 0.10, lift: float = -0.01) -> HeadWeightVolume:
    """Steps 1-4 of the module docstring on a body ``solid [Rx, Ry, Rz]`` (bool, voxel centres on ``grid``)."""
    from scipy import ndimage

    pv = np.asarray(pivot, np.float64)
    y0, y1 = pv[1] + lift - 0.5 * blend, pv[1] + lift + 0.5 * blend
    h = float(grid.size.min())
    # 1. the column: radii from the narrowest slice of the band
    p, _ = points_weights(cloud)
    band_pts = p[(p[:, 1] >= y0) & (p[:, 1] <= y1)]
    if len(band_pts) < 20:
        raise AvatarError(f"head weights: only {len(band_pts)} Gaussians in the neck band y = {y0:.3f}..{y1:.3f}; "
                          "check the pivot")
    prof = width_profile(band_pts, bins=max(4, int(round((y1 - y0) / max(h, 1e-9)))))
    ok = np.isfinite(prof.width)
    if not ok.any():
        raise AvatarError("head weights: the neck band has no populated slice; check the pivot")
    # the narrowest width and the shallowest depth: a chin in the band's top slices is not neck
    rx = 0.6 * float(np.nanmin(prof.width)) + h
    rz = 0.6 * float(np.nanmin(prof.depth)) + h
    X = grid.points(np.float64)
    col = (((X[..., 0] - pv[0]) / rx) ** 2 + ((X[..., 2] - pv[2]) / rz) ** 2 <= 1.0) & \
          (X[..., 1] >= y0) & (X[..., 1] <= y1) & solid
    # 2. head / torso parts of the rest
    rest = solid & ~col
    crown = X[..., 1] > pv[1] + 0.5 * (float(p[:, 1].max()) - pv[1])
    below = X[..., 1] < y0
    lab, n, is_head, split = _parts(rest, crown, below)
    free = col.copy()
    bridged = False
    if not split and is_head.any():  # thin bridges (hair on the shoulders, a hand on the cheek): open them
        opened = ndimage.binary_opening(rest, ndimage.generate_binary_structure(3, 1),
                                        iterations=max(1, int(np.ceil(THIN / h))))
        lab2, n2, is_head2, split2 = _parts(opened, crown, below)
        if split2:
            free |= rest & ~opened  # the thin parts: harmonic between head and torso along them
            rest, lab, n, is_head, split, bridged = opened, lab2, n2, is_head2, True, True
    value = np.full(solid.shape, np.nan)
    if split:
        value[is_head] = 1.0
    elif head_id:  # 4. joined to the torso outside the column: split the joined part by height
        value[is_head & (X[..., 1] > y1)] = 1.0
        value[is_head & (X[..., 1] < y0)] = 0.0
        free |= is_head & (X[..., 1] >= y0) & (X[..., 1] <= y1)
    other = rest & ~is_head
    value[other] = 0.0
    # parts that touch neither the column nor the torso (floaters above the band) keep the height rule
    low = ndimage.binary_dilation(col | (other & (X[..., 1] < y0)), ndimage.generate_binary_structure(3, 1))
    touching = np.unique(lab[low & other])
    for i in np.setdiff1d(np.unique(lab[other]), touching):
        m = lab == i
        value[m] = height_weights(X[m][:, 1], pv[1], blend, lift)
    # 3. harmonic on the free voxels
    value = _harmonic(value, free, solid)
    left = solid & ~np.isfinite(value)
    value[left] = height_weights(X[left][:, 1], pv[1], blend, lift)
    value[free] = _smoothstep(value[free])
    # 5. air copies its nearest solid voxel
    _, idx = ndimage.distance_transform_edt(~solid, return_indices=True)
    full = value[tuple(idx)].astype(np.float32)
    blended = free[tuple(idx)]  # voxels whose value is interpolated (the rest is exactly 0 or 1 or the height rule)
    info = {"mode": "geometry", "column_radii": [float(rx), float(rz)], "band": [float(y0), float(y1)],
            "thin_bridges_opened": bridged,
            "head_voxels": int(is_head.sum()), "column_voxels": int(col.sum()), "split": split,
            "voxel_size": h}
    return HeadWeightVolume(full, grid, blended, info)


def _parts(rest: np.ndarray, crown: np.ndarray, below: np.ndarray):
    """Label ``rest``; the head is the component holding most crown voxels; ``split``: it has no
    voxel under the band (it is not joined to the torso)."""
    from scipy import ndimage

    lab, n = ndimage.label(rest, ndimage.generate_binary_structure(3, 1))
    counts = np.bincount(lab[crown & rest], minlength=n + 1)
    head_id = int(np.argmax(counts[1:]) + 1) if n and counts[1:].max() > 0 else 0
    is_head = lab == head_id if head_id else np.zeros(rest.shape, bool)
    split = bool(head_id) and not (is_head & below).any()
    return lab, n, is_head, split


def _harmonic(value: np.ndarray, free: np.ndarray, solid: np.ndarray) -> np.ndarray:
    """Solve the 6-neighbour Laplace equation for ``free`` voxels; fixed values elsewhere in
    ``solid``; non-solid neighbours are a free (Neumann) boundary. Free voxels that reach no fixed
    value stay NaN."""
    from scipy import sparse
    from scipy.sparse.linalg import spsolve

    out = value.copy()
    fi = np.flatnonzero(free)
    if len(fi) == 0:
        return out
    shape = free.shape
    index = np.full(free.size, -1, np.int64)
    index[fi] = np.arange(len(fi))
    coords = np.stack(np.unravel_index(fi, shape), 1)
    fixed = solid & ~free & np.isfinite(value)
    rows, cols, rhs = [], [], np.zeros(len(fi))
    deg = np.zeros(len(fi))
    for ax in range(3):
        for step in (-1, 1):
            nb = coords.copy()
            nb[:, ax] += step
            inb = (nb[:, ax] >= 0) & (nb[:, ax] < shape[ax])
            flat = np.full(len(fi), -1, np.int64)
            flat[inb] = np.ravel_multi_index(tuple(nb[inb].T), shape)
            valid = flat >= 0
            nb_free = valid & free.reshape(-1)[np.maximum(flat, 0)]
            nb_fixed = valid & fixed.reshape(-1)[np.maximum(flat, 0)]
            deg += nb_free | nb_fixed
            r = np.nonzero(nb_free)[0]
            rows.append(r)
            cols.append(index[flat[r]])
            rhs[nb_fixed] += value.reshape(-1)[flat[nb_fixed]]
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    # voxels cut off from every fixed value get NaN (their component has no boundary data)
    A = sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(fi), len(fi)))
    ncomp, comp = sparse.csgraph.connected_components(A, directed=False)
    touches = np.zeros(ncomp, bool)
    fixed_count = deg - np.asarray(A.sum(1)).ravel()
    np.logical_or.at(touches, comp, fixed_count > 0)
    solvable = touches[comp]
    L = sparse.diags(np.where(solvable, deg, 1.0)) - A.multiply(solvable[:, None]).tocsr()
    x = spsolve(L.tocsc(), np.where(solvable, rhs, 0.0))
    x = np.where(solvable, np.clip(x, 0.0, 1.0), np.nan)
    out.reshape(-1)[fi] = x
    return out


def head_weights(cloud: GaussianCloud, pivot: Sequence[float], blend: float = 0.10, lift: float = -0.01,
                 mode: WeightMode = "geometry", solid: np.ndarray | None = None, grid: Grid | None = None,
                 voxel_size: float = 0.006, return_info: bool = False):
    """Head skinning weight per Gaussian, float32 ``[N]`` (see the module docstring).

    ``blend`` and ``lift`` (metres) place the neck band ``[pivot_y + lift - blend/2, pivot_y + lift +
    blend/2]`` (defaults: 6 cm under to 4 cm over the pivot, as the toy body). ``mode="geometry"``
    uses the body ``solid`` on ``grid`` (from :func:`~.avatar_voxel.voxelize`; voxelized here at
    ``voxel_size`` when not given); ``mode="height"`` is the height smoothstep, monotone in y.
    ``return_info`` also returns a dict (column, part sizes, whether head and torso split)."""
    if blend <= 0:
        raise AvatarError(f"blend must be positive, got {blend}")
    if mode not in ("geometry", "height"):
        raise AvatarError(f"head weights: mode must be 'geometry' or 'height', got {mode!r}")
    check_cloud(cloud)
    pv = np.asarray(pivot, np.float64).reshape(3)
    y = cloud.means.detach().cpu().numpy()[:, 1].astype(np.float64)
    if mode == "height":
        w = height_weights(y, float(pv[1]), blend, lift).astype(np.float32)
        return (w, {"mode": "height"}) if return_info else w
    if solid is None or grid is None:
        from .avatar_voxel import body_solid

        solid, grid = body_solid(cloud, voxel_size)
    vol = head_weight_volume(cloud, pv, solid, grid, blend, lift)
    m = cloud.means.detach().cpu().numpy().astype(np.float64)
    # trilinear on the neck (smooth), the voxel's own value elsewhere: the torso stays exactly 0
    # and the head exactly 1 next to the neck
    ijk = np.clip(np.round(grid.world_to_grid(m)).astype(np.int64), 0, np.asarray(grid.shape) - 1)
    own = vol.weights[tuple(ijk.T)]
    w = np.where(vol.blended[tuple(ijk.T)], np.clip(sample_trilinear(vol.weights, grid, m), 0.0, 1.0), own)
    w = w.astype(np.float32)
    return (w, vol.info) if return_info else w


def with_head_weights(cloud: GaussianCloud, pivot: Sequence[float], blend: float = 0.10, lift: float = -0.01,
                      mode: WeightMode = "geometry", **kw) -> GaussianCloud:
    """The cloud with ``extras["head_weight"]`` from :func:`head_weights` (what LayeredAvatar skins by)."""
    ex = dict(cloud.extras)
    ex[HEAD_WEIGHT_KEY] = head_weights(cloud, pivot, blend, lift, mode=mode, **kw)
    return GaussianCloud(cloud.means, cloud.quats, cloud.log_scales, cloud.logit_opacities, cloud.sh, ex,
                         cloud.normals)


class FaceShear(NamedTuple):
    face_spread_deg: float  # max |angle - median angle| over the face's Gaussians
    neck_max_step_deg: float  # largest rotation difference between neighbours within `radius` on the neck
    face_count: int
    angles_deg: np.ndarray  # [N] rotation angle of every Gaussian for the turn


def face_shear(cloud: GaussianCloud, pivot: Sequence[float], face: np.ndarray, turn_deg: float = 40.0,
               radius: float = 0.01, weights: np.ndarray | None = None) -> FaceShear:
    """How much a head turn of ``turn_deg`` (yaw about the pivot) shears the avatar.

    The cloud is skinned for the turn (:func:`dgh_avatar.layer.skin_head`, head weights from
    ``extras["head_weight"]`` or ``weights``) and each Gaussian's rotation angle is read off its
    orientation before and after (``angles_deg``): ``face_spread_deg`` is the largest deviation
    from the median on the ``face`` mask (0 for a rigid face; a height-only weight leaves the chin
    behind the eyes), ``neck_max_step_deg`` the largest angle difference between two Gaussians
    closer than ``radius`` (a tear where it is large; smooth skinning keeps it near
    ``radius * |grad w| * turn``)."""
    from scipy.spatial import cKDTree

    from dgh_avatar.layer import skin_head
    from dgh_avatar.motion import HeadPose

    w = np.asarray(cloud.extras[HEAD_WEIGHT_KEY] if weights is None else weights, np.float64)
    moved = skin_head(cloud, HeadPose.from_euler(yaw=float(turn_deg), pivot=np.asarray(pivot, np.float64)), weights=w)
    R0 = cloud.rotations().detach().cpu().numpy().astype(np.float64)
    R1 = moved.rotations().detach().cpu().numpy().astype(np.float64)
    tr = np.einsum("nij,nij->n", R1, R0)  # trace(R1 R0^T)
    ang = np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))
    face = np.asarray(face, bool)
    if face.sum() == 0:
        raise AvatarError("face_shear: the face mask selects no Gaussian")
    spread = float(np.abs(ang[face] - np.median(ang[face])).max())
    m = cloud.means.detach().cpu().numpy().astype(np.float64)
    pairs = cKDTree(m).query_pairs(radius, output_type="ndarray")
    step = float(np.abs(ang[pairs[:, 0]] - ang[pairs[:, 1]]).max()) if len(pairs) else 0.0
    return FaceShear(spread, step, int(face.sum()), ang.astype(np.float32))
