"""``dgh eval appearance``: the paper's Table 1 (ours vs 3DGS / Gaussian Haircut) and Table 3 (ablations).

Convention:
    Every method renders every image of the appearance dataset's **test split** (an unseen motion
    seen from novel views on a rising orbit) from the dataset's tracked strands of that frame, over
    the dataset's fixed background. Metrics (:data:`dgh_avatar.metrics.IMAGE_UNITS`): PSNR and
    SSIM of the full frame, LPIPS when its weights are installed (else ``null``), and
    ``psnr_mask``: PSNR inside the hair mask (ground-truth coverage > 0.5, dilated by one pixel).
    Per-image values are averaged per groom, and the groom averages are averaged for
    ``methods``. JSON keys (DESIGN.md section 5): ``{"methods": {NAME: {"psnr", "ssim", "lpips",
    "psnr_mask"}}, "grooms": {GROOM: {...}}, ...}``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ..io_utils import atomic_write, write_json, write_png
from ..models.appearance import METHODS

TABLE1 = ("gs3d", "haircut", "full")
TABLE3 = ("no_tangent_blend", "no_blend", "full")
LABELS = {"full": "Ours (full)", "no_blend": "Ours w/o blending", "no_tangent_blend": "Ours w/o tangent & blending",
          "gs3d": "3DGS-style (canonical, propagated)", "haircut": "Gaussian-Haircut-style (canonical, propagated)"}


def hair_region(mask: np.ndarray) -> np.ndarray:
    from scipy.ndimage import binary_dilation

    return binary_dilation(mask > 0.5, structure=np.ones((3, 3), bool))


def evaluate_appearance(runs: dict, split: str = "test", max_images: int | None = None, progress: bool = True,
                        strip_frame: int | None = None) -> tuple[dict, dict]:
    """``runs = {groom: {"data": DIR, "checkpoints": {method: CKPT}}}`` -> (report, strip images).

    strip images: ``{groom: {"gt": [H, W, 3], method: [H, W, 3], ...}}`` of one test image."""
    from ..data.appearance import AppearanceDataset
    from ..metrics import IMAGE_UNITS, lpips, lpips_available, psnr, ssim
    from ..models.checkpoint import build_appearance_from_checkpoint, load_appearance_checkpoint, strands_hash
    from ..render.appearance import VolumeCache, render_output

    report = {"split": split, "units": IMAGE_UNITS, "lpips_available": lpips_available(), "grooms": {}, "methods": {}}
    strips: dict = {}
    for groom, spec in runs.items():
        ds = AppearanceDataset(spec["data"], split)
        # the models' groom is the train split's first frame (train_appearance hashes the same)
        ghash = strands_hash(AppearanceDataset(spec["data"], "train").points[0])
        bg = torch.tensor(ds.config.background, dtype=torch.float32)
        n = len(ds) if max_images is None else min(len(ds), max_images)
        idx = np.unique(np.round(np.linspace(0, len(ds) - 1, n)).astype(int)) if n < len(ds) else np.arange(len(ds))
        sidx = int(idx[len(idx) // 2]) if strip_frame is None else int(strip_frame)
        g = {"data": str(spec["data"]), "images": int(len(idx)), "methods": {}, "checkpoints": {}}
        strips[groom] = {}
        for method, ck_path in spec["checkpoints"].items():
            if not ck_path:
                continue
            ck = load_appearance_checkpoint(ck_path)
            model, cfg = build_appearance_from_checkpoint(ck)
            if cfg.method != method:
                raise ValueError(f"{ck_path}: is a {cfg.method!r} checkpoint, given as {method!r}")
            if ck["meta"].get("groom_hash") not in (None, ghash):
                raise ValueError(f"{ck_path}: trained on strands {ck['meta'].get('groom_hash')}, but {spec['data']} "
                                 f"holds strands {ghash}: a checkpoint of another groom or dataset")
            vols = VolumeCache(model)
            rows = []
            it = idx
            if progress:
                from tqdm import tqdm

                it = tqdm(idx, desc=f"eval {groom} {method}", unit="img", dynamic_ncols=True)
            for i in it:
                s = ds[int(i)]
                with torch.no_grad():
                    o = model(s.points, s.camera.position, volume=vols.get(s.frame, s.points), roots=ds.roots)
                    img = render_output(o, s.camera, bg).rgb.clamp(0, 1).numpy()
                region = hair_region(s.mask)
                lp = lpips(img, s.image)
                rows.append({"index": int(i), "frame": int(s.frame), "view": int(s.view), "psnr": psnr(img, s.image),
                             "ssim": ssim(img, s.image), "lpips": lp,
                             "psnr_mask": psnr(img, s.image, region) if region.any() else None})
                if int(i) == sidx:
                    strips[groom]["gt"] = s.image
                    strips[groom][method] = img
            agg = {}
            for k in ("psnr", "ssim", "lpips", "psnr_mask"):
                vals = [r[k] for r in rows if r[k] is not None]
                agg[k] = float(np.mean(vals)) if vals else None
            g["methods"][method] = {**agg, "per_image": rows, "step": int(ck["step"])}
            g["checkpoints"][method] = {"path": str(ck_path), "step": int(ck["step"]), "preset": cfg.preset}
        report["grooms"][groom] = g
    for method in METHODS:
        per = [g["methods"][method] for g in report["grooms"].values() if method in g["methods"]]
        if not per:
            continue
        report["methods"][method] = {k: (float(np.mean([p[k] for p in per if p[k] is not None]))
                                         if any(p[k] is not None for p in per) else None)
                                     for k in ("psnr", "ssim", "lpips", "psnr_mask")}
    m = report["methods"]
    if "full" in m:
        report["differences"] = {f"full_minus_{b}_psnr": m["full"]["psnr"] - m[b]["psnr"] for b in ("gs3d", "haircut", "no_blend", "no_tangent_blend") if b in m}
    return report, strips


def _fmt(v, nd=2):
    return "n/a" if v is None else f"{v:.{nd}f}"


def to_markdown(report: dict, command: str | None = None) -> str:
    m = report["methods"]
    lines = ["# Stage II: dynamic hair appearance\n",
             f"Test split: unseen motion, novel views (rising orbit). Units: {json.dumps(report['units'], indent=None)}\n",
             "LPIPS: " + ("computed (AlexNet)." if report["lpips_available"] else
                          "unavailable (no AlexNet / LPIPS weights in the torch hub cache); models trained with L1 + SSIM only.") + "\n"]

    def table(title, names, m):
        out = [f"## {title}\n", "| method | PSNR (dB) | SSIM | LPIPS | PSNR in hair mask (dB) |", "|---|---|---|---|---|"]
        for n in names:
            if n in m:
                r = m[n]
                out.append(f"| {LABELS.get(n, n)} (`{n}`) | {_fmt(r['psnr'])} | {_fmt(r['ssim'], 4)} | {_fmt(r['lpips'], 4)} | {_fmt(r['psnr_mask'])} |")
        return out + [""]

    grooms = report["grooms"]
    where = f" (average over the grooms {', '.join(grooms)})" if len(grooms) > 1 else ""
    lines += table("Table 1: ours vs baselines" + where, TABLE1, m)
    lines += table("Table 3: ablations (tangent input, curvature blending)" + where, TABLE3, m)
    if len(grooms) > 1:  # and each groom on its own
        for groom, g in grooms.items():
            lines += table(f"Groom `{groom}`: Tables 1 and 3", TABLE1 + tuple(n for n in TABLE3 if n not in TABLE1), g["methods"])
    if report.get("differences"):
        lines.append("Differences: " + ", ".join(f"{k} = {v:+.2f} dB" for k, v in report["differences"].items()) + "\n")
    for groom, g in report["grooms"].items():
        steps = ", ".join(f"{k} {v['step']}" for k, v in g["checkpoints"].items())
        lines.append(f"Groom `{groom}`: {g['images']} test images from `{g['data']}`; training steps: {steps}.\n")
    if command:
        lines.append(f"Regenerate: `{command}`\n")
    return "\n".join(lines)


def write_reports(report: dict, strips: dict, out_dir, command: str | None = None, json_path=None) -> dict:
    from ..render.appearance import image_strip

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    if command:
        report["command"] = command
    jp = Path(json_path) if json_path else out_dir / "appearance.json"
    write_json(jp, report, indent=1)
    paths["json"] = str(jp)
    with atomic_write(out_dir / "appearance.md") as tmp:
        tmp.write_text(to_markdown(report, command))
    paths["md"] = str(out_dir / "appearance.md")
    rows = []
    order = ["gt", "full", "gs3d", "haircut"]
    for groom, s in strips.items():
        names = [k for k in order if k in s]
        if names:
            rows.append(_label_row([f"{groom}: ground truth" if k == "gt" else k for k in names], s[names[0]].shape[1]))
            rows.append(image_strip([s[k] for k in names]))
    if rows:
        w = max(r.shape[1] for r in rows)
        rows = [np.pad(r, ((0, 2), (0, w - r.shape[1]), (0, 0)), constant_values=128) for r in rows]
        write_png(out_dir / "appearance_strip.png", np.concatenate(rows, 0))
        paths["strip"] = str(out_dir / "appearance_strip.png")
    return paths


def _label_row(labels, width: int, height: int = 14) -> np.ndarray:
    """A white strip with one caption per panel (panels of ``width`` pixels, 2-pixel gaps)."""
    from PIL import Image, ImageDraw

    W = len(labels) * width + 2 * (len(labels) - 1)
    im = Image.new("RGB", (W, height), (255, 255, 255))
    d = ImageDraw.Draw(im)
    for i, text in enumerate(labels):
        d.text((i * (width + 2) + 3, 1), text, fill=(0, 0, 0))
    return np.asarray(im)
