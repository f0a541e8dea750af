"""``dgh bench``: the performance table (JSON + Markdown)."""
from __future__ import annotations

from ._args import add_common


def register(sub) -> None:
    b = add_common(sub.add_parser("bench", help="the performance table (JSON + Markdown)",
                                  description="Speed benchmarks from benchmarks/bench_*.py (see --list). Each row is "
                                              "measured beside a baseline in the same run (the ratio column), so "
                                              "tables from different machines compare by ratio."), json_out=True)
    b.add_argument("--only", default=None, help="comma-separated benchmark groups (see --list)")
    b.add_argument("--quick", action="store_true", help="smaller sizes, for a fast check")
    b.add_argument("--markdown", default=None, metavar="FILE", help="also write the Markdown table")
    b.add_argument("--list", action="store_true", help="list the benchmark groups")
    b.set_defaults(func=run_bench)


def seed_everything(seed: int) -> None:
    import random

    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def run_bench(a) -> int:
    from .. import bench
    from ..io_utils import write_json

    if a.list:
        names = bench.available()
        w = max(map(len, names))
        print("\n".join(f"{n:<{w}}  {bench.describe(n)}" for n in names))
        print("\nrun: dgh bench --only NAME[,NAME] [--quick] (a full run of every group takes minutes)")
        return 0
    seed_everything(a.seed)
    report = bench.run(a.only.split(",") if a.only else None, quick=a.quick)
    md = bench.to_markdown(report)
    print(md)
    write_json(a.json, report)
    if a.markdown:
        from ..io_utils import atomic_write

        with atomic_write(a.markdown) as tmp:
            tmp.write_text(md)
    return 0
