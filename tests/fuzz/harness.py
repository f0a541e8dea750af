"""Fuzz campaigns: mutants written by the parent, read by a limited worker process (:mod:`worker`).

A worker that dies (a segfault, an abort) is a ``crash``; one that does not answer within
``hard_seconds`` is killed and counted as a ``hang``; either way a fresh worker takes the next case.
Mutant ``i`` of target ``T`` is a pure function of the seed files and the key ``"T:i"``
(:func:`mutants.mutate`), so any failure is reproduced with ``run_fuzz.py --target T --case i``.
"""
from __future__ import annotations

import json
import os
import random
import select
import shutil
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from mutators import mutate
from targets import SHARED, TARGETS, folder_kinds

HERE = Path(__file__).resolve().parent
PYTHON = sys.executable
BAD = ("unnamed", "wrong", "invalid", "memory", "timeout", "crash", "hang")


class Worker:
    """One long-lived reader process (imports once: a fresh Python with torch takes seconds)."""

    def __init__(self, memory_mb: int = 1024, seconds: float = 10.0, hard_seconds: float = 120.0):
        self.memory_mb, self.seconds, self.hard_seconds = memory_mb, seconds, hard_seconds
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def start(self) -> None:
        env = dict(os.environ, PYTHONWARNINGS="ignore")
        self.proc = subprocess.Popen(
            [PYTHON, str(HERE / "worker.py"), "--memory-mb", str(self.memory_mb), "--seconds", str(self.seconds)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, bufsize=1, env=env)
        self.starts += 1
        ready = self._read(600.0)  # imports on a busy machine
        if not ready or not ready.get("ready"):
            raise RuntimeError(f"fuzz worker did not start ({ready})")

    def _read(self, timeout: float) -> dict | None:
        """The next reply; None on silence (the process is left alone) or on EOF (it is reaped)."""
        assert self.proc is not None and self.proc.stdout is not None
        r, _, _ = select.select([self.proc.stdout], [], [], timeout)
        if not r:
            return None
        line = self.proc.stdout.readline()
        if not line:
            self.proc.wait()
            return None
        return json.loads(line)

    def run(self, target: str, path: Path) -> dict:
        if self.proc is None or self.proc.poll() is not None:
            self.start()
        assert self.proc is not None and self.proc.stdin is not None
        t0 = time.monotonic()
        try:
            self.proc.stdin.write(json.dumps({"target": target, "path": str(path)}) + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            pass
        reply = self._read(self.hard_seconds)
        if reply is None:
            if self.proc.poll() is None:  # alive but silent: stuck in C code past the alarm
                self.proc.kill()
                self.proc.wait()
                self.proc = None
                return {"outcome": "hang", "seconds": time.monotonic() - t0}
            code = self.proc.returncode
            self.proc = None
            return {"outcome": "crash", "message": f"worker exited with {code}"}
        reply["seconds"] = time.monotonic() - t0
        return reply

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None


@dataclass
class Report:
    target: str
    mutants: int = 0
    outcomes: Counter = field(default_factory=Counter)
    failures: list[dict] = field(default_factory=list)  # the BAD cases, with their keys
    error_types: Counter = field(default_factory=Counter)
    seconds: float = 0.0
    slowest: float = 0.0

    def to_dict(self) -> dict:
        return {"target": self.target, "mutants": self.mutants, "outcomes": dict(self.outcomes),
                "error_types": dict(self.error_types), "failures": self.failures[:50],
                "seconds": round(self.seconds, 1), "slowest_case_s": round(self.slowest, 2)}


def pick_seed(target: str, seeds: list[Path], i: int) -> Path:
    """Seed of case ``i``: the tiny generated seeds in turn, a real (larger) file every tenth case."""
    real = [p for p in seeds if SHARED in p.parents]
    made = [p for p in seeds if p not in real] or real
    if real and i % 10 == 9:
        return real[(i // 10) % len(real)]
    return made[i % len(made)]


def write_mutant(target: str, seeds: list[Path], i: int, workdir: Path) -> Path:
    """Mutant ``i`` of ``target`` under ``workdir`` (a file, or a copy of a seed folder with one file
    mutated or deleted); its name is unique so no library cache can hand back an older mutant."""
    t, _ = TARGETS[target]
    key = f"{target}:{i}"
    seed = pick_seed(target, seeds, i)
    if not t.folder:
        out = workdir / f"{target}_{i}{t.suffix}"
        out.write_bytes(mutate(seed.read_bytes(), t.kinds, key))
        return out
    rng = random.Random(key + ":file")
    out = workdir / f"{target}_{i}"
    shutil.copytree(seed, out, copy_function=os.link)  # hard links: only the mutated file is new
    files = sorted(p for p in out.rglob("*") if p.is_file())
    # the small structured files (manifest, cameras, npz) matter more than one PNG among many
    weights = [8 if p.suffix in (".json", ".npz") else 1 for p in files]
    victim = rng.choices(files, weights)[0]
    data = victim.read_bytes()
    victim.unlink()  # break the hard link before writing
    if rng.random() > 0.04:
        victim.write_bytes(mutate(data, folder_kinds(victim), key))
    return out


def remove(p: Path) -> None:
    if p.is_dir():
        shutil.rmtree(p, ignore_errors=True)
    else:
        p.unlink(missing_ok=True)


def campaign(worker: Worker, target: str, seeds: list[Path], n: int, workdir: Path, start: int = 0,
             progress=None) -> Report:
    """Run mutants ``start .. start+n-1`` of ``target``."""
    rep = Report(target)
    t0 = time.monotonic()
    workdir.mkdir(parents=True, exist_ok=True)
    for i in range(start, start + n):
        p = write_mutant(target, seeds, i, workdir)
        res = worker.run(target, p)
        remove(p)
        rep.mutants += 1
        rep.outcomes[res["outcome"]] += 1
        rep.slowest = max(rep.slowest, res.get("seconds", 0.0))
        if res.get("type") and res["outcome"] == "error":
            rep.error_types[res["type"]] += 1
        if res["outcome"] in BAD:
            rep.failures.append({"case": i, **res})
        if progress is not None:
            progress(rep)
    rep.seconds = time.monotonic() - t0
    return rep


def reproduce(target: str, seeds: list[Path], i: int, workdir: Path) -> Path:
    """Write mutant ``i`` of ``target`` and leave it there (to debug it in-process)."""
    workdir.mkdir(parents=True, exist_ok=True)
    return write_mutant(target, seeds, i, workdir)
