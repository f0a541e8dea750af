"""Thread hygiene: the ``dgh demo`` frame loop alone and beside one competing busy process.

Rows (``dgh bench`` schema; each measured in a fresh child process, since the thread policy of
:mod:`dgh_avatar.threads` applies when ``dgh_avatar`` is imported):

- ``demo_loop_alone``: seconds per frame of the demo's frame loop (``dgh_avatar.animate.animate_to_folder``
  on the demo avatar: hair layer step, merged PLY written, video frame rendered by the software
  rasterizer), the thread policy on (the default).
- ``demo_loop_busy``: the same beside one busy process (``python -c 'while True: pass'``);
  baseline ``demo_loop_alone``, so ``ratio`` = alone / busy seconds (target: >= 1/3, at most 3x slower).
- ``demo_loop_alone_policy_off``, ``demo_loop_busy_policy_off``: the same with ``DGH_THREAD_POLICY=off``
  (the libraries' defaults: spinning OpenMP workers, a multi-threaded OpenBLAS), the "before".

``params`` give the CPU seconds per frame of the child, the load average when it ended (other work on
the machine counts: compare the rows of one run) and the thread settings the child saw.

Run alone: ``python benchmarks/bench_threads.py [--quick]``.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def child(frames: int) -> dict:
    """Runs in the child: build the demo avatar, time the frame loop."""
    from dgh_avatar.animate import animate_to_folder
    from dgh_avatar.motion import random_motion
    from dgh_avatar.pretrained import load_demo_avatar
    from dgh_avatar.threads import describe

    avatar = load_demo_avatar("straight")
    motion = random_motion(frames + 2, fps=30, seed=0)
    with tempfile.TemporaryDirectory() as d:
        animate_to_folder(avatar, motion.slice(0, 2), Path(d) / "warm", video=True, preview=False, progress=False)
        t0, c0 = time.perf_counter(), time.process_time()
        animate_to_folder(avatar, motion, Path(d) / "run", video=True, preview=False, progress=False)
        secs, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = len(motion)
    return {"seconds": secs / n, "cpu_seconds": cpu / n, "frames": n, "load_average": round(os.getloadavg()[0], 2),
            "hair": type(avatar.layers["hair"].dynamics).__name__, "threads": describe()}


def measure(frames: int, busy: bool, policy: bool) -> dict:
    env = dict(os.environ)
    if not policy:
        env["DGH_THREAD_POLICY"] = "off"
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
    try:
        out = subprocess.run([sys.executable, __file__, "--child", str(frames)], env=env, cwd=ROOT, check=True,
                             capture_output=True, text=True, timeout=3600)
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    return json.loads(out.stdout.strip().splitlines()[-1])


def run(quick: bool = False) -> list[dict]:
    frames = 6 if quick else 12
    rows = []
    for policy in (True, False):
        suffix = "" if policy else "_policy_off"
        alone = f"demo_loop_alone{suffix}"
        for busy in (False, True):
            r = measure(frames, busy, policy)
            name = f"demo_loop_{'busy' if busy else 'alone'}{suffix}"
            rows.append({"name": name, "params": {"busy_processes": int(busy), "thread_policy": "on" if policy else "off",
                                                  "frames_timed": r["frames"], "cpu_seconds": round(r["cpu_seconds"], 4),
                                                  "load_average": r["load_average"], "hair_dynamics": r["hair"],
                                                  **{f"threads_{k}": v for k, v in r["threads"].items()}},
                         "seconds": r["seconds"], "per_second": 1.0 / r["seconds"],
                         "baseline": alone if busy else None, "ratio": None})
            print(f"{name:32s} {r['seconds']:.3f} s/frame ({r['cpu_seconds']:.3f} CPU-s), load {r['load_average']}",
                  file=sys.stderr, flush=True)
    return rows


if __name__ == "__main__":
    if "--child" in sys.argv:
        print(json.dumps(child(int(sys.argv[sys.argv.index("--child") + 1]))))
        sys.exit(0)
    from dgh_avatar.bench import fill_ratios, machine_info, to_markdown

    rep = {"machine": machine_info(), "rows": fill_ratios(run(quick="--quick" in sys.argv))}
    print(json.dumps(rep, indent=2))
    print(to_markdown(rep))
