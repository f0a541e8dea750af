"""Grid conventions, trilinear sampling (numba vs reference vs grid_sample), distance and mesh SDF volumes."""
import time

import numpy as np
import pytest
import torch

from dgh_avatar.volume import (
    Grid,
    VolumeError,
    gather_features,
    mesh_sdf_volume,
    points_to_distance_volume,
    points_to_distance_volume_reference,
    sample_features,
    sample_trilinear,
    sample_trilinear_reference,
)

# anisotropic on purpose: any axis mix-up changes the answer
GRID = Grid([0.0, -1.0, 0.5], [1.0, 1.0, 3.5], (4, 5, 6))


def _volume(seed=0):
    return np.random.default_rng(seed).normal(size=GRID.shape).astype(np.float32)


def test_grid_voxel_centres_and_index():
    pts = GRID.points()
    assert pts.shape == (4, 5, 6, 3)
    size = GRID.size
    np.testing.assert_allclose(pts[0, 0, 0], GRID.min + 0.5 * size, rtol=0, atol=1e-6)
    np.testing.assert_allclose(pts[3, 4, 5], GRID.max - 0.5 * size, rtol=0, atol=1e-6)
    # index [i, j, k] is (x, y, z): moving along the first axis changes x only
    assert pts[1, 0, 0, 0] > pts[0, 0, 0, 0] and pts[1, 0, 0, 1] == pts[0, 0, 0, 1]
    idx = GRID.world_to_grid(pts)
    np.testing.assert_allclose(idx[2, 3, 4], [2, 3, 4], atol=1e-5)
    np.testing.assert_allclose(GRID.grid_to_world(idx), pts, atol=1e-5)
    n = GRID.world_to_normalized(np.stack([GRID.min, GRID.max]))
    np.testing.assert_allclose(n, [[-1, -1, -1], [1, 1, 1]], atol=1e-12)
    # voxel centres at grid_sample's align_corners=False pixel centres (2i+1)/R - 1
    np.testing.assert_allclose(GRID.world_to_normalized(pts[:, 0, 0])[:, 0], (2 * np.arange(4) + 1) / 4 - 1, atol=1e-6)
    assert Grid.from_dict(GRID.to_dict()) == GRID and hash(Grid.from_dict(GRID.to_dict())) == hash(GRID)
    assert Grid([0, 0, 0], [1, 1, 1], 4) != Grid([0, 0, 0], [1, 1, 1], 5)
    with pytest.raises(VolumeError):
        Grid([0, 0, 0], [1, 0, 1], 4)
    g = Grid.with_voxel_size([0, 0, 0], [0.1, 0.2, 0.05], 0.01)
    np.testing.assert_allclose(g.size, 0.01)
    assert g.shape == (10, 20, 5)


def test_trilinear_matches_reference_inside_and_outside():
    vol = _volume()
    rng = np.random.default_rng(1)
    p = rng.uniform(GRID.min - 0.4, GRID.max + 0.4, (2000, 3))
    a = sample_trilinear(vol, GRID, p)
    b = sample_trilinear_reference(vol, GRID, p)
    np.testing.assert_allclose(a, b, atol=1e-5)
    # exact at voxel centres
    pts = GRID.points()
    np.testing.assert_allclose(sample_trilinear(vol, GRID, pts), vol, atol=1e-6)
    # batch shape kept
    assert sample_trilinear(vol, GRID, p.reshape(20, 100, 3)).shape == (20, 100)


def test_trilinear_gradient_is_the_interpolant_derivative():
    vol = _volume(2)
    rng = np.random.default_rng(3)
    idx = rng.uniform(0, 1, (500, 3)) * (np.array(GRID.shape) - 1)
    idx = idx[(np.abs(idx - np.round(idx)) > 1e-3).all(1)]  # away from cell faces (kinks)
    p = GRID.grid_to_world(idx)
    _, g = sample_trilinear(vol, GRID, p, gradient=True)
    e = 1e-6
    num = np.stack([(sample_trilinear_reference(vol, GRID, p + e * np.eye(3)[k])
                     - sample_trilinear_reference(vol, GRID, p - e * np.eye(3)[k])) / (2 * e) for k in range(3)], -1)
    np.testing.assert_allclose(g, num, atol=1e-3, rtol=1e-4)


def test_extrapolated_sdf_is_distance_like_outside():
    # SDF of a sphere sampled on a grid; far outside the grid the value grows with the distance
    g = Grid([-1, -1, -1], [1, 1, 1], 16)
    sdf = np.linalg.norm(g.points(np.float64), axis=-1) - 0.5
    far = np.array([[3.0, 0.0, 0.0], [0.0, -2.5, 0.0]])
    v, grad = sample_trilinear(sdf, g, far, gradient=True, outside="extrapolate")
    exact = np.linalg.norm(far, axis=1) - 0.5
    assert (v >= exact - 0.1).all() and (v <= exact + 0.15).all()
    np.testing.assert_allclose(grad / np.linalg.norm(grad, axis=1, keepdims=True), far / np.linalg.norm(far, axis=1, keepdims=True), atol=1e-6)
    with pytest.raises(VolumeError):
        sample_trilinear(sdf, g, far, outside="bogus")


def test_sample_features_equals_trilinear_grid_sample_axis_order():
    rng = np.random.default_rng(4)
    vol = rng.normal(size=(2, 3) + GRID.shape).astype(np.float32)
    p = rng.uniform(GRID.min - 0.2, GRID.max + 0.2, (2, 300, 3)).astype(np.float32)
    f = sample_features(torch.from_numpy(vol), GRID, torch.from_numpy(p))
    assert f.shape == (2, 300, 3)
    for b in range(2):
        for c in range(3):
            ref = sample_trilinear_reference(vol[b, c], GRID, p[b])
            np.testing.assert_allclose(f[b, :, c].numpy(), ref, atol=1e-5)
    # shared points [N, 3] broadcast over the batch
    assert sample_features(torch.from_numpy(vol), GRID, torch.from_numpy(p[0])).shape == (2, 300, 3)


def test_sample_features_is_differentiable():
    vol = torch.randn(1, 2, 4, 5, 6, dtype=torch.float64, requires_grad=True)
    idx = np.random.default_rng(5).uniform(0.1, 0.9, (7, 3)) * (np.array(GRID.shape) - 1)
    pts = torch.tensor(GRID.grid_to_world(idx), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v, q: sample_features(v, GRID, q), (vol, pts), eps=1e-6, atol=1e-5)


def test_gather_features_equals_sample_features_on_the_selected_volumes_values_and_gradients():
    rng = np.random.default_rng(7)
    pool = torch.from_numpy(rng.normal(size=(5, 3) + GRID.shape).astype(np.float32)).half()  # a float16 cache
    frames = torch.tensor([4, 0, 4, 2])
    # inside, outside (border clamp) and on the outermost voxel centres
    p = rng.uniform(GRID.min - 0.3, GRID.max + 0.3, (4, 200, 3))
    p[:, :8] = GRID.grid_to_world(rng.integers(0, 2, (4, 8, 3)) * (np.array(GRID.shape) - 1))
    pts = torch.tensor(p, dtype=torch.float32, requires_grad=True)
    got = gather_features(pool, frames, GRID, pts)
    ref = sample_features(pool[frames].float(), GRID, pts)
    assert got.shape == (4, 200, 3) and got.dtype == torch.float32
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)
    w = torch.from_numpy(rng.normal(size=(4, 200, 3)).astype(np.float32))
    g_got = torch.autograd.grad((got * w).sum(), pts)[0]
    g_ref = torch.autograd.grad((ref * w).sum(), pts)[0]
    # on the outermost voxel centres the border clamp has a kink; the two pick different one-sided
    # derivatives there, so gradients are compared off those points (values are compared everywhere)
    torch.testing.assert_close(g_got[:, 8:], g_ref[:, 8:], atol=1e-3, rtol=1e-4)
    # float64 gradcheck inside the grid (the weights are the only differentiable path)
    pool64 = pool.double()
    inner = torch.tensor(GRID.grid_to_world(rng.uniform(0.1, 0.9, (2, 7, 3)) * (np.array(GRID.shape) - 1)),
                         dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda q: gather_features(pool64, frames[:2], GRID, q), (inner,), eps=1e-6, atol=1e-5)
    with pytest.raises(VolumeError, match="frames"):
        gather_features(pool, frames[:3], GRID, pts)
    with pytest.raises(VolumeError, match="spatial shape"):
        gather_features(pool[..., :-1], frames, GRID, pts)


def test_distance_volume_matches_brute_force():
    rng = np.random.default_rng(6)
    g = Grid([-0.2, -0.1, -0.3], [0.2, 0.3, 0.1], (9, 10, 11))
    pts = rng.uniform(-0.25, 0.25, (300, 3))
    d = points_to_distance_volume(pts, g)
    ref = points_to_distance_volume_reference(pts, g)
    np.testing.assert_allclose(d, ref, atol=1e-6)
    dt = points_to_distance_volume(pts, g, truncation=0.05)
    np.testing.assert_allclose(dt, np.minimum(ref, 0.05), atol=1e-6)
    dr = points_to_distance_volume(pts, g, radius=0.01)
    np.testing.assert_allclose(dr, ref - 0.01, atol=1e-6)
    assert np.isinf(points_to_distance_volume(np.zeros((0, 3)), g)).all()


def test_distance_volume_64_cubed_is_fast():
    rng = np.random.default_rng(7)
    g = Grid([-0.2, 1.3, -0.2], [0.2, 1.8, 0.2], 64)
    pts = rng.normal([0, 1.55, 0], 0.08, (50_000, 3))
    points_to_distance_volume(pts[:100], g)  # warm-up
    t = time.perf_counter()
    d = points_to_distance_volume(pts, g, truncation=0.05)
    dt = time.perf_counter() - t
    assert d.shape == (64, 64, 64)
    assert dt < 3.0, f"64^3 distance volume took {dt:.2f} s"  # ~0.3 s on 2 idle cores


def test_mesh_sdf_volume_of_a_sphere():
    trimesh = pytest.importorskip("trimesh")
    pytest.importorskip("open3d")
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    g = Grid([-0.15, -0.15, -0.15], [0.15, 0.15, 0.15], 12)
    sdf = mesh_sdf_volume(m.vertices, m.faces, g)
    exact = np.linalg.norm(g.points(np.float64), axis=-1) - 0.1
    assert sdf.shape == g.shape and sdf.dtype == np.float32
    np.testing.assert_allclose(sdf, exact, atol=1e-3)  # faceting error of the icosphere
    assert (np.sign(sdf) == np.sign(exact)).mean() > 0.99
