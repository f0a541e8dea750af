"""The Python API inside a render loop: a toy avatar with a groom, driven frame by frame.

    python examples/api_render_loop.py --out /tmp/loop --frames 30

Each frame gives one merged GaussianCloud (body + hair, ``extras["layer"]``); here every
10th frame is written as a 3DGS PLY and a preview PNG. Swap ``RigidHairLayer`` for a learned
hair layer once checkpoints are available; the loop does not change.
"""
import argparse
from pathlib import Path

from dgh_avatar import Camera, random_motion
from dgh_avatar.adapters import write_ply
from dgh_avatar.layer import LayeredAvatar, RigidHairLayer
from dgh_avatar.render.preview import render_preview, save_png
from dgh_avatar.toy import make_groom, toy_body_gaussians


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="loop_out")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--style", default="wavy")
    a = ap.parse_args()
    out = Path(a.out)

    avatar = LayeredAvatar(toy_body_gaussians(count=15000), {"hair": RigidHairLayer(make_groom(a.style, num_strands=800))})
    camera = Camera.orbit([0, 1.45, 0], 1.4, azimuth_deg=30, elevation_deg=10, width=320, height=320)
    avatar.reset()
    for i, pose in enumerate(random_motion(a.frames, fps=30, seed=2)):
        cloud = avatar.frame(pose)  # the per-frame call a pipeline makes
        if i % 10 == 0:
            write_ply(out / f"frame_{i:04d}.ply", cloud)
            save_png(out / f"frame_{i:04d}.png", render_preview(cloud, camera))
    print(f"wrote {out}/frame_*.ply and .png")


if __name__ == "__main__":
    main()
