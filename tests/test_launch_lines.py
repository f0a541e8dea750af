"""Every ``python -m MODULE`` / ``torchrun ... -m MODULE`` line of the shell scripts and docs names a
module of this project that exists and runs as a program (the torchrun lines once named the removed
dgh_avatar.train.cli shim). The DDP run itself: tests/test_stage1_train.py (two processes)."""
from __future__ import annotations

import importlib.util
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
_M = re.compile(r"(?:python3?|\"\$PY\"|\$PY|torchrun|torch\.distributed\.run)\b[^\n]*?\s-m\s+(dgh_avatar[\w.]*)")


def _launch_lines() -> dict[str, list[str]]:
    found: dict[str, list[str]] = {}
    files = [*REPO.glob("scripts/*.sh"), *REPO.glob("experiments/*.sh"), *REPO.glob("examples/*.sh"),
             REPO / "README.md", *REPO.glob("docs/*.md")]
    for f in files:
        if not f.is_file():
            continue
        for i, line in enumerate(f.read_text(errors="replace").splitlines(), 1):
            for m in _M.finditer(line):
                found.setdefault(m.group(1), []).append(f"{f.relative_to(REPO)}:{i}")
    return found


def test_launch_lines_name_runnable_modules():
    found = _launch_lines()
    assert "dgh_avatar.cli" in found  # the training scripts' torchrun lines
    for mod, where in found.items():
        spec = importlib.util.find_spec(mod)
        assert spec is not None and spec.origin, f"{mod} (named at {where[0]}) does not exist"
        src = Path(spec.origin)
        if src.name == "__init__.py":  # python -m PACKAGE runs its __main__
            src = src.with_name("__main__.py")
        assert src.is_file() and '__name__ == "__main__"' in src.read_text() or src.name == "__main__.py", \
            f"{mod} (named at {where[0]}) does not run as a program"
    assert importlib.util.find_spec("dgh_avatar.train.cli") is None  # the shims are gone
    assert importlib.util.find_spec("dgh_avatar.render.cli") is None
