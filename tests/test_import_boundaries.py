"""Rooms and doors (DESIGN.md section 3), checked in fresh interpreters: inference never imports the
trainers, and ``dgh --help`` / ``dgh --version`` import none of the heavy libraries."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
INFERENCE = ("dgh_avatar.dynamics", "dgh_avatar.appearance", "dgh_avatar.layer", "dgh_avatar.pretrained",
             "dgh_avatar.animate", "dgh_avatar.eval.deformation", "dgh_avatar.eval.appearance",
             "dgh_avatar.eval.pose_space", "dgh_avatar.models.checkpoint")
HEAVY = ("torch", "numba", "open3d")


def _fresh(code: str) -> dict:
    """Run ``code`` in a new interpreter; it prints one JSON line last."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


_LOADED = "import json, sys; print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in {prefixes})))"


@pytest.mark.parametrize("module", INFERENCE)
def test_importing_an_inference_module_imports_no_trainer(module):
    loaded = _fresh(f"import {module}\n" + _LOADED.format(prefixes="{'dgh_avatar'}"))
    assert module in loaded  # the check saw the import
    assert [m for m in loaded if m == "dgh_avatar.train" or m.startswith("dgh_avatar.train.")] == []


def test_running_the_shipped_model_imports_no_trainer():
    """Checkpoint loading happens inside the calls: load both stages and run two frames."""
    code = """
from dgh_avatar.appearance import HairAppearance
from dgh_avatar.dynamics import HairDynamics
from dgh_avatar.motion import random_motion
from dgh_avatar.pretrained import available, checkpoint_paths, load_hair_layer
if not available():
    raise SystemExit("no shipped checkpoints")
paths = checkpoint_paths("straight")
dyn = HairDynamics.from_checkpoints(paths.coarse, paths.fine)  # both Stage I formats
assert dyn.fine is not None
HairAppearance.from_checkpoint(paths.appearance)  # the Stage II format
layer = load_hair_layer("straight", model="learned")  # whatever dynamics the shipped layer uses
assert layer.appearance is not None
dyn.reset()
layer.reset()
for pose in random_motion(2, seed=0):
    dyn.step(pose)
    layer.step(pose)
""" + _LOADED.format(prefixes="{'dgh_avatar'}")
    loaded = _fresh(code)
    assert "dgh_avatar.models.checkpoint" in loaded and "dgh_avatar.appearance" in loaded
    assert [m for m in loaded if m == "dgh_avatar.train" or m.startswith("dgh_avatar.train.")] == []


@pytest.mark.parametrize("argv", [["--help"], ["--version"], ["train", "coarse", "--help"], ["eval", "--help"]])
def test_dgh_help_and_version_import_no_heavy_library(argv):
    code = (f"import sys\nsys.argv = ['dgh'] + {argv!r}\nfrom dgh_avatar.cli import main\n"
            "try:\n    main()\nexcept SystemExit:\n    pass\n" + _LOADED.format(prefixes=set(HEAVY)))
    assert _fresh(code) == []


def test_a_usage_error_imports_no_heavy_library():
    code = ("import sys\nsys.argv = ['dgh', 'train', 'coarse', '--save-every', '0', '--out', 'x.pt']\n"
            "from dgh_avatar.cli import main\ntry:\n    main()\nexcept SystemExit as e:\n    assert e.code == 2\n"
            + _LOADED.format(prefixes=set(HEAVY)))
    assert _fresh(code) == []


@pytest.mark.parametrize("argv", [["groom", "info", "no_such.npz"], ["avatar", "voxelize", "no_such.ply", "--out", "v.npz"],
                                  ["render", "no_such_folder", "--out", "x.png"]])
def test_a_missing_input_file_is_one_line_before_any_heavy_import(argv, tmp_path):
    code = (f"import sys\nsys.argv = ['dgh'] + {argv!r}\nfrom dgh_avatar.cli import main\nrc = main()\n"
            "import json\nprint(json.dumps({'rc': rc, 'heavy': sorted(m for m in sys.modules if m.split('.')[0] in "
            f"{set(HEAVY)!r})}}))")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert json.loads(r.stdout.strip().splitlines()[-1]) == {"rc": 1, "heavy": []}
    assert r.stderr.strip() == f"dgh {argv[0]}: error: {argv[2 if argv[0] != 'render' else 1]}: no such file or folder"
    assert not list(tmp_path.iterdir())  # nothing written
