"""Linear references on a cpu-preset geometry dataset (issue 24): the low-rank pose-space model
(dgh_avatar.models.fast.FastStage1, rank 64, ridge 1e-3) fitted in closed form to every `every`-th training
frame of the XPBD data, with K frames of head-motion history (0 = quasi-static), evaluated on every held-out
sequence x every frame against rigid hair, raw and projected out of the body.

    .venv/bin/python experiments/linear_reference.py runs/data_v2/straight 3 0,16 out.json

Needs a dataset from runs/data_v2/gen_v2.sh (not in git). Memory: every training sequence is loaded
(float32) and the frame matrix is float64: the straight groom at every 3rd frame peaked at 23 GB RSS, so
use every 4th-6th frame on a 24 GB machine. Result (2026-12-21, straight, 10 x 100 held-out frames):
K=16 projected 0.384x rigid, K=0 projected 0.511x.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import sys, time, json
import numpy as np
from dgh_avatar.train.stage1 import load_geometry_data
from dgh_avatar.train.distill import fit_fast_model
from dgh_avatar.fast import FastHairDynamics
from dgh_avatar.eval.pose_space import motion_features
from dgh_avatar.eval.deformation import _sequence_metrics
data, every = sys.argv[1], int(sys.argv[2])
t0 = time.time()
tr = load_geometry_data(data, "train"); te = load_geometry_data(data, "test")
print(f"loaded {len(tr.sequences)} train / {len(te.sequences)} test in {time.time()-t0:.0f} s", flush=True)
diag = te.bbox_diagonal()
canon = np.asarray(tr.canonical, np.float64)
def frames_of(d, K):
    rv, trn, mo, disp = [], [], [], []
    for s in d.sequences:
        mf = motion_features(s.rotvecs, s.translations, K)
        for t in range(0, len(s), every):
            p = s.pose(t)
            rv.append(s.rotvecs[t]); trn.append(s.translations[t]); mo.append(mf[t])
            disp.append((s.positions[t] - p.apply(canon)).reshape(-1).astype(np.float32))
    return {"rotvecs": np.array(rv), "translations": np.array(trn),
            "motion": np.array(mo) if K else np.zeros((len(rv), 0)), "displacement": np.array(disp)}
rigid_per = [_sequence_metrics(np.stack([s.pose(t).apply(te.canonical) for t in range(len(s))]), s, te, diag, 10)
             for s in te.sequences]
rigid = float(np.mean([p["l2"].mean() for p in rigid_per]))
res = {"data": data, "every": every, "test_sequences": len(te.sequences), "frames": len(te.sequences[0]),
       "rigid_l2": rigid, "rows": []}
print(f"rigid {rigid:.4f}", flush=True)
for K in [int(k) for k in sys.argv[3].split(",")]:
    fr = frames_of(tr, K)
    c0 = time.process_time()
    model, rep = fit_fast_model(tr.canonical, fr, rank=64, ridge=1e-3, motion_history=K)
    fit_cpu = time.process_time() - c0
    del fr
    for proj in ("none", "output"):
        dyn = FastHairDynamics(model, collider=te.collider, projection=proj)
        per = [_sequence_metrics(np.asarray(dyn.run(s.motion())), s, te, diag, 10) for s in te.sequences]
        l2 = float(np.mean([p["l2"].mean() for p in per])); pen = float(np.mean([p["penetration"].mean() for p in per]))
        row = {"K": K, "projection": proj, "l2": l2, "ratio": l2 / rigid, "penetration": pen, "fit_cpu_s": fit_cpu,
               "train_residual_m": rep["rms_fit_residual_m"]}
        res["rows"].append(row); print(row, flush=True)
json.dump(res, open(sys.argv[4], "w"), indent=1)
