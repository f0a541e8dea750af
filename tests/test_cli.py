"""The dgh command line: help, the file commands, and the demo (slow)."""
import json
import os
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


def test_groom_convert_usd_round_trip_and_unit_warnings(tmp_path, capsys):
    from dgh_avatar.adapters.strands import read_strands

    src = needs_shared("hair_ct2hair_bangs_100.data")  # millimetres, 5-21 points per strand, no colours
    assert main(["groom", "convert", str(src), str(tmp_path / "mm.usda")]) == 0
    err = capsys.readouterr().err
    assert "spans 366.1 units" in err and "--scale 0.001" in err  # millimetres read as metres: said so
    assert "stores no colours or thickness" in err
    assert main(["groom", "convert", str(tmp_path / "mm.usda"), str(tmp_path / "m.npz"), "--scale", "0.001"]) == 0
    err = capsys.readouterr().err
    assert "spans" not in err and "stores no" not in err  # metres now, and the USD file carries both
    a, b = read_strands(src), read_strands(tmp_path / "m.npz")
    np.testing.assert_array_equal(a.vertex_counts, b.vertex_counts)
    np.testing.assert_allclose(b.flat_points(), a.flat_points() * 0.001, rtol=1e-6)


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
    assert not m.translations.any()  # rotation only by default
    assert main(["motion", "from-bvh", str(src), "--root-motion", "--out", str(tmp_path / "r.npz"),
                 "--json", str(tmp_path / "r.json")]) == 0
    from dgh_avatar.adapters.bvh import read_bvh_head_motion

    r, ref = HeadMotion.load(tmp_path / "r.npz"), read_bvh_head_motion(src, root_motion=True)
    np.testing.assert_allclose(r.translations, ref.translations)
    info = json.loads((tmp_path / "r.json").read_text())
    assert info["root_motion"] and info["frames"] == 69
    assert info["max_translation_m"] == pytest.approx(np.linalg.norm(ref.translations, axis=1).max())
    assert info["max_translation_m"] > 0.5  # the Mixamo clip walks about 0.9 m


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


EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _run_example(*args, timeout=600, env=None):
    import os

    r = subprocess.run([sys.executable if args[0].endswith(".py") else "bash", str(EXAMPLES / args[0]), *args[1:]],
                       capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})})
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    return r


def test_example_render_loop_and_sequence_conversion(tmp_path):
    _run_example("api_render_loop.py", "--out", str(tmp_path / "o"), "--frames", "11", "--model", "rigid", "--strands", "200")
    assert len(list((tmp_path / "o").glob("*.ply"))) == 2 and len(list((tmp_path / "o").glob("*.png"))) == 2
    # PLY sequence in -> PLY sequence out: keep the hair layer only, y-down frame, SH degree 0
    from dgh_avatar.adapters import read_ply
    from dgh_avatar.layer import LayeredAvatar, RigidHairLayer
    from dgh_avatar.motion import random_motion
    from dgh_avatar.toy import make_groom, toy_body_gaussians

    LayeredAvatar(toy_body_gaussians(count=300, sh_degree=1), {"hair": RigidHairLayer(make_groom("short", 40))}).export_sequence(
        random_motion(2, seed=0), tmp_path / "seq")
    _run_example("convert_sequence.py", str(tmp_path / "seq"), str(tmp_path / "conv"), "--layer", "hair", "--y-down",
                 "--sh-degree", "0")
    a, b = read_ply(tmp_path / "seq" / "frame_00001.ply"), read_ply(tmp_path / "conv" / "frame_00001.ply")
    hair = a.select(a.extras["layer"] == 1)
    assert len(b) == len(hair) and b.sh_degree == 0
    assert np.allclose(b.means.numpy(), hair.means.numpy() * np.array([1, -1, -1]), atol=1e-6)
    assert json.loads((tmp_path / "conv" / "manifest.json").read_text())["sh_degree"] == 0


def test_example_bvh_animation(tmp_path):
    bvh = needs_shared("bvh_mixamo_rig_test_freebvh.bvh")
    _run_example("bvh_animation.py", str(bvh), "--out", str(tmp_path / "b"), "--frames", "4", "--model", "rigid",
                 "--strands", "150")
    rep = json.loads((tmp_path / "b" / "report.json").read_text())
    assert rep["frames"] == 4 and (tmp_path / "b" / "video.mp4").stat().st_size > 0


@pytest.mark.slow
def test_example_train_new_groom(tmp_path):
    """The whole from-scratch recipe at a tiny size: dataset, coarse, fine, eval, animate."""
    import os

    _run_example("train_new_groom.sh", str(tmp_path / "w"), timeout=900,
                 env={"STEPS": "6", "SEQUENCES": "3", "FRAMES": "6", "STRANDS": "60", "DGH": str(Path(sys.executable).parent / "dgh"),
                      "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "2")})
    ev = json.loads((tmp_path / "w" / "eval.json").read_text())
    assert {"rigid", "coarse", "full"} <= set(ev["methods"])
    assert (tmp_path / "w" / "animation" / "video.mp4").stat().st_size > 0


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


def test_animate_frames_keeps_the_first_frames_of_a_motion_file(tmp_path, capsys):
    from dgh_avatar import random_motion

    random_motion(12, fps=30, seed=2).save(tmp_path / "m.npz")
    base = ["animate", "--model", "rigid", "--motion", str(tmp_path / "m.npz"), "--strands", "40", "--no-video",
            "--no-preview", "--body-gaussians", "500"]
    assert main(base + ["--frames", "3", "--out", str(tmp_path / "a")]) == 0
    assert len(list((tmp_path / "a").glob("frame_*.ply"))) == 3
    assert main(base + ["--out", str(tmp_path / "b")]) == 0  # without --frames: the whole file
    assert len(list((tmp_path / "b").glob("frame_*.ply"))) == 12
    from dgh_avatar.adapters import read_ply

    assert main(base + ["--frames", "1", "--sh-degree", "2", "--out", str(tmp_path / "sh2")]) == 0
    own, sh2 = read_ply(tmp_path / "a" / "frame_00000.ply"), read_ply(tmp_path / "sh2" / "frame_00000.ply")
    assert own.sh_degree == 0 and sh2.sh_degree == 2  # rigid hair on the toy body: SH 0 unless asked
    np.testing.assert_array_equal(sh2.sh[:, 0].numpy(), own.sh[:, 0].numpy())  # the DC colour kept
    assert not sh2.sh[:, 1:].any()  # the higher bands padded with zeros
    assert json.loads((tmp_path / "sh2" / "manifest.json").read_text())["sh_degree"] == 2
    capsys.readouterr()
    assert main(base + ["--frames", "20", "--out", str(tmp_path / "c")]) == 1
    err = capsys.readouterr().err
    assert "m.npz" in err and "--frames 20" in err and "12 frames" in err


def test_animate_fit_groom_puts_a_displaced_groom_back_on_the_head(tmp_path, capsys):
    from dgh_avatar import HeadMotion
    from dgh_avatar.adapters.strands import write_strands
    from dgh_avatar.groom import Groom
    from dgh_avatar.toy import make_groom

    g = make_groom("straight", num_strands=40, num_vertices=12, seed=1)
    away = Groom([s + np.float32([0.4, 0.3, -0.2]) for s in g.strands], g.colors, g.thickness)
    write_strands(tmp_path / "away.npz", away)
    HeadMotion.still(1).save(tmp_path / "still.npz")
    base = ["animate", "--model", "rigid", "--groom", str(tmp_path / "away.npz"), "--vertices", "12",
            "--motion", str(tmp_path / "still.npz"), "--no-video", "--no-preview", "--body-gaussians", "3000"]
    assert main(base + ["--fit-groom", "--out", str(tmp_path / "fit")]) == 0
    printed = capsys.readouterr()
    assert "fitted" in printed.out and "inside the body" not in printed.err
    with np.load(tmp_path / "fit" / "strands_hair.npz") as z:
        roots = z["points"][0, :, 0]
    # the toy groom's roots lie on the toy head: the fit brings the displaced copy back near them
    err = np.linalg.norm(roots - g.roots, axis=1).mean()
    assert err < 0.005, err  # displaced by 0.54 m; 0.9 mm measured
    assert main(["animate", "--model", "rigid", "--fit-groom", "--out", str(tmp_path / "x")]) == 1
    assert "give --groom" in capsys.readouterr().err
    # a groom sunk into the body (without --fit-groom): the command says so instead of only the report
    sunk = Groom([s + np.float32([0.0, -0.3, 0.0]) for s in g.strands], g.colors, g.thickness)
    write_strands(tmp_path / "sunk.npz", sunk)
    base[base.index(str(tmp_path / "away.npz"))] = str(tmp_path / "sunk.npz")
    assert main(base + ["--out", str(tmp_path / "sunk")]) == 0
    err = capsys.readouterr().err
    pen = json.loads((tmp_path / "sunk" / "report.json").read_text())["metrics"]["penetration"]
    assert pen > 0.3 and f"{pen:.0%} of the hair points are inside the body" in err


def test_animate_foreign_avatar_ply(tmp_path):
    """`dgh animate --avatar` on a y-down capture in centimetres: the adapter finds the frame, the
    units and the neck pivot, voxelizes a collider from the Gaussians, and the hair follows."""
    import torch

    from dgh_avatar.adapters import read_ply, write_ply
    from dgh_avatar.toy import toy_body_gaussians

    cloud = toy_body_gaussians(count=4000, sh_degree=1)
    cloud.extras = {}
    capture = cloud.transform(torch.tensor(np.diag([1.0, -1.0, -1.0]), dtype=torch.float32), None, scale=100.0)
    write_ply(tmp_path / "capture.ply", capture)
    out = tmp_path / "anim"
    assert main(["animate", "--avatar", str(tmp_path / "capture.ply"), "--model", "rigid", "--frames", "3",
                 "--strands", "150", "--no-video", "--out", str(out), "--json", str(tmp_path / "r.json")]) == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    est = rep["prepare"]["estimated"]
    assert est["up"] == "-y" and est["units"] == "centimetres"
    frame = read_ply(out / "frame_00002.ply")
    body = frame.select(frame.extras["layer"] == 0)
    assert len(body) == 4000
    # back in the project frame: the same Gaussians as the original toy cloud, up to the pivot shift
    lo, hi = body.bounds()
    lo0, hi0 = cloud.bounds()
    assert np.allclose(hi - lo, hi0 - lo0, atol=0.03)
    assert rep["metrics"]["penetration"] is not None and rep["metrics"]["penetration"] < 0.2


def test_animate_usd_and_strand_exports_match_the_ply_frames(tmp_path):
    from dgh_avatar.adapters import read_ply
    from dgh_avatar.adapters.usd import read_usd_curves
    from dgh_avatar.strand_gaussians import segment_frames

    import torch

    out = tmp_path / "a"
    assert main(["animate", "--model", "rigid", "--frames", "3", "--strands", "80", "--usd", "--no-video",
                 "--no-preview", "--out", str(out)]) == 0
    curves = read_usd_curves(out / "hair.usda")
    with np.load(out / "strands_hair.npz") as z:
        pts = z["points"]
    assert pts.shape[:2] == (3, 80) and len(curves.time_codes) == 3
    np.testing.assert_allclose(np.asarray(curves.points).reshape(pts.shape), pts, atol=1e-6)
    # the hair Gaussians of a PLY frame sit at the segment midpoints of that frame's strands
    cloud = read_ply(out / "frame_00002.ply")
    hair = cloud.select(cloud.extras["layer"] == 1)
    mid = segment_frames(torch.from_numpy(pts[2]))[0].reshape(-1, 3)
    assert torch.allclose(hair.means, mid, atol=1e-5)


def test_threads_option_narrows_torch_and_the_already_imported_numba_pool():
    """`--threads N` must bind numba too: it is imported (and sized to all cores) before the CLI
    parses its arguments, so the environment variable alone would not reach it."""
    import numba
    import torch

    from dgh_avatar.threads import set_threads

    before = (torch.get_num_threads(), numba.get_num_threads())
    env = os.environ.get("NUMBA_NUM_THREADS")
    try:
        set_threads(1)
        assert torch.get_num_threads() == 1 and numba.get_num_threads() == 1
        # the environment is left alone: numba re-reads it when it compiles and refuses a value
        # that differs from the pool it launched (later tests failed on a fresh clone)
        assert os.environ.get("NUMBA_NUM_THREADS") == env
        set_threads(None)  # no option: unchanged
        assert numba.get_num_threads() == 1
        with pytest.raises(ValueError, match="threads"):
            set_threads(-2)
    finally:
        torch.set_num_threads(before[0])
        numba.set_num_threads(before[1])


def test_bench_list_describes_every_group(capsys):
    from dgh_avatar import bench

    assert main(["bench", "--list"]) == 0
    out = capsys.readouterr().out.splitlines()
    names = bench.available()
    assert {"stage1", "appearance", "render"} <= set(names)
    for n in names:  # one line per group: its name and the first line of its module docstring
        line = next(x for x in out if x.split()[:1] == [n])
        assert bench.describe(n) and line.endswith(bench.describe(n))


@pytest.mark.parametrize("argv,option", [
    (["train", "coarse", "--data", "synthetic", "--save-every", "0", "--out", "x.pt"], "--save-every"),
    (["train", "fine", "--data", "synthetic", "--steps", "0", "--out", "x.pt"], "--steps"),
    (["train", "coarse", "--data", "synthetic", "--points", "-5", "--out", "x.pt"], "--points"),
    (["train", "coarse", "--data", "synthetic", "--lr", "nan", "--out", "x.pt"], "--lr"),
    (["train", "appearance", "--data", "d", "--sample-every", "0", "--out", "x.pt"], "--sample-every"),
    (["eval", "deformation", "--data", "synthetic", "--chamfer-every", "0"], "--chamfer-every"),
    (["eval", "appearance", "--data", "d", "--full", "x.pt", "--max-images", "0"], "--max-images"),
    (["dataset", "geometry", "--out", "d", "--strands", "-5"], "--strands"),
])
def test_out_of_range_options_are_usage_errors_naming_the_option(tmp_path, monkeypatch, capsys, argv, option):
    monkeypatch.chdir(tmp_path)  # the relative outputs would land here: nothing may be written
    with pytest.raises(SystemExit) as ei:
        main(argv)
    assert ei.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {option}: must be" in err and "Traceback" not in err
    assert not list(tmp_path.iterdir())


def test_bad_simulation_settings_are_one_line_errors(tmp_path, capsys):
    rc = main(["dataset", "geometry", "--preset", "toy", "--out", str(tmp_path / "d"), "--substeps", "0"])
    assert rc == 1 and "substeps must be in [8, 64], got 0" in capsys.readouterr().err
