"""Assemble results/deformation.json (the keys of `dgh eval deformation --json`) from the latent Stage I
models' full-protocol reports (results/latent_<groom>.json, scripts/train_latent_stage1.py) and the linear
references on the same data (results/linear_reference_<groom>_v2.json, experiments/linear_reference.py).

    .venv/bin/python scripts/latent_tables.py [--out results/deformation.json]

Methods: rigid, coarse (quasi-static stage alone), full (coarse + recurrent fine stage), each raw and
``_projected``; ``linear`` / ``linear_motion``: the pose-space linear model without / with 16 frames of head
motion (raw), where that reference was run for the groom. Top-level ``methods`` and ``ratios`` average the
grooms that have the row.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LABELS = {"rigid": "Rigid hair (settled groom attached to the head)",
          "coarse": "Ours coarse: quasi-static latent stage (current pose only)",
          "full": "Ours full: coarse + recurrent fine stage (states t-1, t-2, head motion)",
          "coarse_projected": "Ours coarse + projection",
          "full_projected": "Ours full + projection (the SDK default)",
          "linear": "Pose-space linear fit (reference, not DGH)",
          "linear_motion": "Pose-space linear fit + 16 frames of head motion (reference, not DGH)",
          "linear_projected": "Pose-space linear fit + projection (reference)",
          "linear_motion_projected": "Pose-space linear fit + head motion + projection (reference)"}
KEYS = ("l2", "chamfer", "flow", "penetration")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "results" / "deformation.json"), help="report to write (default results/deformation.json)")
    a = ap.parse_args(argv)
    grooms = {}
    for f in sorted((ROOT / "results").glob("latent_*.json")):
        style = f.stem[len("latent_"):]
        rep = json.loads(f.read_text())
        methods = {k: {m: v[m] for m in KEYS} for k, v in rep["rows"].items()}
        lin = ROOT / "results" / f"linear_reference_{style}_v2.json"
        if lin.exists():
            lr = json.loads(lin.read_text())
            for row in lr["rows"]:
                name = ("linear_motion" if row["K"] else "linear") + ("_projected" if row["projection"] == "output" else "")
                methods[name] = {"l2": row["l2"], "penetration": row["penetration"], "chamfer": None, "flow": None}
        fit = rep.get("fit", {})
        grooms[style] = {"data": rep["data"], "bbox_diagonal_m": None, "sequences": rep["test_sequences"],
                         "frames": rep["frames"], "checkpoints": {"latent": rep["checkpoint"]}, "methods": methods,
                         "ratios": {"full_l2_over_rigid": methods["full_projected"]["l2"] / methods["rigid"]["l2"],
                                    "full_chamfer_over_rigid": methods["full_projected"]["chamfer"] / methods["rigid"]["chamfer"],
                                    "full_flow_over_rigid": methods["full_projected"]["flow"] / methods["rigid"]["flow"]},
                         "fit": {k: fit.get(k) for k in ("rank", "explained_variance", "test_basis_residual_m", "cpu_seconds")},
                         "skipped": {"no_attention": "the latent model has no attention (its fine stage reads the fed-back "
                                                     "states directly)",
                                     "no_sdf": "the latent model has no SDF loss; the raw rows are it without the SDF projection"}}
    if not grooms:
        print("no results/latent_<groom>.json: run scripts/train_latent_stage1.py first", file=sys.stderr)
        return 1
    top = {}
    for name in LABELS:
        vals = [g["methods"][name] for g in grooms.values() if name in g["methods"]]
        if vals:
            top[name] = {k: (sum(v[k] for v in vals) / len(vals) if all(v[k] is not None for v in vals) else None) for k in KEYS}
            top[name]["grooms"] = [s for s, g in grooms.items() if name in g["methods"]]
    ratios = {k: sum(g["ratios"][k] for g in grooms.values()) / len(grooms) for k in next(iter(grooms.values()))["ratios"]}
    report = {"units": {"l2": "mean point distance / groom bounding-box diagonal", "chamfer": "symmetric Chamfer / diagonal",
                        "flow": "mean per-frame displacement error / diagonal", "penetration": "share of hair points inside the body",
                        "bbox_diagonal": "metres"},
              "methods": top, "ratios": ratios, "grooms": grooms, "method_labels": {k: LABELS[k] for k in top},
              "protocol": "every held-out sequence x every frame (10 x 100 per groom), XPBD data of runs/data_v2",
              "command": "scripts/latent_tables.py (from scripts/train_latent_stage1.py reports)"}
    sys.path.insert(0, str(ROOT))
    from dgh_avatar.io_utils import atomic_write

    with atomic_write(Path(a.out)) as tmp:
        tmp.write_text(json.dumps(report, indent=1))
    for name, row in top.items():
        print(f"{name:24s} L2 {row['l2']:.4f}  ({', '.join(row['grooms'])})")
    print("ratios", {k: round(v, 3) for k, v in ratios.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
