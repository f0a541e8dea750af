"""BVH-driven animation: head and neck rotation from a motion-capture file drive the avatar's hair.

    python examples/bvh_animation.py path/to/clip.bvh --out /tmp/bvh_out [--frames 60] [--model rigid]

The head/neck rotation is read relative to the chest (Mixamo and CMU joint names are found
automatically; ``--joint`` picks one), resampled to 30 fps, and applied about the avatar's neck
pivot. The result is a PLY per frame, the strands, an MP4 and a report (``dgh_avatar.animate``).
The same through the CLI:  dgh animate --motion clip.bvh --out /tmp/bvh_out
"""
import argparse
import json

from dgh_avatar.adapters import read_bvh_head_motion
from dgh_avatar.animate import animate_to_folder, write_report
from dgh_avatar.pretrained import load_demo_avatar


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("bvh")
    ap.add_argument("--out", default="bvh_out")
    ap.add_argument("--frames", type=int, default=None, help="use only the first N frames")
    ap.add_argument("--joint", default=None)
    ap.add_argument("--model", default="auto", choices=("auto", "learned", "rigid"))
    ap.add_argument("--strands", type=int, default=1000)
    a = ap.parse_args()

    print(f"reading {a.bvh}, loading the shipped hair ...", flush=True)
    motion = read_bvh_head_motion(a.bvh, joint=a.joint, fps=30.0)
    if a.frames:
        motion = motion.slice(0, a.frames)
    avatar = load_demo_avatar("straight", strands=a.strands, model=a.model, body_gaussians=15000)
    # progress: the sizes and the expected time once the first frame is computed, then a bar; a previous
    # run in --out is replaced whole (dgh_avatar/run_folder.py); the INCOMPLETE marker comes down with report.json
    report = animate_to_folder(avatar, motion, a.out, video=True, preview=True, video_size=320, finish=False,
                               command="examples/bvh_animation.py", describe={"motion": {"source": a.bvh, "frames": len(motion), "fps": motion.fps}})
    write_report(f"{a.out}/report.json", report)
    print(json.dumps({k: report[k] for k in ("frames", "outputs", "metrics")}, indent=1))


if __name__ == "__main__":
    main()
