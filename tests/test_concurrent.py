"""Load: two ``dgh`` processes at once, into different folders, both finish correctly.

Two ``dgh animate`` runs with the same settings start together; both must exit 0, write complete outputs,
and agree byte for byte (the runs are deterministic, so sharing the machine, caches or temporary names
must not change a result). A ``dgh simulate`` beside a ``dgh animate`` checks two different commands.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_faults import ANIMATE, DGH, ENV, REPO, TIMEOUT, check_complete, visible  # noqa: E402


def start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(DGH + args, cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(p: subprocess.Popen) -> None:
    out, err = p.communicate(timeout=TIMEOUT)
    assert p.returncode == 0, err[-3000:]


def test_two_animate_runs_at_once_agree(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    procs = [start(ANIMATE + ["--out", str(a)]), start(ANIMATE + ["--out", str(b)])]
    for p in procs:
        finish(p)
    for d in (a, b):
        check_complete(d)
    names = [p.relative_to(a) for p in visible(a) if p.name != "report.json"]  # the report holds timings
    assert len([n for n in names if n.suffix == ".ply"]) == 8
    assert names == [p.relative_to(b) for p in visible(b) if p.name != "report.json"]
    for n in names:
        if n.suffix == ".npz":
            with np.load(a / n) as za, np.load(b / n) as zb:
                assert all(np.array_equal(za[k], zb[k]) for k in za.files), n
        else:
            assert (a / n).read_bytes() == (b / n).read_bytes(), n


def test_simulate_beside_animate(tmp_path):
    from dgh_avatar.adapters.usd import read_strands_npz_sequence

    sim_out = tmp_path / "sim.npz"
    procs = [start(["simulate", "--style", "short", "--strands", "20", "--vertices", "6", "--frames", "6",
                    "--settle-frames", "10", "--voxel-size", "0.02", "--quiet", "--seed", "4", "--out", str(sim_out)]),
             start(ANIMATE + ["--out", str(tmp_path / "anim")])]
    for p in procs:
        finish(p)
    seq = read_strands_npz_sequence(sim_out)
    assert seq.positions.shape[0] == 6 and seq.positions.shape[1:] == (20, 6, 3)
    assert np.isfinite(seq.positions).all()
    check_complete(tmp_path / "anim")
