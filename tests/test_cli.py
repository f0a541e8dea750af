"""The dgh command line: help, the file commands, and the demo (slow)."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dgh_avatar.cli import main

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def needs_shared(name):
    p = SHARED / name
    if not p.exists():
        pytest.skip(f"{p} not found: the shared real-file folder is absent")
    return p


def test_help_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "dgh_avatar.cli", "--help"], capture_output=True, text=True, check=True).stdout
    for cmd in ("demo", "groom", "motion", "avatar", "animate", "bench"):
        assert cmd in out


def test_group_without_subcommand_prints_help(capsys):
    with pytest.raises(SystemExit):
        main(["groom"])
    assert "convert" in capsys.readouterr().out


def test_motion_make_and_json(tmp_path):
    assert main(["motion", "make", "--frames", "40", "--seed", "3", "--out", str(tmp_path / "m.npz"), "--json", str(tmp_path / "m.json")]) == 0
    info = json.loads((tmp_path / "m.json").read_text())
    assert info["frames"] == 40 and info["max_angle_deg"] > 1
    from dgh_avatar import HeadMotion, random_motion

    assert np.array_equal(HeadMotion.load(tmp_path / "m.npz").rotvecs, random_motion(40, seed=3).rotvecs)


def test_groom_convert_info_shared(tmp_path):
    src = needs_shared("hair_ct2hair_bangs_100.data")
    dst = tmp_path / "g.hair"
    assert main(["groom", "convert", str(src), str(dst), "--scale", "0.001"]) == 0
    assert main(["groom", "info", str(dst), "--json", str(tmp_path / "i.json")]) == 0
    info = json.loads((tmp_path / "i.json").read_text())
    assert info["strands"] == 100 and info["points"] == 1165
    assert abs(info["mean_length"] - 0.0817) < 5e-4  # metres after --scale 0.001


def test_avatar_info_shared(tmp_path):
    src = needs_shared("gs_sh0_mipsplatting_donut_45624_nonormals.ply")
    assert main(["avatar", "info", str(src), "--json", str(tmp_path / "a.json")]) == 0
    info = json.loads((tmp_path / "a.json").read_text())
    assert info["count"] == 45624 and info["sh_degree"] == 0 and info["nonfinite_rows"] == 0


def test_motion_from_bvh_shared(tmp_path):
    src = needs_shared("bvh_mixamo_rig_test_freebvh.bvh")
    assert main(["motion", "from-bvh", str(src), "--fps", "60", "--out", str(tmp_path / "m.npz")]) == 0
    from dgh_avatar import HeadMotion

    m = HeadMotion.load(tmp_path / "m.npz")
    assert m.fps == 60 and len(m) == 137  # 69 frames at 30 fps = 2.2667 s


def test_bad_file_gives_clear_error(tmp_path, capsys):
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\nend_header\n\x00\x00")
    assert main(["avatar", "info", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "broken.ply" in err
