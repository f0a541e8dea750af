"""Core types: GaussianCloud, SH, Groom, HeadPose/HeadMotion, Camera, strand Gaussians."""
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dgh_avatar import Camera, GaussianCloud, Groom, GroomError, HeadMotion, HeadPose, MotionError, merge_layers, random_motion
from dgh_avatar.rotation import axis_angle_to_matrix, matrix_to_quat, quat_to_matrix
from dgh_avatar.sh import C0, C1, eval_sh, rotate_sh, sh_basis, sh_degree_from_bases, sh_to_rgb
from dgh_avatar.strand_gaussians import segment_scale, strands_to_gaussians


def random_cloud(n=50, degree=3, seed=0, extras=True):
    g = torch.Generator().manual_seed(seed)
    k = (degree + 1) ** 2
    ex = {"layer": np.arange(n, dtype=np.int32) % 3, "w": np.linspace(0, 1, n, dtype=np.float32)} if extras else {}
    return GaussianCloud(torch.randn(n, 3, generator=g), torch.randn(n, 4, generator=g), torch.randn(n, 3, generator=g) - 3,
                         torch.randn(n, generator=g), torch.randn(n, k, 3, generator=g) * 0.3, ex)


# ---------------------------------------------------------------------- SH
def test_sh_degree_from_bases():
    assert [sh_degree_from_bases(k) for k in (1, 4, 9, 16)] == [0, 1, 2, 3]
    with pytest.raises(ValueError):
        sh_degree_from_bases(5)


def test_sh_basis_degree1_matches_inria_signs():
    d = torch.tensor([[0.6, 0.0, 0.8]])
    b = sh_basis(d, 1)[0]
    assert torch.allclose(b, torch.tensor([C0, -C1 * 0.0, C1 * 0.8, -C1 * 0.6]))


def test_sh_basis_is_orthonormal():
    # Monte-Carlo check of <Y_i, Y_j> = delta_ij over the sphere (real orthonormal basis).
    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(400000, 3, generator=g, dtype=torch.float64), dim=-1)
    Y = sh_basis(d, 3)
    gram = (Y.T @ Y) * (4 * math.pi / d.shape[0])
    assert torch.allclose(gram, torch.eye(16, dtype=torch.float64), atol=0.02)


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_rotate_sh_matches_rotated_lookup(degree):
    c = random_cloud(20, degree)
    R = torch.tensor(Rotation.random(random_state=degree).as_matrix(), dtype=torch.float32)
    d = torch.nn.functional.normalize(torch.randn(20, 3), dim=-1)
    rotated = rotate_sh(c.sh, R)
    assert torch.allclose(eval_sh(rotated, d @ R.T), eval_sh(c.sh, d), atol=1e-5)
    # DC untouched, band energy preserved (rotations are orthogonal per band)
    assert torch.equal(rotated[:, 0], c.sh[:, 0])
    assert torch.allclose(rotated.norm(dim=1), c.sh.norm(dim=1), atol=1e-5)


# ---------------------------------------------------------------------- GaussianCloud
def test_cloud_validation_errors():
    with pytest.raises(ValueError, match="SH"):
        GaussianCloud(torch.zeros(2, 3), torch.zeros(2, 4), torch.zeros(2, 3), torch.zeros(2), torch.zeros(2, 5, 3))
    with pytest.raises(ValueError, match="rows"):
        GaussianCloud(torch.zeros(2, 3), torch.zeros(3, 4), torch.zeros(2, 3), torch.zeros(2), torch.zeros(2, 1, 3))
    with pytest.raises(ValueError, match="extras"):
        GaussianCloud(torch.zeros(2, 3), torch.zeros(2, 4), torch.zeros(2, 3), torch.zeros(2), torch.zeros(2, 1, 3), {"a": np.zeros(3)})


def test_cloud_select_and_concat_unify_sh():
    a, b = random_cloud(10, 3), random_cloud(5, 0, seed=1, extras=False)
    m = GaussianCloud.concat([a, b])
    assert len(m) == 15 and m.sh_degree == 3
    assert torch.equal(m.sh[10:, 1:], torch.zeros(5, 15, 3))  # padded bands are zero: colour unchanged
    assert torch.equal(m.sh[10:, 0], b.sh[:, 0])
    assert m.extras["layer"].dtype == np.int32 and (m.extras["layer"][10:] == 0).all()
    s = m.select(np.array([0, 12]))
    assert torch.equal(s.means[1], b.means[2]) and s.extras["w"][0] == a.extras["w"][0]
    s2 = m.select(torch.arange(15) < 10)
    assert torch.equal(s2.means, a.means)


def test_activated_views_and_from_activated():
    R = torch.tensor(Rotation.random(3, random_state=0).as_matrix(), dtype=torch.float32)
    c = GaussianCloud.from_activated(torch.zeros(3, 3), R, torch.tensor([[1.0, 2.0, 3.0]] * 3), torch.tensor([0.2, 0.5, 0.9]),
                                     colors=torch.tensor([[1.0, 0.5, 0.0]] * 3))
    assert torch.allclose(c.rotations(), R, atol=1e-5)
    assert torch.allclose(c.opacities(), torch.tensor([0.2, 0.5, 0.9]), atol=1e-6)
    assert torch.allclose(c.base_colors(), torch.tensor([[1.0, 0.5, 0.0]] * 3), atol=1e-6)
    cov = c.covariances()[0]
    assert torch.allclose(cov, R[0] @ torch.diag(torch.tensor([1.0, 4.0, 9.0])) @ R[0].T, atol=1e-4)


def test_rigid_transform_rotates_geometry_and_colour():
    c = random_cloud(30, 3)
    R = torch.tensor(Rotation.from_euler("xyz", [20, -50, 75], degrees=True).as_matrix(), dtype=torch.float32)
    t = torch.tensor([0.1, -0.2, 0.3])
    pivot = torch.tensor([0.0, 1.5, 0.0])
    c2 = c.transform(R, t, pivot=pivot)
    assert torch.allclose(c2.means, (c.means - pivot) @ R.T + pivot + t, atol=1e-5)
    assert torch.allclose(c2.covariances(), R @ c.covariances() @ R.T, atol=1e-4, rtol=1e-4)
    assert torch.allclose(c2.quats.norm(dim=-1), c.quats.norm(dim=-1), atol=1e-5)  # stored norm kept
    # "Rendering the rotated view": a camera moved with the scene sees every Gaussian in the same colour.
    cam = torch.tensor([0.5, 2.0, 3.0])
    cam2 = (cam - pivot) @ R.T + pivot + t
    d1 = torch.nn.functional.normalize(c.means - cam, dim=-1)
    d2 = torch.nn.functional.normalize(c2.means - cam2, dim=-1)
    assert torch.allclose(sh_to_rgb(c.sh, d1), sh_to_rgb(c2.sh, d2), atol=1e-4)
    with pytest.raises(ValueError, match="rotation"):
        c.transform(torch.diag(torch.tensor([1.0, 1.0, -1.0])))


def test_nonfinite_rows():
    c = random_cloud(6, 0)
    c.means[2, 1] = float("nan")
    c.sh[4, 0, 0] = float("inf")
    assert c.nonfinite_rows().tolist() == [2, 4]


def test_merge_layers_ids():
    cloud, ids = merge_layers({"body": random_cloud(4, 0, extras=False), "hair": random_cloud(3, 3, extras=False)})
    assert ids == {"body": 0, "hair": 1}
    assert cloud.extras["layer"].tolist() == [0, 0, 0, 0, 1, 1, 1] and cloud.sh_degree == 3


def test_quaternion_matrix_round_trip():
    R = torch.tensor(Rotation.random(200, random_state=3).as_matrix(), dtype=torch.float32)
    q = matrix_to_quat(R)
    assert torch.allclose(quat_to_matrix(q), R, atol=1e-5)
    # wxyz: scipy is xyzw
    qs = torch.tensor(Rotation.from_matrix(R.numpy()).as_quat(), dtype=torch.float32)
    qs = qs[:, [3, 0, 1, 2]] * torch.sign(qs[:, 3:4])
    assert torch.allclose(q, qs, atol=1e-5)


# ---------------------------------------------------------------------- Groom
def test_groom_resample_arc_length():
    s = np.array([[0, 0, 0], [0, 1, 0], [0, 1, 3]], np.float32)  # lengths 1 and 3
    g = Groom([s, s * 2]).resample(5)
    p = g.points
    assert p.shape == (2, 5, 3)
    assert np.allclose(p[0], [[0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 1, 2], [0, 1, 3]])
    assert np.allclose(g.strand_lengths(), [4, 8])
    assert np.array_equal(p[:, 0], g.roots)


def test_groom_variable_lengths_and_errors():
    g = Groom([np.zeros((3, 3)), np.ones((5, 3))])
    assert not g.is_uniform and g.num_points == 8
    with pytest.raises(GroomError, match="resample"):
        _ = g.points
    with pytest.raises(GroomError, match="no strands"):
        Groom([])
    with pytest.raises(GroomError, match="strand 1 has 1 vertex"):
        Groom([np.zeros((3, 3)), np.zeros((1, 3))])
    with pytest.raises(GroomError, match="non-finite"):
        Groom([np.full((3, 3), np.nan)])


def test_groom_resample_zero_length_segments():
    s = np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0], [1, 0, 0], [2, 0, 0]], np.float32)
    p = Groom([s]).resample(3).points[0]
    assert np.allclose(p, [[0, 0, 0], [1, 0, 0], [2, 0, 0]])


# ---------------------------------------------------------------------- motion
def test_head_pose_apply_about_pivot():
    pose = HeadPose.from_euler(yaw=90, pivot=(0, 1.5, 0))
    # the nose (in front of the pivot, +z) turns to +x under a +90 degree yaw about +y
    assert np.allclose(pose.apply(np.array([0.0, 1.5, 0.1])), [0.1, 1.5, 0.0], atol=1e-9)
    assert np.allclose(pose.apply(np.array([0.0, 1.5, 0.0])), [0.0, 1.5, 0.0])
    M = pose.matrix()
    assert np.allclose(M[:3, :3] @ [0.0, 1.5, 0.1] + M[:3, 3], [0.1, 1.5, 0.0])
    moved = HeadPose.from_euler(yaw=30, pitch=-20, roll=10, pivot=(0, 1.5, 0), translation=(0.02, 0.0, -0.03))
    pts = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    back = moved.apply_inverse(moved.apply(pts))
    assert back.dtype == np.float32 and np.allclose(back, pts, atol=1e-6)
    assert np.allclose(pose.apply_inverse(np.array([0.1, 1.5, 0.0])), [0.0, 1.5, 0.1], atol=1e-9)
    with pytest.raises(MotionError):
        HeadPose(np.full((3, 3), np.nan), np.zeros(3), np.zeros(3))


def test_random_motion_ranges_speed_and_seed(tmp_path):
    m = random_motion(300, fps=30, seed=4)
    eul = Rotation.from_rotvec(m.rotvecs).as_euler("YXZ", degrees=True)
    assert np.abs(eul[:, 0]).max() <= 75 and np.abs(eul[:, 2]).max() <= 30
    assert np.allclose(m.rotvecs[0], 0)  # starts at rest
    speed = np.degrees(m.angular_speed())
    assert speed.max() > 3 * np.median(speed)  # speed varies within the sequence
    assert np.array_equal(random_motion(300, seed=4).rotvecs, m.rotvecs)
    assert not np.array_equal(random_motion(300, seed=5).rotvecs, m.rotvecs)
    m.save(tmp_path / "m.npz")
    m2 = HeadMotion.load(tmp_path / "m.npz")
    assert np.array_equal(m2.rotvecs, m.rotvecs) and m2.fps == 30


def test_motion_bad_input(tmp_path):
    with pytest.raises(MotionError, match="non-finite poses at frames \\[1\\]"):
        HeadMotion(np.array([[0, 0, 0], [np.nan, 0, 0]]), None, np.zeros(3))
    with pytest.raises(MotionError, match=r"the pivot \[0.0, nan, 0.0\] is not finite"):
        HeadMotion(np.zeros((2, 3)), None, np.array([0, np.nan, 0]))
    p = tmp_path / "bad.npz"
    np.savez(p, foo=np.zeros(3))
    with pytest.raises(MotionError, match="bad.npz"):
        HeadMotion.load(p)
    p2 = tmp_path / "nan.npz"
    np.savez(p2, rotvecs=np.full((3, 3), np.nan))
    with pytest.raises(MotionError, match="nan.npz"):
        HeadMotion.load(p2)


def test_motion_resample_keeps_duration():
    m = random_motion(31, fps=30, seed=1)
    m2 = m.resampled(60)
    assert len(m2) == 61 and abs(m2.duration - m.duration) < 1e-9
    assert np.allclose(Rotation.from_rotvec(m2.rotvecs[::2]).as_matrix(), m.rotations(), atol=1e-9)


# ---------------------------------------------------------------------- camera
def test_camera_look_at_opencv():
    cam = Camera.look_at(eye=(0, 1.6, 1.0), target=(0, 1.6, 0), width=200, height=100, fov_y_deg=60)
    uv, z = cam.project(torch.tensor([[0.0, 1.6, 0.0], [0.0, 1.7, 0.0], [0.1, 1.6, 0.0]]))
    assert torch.allclose(uv[0], torch.tensor([100.0, 50.0])) and torch.isclose(z[0], torch.tensor(1.0))
    assert uv[1, 1] < 50  # world up is image up (y down)
    assert uv[2, 0] > 100  # camera on +z looks at -z: world +x (the avatar's left) is on the image right
    assert torch.allclose(cam.position, torch.tensor([0.0, 1.6, 1.0]), atol=1e-6)
    cam2 = Camera.from_dict(cam.to_dict())
    assert torch.equal(cam2.viewmat, cam.viewmat)


# ---------------------------------------------------------------------- strand Gaussians
def test_strands_to_gaussians_geometry():
    pts = torch.tensor([[[0, 0, 0], [0, -0.01, 0], [0.02, -0.01, 0]]], dtype=torch.float32)
    c = strands_to_gaussians(pts, torch.tensor([[0.8, 0.2, 0.1]]), radius=1e-4, length_rule="half")
    assert len(c) == 2
    assert torch.allclose(c.means, torch.tensor([[0, -0.005, 0], [0.01, -0.01, 0]]))
    x_axes = c.rotations()[:, :, 0]
    assert torch.allclose(x_axes, torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0]]), atol=1e-6)
    assert torch.allclose(c.scales(), torch.tensor([[0.005, 1e-4, 1e-4], [0.01, 1e-4, 1e-4]]), rtol=1e-5)
    assert torch.allclose(c.base_colors(), torch.tensor([[0.8, 0.2, 0.1]] * 2), atol=1e-6)
    assert c.extras["strand"].tolist() == [0, 0] and c.extras["segment"].tolist() == [0, 1]
    assert torch.isclose(segment_scale(torch.tensor(1.0), "half_over_1.96"), torch.tensor(0.5 / 1.96))


def test_rotate_sh_batched_matches_single():
    c = random_cloud(8, 3)
    Rs = torch.tensor(Rotation.random(8, random_state=7).as_matrix(), dtype=torch.float32)
    batched = rotate_sh(c.sh, Rs)
    for i in range(8):
        assert torch.allclose(batched[i], rotate_sh(c.sh[i:i + 1], Rs[i])[0], atol=1e-5)


def test_rigid_transform_renders_the_rotated_view():
    """Rendering the transformed cloud from the transformed camera gives the same image: SH,
    orientation and positions all follow the transform (rasterizer-level check)."""
    from dgh_avatar.render.rasterize import render_cloud

    g = torch.Generator().manual_seed(3)
    n = 60
    c = GaussianCloud(torch.randn(n, 3, generator=g) * 0.15, torch.randn(n, 4, generator=g),
                      torch.log(torch.rand(n, 3, generator=g) * 0.05 + 0.01), torch.randn(n, generator=g) + 1,
                      torch.randn(n, 16, 3, generator=g) * 0.4)
    cam = Camera.look_at((0.3, 0.2, 1.2), (0, 0, 0), width=48, height=40, fov_y_deg=50)
    R = Rotation.from_euler("xyz", [30, -70, 15], degrees=True).as_matrix()
    t = np.array([0.2, -0.1, 0.4])
    c2 = c.transform(torch.tensor(R, dtype=torch.float32), torch.tensor(t, dtype=torch.float32))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    cam2 = Camera(cam.viewmat.double() @ torch.from_numpy(np.linalg.inv(T)), cam.K, cam.width, cam.height)
    a = render_cloud(c, cam, backend="reference")
    b = render_cloud(c2, cam2, backend="reference")
    assert a.alpha.max() > 0.5
    assert torch.allclose(a.rgb, b.rgb, atol=2e-4) and torch.allclose(a.alpha, b.alpha, atol=2e-4)
    # without rotating the SH the image changes: the check above is sensitive to view-dependent colour
    c3 = GaussianCloud(c2.means, c2.quats, c2.log_scales, c2.logit_opacities, c.sh)
    assert (render_cloud(c3, cam2, backend="reference").rgb - a.rgb).abs().max() > 0.02


def test_axis_angle_to_matrix_matches_scipy_and_has_a_finite_gradient_at_zero():
    rv = torch.from_numpy(np.random.default_rng(3).normal(size=(64, 3)) * 1.5)
    rv[0] = 0.0
    rv[1] = torch.tensor([1e-9, 0.0, 0.0], dtype=torch.float64)
    rv[2] = torch.tensor([0.0, math.pi, 0.0], dtype=torch.float64)
    np.testing.assert_allclose(axis_angle_to_matrix(rv).numpy(), Rotation.from_rotvec(rv.numpy()).as_matrix(), atol=1e-12)
    z = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    axis_angle_to_matrix(z).sum().backward()
    assert torch.isfinite(z.grad).all()


def test_cloud_repr_is_a_one_line_summary():
    from dgh_avatar.toy import toy_body_gaussians

    c = toy_body_gaussians(count=300, sh_degree=1)
    r = repr(c)
    assert r.startswith("GaussianCloud(300 Gaussians, SH degree 1, cpu") and "\n" not in r and len(r) < 200
