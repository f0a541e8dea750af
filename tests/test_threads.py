"""dgh_avatar.threads: the thread count follows OMP_NUM_THREADS, else the CPU affinity; env set only where unset."""
from __future__ import annotations

import os

import pytest

from dgh_avatar import threads


def test_default_threads_follow_omp_then_affinity(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert threads.default_threads() == 3
    monkeypatch.setenv("OMP_NUM_THREADS", "5,2")  # nested OpenMP lists: the outer level counts
    assert threads.default_threads() == 5
    for bad in ("", "0", "x"):
        monkeypatch.setenv("OMP_NUM_THREADS", bad)
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 3, 7}, raising=False)
        assert threads.default_threads() == 3  # three cores allowed, whatever the machine has


def test_environment_keeps_user_values(monkeypatch):
    monkeypatch.setenv("DGH_THREAD_POLICY", "on")
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    monkeypatch.delenv("KMP_BLOCKTIME", raising=False)
    threads.configure_environment()
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE" and os.environ["KMP_BLOCKTIME"] == "0"
    monkeypatch.setenv("DGH_THREAD_POLICY", "off")
    monkeypatch.delenv("KMP_BLOCKTIME")
    threads.configure_environment()
    assert "KMP_BLOCKTIME" not in os.environ


def test_configure_sets_torch_and_numba():
    import numba
    import torch

    old = torch.get_num_threads()
    try:
        assert threads.configure(1) == 1
        assert torch.get_num_threads() == 1 and numba.get_num_threads() == 1
        assert torch.get_num_interop_threads() == 1  # set at import by dgh_avatar
    finally:
        threads.configure(old)
    with pytest.raises(ValueError):
        threads.configure(-2)
