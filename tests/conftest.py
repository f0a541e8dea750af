"""Suite-wide set-up.

The package's thread policy (:mod:`dgh_avatar.threads`: passive OpenMP waits, one place deciding
torch / numba / BLAS threads) only takes effect when ``dgh_avatar`` is imported before torch, numpy
and numba load. A test module that imports torch first would otherwise run numba's pool with
spinning idle workers beside torch's: measured 289 ms of CPU per Stage I training step against 41 ms
with the policy applied. Importing the package here, before any test module, gives every test what
a user's program gets.
"""
import dgh_avatar  # noqa: F401  (for its side effect: the thread environment, before torch loads)
