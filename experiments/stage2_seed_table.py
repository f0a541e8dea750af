"""Stage II results over training seeds -> results/appearance_seeds.{json,md}
(:mod:`dgh_avatar.eval.seeds`). Each ``--run SEED JSON`` is a `dgh eval appearance` report:
results/appearance.json for the shipped seed-0 models, runs/stage2_seed<S>_<groom>/results/appearance.json
from experiments/stage2_seed_check.sh.

    .venv/bin/python experiments/stage2_seed_table.py --run 0 results/appearance.json \\
        --run 1 runs/stage2_seed1_ponytail/results/appearance.json --run 2 runs/stage2_seed2_ponytail/results/appearance.json \\
        --run 1 runs/stage2_seed1_straight/results/appearance.json --run 2 runs/stage2_seed2_straight/results/appearance.json \\
        --out results/appearance_seeds

Seeds are per groom: one seed may appear once per groom (the reports above hold one groom each,
results/appearance.json both).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from dgh_avatar.eval.seeds import SeedTableError, seed_markdown, seed_table  # noqa: E402
from dgh_avatar.io_utils import atomic_write, write_json  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", nargs=2, action="append", metavar=("SEED", "JSON"), required=True,
                   help="a training seed and the evaluation report of its models (repeat)")
    p.add_argument("--groom", action="append", help="only these grooms (repeat; default all in the reports)")
    p.add_argument("--out", default="results/appearance_seeds", help="writes OUT.json and OUT.md")
    a = p.parse_args()
    try:
        runs = [(int(s), Path(j)) for s, j in a.run]
    except ValueError:
        sys.exit(f"--run takes SEED JSON with an integer seed, got {a.run}")
    try:
        table = seed_table(runs, a.groom)
    except SeedTableError as e:
        sys.exit(str(e))
    command = "experiments/stage2_seed_table.py " + " ".join(
        [f"--groom {g}" for g in a.groom or []] + [f"--run {s} {j}" for s, j in a.run] + [f"--out {a.out}"])
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out.with_suffix(".json"), {"command": command, "grooms": table}, indent=1)
    md = seed_markdown(table, command)
    with atomic_write(out.with_suffix(".md")) as tmp:
        tmp.write_text(md)
    print(md)


if __name__ == "__main__":
    main()
