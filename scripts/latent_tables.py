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
          "linear_motion_projected": "Pose-space linear fit + head motion + projection (reference)",
          "coarse_uncompacted_projected": "Ours coarse, the uncompacted model, + projection",
          "full_uncompacted": "Ours full, the uncompacted model (every strand a guide, float32 basis)",
          "full_uncompacted_projected": "Ours full, uncompacted, + projection",
          "no_attention": "Ours w/o attention: fine stage from the hair state at t-1 only (same basis, uncompacted)",
          "no_attention_projected": "Ours w/o attention + projection"}
KEYS = ("l2", "chamfer", "flow", "penetration")


def _ablation(methods: dict) -> dict | None:
    """The paper's ablation order on one groom, from the measured rows: full < w/o attention < coarse
    (L2, projected: the SDK's output; all three the uncompacted models on one basis), and w/o SDF (the full
    model without its projection) penetrating most."""
    projected = ("full_uncompacted_projected", "no_attention_projected", "coarse_uncompacted_projected")
    if not all(k in methods for k in projected + ("full_uncompacted",)):
        return None
    l2 = {k: methods[k]["l2"] for k in projected}
    pen = {k: methods[k]["penetration"] for k in projected + ("full_uncompacted",)}  # full_uncompacted: w/o SDF
    return {"l2": l2, "penetration": pen,
            "full_lt_no_attention_lt_coarse": l2[projected[0]] < l2[projected[1]] < l2[projected[2]],
            "no_sdf_penetrates_most": pen["full_uncompacted"] == max(pen.values())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "results" / "deformation.json"), help="report to write (default results/deformation.json)")
    a = ap.parse_args(argv)
    grooms = {}
    for f in sorted((ROOT / "results").glob("latent_*.json")):
        style = f.stem[len("latent_"):]
        rep = json.loads(f.read_text())
        methods = {k: {m: v[m] for m in KEYS} for k, v in rep["rows"].items()}
        # the ablation compares models on the same basis and guides: the uncompacted full model (the
        # shipped file is its compacted copy; curly's report is the uncompacted model itself)
        unc = rep.get("uncompacted_rows") or (rep["rows"] if not rep.get("compacted_from") else None)
        if unc:
            for k in ("full", "full_projected"):
                methods[k.replace("full", "full_uncompacted")] = {m: unc[k][m] for m in KEYS}
            methods["coarse_uncompacted_projected"] = {m: unc["coarse_projected"][m] for m in KEYS}
        for k, v in (rep.get("no_attention_rows") or {}).items():
            if k in ("full", "full_projected"):
                methods[k.replace("full", "no_attention")] = {m: v[m] for m in KEYS}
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
                         "ablation": _ablation(methods),
                         "notes": {"no_attention": "the paper's 'w/o atten.' (its appendix: the flow from V^{t-1} only): the "
                                                   "fine stage sees the hair state at t-1 only (scripts/train_latent_stage1.py "
                                                   "--states 1 --basis-from the full model)",
                                   "no_sdf": "the latent model has no SDF loss; its raw rows are it without the SDF projection"}}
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
              "methods": top, "ratios": ratios, "ablation": _ablation(top), "grooms": grooms, "method_labels": {k: LABELS[k] for k in top},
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
