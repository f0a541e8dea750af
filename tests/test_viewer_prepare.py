"""The viewer's fused numba prepare (dgh_avatar.viewer.gl_prepare) against the torch reference it replaces.

Per Gaussian, the same culling and the same numbers as render.reference.project_gaussians +
gaussian_colors (float64 inside vs float32 tensors: relative 1e-4); the same back-to-front order as
a stable ascending argsort reversed (hand-made ties); and GL images rendered through both agree.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dgh_avatar import Camera, GaussianCloud
from dgh_avatar.render.reference import gaussian_colors, project_gaussians
from dgh_avatar.viewer.gl_prepare import depth_order, prepare_rows
from test_viewer_gl import gl  # noqa: F401  (the headless renderer fixture; skips without EGL)


def random_cloud(n=3000, degree=3, seed=0) -> GaussianCloud:
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * torch.tensor([0.4, 0.4, 0.4]) + torch.tensor([0.0, 1.5, 0.0])
    means[:20, 2] = 5.0  # behind the camera (it sits at z = 2 looking down -z)
    means[20:40, 0] = 50.0  # far off-screen
    log_scales = torch.randn(n, 3, generator=g) * 0.7 - 4.0
    quats = torch.randn(n, 4, generator=g) * 2.0  # any norm
    sh = torch.randn(n, (degree + 1) ** 2, 3, generator=g) * 0.3
    return GaussianCloud(means, quats, log_scales, torch.randn(n, generator=g), sh)


def camera(W=160, H=120) -> Camera:
    return Camera.look_at([0.3, 1.7, 2.0], [0.0, 1.5, 0.0], width=W, height=H, fov_y_deg=45)


def reference_rows(cloud, cam, degree=None):
    proj = project_gaussians(cloud.means, cloud.quats, cloud.scales(), cam.viewmat.float(), cam.K.float(),
                             cam.width, cam.height, cam.near, cam.far)
    keep = (proj.radii > 0).numpy()
    V = cam.viewmat.float()
    rgb = gaussian_colors(cloud.means, -V[:3, :3].T @ V[:3, 3], cloud.sh, None, degree)
    rows = torch.cat([proj.means2d, proj.conics, rgb, cloud.opacities()[:, None], proj.radii[:, None].float()], 1)
    return rows.numpy(), proj.depths.numpy(), keep


@pytest.mark.parametrize("degree,use", [(3, None), (3, 1), (0, None)])
def test_rows_match_the_torch_reference(degree, use):
    cloud, cam = random_cloud(degree=degree), camera()
    ref, depth, keep = reference_rows(cloud, cam, use)
    got = prepare_rows(cloud, cam, use)
    assert 100 < keep.sum() < len(cloud) - 40  # some culled, most kept
    assert got.shape == (int(keep.sum()), 10)
    want = ref[depth_order(depth[keep].astype(np.float32), np.flatnonzero(keep))]
    # the same Gaussians in the same order: match the rows one to one
    assert np.allclose(got[:, :2], want[:, :2], rtol=1e-4, atol=1e-3)
    assert np.allclose(got[:, 2:5], want[:, 2:5], rtol=2e-4, atol=1e-6)
    assert np.allclose(got[:, 5:9], want[:, 5:9], atol=1e-5)
    assert np.mean(got[:, 9] == want[:, 9]) > 0.999 and np.abs(got[:, 9] - want[:, 9]).max() <= 1


def test_colors_replace_sh():
    cloud, cam = random_cloud(300), camera()
    cols = np.tile(np.float32([0.1, 0.2, 0.3]), (300, 1))
    rows = prepare_rows(cloud, cam, None, cols)
    assert len(rows) and np.allclose(rows[:, 5:8], [0.1, 0.2, 0.3])


def test_depth_order_is_a_reversed_stable_sort():
    d = np.float32([0.5, 0.2, 0.5, 0.9, 0.2, -0.1, 0.5])
    idx = np.arange(7) * 10
    assert depth_order(d, idx).tolist() == [30, 60, 20, 0, 40, 10, 50]
    rng = np.random.default_rng(1)
    r = rng.integers(0, 50, 5000).astype(np.float32) * 0.01  # many ties
    ix = np.sort(rng.choice(100000, 5000, replace=False))
    assert np.array_equal(depth_order(r, ix), ix[np.argsort(r, kind="stable")[::-1]])


def test_depth_order_any_index_order_and_signs():
    # the radix path (ascending index) and the uint64-key path (any index) give the same contract
    rng = np.random.default_rng(2)
    d = (rng.integers(-30, 30, 4000) * 0.05).astype(np.float32)  # negative depths too, many ties
    for ix in (np.arange(4000) * 3, rng.permutation(4000), np.arange(4000)[::-1].copy()):
        want = sorted(zip(d.tolist(), ix.tolist()), reverse=True)  # descending depth, ties descending index
        assert depth_order(d, ix).tolist() == [i for _, i in want]
    assert depth_order(np.float32([1.0]), np.array([7])).tolist() == [7]
    assert depth_order(np.zeros(0, np.float32), np.zeros(0, np.int64)).tolist() == []


def test_finite_bounds_skip_nonfinite_rows():
    from dgh_avatar.viewer.gl_prepare import finite_bounds

    m = np.array([[1.0, -2.0, 3.0], [np.nan, 100.0, 0.0], [-1.0, 5.0, np.inf], [0.5, 4.0, -7.0]], np.float32)
    lo, hi = finite_bounds(m)
    np.testing.assert_array_equal(lo, [0.5, -2.0, -7.0])
    np.testing.assert_array_equal(hi, [1.0, 4.0, 3.0])
    assert finite_bounds(m[1:3]) is None
    assert finite_bounds(np.zeros((0, 3), np.float32)) is None


def test_gl_images_agree_between_prepare_backends(gl):
    cloud, cam = random_cloud(2000), camera()
    try:
        gl.prepare_backend = "torch"
        a = gl.render(cloud, cam, background=(0.2, 0.2, 0.2)).astype(int)
        gl.prepare_backend = "numba"
        b = gl.render(cloud, cam, background=(0.2, 0.2, 0.2)).astype(int)
    finally:
        gl.prepare_backend = "numba"
    assert np.abs(a - b).max() <= 2 and np.abs(a - b).mean() < 0.05
    from dgh_avatar.viewer.gl import GLSplatRenderer

    with pytest.raises(ValueError, match="prepare_backend"):
        GLSplatRenderer(ctx=object(), prepare_backend="cuda")
