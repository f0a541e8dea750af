"""``dgh bench``: the performance table.

Each module ``benchmarks/bench_<name>.py`` (of the checkout, or installed as
``dgh_avatar/benchmarks``) defines ``run(quick: bool)
-> list[dict]`` returning rows ``{"name", "params", "seconds", "per_second", "baseline",
"ratio"}``; ``ratio`` compares a row with its ``baseline`` row measured in the same run, so
numbers from different machines are never compared directly.
"""
from __future__ import annotations

import importlib.util
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch


def benchmarks_dir() -> Path:
    """``benchmarks/`` of the source checkout (an editable install), else the copy an installed
    package carries as ``dgh_avatar/benchmarks`` (pyproject.toml maps it)."""
    here = Path(__file__).resolve().parent
    for d in (here.parent / "benchmarks", here / "benchmarks"):
        if d.is_dir() and any(d.glob("bench_*.py")):
            return d
    raise FileNotFoundError(f"no benchmarks found in {here.parent / 'benchmarks'} (a checkout) or {here / 'benchmarks'} "
                            "(an installed package): reinstall dgh-avatar")


def available() -> list[str]:
    return sorted(p.stem[len("bench_"):] for p in benchmarks_dir().glob("bench_*.py"))


def describe(name: str) -> str:
    """The first line of a benchmark group's module docstring (read without running the module)."""
    import ast

    doc = ast.get_docstring(ast.parse((benchmarks_dir() / f"bench_{name}.py").read_text(encoding="utf-8")))
    return doc.strip().splitlines()[0] if doc else ""


def _load(name: str):
    path = benchmarks_dir() / f"bench_{name}.py"
    if not path.exists():
        raise ValueError(f"no benchmark {name!r}; available: {', '.join(available())}")
    spec = importlib.util.spec_from_file_location(f"dgh_benchmarks.bench_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(mod)
    if not hasattr(mod, "run"):
        raise ValueError(f"{path} has no run(quick) function")
    return mod


def machine_info() -> dict:
    info = {"platform": platform.platform(), "python": sys.version.split()[0], "torch": torch.__version__,
            "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "cuda": torch.cuda.is_available(), "processor": platform.processor() or platform.machine()}
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def fill_ratios(rows: list[dict]) -> list[dict]:
    """ratio = baseline seconds / row seconds (> 1: the row is faster than its baseline)."""
    by_name = {r["name"]: r for r in rows}
    for r in rows:
        r.setdefault("per_second", None)
        r.setdefault("baseline", None)
        b = by_name.get(r.get("baseline")) if r.get("baseline") else None
        if r.get("ratio") is None:
            r["ratio"] = (b["seconds"] / r["seconds"]) if b and r["seconds"] > 0 else None
    return rows


def run(names: list[str] | None = None, quick: bool = False) -> dict:
    names = names or available()
    rows, t0 = [], time.perf_counter()
    for n in names:
        mod = _load(n)
        for r in mod.run(quick=quick):
            r.setdefault("group", n)
            rows.append(r)
    return {"machine": machine_info(), "quick": quick, "wall_seconds": time.perf_counter() - t0, "rows": fill_ratios(rows)}


def to_markdown(report: dict) -> str:
    m = report["machine"]
    lines = [f"# dgh bench\n", f"Machine: {m['processor']}, {m['cpu_count']} cores, torch {m['torch']}, "
             f"CUDA {'yes: ' + m.get('gpu', '') if m['cuda'] else 'no'}.\n",
             "| group | name | params | seconds | per second | baseline | ratio |", "|---|---|---|---|---|---|---|"]
    for r in report["rows"]:
        ps = f"{r['per_second']:.4g}" if r.get("per_second") else ""
        ratio = f"{r['ratio']:.3g}x" if r.get("ratio") else ""
        params = ", ".join(f"{k}={v}" for k, v in (r.get("params") or {}).items())
        lines.append(f"| {r.get('group', '')} | {r['name']} | {params} | {r['seconds']:.4g} | {ps} | {r.get('baseline') or ''} | {ratio} |")
    lines.append("\nratio = baseline seconds / row seconds, both measured in this run (> 1 means faster than the baseline).")
    return "\n".join(lines) + "\n"
