"""Hair deformation evaluation: the paper's Tables 2 and 3 and Fig. 6 on held-out sequences.

Convention:
    Methods (DESIGN.md section 5 keys): ``rigid`` (the canonical groom attached to the head, the
    lower bound), ``coarse`` (coarse model every frame, "w/o motion"), ``full`` (coarse at t = 0,
    fine recurrently after), ``no_attention`` (the fine model trained without cross-attention),
    ``no_sdf`` (models trained without the SDF loss), ``xpbd`` (the simulator's own output, i.e. the
    ground truth: the upper bound, zero error by construction; its penetration is the data's), and
    ``full_projected`` (``full`` with the optional collision / length projection on the output, so
    that its effect is reported separately: what the SDK's shipped hair layer runs by default),
    ``coarse_projected`` (the coarse model with the same projection), ``linear`` (a reference that
    is not DGH: per-point ridge regression on quadratic pose features, fitted to the training split,
    :mod:`dgh_avatar.eval.pose_space`; evaluated only when training data are given) and
    ``linear_motion`` (the same fit with the head's motion over the last ``linear_motion_history``
    frames as more inputs: a causal, non-DGH reference for the dynamics). Metric conventions: :mod:`dgh_avatar.metrics` (L2,
    Chamfer and flow in units of the groom's bounding-box diagonal; Chamfer not squared;
    penetration = share of points with body SDF < 0 under the exact body SDF of the data).

    Per sequence all frames are predicted by streaming (as in use); L2, flow and penetration use
    every frame, Chamfer every ``chamfer_every``-th frame (a k-d tree per frame is the slow part).
    Metrics are averaged over frames, then over sequences; per-time-step curves over sequences.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from ..metrics import UNITS, chamfer_distance, flow_error_per_step, l2_per_frame
from ..models.volumes import body_sdf

METHODS = ("rigid", "coarse", "full", "no_attention", "no_sdf", "xpbd", "full_projected", "coarse_projected", "linear",
           "linear_motion")
LABELS = {"rigid": "Rigged hair (rigid)", "coarse": "Ours coarse only (no fine stage: the paper's w/o motion row)", "full": "Ours full",
          "no_attention": "Ours w/o atten.", "no_sdf": "Ours w/o SDF", "xpbd": "XPBD (ground truth)",
          "full_projected": "Ours full + projection (the SDK default)",
          "coarse_projected": "Ours coarse + projection",
          "linear": "Pose-space linear fit (reference, not DGH)",
          "linear_motion": "Pose-space linear fit + head motion (reference, not DGH)"}


@dataclass
class Checkpoints:
    """Checkpoint paths of one groom's models (None: that method is skipped)."""

    coarse: str | None = None
    fine: str | None = None
    coarse_no_sdf: str | None = None
    fine_no_attention: str | None = None
    fine_no_sdf: str | None = None  # when the fine stage was also trained without the SDF loss

    def method_models(self) -> dict[str, tuple[str, str | None, str] | None]:
        """method -> (coarse, fine, projection) or None where checkpoints are missing."""
        c, f = self.coarse, self.fine
        return {
            "coarse": (c, None, "none") if c else None,
            "full": (c, f, "none") if c and f else None,
            "no_attention": (c, self.fine_no_attention, "none") if c and self.fine_no_attention else None,
            "no_sdf": (self.coarse_no_sdf, self.fine_no_sdf or f, "none") if self.coarse_no_sdf and (self.fine_no_sdf or f) else None,
            "full_projected": (c, f, "output") if c and f else None,
            "coarse_projected": (c, None, "output") if c else None,
        }


def _sequence_metrics(pred: np.ndarray, seq, data, diag: float, chamfer_every: int) -> dict:
    gt = seq.positions
    l2 = l2_per_frame(pred, gt, diag)
    flow = flow_error_per_step(pred, gt, diag) if len(seq) > 1 else np.zeros(0)
    frames = range(0, len(seq), max(chamfer_every, 1))
    ch = np.array([chamfer_distance(pred[t], gt[t], diag) for t in frames])
    pen = np.array([float((body_sdf(data.collider, pred[t].reshape(-1, 3), seq.pose(t)) < 0).mean()) for t in range(len(seq))])
    return {"l2": l2, "flow": flow, "chamfer": ch, "penetration": pen}


def evaluate_groom(test, checkpoints: Checkpoints, *, methods: Iterable[str] = METHODS, chamfer_every: int = 5,
                   max_sequences: int | None = None, max_frames: int | None = None, progress: bool = True,
                   train=None, linear_motion_history: int = 16) -> dict:
    """Evaluate one groom's models on held-out sequences (:class:`~dgh_avatar.train.stage1.Stage1Data`);
    ``max_frames`` keeps the first frames of each sequence (every method starts from frame 0);
    ``train``: the training sequences, for the ``linear`` / ``linear_motion`` references (skipped without
    them); ``linear_motion_history``: the frames of head motion ``linear_motion`` sees."""
    from ..dynamics import HairDynamics
    from ..models.checkpoint import load_checkpoint

    methods = [m for m in methods if m in METHODS]
    seqs = test.sequences[:max_sequences] if max_sequences else test.sequences
    if max_frames:
        seqs = [s.slice(0, max_frames) for s in seqs]
    if not seqs:
        raise ValueError("evaluation needs at least one test sequence")
    diag = test.bbox_diagonal()
    specs = checkpoints.method_models()
    out: dict[str, dict] = {}
    curves: dict[str, dict] = {}
    skipped: dict[str, str] = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(methods) * len(seqs), desc=f"eval {test.name}", unit="seq")
    for m in methods:
        t0 = time.perf_counter()
        dyn = None
        if m in ("linear", "linear_motion"):
            if train is None:
                skipped[m] = "no training data given"
                if bar is not None:
                    bar.update(len(seqs))
                continue
            if train.groom_hash != test.groom_hash:
                raise ValueError(f"the training data ({train.name}) come from groom {train.groom_hash}, the test data "
                                 f"from groom {test.groom_hash}")
            from .pose_space import PoseSpaceLinear

            linear = PoseSpaceLinear.fit(train, motion_history=linear_motion_history if m == "linear_motion" else 0)
            t0 = time.perf_counter()  # s / frame counts the prediction, not the fit
        if m in specs:
            if specs[m] is None:
                skipped[m] = "checkpoint not given"
                if bar is not None:
                    bar.update(len(seqs))
                continue
            c, f, proj = specs[m]
            trained_on = load_checkpoint(c, "coarse")["meta"].get("groom_hash")  # before the groom is fitted to it
            if trained_on not in (None, test.groom_hash):
                raise ValueError(f"{c}: trained on groom {trained_on}, the test data ({test.name}) come from groom "
                                 f"{test.groom_hash}: evaluate a checkpoint on the dataset of its own groom")
            dyn = HairDynamics.from_checkpoints(c, f, groom=test.canonical, collider=test.collider, projection=proj)
        per = []
        frames = 0
        for s in seqs:
            if m == "rigid":
                pred = np.stack([s.pose(t).apply(test.canonical) for t in range(len(s))]).astype(np.float32)
            elif m == "xpbd":
                pred = s.positions
            elif m in ("linear", "linear_motion"):
                pred = linear.run(s)
            else:
                pred = dyn.run(s.motion())
            frames += len(s)
            per.append(_sequence_metrics(pred, s, test, diag, chamfer_every))
            if bar is not None:
                bar.update(1)
        seconds = time.perf_counter() - t0
        # None where nothing was measured (flow needs 2 frames; Chamfer a frame on its stride)
        out[m] = {k: float(np.mean([p[k].mean() for p in per if p[k].size])) if any(p[k].size for p in per) else None
                  for k in ("l2", "chamfer", "flow", "penetration")}
        out[m]["seconds_per_frame"] = seconds / max(frames, 1) if m not in ("xpbd",) else None
        if m == "linear_motion":
            out[m]["motion_history"] = int(linear_motion_history)
        T = min(len(s) for s in seqs)
        curves[m] = {"flow": np.mean([p["flow"][:T - 1] for p in per], 0).tolist(),
                     "l2": np.mean([p["l2"][:T] for p in per], 0).tolist()}
    if bar is not None:
        bar.close()
    ratios = _ratios(out)
    return {"data": test.summary(), "bbox_diagonal_m": diag, "sequences": len(seqs), "frames": sum(len(s) for s in seqs),
            "checkpoints": checkpoints.__dict__, "methods": out, "per_step": curves, "ratios": ratios, "skipped": skipped}


def _mean_or_none(values: list) -> float | None:
    return None if any(v is None for v in values) else float(np.mean(values))


def _ratios(methods: dict) -> dict:
    """full / rigid per metric, where both were measured and rigid is not zero."""
    if "rigid" not in methods or "full" not in methods:
        return {}
    r, f = methods["rigid"], methods["full"]
    return {f"full_{k}_over_rigid": f[k] / r[k] for k in ("l2", "chamfer", "flow") if r[k] and f[k] is not None}


def evaluate_deformation(runs: Mapping[str, tuple], **kw) -> dict:
    """Evaluate several grooms ``name -> (test data, checkpoints)`` or ``(test data, checkpoints, training
    data)`` (the last for the ``linear`` / ``linear_motion`` references); ``methods`` holds the average over grooms."""
    grooms = {name: evaluate_groom(r[0], r[1], train=r[2] if len(r) > 2 else None, **kw) for name, r in runs.items()}
    names = [m for m in METHODS if all(m in g["methods"] for g in grooms.values())]
    avg = {m: {k: _mean_or_none([g["methods"][m][k] for g in grooms.values()]) for k in ("l2", "chamfer", "flow", "penetration")}
           for m in names}
    ratios = _ratios(avg)
    return {"units": {**UNITS, "bbox_diagonal": "per groom, of its canonical (settled) groom, in metres under grooms.*"},
            "methods": avg, "ratios": ratios, "grooms": grooms, "method_labels": {m: LABELS[m] for m in METHODS}}


# ---------------------------------------------------------------------- reports
def _f(v, digits: int = 4) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def markdown_report(report: dict, command: str | None = None) -> str:
    """The paper's Table 2 (comparison with rigged hair), Table 3 (ablation) and the projection effect."""
    g = report["grooms"]
    lines = ["# Hair deformation evaluation", ""]
    lines.append("Held-out sequences; L2 error, Chamfer distance (not squared) and flow error in units of each "
                 "groom's bounding-box diagonal; penetration = share of hair points inside the body (SDF < 0).")
    lines.append("")
    lines += ["## Table 2: hair deformation comparison", "",
              "| Groom | Ours Error | Ours Chamfer | Rigged Error | Rigged Chamfer | Error ratio | Chamfer ratio |",
              "|---|---|---|---|---|---|---|"]
    for name, r in g.items():
        m = r["methods"]
        if "full" in m and "rigid" in m:
            lines.append(f"| {name} | {_f(m['full']['l2'])} | {_f(m['full']['chamfer'])} | {_f(m['rigid']['l2'])} | "
                         f"{_f(m['rigid']['chamfer'])} | {_f(r['ratios'].get('full_l2_over_rigid'), 2)} | "
                         f"{_f(r['ratios'].get('full_chamfer_over_rigid'), 2)} |")
    a = report["methods"]
    if "full" in a and "rigid" in a:
        lines.append(f"| **Average** | **{_f(a['full']['l2'])}** | **{_f(a['full']['chamfer'])}** | {_f(a['rigid']['l2'])} | "
                     f"{_f(a['rigid']['chamfer'])} | {_f(report['ratios'].get('full_l2_over_rigid'), 2)} | "
                     f"{_f(report['ratios'].get('full_chamfer_over_rigid'), 2)} |")
    lines += ["", "Paper (Table 2, average): Ours 0.0832 / 0.0266, rigged 0.1639 / 0.0424 (ratios 0.51 / 0.63).", ""]
    lines += ["## Table 3: hair dynamics ablation (average over grooms)", "",
              "| Setting | L2 Error | Chamfer | Flow error | Penetration |", "|---|---|---|---|---|"]
    for m in ("no_sdf", "coarse", "no_attention", "full", "rigid", "xpbd"):
        if m in a:
            lines.append(f"| {LABELS[m]} | {_f(a[m]['l2'])} | {_f(a[m]['chamfer'])} | {_f(a[m]['flow'], 5)} | "
                         f"{a[m]['penetration']:.2%} |")
    lines += ["", "Paper (Table 3, L2): w/o SDF 0.1269, w/o motion 0.0964, w/o atten. 0.0909, full 0.0832.", ""]
    if "linear" in a or "linear_motion" in a:
        K = next((r["methods"]["linear_motion"].get("motion_history") for r in g.values() if "linear_motion" in r["methods"]), None)
        lines += ["## Reference: a pose-space linear fit (not DGH)", "",
                  "Per hair point, ridge regression of its displacement from the rigid groom on quadratic features of "
                  "the current head pose (gravity in the head frame, axis-angle, translation), fitted in closed form "
                  "to the training split (`dgh_avatar/eval/pose_space.py`). It is quasi-static like the paper's coarse "
                  "model but has one weight matrix per point, so it serves the training groom only."
                  + (f" The second fit also sees the head's angular and linear velocity over the last {K} frames "
                     "(linear terms): a causal filter of the head motion." if K is not None else ""), "",
                  "| Setting | L2 Error | Chamfer | Flow error | Penetration |", "|---|---|---|---|---|"]
        for m in [m for m in ("linear", "linear_motion", "coarse", "full") if m in a]:
            lines.append(f"| {LABELS[m]} | {_f(a[m]['l2'])} | {_f(a[m]['chamfer'])} | {_f(a[m]['flow'], 5)} | "
                         f"{a[m]['penetration']:.2%} |")
        lines.append("")
    if "full_projected" in a and "full" in a:
        lines += ["## Effect of the optional projection (collision push-out + segment lengths)", "",
                  "| Setting | L2 Error | Chamfer | Flow error | Penetration |", "|---|---|---|---|---|"]
        for m in [m for m in ("full", "full_projected", "coarse", "coarse_projected") if m in a]:
            lines.append(f"| {LABELS[m]} | {_f(a[m]['l2'])} | {_f(a[m]['chamfer'])} | {_f(a[m]['flow'], 5)} | "
                         f"{a[m]['penetration']:.2%} |")
        lines.append("")
    lines += ["## Per groom", ""]
    for name, r in g.items():
        lines.append(f"### {name}: {r['sequences']} sequences, {r['frames']} frames, {r['data'].get('strands')} strands x "
                     f"{r['data'].get('vertices')} vertices, bbox diagonal {r['bbox_diagonal_m']:.3f} m")
        lines += ["", "| Method | L2 | Chamfer | Flow | Penetration | s / frame |", "|---|---|---|---|---|---|"]
        for m, v in r["methods"].items():
            spf = v.get("seconds_per_frame")
            lines.append(f"| {LABELS.get(m, m)} | {_f(v['l2'])} | {_f(v['chamfer'])} | {_f(v['flow'], 5)} | "
                         f"{v['penetration']:.2%} | {'-' if spf is None else f'{spf:.3f}'} |")
        if r.get("skipped"):
            lines.append("")
            lines.append("Skipped: " + ", ".join(f"{k} ({v})" for k, v in r["skipped"].items()))
        lines.append("")
    if command:
        lines += ["Regenerate with:", "", "```", command, "```", ""]
    return "\n".join(lines)


def flow_plot(report: dict, path: str | os.PathLike) -> None:
    """Flow error (x 1e-3 bbox diagonals) per time step, averaged over grooms (paper Fig. 6)."""
    from ..plotting import line_plot

    series = {}
    for m in ("rigid", "coarse", "no_attention", "full", "no_sdf"):
        curves = [g["per_step"][m]["flow"] for g in report["grooms"].values() if m in g["per_step"]]
        if not curves or len(curves) != len(report["grooms"]):
            continue
        T = min(len(c) for c in curves)
        y = np.mean([c[:T] for c in curves], 0) * 1e3
        series[LABELS[m]] = (np.arange(1, T + 1), y)
    line_plot(series, path, title="Flow error per time step (x 1e-3 groom bbox diagonal)", xlabel="time step",
              ylabel="flow error x 1e-3")


def write_reports(report: dict, out_dir: str | os.PathLike, command: str | None = None,
                  json_path: str | os.PathLike | None = None, stem: str = "deformation") -> dict[str, str]:
    from ..io_utils import atomic_write, write_json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": Path(json_path) if json_path else out / f"{stem}.json", "markdown": out / f"{stem}.md",
             "plot": out / f"{stem}_flow.png"}
    rep = dict(report)
    if command:
        rep["command"] = command
    write_json(paths["json"], rep)
    with atomic_write(paths["markdown"]) as tmp:
        tmp.write_text(markdown_report(report, command))
    flow_plot(report, paths["plot"])
    return {k: str(v) for k, v in paths.items()}
