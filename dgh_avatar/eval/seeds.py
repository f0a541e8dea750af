"""Stage II results over training seeds: mean ± spread per groom and method, and the ablation gaps
seed by seed (a seed protocol beside results/appearance.md, whose table holds one seed per method).

Convention:
    Input: ``(seed, path)`` pairs of `dgh eval appearance` reports (:mod:`dgh_avatar.eval.appearance`).
    A method's row gathers every seed that evaluated it; a gap ``a - b`` (PSNR, dB) gathers the
    seeds that evaluated both. ``sd`` is the sample standard deviation (n - 1; ``None`` for one
    seed), and the per-seed values are kept so that an ordering can be judged against the noise.
    Reports of one groom made on different datasets (manifest fingerprints differ) are refused.
"""
from __future__ import annotations

import json
import statistics
from pathlib import Path

from ..errors import DGHError
from ..models.appearance import METHODS

GAPS = (("full", "no_blend"), ("no_blend", "no_tangent_blend"), ("full", "no_tangent_blend"))
METRICS = ("psnr", "ssim", "psnr_mask")


def _stats(values: list[float]) -> dict:
    return {"n": len(values), "mean": statistics.fmean(values),
            "sd": statistics.stdev(values) if len(values) > 1 else None, "min": min(values), "max": max(values)}


def _fingerprint(data: str) -> str | None:
    man = Path(data) / "manifest.json"
    return json.loads(man.read_text()).get("fingerprint") if man.is_file() else None


class SeedTableError(ValueError, DGHError):
    """Reports that cannot be gathered into one table (missing, duplicated, other datasets)."""


def seed_table(runs: list[tuple[int, Path]], grooms: list[str] | None = None) -> dict:
    """Gather ``(seed, report path)`` pairs of `dgh eval appearance` reports -> per groom:
    ``{"data": {SEED: {...}}, "methods": {METHOD: {SEED: metrics}}, "summary": {METHOD: {METRIC:
    stats}}, "gaps": {"A_minus_B_psnr": {"per_seed", "n", "mean", "sd", "min", "max", "positive_in"}}}``."""
    table: dict = {}
    for seed, path in runs:
        path = Path(path)
        if not path.is_file():
            raise SeedTableError(f"{path}: no such evaluation report")
        try:
            report = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise SeedTableError(f"{path}: not a JSON report ({e})") from None
        for g, entry in report.get("grooms", {}).items():
            if grooms and g not in grooms:
                continue
            t = table.setdefault(g, {"data": {}, "methods": {}})
            fp = _fingerprint(entry["data"])
            t["data"][str(seed)] = {"path": entry["data"], "fingerprint": fp, "report": str(path)}
            known = {d["fingerprint"] for d in t["data"].values() if d["fingerprint"]}
            if len(known) > 1:
                raise SeedTableError(f"{path}: groom {g!r} was evaluated on another dataset than the other seeds' ({sorted(known)})")
            for m, res in entry["methods"].items():
                per = t["methods"].setdefault(m, {})
                if str(seed) in per:
                    raise SeedTableError(f"{path}: seed {seed} of {g}/{m} is given twice")
                missing = [k for k in METRICS if not isinstance(res.get(k), (int, float))]
                if missing:
                    raise SeedTableError(f"{path}: {g}/{m} lacks {', '.join(missing)}")
                per[str(seed)] = {k: float(res[k]) for k in METRICS}
    if not table:
        raise SeedTableError("no groom to report (check --groom and the reports)")
    for g, t in table.items():
        t["summary"] = {m: {k: _stats([v[k] for v in per.values()]) for k in METRICS} for m, per in t["methods"].items()}
        t["gaps"] = {}
        for a, b in GAPS:
            pa, pb = t["methods"].get(a, {}), t["methods"].get(b, {})
            both = sorted(set(pa) & set(pb), key=int)
            if both:
                d = {s: pa[s]["psnr"] - pb[s]["psnr"] for s in both}
                t["gaps"][f"{a}_minus_{b}_psnr"] = {"per_seed": d, **_stats(list(d.values())),
                                                    "positive_in": sum(v > 0 for v in d.values())}
    return table


def _fmt(s: dict, digits: int) -> str:
    sd = "" if s["sd"] is None else f" ± {s['sd']:.{digits}f}"
    return f"{s['mean']:.{digits}f}{sd}"


def seed_markdown(table: dict, command: str) -> str:
    """The table of :func:`seed_table` as Markdown (``command``: how it was made)."""
    lines = ["# Stage II over training seeds", "",
             "Test split (unseen motion, novel views), full frame on white; mean ± sample standard deviation over",
             "the seeds listed, then each seed's value. Made by:", "", f"    {command}", ""]
    for g, t in table.items():
        fps = ", ".join(sorted({d["fingerprint"] or "unknown: dataset not found" for d in t["data"].values()}))
        lines += [f"## {g}", "", f"Dataset {next(iter(t['data'].values()))['path']} (fingerprint {fps}).", "",
                  "| method | seeds | PSNR (dB) | SSIM | PSNR in the hair mask | PSNR per seed |", "|---|---|---|---|---|---|"]
        for m in [m for m in METHODS if m in t["summary"]] + [m for m in t["summary"] if m not in METHODS]:
            s, per = t["summary"][m], t["methods"][m]
            seeds = ", ".join(sorted(per, key=int))
            each = ", ".join(f"{per[k]['psnr']:.2f}" for k in sorted(per, key=int))
            lines.append(f"| {m} | {seeds} | {_fmt(s['psnr'], 2)} | {_fmt(s['ssim'], 4)} | {_fmt(s['psnr_mask'], 2)} | {each} |")
        if t["gaps"]:
            lines += ["", "| gap (PSNR, dB) | seeds | mean ± sd | per seed | positive in |", "|---|---|---|---|---|"]
            for k, d in t["gaps"].items():
                each = ", ".join(f"{v:+.2f}" for v in d["per_seed"].values())
                sd = "" if d["sd"] is None else f" ± {d['sd']:.2f}"
                lines.append(f"| {k.removesuffix('_psnr').replace('_minus_', ' - ')} | {', '.join(d['per_seed'])} | "
                             f"{d['mean']:+.2f}{sd} | {each} | {d['positive_in']} of {d['n']} |")
        lines.append("")
    return "\n".join(lines)
