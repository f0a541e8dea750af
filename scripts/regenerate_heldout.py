"""Regenerate the held-out sequences of results/deformation.json (the first 2 test sequences of each
groom's dataset, their first 40 frames) without the datasets under runs/ (not in git).

Same groom, collider, simulator settings and motion seeds as the dataset writer
(dgh_avatar/data/geometry.py: sequence i has the motion random_motion(frames, seed=sequence_seed(0, i)),
simulated from the settled groom, which the shipped coarse checkpoint carries), so the sequences are the
committed ones as long as the simulator is: scripts/eval_fast_stage1.py checks that the rigid
baseline's L2 on them equals results/deformation.json's (it did to all digits, 2026-12-21, with the
simulator of commit 931fede).

    .venv/bin/python scripts/regenerate_heldout.py [OUT]   (default /tmp/heldout; about 1 CPU-minute)
"""
import sys
import time
from pathlib import Path

import numpy as np
from dgh_avatar.data.geometry import preset_config, sequence_seed
from dgh_avatar.motion import random_motion
from dgh_avatar.sim import BodyCollider, HairSimulator
from dgh_avatar.toy import make_groom, toy_body
from dgh_avatar.train.checkpoint import load_checkpoint

FR = 40
OUT = Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/heldout")
OUT.mkdir(parents=True, exist_ok=True)
CK = Path(__file__).resolve().parents[1] / "dgh_avatar" / "checkpoints"
jobs = [("straight", 2000, 100, [28, 32]), ("ponytail", 1000, 60, [2, 16])]
for style, strands, frames, ids in jobs:
    cfg = preset_config("cpu", style=style, num_strands=strands, frames=frames, seed=0)
    settled = np.asarray(load_checkpoint(CK / f"stage1_{style}_coarse.pt", "coarse")["meta"]["canonical"], np.float32)
    groom = make_groom(style, strands, cfg.num_vertices, seed=0)
    col = BodyCollider.from_body(toy_body(), voxel_size=cfg.voxel_size)
    col.save(OUT / f"{style}_collider.npz")
    sim = HairSimulator(groom.points, col, cfg.sim)
    sim.settled = settled
    for i in ids:
        m = random_motion(cfg.frames, cfg.fps, seed=sequence_seed(0, i), pivot=sim.pivot, amplitude=cfg.motion_amplitude).slice(0, FR)
        t = time.perf_counter()
        res = sim.simulate(m, progress=False)
        np.savez(OUT / f"{style}_{i}.npz", positions=res.positions, rotvecs=m.rotvecs, translations=m.translations,
                 pivot=m.pivot, fps=m.fps, settled=settled)
        print(style, i, res.positions.shape, time.perf_counter() - t, flush=True)
