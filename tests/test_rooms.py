"""The house rules of issue 29 that are not behaviour of one module: package names load lazily,
one base error type, the Stage I rooms keep their old import path, the trainers' shared helpers."""
from __future__ import annotations

import importlib
import json
import pkgutil
import subprocess
import sys

import numpy as np
import pytest


def test_layer_names_are_importable_from_the_package_without_loading_torch_at_import():
    code = ("import sys, dgh_avatar\n"
            "assert 'torch' not in sys.modules, 'import dgh_avatar loaded torch'\n"
            "from dgh_avatar import HairLayer, LayeredAvatar, RigidHairLayer, load_hair_layer, load_demo_avatar, DGHError\n"
            "import dgh_avatar.layer as L, dgh_avatar.pretrained as P, dgh_avatar.errors as E\n"
            "assert (HairLayer, LayeredAvatar, RigidHairLayer) == (L.HairLayer, L.LayeredAvatar, L.RigidHairLayer)\n"
            "assert (load_hair_layer, load_demo_avatar, DGHError) == (P.load_hair_layer, P.load_demo_avatar, E.DGHError)\n"
            "assert set(['HairLayer', 'LayeredAvatar', 'load_hair_layer']) <= set(dgh_avatar.__all__)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr


def _error_classes():
    import dgh_avatar
    import dgh_avatar.adapters

    names = ["dgh_avatar", "dgh_avatar.adapters"]
    for pkg in (dgh_avatar, dgh_avatar.adapters):  # the adapters install under dgh_avatar from their own folder
        names += [m.name for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + ".")
                  if not m.name.startswith(("dgh_avatar.viewer", "dgh_avatar.benchmarks", "dgh_avatar.adapters."
                                            "__main__")) and not m.name.endswith("__main__")]
    found = {}
    for name in names:
        try:
            mod = importlib.import_module(name)
        except ImportError as e:  # an optional dependency of one adapter (usd-core, alembic3d)
            if "dgh_avatar" in str(e):
                raise
            continue
        for k, v in vars(mod).items():
            if (isinstance(v, type) and issubclass(v, Exception) and v.__module__ == name
                    and (k.endswith("Error") or k.endswith("Unavailable"))):
                found[f"{name}.{k}"] = v
    return found


def test_every_error_class_of_the_project_is_a_dgh_error_and_keeps_its_builtin_base():
    from dgh_avatar.errors import DGHError

    found = _error_classes()
    assert len(found) >= 30, sorted(found)  # 25 classes with DGHError on their class line, their subclasses, the base
    assert [k for k, v in found.items() if not issubclass(v, DGHError)] == []
    from dgh_avatar.motion import MotionError
    from dgh_avatar.pretrained import PretrainedError

    assert issubclass(MotionError, ValueError) and issubclass(PretrainedError, FileNotFoundError)
    with pytest.raises(DGHError, match="no frames"):
        from dgh_avatar.motion import HeadMotion

        HeadMotion(np.zeros((0, 3)), None, np.zeros(3))


def test_stage1_names_keep_their_import_path_and_sequence_holds_a_head_motion():
    import dgh_avatar.train.stage1 as s1
    from dgh_avatar.models.checkpoint import strands_hash
    from dgh_avatar.motion import HeadMotion, random_motion
    from dgh_avatar.train import stage1_batches, stage1_data, stage1_losses

    assert s1.Sequence is stage1_data.Sequence and s1.VolumeMaker is stage1_batches.VolumeMaker
    assert s1.coarse_loss is stage1_losses.coarse_loss and s1.groom_hash is strands_hash
    m = random_motion(6, fps=25.0, seed=3)
    pos = np.zeros((6, 2, 3, 3), np.float32)
    seq = s1.Sequence.from_motion(pos, m, "a")
    assert isinstance(seq.head_motion, HeadMotion) and seq.motion() is seq.head_motion
    np.testing.assert_array_equal(seq.rotvecs, m.rotvecs)
    assert seq.fps == 25.0 and len(seq) == 6
    np.testing.assert_allclose(seq.pose(4).matrix(), m[4].matrix())
    part = seq.slice(0, 4)
    assert len(part) == 4 and part.name == "a" and part.head_motion.rotvecs.shape == (4, 3)
    with pytest.raises(s1.DataError, match="'a'.*fps must be positive"):
        s1.Sequence(pos, m.rotvecs, m.translations, m.pivot, 0.0, "a")
    with pytest.raises(s1.DataError, match="'a'.*no frames"):
        seq.slice(6)


def test_truncate_log_keeps_rows_up_to_the_step_and_drops_a_cut_line(tmp_path):
    from dgh_avatar.train.loop import truncate_log

    p = tmp_path / "m.jsonl"
    p.write_text("".join(json.dumps({"step": s, "loss": 1.0}) + "\n" for s in (1, 2, 3, 4)) + '{"step": 5, "lo')
    truncate_log(p, 2)
    assert [json.loads(x)["step"] for x in p.read_text().splitlines()] == [1, 2]


@pytest.mark.parametrize("as_json", [False, True])
def test_rng_state_round_trips_in_both_checkpoint_forms(as_json):
    import torch

    from dgh_avatar.train.loop import restore_rng, rng_state

    rng = np.random.default_rng(7)
    rng.random(3)
    torch.manual_seed(1)
    state = rng_state(rng, numpy_as_json=as_json)
    assert isinstance(state["numpy"], str) == as_json
    a, ta = rng.random(4), torch.rand(2)
    other = np.random.default_rng(99)
    restore_rng(state, other)
    np.testing.assert_array_equal(other.random(4), a)
    assert torch.equal(torch.rand(2), ta)


def test_write_png_is_atomic_and_reads_back(tmp_path):
    from PIL import Image

    from dgh_avatar.io_utils import write_png

    img = (np.arange(4 * 5 * 3) % 256).astype(np.uint8).reshape(4, 5, 3)
    write_png(tmp_path / "sub" / "a.png", img)
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "sub" / "a.png")), img)
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["a.png"]


def test_bench_finds_its_benchmarks():
    from dgh_avatar import bench

    d = bench.benchmarks_dir()
    assert (d / "bench_ply.py").exists() and "ply" in bench.available()
