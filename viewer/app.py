"""The interactive viewer: a moderngl-window window around :class:`GLSplatRenderer`.

:class:`ViewerApp` draws one frame of a source (:mod:`dgh_avatar.viewer.sources`) into a target
framebuffer with the same splat renderer as ``dgh render --backend gl``; the target is a window's
framebuffer (:func:`create_window`, :func:`run_window`) or an offscreen one (:func:`offscreen_app`,
used by ``dgh view --headless`` and the benchmark). All interaction state lives in
:class:`~dgh_avatar.viewer.controls.ViewerControls`; the ``on_*_event`` methods only translate
moderngl-window events into its calls.

Per frame: the source gives the merged cloud (a live avatar is stepped with the current head pose),
the visible layers are selected, the render mode picks the per-Gaussian colours (SH colour,
normalised camera depth, hair indicator) or draws strands as lines over the body, the splats are
blended into the renderer's float framebuffer, composited over the background into the target, and
the overlay (status line with FPS, help, timeline) goes on top. When nothing changed (a still view
of a file) the splat pass is skipped and only the composite and overlay are redrawn.

Clip planes follow the scene: each camera's near / far come from the bounding box of the current
frame's means (:func:`dgh_avatar.camera.clip_planes`), so scenes in any units show, and the strand
lines' depth buffer gets a range that fits them. A view in which no Gaussian survives projection
says why on the overlay (:attr:`ViewerApp.notice`, :func:`dgh_avatar.render.diagnose.explain_empty_render`).

Timings (``timings``, seconds of the last frame): ``step`` (the source), ``prepare`` / ``sort`` /
``upload`` (CPU), ``draw`` (the splat pass), ``composite`` (the display pass), ``overlay`` (text and
timeline), ``composite_overlay`` (their sum; with ``defer_display`` the previous frame's), ``wait`` (the same:
the previous frame's display pass, waiting for its splats), ``frame`` (all). GL runs asynchronously, so with
``sync_timings`` the app waits for the GPU after each pass and each number is that pass's own time;
without it (the default) the GPU work of a pass is billed to whichever later call waits for it.

Pipelining (``sync_timings`` off): a frame's GL work is flushed, not waited for, so the next frame's
source step (the live hair model, on the CPU) could run while the GL still rasterizes this one (Mesa's
llvmpipe does in its own threads), and a window loop (:func:`run_window`) presents the previous
frame after the next step, just before the next draw (``render_frame(dt, before_draw=swap)``).
But the display pass (composite + overlay into the target) samples the splat image, and llvmpipe makes
the issuing thread wait for that image: the step starts only once the frame is rasterized. With
``defer_display`` (:data:`DEFER_DISPLAY`, on) a frame's display pass is issued only after the next
frame's step and CPU prepare, so they overlap the rasterization. What the target holds is unchanged:
reading it (``read_pixels``, ``screenshot``) or :meth:`ViewerApp.finish` issues a pending display pass
and waits.
The live step runs with ``step_threads`` threads (:data:`LIVE_STEP_THREADS`), so it fits beside the
rasterizer's threads.
"""
from __future__ import annotations

import textwrap
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from .controls import MOUSE_LEFT, SLIDER_BAND, ViewerControls, framing
from .gl import GLSplatRenderer, gl_flush
from .overlay import Overlay
from .sources import gaussian_segments, layer_ids

DEFAULT_BACKGROUND = (0.08, 0.08, 0.1)
HAIR_LINE_COLOR = (0.85, 0.6, 0.3)
RATE_REFRESH_S = 0.5  # the overlay's fps / step numbers change at most this often (no text re-raster per frame)
# hair level of detail of the viewer (GLSplatRenderer.lod_pixels): segment pairs whose projected means are at
# most this many pixels apart are one splat; 0 draws every Gaussian. Measured against 0 on the learned
# 2k-strand avatar, 18 views and poses at 640x360: PSNR >= 47 dB (tests/test_viewer_lod.py)
DEFAULT_LOD_PIXELS = 4.0
# each splat's quad covers where its alpha is >= this (GLSplatRenderer.extent_alpha; 1/255 covers every pixel
# it can touch): the faintest fringe goes, a quarter of the fragments. Same views, without the LOD: PSNR >= 63 dB
# against 1/255; with it, min / mean 47.3 / 52.2 dB against the full path (52.6 mean with the LOD alone)
DEFAULT_EXTENT_ALPHA = 4.0 / 255.0
# a live source's step (the hair model) runs single-threaded: pipelined, it shares the CPU with the GL's
# rasterizer threads, and a thread pool whose workers wait for a busy core to be scheduled stalls each
# parallel region (measured beside a 2-thread process: the 2k-strand step 341 ms with 2 threads, 85 with 1)
LIVE_STEP_THREADS = 1
# ViewerApp.defer_display: on by default. The 2k-strand live frame's main thread stops waiting for the
# rasterizer (blocked 73-249 ms a frame in the display pass, 3-30 ms deferred). On a near-idle machine
# (load 1.1-1.6, benchmarks/bench_viewer.py --variants, 3 runs) frames took 194 / 129 / 136 ms deferred
# against 224 / 231 / 172 ms not, which is the interactive case; on the shared 2 cores (load 3-9) they were
# 10-15 % slower, with ~8 % more CPU, in 11 interleaved pairs: set it False on a machine that is busy
DEFER_DISPLAY = True


@contextmanager
def step_threads(n: int | None):
    """torch's and numba's thread counts set to ``n`` inside (None: unchanged), restored after."""
    if n is None:
        yield
        return
    import numba

    t, nb = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(max(1, int(n)))
    numba.set_num_threads(max(1, min(int(n), nb)))
    try:
        yield
    finally:
        torch.set_num_threads(t)
        numba.set_num_threads(nb)


class FpsMeter:
    """Frames per second over a sliding window of recent frame intervals."""

    def __init__(self, window: int = 20):
        self._times: list[float] = []
        self._window = window

    def tick(self, now: float | None = None) -> None:
        self._times.append(time.perf_counter() if now is None else now)
        del self._times[:-self._window - 1]

    @property
    def fps(self) -> float | None:
        if len(self._times) < 2:
            return None
        span = self._times[-1] - self._times[0]
        return (len(self._times) - 1) / span if span > 0 else None


class ViewerApp:
    """Draws a source into ``target`` (a moderngl framebuffer; default ``ctx.screen``).

    ``size`` is the drawable size in pixels; ``background`` the RGB behind the splats; ``near`` /
    ``far`` fix the clip planes (scene units; default: from each frame's bounds); ``lod_pixels``
    the hair level of detail (:data:`DEFAULT_LOD_PIXELS`; 0: every Gaussian, as ``dgh render --backend gl``),
    ``extent_alpha`` the alpha at the edge of each splat's quad (:data:`DEFAULT_EXTENT_ALPHA`; ``1 / 255``: exact).
    """

    def __init__(self, source, ctx, size: tuple[int, int], target=None, background=DEFAULT_BACKGROUND,
                 sh_degree: int | None = None, fov: float = 40.0, screenshot_dir: str | Path = ".",
                 elevation: float = 10.0, azimuth: float = 0.0, near: float | None = None,
                 far: float | None = None, lod_pixels: float = DEFAULT_LOD_PIXELS,
                 extent_alpha: float = DEFAULT_EXTENT_ALPHA):
        self.source = source
        self.near, self.far = near, far  # fixed clip planes (scene units); None: from the frame's bounds
        self.ctx = ctx
        self.target = target if target is not None else ctx.screen
        self.background = tuple(float(b) for b in background)
        self.sh_degree = sh_degree
        self.screenshot_dir = Path(screenshot_dir)
        self.screenshots: list[Path] = []
        W, H = int(size[0]), int(size[1])
        self.controls = ViewerControls(W, H, source.num_frames, source.fps, live=source.live, layers=source.layers)
        self.controls.view.fov_y = fov
        self.controls.view.elevation = self.controls.home.elevation = elevation
        self.controls.view.azimuth = self.controls.home.azimuth = azimuth
        # `with ctx` blocks must not nest: leaving one makes no context current (EGL), so the
        # renderer (which enters the context itself) is built outside ours
        self.renderer = GLSplatRenderer(ctx=ctx, lod_pixels=lod_pixels, extent_alpha=extent_alpha)
        with ctx:
            self.overlay = Overlay(ctx)
        self.meter = FpsMeter()
        self.frames_drawn = 0
        self.timings: dict[str, float] = {}
        self._bounds: tuple | None = None  # (frame key, [8, 3] corners of the frame's bounding box)
        self._last_key = None
        self._frame = None  # the ViewFrame drawn last
        self._segments_cache: tuple | None = None
        self._pending: tuple[int, int] | None = None  # (W, H) of a frame whose display pass is not issued yet
        # pipelined frames only: issue a frame's display pass after the next frame's step (module docstring)
        self.defer_display = DEFER_DISPLAY
        # threads (torch and numba) of a live source's step; None: the process's (module docstring: pipelining)
        self.step_threads: int | None = LIVE_STEP_THREADS
        first = self._get_frame()
        t, d = framing(first.cloud.means.detach().cpu().numpy(), fov, W / H)
        self.controls.set_home(t, d)
        self.closing = False
        # wait for the GPU after each pass, so each timing is its pass's; off: frames pipeline (module docstring)
        self.sync_timings = False
        self.overlay_enabled = True  # status line, help, timeline (off: the bare scene, e.g. for comparisons)
        self.notice: str | None = None  # why the current view shows nothing, when it does not
        self._rates: tuple[float, float | None, float] | None = None  # (time, fps, step s) shown on the overlay
        self.rate_refresh_s = RATE_REFRESH_S

    # ------------------------------------------------------------------ frame assembly
    def _pose(self):
        c = self.controls
        if not self.source.live:
            return None
        if c.drive_head or c.head_touched or getattr(self.source, "motion", None) is None:
            return c.head_pose()
        return None  # the motion file's pose for the current frame

    def _get_frame(self):
        with step_threads(self.step_threads if self.source.live else None):
            f = self.source.frame(self.controls.frame, self._pose())
        self._frame = f
        self._frame_index = self.controls.frame
        return f

    def resize(self, width: int, height: int) -> None:
        self.controls.resize(width, height)
        self._last_key = None

    def _mode_inputs(self, cloud, cam, mode):
        """(cloud to splat, colour override or None, composite mode, line segments or None)."""
        lab = layer_ids(cloud)
        vis = np.isin(lab, self.controls.visible_layers())
        hair_on = any(v for i, v in self.controls.visible.items() if i > 0)
        if mode == "strands":
            segs, cols = None, None
            if hair_on:
                segs, cols = self._hair_segments(cloud, lab)
            keep = vis & (lab == 0)
            sub = cloud if keep.all() else cloud.select(torch.from_numpy(np.nonzero(keep)[0]))
            return sub, None, "color", (segs, cols)
        sub = cloud if vis.all() else cloud.select(torch.from_numpy(np.nonzero(vis)[0]))
        if mode == "depth":
            with torch.no_grad():
                z = cam.world_to_camera(sub.means.detach().float())[:, 2].numpy()
            front = z[z > cam.near]
            if len(front):
                lo, hi = np.percentile(front, 1), np.percentile(front, 99)
            else:
                lo, hi = 0.0, 1.0
            zn = np.clip((z - lo) / max(hi - lo, 1e-6), 0.0, 1.0).astype(np.float32)
            return sub, np.repeat(zn[:, None], 3, 1), "depth", None
        if mode == "hair":
            m = (layer_ids(sub) > 0).astype(np.float32)
            return sub, np.repeat(m[:, None], 3, 1), "mask", None
        return sub, None, "color", None

    def _unoccluded(self, body, segs: np.ndarray, cam) -> np.ndarray:
        """Which segments are not behind the body: their midpoints against the body's expected
        depth (a splat pass with camera depth as colour), where the body is opaque (alpha > 0.5).
        Lines are depth-tested among themselves; this test stands in for a depth buffer of the
        splats, which do not write depth."""
        W, H = cam.width, cam.height
        with torch.no_grad():
            z = cam.world_to_camera(body.means.detach().float())[:, 2]
        img = self.renderer._draw(self.renderer.prepare(body, cam, None, z[:, None].expand(-1, 3)), W, H)
        alpha = img[..., 3]
        depth = img[..., 0] / np.maximum(alpha, 1e-6)
        uv, zm = cam.project(torch.from_numpy(segs.mean(1)))
        uv, zm = uv.numpy(), zm.numpy()
        ix, iy = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H) & (zm > cam.near)
        ixc, iyc = np.clip(ix, 0, W - 1), np.clip(iy, 0, H - 1)
        tol = 0.01 * self.controls.view.distance
        behind = inside & (alpha[iyc, ixc] > 0.5) & (zm > depth[iyc, ixc] + tol)
        return ~behind

    def _hair_segments(self, cloud, lab):
        f = self._frame
        if self._segments_cache is not None and self._segments_cache[0] == f.key:
            return self._segments_cache[1:]
        hair = lab > 0
        segs = f.segments if f.segments is not None and len(f.segments) else gaussian_segments(cloud, hair)
        with torch.no_grad():
            base = cloud.base_colors().detach().float().numpy()[hair]
        cols = base if len(base) == len(segs) else np.broadcast_to(np.float32(HAIR_LINE_COLOR), (len(segs), 3))
        self._segments_cache = (f.key, segs, cols)
        return segs, cols

    def scene_corners(self) -> np.ndarray | None:
        """``[8, 3]`` corners of the bounding box of the current frame's finite means (cached per
        frame), or None for an empty frame."""
        f = self._frame
        if f is None:
            return None
        if self._bounds is None or self._bounds[0] != f.key:
            from .gl_prepare import finite_bounds

            b = finite_bounds(f.cloud.means.detach().cpu().numpy())  # one numba pass, no thread-pool wake-ups
            corners = None
            if b is not None:
                lo, hi = b
                corners = np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                                    for i in (0, 1) for j in (0, 1) for k in (0, 1)])
            self._bounds = (f.key, corners)
        return self._bounds[1]

    def current_camera(self):
        """The camera of the next frame: near / far bracket the frame's bounding box
        (:func:`dgh_avatar.camera.clip_planes`), wherever the user flies or zooms, unless the app
        was given fixed ``near`` / ``far``."""
        cam = self.controls.camera(bounds=self.scene_corners())
        if self.near is None and self.far is None:
            return cam
        near = cam.near if self.near is None else self.near
        far = cam.far if self.far is None else self.far
        if self.far is None:
            far = max(far, 2.0 * near)
        elif self.near is None and near >= far:
            near = 1e-3 * far
        return cam.with_clip(near, far)

    def _scene_key(self, frame_key):
        v = self.controls.view
        c = self.controls
        return (frame_key, tuple(np.round(v.target, 9)), round(v.distance, 9), round(v.azimuth, 6),
                round(v.elevation, 6), v.fov_y, tuple(sorted(c.visible.items())), c.mode, c.width, c.height)

    # ------------------------------------------------------------------ drawing
    def render_frame(self, dt: float = 0.0, before_draw=None) -> None:
        """Advance the controls by ``dt`` seconds and draw one frame into the target.

        ``before_draw()`` is called after the source step and before any GL call of this frame (a
        window loop presents the previous frame there, so the step overlaps its rasterization);
        with :attr:`defer_display`, after this frame's CPU prepare and the previous frame's
        display pass (module docstring)."""
        t_start = time.perf_counter()
        c = self.controls
        c.update(dt)
        if c.take("quit"):
            self.closing = True
        t0 = time.perf_counter()
        if self.source.live or self._frame is None or self._frame_index != c.frame:
            frame = self._get_frame()
        else:
            frame = self._frame
        t_step = time.perf_counter() - t0
        sync = self.sync_timings
        defer = self.defer_display and not sync
        if before_draw is not None and not defer:
            before_draw()
        if c.take("frame"):
            sub = self._mode_inputs(frame.cloud, c.camera(), "color")[0]
            c.frame_points(sub.means.detach().cpu().numpy() if len(sub) else frame.cloud.means.detach().cpu().numpy())
        cam = self.current_camera()
        key = self._scene_key(frame.key)
        W, H = c.width, c.height
        data = None
        if key != self._last_key:
            # CPU only (projection, colour, sort); deferred display: still beside the previous frame's rasterization
            sub, colors, comp, lines = self._mode_inputs(frame.cloud, cam, c.mode)
            data = self.renderer.prepare(sub, cam, self.sh_degree, colors)
        t_wait = time.perf_counter()
        self._show_pending()  # deferred display: the previous frame's display pass (waits for its splat image)
        t_wait = time.perf_counter() - t_wait
        if before_draw is not None and defer:
            before_draw()
        with self.ctx:
            if data is not None:
                self.renderer.splat(data, W, H, sync=sync)
                if lines is not None and lines[0] is not None:
                    segs, cols = lines
                    if len(sub) and len(segs):
                        keep = self._unoccluded(sub, segs, cam)
                        segs, cols = segs[keep], np.asarray(cols)[keep]
                        self.renderer.splat(data, W, H)  # the depth pass replaced the colour image
                    self.renderer.draw_lines(segs, cols, cam)
                self.notice = self._empty_notice(sub, cam, data, lines)
                self._comp_mode = comp
                self._last_key = key
                self.timings.update(self.renderer.timings)
            else:
                self.timings.update(prepare=0.0, sort=0.0, upload=0.0, draw=0.0)
            if defer:
                gl_flush()  # start the rasterization now; the next frame's step runs beside it
                self._pending = (W, H)
            else:
                self._display_pass(W, H, sync=sync)  # pipelined: flushed, not waited for
        self.timings["step"] = t_step
        self.timings["wait"] = t_wait  # deferred display: the previous frame's display pass, waiting for its splats
        self.timings["frame"] = time.perf_counter() - t_start
        self.frames_drawn += 1
        self.meter.tick()
        if c.take("screenshot"):
            print(f"dgh view: screenshot -> {self.screenshot()}")

    def _display_pass(self, W: int, H: int, sync: bool = False) -> None:
        """Composite the splat image into the target and draw the overlay (context current)."""
        bg = (0.0, 0.0, 0.0) if self._comp_mode == "mask" else self.background
        t_comp = time.perf_counter()
        self.renderer.composite(self.target, (0, 0, W, H), bg, self._comp_mode)
        if sync:
            self.ctx.finish()
        t_over = time.perf_counter()
        if self.overlay_enabled:
            self._draw_overlay()
        if sync:
            self.ctx.finish()
        else:
            gl_flush()
        t_end = time.perf_counter()
        self.timings.update(composite=t_over - t_comp, overlay=t_end - t_over, composite_overlay=t_end - t_comp)

    def _show_pending(self) -> None:
        """Issue the display pass of the last frame drawn, if it is still pending (pipelined frames)."""
        if self._pending is None:
            return
        W, H = self._pending
        self._pending = None
        with self.ctx:
            self._display_pass(W, H)

    def _empty_notice(self, sub, cam, data: np.ndarray, lines) -> str | None:
        """Why nothing is drawn, when Gaussians were given but none survived projection."""
        if data.shape[0] or not len(sub) or (lines is not None and lines[0] is not None and len(lines[0])):
            return None
        from dgh_avatar.render.diagnose import explain_empty_render

        with torch.no_grad():
            return "nothing visible: " + explain_empty_render(sub.means, cam, sub.opacities())

    def _shown_rates(self) -> tuple[float | None, float]:
        """(fps, step seconds) for the overlay, refreshed every ``rate_refresh_s``: a number that
        changes every frame would re-rasterise the status text every frame."""
        now = time.perf_counter()
        if self._rates is None or now - self._rates[0] >= self.rate_refresh_s or self._rates[1] is None:
            self._rates = (now, self.meter.fps, self.timings.get("step", 0.0))
        return self._rates[1], self._rates[2]

    def _draw_overlay(self) -> None:
        c = self.controls
        size = (c.width, c.height)
        self.target.use()
        self.target.viewport = (0, 0, c.width, c.height)
        fps, step = self._shown_rates()
        status = c.status_line(fps)
        if self.source.live:
            status += f"  |  step {1000 * step:.0f} ms"
        _, h = self.overlay.text("status", size, [status], 6, 6)
        y = 12 + h
        if self.notice:
            wrap = max(40, (c.width - 24) // 7)  # ~7 px per character of the overlay font
            _, hn = self.overlay.text("notice", size, textwrap.wrap(self.notice, wrap), 6, y)
            y += hn + 6
        if c.show_help:
            self.overlay.text("help", size, ["Keys"] + c.help_lines(), 6, y)
        if c.has_timeline:
            x0, y0, x1, y1 = c.slider_rect()
            xf = x0 + c.slider_fraction() * (x1 - x0)
            ym = 0.5 * (y0 + y1)
            self.overlay.rects(size, [
                (0, c.height - SLIDER_BAND, c.width, c.height, (0.0, 0.0, 0.0, 0.45)),
                (x0, y0, x1, y1, (0.5, 0.5, 0.5, 0.9)),
                (x0, y0, xf, y1, (0.95, 0.7, 0.3, 1.0)),
                (xf - 4, ym - 8, xf + 4, ym + 8, (1.0, 1.0, 1.0, 1.0)),
            ])

    # ------------------------------------------------------------------ output
    def read_pixels(self) -> np.ndarray:
        """``[H, W, 3]`` uint8 of the target as drawn (row 0 on top)."""
        W, H = self.controls.width, self.controls.height
        self._show_pending()
        with self.ctx:
            raw = self.target.read(viewport=(0, 0, W, H), components=3, alignment=1)
        return np.frombuffer(raw, np.uint8).reshape(H, W, 3)[::-1].copy()

    def screenshot(self, path: str | Path | None = None) -> Path:
        """Write the current target to a PNG (default ``screenshot_dir/dgh_view_NNN.png``)."""
        from PIL import Image

        if path is None:
            self.screenshot_dir.mkdir(parents=True, exist_ok=True)
            i = len(self.screenshots)
            while (path := self.screenshot_dir / f"dgh_view_{i:03d}.png").exists():
                i += 1
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(self.read_pixels()).save(path, format="PNG")
        self.screenshots.append(path)
        return path

    def finish(self) -> None:
        """Wait until the GL has drawn every frame issued, display pass included (module docstring)."""
        self._show_pending()
        with self.ctx:
            self.ctx.finish()

    def release(self) -> None:
        self._pending = None
        with self.ctx:
            self.overlay.release()
        self.renderer.release()  # enters the context itself

    # ------------------------------------------------------------------ moderngl-window events
    def attach(self, wnd) -> None:
        """Route ``wnd``'s (a moderngl-window window) events to this app."""
        self.wnd = wnd
        self._keymap = keymap(wnd.keys)
        self._keys = wnd.keys
        wnd.key_event_func = self.on_key_event
        wnd.mouse_press_event_func = self.on_mouse_press_event
        wnd.mouse_release_event_func = self.on_mouse_release_event
        wnd.mouse_drag_event_func = self.on_mouse_drag_event
        wnd.mouse_position_event_func = self.on_mouse_position_event
        wnd.mouse_scroll_event_func = self.on_mouse_scroll_event
        wnd.resize_func = self.on_resize
        wnd.close_func = self.on_close

    def on_key_event(self, key, action, modifiers) -> None:
        name = self._keymap.get(key)
        if name is None:
            return
        mods = {m for m in ("shift", "ctrl", "alt") if getattr(modifiers, m, False)}
        if action == self._keys.ACTION_PRESS:
            self.controls.key_press(name, mods)
        elif action == self._keys.ACTION_RELEASE:
            self.controls.key_release(name, mods)

    def on_mouse_press_event(self, x, y, button) -> None:
        self.controls.mouse_press(x, y, button)

    def on_mouse_release_event(self, x, y, button) -> None:
        self.controls.mouse_release(x, y, button)

    def on_mouse_drag_event(self, x, y, dx, dy) -> None:
        self.controls.mouse_drag(x, y, dx, dy)

    def on_mouse_position_event(self, x, y, dx, dy) -> None:
        self.controls.mouse_move(x, y, dx, dy)

    def on_mouse_scroll_event(self, x_offset, y_offset) -> None:
        self.controls.scroll(y_offset)

    def on_resize(self, width, height) -> None:
        self.resize(width, height)

    def on_close(self) -> None:
        self.closing = True


def keymap(keys) -> dict:
    """moderngl-window key codes -> the key names of :class:`ViewerControls`."""
    m = {}
    for ch in "abcdefghijklmnopqrstuvwxyz":
        code = getattr(keys, ch.upper(), None)
        if code is not None:
            m[code] = ch
    for d in range(10):
        for attr in (f"NUMBER_{d}", f"NUMPAD_{d}"):
            code = getattr(keys, attr, None)
            if code is not None:
                m[code] = str(d)
    for attr, name in (("SPACE", "space"), ("LEFT", "left"), ("RIGHT", "right"), ("UP", "up"), ("DOWN", "down"),
                       ("ESCAPE", "escape"), ("MINUS", "-"), ("EQUAL", "+"), ("PAGE_UP", "+"), ("PAGE_DOWN", "-")):
        code = getattr(keys, attr, None)
        if code is not None:
            m[code] = name
    return m


def create_window(size=(1280, 720), title: str = "dgh view", visible: bool = True, resizable: bool = True):
    """A pyglet window through moderngl-window with an OpenGL 3.3 context (needs a display)."""
    from moderngl_window.context.pyglet.window import Window

    return Window(size=tuple(size), title=title, vsync=False, resizable=resizable, visible=visible,
                  gl_version=(3, 3))


def window_app(source, wnd, **kw) -> ViewerApp:
    app = ViewerApp(source, wnd.ctx, wnd.buffer_size, target=wnd.fbo, **kw)
    app.attach(wnd)
    return app


def run_window(app: ViewerApp, wnd, frames: int | None = None, screenshot: str | Path | None = None,
               fixed_dt: float | None = None) -> int:
    """The event loop: draw, (screenshot on the last of ``frames``), swap and poll events until
    the window closes (Esc) or ``frames`` frames are drawn. Returns the number of frames drawn.
    ``fixed_dt`` advances playback by a fixed step per frame (reproducible automation); the first
    frame is drawn at the start (frame ``i`` of a ``fixed_dt = 1 / fps`` run is sequence frame ``i``)."""
    last = time.perf_counter()
    n = 0
    while not (wnd.is_closing or app.closing):
        now = time.perf_counter()
        dt = 0.0 if n == 0 else (fixed_dt if fixed_dt is not None else now - last)
        last = now
        wnd.use()
        # the previous frame is presented after this frame's source step (module docstring: pipelining)
        app.render_frame(dt, before_draw=wnd.swap_buffers if n > 0 else None)
        n += 1
        if frames is not None and n >= frames:
            if screenshot is not None:
                app.screenshot(screenshot)
            break
    return n


def offscreen_app(source, size=(1280, 720), ctx=None, **kw) -> ViewerApp:
    """A :class:`ViewerApp` drawing into an RGBA8 offscreen framebuffer of a headless EGL context
    (no display needed): the viewer's exact frame pipeline, for automation and benchmarks."""
    from .gl import create_headless_context

    ctx = ctx or create_headless_context()
    with ctx:
        fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer(tuple(size), 4)])
    return ViewerApp(source, ctx, size, target=fbo, **kw)


__all__ = ["ViewerApp", "FpsMeter", "create_window", "window_app", "run_window", "offscreen_app", "keymap",
           "MOUSE_LEFT"]
