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

import hashlib
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..host import record_host
from ..io_utils import atomic_write
from ..models.appearance import (AppearanceConfigError, AppearanceModelConfig, appearance_preset,
                                 build_appearance_model, check_same_architecture)
from .checkpoint import read_torch_file
from .loop import exponential_lr, optimizer_step, stop_between_steps

FORMAT = "dgh-appearance"
VERSION = 1


class AppearanceCheckpointError(ValueError):
    """Missing, corrupt or incompatible appearance checkpoint."""


# ---------------------------------------------------------------------- checkpoints
def save_appearance_checkpoint(path, *, config: dict, model: dict, optimizer: dict | None = None, step: int = 0,
                               rng: dict | None = None, meta: dict | None = None, metrics: dict | None = None) -> Path:
    path = Path(path)
    obj = {"format": FORMAT, "version": VERSION, "config": config, "model": model, "optimizer": optimizer,
           "step": int(step), "rng": rng, "meta": meta or {}, "metrics": metrics or {}}
    with atomic_write(path) as tmp:
        torch.save(obj, tmp)
    return path


def load_appearance_checkpoint(path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise AppearanceCheckpointError(f"{path}: no such appearance checkpoint file")
    ck = read_torch_file(path, AppearanceCheckpointError)
    fmt = ck.get("format") if isinstance(ck, dict) else type(ck).__name__
    if fmt != FORMAT:
        hint = " (a Stage I deformation checkpoint: load it with HairDynamics)" if fmt == "dgh-stage1" else ""
        raise AppearanceCheckpointError(f"{path}: not a dgh appearance checkpoint (format {fmt!r}){hint}")
    if int(ck.get("version", 0)) > VERSION:
        raise AppearanceCheckpointError(f"{path}: checkpoint version {ck['version']} is newer than this dgh-avatar ({VERSION})")
    for key in ("config", "model", "meta"):
        if key not in ck:
            raise AppearanceCheckpointError(f"{path}: checkpoint lacks {key!r}")
    try:
        AppearanceModelConfig.from_dict(ck["config"])
    except (AppearanceConfigError, TypeError) as e:
        raise AppearanceCheckpointError(f"{path}: checkpoint config is invalid: {e}") from e
    ck["path"] = str(path)
    return ck


def build_from_checkpoint(ck: dict):
    """(model in eval mode, config) of a loaded appearance checkpoint."""
    from ..volume import Grid

    cfg = AppearanceModelConfig.from_dict(ck["config"])
    meta = ck["meta"]
    if "grid" not in meta:
        raise AppearanceCheckpointError(f"{ck.get('path', 'checkpoint')}: meta has no grid")
    canonical = ck["model"].get("canonical")
    model = build_appearance_model(cfg, Grid.from_dict(meta["grid"]), canonical=canonical,
                                   init_color=meta.get("init_color", (0.4, 0.3, 0.2)))
    try:
        model.load_state_dict(ck["model"])
    except RuntimeError as e:
        raise AppearanceCheckpointError(f"{ck.get('path', 'checkpoint')}: weights do not fit the config: {e}") from e
    model.eval()
    return model, cfg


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
def strands_hash(points: np.ndarray) -> str:
    c = np.ascontiguousarray(np.asarray(points, np.float32))
    return hashlib.sha256(np.asarray(c.shape, np.int64).tobytes() + c.tobytes()).hexdigest()[:16]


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


def render_output(out, camera, background, backend: str = "auto"):
    """Rasterize an :class:`~dgh_avatar.models.appearance.AppearanceOutput` -> RenderOutput."""
    from ..render.rasterize import rasterize

    return rasterize(out.means, out.quats, out.log_scales.exp(), out.opacities, sh=out.sh, camera=camera,
                     background=background, backend=backend, return_depth=False)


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


class VolumeCache:
    """Hair distance volumes per (split, frame), computed once (they do not depend on the weights)."""

    def __init__(self, model):
        self.model, self.cache = model, {}

    def get(self, key, points):
        if not hasattr(self.model, "hair_volume"):
            return None
        if key not in self.cache:
            self.cache[key] = self.model.hair_volume(points)
        return self.cache[key]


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


def _rng_state(rng) -> dict:
    return {"torch": torch.get_rng_state(), "numpy": json.dumps(rng.bit_generator.state)}


def _restore_rng(state: dict, rng) -> None:
    torch.set_rng_state(state["torch"])
    rng.bit_generator.state = json.loads(state["numpy"])


def _truncate_log(path: Path, step: int) -> None:
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                keep.append(line)
        except json.JSONDecodeError:
            continue
    path.write_text("".join(s + "\n" for s in keep))


def _save_png(path: Path, arr: np.ndarray) -> None:
    from PIL import Image

    with atomic_write(path) as tmp:
        Image.fromarray(arr).save(tmp, format="PNG")


def image_strip(images) -> np.ndarray:
    """[H, W, 3] float images -> one uint8 row with 2-pixel grey gaps."""
    rows = []
    for i, im in enumerate(images):
        a = (np.clip(np.asarray(im, np.float32), 0, 1) * 255 + 0.5).astype(np.uint8)
        if i:
            rows.append(np.full((a.shape[0], 2, 3), 128, np.uint8))
        rows.append(a)
    return np.concatenate(rows, 1)


def train_appearance(data_root, cfg: AppearanceModelConfig, out, *, seed: int = 0, resume: bool = True,
                     progress: bool = True, log=None, samples=None, stop_after: int | None = None,
                     plot: bool = True, message=print) -> AppearanceTrainResult:
    """Train (or continue) a Stage II model of ``cfg.method`` on the appearance dataset at ``data_root``."""
    from ..data.appearance import AppearanceDataset
    from ..metrics import lpips, lpips_available, ssim_loss
    from ..models.volumes import head_grid
    from ..volume import Grid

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
        _restore_rng(ck["rng"], rng)
    vols = VolumeCache(model)

    def save(step: int, last: dict) -> None:
        save_appearance_checkpoint(out, config=cfg.to_dict(), model=model.state_dict(), optimizer=opt.state_dict(),
                                   step=step, rng=_rng_state(rng), meta=meta, metrics=last)

    def sample_png(step: int) -> None:
        imgs = []
        with torch.no_grad():
            picks = [(ds, "train", 0, 0)] + ([(test_ds, "test", test_ds.num_frames // 2, 0)] if test_ds is not None else [])
            for d, split, f, v in picks:
                s = d.sample(f, v)
                o = model(s.points, s.camera.position, volume=vols.get((split, f), s.points), roots=d.roots)
                imgs += [s.image, render_output(o, s.camera, background).rgb.numpy()]
        _save_png(sample_dir / f"step_{step:06d}.png", image_strip(imgs))

    if ck is not None:
        _truncate_log(log_path, step0)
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


# ---------------------------------------------------------------------- CLI
def cmd_train_appearance(a) -> int:
    from ..threads import set_threads

    set_threads(a.threads)
    try:
        cfg = appearance_preset(a.preset, a.method, steps=a.steps, lr=a.lr, save_every=a.save_every,
                                sample_every=a.sample_every, pe_root=a.pe_root, blend_scale=a.blend_scale,
                                lr_final_ratio=a.lr_final_ratio,
                                lr_decay_start=a.lr_decay_start, lr_per_gaussian=a.lr_per_gaussian)
        if a.no_lpips:
            cfg = cfg.replace(lambda_lpips=0.0)
        res = train_appearance(a.data, cfg, a.out, seed=a.seed, resume=not a.fresh, progress=not a.quiet, log=a.log,
                               samples=a.samples)
    except (AppearanceCheckpointError, AppearanceConfigError, ValueError) as e:
        print(f"dgh train appearance: {e}", file=sys.stderr)
        return 2
    print(f"appearance {res.method}: step {res.steps} ({res.steps - res.start_step} this run, {res.seconds_per_step:.3f} s/step), "
          f"loss {res.last.get('loss', float('nan')):.4g}, train PSNR in the loss box {res.last.get('psnr_box', float('nan')):.2f} dB; "
          f"checkpoint {res.checkpoint}")
    if a.export:
        export_appearance(res.checkpoint, a.export)
        print(f"exported {a.export}")
    if a.json:
        info = res.to_dict()
        info["config"] = cfg.to_dict()
        with atomic_write(a.json) as tmp:
            tmp.write_text(json.dumps(info, indent=2, default=str))
    return 0


def add_train_parser(sub) -> None:
    """Register ``dgh train appearance``."""
    from ..cli_args import nonnegative_int, positive_float, positive_int
    from ..models.appearance import METHODS, PRESETS

    p = sub.add_parser("appearance", help="Stage II appearance model D (curvature blending) and baselines",
                       description="Train the dynamic hair appearance model on a `dgh dataset appearance` folder "
                                   "(L1 + 0.1 SSIM + 0.1 LPIPS when available; Adam; resumable).")
    p.add_argument("--data", required=True, metavar="DIR", help="appearance dataset (dgh dataset appearance)")
    p.add_argument("--method", default="full", choices=list(METHODS), help="model or baseline (default full)")
    p.add_argument("--preset", default="cpu", choices=list(PRESETS), help="model/training preset (default cpu)")
    p.add_argument("--out", required=True, metavar="CKPT", help="checkpoint path (resumed when it exists)")
    p.add_argument("--steps", type=positive_int, default=None, help="total training steps (default: the preset's)")
    p.add_argument("--lr", type=positive_float, default=None, help="Adam learning rate of D (default: the preset's)")
    p.add_argument("--lr-per-gaussian", type=positive_float, default=None,
                   help="Adam learning rate of the per-Gaussian baselines' parameters (default: the preset's, 5e-3)")
    p.add_argument("--lr-final-ratio", type=positive_float, default=None, metavar="R",
                   help="the rate decays exponentially to R x its start at the last step (default: the preset's, 0.1)")
    p.add_argument("--lr-decay-start", type=nonnegative_int, default=None, metavar="STEP",
                   help="step where the decay starts, at the full rate (default 0; a continued run with more --steps "
                        "and STEP = its old end runs a second cycle of the schedule over its new steps)")
    p.add_argument("--blend-scale", type=float, default=None, metavar="S",
                   help="full method: multiply the paper's curvature-blending weights by S in (0, 1] (default 1, the "
                        "paper; 0.5 caps the mix at an even average with the previous segment)")
    p.add_argument("--pe-root", type=int, default=None, metavar="L",
                   help="frequencies of D's canonical strand-root input (0: none, as in the paper; default: the preset's)")
    p.add_argument("--save-every", type=positive_int, default=None)
    p.add_argument("--sample-every", type=positive_int, default=None, help="sample render PNG interval in steps")
    p.add_argument("--samples", metavar="DIR", default=None, help="sample PNG folder (default: next to --out)")
    p.add_argument("--no-lpips", action="store_true", help="train without the LPIPS term even if available")
    p.add_argument("--fresh", action="store_true", help="start over even if --out exists")
    p.add_argument("--log", metavar="JSONL", help="metrics log (default: next to --out)")
    p.add_argument("--export", metavar="CKPT", help="also write a small inference copy (no optimiser state)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--json", metavar="FILE", help="also write the reported numbers as JSON")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train_appearance)
