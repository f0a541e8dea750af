"""Run the reader fuzz campaigns outside pytest (the long mode), or write one mutant to debug it.

    .venv/bin/python tests/fuzz/run_fuzz.py --mutants 10000 --json fuzz_long.json     # every target
    .venv/bin/python tests/fuzz/run_fuzz.py --targets bvh,motion_npz --mutants 500
    .venv/bin/python tests/fuzz/run_fuzz.py --targets bvh --case 123 --out /tmp/m       # reproduce one case

The JSON report has, per target: mutants, outcomes by kind (ok, error, and the bad ones: unnamed, wrong,
invalid, memory, timeout, crash, hang), the project error types seen, the first failures with their case
numbers, the seconds taken and the slowest case.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import BAD, Worker, campaign, reproduce  # noqa: E402
from seeds import make_seeds, seed_sizes  # noqa: E402
from targets import TARGETS  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--targets", default="", help="comma-separated target names (default: all)")
    ap.add_argument("--mutants", type=int, default=200, help="mutants per target (default 200)")
    ap.add_argument("--start", type=int, default=0, help="first case number (default 0)")
    ap.add_argument("--json", default="", help="write the report here")
    ap.add_argument("--case", type=int, default=None, help="only write mutant CASE of the (single) target")
    ap.add_argument("--out", default="", help="folder for seeds and mutants (default: a temporary folder)")
    ap.add_argument("--memory-mb", type=int, default=1024, help="address space a case may add (default 1024 MiB)")
    ap.add_argument("--seconds", type=float, default=10.0, help="time limit per case (default 10 s)")
    args = ap.parse_args(argv)
    names = [t for t in args.targets.split(",") if t] or list(TARGETS)
    unknown = [t for t in names if t not in TARGETS]
    if unknown:
        ap.error(f"unknown targets {unknown}; known: {', '.join(TARGETS)}")
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="dgh_fuzz_"))
    seeds = make_seeds(root / "seeds", names)
    if args.case is not None:
        for name in names:
            print(reproduce(name, seeds[name], args.case, root / "mutants"))
        return 0
    worker = Worker(args.memory_mb, args.seconds)
    report = {"mutants_per_target": args.mutants, "start": args.start, "seed_sizes": {k: v for k, v in
              seed_sizes(seeds).items()}, "targets": {}}
    t0 = time.monotonic()
    bad_total = 0
    try:
        for name in names:
            def save_partial(rep, name=name):
                if args.json and rep.mutants % 500 == 0:
                    report["targets"][name] = {**rep.to_dict(), "partial": True}
                    report["seconds"] = round(time.monotonic() - t0, 1)
                    Path(args.json).write_text(json.dumps(report, indent=2))

            rep = campaign(worker, name, seeds[name], args.mutants, root / "mutants", args.start, save_partial)
            report["targets"][name] = rep.to_dict()
            bad = sum(rep.outcomes[k] for k in BAD)
            bad_total += bad
            print(f"{name:24s} {rep.mutants:6d} mutants {rep.seconds:7.1f} s  {dict(rep.outcomes)}", flush=True)
            for f in rep.failures[:5]:
                print(f"    case {f['case']}: {f['outcome']} {f.get('type', '')}: {f.get('message', '')[:160]} "
                      f"[{f.get('where', '')}]", flush=True)
            if args.json:
                report["seconds"] = round(time.monotonic() - t0, 1)
                Path(args.json).write_text(json.dumps(report, indent=2))
    finally:
        worker.close()
    report["worker_starts"] = worker.starts
    report["seconds"] = round(time.monotonic() - t0, 1)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 1 if bad_total else 0


if __name__ == "__main__":
    sys.exit(main())
