"""How much does the paper's curvature blending mix each groom? (a diagnostic for Stage II's Table 3)

For every test frame of each appearance dataset, the blending weights the `full` model applies
(:func:`dgh_avatar.models.appearance.curvature_weights`: ``w_i = kappa_i / max kappa`` per strand,
``kappa_i = |t_i - t_{i-1}|``) and the turn angle between neighbouring segments. ``w_i`` is the share
of segment i's SH colour and opacity taken from segment i-1, so w near 1 copies the previous
segment's appearance rather than averaging with it. Prints per groom: the mean turn angle, mean and
median w, and the share of segments with w > 0.7 (segment 0, always w = 0, left out).

Session 12 (test splits, 40 frames x 1000 strands x 23 segments each), mean turn / mean w / median
w / w > 0.7: straight 5.0 deg / 0.18 / 0.10 / 5%; ponytail 6.8 deg / 0.23 / 0.11 / 8%; curly
55.1 deg / 0.67 / 0.66 / 36%.

    .venv/bin/python experiments/curvature_weight_stats.py straight=runs/stage2_cpu/data_straight \\
        ponytail=runs/stage2_pony/data_ponytail curly=runs/stage2_curly/data_curly
"""
from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from dgh_avatar.data.appearance import AppearanceDataset  # noqa: E402
from dgh_avatar.models.appearance import curvature_weights  # noqa: E402
from dgh_avatar.strand_gaussians import segment_frames  # noqa: E402


def stats(root: str) -> dict:
    pts = torch.from_numpy(AppearanceDataset(root, "test").points).double()  # [T, S, V, 3]
    T, S, V, _ = pts.shape
    _, tan, _ = segment_frames(pts.reshape(T * S, V, 3))
    w = curvature_weights(tan)[:, 1:]
    turn = torch.rad2deg(torch.acos((tan[:, 1:] * tan[:, :-1]).sum(-1).clamp(-1, 1)))
    return {"frames": T, "strands": S, "turn_deg": float(turn.mean()), "w_mean": float(w.mean()),
            "w_median": float(w.median()), "w_over_0.7": float((w > 0.7).double().mean())}


def main() -> None:
    if len(sys.argv) < 2 or any("=" not in a for a in sys.argv[1:]):
        sys.exit(__doc__)
    print("| groom | frames x strands | mean turn (deg) | mean w | median w | w > 0.7 |\n|---|---|---|---|---|---|")
    for arg in sys.argv[1:]:
        name, root = arg.split("=", 1)
        s = stats(root)
        print(f"| {name} | {s['frames']} x {s['strands']} | {s['turn_deg']:.1f} | {s['w_mean']:.2f} | {s['w_median']:.2f} | "
              f"{s['w_over_0.7']:.0%} |")


if __name__ == "__main__":
    main()
