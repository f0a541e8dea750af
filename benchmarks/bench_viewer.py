"""Viewer benchmarks: frame time of the GL viewer (render only, and live mode with the hair model).

Rows follow ``dgh bench``'s schema: ``{"name", "params", "seconds", "per_second", "baseline", "ratio"}``.
``seconds`` is the best of ``repeat`` frames after a warm-up frame; ``per_second`` is frames per
second; ``ratio`` is ``baseline seconds / seconds`` (> 1: faster than the baseline).

Scene: the toy avatar from :func:`dgh_avatar.pretrained.load_demo_avatar` (its hair model: the
shipped learned model when the checkpoints are present, else the rigid layer; ``params["hair_model"]``
says which) with the body and hair Gaussian counts chosen so the merged cloud has ~N Gaussians
(~40 % hair), seen from the viewer's framed default view.

    viewer_render_<N>k_<W>x<H>   one viewer frame of a still scene, offscreen through headless EGL
                                 (the window's exact pipeline: project + SH + depth sort on the CPU,
                                 upload, instanced splat draw, composite, overlay); the view turns a
                                 little each frame so nothing is cached. ``params`` split it into
                                 ``prepare_seconds`` (projection, SH, sort; ``sort_seconds`` of it
                                 the depth sort and reorder), ``upload_seconds``,
                                 ``draw_seconds`` (after glFinish) and ``composite_overlay_seconds``.
                                 Baseline: ``software_render_<N>k_<W>x<H>``, the CPU (numba) rasterizer
                                 on the same cloud and camera.
    viewer_live_<N>k_<W>x<H>     live mode: LayeredAvatar.step(pose from the head driver) + render;
                                 ``step_seconds`` is the hair model + merge. Baseline: the render-only
                                 row of the same size (ratio < 1 is the cost of the live hair).

``params["gl_renderer"]`` / ``gl_version`` name the GL implementation (``llvmpipe`` = Mesa's
software GL on the CPU).

    python benchmarks/bench_viewer.py [--quick] [--json FILE] [--repeat N]
    python benchmarks/bench_viewer.py --lod-accuracy    # PSNR of the viewer's approximations (lod_accuracy)
    python benchmarks/bench_viewer.py --variants        # each viewer speed setting off in turn (variants)
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

HAIR_SHARE = 0.4
SEGMENTS_PER_STRAND = 23  # 24 vertices


def demo_avatar(n: int, seed: int = 0):
    from dgh_avatar.pretrained import load_demo_avatar

    strands = max(10, round(HAIR_SHARE * n / SEGMENTS_PER_STRAND))
    hair_n = strands * SEGMENTS_PER_STRAND
    return load_demo_avatar("straight", strands=strands, body_gaussians=max(1000, n - hair_n), seed=seed)


def _best(fn, repeat: int) -> tuple[float, dict]:
    fn()  # warm-up (JIT, buffer growth)
    best, extra = float("inf"), {}
    for _ in range(repeat):
        t = time.perf_counter()
        info = fn()
        s = time.perf_counter() - t
        if s < best:
            best, extra = s, dict(info or {})
    return best, extra


class _Still:
    """A source showing one fixed cloud (render-only rows)."""

    live = False
    num_frames, fps = 1, 30.0

    def __init__(self, cloud, layers):
        self.cloud, self.layers = cloud, layers
        from dgh_avatar.viewer.sources import ViewFrame

        self._frame = ViewFrame(cloud, None, ("bench",))

    def frame(self, index=0, pose=None):
        return self._frame


def bench_size(n: int, size: tuple[int, int], repeat: int, software: bool = True) -> list[dict]:
    from dgh_avatar.motion import HeadPose
    from dgh_avatar.render.rasterize import render_cloud
    from dgh_avatar.viewer.app import offscreen_app
    from dgh_avatar.viewer.sources import LiveSource

    W, H = size
    avatar = demo_avatar(n)
    hair_model = type(next(iter(avatar.layers.values()))).__name__
    with torch.no_grad():
        cloud, _ = avatar.step(HeadPose.identity())
    layers = {int(v): k for k, v in avatar.layer_ids.items()}
    tag = f"{round(len(cloud) / 1000)}k_{W}x{H}"
    rows = []

    app = offscreen_app(_Still(cloud, layers), size)
    app.sync_timings = True
    info = app.renderer.info()
    base = {"gaussians": len(cloud), "resolution": [W, H], "gl_renderer": info["renderer"],
            "gl_version": info["version"], "gl_vendor": info["vendor"], "hair_model": hair_model,
            "threads_torch": torch.get_num_threads()}

    def render_frame():
        app.controls.view.azimuth += 0.5  # a new view: no cached splat pass
        app.render_frame(0.0)
        return {k + "_seconds": v for k, v in app.timings.items() if k in ("prepare", "sort", "upload", "draw", "composite_overlay")}

    sec, split = _best(render_frame, repeat)
    name = f"viewer_render_{tag}"
    sw_name = f"software_render_{tag}"
    cam = app.current_camera()
    visible = int(app.renderer.prepare(cloud, cam).shape[0])
    rows.append({"name": name, "params": dict(base, mode="render_only", visible=visible, **split),
                 "seconds": sec, "per_second": 1.0 / sec, "baseline": sw_name if software else None, "ratio": None})
    print(f"{name:36s} {sec * 1000:8.1f} ms  ({1 / sec:5.2f} fps)  " +
          "  ".join(f"{k[:-8]} {v * 1000:.0f} ms" for k, v in split.items()), file=sys.stderr)
    app.release()

    if software:
        def sw():
            with torch.no_grad():
                render_cloud(cloud, cam, background=app.background, backend="fast", return_depth=False)

        sws, _ = _best(sw, max(1, repeat // 2))
        rows.append({"name": sw_name, "params": dict(base, mode="software_rasterizer", backend="fast"),
                     "seconds": sws, "per_second": 1.0 / sws, "baseline": None, "ratio": None})
        rows[-2]["ratio"] = sws / sec
        print(f"{sw_name:36s} {sws * 1000:8.1f} ms  -> GL viewer x{sws / sec:.2f}", file=sys.stderr)

    live = offscreen_app(LiveSource(avatar), size)
    live.sync_timings = True
    state = {"yaw": 0.0}

    def live_frame():
        state["yaw"] = (state["yaw"] + 3.0) % 60.0 - 30.0  # the head driver turns the head every frame
        live.controls.set_head(state["yaw"], 0.0)
        live.render_frame(1 / 30)
        return {k + "_seconds": v for k, v in live.timings.items()
                if k in ("step", "prepare", "sort", "upload", "draw", "composite_overlay")}

    ls, lsplit = _best(live_frame, repeat)
    lname = f"viewer_live_{tag}"
    rows.append({"name": lname, "params": dict(base, mode="live", **lsplit), "seconds": ls, "per_second": 1.0 / ls,
                 "baseline": name, "ratio": sec / ls})
    print(f"{lname:36s} {ls * 1000:8.1f} ms  ({1 / ls:5.2f} fps)  step {lsplit.get('step_seconds', 0) * 1000:.0f} ms",
          file=sys.stderr)
    live.release()
    return rows


def _live_learned_row(avatar, size, frames: int, name: str, mode: str, prepare_backend: str = "numba",
                      exact: bool = False) -> dict:
    """Mean frame time (and CPU seconds) of ``frames`` live frames after a warm-up; ``mode``
    ``"live"`` (the head driver turns the head every frame: hair step + render) or ``"render_only"``
    (the still cloud of the first frame, the view turning a little each frame).

    The frame rate is the viewer's as it runs by default: frames pipelined (``sync_timings`` off: the
    next frame's step runs while the GL rasterizes this one), the GL waited for once after the last
    frame, inside the timing. The split of the frame (``*_seconds``) comes from a second run of
    ``frames`` frames with ``sync_timings`` on (each pass waited for, so each number is its own);
    ``synced_seconds`` is that run's mean frame time. ``exact``: without the viewer's approximations
    (hair level of detail off, quads to alpha 1/255), else the viewer's defaults."""
    import os

    from dgh_avatar.motion import HeadPose
    from dgh_avatar.viewer.app import offscreen_app
    from dgh_avatar.viewer.sources import LiveSource

    hair = avatar.layers["hair"]
    from dgh_avatar.render.reference import ALPHA_MIN

    kw = {"lod_pixels": 0.0, "extent_alpha": ALPHA_MIN} if exact else {}
    if mode == "live":
        app = offscreen_app(LiveSource(avatar), size, **kw)
    else:
        with torch.no_grad():
            cloud, _ = avatar.step(HeadPose.identity())
        app = offscreen_app(_Still(cloud, {int(v): k for k, v in avatar.layer_ids.items()}), size, **kw)
    app.renderer.prepare_backend = prepare_backend
    state = {"yaw": 0.0}
    parts: dict[str, float] = {}

    def frame():
        if mode == "live":
            state["yaw"] = (state["yaw"] + 3.0) % 60.0 - 30.0
            app.controls.set_head(state["yaw"], 0.0)
        else:
            app.controls.view.azimuth += 0.5  # a new view: no cached splat pass
        app.render_frame(1 / 30)

    app.sync_timings = False
    frame()
    frame()
    load0 = os.getloadavg()[0]
    c0, t0 = time.process_time(), time.perf_counter()
    for _ in range(frames):
        frame()
    app.finish()  # the last frame's display pass and GL work
    secs = (time.perf_counter() - t0) / frames
    cpu = (time.process_time() - c0) / frames
    app.sync_timings = True
    t1 = time.perf_counter()
    for _ in range(frames):
        frame()
        extra = [("avatar_" + k, v) for k, v in avatar.timings.items()] if mode == "live" else []
        extra += [("hair_" + k, v) for k, v in getattr(hair, "timings", {}).items()] if mode == "live" else []
        extra += [("appearance_" + k, v) for k, v in getattr(hair.appearance, "timings", {}).items()] if mode == "live" else []
        for k, v in list(app.timings.items()) + extra:
            parts[k] = parts.get(k, 0.0) + float(v)
    synced = (time.perf_counter() - t1) / frames
    app.release()
    W, H = size
    return {"name": name,
            "params": {"strands": hair.num_strands, "resolution": [W, H], "frames_timed": frames, "mode": mode,
                       "stage1": type(getattr(hair, "dynamics", hair)).__name__,
                       "appearance": type(hair.appearance).__name__ if hair.appearance is not None else None,
                       "gl_prepare": app.renderer.prepare_backend, "lod_pixels": app.renderer.lod_pixels,
                       "extent_alpha": round(app.renderer.extent_alpha, 5),
                       "draw_chunks": app.renderer.draw_chunks, "cpu_seconds": round(cpu, 4),
                       "synced_seconds": round(synced, 4),
                       "load_average": [round(load0, 2), round(os.getloadavg()[0], 2)], "target_per_second": 10,
                       **{f"{k}_seconds": round(v / frames, 4) for k, v in parts.items()}},
            "seconds": secs, "per_second": 1.0 / secs, "baseline": None, "ratio": None}


def bench_live_learned(strands: int = 2000, body_gaussians: int = 20000, size: tuple[int, int] = (640, 360),
                       frames: int = 10) -> list[dict]:
    """Live mode with the shipped learned hair at ``strands`` rendered strands on the toy avatar's
    ``body_gaussians``; the **mean** frame time over ``frames`` frames after a warm-up (not the
    best: a frame rate is what a user sees), ``cpu_seconds`` per frame (all threads) and the load
    average before / after, with the split of the frame (:func:`_live_learned_row`). Four rows, same
    scene, same run:

        viewer_live_learned_<S>k_<W>x<H>            the SDK and viewer defaults: fast Stage I, fast Stage II
                                                    (:class:`~dgh_avatar.fast_appearance.FastHairAppearance`),
                                                    numba GL prepare, the viewer's hair level of detail
                                                    (``lod_pixels`` 6, :mod:`dgh_avatar.viewer.gl_lod`),
                                                    pipelined frames and a single-threaded step
                                                    (:mod:`dgh_avatar.viewer.app`). Baseline: the reference row.
        viewer_live_learned_exact_<S>k_<W>x<H>      the same without the viewer's approximations (every
                                                    Gaussian drawn, ``lod_pixels`` 0; quads to alpha 1/255)
        viewer_live_learned_reference_<S>k_<W>x<H>  the same with the reference Stage II (the paper-sized
                                                    model every frame) and the torch GL prepare
                                                    (``frames // 2`` frames: it is slow)
        viewer_render_learned_<S>k_<W>x<H>          render only (a still frame of the same scene, default prepare)
    """
    from dgh_avatar.pretrained import load_demo_avatar

    W, H = size
    tag = f"{strands // 1000}k_{W}x{H}"
    avatar = load_demo_avatar("straight", strands=strands, body_gaussians=body_gaussians)
    hair = avatar.layers["hair"]
    fast = _live_learned_row(avatar, size, frames, f"viewer_live_learned_{tag}", "live")
    exact = _live_learned_row(avatar, size, frames, f"viewer_live_learned_exact_{tag}", "live", exact=True)
    render = _live_learned_row(avatar, size, frames, f"viewer_render_learned_{tag}", "render_only")
    fast_app = hair.appearance
    hair.appearance = getattr(fast_app, "reference", fast_app)  # the opt-out: the reference path
    try:
        ref = _live_learned_row(avatar, size, max(2, frames // 2), f"viewer_live_learned_reference_{tag}", "live",
                                prepare_backend="torch", exact=True)
    finally:
        hair.appearance = fast_app
    fast["baseline"], fast["ratio"] = ref["name"], ref["seconds"] / fast["seconds"]
    exact["baseline"], exact["ratio"] = ref["name"], ref["seconds"] / exact["seconds"]
    return [fast, exact, ref, render]


def lod_accuracy(strands: int = 2000, size: tuple[int, int] = (640, 360)) -> list[dict]:
    """The viewer's approximations against its exact path, same pose and view: the learned toy avatar,
    3 head poses (yaw -25, 0, 20 deg) x 6 views (front, 60 deg, back, above-behind, half and twice the
    framed distance), frames without the overlay. PSNR (dB, 8-bit frames) of the viewer default (hair LOD
    + quad extent) and of the extent alone, each against ``lod_pixels`` 0 with extent 1/255."""
    from dgh_avatar.pretrained import load_demo_avatar
    from dgh_avatar.render.reference import ALPHA_MIN
    from dgh_avatar.viewer.app import DEFAULT_EXTENT_ALPHA, DEFAULT_LOD_PIXELS, offscreen_app
    from dgh_avatar.viewer.sources import LiveSource

    avatar = load_demo_avatar("straight", strands=strands, body_gaussians=20000)
    src = LiveSource(avatar)
    app = offscreen_app(src, size)
    app.overlay_enabled = False
    r = app.renderer

    def image(lod, extent):
        r.lod_pixels, r.extent_alpha = lod, extent
        app._last_key = None
        app.render_frame(0.0)
        return app.read_pixels().astype(np.float64) / 255.0

    def psnr(a, b):
        return float(10 * np.log10(1.0 / max(float(np.mean((a - b) ** 2)), 1e-30)))

    cfgs = {"default": (DEFAULT_LOD_PIXELS, DEFAULT_EXTENT_ALPHA), "extent_only": (0.0, DEFAULT_EXTENT_ALPHA)}
    scores = {k: [] for k in cfgs}
    step = src.frame
    for yaw in (-25.0, 0.0, 20.0):
        src.frame = step
        app.controls.set_head(yaw, 0.0)
        app.render_frame(1 / 30)  # steps the hair; then this frame from every view
        frame = app._frame
        src.frame = lambda index=0, pose=None, f=frame: f
        for az, el, zoom in ((0, 10, 1.0), (60, 10, 1.0), (180, 10, 1.0), (-120, 30, 1.0), (0, 10, 0.5), (30, 0, 2.0)):
            v = app.controls.view
            v.azimuth, v.elevation, v.distance = az, el, app.controls.home.distance * zoom
            ref = image(0.0, ALPHA_MIN)
            for k, c in cfgs.items():
                scores[k].append(psnr(image(*c), ref))
    src.frame = step
    app.release()
    W, H = size
    return [{"name": f"viewer_lod_accuracy_{k}_{W}x{H}",
             "params": {"strands": strands, "resolution": [W, H], "lod_pixels": cfgs[k][0],
                        "extent_alpha": round(cfgs[k][1], 5), "views": len(v_), "psnr_min": round(min(v_), 2),
                        "psnr_mean": round(float(np.mean(v_)), 2)},
             "seconds": None, "per_second": None, "baseline": None, "ratio": None} for k, v_ in scores.items()]


def variants(frames: int = 12) -> list[dict]:
    """Live learned 2k-strand frames under each of the viewer's speed settings turned off one at a time,
    and with the opt-in deferred display pass (``ViewerApp.defer_display``) on, in one process (mean
    of ``frames`` frames, wall and CPU): what each contributes here."""
    import os

    from dgh_avatar.pretrained import load_demo_avatar
    from dgh_avatar.render.reference import ALPHA_MIN
    from dgh_avatar.viewer.app import offscreen_app
    from dgh_avatar.viewer.sources import LiveSource

    avatar = load_demo_avatar("straight", strands=2000, body_gaussians=20000)
    cases = [("default", {}), ("process_threads_step", {"step_threads": None}), ("one_draw", {"draw_chunks": 1}),
             ("synced", {"sync_timings": True}), ("deferred_display", {"defer_display": True}),
             ("none", {"sync_timings": True, "draw_chunks": 1, "step_threads": None, "lod_pixels": 0.0,
                       "extent_alpha": ALPHA_MIN})]
    rows = []
    for name, c in cases:
        app = offscreen_app(LiveSource(avatar), (640, 360), **{k: c[k] for k in ("lod_pixels", "extent_alpha") if k in c})
        app.renderer.draw_chunks = c.get("draw_chunks", app.renderer.draw_chunks)
        app.sync_timings = c.get("sync_timings", app.sync_timings)
        app.step_threads = c.get("step_threads", app.step_threads)
        app.defer_display = c.get("defer_display", app.defer_display)  # opt-in (viewer.app.DEFER_DISPLAY)
        yaw = [0.0]

        def frame():
            yaw[0] = (yaw[0] + 3.0) % 60.0 - 30.0
            app.controls.set_head(yaw[0], 0.0)
            app.render_frame(1 / 30)

        frame()
        frame()
        app.finish()
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(frames):
            frame()
        app.finish()
        secs, cpu = (time.perf_counter() - t0) / frames, (time.process_time() - c0) / frames
        app.release()
        rows.append({"name": f"viewer_live_variant_{name}", "params": {"changed": {k: v for k, v in c.items()},
                     "cpu_seconds": round(cpu, 4), "load_average": round(os.getloadavg()[0], 2), "frames_timed": frames},
                     "seconds": secs, "per_second": 1.0 / secs, "baseline": "viewer_live_variant_default", "ratio": None})
        print(f"{rows[-1]['name']:40s} {secs * 1000:7.1f} ms ({1 / secs:5.2f} fps, {cpu * 1000:.0f} CPU ms)", file=sys.stderr)
    for r in rows:
        r["ratio"] = rows[0]["seconds"] / r["seconds"]
    return rows


def run(quick: bool = False, repeat: int = 3) -> list[dict]:
    """The rows (``dgh bench`` calls ``run(quick)``)."""
    if quick:
        jobs = [(20_000, (640, 360)), (50_000, (640, 360))]
    else:
        jobs = [(100_000, (1280, 720)), (500_000, (1280, 720))]
    rows = bench_live_learned(frames=5 if quick else 10)
    for r in rows:
        print(f"{r['name']:44s} {r['seconds'] * 1000:8.1f} ms  ({r['per_second']:5.2f} fps, "
              f"{r['params']['cpu_seconds'] * 1000:.0f} CPU ms)", file=sys.stderr)
    for n, size in jobs:
        rows += bench_size(n, size, repeat)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="20k and 50k Gaussians at 640x360")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", metavar="FILE", help="also write the JSON here")
    ap.add_argument("--lod-accuracy", action="store_true",
                    help="only the PSNR of the viewer's LOD / quad extent against its exact path (lod_accuracy)")
    ap.add_argument("--variants", action="store_true",
                    help="only the live frame with each viewer speed setting turned off in turn (variants)")
    a = ap.parse_args(argv)
    if a.lod_accuracy or a.variants:
        res = {"rows": (lod_accuracy() if a.lod_accuracy else []) + (variants() if a.variants else [])}
    else:
        res = {"rows": run(a.quick, a.repeat)}
    text = json.dumps(res, indent=2)
    print(text)
    if a.json:
        Path(a.json).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
