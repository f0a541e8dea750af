"""Distil a shipped Stage I coarse model into the fast inference model (dgh_avatar/checkpoints/stage1_<groom>_fast.pt).

Teacher frames (dgh_avatar.train.distill.teacher_frames: the coarse model on every --every-th frame of
--motions random head motions of --frames frames, seeds from --seed on, none of the datasets') are
written to --teacher-data as they are made, so a killed run keeps its frames; --from-teacher-data
fits from such files (several: their frames are pooled) without running the teacher.

    .venv/bin/python scripts/distill_stage1.py --groom straight --motions 80 --every 10 --teacher-data runs/distill/straight.npz
    .venv/bin/python scripts/distill_stage1.py --groom straight --from-teacher-data runs/distill/straight.npz
"""
from __future__ import annotations

import argparse
import hashlib
import sys
import time
from pathlib import Path

import numpy as np


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--groom", default="straight", help="shipped groom style (default straight)")
    ap.add_argument("--motions", type=int, default=80, help="teacher motions (default 80)")
    ap.add_argument("--frames", type=int, default=100, help="frames per teacher motion (default 100, at 30 fps)")
    ap.add_argument("--every", type=int, default=10, help="teacher frames: every N-th frame of a motion (default 10)")
    ap.add_argument("--seed", type=int, default=1_000_003, help="first motion seed (default 1000003)")
    ap.add_argument("--teacher-data", type=Path, help="write the teacher frames here (npz, updated after every motion)")
    ap.add_argument("--from-teacher-data", type=Path, nargs="+", help="fit from these teacher-frame files instead")
    ap.add_argument("--rank", type=int, default=48, help="basis size K (default 48)")
    ap.add_argument("--ridge", type=float, default=1e-2, help="ridge weight per frame of the coefficient fit (default 0.01)")
    ap.add_argument("--motion-history", type=int, default=16, help="frames of head motion the coefficients see (default 16)")
    ap.add_argument("--out", type=Path, help="checkpoint (default dgh_avatar/checkpoints/stage1_<groom>_fast.pt)")
    ap.add_argument("--threads", type=int, default=0, help="CPU threads (default 0: dgh_avatar.threads' policy)")
    a = ap.parse_args(argv)

    import torch

    from dgh_avatar.dynamics import HairDynamics, default_body
    from dgh_avatar.fast import fast_checkpoint_for
    from dgh_avatar.io_utils import atomic_write
    from dgh_avatar.models.fast import FORMAT
    from dgh_avatar.pretrained import checkpoint_paths
    from dgh_avatar.threads import set_threads
    from dgh_avatar.train.distill import fit_fast_model, teacher_frames, teacher_motions

    set_threads(a.threads)
    paths = checkpoint_paths(a.groom)
    dyn = HairDynamics.from_checkpoints(paths.coarse, None, collider=default_body(), projection="none")
    if a.from_teacher_data:
        parts = [dict(np.load(p)) for p in a.from_teacher_data]
        frames = {k: np.concatenate([p[k] for p in parts]) for k in ("rotvecs", "translations", "motion", "displacement")}
        frames["seconds"] = float(sum(float(p["seconds"]) for p in parts))
    else:
        def save(i, part):
            if a.teacher_data is not None:
                a.teacher_data.parent.mkdir(parents=True, exist_ok=True)
                with atomic_write(a.teacher_data) as tmp:
                    with open(tmp, "wb") as f:
                        np.savez(f, **part)
            print(f"motion {i + 1}/{a.motions}: {len(part['displacement'])} frames, {float(part['seconds']):.0f} s", flush=True)

        frames = teacher_frames(dyn, teacher_motions(a.motions, a.frames, seed=a.seed), every=a.every, seed=a.seed,
                                on_motion=save)
    t0 = time.perf_counter()
    K = min(a.motion_history, frames["motion"].shape[1] // 6)
    frames = dict(frames, motion=frames["motion"][:, :6 * K])
    model, report = fit_fast_model(dyn.canonical, frames, rank=a.rank, ridge=a.ridge, motion_history=K)
    report["fit_seconds"] = time.perf_counter() - t0
    report["teacher_seconds"] = float(frames["seconds"])
    meta = {"groom": a.groom, "groom_hash": dyn.meta.get("groom_hash"), "num_vertices": int(dyn.canonical.shape[1]),
            "teacher": paths.coarse.name, "teacher_sha256": file_sha256(paths.coarse), "fit": report,
            "made_by": "scripts/distill_stage1.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "body": "dgh_avatar.dynamics.default_body() (the toy avatar's collider)", "date": time.strftime("%Y-%m-%d")}
    out = a.out or fast_checkpoint_for(paths.coarse)
    state = {k: (v.cpu() if isinstance(v, torch.Tensor) else (torch.from_numpy(v) if isinstance(v, np.ndarray) else v))
             for k, v in model.state().items()}
    state["basis"] = state["basis"].half()  # half the file; the rounding (1e-3 relative) is far below the fit's residual
    with atomic_write(out) as tmp:
        torch.save({"format": FORMAT, "state": state, "meta": meta}, tmp)
    print(f"{out}: rank {model.rank}, {report['frames']} teacher frames, explained variance "
          f"{report['explained_variance']:.5f}, RMS fit residual {report['rms_fit_residual_m'] * 1000:.2f} mm "
          f"(RMS displacement {report['rms_displacement_m'] * 1000:.1f} mm)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
