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
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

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


def bench_live_learned(strands: int = 2000, body_gaussians: int = 20000, size: tuple[int, int] = (640, 360),
                       frames: int = 10) -> dict:
    """``viewer_live_learned_<S>k_<W>x<H>``: live mode with the shipped learned hair (the SDK default:
    the fast Stage I path, the Stage II appearance model) at ``strands`` rendered strands on the toy
    avatar's ``body_gaussians``: the **mean** frame time over ``frames`` frames after a warm-up (not the
    best: a frame rate is what a user sees), with the split of the hair step."""
    from dgh_avatar.pretrained import load_demo_avatar
    from dgh_avatar.viewer.app import offscreen_app
    from dgh_avatar.viewer.sources import LiveSource

    avatar = load_demo_avatar("straight", strands=strands, body_gaussians=body_gaussians)
    hair = avatar.layers["hair"]
    live = offscreen_app(LiveSource(avatar), size)
    live.sync_timings = True
    state = {"yaw": 0.0}
    parts: dict[str, float] = {}

    def frame():
        state["yaw"] = (state["yaw"] + 3.0) % 60.0 - 30.0
        live.controls.set_head(state["yaw"], 0.0)
        live.render_frame(1 / 30)

    frame()
    t0 = time.perf_counter()
    for _ in range(frames):
        frame()
        for k, v in list(live.timings.items()) + [("hair_" + k, v) for k, v in getattr(hair, "timings", {}).items()]:
            parts[k] = parts.get(k, 0.0) + float(v)
    secs = (time.perf_counter() - t0) / frames
    live.release()
    W, H = size
    import os

    return {"name": f"viewer_live_learned_{strands // 1000}k_{W}x{H}",
            "params": {"strands": strands, "body_gaussians": body_gaussians, "resolution": [W, H], "frames_timed": frames,
                       "stage1": type(getattr(hair, "dynamics", hair)).__name__,
                       "appearance": getattr(hair, "appearance", None) is not None,
                       "load_average": round(os.getloadavg()[0], 2), "target_per_second": 10,
                       **{f"{k}_seconds": round(v / frames, 4) for k, v in parts.items()}},
            "seconds": secs, "per_second": 1.0 / secs, "baseline": None, "ratio": None}


def run(quick: bool = False, repeat: int = 3) -> list[dict]:
    """The rows (``dgh bench`` calls ``run(quick)``)."""
    if quick:
        jobs = [(20_000, (640, 360)), (50_000, (640, 360))]
    else:
        jobs = [(100_000, (1280, 720)), (500_000, (1280, 720))]
    rows = [bench_live_learned(frames=5 if quick else 10)]
    print(f"{rows[0]['name']:36s} {rows[0]['seconds'] * 1000:8.1f} ms  ({rows[0]['per_second']:5.2f} fps)", file=sys.stderr)
    for n, size in jobs:
        rows += bench_size(n, size, repeat)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="20k and 50k Gaussians at 640x360")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", metavar="FILE", help="also write the JSON here")
    a = ap.parse_args(argv)
    res = {"rows": run(a.quick, a.repeat)}
    text = json.dumps(res, indent=2)
    print(text)
    if a.json:
        Path(a.json).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
