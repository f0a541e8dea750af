"""Fuzz worker: a child process that runs one reader on one file per request, under limits.

Protocol: one JSON request per line on stdin ``{"target": name, "path": p}``, one JSON reply per line on
the protocol pipe (the original stdout; fd 1 is pointed at stderr so that library prints cannot corrupt
it): ``{"outcome": ..., "type": exception type, "message": first 300 characters, "where": last frame}``.

Outcomes: ``ok`` (a result the target's check accepts), ``error`` (an allowed error naming the file),
``unnamed`` (an allowed error whose message lacks the path), ``wrong`` (another exception), ``invalid``
(a result the check rejects), ``memory`` (MemoryError under the address-space limit), ``timeout`` (the
per-case alarm fired). A worker that dies or stops answering is a ``crash`` / ``hang`` (the parent's).

Limits: ``RLIMIT_AS`` = the address space after imports + ``--memory-mb``; ``setitimer`` per case
(``--seconds``); one thread for torch and numpy.
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402
import traceback  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

from targets import TARGETS  # noqa: E402


class CaseTimeout(BaseException):
    """Raised by the alarm; a BaseException so that readers' ``except Exception`` cannot swallow it."""


def _on_alarm(signum, frame):
    raise CaseTimeout()


def _vm_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


def _errors(spec: str) -> tuple[type, ...]:
    out = []
    for dotted in spec.split(","):
        mod, _, cls = dotted.strip().rpartition(".")
        out.append(getattr(importlib.import_module(mod), cls))
    return tuple(out)


def _text(e: BaseException) -> str:
    try:
        return str(e)
    except Exception:  # pxr's ErrorException fails str() on a message with invalid UTF-8
        return f"<str() failed> {e.args!r}"


def _msg(e: BaseException) -> str:
    return _text(e)[:300]


def _where(e: BaseException) -> str:
    tb = traceback.extract_tb(e.__traceback__)
    return f"{tb[-1].filename}:{tb[-1].lineno} in {tb[-1].name}" if tb else ""


def run_case(name: str, path: str, seconds: float) -> dict:
    target, fn = TARGETS[name]
    errors = _errors(target.errors)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        fn(path)
        return {"outcome": "ok"}
    except CaseTimeout:
        return {"outcome": "timeout"}
    except MemoryError as e:
        return {"outcome": "memory", "type": "MemoryError", "message": _msg(e), "where": _where(e)}
    except AssertionError as e:
        return {"outcome": "invalid", "type": "AssertionError", "message": _msg(e), "where": _where(e)}
    except errors as e:
        named = str(Path(path)) in _text(e)
        return {"outcome": "error" if named else "unnamed", "type": type(e).__name__, "message": _msg(e),
                "where": _where(e)}
    except Exception as e:
        return {"outcome": "wrong", "type": type(e).__name__, "message": _msg(e), "where": _where(e)}
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--memory-mb", type=int, default=1024)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    warnings.simplefilter("ignore")
    import numpy  # noqa: F401
    import torch

    torch.set_num_threads(1)
    # import every reader's module now, so that the limit below counts only what a case allocates
    for spec in {t.errors for t, _ in TARGETS.values()}:
        _errors(spec)
    import dgh_avatar.adapters.strands  # noqa: F401
    import dgh_avatar.models.coarse  # noqa: F401
    import dgh_avatar.models.fine  # noqa: F401
    import plyfile  # noqa: F401
    from pxr import Usd, UsdGeom  # noqa: F401

    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    limit = _vm_bytes() + args.memory_mb * 1024 * 1024
    _, hard = resource.getrlimit(resource.RLIMIT_AS)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    signal.signal(signal.SIGALRM, _on_alarm)
    proto.write(json.dumps({"ready": True, "limit_mb": limit // 2**20}) + "\n")
    for line in sys.stdin:
        req = json.loads(line)
        proto.write(json.dumps(run_case(req["target"], req["path"], args.seconds)) + "\n")


if __name__ == "__main__":
    main()
