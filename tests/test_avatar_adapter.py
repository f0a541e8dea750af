"""Avatar adapters: frames, pivot, head weights, Gaussians -> SDF, collider, baked hair, groom fit, CLI.

Known answers: the toy avatar (dgh_avatar.toy) is metric, y up, faces +z, neck joint (0, 1.5, 0),
a closed mesh whose exact SDF is the reference for the SDF built from its Gaussians.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dgh_avatar.adapters.avatar import (AvatarError, FrameTransform, VoxelizeSettings, avatar_collider,
                                        canonicalize, crop_upper_body, estimate_frame, estimate_scale,
                                        find_head_pivot, fit_groom_to_head, frame_rotation, head_weights,
                                        parse_axis, prepare_avatar, remove_baked_hair, splat_density,
                                        splat_density_reference, voxelize, with_head_weights)
from dgh_avatar.adapters.ply import read_ply, write_ply
from dgh_avatar.gaussians import GaussianCloud
from dgh_avatar.groom import Groom
from dgh_avatar.motion import DEFAULT_PIVOT, HeadPose
from dgh_avatar.toy import NECK_BAND, make_groom, toy_body, toy_body_gaussians
from dgh_avatar.volume import Grid, mesh_sdf_volume, sample_trilinear

DATA = Path(__file__).parents[2] / "shared" / "data"
DONUT = DATA / "gs_sh0_mipsplatting_donut_45624_nonormals.ply"
TOY_PIVOT = np.asarray(DEFAULT_PIVOT)
PIVOT_TOL = 0.02  # metres: find_head_pivot on the toy avatar (measured ~6 mm)

# capture frames of the toy avatar: rotation applied to the toy, unit scale, and the capture's
# own up / front axes that undo it
R_YDOWN = Rotation.from_euler("x", 180, degrees=True).as_matrix()  # y down, facing -z (COLMAP style)
R_ZUP = Rotation.from_euler("x", 90, degrees=True).as_matrix()  # z up, facing -y (Blender style)
CAPTURES = {
    "y-down": (R_YDOWN, 1.0, "-y", "-z"),
    "z-up": (R_ZUP, 1.0, "+z", "-y"),
    "y-down-cm": (R_YDOWN, 100.0, "-y", "-z"),
}
SHIFT = np.array([0.3, -2.0, 0.5])


@pytest.fixture(scope="module")
def body():
    return toy_body()


@pytest.fixture(scope="module")
def toy(body):
    return toy_body_gaussians(body, 20000, seed=0)


def capture(cloud: GaussianCloud, R, s) -> GaussianCloud:
    return cloud.transform(R, t=SHIFT * s, scale=s)


# ====================================================================== SDF from Gaussians
def test_sdf_from_gaussians_matches_mesh_sdf(body, toy):
    """Issue 7's check: the Gaussians' SDF agrees with the mesh's within 1.5 voxels on average near
    the surface (|mesh sdf| < 3 voxels). Measured: ~0.25 voxels at 6 mm voxels."""
    vs = 0.006
    t0 = time.perf_counter()
    vol, grid, stats = voxelize(toy, voxel_size=vs, return_stats=True)
    seconds = time.perf_counter() - t0
    ref = mesh_sdf_volume(body.vertices, body.faces, grid)
    band = np.abs(ref) < 3 * vs
    err = np.abs(vol - ref)[band] / vs
    print(f"\nSDF from Gaussians vs mesh: mean {err.mean():.3f} voxels, p95 {np.percentile(err, 95):.3f}, "
          f"max {err.max():.3f} (voxel {vs * 1e3:.0f} mm, grid {list(grid.shape)}, {seconds:.2f} s, "
          f"zero-level shift {stats['offset'] * 1e3:.2f} mm)")
    assert vol.dtype == np.float32 and vol.shape == grid.shape
    assert err.mean() < 1.5
    # the sign is right everywhere but in a thin band around the surface
    assert ((vol < 0) == (ref < 0))[np.abs(ref) > vs].mean() > 0.999
    # the interior is solid (filled), not a hollow shell
    assert stats["filled_share"] > 0.5
    assert vol[tuple(np.round(grid.world_to_grid([0.0, 1.25, 0.0])).astype(int))] < -0.05


def test_voxelize_sphere_known_answer():
    """Flat Gaussians tiling a sphere of radius 0.1: SDF = |x - c| - 0.1 within a voxel."""
    rng = np.random.default_rng(0)
    n = 6000
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = np.array([0.1, 0.2, -0.3])
    helper = np.where((np.abs(d[:, 1]) < 0.9)[:, None], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    t1 = np.cross(d, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    R = np.stack([t1, np.cross(d, t1), d], -1)
    spacing = np.sqrt(4 * np.pi * 0.1 ** 2 / n)
    scales = np.tile([0.6 * spacing, 0.6 * spacing, 0.05 * spacing], (n, 1))
    cloud = GaussianCloud.from_activated(c + 0.1 * d, torch.tensor(R, dtype=torch.float32), scales,
                                         np.full(n, 0.95), colors=np.full((n, 3), 0.5))
    vol, grid = voxelize(cloud, voxel_size=0.01)
    pts = grid.points(np.float64)
    exact = np.linalg.norm(pts - c, axis=-1) - 0.1
    near = np.abs(exact) < 0.03
    assert np.abs(vol - exact)[near].mean() < 0.5 * 0.01
    # deep inside the EDT is coarser (cusp at the centre, voxel-centre distances): 1.5 voxels
    centre = sample_trilinear(vol, grid, c[None])[0]
    assert centre == pytest.approx(-0.1, abs=0.015)


def test_voxelize_ignores_far_floaters(toy):
    """20 stray splats metres away do not blow up the automatic grid."""
    far = np.random.default_rng(0).uniform(-5, 5, (20, 3))
    floaters = GaussianCloud.from_activated(far, torch.tensor([[1.0, 0, 0, 0]]).repeat(20, 1), np.full((20, 3), 0.01),
                                            np.full(20, 0.9), colors=np.full((20, 3), 0.5),
                                            extras={"head_weight": np.zeros(20, np.float32)})
    vol, grid = voxelize(GaussianCloud.concat([toy, floaters]), voxel_size=0.01)
    assert (grid.max - grid.min).max() < 0.9  # the toy is 0.71 m tall
    assert sample_trilinear(vol, grid, np.array([[0.0, 1.62, 0.0]]))[0] < -0.05


def test_splat_kernel_matches_reference():
    g = torch.Generator().manual_seed(3)
    n = 25
    cloud = GaussianCloud(torch.rand(n, 3, generator=g) * 0.1, torch.randn(n, 4, generator=g),
                          torch.log(torch.rand(n, 3, generator=g) * 0.01 + 0.002), torch.randn(n, generator=g),
                          torch.zeros(n, 1, 3))
    grid = Grid(np.full(3, -0.02), np.full(3, 0.12), (10, 12, 9))
    st = VoxelizeSettings(max_radius=3)
    fast = splat_density(cloud, grid, st)
    ref = splat_density_reference(cloud, grid, st)
    np.testing.assert_allclose(fast, ref, rtol=1e-5, atol=1e-6)
    assert fast.max() > 0.1


def test_voxelize_open_crop_is_capped(toy):
    """A body cropped at the chest has an open cut; the capped fill still makes it solid."""
    cropped = crop_upper_body(toy, TOY_PIVOT, below=0.3)
    assert cropped.means[:, 1].min() >= 1.2 - 1e-6
    vol, grid = voxelize(cropped, voxel_size=0.008)
    inside = sample_trilinear(vol, grid, np.array([[0.0, 1.30, 0.0], [0.0, 1.62, 0.0]]))
    assert (inside < -0.03).all()


# ====================================================================== frames
@pytest.mark.parametrize("name", list(CAPTURES))
def test_canonicalize_round_trip(toy, name):
    R, s, up, front = CAPTURES[name]
    cap = capture(toy, R, s)
    back, T = canonicalize(cap, up=up, front=front, scale=1.0 / s, translate=-R.T @ SHIFT)
    np.testing.assert_allclose(back.means.numpy(), toy.means.numpy(), atol=2e-5)
    np.testing.assert_allclose(back.rotations().numpy(), toy.rotations().numpy(), atol=1e-4)
    np.testing.assert_allclose(back.log_scales.numpy(), toy.log_scales.numpy(), atol=1e-5)
    np.testing.assert_array_equal(back.extras["head_weight"], toy.extras["head_weight"])
    # the transform object says the same thing as the cloud
    np.testing.assert_allclose(T.apply(cap.means.numpy()), back.means.numpy(), atol=2e-5)
    np.testing.assert_allclose(T.inverse().apply(T.apply(SHIFT[None])), SHIFT[None], atol=1e-9)
    np.testing.assert_allclose(T.matrix()[:3, :3], T.scale * T.rotation)


def test_canonicalize_rotates_view_dependent_colour():
    """SH bands follow the rotation: a degree-1 Gaussian looks from R d as it looked from d."""
    from dgh_avatar.sh import eval_sh

    g = torch.Generator().manual_seed(1)
    cloud = GaussianCloud(torch.zeros(3, 3), torch.tensor([[1.0, 0, 0, 0]] * 3), torch.full((3, 3), -4.0),
                          torch.zeros(3), torch.randn(3, 4, 3, generator=g))
    out, T = canonicalize(cloud, up="-y", front="+x")
    d = torch.nn.functional.normalize(torch.randn(3, 3, generator=g), dim=-1)
    Rd = d @ torch.as_tensor(T.rotation, dtype=torch.float32).T
    np.testing.assert_allclose(eval_sh(out.sh, Rd).numpy(), eval_sh(cloud.sh, d).numpy(), atol=1e-5)


@pytest.mark.parametrize("name", ["identity"] + list(CAPTURES))
def test_estimate_frame_recovers_axis_aligned_captures(toy, name):
    R, s, up, front = (np.eye(3), 1.0, "+y", "+z") if name == "identity" else CAPTURES[name]
    e = estimate_frame(capture(toy, R, s))
    assert (e.up_axis, e.front_axis) == (up, front)
    np.testing.assert_allclose(e.up, parse_axis(up))
    assert e.confidence["up"] > 0.5 and e.confidence["up_sign"] > 0.3
    assert e.confidence["front_sign"] > 0.0


def test_estimate_frame_tilted_capture(toy):
    R = Rotation.from_euler("xyz", [10, 30, 5], degrees=True).as_matrix()
    e = estimate_frame(toy.transform(R, t=SHIFT))
    up_err = np.degrees(np.arccos(np.clip(e.up @ (R @ [0, 1, 0]), -1, 1)))
    front_err = np.degrees(np.arccos(np.clip(e.front @ (R @ [0, 0, 1]), -1, 1)))
    assert e.up_axis is None  # not snapped: 10 degrees off every axis
    assert up_err < 3.0 and front_err < 3.0


def test_frame_rotation_and_axis_errors():
    R = frame_rotation("-y", "-z")
    np.testing.assert_allclose(R @ [0, -1, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 0, -1], [0, 0, 1], atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(parse_axis("Y"), [0, 1, 0])
    np.testing.assert_allclose(parse_axis([0, 0, 2]), [0, 0, 1])
    for bad in ("up", "+w", "yy", "", "+-y"):
        with pytest.raises(AvatarError, match="not an axis"):
            parse_axis(bad, "up")
    with pytest.raises(AvatarError, match="non-zero 3-vector"):
        parse_axis([0, 0, 0])
    with pytest.raises(AvatarError, match="parallel"):
        frame_rotation("+y", "-y")
    with pytest.raises(AvatarError, match="parallel"):
        canonicalize(toy_body_gaussians(count=100), up="+z", front="+z")
    with pytest.raises(AvatarError, match="scale must be positive"):
        FrameTransform(np.eye(3), -1.0)


# ====================================================================== pivot, crop, weights, scale
def test_find_head_pivot_on_toy(toy):
    pv, info = find_head_pivot(toy, return_info=True)
    err = float(np.linalg.norm(pv - TOY_PIVOT))
    print(f"\nhead pivot estimate {np.round(pv, 4).tolist()} vs toy (0, 1.5, 0): error {err * 1e3:.1f} mm; "
          f"neck {info['neck_width'] * 1e3:.0f} mm wide, head {info['head_width'] * 1e3:.0f} mm")
    assert err < PIVOT_TOL
    assert info["neck_width"] < info["head_width"] < info["shoulder_width"]
    np.testing.assert_array_equal(find_head_pivot(toy, pivot=(0.1, 1.4, 0.0)), [0.1, 1.4, 0.0])
    with pytest.raises(AvatarError, match="3 finite numbers"):
        find_head_pivot(toy, pivot=(0.0, np.nan, 0.0))


def test_find_head_pivot_fails_clearly_upside_down(toy):
    flipped, _ = canonicalize(toy, up="-y", front="-z")  # now the head is at the bottom
    with pytest.raises(AvatarError, match="pivot=\\(x, y, z\\)"):
        find_head_pivot(flipped)


def test_head_weights_monotone_smooth_and_match_toy(toy):
    w = head_weights(toy, TOY_PIVOT, mode="height")
    y = toy.means[:, 1].numpy().astype(np.float64)
    order = np.argsort(y, kind="stable")
    assert np.all(np.diff(w[order]) >= -1e-7)  # monotone in height
    assert (w[y < NECK_BAND[0]] == 0).all() and (w[y > NECK_BAND[1]] == 1).all()
    # C1 smoothstep over 10 cm: slope at most 1.5 / blend, and the toy's own weights (same band) agree
    yy = np.linspace(1.3, 1.7, 4001)
    probe = GaussianCloud(np.stack([np.zeros_like(yy), yy, np.zeros_like(yy)], 1), torch.tensor([[1.0, 0, 0, 0]]).repeat(len(yy), 1),
                          torch.zeros(len(yy), 3), torch.zeros(len(yy)), torch.zeros(len(yy), 1, 3))
    wp = head_weights(probe, TOY_PIVOT, mode="height").astype(np.float64)
    slope = np.diff(wp) / np.diff(yy)
    assert slope.max() <= 1.5 / 0.10 * 1.01 and slope.min() >= 0  # float32 rounding
    assert np.abs(np.diff(slope)).max() < 0.5  # no kinks (continuous derivative)
    np.testing.assert_allclose(w, toy.extras["head_weight"], atol=0.02)


def test_head_weights_turn_the_head_in_layered_avatar(toy):
    from dgh_avatar.layer import LayeredAvatar

    body = with_head_weights(GaussianCloud(toy.means, toy.quats, toy.log_scales, toy.logit_opacities, toy.sh),
                             TOY_PIVOT)
    pose = HeadPose.from_euler(yaw=40.0, pivot=TOY_PIVOT)
    moved = LayeredAvatar(body).frame(pose)
    y = toy.means[:, 1].numpy()
    d = np.linalg.norm(moved.means.numpy() - toy.means.numpy(), axis=1)
    # geometry weights: the torso part is exactly still; the neck's base voxel (within one 6 mm
    # voxel under the band) carries a harmonic weight of ~1e-4 (0.1 mm at 40 degrees)
    assert d[y < NECK_BAND[0] - 0.006].max() == 0.0 and d[y < NECK_BAND[0]].max() < 1e-3
    head = y > NECK_BAND[1] + 0.006  # and the head rigid from one voxel over the band
    np.testing.assert_allclose(moved.means.numpy()[head], pose.apply(toy.means.numpy()[head]), atol=1e-5)


def test_estimate_scale_units(toy):
    for s, how in ((1.0, "metres"), (100.0, "centimetres"), (1000.0, "millimetres")):
        c = toy.transform(np.eye(3), scale=s)
        got, text, conf = estimate_scale(c, TOY_PIVOT * s)
        assert got == pytest.approx(1 / s) and text == how and conf == 1.0
    got, text, conf = estimate_scale(toy.transform(np.eye(3), scale=3.0), TOY_PIVOT * 3)  # arbitrary units
    assert got * 3 * 0.22 == pytest.approx(0.22, rel=0.05) and "normalised" in text
    assert conf == 0.0  # no unit makes a 0.66 m head: a guess, and prepare_avatar refuses it


# ====================================================================== prepare_avatar + collider
def test_prepare_avatar_estimates_everything_for_a_cm_y_down_capture(body, toy):
    cap = capture(toy, R_YDOWN, 100.0)
    t0 = time.perf_counter()
    pa = prepare_avatar(cap)
    seconds = time.perf_counter() - t0
    print(f"\nprepare_avatar (estimate frame, scale, pivot; voxelize + collider, 20k Gaussians): {seconds:.2f} s, "
          f"grid {list(pa.grid.shape)}")
    est = pa.report["estimated"]
    assert est["up"] == "-y" and est["front"] == "-z" and est["scale"] == pytest.approx(0.01)
    np.testing.assert_allclose(pa.pivot, DEFAULT_PIVOT, atol=1e-9)
    # canonical = toy shifted by (DEFAULT_PIVOT - estimated pivot): a pure translation of < PIVOT_TOL
    d = pa.cloud.means.numpy().astype(np.float64) - toy.means.numpy()
    assert len(pa.cloud) == len(toy)
    assert np.abs(d - d.mean(0)).max() < 1e-4 and np.linalg.norm(d.mean(0)) < PIVOT_TOL
    assert "head_weight" in pa.cloud.extras
    # the collider: ~0 on the (shifted) mesh surface at rest, and the head part follows a pose
    verts = body.vertices[::20].astype(np.float64) + d.mean(0)
    assert np.abs(pa.collider.sdf(verts)).mean() < 0.006
    pose = HeadPose.from_euler(yaw=35.0, pitch=10.0, pivot=pa.pivot)
    head = body.head_weights[::20] > 0.999
    assert np.abs(pa.collider.sdf(pose.apply(verts[head]), pose)).mean() < 0.006
    assert pa.collider.sdf(np.array([[0.0, 1.62, 0.0]]) + d.mean(0)).item() < -0.05


def test_prepare_avatar_given_values_are_used(toy):
    cap = capture(toy, R_ZUP, 1.0)
    pivot_capture = R_ZUP @ TOY_PIVOT + SHIFT
    pa = prepare_avatar(cap, up="+z", front="-y", scale=1.0, pivot=pivot_capture, collider=False,
                        voxel_size=0.01)
    assert pa.report["given"]["up"] == "+z" and pa.report["given"]["scale"] == 1.0
    assert "up" not in pa.report["estimated"] and "scale" not in pa.report["estimated"]
    np.testing.assert_allclose(pa.cloud.means.numpy(), toy.means.numpy(), atol=2e-5)
    assert pa.collider is None


def test_avatar_collider_parts(toy):
    col = avatar_collider(toy, TOY_PIVOT, voxel_size=0.008)
    assert col.head is not None and col.torso is not None
    np.testing.assert_allclose(col.pivot, TOY_PIVOT)
    # head part: inside at the head centre, not at the chest; torso part the other way round
    head_c, chest_c = np.array([0.0, 1.62, 0.0]), np.array([0.0, 1.2, 0.0])
    hv = sample_trilinear(col.head.volume, col.head.grid, np.stack([head_c, chest_c]), outside="extrapolate")
    tv = sample_trilinear(col.torso.volume, col.torso.grid, np.stack([head_c, chest_c]), outside="extrapolate")
    assert hv[0] < -0.04 < 0.04 < hv[1] and tv[1] < -0.04 < 0.04 < tv[0]


def test_avatar_collider_drives_the_simulator(body, toy):
    """The collider is a drop-in body for the XPBD simulator (and Stage I's ``sdf(points, pose)``)."""
    from dgh_avatar.sim.simulator import HairSimulator

    col = avatar_collider(toy, TOY_PIVOT, voxel_size=0.008)
    sim = HairSimulator(make_groom("straight", 40, 8, seed=0, body=body), col)
    sim.reset()
    for k in range(5):
        pts = sim.step(HeadPose.from_euler(yaw=6.0 * (k + 1), pivot=TOY_PIVOT))
    d = col.sdf(pts, HeadPose.from_euler(yaw=30.0, pivot=TOY_PIVOT))
    assert np.isfinite(pts).all() and d.min() > -0.002


# ====================================================================== hair
def test_remove_baked_hair(body, toy):
    groom = make_groom("straight", 150, 16, seed=1, body=body)
    pts = groom.points[:, 2:].reshape(-1, 3)  # fake baked hair along the strands, off the scalp
    rng = np.random.default_rng(0)
    pts = pts + rng.normal(0, 0.001, pts.shape)
    fake = GaussianCloud.from_activated(pts, torch.tensor([[1.0, 0, 0, 0]]).repeat(len(pts), 1),
                                        np.full((len(pts), 3), 0.001), np.full(len(pts), 0.9),
                                        colors=np.full((len(pts), 3), 0.2), extras={"head_weight": np.ones(len(pts), np.float32)})
    both = GaussianCloud.concat([toy, fake])
    kept, removed = remove_baked_hair(both, groom, margin=0.01)
    n = len(toy)
    assert removed[n:].mean() > 0.95  # the baked hair goes
    assert removed[:n].mean() < 0.01  # skin and scalp stay
    face = (toy.means[:, 2].numpy() > 0.05) & (toy.means[:, 1].numpy() > 1.55)
    assert not removed[:n][face].any()
    assert len(kept) == len(both) - removed.sum()


def test_fit_groom_to_head_recovers_a_shift_and_a_scale(body, toy):
    groom = make_groom("straight", 200, 12, seed=0, body=body)
    vol, grid = voxelize(toy, voxel_size=0.004)
    shift = np.array([0.02, -0.03, 0.01])
    moved = Groom([s + shift for s in groom.strands], groom.colors, groom.thickness)
    fit = fit_groom_to_head(moved, (vol, grid), pivot=TOY_PIVOT)
    np.testing.assert_allclose(fit.transform.translation, -shift, atol=1.5e-3)
    assert fit.transform.scale == 1.0
    assert fit.root_sdf_after < 2e-4 and fit.max_root_shift < 5e-3
    roots = fit.groom.roots
    assert np.abs(sample_trilinear(vol, grid, roots) - 0.001).max() < 1e-3
    # strand shapes are kept: each strand moved rigidly with its root
    d = fit.groom.points - moved.points
    assert np.abs(d - d[:, :1]).max() < 1e-5
    centre = np.array([0.0, 1.6, 0.0])
    big = Groom([(s - centre) * 1.2 + centre for s in groom.strands], groom.colors, groom.thickness)
    fit2 = fit_groom_to_head(big, toy, pivot=TOY_PIVOT, scale="fit")
    assert fit2.transform.scale == pytest.approx(1 / 1.2, rel=0.03)
    assert fit2.root_sdf_after < 5e-4


# ====================================================================== real file, bad input
@pytest.mark.skipif(not DONUT.is_file(), reason=f"shared test data not found: {DONUT} (../shared/data)")
def test_donut_ply_read_canonicalize_voxelize():
    cloud = read_ply(DONUT)
    e = estimate_frame(cloud)
    assert np.isfinite(e.up).all() and abs(e.up @ e.front) < 1e-6
    assert e.confidence["up"] < 0.3  # a donut has no long axis: the estimate says it is unsure
    for up, front in ((e.up, e.front), ("-y", "-z")):
        canon, T = canonicalize(cloud, up=up, front=front)
        vol, grid, st = voxelize(canon, resolution=40, return_stats=True)
        assert np.isfinite(vol).all() and (vol < 0).any() and (vol > 0).any()
        assert max(grid.shape) <= 40 and st["seconds"] < 30
    with pytest.raises(AvatarError, match="pivot"):
        find_head_pivot(canon)


def test_bad_inputs_give_clear_errors(tmp_path, toy):
    nan = toy.select(np.arange(50))
    nan.means[3, 1] = float("nan")
    with pytest.raises(AvatarError, match="NaN"):
        voxelize(nan)
    with pytest.raises(AvatarError, match="NaN"):
        estimate_frame(nan)
    with pytest.raises(AvatarError, match="empty"):
        voxelize(GaussianCloud.empty())
    with pytest.raises(AvatarError, match="empty"):
        prepare_avatar(GaussianCloud.empty())
    with pytest.raises(AvatarError, match="not both"):
        voxelize(toy, voxel_size=0.01, resolution=32)
    with pytest.raises(AvatarError, match="too many"):
        voxelize(toy, voxel_size=1e-4)
    with pytest.raises(AvatarError, match="not an axis"):
        prepare_avatar(toy, up="upward")
    missing = tmp_path / "nope.ply"
    with pytest.raises(AvatarError, match="nope.ply"):
        prepare_avatar(missing)
    with pytest.raises(AvatarError, match="no Gaussian"):
        crop_upper_body(toy, (0, 5.0, 0), below=0.1)
    with pytest.raises(AvatarError, match="blend"):
        head_weights(toy, TOY_PIVOT, blend=0.0)


# ====================================================================== CLI
def test_cli_voxelize_end_to_end(tmp_path, toy, capsys):
    from dgh_avatar.cli import main
    from dgh_avatar.sim.collider import BodyCollider

    ply = tmp_path / "capture.ply"
    write_ply(ply, capture(toy.select(np.arange(0, len(toy), 2)), R_YDOWN, 100.0))
    out, js, canon = tmp_path / "vol.npz", tmp_path / "report.json", tmp_path / "canon.ply"
    rc = main(["avatar", "voxelize", str(ply), "--out", str(out), "--json", str(js), "--voxel-size", "0.008",
               "--ply-out", str(canon), "--seed", "1"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "wrote" in printed and "estimated" in printed
    with np.load(out) as z:
        grid = Grid(z["grid_min"], z["grid_max"], tuple(z["grid_resolution"]))
        assert z["volume"].shape == grid.shape and z["volume"].dtype == np.float32
        np.testing.assert_allclose(z["pivot"], DEFAULT_PIVOT)
        assert z["transform"].shape == (4, 4) and float(z["voxel_size"]) == pytest.approx(0.008)
        assert sample_trilinear(z["volume"], grid, np.array([[0.0, 1.62, 0.0]]))[0] < -0.04
    col = BodyCollider.load(out)
    assert col.head is not None and col.torso is not None
    rep = json.loads(js.read_text())
    assert rep["estimated"]["up"] == "-y" and rep["estimated"]["scale"] == pytest.approx(0.01)
    assert rep["pivot"] == pytest.approx(list(DEFAULT_PIVOT)) and rep["inside_voxels"] > 0
    assert "head_weight" in read_ply(canon).extras
    # explicit options, and a bad one
    rc = main(["avatar", "voxelize", str(ply), "--out", str(out), "--up=-y", "--front=-z", "--scale", "0.01",
               "--resolution", "40", "--no-crop"])
    assert rc == 0
    capsys.readouterr()
    rc = main(["avatar", "voxelize", str(ply), "--out", str(tmp_path / "x.npz"), "--up", "+w"])
    err = capsys.readouterr().err
    assert rc == 1 and "not an axis" in err and not (tmp_path / "x.npz").exists()
    rc = main(["avatar", "voxelize", str(tmp_path / "missing.ply"), "--out", str(out)])
    assert rc == 1 and "missing.ply" in capsys.readouterr().err


def test_cli_voxelize_nonfinite_rows_refused_with_the_flag_to_drop_them(tmp_path, toy, capsys):
    from dgh_avatar.cli import main

    cloud = toy.select(np.arange(0, len(toy), 2))
    cloud.means[5, 1] = float("nan")
    ply = tmp_path / "nan.ply"
    write_ply(ply, cloud)
    out = tmp_path / "vol.npz"
    rc = main(["avatar", "voxelize", str(ply), "--out", str(out), "--voxel-size", "0.01"])
    err = capsys.readouterr().err
    assert rc == 1 and str(ply) in err and "rows 5" in err and "--drop-nonfinite" in err and "drop_nonfinite" not in err
    assert not out.exists()
    rc = main(["avatar", "voxelize", str(ply), "--out", str(out), "--voxel-size", "0.01", "--drop-nonfinite"])
    err = capsys.readouterr().err
    assert rc == 0 and out.exists()
    # the dropped rows are reported on one line of the command's own, not as a Python warning with source
    progress = (" ...", ": done (", ": will write ")  # the stage and size lines every writing command prints
    assert [ln for ln in err.strip().splitlines() if not any(p in ln for p in progress)] == [
        f"dgh avatar: warning: {ply}: dropped 1 of {len(cloud)} Gaussians with NaN/Inf values (rows 5)"]


def test_cli_voxelize_refuses_a_guess_with_preview_and_flags(tmp_path, toy, capsys):
    """Arbitrary units (3 per metre): `dgh avatar voxelize` stops (exit 1) with what it found, the
    flags to pass and a preview PNG beside --out, and writes no volume; passing the printed flags
    (here --scale) goes through, and --force goes on with a warning."""
    from dgh_avatar.cli import main

    ply = tmp_path / "bust.ply"
    write_ply(ply, toy.select(np.arange(0, len(toy), 2)).transform(np.eye(3), scale=3.0))
    out = tmp_path / "vol.npz"
    rc = main(["avatar", "voxelize", str(ply), "--out", str(out), "--voxel-size", "0.01"])
    err = capsys.readouterr().err
    assert rc == 1 and not out.exists() and str(ply) in err
    assert "not sure of the avatar's scale" in err and "--scale=" in err and "--pivot=" in err
    png = tmp_path / "vol.estimate.png"
    assert png.is_file() and str(png) in err
    scale = [t for t in err.split() if t.startswith("--scale=")][0]
    assert main(["avatar", "voxelize", str(ply), "--out", str(out), "--voxel-size", "0.01", scale]) == 0
    assert out.exists() and "confidence" in capsys.readouterr().out
    out.unlink()
    assert main(["avatar", "voxelize", str(ply), "--out", str(out), "--voxel-size", "0.01", "--force",
                 "--weights", "height", "--preview", str(tmp_path / "p.png")]) == 0
    assert out.exists() and (tmp_path / "p.png").is_file()
    # vector axes on the command line: the y-down toy given as numbers
    rc = main(["avatar", "voxelize", str(ply), "--out", str(out), "--voxel-size", "0.01", "--up=0,1,0",
               "--front=0,0,1", scale])
    assert rc == 0


def test_cli_animate_groom_up_front_turn_a_groom_file(tmp_path, body):
    """A groom stored with its up along +x and its face along +y (strands hanging along -x):
    `dgh animate --groom-up=+x --groom-front=+y` animates exactly what the canonical file gives."""
    from dgh_avatar.adapters.strands import write_strands
    from dgh_avatar.cli import main

    g = make_groom("straight", 60, 12, seed=0, body=body)
    R = frame_rotation("+x", "+y")  # file -> project; the file holds R^T p
    turned = Groom([s @ R for s in g.strands], g.colors, g.thickness)
    write_strands(tmp_path / "canon.npz", g)
    write_strands(tmp_path / "turned.npz", turned)
    runs = {}
    for name, extra in (("canon", []), ("turned", ["--groom-up=+x", "--groom-front=+y"])):
        out = tmp_path / name
        assert main(["animate", "--model", "rigid", "--groom", str(tmp_path / f"{name}.npz"), "--vertices", "12",
                     "--frames", "2", "--no-video", "--no-preview", "--out", str(out), *extra]) == 0
        with np.load(out / "strands_hair.npz") as z:
            runs[name] = z["points"]
    np.testing.assert_allclose(runs["turned"], runs["canon"], atol=1e-5)
    assert main(["animate", "--model", "rigid", "--groom", str(tmp_path / "turned.npz"), "--frames", "1",
                 "--no-video", "--no-preview", "--out", str(tmp_path / "bad"), "--groom-up=+x",
                 "--groom-front=-x"]) == 1  # parallel axes: an error, not a guess
