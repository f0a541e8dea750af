"""Pipelined viewer frames (ViewerApp.sync_timings off, the default): the GL work of a frame is flushed,
not waited for, and a window loop presents the previous frame after the next source step.

- What the target holds after render_frame is the frame just drawn, pipelined or not (reads wait).
- run_window calls: step 1, draw 1, step 2, swap (frame 1), draw 2, ..., never a swap before the
  first draw, one swap fewer than frames when it stops at ``frames`` (the last one is read, not shown);
  each frame's display pass (composite) right after its draw. With ``defer_display`` a frame's display
  pass (which makes the GL wait for the splat image) comes after the next frame's step, before the
  swap; reading the target (or finish) issues a pending one, once; synced frames composite at once.
"""
from __future__ import annotations

import numpy as np
import pytest

from dgh_avatar.viewer.sources import ViewFrame
from test_viewer_gl import gl, random_cloud  # noqa: F401  (the headless renderer fixture; skips without EGL)


class Recording:
    """A live source of one random cloud that moves every frame and logs its steps."""

    live = True
    num_frames, fps = 1, 30.0
    layers = {0: "body"}

    def __init__(self, log):
        self.log = log
        self.base = random_cloud(n=3000, seed=1)
        self.count = 0

    def frame(self, index=0, pose=None):
        self.count += 1
        self.log.append(("step", self.count))
        shift = 0.02 * self.count
        cloud = self.base.transform(np.eye(3), np.array([shift, 0.0, 0.0]))
        return ViewFrame(cloud, None, ("rec", self.count))


def test_pipelined_target_holds_the_frame_just_drawn(gl):  # noqa: F811
    from dgh_avatar.viewer.app import offscreen_app

    images = {}
    for sync, defer in ((True, False), (False, False), (False, True)):
        app = offscreen_app(Recording([]), (96, 64), ctx=gl.ctx)
        app.sync_timings, app.defer_display = sync, defer
        app.overlay_enabled = False
        got = []
        for _ in range(3):
            app.render_frame(1 / 30)
            got.append(app.read_pixels())
        app.release()
        images[sync, defer] = got
    assert not np.array_equal(images[True, False][0], images[True, False][2])  # the frames differ
    for other in ((False, False), (False, True)):
        for a, b in zip(images[True, False], images[other]):
            np.testing.assert_array_equal(a, b)


class FakeWindow:
    def __init__(self, log):
        self.log = log
        self.is_closing = False
        self.swaps = 0

    def use(self):
        pass

    def swap_buffers(self):
        self.swaps += 1
        self.log.append(("swap", self.swaps))


@pytest.mark.parametrize("frames", [1, 4])
@pytest.mark.parametrize("defer", [False, True])
def test_window_loop_presents_after_the_next_step(gl, frames, defer):  # noqa: F811
    from dgh_avatar.viewer.app import DEFER_DISPLAY, offscreen_app, run_window

    log = []
    app = offscreen_app(Recording(log), (96, 64), ctx=gl.ctx)
    assert app.defer_display == DEFER_DISPLAY is True
    app.defer_display = defer
    draw = app.renderer.splat

    def logged_splat(*a, **k):
        log.append(("draw", app.source.count))
        return draw(*a, **k)

    comp = app.renderer.composite

    def logged_composite(*a, **k):
        log.append(("composite", app.source.count))
        return comp(*a, **k)

    app.renderer.splat = logged_splat
    app.renderer.composite = logged_composite
    app.finish()  # the first frame's (framing) display pass
    del log[:]  # the app's first frame is not part of the loop
    start = app.source.count
    n = run_window(app, FakeWindow(log), frames=frames, fixed_dt=1 / 30)
    assert n == frames
    want = []
    for i in range(1, frames + 1):
        want.append(("step", start + i))
        if i > 1:
            want += [("composite", start + i), ("swap", i - 1)] if defer else [("swap", i - 1)]
        want.append(("draw", start + i))
        if not defer:
            want.append(("composite", start + i))
    assert log == want
    app.finish()  # deferred: the last frame's display pass, on finish (or a read)
    app.finish()  # once
    app.sync_timings = True
    app.render_frame(1 / 30)  # synced: composited at once
    app.release()
    last = [("composite", start + frames)] if defer else []
    assert log[len(want):] == last + [("step", start + frames + 1), ("draw", start + frames + 1),
                                      ("composite", start + frames + 1)]


def test_viewer_defaults_and_single_threaded_live_step(gl):  # noqa: F811
    import numba
    import torch

    from dgh_avatar.render.reference import ALPHA_MIN
    from dgh_avatar.viewer.app import DEFAULT_EXTENT_ALPHA, DEFAULT_LOD_PIXELS, LIVE_STEP_THREADS, offscreen_app
    from dgh_avatar.viewer.gl import GLSplatRenderer

    seen = []

    class Threads(Recording):
        def frame(self, index=0, pose=None):
            seen.append((torch.get_num_threads(), numba.get_num_threads()))
            return super().frame(index, pose)

    before = (torch.get_num_threads(), numba.get_num_threads())
    app = offscreen_app(Threads([]), (64, 48), ctx=gl.ctx)
    try:
        assert not app.sync_timings and app.step_threads == LIVE_STEP_THREADS == 1
        assert app.renderer.lod_pixels == DEFAULT_LOD_PIXELS > 0 and app.renderer.extent_alpha == DEFAULT_EXTENT_ALPHA
        app.render_frame(1 / 30)
        assert seen and all(s == (1, 1) for s in seen)  # the step ran single-threaded
        assert (torch.get_num_threads(), numba.get_num_threads()) == before  # and the counts came back
        app.step_threads = None
        app.render_frame(1 / 30)
        assert seen[-1] == before
    finally:
        app.release()
    plain = GLSplatRenderer(ctx=gl.ctx)  # the renderer alone (dgh render --backend gl) stays exact
    assert plain.lod_pixels == 0.0 and plain.extent_alpha == ALPHA_MIN
    plain.release()


def test_live_source_keeps_canonical_appearance_features():
    # the live viewer's stated approximation: canonical hair-volume features (the library default is per frame)
    from dgh_avatar.fast_appearance import FastHairAppearance
    from dgh_avatar.pretrained import available, load_demo_avatar
    from dgh_avatar.viewer.sources import LiveSource

    if "straight" not in available():
        pytest.skip("the shipped straight checkpoints are not installed")
    avatar = load_demo_avatar("straight", strands=60, body_gaussians=1000, seed=0)
    apps = [layer.appearance for layer in avatar.layers.values() if isinstance(getattr(layer, "appearance", None), FastHairAppearance)]
    if not apps:
        pytest.skip("no fast appearance path on this machine (CUDA keeps the reference)")
    assert all(a.config.features == "frame" for a in apps)
    src = LiveSource(avatar)
    new = [layer.appearance for layer in avatar.layers.values() if isinstance(layer.appearance, FastHairAppearance)]
    assert new and all(a.config.features == "canonical" for a in new)
    frame = src.frame(0)
    assert len(frame.cloud) > 0 and np.isfinite(frame.cloud.means.numpy()).all()
