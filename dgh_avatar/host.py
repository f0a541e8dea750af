"""What machine ran a training: recorded in checkpoints so that results can be traced to hardware.

Why: training is bitwise repeatable on one machine, but the same commands have given different
models in different sessions on "the same" 2-core CPU (Stage II seed 1, straight groom: 30.80 vs
30.75 dB). Float results depend on which vector kernels torch, MKL and oneDNN pick, and those
depend on the CPU's instruction sets, so every training run writes :func:`host_info` into its
checkpoint meta (``meta["hosts"]``: one entry per stretch of steps that ran on a different host).
"""
from __future__ import annotations

import platform

#: instruction-set flags (``/proc/cpuinfo`` names) that change which float kernels run
ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "avx512_fp16",
             "amx_tile", "amx_bf16", "amx_int8")


def _cpuinfo() -> tuple[str | None, str | None, list[str]]:
    """(model name, "vendor family/model/stepping", the :data:`ISA_FLAGS` the CPU has) from the
    first processor of ``/proc/cpuinfo``; (None, None, []) off Linux. The id tells CPU generations
    apart where virtual machines report a generic model name."""
    try:
        text = open("/proc/cpuinfo", encoding="utf-8", errors="replace").read()
    except OSError:
        return None, None, []
    first = text.split("\n\n", 1)[0]
    fields = {}
    for line in first.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    ident = [fields.get(k) for k in ("vendor_id", "cpu family", "model", "stepping")]
    cpu_id = f"{ident[0]} {ident[1]}/{ident[2]}/{ident[3]}" if all(ident) else None
    flags = set(fields.get("flags", "").split())
    return fields.get("model name"), cpu_id, [f for f in ISA_FLAGS if f in flags]


def host_info() -> dict:
    """Plain-typed facts about this process's numeric stack (JSON- and ``weights_only``-safe):
    library versions, the CPU model and instruction sets, torch's chosen CPU kernel level, its
    thread count, and the CUDA device if one is used."""
    import numpy
    import torch

    model, cpu_id, isa = _cpuinfo()
    info = {
        "python": platform.python_version(),
        "torch": str(torch.__version__),
        "numpy": str(numpy.__version__),
        "machine": platform.machine(),
        "cpu": model or platform.processor() or None,
        "cpu_id": cpu_id,
        "isa": isa,
        "torch_cpu_capability": str(torch.backends.cpu.get_cpu_capability()),
        "torch_threads": int(torch.get_num_threads()),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }
    return info


def record_host(meta: dict, step: int) -> dict:
    """Append this host to ``meta["hosts"]`` (a list of ``{"from_step": step, **host_info()}``)
    unless the last entry is the same host; returns ``meta``. A resumed run on the same machine adds
    nothing; a run continued elsewhere records from which step on the other host trained it."""
    hosts = list(meta.get("hosts") or [])
    now = host_info()
    last = {k: v for k, v in hosts[-1].items() if k != "from_step"} if hosts else None
    if last != now:
        hosts.append({"from_step": int(step), **now})
    meta["hosts"] = hosts
    return meta
