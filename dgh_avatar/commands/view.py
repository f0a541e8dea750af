"""``dgh view``: the interactive viewer (a PLY, a sequence folder, or a live avatar).

moderngl-window, the avatar models and the GL code (:mod:`dgh_avatar.viewer`) are imported in the
handler only.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from ._args import positive_float


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "view", help="interactive viewer: PLY, sequence folder, or live head driving",
        description="Open a 3DGS PLY, a folder of per-frame PLYs (dgh animate / export_sequence) or a live "
                    "avatar whose head follows the mouse, the keys or a motion file, in a moderngl window. "
                    "Press H in the window for the keys.")
    p.add_argument("input", nargs="?", help="a .ply file or a sequence folder (omit with --live)")
    p.add_argument("--live", action="store_true", help="a live avatar with a hair layer instead of a file")
    p.add_argument("--motion", default=None, help="live: play this head motion (.npz from dgh motion, or .bvh)")
    p.add_argument("--style", default="straight", help="live: groom style of the demo avatar (default straight)")
    p.add_argument("--strands", type=int, default=1000, help="live: hair strands of the demo avatar (default 1000)")
    p.add_argument("--model", default="auto", choices=("auto", "learned", "coarse", "xpbd", "rigid"),
                   help="live: hair model (auto: the shipped learned model when present, else rigid; xpbd: the "
                        "physics layer; coarse: --hair DIR's coarse stage only; default auto)")
    p.add_argument("--hair", default=None, metavar="DIR",
                   help="live: a dgh fit folder (its avatar and hair layer) instead of the demo avatar (default: none)")
    p.add_argument("--size", default="1280x720", help="window size WxH (default 1280x720)")
    p.add_argument("--fov", type=float, default=40.0, help="vertical field of view in degrees (default 40)")
    p.add_argument("--background", type=float, nargs=3, default=[0.08, 0.08, 0.1], metavar=("R", "G", "B"),
                   help="background colour, 0-1 per channel (default 0.08 0.08 0.1)")
    p.add_argument("--sh-degree", type=int, default=None, help="use SH bands up to this degree (default: all the scene has)")
    p.add_argument("--mode", default="color", choices=("color", "depth", "hair", "strands"), help="render mode at start (default color)")
    p.add_argument("--near", type=positive_float, default=None,
                   help="near clip plane in scene units (default: from the shown frame's bounds, so any units work)")
    p.add_argument("--far", type=positive_float, default=None,
                   help="far clip plane in scene units (default: from the shown frame's bounds, beyond all of it)")
    p.add_argument("--screenshot", default=None, metavar="PNG",
                   help="write the last frame here and exit (with --frames; default 1 frame)")
    p.add_argument("--frames", type=int, default=None, help="draw this many frames, then exit (automation; default: run until closed)")
    p.add_argument("--headless", action="store_true",
                   help="no window: draw offscreen through EGL (with --frames/--screenshot)")
    p.add_argument("--screenshot-dir", default=".", help="folder for P screenshots (default: current folder)")
    p.add_argument("--seed", type=int, default=0, help="random seed (toy avatar; default 0)")
    p.add_argument("--json", metavar="FILE", help="write frame count, timings and the GL renderer as JSON")
    p.set_defaults(func=run_view, early_check=_refuse_interrupted)


def _refuse_interrupted(a) -> None:
    from .render import refuse_interrupted

    refuse_interrupted(a)  # a folder, or one PLY of a folder, of an interrupted run: one line, before torch loads


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size takes WxH, e.g. 1280x720; got {text!r}") from None
    if w < 16 or h < 16:
        raise ValueError(f"--size must be at least 16x16, got {text!r}")
    return w, h


def live_avatar(style: str, strands: int, model: str, seed: int = 0):
    """The demo avatar (:func:`dgh_avatar.pretrained.load_demo_avatar`) or, when that is not
    available, the toy avatar with the rigid hair layer."""
    try:
        from ..pretrained import load_demo_avatar
    except ImportError:
        load_demo_avatar = None
    if load_demo_avatar is not None:
        return load_demo_avatar(style=style, strands=strands, model=model)
    if model == "learned":
        raise RuntimeError("--model learned needs dgh_avatar.pretrained (shipped checkpoints), not available here")
    from ..viewer.sources import toy_live_avatar

    print("dgh view: no pretrained demo avatar in this install; using the toy avatar with the rigid hair layer",
          file=sys.stderr)
    return toy_live_avatar(strands=strands, style=style, seed=seed)


def run_view(a) -> int:
    try:
        size = parse_size(a.size)
    except ValueError as e:
        print(f"dgh view: error: {e}", file=sys.stderr)
        return 2
    if not a.live and not a.input:
        print("dgh view: error: give a PLY or sequence folder, or --live", file=sys.stderr)
        return 2
    if a.motion and not a.live:
        print("dgh view: error: --motion drives a live avatar; add --live", file=sys.stderr)
        return 2
    if a.headless and a.frames is None and a.screenshot is None:
        print("dgh view: error: --headless draws offscreen; give --frames N and/or --screenshot PNG", file=sys.stderr)
        return 2
    frames = a.frames if a.frames is not None else (1 if a.screenshot else None)
    if a.near is not None and a.far is not None and a.near >= a.far:
        print(f"dgh view: error: --near ({a.near:g}) must be smaller than --far ({a.far:g})", file=sys.stderr)
        return 2

    from ..viewer.sources import open_source
    from ._inputs import read_motion_file

    t0 = time.perf_counter()
    try:
        if a.live:
            motion = read_motion_file(a.motion) if a.motion else None
            source = open_source(avatar=live_avatar(a.hair or a.style, a.strands, a.model, a.seed), motion=motion)
        else:
            _refuse_interrupted(a)  # also for main(argv) callers that skip cli's early_check
            source = open_source(a.input)
    except (OSError, ValueError, RuntimeError) as e:  # unreadable input: 1, as the other commands (2: usage)
        print(f"dgh view: error: {e}", file=sys.stderr)
        return 1
    load_s = time.perf_counter() - t0
    kw = dict(background=tuple(a.background), sh_degree=a.sh_degree, fov=a.fov, screenshot_dir=a.screenshot_dir,
              near=a.near, far=a.far)

    from ..viewer import app as viewer_app

    wnd = None
    if a.headless:
        app = viewer_app.offscreen_app(source, size, **kw)
    else:
        try:
            wnd = viewer_app.create_window(size, title=f"dgh view - {a.input or 'live'}")
        except Exception as e:  # no display, no GL 3.3 (pyglet raises its own exception types)
            print(f"dgh view: error: could not open a window ({type(e).__name__}: {e}). Without a display use "
                  "`xvfb-run dgh view ...`, `dgh view --headless --screenshot out.png`, or "
                  "`dgh render --backend gl`.", file=sys.stderr)
            return 2
        app = viewer_app.window_app(source, wnd, **kw)
    app.controls.mode = a.mode
    t1 = time.perf_counter()
    if wnd is not None:
        # automation (--frames) steps playback by 1 / fps per frame, so runs are reproducible
        n = viewer_app.run_window(app, wnd, frames=frames, screenshot=a.screenshot,
                                  fixed_dt=1.0 / source.fps if frames is not None else None)
    else:
        n = 0
        while n < frames and not app.closing:
            app.render_frame(0.0 if n == 0 else 1.0 / source.fps)
            n += 1
        if a.screenshot:
            app.screenshot(a.screenshot)
    app.finish()  # frames pipeline: the last one's GL work counts in the time
    seconds = time.perf_counter() - t1
    info = app.renderer.info()
    res = {"input": a.input, "live": bool(a.live), "frames": n, "size": list(size), "load_seconds": load_s,
           "seconds": seconds, "fps": n / seconds if seconds > 0 else None, "gl": info,
           "headless": bool(a.headless), "timings_last_frame": dict(app.timings),
           "screenshots": [str(p) for p in app.screenshots], "notice": app.notice}
    notice = app.notice
    app.release()
    if wnd is not None:
        wnd.close()
        wnd.destroy()
    if notice:  # the last frame showed nothing (the overlay said why; say it here too)
        print(f"dgh view: warning: {notice}", file=sys.stderr)
    if a.screenshot:
        print(f"dgh view: {n} frame(s) at {size[0]}x{size[1]} on {info['renderer']} -> {a.screenshot}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2))
    return 0
