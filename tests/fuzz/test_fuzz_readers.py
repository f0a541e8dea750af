"""Mutation fuzzing of every reader a user feeds files to (see targets.py for the list).

Each mutant must read as a valid result or raise the reader's own error naming the file; never another
exception, a hang (per-case alarm, and a hard timeout in the parent), a crash, or a large allocation (the
worker runs under RLIMIT_AS = its size after imports + 1 GiB).

Short mode (always): ``SHORT`` mutants per reader. Long mode: ``DGH_FUZZ_LONG=1`` runs 10,000 per reader
(marked slow); ``DGH_FUZZ_MUTANTS=N`` sets the short count. The long run outside pytest, with a JSON report:
``tests/fuzz/run_fuzz.py --mutants 10000 --json F``. A failure prints the case number; reproduce it with
``run_fuzz.py --targets T --case N --out DIR`` and read the file DIR/mutants/... in-process.
"""
from __future__ import annotations

import os
import sys
from collections import Counter
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import BAD, Worker, campaign  # noqa: E402
from seeds import make_seeds  # noqa: E402
from targets import SHARED, TARGETS  # noqa: E402

SHORT = int(os.environ.get("DGH_FUZZ_MUTANTS", "40"))
LONG = 10_000


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    return make_seeds(tmp_path_factory.mktemp("fuzz_seeds"))


@pytest.fixture(scope="module")
def worker():
    w = Worker(memory_mb=1024, seconds=20.0)
    yield w
    w.close()


def _check(rep, target: str) -> None:
    bad = [f for f in rep.failures if f["outcome"] in BAD]
    lines = [f"case {f['case']}: {f['outcome']} {f.get('type', '')}: {f.get('message', '')[:200]} [{f.get('where', '')}]"
             for f in bad[:10]]
    assert not bad, (f"{target}: {len(bad)} of {rep.mutants} mutants failed ({dict(rep.outcomes)}); reproduce with "
                     f"tests/fuzz/run_fuzz.py --targets {target} --case N --out DIR\n" + "\n".join(lines))
    # the mutator must really damage files: most mutants are refused, and the readers did answer
    assert rep.outcomes["error"] > 0, dict(rep.outcomes)


@pytest.mark.parametrize("target", list(TARGETS))
def test_seeds_read_cleanly(seeds, worker, target):
    """The unmutated seeds (generated, and the real files when present) read as valid results."""
    for p in seeds[target]:
        res = worker.run(target, p)
        assert res["outcome"] == "ok", (p, res)


@pytest.mark.parametrize("target", list(TARGETS))
def test_mutants_read_or_raise_named_error(seeds, worker, target, tmp_path):
    rep = campaign(worker, target, seeds[target], SHORT, tmp_path)
    _check(rep, target)


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("DGH_FUZZ_LONG") != "1", reason="long fuzzing: set DGH_FUZZ_LONG=1")
@pytest.mark.parametrize("target", list(TARGETS))
def test_long_mutants(seeds, worker, target, tmp_path):
    rep = campaign(worker, target, seeds[target], LONG, tmp_path, start=SHORT)  # cases after the short ones
    _check(rep, target)


def test_real_seeds_are_used_when_present(seeds):
    """One seed per real format from ../shared/data (the folder is optional: then only generated seeds)."""
    if not SHARED.is_dir():
        pytest.skip(f"{SHARED} is absent: fuzzing runs on generated seeds only")
    names = Counter(p.name for v in seeds.values() for p in v if SHARED in p.parents)
    wanted = {f for t, _ in TARGETS.values() for f in t.real}
    assert set(names) == {f for f in wanted if (SHARED / f).is_file()}
