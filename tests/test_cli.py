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


@pytest.mark.slow
def test_demo_end_to_end(tmp_path):
    """The README's main job on a small setting: merged PLY per frame, preview, report; the
    hair in each frame is the canonical groom moved by that frame's head pose."""
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--frames", "6", "--strands", "200", "--body-gaussians", "3000",
                 "--model", "rigid"]) == 0
    report = json.loads((out / "report.json").read_text())
    frames = sorted(out.glob("frame_*.ply"))
    assert len(frames) == 6 == report["frames"]
    assert (out / "preview.png").stat().st_size > 1000 and (out / "video.mp4").stat().st_size > 1000
    assert report["hair_model"] == "rigid" and 0 <= report["metrics"]["penetration"] < 0.2
    from dgh_avatar import HeadMotion
    from dgh_avatar.adapters import read_ply, read_strands
    from dgh_avatar.strand_gaussians import segment_frames

    import torch

    motion = HeadMotion.load(out / "motion.npz")
    groom = read_strands(out / "groom.npz")
    manifest = json.loads((out / "manifest.json").read_text())
    hair_id = manifest["layers"]["hair"]
    for i in (0, 5):
        cloud = read_ply(frames[i])
        hair = cloud.select(cloud.extras["layer"] == hair_id)
        moved = motion[i].apply(groom.points.astype(np.float64)).astype(np.float32)
        mid = segment_frames(torch.from_numpy(moved))[0].reshape(-1, 3)
        assert torch.allclose(hair.means, mid, atol=1e-5)
        assert (cloud.extras["layer"] == 0).sum() == 3000


@pytest.mark.parametrize("script,args", [
    ("api_render_loop.py", ["--frames", "11"]),
])
def test_examples_run(tmp_path, script, args):
    ex = Path(__file__).resolve().parents[1] / "examples" / script
    r = subprocess.run([sys.executable, str(ex), "--out", str(tmp_path / "o"), *args], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert len(list((tmp_path / "o").glob("*.ply"))) == 2


def test_example_convert_groom(tmp_path):
    src = needs_shared("hair_ct2hair_bangs_100.data")
    ex = Path(__file__).resolve().parents[1] / "examples" / "convert_groom.py"
    r = subprocess.run([sys.executable, str(ex), str(src), str(tmp_path / "b.hair"), "--scale", "0.001", "--up", "+x"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    from dgh_avatar.adapters import read_strands

    g = read_strands(tmp_path / "b.hair")
    tips_minus_roots = np.stack([s[-1] - s[0] for s in g.strands]).mean(0)
    assert tips_minus_roots[1] < -0.05  # hangs down in the y-up frame
