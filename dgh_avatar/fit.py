"""``dgh fit``: from an avatar PLY and a groom file to a trained hair-layer folder, in resumable stages.

Stages (in order; each writes its outputs atomically, then a done-marker ``work/done/<stage>.json``):

    avatar           prepare_avatar: axes, scale, neck pivot, head weights, voxelized body + collider
    groom            read the groom, fit its roots to the avatar's scalp, pick the guide strands,
                     remove the avatar's baked hair where the new groom goes
    dataset          settle the guides on the voxelized body and simulate the training motions (XPBD)
    fast             the fast Stage I model fitted to the simulated motions: by default the latent model
                     (dgh_avatar.models.latent, the SDK's shipped Stage I model: a per-groom PCA basis, a
                     quasi-static coarse stage on the current pose, a recurrent fine stage trained on its
                     own rollouts); ``fast_model="linear"``: the older closed-form pose-space model
    coarse, fine     Stage I training (dgh_avatar.train.stage1)
    appearance_data  multi-view renders of the simulated guides in the groom's own colours
    appearance       Stage II training (dgh_avatar.train.appearance)
    eval             held-out motions: L2 of rigid, coarse and full (+ projection) models
    export           the model folder: checkpoints, groom, body, collider and manifest.json

Resume: rerun the same call; finished stages are skipped (their marker), a stage that was cut
short continues from what it wrote (dataset shards, training checkpoints, rendered images), so the
final folder is bitwise the same as an uninterrupted run's (everything is seeded, the simulator and
the trainers are deterministic). A folder made with other inputs or settings is refused.

Convention: the model folder (``manifest.json``, format :data:`MODEL_FORMAT`) is what
:func:`dgh_avatar.pretrained.load_hair_model` / ``load_hair_layer(DIR)`` read; canonical frame and
units as everywhere (metres, y up, the avatar faces +z; the neck pivot at the prepared avatar's).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

import numpy as np

from .errors import DGHError
from .io_utils import atomic_write, write_json

MODEL_FORMAT = "dgh-hair-model/1"
STAGES = ("avatar", "groom", "dataset", "fast", "coarse", "fine", "appearance_data", "appearance", "eval", "export")
PresetName = Literal["quick", "cpu", "paper", "tiny"]


class FitError(ValueError, DGHError):
    """The inputs, the settings or an existing output folder do not allow the fit."""


@dataclass(frozen=True)
class FitPreset:
    """Sizes of one ``dgh fit`` run. Lengths in metres, steps are optimiser steps."""

    name: str
    guides: int  # simulated / learned guide strands (evenly spaced strands of the groom)
    vertices: int  # vertices per strand
    sequences: int  # simulated motions (train + held out)
    frames: int  # frames per motion (30 fps)
    test_fraction: float  # share of the motions held out for ``eval``
    stage1: str  # Stage I model preset (dgh_avatar.models.config: toy | cpu | paper)
    coarse_steps: int
    fine_steps: int
    motion_history: int  # frames of head motion the coarse model sees (0: the pose alone)
    appearance: str  # Stage II model + render preset (toy | cpu | paper)
    appearance_steps: int
    appearance_frames: tuple[int, int]  # rendered (train, test) frames
    voxel_size: float = 0.006  # body SDF voxel (metres)
    eval_frames: int = 0  # frames per held-out motion evaluated (0: all)
    settle_frames: int = 200
    # the fast stage's model: "latent" (dgh_avatar.models.latent: the SDK's default Stage I model, PCA
    # basis + quasi-static coarse stage + recurrent fine stage trained on its own rollouts) or "linear"
    # (dgh_avatar.models.fast.FastStage1: closed-form pose-space regression, the older model)
    fast_model: Literal["latent", "linear"] = "latent"
    fast_rank: int = 64  # displacement basis columns (both models)
    fast_hidden: int = 256  # latent: width of the fine stage's MLP (0: its linear flow only)
    fast_steps: int = 1000  # latent: rollout training steps
    fast_batch: int = 30  # latent: training motions per rollout step (at most the training motions)
    fast_coarse_ridge: float = 1e-6  # latent: the coarse stage's ridge weight (per frame, on standardised pose
    # features): the shipped recipe's 1e-6 needs thousands of frames for 55 pose features; far fewer overfit
    fast_ridge: float = 1e-3  # linear: ridge weight (per frame, on standardised features)
    fast_history: int = 16  # linear: frames of head motion it sees


FIT_PRESETS: dict[str, FitPreset] = {
    # tests: seconds per stage
    "tiny": FitPreset("tiny", 24, 8, 3, 12, 0.34, "toy", 6, 4, 0, "toy", 3, (2, 2), 0.01, 0, 30, fast_rank=8, fast_hidden=16,
                      fast_steps=20, fast_batch=2, fast_coarse_ridge=1e-3, fast_history=4),
    # a first model within half an hour on 2 CPU cores. Measured (toy avatar, 1000-strand curly groom,
    # runs/h26): 491 CPU seconds in all (coarse 337, eval 59 + 2, dataset 53, fine 23, fast 5); held-out
    # L2 (3 motions) 0.554x rigid with the fast model (projected), coarse 0.67x, coarse + fine 0.78x
    # (that fast stage was the linear model: 0.58x rigid unprojected. The latent one at these sizes, refitted
    # to that run's data, runs/lead/quick_final: 27-37 CPU s, held-out L2 0.465x rigid, 0.45x projected; with
    # the shipped recipe's coarse ridge 1e-6 it overfits these 21 motions: 0.68x; ridge 0.1-3 all give
    # 0.46-0.47x. 1000 full-batch steps overfit too: 0.79x. Chosen on those 3 held-out motions.)
    "quick": FitPreset("quick", 300, 16, 24, 60, 0.125, "toy", 3000, 150, 16, "toy", 150, (8, 4), fast_hidden=64,
                       fast_steps=300, fast_batch=10, fast_coarse_ridge=0.1),
    # the shipped checkpoints' sizes (DESIGN.md presets): hours on 2 cores
    "cpu": FitPreset("cpu", 2000, 24, 100, 100, 0.1, "cpu", 3000, 1200, 16, "cpu", 500, (60, 40), 0.004),
    # the paper's sizes (GPU machines for the training stages)
    "paper": FitPreset("paper", 150000, 24, 100, 100, 0.1, "paper", 200000, 50000, 16, "paper", 20000, (500, 100), 0.004),
}

# seconds per unit on an unloaded 2-core machine: the CPU seconds the quick preset took per unit
# (toy avatar, curly groom; the process's CPU time, all threads: an upper bound of the wall time on
# 2 free cores); the plan scales them by the sizes, the progress lines by the stages measured so far.
# The latent fast model's rollout step costs frames x (fast_frame + motions x (fast_motion + fast_width
# x hidden^2)): fitted to its quick-sized fits (MLP 64 / 128 / 256, 10 or 21 motions x 60 frames: 0.08-0.22
# s a step) and to the shipped cpu-sized fit (90 motions x 100 frames, batch 30, MLP 256: 760 CPU s
# for 1000 steps); the basis part (``fast``, per point and frame) is a few seconds at these sizes
_COST = {"avatar": 1.5e-4, "groom": 2e-4, "sim": 6.0e-6, "fast": 3e-7, "fast_frame": 1.3e-3, "fast_motion": 3.5e-5,
         "fast_width": 2.4e-9, "coarse": 0.12, "fine": 0.23, "render": 0.02,
         "appearance": 0.08, "eval": 2.0e-5}


@dataclass
class FitConfig:
    """One ``dgh fit`` call. ``up``/``front``/``scale``/``pivot`` are the avatar's (capture
    coordinates; estimated when None, see ``prepare_avatar``); ``groom_scale`` converts the groom
    file's units to metres; ``keep_baked_hair`` keeps the avatar's own hair Gaussians."""

    avatar: str
    groom: str
    out: str
    preset: str = "quick"
    seed: int = 0
    up: str | None = None
    front: str | None = None
    scale: float | None = None
    pivot: tuple[float, float, float] | None = None
    groom_scale: float = 1.0
    groom_up: str | None = None
    keep_baked_hair: bool = False
    nproc: int = 1  # torchrun workers for the coarse and fine stages (gloo, CPU); 1: in this process
    overrides: dict = field(default_factory=dict)  # FitPreset fields to change (e.g. {"coarse_steps": 50})

    def sizes(self) -> FitPreset:
        if self.preset not in FIT_PRESETS:
            raise FitError(f"unknown preset {self.preset!r}; choose from {', '.join(FIT_PRESETS)}")
        try:
            z = dataclasses.replace(FIT_PRESETS[self.preset], **self.overrides)
        except TypeError as e:
            raise FitError(f"bad preset override: {e}") from e
        if z.fast_model not in ("latent", "linear"):
            raise FitError(f"bad preset override: fast_model must be 'latent' or 'linear', got {z.fast_model!r}")
        return z


def _file_hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class FitRun:
    """The state of one fit folder: paths, the plan, the done-markers."""

    def __init__(self, cfg: FitConfig, message: Callable[[str], None] = print, progress: bool = True):
        self.cfg, self.message, self.progress = cfg, message, progress
        self.sizes = cfg.sizes()
        for p, what in ((cfg.avatar, "avatar"), (cfg.groom, "groom")):
            if not Path(p).is_file():
                raise FitError(f"{p}: no such {what} file")
        self.out = Path(cfg.out)
        self.work = self.out / "work"
        self.done_dir = self.work / "done"
        d = dataclasses.asdict(cfg)
        d.pop("out")
        d["avatar"], d["groom"] = _file_hash(Path(cfg.avatar)), _file_hash(Path(cfg.groom))
        d["sizes"] = dataclasses.asdict(self.sizes)
        self.fingerprint = hashlib.sha256(json.dumps(d, sort_keys=True, default=list).encode()).hexdigest()
        self.seconds: dict[str, float] = {}  # wall-clock seconds per stage (the last run of each)
        self.cpu_seconds: dict[str, float] = {}  # CPU seconds of this process, all threads

    # ------------------------------------------------------------------ bookkeeping
    def check_folder(self) -> None:
        plan = self.work / "plan.json"
        if plan.exists():
            try:
                old = json.loads(plan.read_text()).get("fingerprint")
            except (OSError, json.JSONDecodeError) as e:
                raise FitError(f"{plan}: unreadable ({e}); remove the folder or choose another --out") from e
            if old != self.fingerprint:
                raise FitError(f"{self.out}: holds a fit of other inputs or settings (fingerprint {str(old)[:12]} != "
                               f"{self.fingerprint[:12]}); choose another --out or remove it")
        elif self.out.exists() and any(self.out.iterdir()):
            raise FitError(f"{self.out}: exists and is not a dgh fit folder; choose another --out")

    def is_done(self, stage: str) -> bool:
        return (self.done_dir / f"{stage}.json").exists()

    def mark_done(self, stage: str, info: dict) -> None:
        write_json(self.done_dir / f"{stage}.json", {"stage": stage, **info})

    def done_info(self, stage: str) -> dict:
        return json.loads((self.done_dir / f"{stage}.json").read_text())

    # ------------------------------------------------------------------ the plan
    def estimates(self) -> dict[str, tuple[str, float]]:
        """stage -> (what it does, estimated seconds on the reference machine)."""
        z = self.sizes
        from .data.appearance import preset_config as render_preset

        rp = render_preset(z.appearance)
        pts = z.guides * z.vertices
        train_img = z.appearance_frames[0] * (rp.ring_views + rp.random_views)
        test_img = z.appearance_frames[1] * max(1, rp.test_views_per_frame)
        n_test = max(1, int(round(z.sequences * z.test_fraction)))
        ev_frames = n_test * (z.eval_frames or z.frames)
        s1 = lambda n: (n / 4096) * (1 if z.stage1 == "toy" else 8)  # noqa: E731  (cost ~ points x width)
        return {
            "avatar": ("voxelize the avatar, find axes, scale, neck pivot", 5 + _COST["avatar"] * 50_000),
            "groom": ("fit the groom to the scalp, pick guides, remove baked hair", 5.0),
            "dataset": (f"settle + simulate {z.sequences} motions x {z.frames} frames of {z.guides} guides x {z.vertices}",
                        _COST["sim"] * pts * (z.settle_frames + z.sequences * z.frames) * 16 / 16),
            "fast": _fast_estimate(z, pts, n_test),
            "coarse": (f"train coarse ({z.stage1} model) {z.coarse_steps} steps", z.coarse_steps * _COST["coarse"] * s1(4096)),
            "fine": (f"train fine {z.fine_steps} steps", z.fine_steps * _COST["fine"] * s1(4096)),
            "appearance_data": (f"render {train_img + test_img} images at {rp.resolution} px", (train_img + test_img) * _COST["render"]
                                * (rp.resolution / 64) ** 2),
            "appearance": (f"train appearance ({z.appearance}) {z.appearance_steps} steps", z.appearance_steps * _COST["appearance"]),
            "eval": (f"{n_test} held-out motions, {ev_frames} frames: rigid + 6 learned", 10 + ev_frames * pts * _COST["eval"] * 4),
            "export": ("write the model folder", 2.0),
        }

    def plan_text(self) -> str:
        est = self.estimates()
        todo = [s for s in STAGES if not self.is_done(s)]
        lines = [f"dgh fit: {self.cfg.avatar} + {self.cfg.groom} -> {self.out} (preset {self.sizes.name})"]
        for i, s in enumerate(STAGES):
            what, sec = est[s]
            state = "done" if s not in todo else f"~{_fmt(sec)}"
            lines.append(f"  {i + 1}. {s:<16} {what:<70} {state}")
        lines.append(f"  estimated time left on a 2-core CPU: {_fmt(sum(est[s][1] for s in todo))}")
        return "\n".join(lines)

    def write_plan(self) -> None:
        est = self.estimates()
        write_json(self.work / "plan.json", {"fingerprint": self.fingerprint, "config": dataclasses.asdict(self.cfg),
                                             "sizes": dataclasses.asdict(self.sizes), "stages": list(STAGES),
                                             "estimated_seconds": {s: v[1] for s, v in est.items()}})


def _fast_estimate(z: FitPreset, points: int, n_test: int) -> tuple[str, float]:
    """The fast stage's plan line and seconds: the basis and coefficients (~ points x frames), then for
    the latent model its rollout steps (~ motions per step x frames, and the MLP's width squared;
    independent of the strand count, the state being ``rank`` numbers)."""
    base = 2 + _COST["fast"] * points * z.sequences * z.frames
    if z.fast_model == "linear":
        return f"fit the linear fast model (rank {z.fast_rank}, {z.fast_history} motion frames) in closed form", base
    batch = min(z.fast_batch, max(1, z.sequences - n_test))
    per_frame = _COST["fast_frame"] + batch * (_COST["fast_motion"] + _COST["fast_width"] * z.fast_hidden ** 2)
    return (f"train the latent fast model (rank {z.fast_rank}, MLP {z.fast_hidden}) {z.fast_steps} rollout steps x {batch}",
            base + z.fast_steps * z.frames * per_frame)


def _cpu_seconds() -> float:
    """CPU seconds of this process (all threads) and of its finished children (torchrun workers)."""
    import resource

    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + ch.ru_utime + ch.ru_stime


def _run_distributed(run: FitRun, stage: str, stop_after: int | None = None) -> dict | None:
    """``stage`` under ``torch.distributed.run`` with ``nproc`` gloo workers (:mod:`dgh_avatar.fit_worker`);
    returns the info rank 0 wrote, or None when ``stop_after`` stopped it early (tests)."""
    import os
    import subprocess
    import sys

    from .fit_worker import worker_result_path

    res = worker_result_path(run.work, stage)
    res.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={run.cfg.nproc}",
           "-m", "dgh_avatar.fit_worker", str(run.out), stage]
    if stop_after is not None:
        cmd += ["--stop-after", str(stop_after)]
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    run.message(f"  {stage}: {run.cfg.nproc} torchrun workers (gloo): {' '.join(cmd[1:])}")
    rc = subprocess.run(cmd, env=env).returncode
    if rc != 0:
        raise FitError(f"{run.out}: the {stage} stage's {run.cfg.nproc} torchrun workers failed (exit {rc}); rerun the "
                       f"same command to continue from its last checkpoint")
    try:
        info = json.loads(res.read_text())["info"]
    except (OSError, ValueError, KeyError) as e:
        raise FitError(f"{res}: the {stage} workers finished without their result ({e})") from e
    res.unlink()
    return info


def _fmt(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min" if seconds < 7200 else f"{seconds / 3600:.1f} h"


def run_fit(cfg: FitConfig, *, message: Callable[[str], None] = print, progress: bool = True,
            stop_after_stage: str | None = None, stage_hooks: dict | None = None) -> dict:
    """Run (or continue) every stage; returns the summary (also ``DIR/fit_report.json``).

    ``stop_after_stage``: return after that stage (tests, and to look at an intermediate result).
    ``stage_hooks``: ``{stage: kwargs}`` passed to that stage (tests: ``{"coarse": {"stop_after": 3}}``
    interrupts training as a kill would, leaving its checkpoint to resume from)."""
    from .fit_stages import STAGE_FUNCTIONS
    from .io_utils import remove_stale_temporaries

    if stop_after_stage is not None and stop_after_stage not in STAGES:
        raise FitError(f"stop_after_stage must be one of {', '.join(STAGES)}")
    run = FitRun(cfg, message, progress)
    run.check_folder()
    run.work.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(run.out)  # a killed run's atomic_write temporaries, at any depth (image folders too)
    message(run.plan_text())
    run.write_plan()
    est = run.estimates()
    measured, predicted = 0.0, 0.0
    hooks = stage_hooks or {}
    for i, stage in enumerate(STAGES):
        if run.is_done(stage):
            run.seconds[stage] = float(run.done_info(stage).get("seconds", 0.0))
            run.cpu_seconds[stage] = float(run.done_info(stage).get("cpu_seconds", 0.0))
        else:
            left = sum(est[s][1] for s in STAGES[i:] if not run.is_done(s))
            # this machine vs the reference, from the stages run so far (60 s of prior weight: one short
            # stage says little)
            factor = (measured + 60.0) / (predicted + 60.0)
            message(f"[{i + 1}/{len(STAGES)}] {stage}: {est[stage][0]} (~{_fmt(est[stage][1] * factor)}; "
                    f"all left ~{_fmt(left * factor)})")
            t0, c0 = time.perf_counter(), _cpu_seconds()
            if cfg.nproc > 1 and stage in ("coarse", "fine"):
                info = _run_distributed(run, stage, **hooks.get(stage, {}))
            else:
                info = STAGE_FUNCTIONS[stage](run, **hooks.get(stage, {}))
            if info is None:  # interrupted on purpose (stage_hooks): no marker
                return {"stopped_in": stage}
            sec, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
            run.seconds[stage] = sec
            run.cpu_seconds[stage] = cpu
            measured += sec
            predicted += est[stage][1]
            run.mark_done(stage, {"seconds": sec, "cpu_seconds": cpu, **info})
            message(f"[{i + 1}/{len(STAGES)}] {stage}: done in {_fmt(sec)} ({_fmt(cpu)} of CPU)")
        if stage == stop_after_stage:
            return {"stopped_after": stage}
    report = {"out": str(run.out), "preset": run.sizes.name, "seconds": run.seconds,
              "total_seconds": float(sum(run.seconds.values())),
              "cpu_seconds": run.cpu_seconds, "total_cpu_seconds": float(sum(run.cpu_seconds.values())), "eval": run.done_info("eval").get("summary", {})}
    write_json(run.out / "fit_report.json", report)
    return report


def save_npz(path: Path, **arrays) -> None:
    with atomic_write(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def copy_atomic(src: Path, dst: Path) -> None:
    with atomic_write(dst) as tmp:
        shutil.copyfile(src, tmp)


__all__ = ["FIT_PRESETS", "FitConfig", "FitError", "FitPreset", "FitRun", "MODEL_FORMAT", "STAGES", "run_fit"]
