"""``dgh train appearance``: Stage II training (paper section 3.2; loss L1 + 0.1 SSIM + 0.1 LPIPS).

Convention:
    One training step renders one image of the appearance dataset (``dgh dataset appearance``):
    a (frame, view) pair drawn uniformly from the training split for the neural methods, or a view
    of the **canonical frame** (training frame 0) for the per-Gaussian baselines ``gs3d`` and
    ``haircut`` (the paper trains them on the canonical frame and propagates them). The model's
    Gaussians are rendered with the differentiable rasterizer over the dataset's background
    colour and compared with the ground truth: ``L = l1 * |I - I_gt|_1 + ssim * (1 - SSIM) +
    lpips * LPIPS`` (LPIPS only when its weights are installed, see :func:`dgh_avatar.metrics.lpips`;
    the run log and the checkpoint say whether it was used). Adam, learning rate decayed
    exponentially from ``lr`` to ``lr * lr_final_ratio`` between ``lr_decay_start`` (default 0) and ``steps``.

    Checkpoints (``torch.save`` of tensors and plain values; ``torch.load(weights_only=True)``)::

        {"format": "dgh-appearance", "version": 1, "config": AppearanceModelConfig.to_dict(),
         "model": state_dict, "optimizer": state_dict | None, "step": int, "rng": {...} | None,
         "meta": {...}, "metrics": {...}}

    written atomically at every ``save_every`` steps, at the end and on Ctrl-C or SIGTERM; rerunning the same
    command continues the run (same image sequence as an uninterrupted run).
"""
from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..host import record_host
from ..io_utils import write_png
from ..models.appearance import (AppearanceConfigError, AppearanceModelConfig, build_appearance_model,
                                 check_same_architecture)
# the checkpoint format lives beside the models (inference reads it without the trainer); these
# names stay importable from here
from ..models.checkpoint import APPEARANCE_FORMAT as FORMAT  # noqa: F401
from ..models.checkpoint import APPEARANCE_VERSION as VERSION  # noqa: F401
from ..models.checkpoint import AppearanceCheckpointError, load_appearance_checkpoint, save_appearance_checkpoint
from ..models.checkpoint import build_appearance_from_checkpoint as build_from_checkpoint  # noqa: F401
from ..models.checkpoint import strands_hash
from ..render.appearance import VolumeCache, image_strip, render_output  # noqa: F401
from .loop import exponential_lr, optimizer_step, restore_rng, rng_state, stop_between_steps, truncate_log


# ---------------------------------------------------------------------- checkpoints
def export_appearance(src, dst, record: dict | None = None) -> Path:
    """Weights, config, step, meta and metrics without optimiser and RNG state (for shipping)."""
    ck = load_appearance_checkpoint(src)
    meta = dict(ck["meta"])
    meta["exported_from"] = {"path": str(src), "step": int(ck["step"])}
    if record:
        meta["record"] = record
    model = {k: v.detach().clone().contiguous() for k, v in ck["model"].items()}
    return save_appearance_checkpoint(dst, config=ck["config"], model=model, step=ck["step"], meta=meta,
                                      metrics=ck.get("metrics") or {})


# ---------------------------------------------------------------------- data
def mean_hair_color(ds, n: int = 24, seed: int = 0) -> list[float]:
    """Mean ground-truth colour of hair pixels (coverage > 0.5) over ``n`` images: the colour the
    models start from (the same for every method)."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(ds), size=min(n, len(ds)), replace=False)
    acc, cnt = np.zeros(3), 0.0
    for i in idx:
        s = ds[int(i)]
        m = s.mask > 0.5
        acc += s.image[m].sum(0)
        cnt += m.sum()
    return (acc / max(cnt, 1.0)).clip(0.02, 0.98).tolist() if cnt else [0.4, 0.3, 0.2]


def loss_window(mask: np.ndarray, alpha: torch.Tensor, margin: int = 8) -> tuple[int, int, int, int]:
    """Rows/columns ``(y0, y1, x0, x1)`` of the box around the ground-truth hair and the rendered
    Gaussians (plus ``margin`` pixels, more than the SSIM window's reach). Outside it both images
    are the plain background, so L1 there is 0 and SSIM 1: the loss is taken on the box only
    (about 4x fewer pixels at the dataset's framing); L1 becomes a mean over the box instead of
    the frame (a per-image rescaling), the SSIM term the box's SSIM."""
    occ = torch.from_numpy(np.asarray(mask) > 0) | (alpha > 1.0 / 255.0)
    H, W = occ.shape
    ys = torch.nonzero(occ.any(1)).flatten()
    xs = torch.nonzero(occ.any(0)).flatten()
    if len(ys) == 0:
        return 0, H, 0, W
    y0, y1 = max(int(ys[0]) - margin, 0), min(int(ys[-1]) + 1 + margin, H)
    x0, x1 = max(int(xs[0]) - margin, 0), min(int(xs[-1]) + 1 + margin, W)
    if y1 - y0 < 16 or x1 - x0 < 16:  # SSIM needs room for its 11x11 window
        return 0, H, 0, W
    return y0, y1, x0, x1


@dataclass
class AppearanceTrainResult:
    method: str
    checkpoint: str
    steps: int
    start_step: int
    seconds: float
    seconds_per_step: float
    parameters: int
    last: dict
    log: str
    samples: str
    lpips: bool

    def to_dict(self) -> dict:
        return asdict(self)


def train_appearance(data_root, cfg: AppearanceModelConfig, out, *, seed: int = 0, resume: bool = True,
                     progress: bool = True, log=None, samples=None, stop_after: int | None = None,
                     plot: bool = True, message=print, on_step=None) -> AppearanceTrainResult:
    """Train (or continue) a Stage II model of ``cfg.method`` on the appearance dataset at ``data_root``.
    ``on_step``: called as ``on_step(step, step_seconds, model, optimizer)`` after every step."""
    from ..data.appearance import AppearanceDataset
    from ..metrics import lpips, lpips_available, ssim_loss
    from ..models.volumes import head_grid

    cfg.validate()
    out = Path(out)
    log_path = Path(log) if log is not None else out.with_suffix(".metrics.jsonl")
    sample_dir = Path(samples) if samples is not None else out.with_suffix("").parent / (out.stem + "_samples")
    ds = AppearanceDataset(data_root, "train")
    try:
        test_ds = AppearanceDataset(data_root, "test")
    except Exception:
        test_ds = None
    background = torch.tensor(ds.config.background, dtype=torch.float32)
    canonical = ds.points[0]
    ghash = strands_hash(canonical)
    use_lpips = cfg.lambda_lpips > 0 and lpips_available()
    t_start = time.perf_counter()

    ck = None
    if resume and out.exists():
        ck = load_appearance_checkpoint(out)
        try:
            check_same_architecture(ck["config"], cfg)
        except AppearanceConfigError as e:
            raise AppearanceCheckpointError(f"{out}: {e}\n(start a new run with another --out or --fresh)") from e
        if ck["meta"].get("groom_hash") != ghash:
            raise AppearanceCheckpointError(f"{out}: checkpoint was trained on strands {ck['meta'].get('groom_hash')} but "
                                            f"{data_root} has {ghash} (another dataset or groom)")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    if ck is not None:
        model, _ = build_from_checkpoint(ck)
        meta = dict(ck["meta"])
        step0 = int(ck["step"])
    else:
        allp = np.concatenate([ds.points.reshape(-1, 3)] + ([test_ds.points.reshape(-1, 3)] if test_ds is not None else []))
        centre = np.asarray(ds.manifest.get("hair_center", allp.mean(0)))
        grid = head_grid(ds.points, centre, cfg.volume_resolution, cfg.volume_padding)
        init_color = mean_hair_color(ds, seed=seed)
        model = build_appearance_model(cfg, grid, canonical=canonical, init_color=init_color)
        dist = float(ds.manifest.get("camera_distance", 1.0))
        meta = {"grid": grid.to_dict(), "groom_hash": ghash, "num_strands": int(canonical.shape[0]),
                "num_vertices": int(canonical.shape[1]), "init_color": init_color, "preset": cfg.preset,
                "method": cfg.method, "hair_center": centre.tolist(), "camera_distance": dist,
                "default_view_origin": (centre + np.array([0.0, 0.0, dist])).tolist(),
                "background": list(ds.config.background),
                "trained_on": {"dataset": str(data_root), "fingerprint": ds.manifest.get("fingerprint"),
                               "info": ds.manifest.get("info", {}), "resolution": ds.config.resolution,
                               "train_frames": ds.num_frames, "views": ds.num_views,
                               "frames_used": "canonical frame 0 only" if not cfg.neural else "all"},
                "groom": (ds.manifest.get("info") or {}).get("groom", "toy:straight"), "seed": int(seed)}
        step0 = 0
    meta["lpips_used"] = bool(use_lpips)
    meta["torch"] = str(torch.__version__)
    record_host(meta, step0)
    model.train()
    lr0 = cfg.lr if cfg.neural else cfg.lr_per_gaussian
    opt = torch.optim.Adam(model.parameters(), lr=lr0)
    if ck is not None and ck.get("optimizer"):
        opt.load_state_dict(ck["optimizer"])
    if ck is not None and ck.get("rng"):
        restore_rng(ck["rng"], rng)
    vols = VolumeCache(model)

    def save(step: int, last: dict) -> None:
        save_appearance_checkpoint(out, config=cfg.to_dict(), model=model.state_dict(), optimizer=opt.state_dict(),
                                   step=step, rng=rng_state(rng, numpy_as_json=True), meta=meta, metrics=last)

    def sample_png(step: int) -> None:
        imgs = []
        with torch.no_grad():
            picks = [(ds, "train", 0, 0)] + ([(test_ds, "test", test_ds.num_frames // 2, 0)] if test_ds is not None else [])
            for d, split, f, v in picks:
                s = d.sample(f, v)
                o = model(s.points, s.camera.position, volume=vols.get((split, f), s.points), roots=d.roots)
                imgs += [s.image, render_output(o, s.camera, background).rgb.numpy()]
        write_png(sample_dir / f"step_{step:06d}.png", image_strip(imgs))

    if ck is not None:
        truncate_log(log_path, step0)
    elif log_path.exists():
        log_path.unlink()
    log_path.parent.mkdir(parents=True, exist_ok=True)
    if step0 == 0:
        note = "LPIPS term used" if use_lpips else ("LPIPS unavailable (no AlexNet/LPIPS weights in the torch hub cache): "
                                                    "training with L1 + SSIM only" if cfg.lambda_lpips > 0 else "LPIPS off")
        with open(log_path, "a") as f:
            f.write(json.dumps({"step": 0, "note": note, "method": cfg.method, "preset": cfg.preset}) + "\n")
        if message:
            message(f"train appearance ({cfg.method}): {note}")
    end = cfg.steps if stop_after is None else min(cfg.steps, step0 + stop_after)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step0, desc=f"train appearance {cfg.method} ({cfg.preset})", unit="step",
                   dynamic_ncols=True)
    acc: dict[str, list[float]] = {}
    last: dict = dict(ck["metrics"]) if ck is not None and ck.get("metrics") else {}
    step = step0
    t_loop = time.perf_counter()

    def save_finished() -> int:
        save(step, last)
        return step

    # Ctrl-C / kill: finish the step, save, stop (TrainingStopped)
    with stop_between_steps(save_finished, str(out), bar) as stop:
        while step < end and not stop():
            t0 = time.perf_counter()
            if cfg.neural:
                i = int(rng.integers(len(ds)))
                frame, view = i // ds.num_views, i % ds.num_views
            else:
                frame, view = 0, int(rng.integers(ds.num_views))
            s = ds.sample(frame, view)
            gt = torch.from_numpy(s.image)
            lr = exponential_lr(lr0, cfg.lr_final_ratio, step, cfg.steps, cfg.lr_decay_start)
            for g in opt.param_groups:
                g["lr"] = lr
            o = model(s.points, s.camera.position, volume=vols.get(("train", frame), s.points), roots=ds.roots)
            r = render_output(o, s.camera, background)
            y0, y1, x0, x1 = loss_window(s.mask, r.alpha.detach())
            img, gt = r.rgb[y0:y1, x0:x1], gt[y0:y1, x0:x1]
            l1 = (img - gt).abs().mean()
            ls = ssim_loss(img, gt)
            loss = cfg.lambda_l1 * l1 + cfg.lambda_ssim * ls
            m = {"l1": float(l1.detach()), "ssim": 1.0 - float(ls.detach())}
            if use_lpips:
                lp = lpips(img, gt, differentiable=True)
                loss = loss + cfg.lambda_lpips * lp
                m["lpips"] = float(lp.detach())
            optimizer_step(opt, model, loss, cfg.grad_clip, step, m)
            step += 1
            mse = float((img.detach() - gt).pow(2).mean())
            m.update(loss=float(loss.detach()), psnr_box=10 * math.log10(1 / max(mse, 1e-12)), step_s=time.perf_counter() - t0)
            if on_step is not None:
                on_step(step, m["step_s"], model, opt)
            for k, v in m.items():
                acc.setdefault(k, []).append(v)
            if step % cfg.log_every == 0 or step == cfg.steps:
                last = {k: float(np.mean(v)) for k, v in acc.items()}
                acc = {}
                with open(log_path, "a") as f:
                    f.write(json.dumps({"step": step, **last, "lr": lr, "time": time.time()}) + "\n")
                if bar is not None:
                    bar.set_postfix(loss=f"{last['loss']:.4g}", psnr_box=f"{last['psnr_box']:.2f}", s_step=f"{last['step_s']:.2f}")
            if bar is not None:
                bar.update(1)
            if step % cfg.sample_every == 0 or step == cfg.steps:
                sample_png(step)
            if step % cfg.save_every == 0 and step < end:
                save(step, last)
    if bar is not None:
        bar.close()
    loop_s = time.perf_counter() - t_loop
    save(step, last)
    if plot:
        try:
            _plot(log_path, out.with_suffix(".loss.png"), f"appearance {cfg.method} ({cfg.preset})")
        except Exception as e:  # a plot must never lose a training run
            print(f"warning: loss plot failed: {e}", file=sys.stderr)
    done = step - step0
    return AppearanceTrainResult(cfg.method, str(out), step, step0, time.perf_counter() - t_start, loop_s / max(done, 1),
                                 sum(p.numel() for p in model.parameters()), last, str(log_path), str(sample_dir),
                                 bool(use_lpips))


def _plot(log_path: Path, png: Path, title: str) -> None:
    from .plotting import line_plot

    rows = [json.loads(x) for x in log_path.read_text().splitlines() if x.strip()]
    rows = [r for r in rows if "loss" in r]
    if rows:
        steps = [r["step"] for r in rows]
        line_plot({"loss": (steps, [r["loss"] for r in rows]), "l1": (steps, [r["l1"] for r in rows])}, png,
                  title=title, xlabel="step", ylabel="loss", log_y=True)
