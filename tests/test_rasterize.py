"""Differentiable Gaussian rasterizer: known answers, the 3DGS rules, reference vs fast, gradcheck."""
import math

import numpy as np
import pytest
import torch

from dgh_avatar import Camera, GaussianCloud
from dgh_avatar.render.rasterize import RenderOutput, rasterize, render_cloud
from dgh_avatar.render.reference import (ALPHA_MAX, ALPHA_MIN, EPS2D, composite_reference, gaussian_colors,
                                         project_gaussians)
from dgh_avatar.sh import C0


def axis_camera(W=33, H=33, f=40.0, cx=None, cy=None, near=0.01):
    """Camera at the origin looking down +z (viewmat = identity)."""
    K = torch.tensor([[f, 0, W / 2 if cx is None else cx], [0, f, H / 2 if cy is None else cy], [0, 0, 1.0]])
    return Camera(torch.eye(4), K, W, H, near=near)


def one_gaussian(pos, scale=0.1, opacity=0.8, color=(1.0, 0.5, 0.25), dtype=torch.float32):
    means = torch.tensor([pos], dtype=dtype)
    quats = torch.tensor([[1.0, 0, 0, 0]], dtype=dtype)
    scales = torch.full((1, 3), scale, dtype=dtype)
    op = torch.tensor([opacity], dtype=dtype)
    col = torch.tensor([color], dtype=dtype)
    return means, quats, scales, op, col


def random_scene(n=120, seed=0, degree=3, dtype=torch.float32, spread=0.4):
    g = torch.Generator().manual_seed(seed)
    means = (torch.randn(n, 3, generator=g) * spread).to(dtype)
    quats = torch.randn(n, 4, generator=g).to(dtype)
    scales = (torch.rand(n, 3, generator=g) * 0.06 + 0.005).to(dtype)
    op = torch.rand(n, generator=g).to(dtype)
    sh = (torch.randn(n, (degree + 1) ** 2, 3, generator=g) * 0.3).to(dtype)
    return means, quats, scales, op, sh


SCENE_CAM = Camera.look_at([0.3, 0.2, 3.0], [0, 0, 0], width=45, height=37, fov_y_deg=40)


# ---------------------------------------------------------------------- known answers
@pytest.mark.parametrize("backend", ["reference", "fast"])
def test_single_isotropic_gaussian_is_the_analytic_image(backend):
    cam = axis_camera()  # cx = 16.5: the centre of pixel 16
    z, s, o = 2.0, 0.3, 0.8  # sigma_px = sqrt((40 * 0.3 / 2)^2 + 0.3) ~ 6: the footprint touches every tile
    m, q, sc, op, col = one_gaussian((0.0, 0.0, z), s, o)
    out = rasterize(m, q, sc, op, colors=col, camera=cam, backend=backend, background=(0.0, 0.0, 1.0))
    var = (40 * s / z) ** 2 + EPS2D
    c = (torch.arange(33, dtype=torch.float64) + 0.5) - 16.5
    r2 = c[None, :] ** 2 + c[:, None] ** 2
    expect = o * torch.exp(-0.5 * r2 / var)
    expect = torch.where(expect >= ALPHA_MIN, expect, torch.zeros_like(expect)).float()
    assert out.alpha[16, 16].item() == pytest.approx(o, rel=1e-6)  # peak alpha = opacity
    assert torch.allclose(out.alpha, expect, atol=2e-6)
    a = out.alpha
    assert torch.allclose(a, a.flip(0), atol=1e-6) and torch.allclose(a, a.flip(1), atol=1e-6)
    assert torch.allclose(a, a.T, atol=1e-6)
    # colour over the background and the expected depth
    rgb = col[0] * a[..., None] + (1 - a[..., None]) * torch.tensor([0.0, 0.0, 1.0])
    assert torch.allclose(out.rgb, rgb, atol=1e-6)
    assert torch.allclose(out.depth[a > 0], torch.full_like(out.depth[a > 0], z), rtol=1e-4)
    assert (out.depth[a == 0] == 0).all()


@pytest.mark.parametrize("backend", ["reference", "fast"])
def test_off_centre_mean_lands_on_the_opencv_pixel(backend):
    cam = axis_camera(W=40, H=30, f=50.0)  # cx = 20, cy = 15
    z = 2.0
    # camera-space x = +0.41 (right), y = -0.22 (up): u = 50 * 0.41 / 2 + 20 = 30.25, v = 15 - 5.5 = 9.5
    m, q, sc, op, col = one_gaussian((0.41, -0.22, z), 0.02, 0.9)
    out = rasterize(m, q, sc, op, colors=col, camera=cam, backend=backend)
    iy, ix = np.unravel_index(int(out.alpha.argmax()), out.alpha.shape)
    assert (ix, iy) == (30, 9)  # floor(30.25), floor(9.5): pixel (i, j) spans [i, i + 1)
    proj = project_gaussians(m, q, sc, cam.viewmat, cam.K, 40, 30)
    assert torch.allclose(proj.means2d, torch.tensor([[30.25, 9.5]]), atol=1e-5)
    assert proj.depths.item() == pytest.approx(z)


def test_look_at_keeps_world_up_up_and_right_right():
    cam = Camera.look_at([0, 0, 3], [0, 0, 0], width=32, height=32, fov_y_deg=40)
    for pos, check in (((0.0, 0.5, 0.0), lambda ix, iy: iy < 16), ((0.5, 0.0, 0.0), lambda ix, iy: ix > 16)):
        # camera on +z looking at -z: right = forward x up = world +x
        m, q, sc, op, col = one_gaussian(pos, 0.03, 0.9)
        out = rasterize(m, q, sc, op, colors=col, camera=cam, backend="fast")
        iy, ix = np.unravel_index(int(out.alpha.argmax()), out.alpha.shape)
        assert check(ix, iy)


def test_projection_matches_the_ewa_formula():
    means, quats, scales, _, _ = random_scene(20, seed=3, dtype=torch.float64)
    cam = SCENE_CAM
    V, K = cam.viewmat.double(), cam.K.double()
    p = project_gaussians(means, quats, scales, V, K, cam.width, cam.height)
    from dgh_avatar.rotation import quat_to_matrix

    R = quat_to_matrix(quats)
    Sigma = R @ torch.diag_embed(scales**2) @ R.transpose(-1, -2)
    W = V[:3, :3]
    mc = means @ W.T + V[:3, 3]
    fx, fy = K[0, 0], K[1, 1]
    for i in range(20):
        x, y, zz = mc[i]
        lx = 1.3 * 0.5 * cam.width / fx
        ly = 1.3 * 0.5 * cam.height / fy
        xc = zz * torch.clamp(x / zz, -lx, lx)
        yc = zz * torch.clamp(y / zz, -ly, ly)
        J = torch.tensor([[fx / zz, 0, -fx * xc / zz**2], [0, fy / zz, -fy * yc / zz**2]], dtype=torch.float64)
        cov = J @ W @ Sigma[i] @ W.T @ J.T + EPS2D * torch.eye(2, dtype=torch.float64)
        assert torch.allclose(p.cov2d[i], cov, rtol=1e-9, atol=1e-12)
        conic = torch.linalg.inv(cov)
        assert torch.allclose(p.conics[i], torch.stack([conic[0, 0], conic[0, 1], conic[1, 1]]), rtol=1e-8)
        # gsplat's radius: 3 sigma of the larger eigenvalue, with sqrt(b^2 - det) floored at 0.1
        b, det = 0.5 * (cov[0, 0] + cov[1, 1]), torch.linalg.det(cov)
        r = math.ceil(3 * math.sqrt(b + math.sqrt(max(b * b - det, 0.01))))
        assert r >= math.ceil(3 * math.sqrt(torch.linalg.eigvalsh(cov).max()))
        assert p.radii[i].item() in (r, 0)


def test_frustum_clamp_of_the_jacobian():
    # Far outside the view, J is evaluated at x/z = 1.3 tan(fov_x / 2), not at the true x/z.
    cam = axis_camera(W=32, H=32, f=32.0)  # tan(fov_x / 2) = 0.5
    m = torch.tensor([[3.0, 0.0, 2.0]], dtype=torch.float64)  # x/z = 1.5 > 0.65
    q = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64)
    s = torch.tensor([[0.1, 0.1, 0.1]], dtype=torch.float64)
    p = project_gaussians(m, q, s, cam.viewmat.double(), cam.K.double(), 32, 32)
    xc = 2.0 * 0.65
    J = torch.tensor([[16.0, 0, -32.0 * xc / 4.0], [0, 16.0, 0.0]], dtype=torch.float64)
    expect = J @ (0.01 * torch.eye(3, dtype=torch.float64)) @ J.T + EPS2D * torch.eye(2, dtype=torch.float64)
    assert torch.allclose(p.cov2d[0], expect)


@pytest.mark.parametrize("backend", ["reference", "fast"])
def test_near_plane_culling(backend):
    cam = axis_camera(near=0.5)
    for z, visible in ((0.45, False), (-1.0, False), (0.55, True)):
        m, q, sc, op, col = one_gaussian((0.0, 0.0, z), 0.01, 0.8)
        out = rasterize(m, q, sc, op, colors=col, camera=cam, backend=backend)
        assert (out.alpha.max().item() > 0) == visible, z


@pytest.mark.parametrize("backend", ["reference", "fast"])
def test_alpha_clamp_and_the_1_over_255_skip(backend):
    cam = axis_camera()
    m, q, sc, op, col = one_gaussian((0.0, 0.0, 2.0), 0.3, 1.0)
    out = rasterize(m, q, sc, op, colors=col, camera=cam, backend=backend)
    assert out.alpha.max().item() == pytest.approx(ALPHA_MAX, rel=1e-6)  # opacity 1 -> 0.99
    # below 1/255 nothing is composited, anywhere
    m, q, sc, op, col = one_gaussian((0.0, 0.0, 2.0), 0.3, 0.9 / 255)
    out = rasterize(m, q, sc, op, colors=col, camera=cam, backend=backend)
    assert out.alpha.abs().max().item() == 0.0
    m, q, sc, op, col = one_gaussian((0.0, 0.0, 2.0), 0.3, 0.5)
    out = rasterize(m, q, sc, op, colors=col, camera=cam, backend=backend)
    nz = out.alpha[out.alpha > 0]
    assert nz.min().item() >= ALPHA_MIN * (1 - 1e-6)


@pytest.mark.parametrize("backend", ["reference", "fast"])
def test_early_stop_when_transmittance_would_fall_below_1e4(backend):
    cam = axis_camera()
    n = 4
    means = torch.tensor([[0.0, 0.0, 2.0 + 0.1 * i] for i in range(n)])
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1)
    scales = torch.full((n, 3), 0.3)
    op = torch.full((n,), 0.98)
    col = torch.eye(3)[[0, 1, 2, 0]] * torch.tensor([[1.0], [1.0], [1.0], [0.5]])
    out = rasterize(means, quats, scales, op, colors=col, camera=cam, backend=backend, background=(0.3, 0.3, 0.3))
    # centre pixel: T = 1 -> 0.02 -> 4e-4; the third would give 8e-6 < 1e-4, so it and the fourth are skipped
    T = 0.02 * 0.02
    expect = torch.tensor([0.98, 0.98 * 0.02, 0.0]) + T * 0.3
    assert torch.allclose(out.rgb[16, 16], expect, atol=1e-6)
    assert out.alpha[16, 16].item() == pytest.approx(1 - T, abs=1e-6)


@pytest.mark.parametrize("backend", ["reference", "fast"])
def test_two_gaussians_composite_in_depth_order(backend):
    cam = axis_camera()
    red, blue = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)
    for z_red, z_blue, winner in ((2.0, 3.0, 0), (3.0, 2.0, 2)):
        means = torch.tensor([[0.0, 0.0, z_red], [0.0, 0.0, z_blue]])
        quats = torch.tensor([[1.0, 0, 0, 0]] * 2)
        scales = torch.tensor([[0.3] * 3, [0.45] * 3])
        op = torch.tensor([0.9, 0.9])
        col = torch.tensor([red, blue])
        px = rasterize(means, quats, scales, op, colors=col, camera=cam, backend=backend).rgb[16, 16]
        assert px.argmax().item() == winner
        front = 0.9
        assert px[winner].item() == pytest.approx(front, abs=1e-5)
        assert px[2 - winner].item() == pytest.approx(0.9 * 0.1, abs=1e-5)


@pytest.mark.parametrize("backend", ["reference", "fast"])
def test_empty_scene_is_the_background(backend):
    cam = axis_camera(W=20, H=12)
    z = torch.zeros(0, 3)
    out = rasterize(z, torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), colors=torch.zeros(0, 3), camera=cam,
                    backend=backend, background=(0.1, 0.2, 0.3))
    assert out.rgb.shape == (12, 20, 3)
    assert torch.allclose(out.rgb, torch.tensor([0.1, 0.2, 0.3]).expand(12, 20, 3))
    assert (out.alpha == 0).all() and (out.depth == 0).all()
    # everything behind the camera: the same
    means, quats, scales, op, sh = random_scene(30)
    out = rasterize(means + torch.tensor([0, 0, 10.0]), quats, scales, op, sh=sh, camera=SCENE_CAM, backend=backend)
    assert (out.alpha == 0).all()


def test_sh_colour_uses_the_view_direction_and_the_offset():
    means, quats, scales, op, sh = random_scene(50, seed=4, degree=3, dtype=torch.float64)
    campos = SCENE_CAM.position.double()
    rgb = gaussian_colors(means, campos, sh)
    from dgh_avatar.sh import sh_to_rgb

    d = torch.nn.functional.normalize(means - campos, dim=-1)
    assert torch.allclose(rgb, sh_to_rgb(sh, d))
    # DC only: colour = C0 * sh0 + 0.5, clamped at 0
    rgb0 = gaussian_colors(means, campos, sh, sh_degree=0)
    assert torch.allclose(rgb0, torch.clamp_min(C0 * sh[:, 0] + 0.5, 0))


# ---------------------------------------------------------------------- reference vs fast
def _loss(o: RenderOutput, seed=1):
    g = torch.Generator().manual_seed(seed)
    w = torch.rand(o.rgb.shape, generator=g, dtype=o.rgb.dtype)
    loss = (o.rgb * w).sum() + 0.1 * o.depth.sum() + (o.alpha**2).sum()
    if o.label is not None:
        loss = loss + (o.label * torch.arange(1, o.label.shape[-1] + 1, dtype=o.rgb.dtype)).sum()
    return loss


def _both(params, sh_key, dtype, labels=None, **kw):
    res = {}
    for b in ("reference", "fast"):
        ps = [p.detach().clone().to(dtype).requires_grad_() for p in params]
        o = rasterize(*ps[:4], **{sh_key: ps[4]}, camera=SCENE_CAM, backend=b, labels=labels,
                      background=(0.2, 0.3, 0.4), **kw)
        _loss(o).backward()
        res[b] = (o, [p.grad for p in ps])
    return res


@pytest.mark.parametrize("seed,dtype", [(0, torch.float32), (1, torch.float32), (2, torch.float64)])
def test_fast_matches_reference_values_and_gradients(seed, dtype):
    scene = random_scene(250, seed=seed, degree=3)
    res = _both(scene, "sh", dtype, labels=torch.arange(250) % 3)
    (o1, g1), (o2, g2) = res["reference"], res["fast"]
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    for a, b in zip(o1, o2):
        assert torch.allclose(a, b, rtol=tol, atol=tol * max(1.0, a.abs().max().item()))
    for name, a, b in zip(("means", "quats", "scales", "opacities", "sh"), g1, g2):
        assert torch.isfinite(b).all(), name
        assert torch.allclose(a, b, rtol=tol, atol=tol * a.abs().max().item()), name
        assert a.abs().max() > 0, name


def test_fast_matches_reference_with_direct_colours_and_overlap():
    # dense overlap: many pixels stop early and many alphas clamp
    means, quats, scales, op, _ = random_scene(200, seed=5, spread=0.15)
    op = 0.5 + 0.5 * op
    col = torch.rand(200, 3, generator=torch.Generator().manual_seed(9))
    res = _both((means, quats, scales * 2, op, col), "colors", torch.float64)
    (o1, g1), (o2, g2) = res["reference"], res["fast"]
    assert (o1.alpha > 1 - 2e-4).any()  # early stop happened
    for a, b in zip(o1[:3], o2[:3]):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-9)
    for a, b in zip(g1, g2):
        assert torch.allclose(a, b, rtol=1e-8, atol=1e-8 * a.abs().max().item())


@pytest.mark.parametrize("dtype,tile", [(torch.float64, 16), (torch.float32, 16), (torch.float64, 8)])
def test_fast_matches_reference_on_thin_hair_gaussians(dtype, tile):
    # long thin footprints: the fast kernel only visits each Gaussian's pixel box, which must
    # never drop a pixel the all-pairs reference keeps
    from dgh_avatar.strand_gaussians import strands_to_gaussians

    g = torch.Generator().manual_seed(14)
    roots = torch.randn(12, 3, generator=g) * 0.1
    steps = torch.randn(12, 1, 3, generator=g) * 0.02 + torch.tensor([0.0, -0.02, 0.0])
    pts = roots[:, None] + torch.arange(24.0)[None, :, None] * steps
    cloud = strands_to_gaussians(pts, radius=3e-4, sh_degree=1)
    cam = Camera.look_at([0.0, -0.2, 1.2], [0.0, -0.2, 0.0], width=64, height=56, fov_y_deg=40)
    res = {}
    for b in ("reference", "fast"):
        ps = [t.detach().clone().to(dtype).requires_grad_() for t in
              (cloud.means, cloud.quats, cloud.scales(), cloud.opacities(), cloud.sh)]
        o = rasterize(*ps[:4], sh=ps[4], camera=cam, backend=b, tile_size=tile)
        _loss(o).backward()
        res[b] = (o, [p.grad for p in ps])
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    assert res["fast"][0].alpha.max() > 0.5
    for a, b in zip(res["reference"][0][:3], res["fast"][0][:3]):
        assert torch.allclose(a, b, rtol=tol, atol=tol * max(1.0, a.abs().max().item()))
    for a, b in zip(res["reference"][1], res["fast"][1]):
        assert torch.allclose(a, b, rtol=tol, atol=tol * a.abs().max().item())


@pytest.mark.parametrize("backend", ["reference", "fast"])
def test_gradcheck_float64_tiny_scene(backend):
    g = torch.Generator().manual_seed(11)
    n = 3
    means = (torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.25)
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    scales = torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.1 + 0.08
    op = torch.rand(n, generator=g, dtype=torch.float64) * 0.6 + 0.2
    sh = torch.randn(n, 4, 3, generator=g, dtype=torch.float64) * 0.2
    cam = Camera.look_at([0.1, 0.1, 2.0], [0, 0, 0], width=8, height=8, fov_y_deg=40)
    w_rgb = torch.rand(4, 8, 8, 3, generator=g, dtype=torch.float64)
    w_px = torch.rand(4, 8, 8, generator=g, dtype=torch.float64)

    def f(m, q, s, o, c):
        # a few random projections of every output keep the number of backward passes small
        out = rasterize(m, q, s, o, sh=c, camera=cam, backend=backend, background=(0.3, 0.1, 0.2))
        return ((out.rgb * w_rgb).sum((1, 2, 3)), (out.alpha * w_px).sum((1, 2)), (out.depth * w_px).sum((1, 2)))

    inputs = tuple(t.requires_grad_() for t in (means, quats, scales, op, sh))
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


# ---------------------------------------------------------------------- labels, batches, clouds
@pytest.mark.parametrize("backend", ["reference", "fast"])
def test_label_channel_is_the_composited_weight(backend):
    means, quats, scales, op, sh = random_scene(150, seed=6)
    hair = torch.arange(150) % 2 == 0
    out = rasterize(means, quats, scales, op, sh=sh, camera=SCENE_CAM, backend=backend, labels=hair)
    assert out.label.shape == (37, 45, 1)
    assert (out.label >= -1e-7).all() and (out.label <= out.alpha[..., None] + 1e-6).all()
    out_all = rasterize(means, quats, scales, op, sh=sh, camera=SCENE_CAM, backend=backend,
                        labels=torch.ones(150, dtype=torch.bool))
    assert torch.allclose(out_all.label[..., 0], out_all.alpha, atol=1e-6)
    ids = rasterize(means, quats, scales, op, sh=sh, camera=SCENE_CAM, backend=backend, labels=hair.long())
    assert ids.label.shape[-1] == 2
    assert torch.allclose(ids.label.sum(-1), ids.alpha, atol=1e-6)
    assert torch.allclose(ids.label[..., 1], out.label[..., 0], atol=1e-6)


def test_batch_of_cameras_stacks_single_renders():
    means, quats, scales, op, sh = random_scene(80, seed=7)
    cams = [SCENE_CAM, Camera.look_at([2.0, 0.5, 2.0], [0, 0, 0], width=45, height=37)]
    out = rasterize(means, quats, scales, op, sh=sh, camera=cams, backend="fast")
    assert out.rgb.shape == (2, 37, 45, 3) and out.alpha.shape == (2, 37, 45) and out.depth.shape == (2, 37, 45)
    for i, c in enumerate(cams):
        single = rasterize(means, quats, scales, op, sh=sh, camera=c, backend="fast")
        assert torch.equal(single.rgb, out.rgb[i])


def test_render_cloud_matches_raw_tensors_and_reads_layer_labels():
    means, quats, scales, op, sh = random_scene(60, seed=8, degree=1)
    cloud = GaussianCloud(means, quats, torch.log(scales), torch.logit(op.clamp(1e-4, 1 - 1e-4)), sh,
                          {"layer": (np.arange(60) % 2).astype(np.int32)})
    a = render_cloud(cloud, SCENE_CAM, labels="layer")
    b = rasterize(cloud.means, cloud.quats, cloud.scales(), cloud.opacities(), sh=cloud.sh, camera=SCENE_CAM,
                  labels=torch.as_tensor(cloud.extras["layer"]).long())
    assert torch.allclose(a.rgb, b.rgb) and torch.allclose(a.label, b.label)
    c = rasterize(cloud, camera=SCENE_CAM)  # a cloud as the first argument
    assert torch.allclose(a.rgb, c.rgb)


def test_depth_modes():
    means, quats, scales, op, sh = random_scene(60, seed=10)
    e = rasterize(means, quats, scales, op, sh=sh, camera=SCENE_CAM, depth_mode="expected")
    acc = rasterize(means, quats, scales, op, sh=sh, camera=SCENE_CAM, depth_mode="accumulated")
    m = e.alpha > 1e-3
    assert torch.allclose(e.depth[m] * e.alpha[m], acc.depth[m], rtol=1e-5)
    assert rasterize(means, quats, scales, op, sh=sh, camera=SCENE_CAM, return_depth=False).depth is None


def test_input_errors_are_clear():
    means, quats, scales, op, sh = random_scene(10)
    with pytest.raises(ValueError, match="quats"):
        rasterize(means, quats[:, :3], scales, op, sh=sh, camera=SCENE_CAM)
    with pytest.raises(ValueError, match="exactly one"):
        rasterize(means, quats, scales, op, camera=SCENE_CAM)
    with pytest.raises(ValueError, match="backend"):
        rasterize(means, quats, scales, op, sh=sh, camera=SCENE_CAM, backend="cuda")
    with pytest.raises(ValueError, match="labels"):
        rasterize(means, quats, scales, op, sh=sh, camera=SCENE_CAM, labels=torch.ones(3))


def test_gsplat_backend_without_cuda_says_so():
    if torch.cuda.is_available():
        pytest.skip("CUDA present")
    from dgh_avatar.render.gsplat_backend import GsplatUnavailable

    means, quats, scales, op, sh = random_scene(10)
    with pytest.raises(GsplatUnavailable, match="CUDA"):
        rasterize(means, quats, scales, op, sh=sh, camera=SCENE_CAM, backend="gsplat")


def _gsplat_torch_impl():
    """gsplat's pure-PyTorch reference (``gsplat/cuda/_torch_impl.py``), loaded from its file.

    The module is executed on its own, without running ``gsplat/__init__.py``, so nothing can reach
    ``gsplat.cuda._backend`` (which JIT-compiles the CUDA extension and needs nvcc). The file itself
    imports only torch and typing_extensions. Tested against gsplat 1.5.3 (``pip install --no-deps
    gsplat==1.5.3 jaxtyping rich``; the deps are only needed to import the full package).
    """
    import importlib.util
    import os

    try:
        spec = importlib.util.find_spec("gsplat")  # finds the package without importing it
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("gsplat is not installed (pip install --no-deps gsplat==1.5.3): no torch_impl to compare with")
    path = os.path.join(list(spec.submodule_search_locations)[0], "cuda", "_torch_impl.py")
    if not os.path.exists(path):
        pytest.skip(f"this gsplat has no {path}")
    mspec = importlib.util.spec_from_file_location("_gsplat_torch_impl_for_tests", path)
    impl = importlib.util.module_from_spec(mspec)
    try:
        mspec.loader.exec_module(impl)
    except Exception as e:  # pragma: no cover - depends on the installed gsplat
        pytest.skip(f"gsplat's _torch_impl.py does not import on its own: {e!r}")
    for name in ("_quat_scale_to_covar_preci", "_fully_fused_projection", "_spherical_harmonics"):
        if not hasattr(impl, name):
            pytest.skip(f"this gsplat's _torch_impl has no {name}")
    return impl


def _gsplat_scene(seed, n=300, dtype=torch.float64):
    """A few hundred Gaussians, some behind the camera / before the near plane / far outside the view
    (to exercise culling and the frustum clamp of J), seen by a random OpenCV camera with an
    off-centre principal point and fx != fy."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.5
    means[: n // 10] *= 6.0  # ~10% far out: off-screen and behind the camera
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    scales = torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.08 + 0.003
    sh = torch.randn(n, 16, 3, generator=g, dtype=torch.float64) * 0.3
    az, el = (torch.rand(2, generator=g, dtype=torch.float64) * torch.tensor([360.0, 60.0]) - torch.tensor([0, 30.0]))
    W, H = 64 + int(torch.randint(0, 40, (1,), generator=g)), 48 + int(torch.randint(0, 40, (1,), generator=g))
    cam = Camera.orbit([0.0, 0.0, 0.0], 3.0, float(az), float(el), width=W, height=H, fov_y_deg=45.0, near=0.3)
    V = cam.viewmat.double()
    K = torch.tensor([[0.9 * H, 0, 0.45 * W], [0, 1.1 * H, 0.55 * H], [0, 0, 1]], dtype=torch.float64)
    return means.to(dtype), quats.to(dtype), scales.to(dtype), sh.to(dtype), V.to(dtype), K.to(dtype), W, H, cam.near


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("backend", ["reference", "fast"])
@pytest.mark.parametrize("seed", [21, 22, 23])
def test_projection_agrees_with_gsplat_torch_impl(seed, backend, dtype):
    """means2d, conics, depths and culling agree with gsplat's ``_fully_fused_projection``.

    Where the conventions coincide (all of them but the radius): same OpenCV camera, same EWA J with
    x/z, y/z clamped to 1.3x the half field of view, same eps2d = 0.3 added to cov2d, same 1e-10
    clamp of det before the conic, same near/far depth test (strict >), depths = camera z.

    Known difference, not compared value-for-value: the screen radius. We keep the original 3DGS
    rule, one radius ceil(3 sqrt(lambda_max(cov2d))) with sqrt(b^2 - det) floored at 0.1; gsplat 1.5
    returns per-axis radii [N, 2] = ceil(3.33 sqrt(cov2d_xx)), ceil(3.33 sqrt(cov2d_yy)). So the
    off-screen cull (mean +- radius against the image) may differ for Gaussians at the border; the
    test requires the same depth culling exactly and the same screen culling for nearly all.
    gsplat also leaves means2d/conics of Gaussians at z <= 0 as whatever K x / z gives (ours uses z = 1
    there to keep gradients finite), so those are compared only where the depth test passes.
    """
    impl = _gsplat_torch_impl()
    means, quats, scales, _, V, K, W, H, near = _gsplat_scene(seed, dtype=dtype)
    covars, _ = impl._quat_scale_to_covar_preci(quats, scales, compute_preci=False)
    radii, m2d, depths, conics, _ = impl._fully_fused_projection(means, covars, V[None], K[None], W, H,
                                                                  eps2d=EPS2D, near_plane=near, far_plane=1e10)
    radii, m2d, depths, conics = radii[0], m2d[0], depths[0], conics[0]
    if backend == "fast":
        from dgh_avatar.render.fast import project_fast as project
    else:
        project = project_gaussians
    p = project(means, quats, scales, V, K, W, H, near=near, far=1e10, eps2d=EPS2D)
    assert p.means2d.dtype == dtype

    tol = dict(rtol=1e-9, atol=1e-9) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-5)
    assert torch.allclose(p.depths, depths, **tol)
    in_depth = depths > near
    assert (~in_depth).sum() > 0 and in_depth.sum() > 200  # the scene exercises the near-plane cull
    # outside the view (|x/z| beyond the 1.3x clamp) but in depth: exercises the clamp of J
    fx, cx = K[0, 0], K[0, 2]
    u = (means @ V[:3, :3].T + V[:3, 3])
    assert ((u[:, 0] / u[:, 2] > (W - cx) / fx + 0.3 * 0.5 * W / fx) & in_depth).any() or \
        ((u[:, 0] / u[:, 2] < -(cx / fx + 0.3 * 0.5 * W / fx)) & in_depth).any()
    assert torch.allclose(p.means2d[in_depth], m2d[in_depth], **tol)
    # conics can be large for thin Gaussians: compare relative to each conic's size
    scale = conics[in_depth].abs().amax(-1, keepdim=True)
    assert torch.allclose(p.conics[in_depth] / scale, conics[in_depth] / scale, **tol)

    ours, theirs = p.radii > 0, (radii > 0).any(-1)
    assert not ours[~in_depth].any() and not theirs[~in_depth].any()  # the same depth culling, exactly
    disagree = (ours != theirs).sum().item()
    assert disagree <= max(2, 0.03 * ours.sum().item()), disagree  # only border cases of the radius rule
    # our radius is the 3DGS rule on the same cov2d (recovered from gsplat's conic)
    c = conics[ours & theirs].double()
    det = c[:, 0] * c[:, 2] - c[:, 1] ** 2
    a, cc = c[:, 2] / det, c[:, 0] / det  # cov2d_xx, cov2d_yy
    dd = 1.0 / det  # det(cov2d)
    half = 0.5 * (a + cc)
    r = torch.ceil(3.0 * torch.sqrt(half + torch.sqrt(torch.clamp_min(half * half - dd, 0.01))))
    close = (r - p.radii[ours & theirs].double()).abs() <= (0 if dtype == torch.float64 else 1)
    assert close.all()
    r_gs = torch.ceil(3.33 * torch.sqrt(torch.stack([a, cc], -1)))
    assert ((r_gs - radii[ours & theirs].double()).abs() <= (0 if dtype == torch.float64 else 1)).all()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_sh_colours_agree_with_gsplat_torch_impl(degree, dtype):
    """``gaussian_colors`` = gsplat's ``rasterization`` colour rule, ``max(SH(dir) + 0.5, 0)`` with
    ``_spherical_harmonics(degree, means - campos, sh)`` (gsplat normalises dirs itself), using the
    first (degree + 1)^2 of 16 coefficients. Same real-SH sign convention (the 3DGS one)."""
    impl = _gsplat_torch_impl()
    means, _, _, sh, V, _, _, _, _ = _gsplat_scene(31 + degree, dtype=dtype)
    campos = torch.linalg.inv(V)[:3, 3]  # gsplat: torch.inverse(viewmats)[..., :3, 3]
    theirs = torch.clamp_min(impl._spherical_harmonics(degree, means - campos, sh) + 0.5, 0.0)
    ours = gaussian_colors(means, campos, sh, sh_degree=degree)
    tol = dict(rtol=1e-12, atol=1e-12) if dtype == torch.float64 else dict(rtol=1e-5, atol=2e-6)
    assert ours.dtype == dtype and torch.allclose(ours, theirs, **tol)
    # the full stored degree by default, and gsplat's basis itself (no +0.5, no clamp)
    if degree == 3:
        assert torch.allclose(gaussian_colors(means, campos, sh), theirs, **tol)
        from dgh_avatar.sh import sh_basis

        dirs = torch.nn.functional.normalize(means - campos, dim=-1)
        assert torch.allclose(sh_basis(dirs, 3), impl._eval_sh_bases_fast(16, dirs), **tol)


# ---------------------------------------------------------------------- CLI
def test_render_cli_writes_png_and_json(tmp_path):
    import argparse
    import json

    from dgh_avatar.adapters.ply import write_ply
    from dgh_avatar.commands.render import register

    means, quats, scales, op, sh = random_scene(200, seed=13, degree=1)
    cloud = GaussianCloud(means, quats, torch.log(scales), torch.logit(op.clamp(1e-4, 1 - 1e-4)), sh)
    write_ply(tmp_path / "a.ply", cloud)
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["render", str(tmp_path / "a.ply"), "--out", str(tmp_path / "a.png"), "--resolution", "48",
                              "--json", str(tmp_path / "r.json")])
    assert args.func(args) == 0
    from PIL import Image

    img = np.asarray(Image.open(tmp_path / "a.png"))
    assert img.shape == (48, 48, 3) and img.std() > 0
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["frames"] == 1 and rep["backend"] == "fast"
    args = parser.parse_args(["render", str(tmp_path / "a.ply"), "--out", str(tmp_path / "orbit"), "--orbit", "3",
                              "--resolution", "32", "24"])
    assert args.func(args) == 0
    assert len(list((tmp_path / "orbit").glob("*.png"))) == 3


def test_render_cli_sequence_folder_to_video(tmp_path):
    import argparse
    import json

    pytest.importorskip("imageio_ffmpeg")
    from dgh_avatar.adapters.ply import write_ply
    from dgh_avatar.commands.render import register

    seq = tmp_path / "seq"
    seq.mkdir()
    names = []
    for i in range(3):
        means, quats, scales, op, sh = random_scene(100, seed=20 + i, degree=0)
        cloud = GaussianCloud(means, quats, torch.log(scales), torch.logit(op.clamp(1e-4, 1 - 1e-4)), sh)
        write_ply(seq / f"frame_{i:05d}.ply", cloud)
        names.append(f"frame_{i:05d}.ply")
    (seq / "manifest.json").write_text(json.dumps({"frames": names, "fps": 10}))
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["render", str(seq), "--out", str(tmp_path / "v.mp4"), "--resolution", "32",
                              "--turn", "90", "--json", str(tmp_path / "r.json")])
    assert args.func(args) == 0
    assert (tmp_path / "v.mp4").stat().st_size > 0
    assert json.loads((tmp_path / "r.json").read_text())["frames"] == 3

