"""Stage II benchmarks: appearance inference (strands -> hair Gaussians) and inference + render per frame.

Rows follow ``dgh bench``'s schema: ``{"name", "params", "seconds", "per_second", "baseline", "ratio"}``;
``seconds`` is the best of ``--repeat`` wall-clock runs (the machine is often shared), ``per_second``
frames per second. The demo groom is the toy straight groom (2000 strands x 24 vertices, 46k
Gaussians) seen by the front camera of an appearance rig. The model is the shipped checkpoint
``dgh_avatar/checkpoints/appearance_straight.pt`` when present, else a freshly initialised
``cpu``-preset model (same architecture and cost; ``params["model"]`` says which).
``ratio`` of a render row is relative to the inference-only row (inference share of a frame);
``params["cpu_seconds"]`` is the process CPU time of the best run (less sensitive to a shared machine).

``appearance_fast_infer_2k_strands``: the fast path (:mod:`dgh_avatar.fast_appearance`), baseline the
reference inference row. ``--fast-accuracy`` adds ``appearance_fast_accuracy_stride<k>`` rows: the
fast path's PSNR against the reference on held-out poses and views (:func:`fast_accuracy`).

    python benchmarks/bench_appearance.py [--quick] [--json FILE] [--repeat N] [--fast-accuracy]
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

from dgh_avatar.camera import Camera  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_render import best_of  # noqa: E402  (one timing helper for every bench)

CKPT = Path(__file__).resolve().parents[1] / "dgh_avatar" / "checkpoints" / "appearance_straight.pt"


def demo_appearance():
    """(HairAppearance, description) of the shipped model or a fresh cpu-preset one."""
    from dgh_avatar.appearance import HairAppearance

    if CKPT.is_file():
        return HairAppearance.from_checkpoint(CKPT), f"shipped {CKPT.name}"
    from dgh_avatar.models.appearance import appearance_preset, build_appearance_model
    from dgh_avatar.models.volumes import head_grid

    cfg = appearance_preset("cpu")
    pts = demo_strands()
    grid = head_grid(pts, pts.reshape(-1, 3).mean(0), cfg.volume_resolution, cfg.volume_padding)
    torch.manual_seed(0)
    model = build_appearance_model(cfg, grid)
    meta = {"num_vertices": 24, "default_view_origin": (pts.reshape(-1, 3).mean(0) + [0, 0, 1.2]).tolist()}
    return HairAppearance(model, cfg, meta), "fresh cpu-preset model (no shipped checkpoint)"


def demo_strands() -> np.ndarray:
    from dgh_avatar.toy import make_groom

    return make_groom("straight", num_strands=2000, num_vertices=24, seed=0).points.astype(np.float32)


def run(quick: bool = False, repeat: int = 3) -> list[dict]:
    from dgh_avatar.render.rasterize import render_cloud

    app, desc = demo_appearance()
    pts = demo_strands()
    centre = 0.5 * (pts.reshape(-1, 3).min(0) + pts.reshape(-1, 3).max(0))
    radius = float(np.linalg.norm(pts.reshape(-1, 3) - centre, axis=1).max())
    dist = 1.15 * radius / np.sin(np.radians(15))
    params = {"groom": "toy straight", "strands": int(pts.shape[0]), "vertices": int(pts.shape[1]),
              "gaussians": int(pts.shape[0] * (pts.shape[1] - 1)), "model": desc, "preset": app.cfg.preset,
              "method": app.cfg.method, "torch_threads": torch.get_num_threads()}
    rows = []
    cam0 = Camera.orbit(centre, dist, 30.0, 10.0, width=256, height=256, fov_y_deg=30.0)
    origin = cam0.position.numpy()
    roots = pts[:, 0]  # the bench strands are the canonical groom: their roots are the canonical roots
    sec, cpu = best_of(lambda: app.gaussians(pts, view_origin=origin, roots=roots), repeat)
    base = "appearance_infer_2k_strands"
    rows.append({"name": base, "params": dict(params, cpu_seconds=cpu), "seconds": sec, "per_second": 1.0 / sec,
                 "baseline": None, "ratio": None})
    print(f"{base:42s} {sec * 1000:9.1f} ms", file=sys.stderr)
    from dgh_avatar.fast_appearance import FastHairAppearance

    fast = FastHairAppearance(app, pts)
    fs, fcpu = best_of(lambda: fast.gaussians(pts, view_origin=origin), repeat)
    rows.append({"name": "appearance_fast_infer_2k_strands",
                 "params": dict(params, cpu_seconds=fcpu, features=fast.config.features,
                                segment_stride=fast.config.segment_stride, precision=fast.precision),
                 "seconds": fs, "per_second": 1.0 / fs, "baseline": base, "ratio": sec / fs})
    print(f"{'appearance_fast_infer_2k_strands':42s} {fs * 1000:9.1f} ms  (x{sec / fs:.1f})", file=sys.stderr)
    for res in ([256] if quick else [256, 512]):
        cam = Camera.orbit(centre, dist, 30.0, 10.0, width=res, height=res, fov_y_deg=30.0)

        def frame(cam=cam):
            cloud = app.gaussians(pts, view_origin=cam.position.numpy(), roots=roots)
            with torch.no_grad():
                render_cloud(cloud, cam, background=torch.ones(3), return_depth=False)

        s, cpu = best_of(frame, repeat)
        name = f"appearance_frame_{res}px_2k_strands"
        rows.append({"name": name, "params": dict(params, resolution=res, render="fast rasterizer (CPU)", cpu_seconds=cpu),
                     "seconds": s, "per_second": 1.0 / s, "baseline": base, "ratio": sec / s})
        print(f"{name:42s} {s * 1000:9.1f} ms", file=sys.stderr)
    return rows


def fast_accuracy(strands: int = 2000, frames: int = 6, size: int = 160, strides=(1, 2, 3, 4),
                  seed: int = 123) -> list[dict]:
    """Accuracy of :class:`~dgh_avatar.fast_appearance.FastHairAppearance` against the reference path:
    the shipped straight hair layer on a held-out random motion (``seed``; every 4th of ``4 frames``
    frames), each frame seen from another camera of an orbit (-40..40 deg), software-rendered at
    ``size``^2. PSNR (dB) of the fast path's image vs the reference's, the scene (toy body + hair)
    and the hair alone; ``seconds`` is the fast path's mean CPU time per frame in this run."""
    from dgh_avatar.fast_appearance import FastAppearanceConfig, FastHairAppearance
    from dgh_avatar.gaussians import merge_layers
    from dgh_avatar.layer import skin_head
    from dgh_avatar.motion import random_motion
    from dgh_avatar.pretrained import load_demo_avatar
    from dgh_avatar.render.rasterize import render_cloud

    avatar = load_demo_avatar("straight", strands=strands, body_gaussians=20000)
    hair = avatar.layers["hair"]
    ref = getattr(hair.appearance, "reference", hair.appearance)
    motion = random_motion(4 * frames, fps=30, seed=seed)
    avatar.reset()
    seq = [(t, hair.dynamics.step(motion[t])) for t in range(len(motion))][3::4]
    fasts = {k: FastHairAppearance(ref, hair.canonical, FastAppearanceConfig(segment_stride=k)) for k in strides}

    def img(c, cam):
        return render_cloud(c, cam, backend="fast", return_depth=False).rgb.numpy()

    def psnr(a, b):
        return float(-10 * np.log10(max(float(np.mean((a - b) ** 2)), 1e-12)))

    scene = {k: [] for k in strides}
    alone = {k: [] for k in strides}
    cpu = {k: 0.0 for k in strides}
    for j, (t, pts) in enumerate(seq):
        cam = Camera.orbit([0.0, 1.5, 0.0], 1.2, -40 + 80 * j / max(1, len(seq) - 1), 10.0, width=size, height=size,
                           fov_y_deg=40)
        o = cam.position.numpy()
        body = skin_head(avatar.body, motion[t])
        rc = ref.gaussians(pts, view_origin=o, pose=motion[t])
        ir, ih = img(merge_layers([("body", body), ("hair", rc)])[0], cam), img(rc, cam)
        for k, f in fasts.items():
            f.gaussians(pts, view_origin=o)  # warm (numba compile on the first call)
            c0 = time.process_time()
            fc = f.gaussians(pts, view_origin=o)
            cpu[k] += time.process_time() - c0
            scene[k].append(psnr(img(merge_layers([("body", body), ("hair", fc)])[0], cam), ir))
            alone[k].append(psnr(img(fc, cam), ih))
    return [{"name": f"appearance_fast_accuracy_stride{k}", "params": {
        "strands": strands, "frames": len(seq), "resolution": size, "segment_stride": k, "precision": fasts[k].precision,
        "features": fasts[k].config.features, "psnr_scene_min": round(min(scene[k]), 2),
        "psnr_scene_mean": round(float(np.mean(scene[k])), 2), "psnr_hair_min": round(min(alone[k]), 2),
        "psnr_hair_mean": round(float(np.mean(alone[k])), 2), "motion_seed": seed},
        "seconds": cpu[k] / len(seq), "per_second": len(seq) / cpu[k], "baseline": None, "ratio": None} for k in strides]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="only 256^2")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fast-accuracy", action="store_true",
                    help="also measure the fast path's PSNR against the reference (held-out poses and views; minutes)")
    a = ap.parse_args(argv)
    torch.manual_seed(a.seed)
    res = {"rows": run(a.quick, a.repeat) + (fast_accuracy() if a.fast_accuracy else [])}
    text = json.dumps(res, indent=2)
    print(text)
    if a.json:
        from dgh_avatar.io_utils import atomic_write

        with atomic_write(a.json) as tmp:
            tmp.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
