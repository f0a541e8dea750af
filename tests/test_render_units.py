"""Scenes in any units: clip planes and framing follow the scene, and empty renders say why.

A scene scaled by s (means and Gaussian sizes times s), framed from its bounds, must give the same
image as the metre version on the software and the GL path; a render that comes out blank warns
with the likely cause.
"""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from dgh_avatar import Camera, GaussianCloud
from dgh_avatar.camera import FAR_NONE, clip_planes, frame_points
from dgh_avatar.render.diagnose import EmptyRenderWarning, empty_render_message, explain_empty_render
from dgh_avatar.render.rasterize import render_cloud

SCALES = (1000.0, 0.001)
W, H, FOV, AZ, EL = 72, 60, 40.0, 30.0, 10.0


def scene(s: float = 1.0, n: int = 1500, seed: int = 0) -> GaussianCloud:
    """Random SH-3 Gaussians about an avatar-sized region, scaled by ``s`` (positions and sizes)."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * 0.3 + torch.tensor([0.1, 1.5, -0.05])
    return GaussianCloud.from_activated(means * s, torch.randn(n, 4, generator=g),
                                        (torch.rand(n, 3, generator=g) * 0.04 + 0.005) * s,
                                        torch.rand(n, generator=g) * 0.9 + 0.05,
                                        sh=torch.randn(n, 16, 3, generator=g) * 0.3)


def framed(cloud: GaussianCloud) -> Camera:
    return Camera.framing(cloud.means, W, H, FOV, AZ, EL)


def render(cloud, cam):
    with warnings.catch_warnings():
        warnings.simplefilter("error", EmptyRenderWarning)  # these scenes must not come out empty
        return render_cloud(cloud, cam, background=(1.0, 1.0, 1.0), backend="fast", return_depth=False)


# ---------------------------------------------------------------------- clip planes and framing
def test_clip_planes_bracket_the_points_by_one_diagonal():
    # identity camera looks along +z: depths are the z coordinates
    pts = np.array([[0.0, 0.0, 2.0], [0.3, 0.4, 3.0], [-0.2, 0.1, 2.5]])
    ext = float(np.linalg.norm(pts.max(0) - pts.min(0)))  # sqrt(0.5^2 + 0.4^2 + 1^2)
    near, far = clip_planes(torch.eye(4), pts)
    assert near == pytest.approx(max(2.0 - ext, 1e-3 * ext)) and far == pytest.approx(3.0 + ext)
    # a camera inside the points keeps near > 0: 1e-3 of the diagonal
    inside = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
    assert clip_planes(torch.eye(4), inside) == pytest.approx((2e-3, 3.0))
    # everything behind: still 0 < near < far
    n, f = clip_planes(torch.eye(4), -pts)
    assert 0 < n < f
    # NaN rows are ignored; nothing finite -> gsplat's defaults
    assert clip_planes(torch.eye(4), np.vstack([pts, [np.nan, 0, 0]])) == pytest.approx((near, far))
    assert clip_planes(torch.eye(4), np.full((2, 3), np.nan)) == (0.01, FAR_NONE)


@pytest.mark.parametrize("s", SCALES)
def test_framing_and_planes_scale_with_the_scene(s):
    m = scene().means
    t1, d1 = frame_points(m, FOV)
    ts, ds = frame_points(m * s, FOV)
    np.testing.assert_allclose(ts, s * t1, rtol=1e-5)
    assert ds == pytest.approx(s * d1, rel=1e-5)
    c1, cs = framed(scene()), framed(scene(s))
    assert cs.near == pytest.approx(s * c1.near, rel=1e-4) and cs.far == pytest.approx(s * c1.far, rel=1e-4)
    torch.testing.assert_close(cs.position, s * c1.position, rtol=1e-5, atol=0.0)


def test_look_at_planes_follow_the_distance_and_default_far_culls_nothing():
    cam = Camera.look_at([0, 0, 2000.0], [0, 0, 0])
    assert cam.near == pytest.approx(2.0) and cam.far == FAR_NONE
    assert Camera(torch.eye(4), torch.eye(3), 8, 8).far == FAR_NONE
    # a Gaussian 5000 units away (the old default far was 100) shows in a default camera
    K = Camera.intrinsics(33, 33, 40.0)
    far_one = GaussianCloud.from_activated(torch.tensor([[0.0, 0.0, 5000.0]]), torch.tensor([[1.0, 0, 0, 0]]),
                                           torch.full((1, 3), 100.0), torch.tensor([0.9]),
                                           colors=torch.tensor([[1.0, 0.0, 0.0]]))
    assert render(far_one, Camera(torch.eye(4), K, 33, 33)).alpha.max() > 0.5
    # from_dict without planes takes the same defaults; bad planes are refused
    d = Camera(torch.eye(4), K, 33, 33).to_dict()
    del d["near"], d["far"]
    assert Camera.from_dict(d).far == FAR_NONE
    with pytest.raises(ValueError, match="near"):
        Camera(torch.eye(4), K, 33, 33, near=1.0, far=0.5)


# ---------------------------------------------------------------------- same image in any units
@pytest.fixture(scope="module")
def metre_image():
    c = scene()
    out = render(c, framed(c))
    assert float(out.alpha.max()) > 0.9 and float((out.alpha > 0.5).float().mean()) > 0.1  # a real image
    return out


@pytest.mark.parametrize("s", SCALES)
def test_scaled_scene_renders_the_metre_image(metre_image, s):
    c = scene(s)
    cam = framed(c)
    out = render(c, cam)
    # float32 rounding only (measured: 4e-6 at s = 1000, 2.5e-6 at s = 0.001)
    assert float((out.rgb - metre_image.rgb).abs().max()) < 1e-4
    assert float((out.alpha - metre_image.alpha).abs().max()) < 1e-4
    # the fixed planes of before (near 0.01, far 100) blank exactly these scenes, and say so
    with pytest.warns(EmptyRenderWarning, match="culled by the clip planes"):
        old = render_cloud(c, cam.with_clip(near=0.01, far=100.0), backend="fast", return_depth=False)
    assert float(old.alpha.max()) == 0.0


@pytest.fixture(scope="module")
def gl():
    try:
        from dgh_avatar.viewer.gl import create_headless_context

        ctx = create_headless_context()
    except Exception as e:
        pytest.skip(f"headless EGL context could not be created ({type(e).__name__}: {e})")
    from dgh_avatar.viewer.gl import GLSplatRenderer

    r = GLSplatRenderer(ctx=ctx)
    yield r
    r.release()
    ctx.release()


def psnr(a, b) -> float:
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * math.log10(1.0 / mse)


@pytest.mark.parametrize("s", (1.0,) + SCALES)
def test_gl_path_agrees_with_the_software_path_in_any_units(gl, metre_image, s):
    c = scene(s)
    rgb, alpha = gl.render_float(c, framed(c), background=(1.0, 1.0, 1.0))
    assert float(alpha.max()) > 0.9
    # the GL path differs from the tile rasterizer only in compositing granularity (test_viewer_gl: > 30 dB)
    assert psnr(rgb, metre_image.rgb.numpy()) > 30.0
    rgb1, _ = gl.render_float(scene(), framed(scene()), background=(1.0, 1.0, 1.0))
    assert np.abs(rgb - rgb1).max() < 1e-3  # and agrees with itself across units


def test_gl_line_depth_range_fits_the_lines():
    from dgh_avatar.viewer.gl import gl_projection, line_depth_range

    cam = Camera(torch.eye(4), Camera.intrinsics(32, 32, 40.0), 32, 32, near=0.01, far=FAR_NONE)
    segs = np.array([[[0, 0, 2.0], [0, 0, 4.0]], [[0, 0, 3.0], [0, 0, 1e12]]])
    n, f = line_depth_range(segs, cam)
    assert n == pytest.approx(1.98) and f == FAR_NONE  # the second runs past far: clipped there
    n, f = line_depth_range(segs[:1], cam)
    assert (n, f) == pytest.approx((1.98, 4.04))
    # the depth buffer spans [n, f]: z = n -> NDC -1, z = f -> NDC +1
    P = gl_projection(cam, (n, f))
    for z, ndc in ((n, -1.0), (f, 1.0)):
        clip = P @ np.array([0.0, 0.0, z, 1.0])
        assert clip[2] / clip[3] == pytest.approx(ndc, abs=1e-9)


# ---------------------------------------------------------------------- empty renders say why
def one(mean, scale=0.05, opacity=0.9) -> GaussianCloud:
    return GaussianCloud.from_activated(torch.tensor([mean], dtype=torch.float32), torch.tensor([[1.0, 0, 0, 0]]),
                                        torch.full((1, 3), scale), torch.tensor([opacity]),
                                        colors=torch.tensor([[0.2, 0.4, 0.6]]))


AXIS = Camera(torch.eye(4), Camera.intrinsics(32, 32, 40.0), 32, 32)  # at the origin, looking along +z


@pytest.mark.parametrize("cloud, cam, words", [
    (one([0, 0, -2.0]), AXIS, "behind the camera: it looks away"),
    (one([0, 0, 2.0]), AXIS.with_clip(far=1.5), "1 beyond far=1.5"),
    (one([0, 0, 0.005]), AXIS, "1 nearer than near=0.01"),
    (one([5.0, 0, 2.0]), AXIS, "outside the field of view"),
    (one([0, 0, 2.0], opacity=0.004), AXIS, "nearly transparent"),
])
def test_empty_render_warns_with_the_reason(cloud, cam, words):
    with pytest.warns(EmptyRenderWarning, match="empty render") as rec:
        out = render_cloud(cloud, cam, backend="fast")
    assert float(out.alpha.max()) < 0.01
    msg = str(rec[0].message)
    assert words in msg and "\n" not in msg, msg


def test_camera_inside_the_scene_is_named():
    # a scene in millimetres-as-units (1000 across) seen from its centre with metre-sized planes:
    # everything is behind the camera or beyond far = 1
    c = scene(1000.0)
    centre = c.means.mean(0).numpy()
    cam = Camera.look_at(centre, centre + [0.0, 0.0, 1.0], near=0.01, far=1.0)
    msg = explain_empty_render(c.means, cam)
    assert "the clip planes cull" in msg and "beyond far=1," in msg and "behind the camera" in msg
    assert "the camera is inside the scene" in msg, msg
    # every Gaussian behind a camera that stands within the bounds: the box reaches x = 0 (a
    # Gaussian at x = 0 has depth 0, which counts as behind) and the camera looks along +x
    pts = torch.tensor([[-2.0, -1.0, -1.0], [-0.5, 1.0, 1.0], [0.0, 0.5, -0.5]])
    cam = Camera.look_at([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    msg = explain_empty_render(pts, cam)
    assert msg.startswith("the camera is inside the scene and all 3 Gaussians are behind it"), msg


def test_non_empty_and_empty_cloud_do_not_warn():
    c = one([0, 0, 2.0])
    assert empty_render_message(render(c, AXIS).alpha, c.means, AXIS) is None
    nothing = GaussianCloud.from_activated(torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0),
                                           colors=torch.zeros(0, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error", EmptyRenderWarning)
        render_cloud(nothing, AXIS, backend="fast")


def test_a_real_capture_renders_alike_in_other_units():
    """A Mip-Splatting capture (~0.2 units across, /work/shared/data) as it is and rescaled to
    1000x and 1/1000x its size: the framed renders agree."""
    from pathlib import Path

    from dgh_avatar.adapters.ply import read_ply

    path = Path("/work/shared/data/gs_sh0_mipsplatting_donut_45624_nonormals.ply")
    if not path.exists():
        pytest.skip(f"{path} is not here (third-party test data, see /work/shared/data/SOURCES.md)")
    c = read_ply(path, drop_nonfinite=True)
    ref = render(c, framed(c))
    assert float((ref.alpha > 0.5).float().mean()) > 0.2
    for s in SCALES:
        cs = GaussianCloud(c.means * s, c.quats, c.log_scales + math.log(s), c.logit_opacities, c.sh)
        out = render(cs, framed(cs))
        d = (out.rgb - ref.rgb).abs().max(-1).values
        # float32 rounding: 45k Gaussians, a few at the 1/255 alpha cutoff flip (the metre scene
        # scaled by 1 + 1e-7 already moves a pixel by 3e-4). Measured at x1000: one pixel of 4320
        # by 0.0071, the mean 2.5e-6; at x0.001: max 1.9e-4.
        assert float(d.mean()) < 1e-5 and float((d > 1e-3).float().mean()) < 1e-3 and float(d.max()) < 2 / 255, s
