"""The stages of ``dgh fit`` (see :mod:`dgh_avatar.fit` for the order, the markers and resume).

Each stage reads what earlier stages wrote under ``DIR/work`` (never objects held in memory, so a
rerun after a kill sees the same inputs) and returns a small dict for its done-marker, or None when
it was interrupted on purpose (tests). Outputs are written atomically.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .fit import MODEL_FORMAT, FitError, FitRun, copy_atomic, save_npz
from .groom import Groom
from .io_utils import write_json


class _Target(NamedTuple):  # what fit_groom_to_head takes from a prepared avatar
    cloud: object
    sdf_volume: np.ndarray
    grid: object


def _grid_arrays(grid) -> dict:
    return {"grid_min": grid.min, "grid_max": grid.max, "grid_resolution": np.asarray(grid.shape, np.int64)}


def _load_body(run: FitRun):
    from .adapters.ply import read_ply
    from .sim import BodyCollider
    from .volume import Grid

    with np.load(run.work / "avatar_sdf.npz", allow_pickle=False) as z:
        grid = Grid(z["grid_min"], z["grid_max"], tuple(int(r) for r in z["grid_resolution"]))
        vol, pivot = z["sdf"], z["pivot"]
    return read_ply(run.work / "avatar.ply"), vol, grid, pivot, BodyCollider.load(run.work / "collider.npz")


def _save_groom(path: Path, groom: Groom, **extra) -> None:
    save_npz(path, points=groom.points.astype(np.float32), colors=groom.colors, thickness=groom.thickness, **extra)


def _read_groom(path: Path, name: str = "groom") -> tuple[Groom, dict]:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return Groom.from_points(arrays["points"], colors=arrays["colors"], thickness=arrays["thickness"], name=name), arrays


# ---------------------------------------------------------------------- 1. avatar
def stage_avatar(run: FitRun) -> dict:
    from .adapters.avatar import prepare_avatar
    from .adapters.ply import write_ply

    c, z = run.cfg, run.sizes
    pa = prepare_avatar(c.avatar, up=c.up, front=c.front, scale=c.scale, pivot=c.pivot, voxel_size=z.voxel_size,
                        seed=c.seed)
    write_ply(run.work / "avatar.ply", pa.cloud)  # canonical, with extras["head_weight"]
    save_npz(run.work / "avatar_sdf.npz", sdf=pa.sdf_volume, pivot=np.asarray(pa.pivot, np.float64), **_grid_arrays(pa.grid))
    pa.collider.save(run.work / "collider.npz")
    write_json(run.work / "avatar_report.json", pa.report)
    return {"gaussians": len(pa.cloud), "pivot": np.asarray(pa.pivot).tolist(), "grid": list(pa.grid.shape)}


# ---------------------------------------------------------------------- 2. groom
def stage_groom(run: FitRun) -> dict:
    from .adapters.avatar import fit_groom_to_head, remove_baked_hair
    from .adapters.ply import write_ply
    from .adapters.strands import read_strands
    from .physics_layer import pick_guides

    c, z = run.cfg, run.sizes
    kw = {"up": c.groom_up} if c.groom_up else {}
    groom = read_strands(c.groom, scale=c.groom_scale, **kw)
    cloud, vol, grid, pivot, collider = _load_body(run)
    fit = fit_groom_to_head(groom, _Target(cloud, vol, grid), pivot=pivot)
    full = fit.groom.resample(z.vertices)
    idx = pick_guides(full.num_strands, z.guides)
    inside = float((collider.sdf(full.points.reshape(-1, 3)) < 0).mean())
    _save_groom(run.work / "groom.npz", full, guides=idx.astype(np.int64))
    removed = 0
    before = cloud
    if not c.keep_baked_hair:
        cloud, mask = remove_baked_hair(cloud, fit.groom)
        removed = int(mask.sum())
    write_ply(run.work / "body.ply", cloud)
    _preview(run.work / "preview_baked_hair.png", before, cloud, pivot)
    return {"strands": full.num_strands, "guides": len(idx), "vertices": z.vertices, "baked_hair_removed": removed,
            "root_sdf_after_m": fit.root_sdf_after, "inside_body": inside, "scale": float(fit.transform.scale)}


def _preview(path: Path, before, after, pivot: np.ndarray, size: int = 256) -> None:
    """The avatar's head before | after the baked-hair removal, front and back (software rasterizer)."""
    import imageio.v2 as imageio
    import torch

    from .camera import Camera
    from .io_utils import atomic_write
    from .render.rasterize import render_cloud, to_uint8

    target = (np.asarray(pivot, np.float64) + [0.0, 0.12, 0.0]).tolist()
    cams = [Camera.orbit(target, 0.7, az, 5.0, width=size, height=size, fov_y_deg=35) for az in (0.0, 180.0)]
    with torch.no_grad():
        tiles = [np.concatenate([to_uint8(render_cloud(c, cam, background=(1.0, 1.0, 1.0), return_depth=False).rgb)
                                 for cam in cams], 0) for c in (before, after)]
    with atomic_write(path) as tmp:
        imageio.imwrite(tmp, np.concatenate(tiles, 1))


# ---------------------------------------------------------------------- 3. dataset
def _data_config(run: FitRun, guides: int):
    from .data.geometry import GeometryDatasetConfig
    from .sim import SimConfig

    z = run.sizes
    return GeometryDatasetConfig(preset=f"fit-{z.name}", style="file", num_strands=guides, num_vertices=z.vertices,
                                 num_sequences=z.sequences, frames=z.frames, seed=run.cfg.seed,
                                 test_fraction=z.test_fraction, voxel_size=z.voxel_size,
                                 sim=SimConfig(settle_frames=z.settle_frames))


def stage_dataset(run: FitRun) -> dict:
    from .data.geometry import write_geometry_dataset
    from .sim import BodyCollider

    full, arrays = _read_groom(run.work / "groom.npz")
    guides = full.select(arrays["guides"])
    collider = BodyCollider.load(run.work / "collider.npz")
    s = write_geometry_dataset(run.work / "data", _data_config(run, guides.num_strands), groom=guides, body=collider,
                               progress=run.progress)
    return {k: s[k] for k in ("sequences", "frames", "strands", "vertices", "settle_seconds", "simulate_seconds",
                              "max_length_error")}


# ---------------------------------------------------------------------- 4. the fast model
FAST_RESUME = "fast.resume.pt"  # the latent fit's rollout-training state, under work/ (deleted once fast.pt is written)


class _StopFast(Exception):
    """Raised from the latent fit's step callback to stop it as a kill would (tests: ``stop_after``)."""


def stage_fast(run: FitRun, stop_after: int | None = None) -> dict | None:
    """The fast Stage I model fitted to the XPBD training frames themselves -> ``work/fast.pt``.

    By default the latent model (:func:`~dgh_avatar.train.latent.fit_latent`), the SDK's shipped
    Stage I model: on the shipped straight groom it is the better of the two held out (L2 0.343x rigid,
    the shipped file, against 0.384x for the linear pose-space model, both projected), because its fine stage carries the hair's own
    state from frame to frame where the linear model only sees the last frames of head motion.
    Resumable: the rollout training keeps its state in ``work/fast.resume.pt`` (every tenth of the
    steps), so a killed run continues from it to the same weights. ``fast_model="linear"`` fits the
    older model (:func:`~dgh_avatar.train.distill.fit_fast_model`, closed form, seconds). The sizes
    (rank, MLP width, steps, batch, coarse ridge) are the preset's: ``cpu`` is the shipped recipe, the
    smaller presets regularise more, having far fewer motions to fit (see :data:`dgh_avatar.fit.FIT_PRESETS`).
    ``stop_after``: stop the latent fit after that many rollout steps, leaving its resume state (tests)."""
    from .train.stage1 import load_geometry_data

    z = run.sizes
    data = load_geometry_data(run.work / "data", "train")
    meta = {"groom_hash": data.groom_hash, "num_vertices": int(data.canonical.shape[1]),
            "made_by": "dgh fit (fast stage: fitted to the XPBD training motions)", "body": "the fit's voxelized avatar",
            "trained_on": "XPBD frames (no teacher network)", "preset": z.name}
    if z.fast_model == "linear":
        from .train.distill import fit_fast_model, save_fast_checkpoint, simulation_frames

        model, rep = fit_fast_model(data.canonical, simulation_frames(data, z.fast_history), rank=z.fast_rank,
                                    ridge=z.fast_ridge, motion_history=z.fast_history)
        save_fast_checkpoint(run.work / "fast.pt", model, {**meta, "fit": rep})
        return {"model": "linear", **{k: rep[k] for k in ("frames", "rank", "explained_variance", "rms_displacement_m",
                                                          "rms_fit_residual_m")}}
    from .train.latent import LatentTrainConfig, fit_latent, save_latent_checkpoint

    cfg = LatentTrainConfig(rank=z.fast_rank, hidden=z.fast_hidden, steps=z.fast_steps, batch=z.fast_batch,
                            ridge=z.fast_coarse_ridge, save_every=max(1, min(100, z.fast_steps // 10)), seed=run.cfg.seed)
    resume = run.work / FAST_RESUME

    def on_step(step: int, _info: dict) -> None:
        if stop_after is not None and step >= stop_after:
            raise _StopFast

    try:
        model, rep = fit_latent(data, cfg, resume=resume, on_step=on_step,
                                log=run.message if run.progress else (lambda _m: None))
    except _StopFast:
        return None
    meta["bbox_diagonal"] = float(data.bbox_diagonal())  # the unit of the eval stage's L2
    save_latent_checkpoint(run.work / "fast.pt", model, {**meta, "config": rep["config"], "fit": rep})
    resume.unlink(missing_ok=True)  # after fast.pt is complete: a kill in between resumes at the last step
    keys = ("rank", "explained_variance", "train_sequences", "frames", "train_rms_coarse_m", "train_rms_full_m")
    return {"model": "latent", "hidden": z.fast_hidden, "steps": z.fast_steps, "batch": z.fast_batch,
            **{k: rep[k] for k in keys}}


# ---------------------------------------------------------------------- 5-6. Stage I
def _train(run: FitRun, kind: str, stop_after: int | None = None) -> dict | None:
    from .train.stage1 import default_config, load_geometry_data, train_stage1

    z = run.sizes
    data = load_geometry_data(run.work / "data", "train")
    over = {"steps": z.coarse_steps if kind == "coarse" else z.fine_steps}
    if kind == "coarse":
        over["motion_history"] = z.motion_history
    cfg = default_config(kind, z.stage1, **over)
    kw = {"coarse_checkpoint": run.work / "coarse.pt"} if kind == "fine" else {}
    r = train_stage1(kind, data, cfg, run.work / f"{kind}.pt", seed=run.cfg.seed, resume=True, progress=run.progress,
                     stop_after=stop_after, **kw)
    if r.steps < cfg.steps:
        return None
    return {"steps": r.steps, "loss": r.last.get("loss"), "parameters": r.parameters}


def stage_coarse(run: FitRun, stop_after: int | None = None) -> dict | None:
    return _train(run, "coarse", stop_after)


def stage_fine(run: FitRun, stop_after: int | None = None) -> dict | None:
    return _train(run, "fine", stop_after)


# ---------------------------------------------------------------------- 6-7. Stage II
def _frames(total: int, wanted: int) -> np.ndarray:
    return np.unique(np.linspace(0, total - 1, max(1, min(wanted, total))).round().astype(int))


def stage_appearance_data(run: FitRun) -> dict:
    from .data.appearance import preset_config, write_appearance_dataset
    from .data.geometry import GeometryDataset
    from .motion import HeadMotion

    z = run.sizes
    gd = GeometryDataset(run.work / "data")
    n_train, n_test = z.appearance_frames
    train_ids, test_ids = gd.sequences("train"), gd.sequences("test")
    per = -(-n_train // len(train_ids))  # frames per training motion (ceil)
    pts, rv, tr = [], [], []
    for sid in train_ids:
        seq = gd.load(sid)
        idx = _frames(seq.positions.shape[0], per)
        pts.append(seq.positions[idx]), rv.append(seq.rotvecs[idx]), tr.append(seq.translations[idx])
        if sum(len(p) for p in pts) >= n_train:
            break
    train_pts = np.concatenate(pts)[:n_train]
    m_train = HeadMotion(np.concatenate(rv)[:n_train], np.concatenate(tr)[:n_train], seq.pivot, seq.fps)
    test = gd.load(test_ids[0] if test_ids else train_ids[-1])
    idx = _frames(test.positions.shape[0], n_test)
    m_test = HeadMotion(test.rotvecs[idx], test.translations[idx], test.pivot, test.fps)
    cfg = preset_config(z.appearance, train_frames=len(train_pts), test_frames=len(idx), seed=run.cfg.seed)
    colors = gd.groom().colors  # the groom's own colours
    write_appearance_dataset(run.work / "appearance_data", train_pts, test.positions[idx], colors, None, m_train, m_test,
                             cfg, progress=run.progress, info={"source": "dgh fit", "geometry_dataset": "work/data"})
    return {"train_frames": len(train_pts), "test_frames": len(idx), "resolution": cfg.resolution}


def stage_appearance(run: FitRun, stop_after: int | None = None) -> dict | None:
    from .models.appearance import appearance_preset
    from .train.appearance import train_appearance

    z = run.sizes
    cfg = appearance_preset(z.appearance, steps=z.appearance_steps)
    r = train_appearance(run.work / "appearance_data", cfg, run.work / "appearance.pt", seed=run.cfg.seed, resume=True,
                         progress=run.progress, stop_after=stop_after, plot=False, message=run.message)
    if r.steps < cfg.steps:
        return None
    return {"steps": r.steps, "last": {k: v for k, v in r.last.items() if isinstance(v, (int, float))}}


# ---------------------------------------------------------------------- 8. eval
EVAL_METHODS = ("rigid", "coarse", "full", "coarse_projected", "full_projected", "fast", "fast_projected")


def _eval_fast(path: Path, test, max_frames: int | None) -> dict:
    """The fast model on the held-out motions, measured as evaluate_groom measures the networks."""
    import time

    from .eval.deformation import _sequence_metrics
    from .fast import FastHairDynamics

    seqs = [s.slice(0, max_frames) if max_frames else s for s in test.sequences]
    diag = test.bbox_diagonal()
    out = {}
    for name, proj in (("fast", "none"), ("fast_projected", "output")):
        dyn = FastHairDynamics.from_checkpoint(path, collider=test.collider, projection=proj)
        t0 = time.perf_counter()
        per = [_sequence_metrics(np.asarray(dyn.run(s.motion()), np.float32), s, test, diag, 10) for s in seqs]
        out[name] = {k: float(np.mean([p[k].mean() for p in per if p[k].size])) for k in ("l2", "chamfer", "flow", "penetration")}
        out[name]["seconds_per_frame"] = (time.perf_counter() - t0) / max(sum(len(s) for s in seqs), 1)
    return out


def stage_eval(run: FitRun) -> dict:
    from .eval.deformation import Checkpoints, evaluate_groom
    from .train.stage1 import load_geometry_data

    z = run.sizes
    try:
        test = load_geometry_data(run.work / "data", "test")
    except ValueError as e:
        raise FitError(f"{run.work / 'data'}: no held-out motions to evaluate ({e}); use a preset with test motions") from e
    rep = evaluate_groom(test, Checkpoints(str(run.work / "coarse.pt"), str(run.work / "fine.pt")), methods=EVAL_METHODS[:5],
                         chamfer_every=10, max_frames=z.eval_frames or None, progress=run.progress)
    rep["methods"].update(_eval_fast(run.work / "fast.pt", test, z.eval_frames or None))
    write_json(run.work / "eval.json", rep)
    m = rep["methods"]
    rigid = m["rigid"]["l2"]
    learned = {k: m[k]["l2"] for k in EVAL_METHODS[1:] if k in m}
    best = min(learned, key=learned.get)
    summary = {"units": "L2 in units of the settled groom's bounding-box diagonal", "rigid_l2": rigid,
               **{f"{k}_l2": v for k, v in learned.items()}, "best": best, "best_over_rigid": learned[best] / rigid,
               "penetration": {k: m[k]["penetration"] for k in m}}
    run.message(f"held-out L2 (x bbox diagonal): rigid {rigid:.4f}, " +
                ", ".join(f"{k} {v:.4f}" for k, v in learned.items()) + f"; best {best} = {learned[best] / rigid:.2f}x rigid")
    return {"summary": summary}


# ---------------------------------------------------------------------- 9. export
def stage_export(run: FitRun) -> dict:
    from .guides import GuideInterpolation
    from .motion import HeadPose
    from .train.appearance import export_appearance
    from .train.checkpoint import export_for_inference

    out = run.out
    export_for_inference(run.work / "coarse.pt", out / "coarse.pt")
    export_for_inference(run.work / "fine.pt", out / "fine.pt", keep_canonical=False)
    export_appearance(run.work / "appearance.pt", out / "appearance.pt")
    copy_atomic(run.work / "fast.pt", out / "fast.pt")
    full, arrays = _read_groom(run.work / "groom.npz")
    guide_idx = arrays["guides"]
    with np.load(run.work / "data" / "canonical.npz", allow_pickle=False) as zc:
        settled = zc["settled"]
    pivot = np.load(run.work / "avatar_sdf.npz")["pivot"]
    # the dense groom hanging as its guides do (the learned layer's canonical is the settled guides)
    interp = GuideInterpolation(full.points[guide_idx], full.points)
    dense_settled = interp.apply(settled, HeadPose.identity(pivot))
    save_npz(out / "groom.npz", points=full.points, settled=dense_settled, colors=full.colors, thickness=full.thickness,
             guides=guide_idx, settled_guides=settled)
    copy_atomic(run.work / "body.ply", out / "body.ply")
    copy_atomic(run.work / "collider.npz", out / "collider.npz")
    ev = run.done_info("eval")["summary"]
    write_json(out / "eval.json", json.loads((run.work / "eval.json").read_text()))
    learned = ev["best"].split("_")[0]  # coarse, full or fast (each used with the projection)
    z = run.sizes
    manifest = {
        "format": MODEL_FORMAT,
        "preset": z.name,
        "sources": {"avatar": str(run.cfg.avatar), "groom": str(run.cfg.groom)},
        "files": {"coarse": "coarse.pt", "fine": "fine.pt", "appearance": "appearance.pt", "groom": "groom.npz",
                  "fast": "fast.pt", "body": "body.ply", "collider": "collider.npz", "eval": "eval.json"},
        "default_model": learned,  # fast, coarse only or coarse + fine: whichever was best held out
        "pivot": np.asarray(pivot).tolist(),
        "fps": 30.0,
        "strands": int(full.num_strands), "guides": int(len(guide_idx)), "vertices": int(full.points.shape[1]),
        "eval": ev,
        "conventions": "metres, y up, the avatar faces +z; groom.npz: points [D, V, 3] canonical (gravity-free), "
                       "settled [D, V, 3] hanging at rest, guides [S] indices of the simulated/learned strands, "
                       "head frame at the identity pose",
    }
    write_json(out / "manifest.json", manifest)
    return {"files": sorted(manifest["files"].values()), "default_model": learned}


STAGE_FUNCTIONS = {"avatar": stage_avatar, "groom": stage_groom, "dataset": stage_dataset, "fast": stage_fast,
                   "coarse": stage_coarse,
                   "fine": stage_fine, "appearance_data": stage_appearance_data, "appearance": stage_appearance,
                   "eval": stage_eval, "export": stage_export}
