"""Train the latent Stage I model (dgh_avatar.models.latent) on a geometry dataset and evaluate it on the
paper's protocol (every held-out sequence x every frame), through the SDK's inference path
(dgh_avatar.fast.FastHairDynamics), against rigid hair.

    .venv/bin/python scripts/train_latent_stage1.py runs/data_v2/straight --out dgh_avatar/checkpoints/stage1_straight_fast.pt \
        --json results/latent_straight.json [--rank 64] [--hidden 256] [--steps 1500] [--noise 0.0]

Rows: rigid, coarse (quasi-static stage alone), full (coarse + recurrent fine stage), each raw and
projected out of the body ("output" projection, the SDK default). L2 and Chamfer in units of the
groom's bounding-box diagonal (dgh_avatar.metrics), penetration = share of hair points inside the body.
Resumable: the rollout training keeps its state in OUT.resume.pt (deleted when the checkpoint is written).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", help="geometry dataset folder (dgh dataset geometry)")
    ap.add_argument("--out", required=True, help="checkpoint to write (.pt)")
    ap.add_argument("--json", help="evaluation report to write")
    ap.add_argument("--rank", type=int, default=64, help="basis size (default 64)")
    ap.add_argument("--hidden", type=int, default=256, help="fine-stage MLP width, 0 = linear (default 256)")
    ap.add_argument("--steps", type=int, default=1500, help="rollout training steps (default 1500)")
    ap.add_argument("--lr", type=float, default=3e-4, help="rollout learning rate (default 3e-4)")
    ap.add_argument("--noise", type=float, default=0.0, help="state noise, x the residual RMS (default 0)")
    ap.add_argument("--states", type=int, default=2, choices=(1, 2), help="past hair states the fine stage sees: 2 (t-1 "
                    "and t-2, the model) or 1 (t-1 only: the paper's 'w/o attention' ablation) (default 2)")
    ap.add_argument("--eval-only", action="store_true", help="evaluate an existing --out checkpoint")
    ap.add_argument("--compact", metavar="CKPT", help="instead of training, write a smaller copy of CKPT to --out "
                    "(--guides-every, --half-basis) and evaluate that")
    ap.add_argument("--guides-every", type=int, default=1, help="with --compact: keep every n-th strand as a guide (default 1)")
    ap.add_argument("--half-basis", action="store_true", help="store the basis in float16 (default float32)")
    ap.add_argument("--basis-from", metavar="CKPT", help="train on the basis of this latent checkpoint (no PCA): e.g. "
                    "the linear reference (--hidden 0) on the shipped model's basis")
    ap.add_argument("--chamfer-every", type=int, default=10, help="Chamfer on every n-th frame (default 10)")
    a = ap.parse_args(argv)

    import numpy as np

    from dgh_avatar.eval.deformation import _sequence_metrics
    from dgh_avatar.fast import FastHairDynamics
    from dgh_avatar.train.latent import LatentTrainConfig, fit_latent, save_latent_checkpoint
    from dgh_avatar.train.stage1 import load_geometry_data

    t0 = time.time()
    test = load_geometry_data(a.data, "test")
    report: dict = {"data": a.data, "checkpoint": a.out, "command": " ".join(sys.argv)}
    if a.compact:
        import torch

        from dgh_avatar.fast import load_fast_checkpoint, model_from_checkpoint

        ck = load_fast_checkpoint(a.compact)
        model = model_from_checkpoint(ck)
        rows = np.arange(0, model.num_guides, max(a.guides_every, 1))
        small = model.guide_subset(rows)
        meta = dict(ck.get("meta", {}), compacted_from=a.compact, guides_every=a.guides_every, half_basis=a.half_basis)
        save_latent_checkpoint(a.out, small, meta, half_basis=a.half_basis)
        report["compacted_from"] = a.compact
        print(f"wrote {a.out}: {len(rows)} guides, basis {'float16' if a.half_basis else 'float32'}, "
              f"{Path(a.out).stat().st_size / 1e6:.1f} MB", flush=True)
    elif not a.eval_only:
        train = load_geometry_data(a.data, "train")
        print(f"loaded {len(train.sequences)} training / {len(test.sequences)} test sequences in {time.time() - t0:.0f} s", flush=True)
        cfg = LatentTrainConfig(rank=a.rank, hidden=a.hidden, steps=a.steps, lr=a.lr, noise=a.noise, states=a.states)
        every = max(1, cfg.steps // 10)
        given = None
        if a.basis_from:
            from dgh_avatar.fast import load_fast_checkpoint

            bst = load_fast_checkpoint(a.basis_from)["state"]
            given = (bst["mean"].float().numpy(), bst["basis"].float().numpy())
        model, fit = fit_latent(train, cfg, test=test, resume=a.out + ".resume.pt", basis=given,
                                on_step=lambda s, d: print(f"  step {s} loss {d['loss']:.4g}", flush=True) if s % every == 0 else None)
        del train
        diag = test.bbox_diagonal()
        meta = {"data": a.data, "groom_hash": test.groom_hash, "bbox_diagonal": diag, "config": fit["config"],
                "trained_on": "XPBD frames (no teacher network)", "made_by": "scripts/train_latent_stage1.py"}
        save_latent_checkpoint(a.out, model, meta)
        Path(a.out + ".resume.pt").unlink(missing_ok=True)
        report["fit"] = fit
        print(json.dumps({k: v for k, v in fit.items() if k != "config"}, indent=1), flush=True)
    diag = test.bbox_diagonal()
    rows = {}
    rigid = [_sequence_metrics(np.stack([s.pose(t).apply(test.canonical) for t in range(len(s))]).astype(np.float32), s, test,
                               diag, a.chamfer_every) for s in test.sequences]
    runs = {"rigid": rigid}
    for name, fine in (("coarse", False), ("full", True)):
        for proj in ("none", "output"):
            dyn = FastHairDynamics.from_checkpoint(a.out, groom=test.canonical, collider=test.collider, projection=proj,
                                                   use_fine=fine)
            runs[name + ("_projected" if proj == "output" else "")] = [
                _sequence_metrics(np.asarray(dyn.run(s.motion())), s, test, diag, a.chamfer_every) for s in test.sequences]
    for name, per in runs.items():
        rows[name] = {"l2": float(np.mean([p["l2"].mean() for p in per])),
                      "chamfer": float(np.mean([p["chamfer"].mean() for p in per])),
                      "flow": float(np.mean([p["flow"].mean() for p in per])),
                      "penetration": float(np.mean([p["penetration"].mean() for p in per]))}
    for name, row in rows.items():
        row["l2_vs_rigid"] = row["l2"] / rows["rigid"]["l2"]
        row["chamfer_vs_rigid"] = row["chamfer"] / rows["rigid"]["chamfer"]
        print(f"{name:20s} L2 {row['l2']:.4f} ({row['l2_vs_rigid']:.3f}x rigid)  chamfer {row['chamfer']:.4f} "
              f"({row['chamfer_vs_rigid']:.3f}x)  flow {row['flow']:.5f}  penetration {row['penetration']:.3%}", flush=True)
    report.update({"test_sequences": len(test.sequences), "frames": len(test.sequences[0]), "rows": rows,
                   "seconds": time.time() - t0})
    if a.json:
        from dgh_avatar.io_utils import atomic_write

        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(Path(a.json)) as tmp:
            tmp.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
