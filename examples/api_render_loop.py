"""The Python API inside a render loop: the toy avatar with dynamic hair, driven frame by frame.

    python examples/api_render_loop.py --out /tmp/loop --frames 30 [--model rigid]

``load_demo_avatar`` builds the toy avatar with the shipped hair checkpoints (``--model auto``: the
learned hair when the checkpoints are in the package, else the rigid layer). Each frame gives one
merged GaussianCloud (body + hair, ``extras["layer"]``); every 10th frame is written as a 3DGS PLY
and rendered with the software 3DGS rasterizer. The hair's view-dependent appearance is evaluated
for the camera you render from: set ``view_origin`` before stepping.
"""
import argparse
from pathlib import Path

import torch

from dgh_avatar import Camera, random_motion
from dgh_avatar.adapters import write_ply
from dgh_avatar.pretrained import load_demo_avatar
from dgh_avatar.render.preview import save_png
from dgh_avatar.render.rasterize import render_cloud, to_uint8


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="loop_out")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--style", default="straight")
    ap.add_argument("--model", default="auto", choices=("auto", "learned", "rigid"))
    ap.add_argument("--strands", type=int, default=800, help="rendered strands")
    a = ap.parse_args()
    out = Path(a.out)

    avatar = load_demo_avatar(a.style, strands=a.strands, model=a.model, body_gaussians=15000)
    hair = avatar.layers["hair"]
    print(f"hair layer: {type(hair).__name__}, {hair.num_strands if hasattr(hair, 'num_strands') else hair.groom.num_strands} strands")
    avatar.reset()  # frames must come in order: the learned layer is recurrent
    for i, pose in enumerate(random_motion(a.frames, fps=30, seed=2)):
        camera = Camera.orbit([0, 1.45, 0], 1.4, azimuth_deg=20 + i, elevation_deg=10, width=320, height=320)
        if hasattr(hair, "view_origin"):
            hair.view_origin = camera.position.numpy()
        cloud = avatar.frame(pose)  # the per-frame call a pipeline makes
        if i % 10 == 0:
            write_ply(out / f"frame_{i:04d}.ply", cloud)
            with torch.no_grad():
                rgb = render_cloud(cloud, camera, background=(1.0, 1.0, 1.0), return_depth=False).rgb
            save_png(out / f"frame_{i:04d}.png", to_uint8(rgb))
    print(f"wrote {out}/frame_*.ply and .png")


if __name__ == "__main__":
    main()
