"""Headless GL splatting (EGL): pixel placement, orientation, agreement with the software rasterizer."""
import numpy as np
import pytest
import torch

from dgh_avatar import Camera, GaussianCloud
from dgh_avatar.render.rasterize import render_cloud, to_uint8


@pytest.fixture(scope="module")
def gl():
    # Only the EGL context may be missing (no moderngl, no libEGL, no GL 3.3 driver): that skips.
    # Everything after it (shaders, buffers) must work, so it is built outside the try.
    try:
        from dgh_avatar.viewer.gl import create_headless_context

        ctx = create_headless_context()
    except Exception as e:
        msg = f"headless EGL context could not be created ({type(e).__name__}: {e})"
        print(msg)
        pytest.skip(msg)
    from dgh_avatar.viewer.gl import GLSplatRenderer

    r = GLSplatRenderer(ctx=ctx)
    yield r
    r.release()
    ctx.release()


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(1.0 / mse)


def axis_camera(W=40, H=30, f=40.0, cx=None, cy=None):
    K = torch.tensor([[f, 0, W / 2 if cx is None else cx], [0, f, H / 2 if cy is None else cy], [0, 0, 1.0]])
    return Camera(torch.eye(4), K, W, H)


def point_cloud(means, scale=0.02, opacity=0.9, colors=None):
    means = torch.as_tensor(means, dtype=torch.float32)
    n = means.shape[0]
    colors = torch.tensor([[1.0, 0.5, 0.25]] * n) if colors is None else torch.as_tensor(colors, dtype=torch.float32)
    return GaussianCloud.from_activated(means, torch.tensor([[1.0, 0, 0, 0]] * n), torch.full((n, 3), scale),
                                        torch.full((n,), opacity), colors=colors)


def random_cloud(n=2000, seed=0, degree=3):
    g = torch.Generator().manual_seed(seed)
    return GaussianCloud.from_activated(torch.randn(n, 3, generator=g) * 0.4, torch.randn(n, 4, generator=g),
                                        torch.rand(n, 3, generator=g) * 0.05 + 0.005, torch.rand(n, generator=g),
                                        sh=torch.randn(n, (degree + 1) ** 2, 3, generator=g) * 0.3)


BG = (0.1, 0.2, 0.3)


def test_info_names_the_gl_renderer(gl):
    info = gl.info()
    print("GL:", info)
    assert info["renderer"] and info["version"]


def test_single_gaussian_lands_at_the_same_pixel(gl):
    # off-centre principal point; mean projects to the centre of pixel (i, j) = (27, 7): upper right
    cam = axis_camera(cx=13.5, cy=11.5)
    z = 2.0
    x, y = (27.5 - 13.5) * z / 40.0, (7.5 - 11.5) * z / 40.0
    cloud = point_cloud([[x, y, z]])
    rgb, alpha = gl.render_float(cloud, cam, background=BG)
    sw = render_cloud(cloud, cam, background=BG, backend="fast")
    assert rgb.shape == (30, 40, 3) and alpha.shape == (30, 40)
    assert np.unravel_index(np.argmax(alpha), alpha.shape) == (7, 27)
    assert np.unravel_index(np.argmax(sw.alpha.numpy()), alpha.shape) == (7, 27)
    assert alpha[7, 27] == pytest.approx(0.9, rel=1e-5)
    np.testing.assert_allclose(alpha, sw.alpha.numpy(), atol=1e-5)
    np.testing.assert_allclose(rgb, sw.rgb.numpy(), atol=1e-5)


def test_orientation_matches_the_software_rasterizer(gl):
    # three small Gaussians of different colours at distinct corners: any flip of x or y would show
    cam = Camera.look_at([0, 0, 3], [0, 0, 0], width=48, height=32, fov_y_deg=40)
    cloud = point_cloud([[-0.5, 0.3, 0], [0.6, 0.3, 0], [0.4, -0.35, 0]], scale=0.03,
                        colors=[[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    img = gl.render(cloud, cam, background=(0, 0, 0))
    ref = to_uint8(render_cloud(cloud, cam, background=(0, 0, 0), backend="fast").rgb)
    assert img.dtype == np.uint8 and img.shape == (32, 48, 3)
    for ch in range(3):
        assert np.unravel_index(np.argmax(img[..., ch]), img.shape[:2]) == \
            np.unravel_index(np.argmax(ref[..., ch]), ref.shape[:2])
    # world up is image up: the red one (y = +0.3, x < 0) is in the upper-left quadrant
    r, c = np.unravel_index(np.argmax(img[..., 0]), img.shape[:2])
    assert r < 16 and c < 24
    assert np.abs(img.astype(int) - ref.astype(int)).max() <= 1


def test_random_scene_agrees_with_software(gl):
    cloud = random_cloud(2000)
    cam = Camera.look_at([0.3, 0.2, 3.0], [0, 0, 0], width=128, height=128, fov_y_deg=40)
    rgb, alpha = gl.render_float(cloud, cam, background=BG)
    sw = render_cloud(cloud, cam, background=BG, backend="fast")
    p = psnr(np.clip(rgb, 0, 1), sw.rgb.clamp(0, 1).numpy())
    print(f"random 2000 Gaussians, SH degree 3, 128x128: PSNR {p:.2f} dB")
    assert p >= 30.0
    assert np.abs(alpha - sw.alpha.numpy()).mean() < 1e-3
    p8 = psnr(gl.render(cloud, cam, background=BG) / 255.0, to_uint8(sw.rgb) / 255.0)
    assert p8 >= 30.0


def test_toy_avatar_with_hair_agrees_with_software(gl):
    from dgh_avatar.strand_gaussians import groom_to_gaussians
    from dgh_avatar.toy import make_groom, toy_body_gaussians

    body = toy_body_gaussians(count=5000)
    hair = groom_to_gaussians(make_groom("straight", num_strands=200))
    scene = GaussianCloud.concat([body, hair])
    lo, hi = scene.means.min(0).values, scene.means.max(0).values
    target = ((lo + hi) / 2).tolist()
    radius = 1.2 * float((hi - lo).norm())
    for az in (0.0, 135.0):
        cam = Camera.orbit(target, radius, az, 10.0, width=128, height=128, fov_y_deg=40)
        for name, cloud in (("hair", hair), ("body+hair", scene)):
            rgb, alpha = gl.render_float(cloud, cam, background=BG)
            sw = render_cloud(cloud, cam, background=BG, backend="fast")
            p = psnr(np.clip(rgb, 0, 1), sw.rgb.clamp(0, 1).numpy())
            print(f"toy {name} azimuth {az:.0f}, 128x128: PSNR {p:.2f} dB")
            assert alpha.mean() > 0.05  # the scene is on screen
            assert p >= 30.0


def test_empty_and_fully_culled_scenes_give_the_background(gl):
    cam = axis_camera()
    expect = np.broadcast_to(np.array(BG, np.float32), (30, 40, 3))
    for cloud in (GaussianCloud.empty(), point_cloud([[0.0, 0.0, -1.0], [0.0, 0.0, 0.001]])):
        rgb, alpha = gl.render_float(cloud, cam, background=BG)
        np.testing.assert_array_equal(alpha, 0.0)
        np.testing.assert_allclose(rgb, expect, atol=1e-7)
        img = gl.render(cloud, cam, background=BG)
        assert (img == np.array([26, 51, 77], np.uint8)).all()


def test_resize_between_renders_and_an_existing_context(gl):
    from dgh_avatar.viewer.gl import GLSplatRenderer

    cloud = random_cloud(300, seed=1, degree=1)
    other = GLSplatRenderer(ctx=gl.ctx)  # e.g. a window's context; not owned, not released with it
    for W, H in ((64, 48), (33, 57)):
        cam = Camera.look_at([0.0, 0.5, 3.0], [0, 0, 0], width=W, height=H, fov_y_deg=45)
        sw = render_cloud(cloud, cam, background=BG, backend="fast").rgb.clamp(0, 1).numpy()
        for r in (gl, other):
            rgb, _ = r.render_float(cloud, cam, background=BG)
            assert rgb.shape == (H, W, 3)
            assert psnr(np.clip(rgb, 0, 1), sw) >= 30.0
    other.release()
    assert gl.ctx is not None
    gl.render(cloud, cam)  # the shared context still works


def test_default_renderer_owns_a_headless_context(gl):
    from dgh_avatar.viewer.gl import GLSplatRenderer

    cloud = point_cloud([[0.0, 0.0, 2.0]])
    with GLSplatRenderer() as r:  # creates its own EGL context, released on exit
        assert "renderer" in r.info()
        img = r.render(cloud, axis_camera(), background=BG)
    np.testing.assert_array_equal(img, gl.render(cloud, axis_camera(), background=BG))
    assert r.ctx is None


def test_dgh_render_gl_backend_matches_cpu(gl, tmp_path):
    """`dgh render --backend gl` (headless EGL) and the default software backend agree."""
    from PIL import Image

    from dgh_avatar.adapters import write_ply
    from dgh_avatar.cli import main

    ply = tmp_path / "scene.ply"
    write_ply(ply, random_cloud(1500, seed=4))
    for backend in ("gl", "cpu"):
        assert main(["render", str(ply), "--backend", backend, "--resolution", "96", "--out", str(tmp_path / f"{backend}.png")]) == 0
    a = np.asarray(Image.open(tmp_path / "gl.png")).astype(np.float64)
    b = np.asarray(Image.open(tmp_path / "cpu.png")).astype(np.float64)
    assert a.std() > 1.0  # something was drawn
    assert psnr(a / 255.0, b / 255.0) >= 30.0
