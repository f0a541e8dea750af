"""Held-out L2 of coarse checkpoints on every K-th frame of all test sequences (a quick check).

`dgh eval deformation` is the evaluation of record (its sequence and frame subset, every method);
this only answers "did the coarse model get better on held-out motion?" between training runs,
in about a minute per checkpoint on one core. L2 = mean point distance / the groom's bounding-box
diagonal, as in the evaluation. Sessions 8-9 quoted these numbers (straight, ``--every 10``).

    .venv/bin/python experiments/coarse_heldout.py --data runs/stage1_cpu/data_straight runs/stage1_p9/straight_coarse.pt
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from dgh_avatar.metrics import l2_error  # noqa: E402
from dgh_avatar.threads import set_threads  # noqa: E402
from dgh_avatar.train.checkpoint import build_model, load_checkpoint  # noqa: E402
from dgh_avatar.train.stage1 import VolumeMaker, coarse_predict, load_geometry_data, motion_input  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="+", help="coarse checkpoints (training checkpoints or exported ones)")
    p.add_argument("--data", required=True, help="geometry dataset whose test split is evaluated")
    p.add_argument("--every", type=int, default=10, help="every K-th frame of each test sequence")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    set_threads(a.threads)
    test = load_geometry_data(a.data, "test")
    diag = test.bbox_diagonal()
    frames = [(i, t) for i, s in enumerate(test.sequences) for t in range(0, len(s), a.every)]
    rigid = [l2_error(test.rigid(i, t).reshape(-1, 3), test.sequences[i].positions[t].reshape(-1, 3), diag) for i, t in frames]
    print(f"{len(frames)} frames of {len(test.sequences)} test sequences; rigid L2 {np.mean(rigid):.4f}", flush=True)
    for path in a.checkpoints:
        model = build_model(load_checkpoint(path, "coarse"))
        vm = VolumeMaker(model.grid, test.body, model.cfg.volume.truncation_voxels)
        err = []
        with torch.no_grad():
            for i, t in frames:
                s = test.sequences[i]
                pred = coarse_predict(model, vm, test.rigid(i, t).reshape(-1, 3), vm.body_sdf(s.pose(t)), s.pose(t),
                                      motion=motion_input(model.cfg, s, t))
                err.append(l2_error(pred, s.positions[t].reshape(-1, 3), diag))
        print(f"{path}: L2 {np.mean(err):.4f} ({np.mean(err) / np.mean(rigid):.3f}x rigid)", flush=True)


if __name__ == "__main__":
    main()
