"""The Python API inside a render loop: the toy avatar with dynamic hair, driven frame by frame.

    python examples/api_render_loop.py --out /tmp/loop --frames 30 [--model rigid]

``load_demo_avatar`` builds the toy avatar with the shipped hair checkpoints (``--model auto``: the
learned hair when the checkpoints are in the package, else the rigid layer). Each frame gives one
merged GaussianCloud (body + hair, ``extras["layer"]``); every 10th frame is written as a 3DGS PLY
and rendered with the software 3DGS rasterizer. The hair's view-dependent appearance is evaluated
for the camera you render from: set ``view_origin`` before stepping.

Time: it prints its set-up stages, the first frame's time with an estimate for all frames, and
progress every 5 frames. Measured at the defaults (30 frames, 800 learned strands) on the 2-core
machine at load average 25 (session 30, ~7 jobs sharing it): 220 s in all, 39 s of set-up
(imports 21 s), then about 5 s a frame. An idle machine is several times faster; ``--model rigid``
skips the hair networks. ``dgh view OUT`` plays the written frames (manifest.json).
"""
import argparse
import time
from pathlib import Path

t_start = time.perf_counter()
print("loading torch and dgh_avatar ...", flush=True)  # the imports below take seconds on a busy machine

import torch  # noqa: E402

from dgh_avatar import Camera, random_motion  # noqa: E402
from dgh_avatar.adapters import write_ply  # noqa: E402
from dgh_avatar.io_utils import write_json  # noqa: E402
from dgh_avatar.pretrained import load_demo_avatar  # noqa: E402
from dgh_avatar.progress import format_seconds  # noqa: E402
from dgh_avatar.render.preview import save_png  # noqa: E402
from dgh_avatar.render.rasterize import render_cloud, to_uint8  # noqa: E402
from dgh_avatar.run_folder import finish_run, start_run  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description="The API in a render loop (module docstring).")
    ap.add_argument("--out", default="loop_out", help="output folder, relative to the current one (default loop_out)")
    ap.add_argument("--frames", type=int, default=30, help="frames of the random head motion, 30 fps (default 30)")
    ap.add_argument("--style", default="straight", help="shipped groom: straight or ponytail (default straight)")
    ap.add_argument("--model", default="auto", choices=("auto", "learned", "rigid"), help="hair model (default auto)")
    ap.add_argument("--strands", type=int, default=800, help="rendered strands (default 800)")
    ap.add_argument("--force", action="store_true", help="replace files of these names that no dgh run wrote (default: refuse)")
    a = ap.parse_args()
    out = Path(a.out)
    # the SDK's run-folder rule (dgh_avatar/run_folder.py): a previous run here is replaced whole, and
    # the INCOMPLETE marker stays up until the manifest is written, so a Ctrl-C never leaves a mix
    start_run(out, "examples/api_render_loop.py", force=a.force)

    print(f"building the toy avatar and loading the {a.style} hair ({format_seconds(time.perf_counter() - t_start)} so far) ...",
          flush=True)
    avatar = load_demo_avatar(a.style, strands=a.strands, model=a.model, body_gaussians=15000)
    hair = avatar.layers["hair"]
    print(f"hair layer: {type(hair).__name__}, {hair.num_strands} strands"
          f" (set-up took {format_seconds(time.perf_counter() - t_start)})", flush=True)
    written = []
    avatar.reset()  # frames must come in order: the learned layer is recurrent
    t_loop = time.perf_counter()
    for i, pose in enumerate(random_motion(a.frames, fps=30, seed=2)):
        camera = Camera.orbit([0, 1.45, 0], 1.4, azimuth_deg=20 + i, elevation_deg=10, width=320, height=320)
        hair.view_origin = camera.position.numpy()  # every layer has one (dgh_avatar.layer.Layer)
        cloud = avatar.frame(pose)  # the per-frame call a pipeline makes
        if i % 10 == 0:
            write_ply(out / f"frame_{i:04d}.ply", cloud)
            with torch.no_grad():
                rgb = render_cloud(cloud, camera, background=(1.0, 1.0, 1.0), return_depth=False).rgb
            save_png(out / f"frame_{i:04d}.png", to_uint8(rgb))
            written.append(f"frame_{i:04d}.ply")
        done = time.perf_counter() - t_loop
        if i == 0:  # the first frame (written and rendered) gives the rate
            print(f"frame 1/{a.frames} took {format_seconds(done)}: about {format_seconds(done * a.frames)} for all "
                  f"{a.frames} (every 10th is written and rendered, so the others are faster)", flush=True)
        elif (i + 1) % 5 == 0 or i + 1 == a.frames:
            print(f"frame {i + 1}/{a.frames}: {format_seconds(done)}, about "
                  f"{format_seconds(done / (i + 1) * (a.frames - i - 1))} left", flush=True)
    write_json(out / "manifest.json", {"frames": written, "fps": 30.0 / 10, "layers": avatar.layer_ids,
                                       "format": "3DGS PLY (Inria layout), every 10th frame of the loop"})
    finish_run(out)  # the run is whole: `dgh view {out}` reads it
    print(f"wrote {out}/frame_*.ply and .png in {format_seconds(time.perf_counter() - t_start)}")


if __name__ == "__main__":
    main()
