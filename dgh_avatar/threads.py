"""One knob for the CPU threads of this process: torch's intra-op pool and numba's parallel kernels.

``--threads N`` on the CLI means both. Setting ``NUMBA_NUM_THREADS`` does not work once numba has
been imported (every ``dgh`` command imports it before parsing its arguments): numba reads that
variable once, at import, and then starts as many workers as there are cores. Two training jobs
side by side with ``--threads 1`` each then ran three busy threads on two cores, so numba's pool is
narrowed at run time instead (it can only shrink below its size at import).
"""
from __future__ import annotations


def set_threads(n: int | None) -> None:
    """Use ``n`` threads for torch and numba in this process (``None`` or 0: leave the defaults)."""
    if not n:
        return
    import torch

    n = int(n)
    if n < 1:
        raise ValueError(f"threads must be >= 1, got {n}")
    torch.set_num_threads(n)
    # not via os.environ["NUMBA_NUM_THREADS"]: numba re-reads its config when it compiles, and a
    # value that differs from the pool it launched raises ("Cannot set NUMBA_NUM_THREADS to a
    # different value once the threads have been launched")
    try:
        import numba
    except ImportError:  # numba is a dependency; the guard keeps torch-only uses working
        return
    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
