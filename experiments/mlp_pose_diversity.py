"""How well does the coarse stage's MLP M fit the pose dependence, and what limits it? (a diagnostic)

M alone (cpu-preset widths, E(p) with 8 frequencies + the pose; no volume features) is trained on
the displacement from the rigid groom of a fixed subset of strands, with every point from its own
random training frame (``--fpb 0``) or with ``--fpb F`` frames per step, as joint training must
(each frame there costs two U-Net passes). Prints training and held-out L2 (mean point distance /
bbox diagonal). Session 8, straight groom, 300 strands, 3000 steps of 8192 points at 1e-4:
held-out 0.0235 (``--fpb 0``) vs 0.0289 (``--fpb 2``), rigid 0.0500; ``--pose matrix --out head``
0.0236. This is what motivated the decoder stage (``dgh train coarse --feature-pool``).
Session 10 (same data regenerated; the first run reproduced 0.0235 exactly), held-out L2 after 3000
``--fpb 0`` steps, training L2 in brackets: cpu widths at 1e-4 0.0235 (0.0247); cpu widths at
``--lr 1e-3 --lr-final 1e-4`` 0.0220 (0.0229); the paper's widths ``--hidden 512,512,256,128`` at
1e-4 0.0227 (0.0238), ~2.7x slower per step; the paper's widths at 1e-3 -> 1e-4 0.0218 (0.0222).
The rate gains more than the width, the two together little more than the rate alone, and the
training L2 stays level with the held-out L2 in every run: neither closes the gap to the per-point
linear fit of ``dgh eval deformation --linear-baseline`` on the same points and frames (``--linear``:
0.0153 held-out, 0.0165 training).
Session 11, the point's identity as an input (``--pe canonical``: E(p) of the canonical position
instead of the posed one, which the model computes as E(H^-1 p), ``pe_head_frame``; ``--pe both``:
both), 3000 ``--fpb 0`` steps, held-out (training): canonical at 1e-4 0.0214 (0.0231), both at 1e-4
0.0217 (0.0233), canonical at ``--lr 1e-3 --lr-final 1e-4`` 0.0195 (0.0208). The identity gains 9%
at 1e-4 and 11% at the higher rate; with the rate, 17% over the posed E(p) at 1e-4.
Session 13, the head's motion over the last 16 frames as an extra input (``--motion 16``), ponytail
(27 training sequences), ``--pe canonical --lr 1e-3 --lr-final 1e-4 --steps 3000``: held-out 0.0374
(training 0.0156) without it, 0.0307 (0.0124) with it (-18%; rigid 0.0709). M alone overfits the
27 sequences either way; the per-point linear fit on the same inputs reaches 0.0271 on all test frames.

    .venv/bin/python experiments/mlp_pose_diversity.py --fpb 0
    .venv/bin/python experiments/mlp_pose_diversity.py --fpb 2
    .venv/bin/python experiments/mlp_pose_diversity.py --linear
    .venv/bin/python experiments/mlp_pose_diversity.py --fpb 0 --steps 3000 --hidden 512,512,256,128 --lr 1e-3 --lr-final 1e-4
    .venv/bin/python experiments/mlp_pose_diversity.py --fpb 0 --steps 3000 --pe canonical --lr 1e-3 --lr-final 1e-4
    .venv/bin/python experiments/mlp_pose_diversity.py --data runs/stage1_pony/data_ponytail --fpb 0 --steps 3000 --pe canonical --lr 1e-3 --lr-final 1e-4 --motion 16
"""
import sys, time, argparse
import numpy as np, torch
from scipy.spatial.transform import Rotation
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from dgh_avatar.train.stage1 import load_geometry_data
from dgh_avatar.models.mlp import ImplicitMLP
from dgh_avatar.models.encodings import positional_encoding, positional_encoding_dim
p = argparse.ArgumentParser()
p.add_argument("--data", default="runs/stage1_cpu/data_straight", help="geometry dataset (train and test splits)")
p.add_argument("--pose", default="rotvec"); p.add_argument("--out", default="world"); p.add_argument("--pe", default="world", choices=("world", "canonical", "both"), help="E(p) of the rigidly transformed point (the model's), of its canonical position, or both concatenated")
p.add_argument("--steps", type=int, default=2000); p.add_argument("--hidden", default="256,256,128,64")
p.add_argument("--lr", type=float, default=1e-4); p.add_argument("--lr-final", type=float, default=None, help="decay geometrically to this rate (default: constant)"); p.add_argument("--strands", type=int, default=300)
p.add_argument("--pe-freqs", type=int, default=8, help="E(p) frequencies (cpu preset 8, paper 10)")
p.add_argument("--linear", action="store_true", help="only fit the per-point linear reference (dgh_avatar.eval.pose_space) on the training split and print its L2 on the same points and frames")
p.add_argument("--motion", type=int, default=0, help="also give M the head motion of the last K frames (dgh_avatar.models.fine.head_motion, scaled by its training RMS)")
p.add_argument("--batch", type=int, default=8192); p.add_argument("--fpb", type=int, default=0, help="frames per batch (0: any)")
a = p.parse_args()
torch.manual_seed(0); torch.set_num_threads(1)
tr = load_geometry_data(a.data, "train"); te = load_geometry_data(a.data, "test")
S = tr.canonical.shape[0]
st = np.random.default_rng(0).choice(S, min(S, a.strands), replace=False)
can = tr.canonical[st].reshape(-1, 3)
lo = tr.canonical.reshape(-1, 3).min(0) - 0.3; hi = tr.canonical.reshape(-1, 3).max(0) + 0.3  # E(p) box
from dgh_avatar.models.fine import head_motion
def collect(d):
    R, P, Y, H = [], [], [], []
    for s in d.sequences:
        for t in range(len(s)):
            pose = s.pose(t); rig = pose.apply(can)
            R.append(s.rotvecs[t]); P.append(rig); Y.append(s.positions[t][st].reshape(-1, 3) - rig)
            H.append(head_motion(s.rotvecs, s.translations, t, a.motion) if a.motion else np.zeros(0, np.float32))
    return np.array(R, np.float32), np.array(P, np.float32), np.array(Y, np.float32), np.array(H, np.float32)
Rtr, Ptr, Ytr, Htr = collect(tr); Rte, Pte, Yte, Hte = collect(te)
hscale = float(np.sqrt((Htr ** 2).mean())) if a.motion else 1.0
Htr, Hte = Htr / hscale, Hte / hscale
Mtr = Rotation.from_rotvec(Rtr).as_matrix().astype(np.float32); Mte = Rotation.from_rotvec(Rte).as_matrix().astype(np.float32)
diag = tr.bbox_diagonal(); scale = float(np.sqrt((Ytr**2).sum(-1).mean()))
print("frames", len(Rtr), "points/frame", can.shape[0], "rms disp", scale, "rigid L2", np.linalg.norm(Yte, axis=-1).mean()/diag, flush=True)
cen = torch.tensor(0.5*(lo+hi)); half = torch.tensor(0.5*(hi-lo))
canT = torch.tensor(can)
def feats(fi, pi, R, M, P, H):
    rv = torch.tensor(R[fi]); m = torch.tensor(M[fi]); pw = torch.tensor(P[fi, pi])
    xs = {"world": [pw], "canonical": [canT[pi]], "both": [pw, canT[pi]]}[a.pe]
    pe = torch.cat([positional_encoding((x - cen) / half, a.pe_freqs) for x in xs], -1)
    h = rv if a.pose == "rotvec" else m.reshape(-1, 9)
    return torch.cat([pe, h, torch.tensor(H[fi])], -1), m
D = (2 if a.pe == "both" else 1) * positional_encoding_dim(3, a.pe_freqs) + (3 if a.pose == "rotvec" else 9) + 6 * a.motion
mlp = ImplicitMLP(D, tuple(int(v) for v in a.hidden.split(",")), 3, (2,), 0.2)
opt = torch.optim.Adam(mlp.parameters(), a.lr)
gamma = 1.0 if a.lr_final is None else (a.lr_final / a.lr) ** (1.0 / a.steps)
sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma)
rng = np.random.default_rng(1); N = can.shape[0]
def predict(x, m):
    y = mlp(x) * scale
    return torch.einsum("bij,bj->bi", m, y) if a.out == "head" else y
def evaluate(R, M, P, Y, H, nf=200):
    fi = np.linspace(0, len(R)-1, nf).astype(int); err = []
    with torch.no_grad():
        for f in fi:
            x, m = feats(np.full(N, f), np.arange(N), R, M, P, H)
            err.append((predict(x, m) - torch.tensor(Y[f])).norm(dim=-1).mean().item())
    return np.mean(err) / diag
if a.linear:  # the reference the networks are measured against, on exactly the points and frames evaluate() uses
    from dgh_avatar.eval.pose_space import PoseSpaceLinear
    lin = PoseSpaceLinear.fit(tr, motion_history=a.motion)
    def lin_disp(d):  # [frames, points, 3] in collect()'s order
        return np.concatenate([lin.run(s)[:, st].reshape(len(s), -1, 3) - np.stack([s.pose(t).apply(can) for t in range(len(s))]) for s in d.sequences])
    for name, d, Y in (("train", tr, Ytr), ("test", te, Yte)):
        fi = np.linspace(0, len(Y) - 1, 200).astype(int)
        print(f"linear reference {name} L2 {np.linalg.norm(lin_disp(d)[fi] - Y[fi], axis=-1).mean() / diag:.4f}", flush=True)
    sys.exit(0)
t0 = time.time()
for step in range(1, a.steps + 1):
    if a.fpb: fr = rng.integers(0, len(Rtr), a.fpb); fi = np.repeat(fr, a.batch // a.fpb)
    else: fi = rng.integers(0, len(Rtr), a.batch)
    pi = rng.integers(0, N, a.batch)
    x, m = feats(fi, pi, Rtr, Mtr, Ptr, Htr)
    loss = ((predict(x, m) - torch.tensor(Ytr[fi, pi]))**2).sum(-1).mean() / scale**2
    opt.zero_grad(); loss.backward(); opt.step(); sched.step()
    if step % 500 == 0 or step == a.steps:
        print(f"step {step} loss {loss.item():.4f} train L2 {evaluate(Rtr,Mtr,Ptr,Ytr,Htr):.4f} test L2 {evaluate(Rte,Mte,Pte,Yte,Hte):.4f} {time.time()-t0:.0f}s", flush=True)
