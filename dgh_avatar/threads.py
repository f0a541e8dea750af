"""The one place that decides the CPU threads of this process: torch, numba and the BLAS of numpy.

Why: three thread pools live in one ``dgh`` process (torch's OpenMP runtime, numba's OpenMP layer,
numpy's OpenBLAS), each sized to the machine and each spin-waiting after its parallel regions by
default. On an idle machine that costs nothing; beside other busy processes the spinning workers
take the cores the working thread needs, and a parallel region waits at its barrier for a
descheduled worker: `dgh demo` beside four busy processes on 2 cores ran 24.6 s a frame against
about 1 s idle (issue 25), far beyond the 3x a fair share of the cores explains.

Policy (:func:`configure_environment` at ``import dgh_avatar``, before torch, numpy or numba are
loaded when the program imports ``dgh_avatar`` first, as ``dgh`` does; :func:`configure` after):

- thread count: ``OMP_NUM_THREADS`` when set, else the cores this process may run on
  (``os.sched_getaffinity``, which ``taskset``, cgroups' cpusets and container limits set), not the
  machine's core count;
- ``OMP_WAIT_POLICY=PASSIVE`` and ``KMP_BLOCKTIME=0``: idle OpenMP workers (torch's and numba's
  runtimes, GNU or Intel) sleep at once instead of spinning;
- numba's threading layer ``omp`` (thread-safe, sleeps with the wait policy) with the same count;
- numpy's BLAS (OpenBLAS) single-threaded: the SDK's numpy products are small, and OpenBLAS'
  busy-waiting workers were a third pool competing for the same cores;
- torch's inter-op pool 1 thread (nothing here runs torch ops concurrently).

Every value the user set in the environment wins; ``DGH_THREAD_POLICY=off`` leaves everything at
the libraries' defaults (how the "before" figures of ``benchmarks/bench_threads.py`` are measured).
"""
from __future__ import annotations

import os

_configured: int | None = None


def policy_enabled() -> bool:
    return os.environ.get("DGH_THREAD_POLICY", "on").strip().lower() not in ("off", "0", "no", "false")


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity; the machine's count where that is unknown)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def default_threads() -> int:
    """``OMP_NUM_THREADS`` (its first value) when it is a positive integer, else :func:`available_cores`."""
    raw = os.environ.get("OMP_NUM_THREADS", "").split(",")[0].strip()
    if raw.isdigit() and int(raw) > 0:
        return int(raw)
    return available_cores()


def configure_environment() -> None:
    """Set the thread environment of the policy (only variables the user has not set). Effective
    for the libraries loaded after it; called first thing by ``import dgh_avatar``."""
    if not policy_enabled():
        return
    n = str(default_threads())
    for key, value in (("OMP_WAIT_POLICY", "PASSIVE"), ("KMP_BLOCKTIME", "0"), ("OPENBLAS_NUM_THREADS", "1"),
                       ("NUMBA_THREADING_LAYER", "omp"), ("NUMBA_NUM_THREADS", n)):
        os.environ.setdefault(key, value)


def configure(n: int | None = None) -> int:
    """Apply the policy to the loaded libraries: ``n`` threads (default :func:`default_threads`) for
    torch and numba, one inter-op thread. Returns the count used. Idempotent."""
    global _configured
    if not policy_enabled() and n is None:
        return 0
    n = int(n) if n else default_threads()
    if n < 1:
        raise ValueError(f"threads must be >= 1, got {n}")
    import torch

    torch.set_num_threads(n)
    if _configured is None:
        try:  # allowed once, before inter-op work has started
            torch.set_num_interop_threads(1)
        except RuntimeError:
            pass
    # not via os.environ["NUMBA_NUM_THREADS"] once numba is loaded: numba re-reads its config when it
    # compiles, and a value that differs from the pool it launched raises ("Cannot set
    # NUMBA_NUM_THREADS to a different value once the threads have been launched"); its pool can only
    # be narrowed at run time
    try:
        import numba
    except ImportError:  # numba is a dependency; the guard keeps torch-only uses working
        numba = None
    if numba is not None:
        numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
    _configured = n
    return n


def set_threads(n: int | None) -> None:
    """Use ``n`` threads for torch and numba in this process (``None`` or 0: leave the policy's default)."""
    if not n:
        return
    configure(int(n))


def describe() -> dict:
    """The thread settings in effect (for reports and benchmark rows)."""
    import torch

    out = {"policy": "on" if policy_enabled() else "off", "available_cores": available_cores(),
           "torch_threads": torch.get_num_threads(), "torch_interop_threads": torch.get_num_interop_threads()}
    for key in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "KMP_BLOCKTIME", "OPENBLAS_NUM_THREADS", "NUMBA_THREADING_LAYER"):
        out[key] = os.environ.get(key)
    try:
        import numba

        out["numba_threads"] = numba.get_num_threads()
    except ImportError:
        pass
    return out
