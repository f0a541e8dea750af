"""How much does the head's recent motion add to a pose-space linear fit of the hair? (a diagnostic)

Fits the per-point ridge regression of dgh_avatar/eval/pose_space.py twice on a subset of hair
points: on the current pose's quadratic features, and on those plus the head's angular and linear
velocity over the last K frames (dgh_avatar.models.fine.head_motion). Prints the held-out L2 (mean
point distance / bbox diagonal) of rigid hair and of both fits. Session 7 (K = 8, 300 strands):
straight 0.0500 / 0.0159 / 0.0140 (all 10 test sequences), ponytail 0.0709 / 0.0340 / 0.0265 (3).

    .venv/bin/python scripts/pose_space_history.py runs/stage1_cpu/data_straight
    .venv/bin/python scripts/pose_space_history.py runs/stage1_pony/data_ponytail --extra runs/stage1_pony/data_ponytail_more
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dgh_avatar.eval.pose_space import _quadratic, pose_features  # noqa: E402
from dgh_avatar.models.fine import head_motion  # noqa: E402
from dgh_avatar.train.stage1 import load_geometry_data, merge_data  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", help="geometry dataset (its train and test splits)")
    p.add_argument("--extra", nargs="*", default=[], help="more training folders of the same groom")
    p.add_argument("--frames", type=int, default=8, help="K, frames of head motion (default 8)")
    p.add_argument("--strands", type=int, default=300, help="strands sampled for the fit (default 300)")
    p.add_argument("--ridge", type=float, default=1e-3)
    a = p.parse_args()
    parts = [load_geometry_data(d, "train") for d in [a.data] + a.extra]
    train = merge_data(parts) if len(parts) > 1 else parts[0]
    test = load_geometry_data(a.data, "test")
    S = train.canonical.shape[0]
    strands = np.random.default_rng(0).choice(S, min(S, a.strands), replace=False)
    can = train.canonical[strands]

    def collect(data):
        cur, mot, disp = [], [], []
        for s in data.sequences:
            cur.append(pose_features(s.rotvecs, s.translations))
            mot.append(np.stack([head_motion(s.rotvecs, s.translations, t, a.frames) for t in range(len(s))]))
            R = Rotation.from_rotvec(s.rotvecs).as_matrix()
            disp.append(np.stack([np.einsum("ji,svj->svi", R[t], s.positions[t][strands] - s.pose(t).apply(can)).reshape(-1)
                                  for t in range(len(s))]))  # in the head frame: the history features are too
        return np.concatenate(cur), np.concatenate(mot), np.concatenate(disp)

    (ctr, mtr, ytr), (cte, mte, yte) = collect(train), collect(test)
    mean, scale = ctr.mean(0), np.where(ctr.std(0) > 1e-9, ctr.std(0), 1.0)
    qtr, qte = _quadratic((ctr - mean) / scale), _quadratic((cte - mean) / scale)
    diag = train.bbox_diagonal()

    def held_out_l2(xtr, xte) -> float:
        mu, sd = xtr.mean(0), np.where(xtr.std(0) > 1e-9, xtr.std(0), 1.0)
        mu[0], sd[0] = 0.0, 1.0  # the constant column
        A, B = (xtr - mu) / sd, (xte - mu) / sd
        W = np.linalg.lstsq(A.T @ A + a.ridge * len(A) * np.eye(A.shape[1]), A.T @ ytr, rcond=None)[0]
        return float(np.linalg.norm((B @ W - yte).reshape(len(yte), -1, 3), axis=-1).mean() / diag)

    rigid = float(np.linalg.norm(yte.reshape(len(yte), -1, 3), axis=-1).mean() / diag)
    print(f"{len(ytr)} training / {len(yte)} test frames, {len(strands)} strands")
    print(f"rigid {rigid:.4f}  current pose {held_out_l2(qtr, qte):.4f}  "
          f"+ {a.frames} frames of head motion {held_out_l2(np.concatenate([qtr, mtr], 1), np.concatenate([qte, mte], 1)):.4f}")


if __name__ == "__main__":
    main()
