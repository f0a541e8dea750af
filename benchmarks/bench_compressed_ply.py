"""Compact Gaussian sequences: size, time and render error of SuperSplat compressed PLY on the demo.

One pass over the demo (toy avatar + shipped hair layer, random head motion, the defaults of ``dgh demo``)
writes three versions of every frame and compares them:

- ``frames/``: the Inria-layout PLY per frame that ``dgh animate`` writes (the reference);
- ``compressed/``: the same merged frame as a compressed PLY (``write_compressed_ply``, extras dropped);
- ``layered/``: :func:`export_layered_sequence`: the body once (compressed), the hair per frame (compressed).

Sizes count the Gaussian files only (the strands npz is the same for all three). PSNR is measured on renders
by the project's software rasterizer (``render_cloud``, the demo's video camera, white background) of the
decoded files against the reference files, on ``--psnr-frames`` frames spread over the sequence. Timings:
seconds per frame to write each version (the avatar step is excluded) and to read + rebuild a frame.

    python benchmarks/bench_compressed_ply.py [--frames 60] [--out DIR] [--json FILE] [--psnr-frames 6]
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


def folder_bytes(files) -> int:
    return int(sum(Path(f).stat().st_size for f in files))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60, help="frames of head motion (default 60, as dgh demo)")
    ap.add_argument("--strands", type=int, default=None, help="rendered strands (default: the model's guides)")
    ap.add_argument("--body-gaussians", type=int, default=20000, help="toy body Gaussians (default 20000)")
    ap.add_argument("--psnr-frames", type=int, default=6, help="frames rendered for PSNR (default 6)")
    ap.add_argument("--size", type=int, default=384, help="render size in pixels (default 384, the demo video)")
    ap.add_argument("--out", default="/tmp/dgh_bench_compressed", help="scratch folder (default /tmp/...)")
    ap.add_argument("--json", default=None, help="write the results as JSON")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)

    from dgh_avatar.adapters.compressed_ply import export_layered_sequence, read_layered_sequence, write_compressed_ply
    from dgh_avatar.adapters.ply import read_ply, write_ply
    from dgh_avatar.animate import default_cameras
    from dgh_avatar.layer import HEAD_WEIGHT_KEY
    from dgh_avatar.metrics import psnr
    from dgh_avatar.motion import random_motion
    from dgh_avatar.pretrained import load_demo_avatar
    from dgh_avatar.render.rasterize import render_cloud

    out = Path(a.out)
    dirs = {k: out / k for k in ("frames", "compressed", "layered")}
    for d in dirs.values():
        d.mkdir(parents=True, exist_ok=True)
    avatar = load_demo_avatar("straight", strands=a.strands, body_gaussians=a.body_gaussians, seed=a.seed)
    motion = random_motion(a.frames, fps=30, seed=a.seed)
    ref_files, comp_files, t_ref, t_comp = [], [], [], []

    def on_frame(i, cloud, frames):
        drop = ("strand", "segment", HEAD_WEIGHT_KEY)  # as LayeredAvatar.export_sequence
        c = type(cloud)(cloud.means, cloud.quats, cloud.log_scales, cloud.logit_opacities, cloud.sh,
                        {k: v for k, v in cloud.extras.items() if k not in drop}, cloud.normals)
        p = dirs["frames"] / f"frame_{i:05d}.ply"
        t = time.perf_counter()
        write_ply(p, c)
        t_ref.append(time.perf_counter() - t)
        q = dirs["compressed"] / f"frame_{i:05d}.ply"
        t = time.perf_counter()
        write_compressed_ply(q, c)
        t_comp.append(time.perf_counter() - t)
        ref_files.append(p)
        comp_files.append(q)

    t0 = time.perf_counter()
    rec = export_layered_sequence(avatar, motion, dirs["layered"], on_frame=on_frame)
    total = time.perf_counter() - t0
    layered_gauss = [f for f in rec.files] + [dirs["layered"] / "motion.npz"]
    if (dirs["layered"] / "body_skin.npz").exists():
        layered_gauss.append(dirs["layered"] / "body_skin.npz")
    seq = read_layered_sequence(dirs["layered"])
    cam = default_cameras(size=a.size)["video"]
    picks = np.unique(np.linspace(0, a.frames - 1, a.psnr_frames).round().astype(int))
    rows = []
    t_read_layered, t_read_comp = [], []

    def render(c):
        with torch.no_grad():
            return render_cloud(c, cam, background=(1.0, 1.0, 1.0), return_depth=False).rgb

    for i in picks:
        ref = render(read_ply(ref_files[i]))
        t = time.perf_counter()
        comp = read_ply(comp_files[i])
        t_read_comp.append(time.perf_counter() - t)
        t = time.perf_counter()
        lay = seq.frame(int(i))
        t_read_layered.append(time.perf_counter() - t)
        rows.append({"frame": int(i), "psnr_compressed": psnr(render(comp), ref), "psnr_layered": psnr(render(lay), ref)})
    ref_b, comp_b, lay_b = folder_bytes(ref_files), folder_bytes(comp_files), folder_bytes(layered_gauss)
    res = {
        "what": "demo sequence (dgh demo defaults): Inria PLY frames vs compressed PLY frames vs layered compressed",
        "frames": a.frames, "gaussians_per_frame": seq.manifest["gaussians_per_frame"],
        "gaussians": seq.manifest["gaussians"], "sh_degree": seq.manifest["sh_degree"],
        "bytes": {"ply_frames": ref_b, "compressed_frames": comp_b, "layered_compressed": lay_b},
        "mb_per_frame": {"ply_frames": ref_b / a.frames / 1e6, "compressed_frames": comp_b / a.frames / 1e6,
                         "layered_compressed": lay_b / a.frames / 1e6},
        "ratio": {"compressed_frames": ref_b / comp_b, "layered_compressed": ref_b / lay_b},
        "seconds_per_frame": {"write_ply": float(np.mean(t_ref)), "write_compressed": float(np.mean(t_comp)),
                              "read_compressed": float(np.mean(t_read_comp)),
                              "read_layered_frame": float(np.mean(t_read_layered))},
        "export_layered_total_seconds": total,
        "psnr_db": {"compressed_min": min(r["psnr_compressed"] for r in rows),
                    "compressed_mean": float(np.mean([r["psnr_compressed"] for r in rows])),
                    "layered_min": min(r["psnr_layered"] for r in rows),
                    "layered_mean": float(np.mean([r["psnr_layered"] for r in rows]))},
        "per_frame": rows,
        "render": {"size": a.size, "camera": "demo video camera", "background": "white"},
    }
    print(json.dumps(res, indent=2))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
