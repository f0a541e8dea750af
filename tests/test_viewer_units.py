"""The viewer in any units, its frame-rate text, its empty-view notice and its overlay cost.

Headless (EGL) tests skip with a message when no EGL context can be made.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dgh_avatar import GaussianCloud
from dgh_avatar.viewer.controls import ViewerControls, format_rate
from dgh_avatar.viewer.sources import ViewFrame

SIZE = (96, 72)


def test_frame_rate_text_never_rounds_to_zero():
    assert format_rate(12.34) == "12.3 fps"
    assert format_rate(0.0787) == "0.079 fps (12.7 s/frame)"  # a 12.7 s live step read "0.0 fps" before
    assert format_rate(0.02) == "0.02 fps (50.0 s/frame)"
    assert format_rate(0.0) == "-- fps" and format_rate(float("nan")) == "-- fps"
    c = ViewerControls(320, 240, live=True)
    assert "0.0 fps" not in c.status_line(0.04) and "25.0 s/frame" in c.status_line(0.04)


@pytest.mark.parametrize("s", (1000.0, 0.001))
def test_zoom_limits_and_planes_follow_the_framed_distance(s):
    c = ViewerControls(320, 240)
    c.set_home([0.0, 1.5 * s, 0.0], 1.2 * s)
    c.scroll(40)  # 0.85^40 = 1.5e-3 of the distance: within the zoom range at any scale
    assert c.view.distance == pytest.approx(1.2 * s * 0.85 ** 40)
    c.scroll(-200)
    assert c.view.distance == pytest.approx(1.2 * s * 1e4)
    cam = c.camera()
    assert cam.near == pytest.approx(1e-3 * c.view.distance) and cam.far == 1e10


def scene(s: float = 1.0, n: int = 800) -> GaussianCloud:
    g = torch.Generator().manual_seed(4)
    means = torch.randn(n, 3, generator=g) * 0.25 + torch.tensor([0.0, 1.5, 0.0])
    c = GaussianCloud.from_activated(means * s, torch.randn(n, 4, generator=g),
                                     (torch.rand(n, 3, generator=g) * 0.03 + 0.005) * s,
                                     torch.rand(n, generator=g) * 0.9 + 0.05, sh=torch.randn(n, 4, 3, generator=g) * 0.3)
    c.extras["layer"] = (torch.arange(n) % 3 == 0).to(torch.int32)  # a third "hair"
    return c


class Still:
    live = False
    num_frames, fps = 1, 30.0
    layers = {0: "body", 1: "hair"}

    def __init__(self, cloud):
        self._frame = ViewFrame(cloud, None, ("still", id(cloud)))

    def frame(self, index=0, pose=None):
        return self._frame


@pytest.fixture(scope="module")
def ctx():
    try:
        from dgh_avatar.viewer.gl import create_headless_context

        c = create_headless_context()
    except Exception as e:
        pytest.skip(f"headless EGL context could not be created ({type(e).__name__}: {e})")
    yield c
    c.release()


def shot(ctx, cloud, mode="color", overlay=False):
    from dgh_avatar.viewer.app import offscreen_app

    app = offscreen_app(Still(cloud), SIZE, ctx=ctx)
    app.overlay_enabled = overlay
    app.controls.mode = mode
    app.render_frame(0.0)
    img = app.read_pixels()
    return app, img


@pytest.mark.parametrize("mode", ("color", "depth", "strands"))
def test_viewer_shows_scenes_in_any_units_alike(ctx, mode):
    app1, ref = shot(ctx, scene(), mode)
    assert (np.abs(ref.astype(int) - np.array(app1.background) * 255).max(-1) > 40).mean() > 0.05  # not blank
    for s in (1000.0, 0.001):
        app, img = shot(ctx, scene(s), mode)
        cam, cam1 = app.current_camera(), app1.current_camera()
        assert cam.near == pytest.approx(s * cam1.near, rel=1e-4) and cam.far == pytest.approx(s * cam1.far, rel=1e-4)
        # uint8 frames, float32 rounding only (measured: at most 1 level, in depth mode)
        assert np.abs(img.astype(int) - ref.astype(int)).max() <= 2, s
        assert app.notice is None
        app.release()
    app1.release()


def test_viewer_says_why_a_view_is_empty(ctx):
    from dgh_avatar.viewer.app import offscreen_app

    app = offscreen_app(Still(scene()), SIZE, ctx=ctx)
    app.render_frame(0.0)
    assert app.notice is None
    # azimuth 0 looks along -z: a target 10 in front of the scene (on -z) turns its back on it
    app.controls.view.target = app.controls.view.target - np.array([0.0, 0.0, 10.0])
    app.controls.view.distance = 1.0
    app.render_frame(0.0)
    assert app.notice is not None and app.notice.startswith("nothing visible: "), app.notice
    assert "behind the camera" in app.notice
    img = app.read_pixels()
    assert (np.abs(img.astype(int) - np.array(app.background) * 255).max(-1) > 60).any()  # the notice is drawn
    app.release()


def test_overlay_text_is_rasterised_only_when_it_changes(ctx):
    from dgh_avatar.viewer.app import offscreen_app

    app = offscreen_app(Still(scene()), SIZE, ctx=ctx)
    app.rate_refresh_s = 1e9  # no time-based refresh in this test: only changed text may re-rasterise
    for _ in range(8):
        app.controls.view.azimuth += 1.0  # a new splat pass each frame; the status text stays the same
        app.render_frame(0.01)
    # frame 1 has no fps yet, frame 2 shows the first one, which then stays (a mode change re-rasterises)
    assert app.overlay.rasterised == 2
    app.controls.key_press("m")
    app.render_frame(0.01)
    assert app.overlay.rasterised == 3
    assert {"draw", "composite", "overlay", "composite_overlay"} <= set(app.timings)
    assert app.timings["composite_overlay"] == pytest.approx(app.timings["composite"] + app.timings["overlay"])
    app.release()
