"""Reruns into an existing output folder, the interrupted-run marker, size estimates and the
plausibility block of ``dgh animate`` / ``dgh demo`` (dgh_avatar/run_folder.py, dgh_avatar/animate.py)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dgh_avatar.cli import main
from dgh_avatar.run_folder import (MARKER, IncompleteRunError, RunFolderError, check_complete,
                                   estimate_sequence_size, ply_bytes_per_gaussian, start_run)

REPO = Path(__file__).resolve().parents[1]
ANIMATE = ["animate", "--model", "rigid", "--strands", "40", "--body-gaussians", "800", "--no-video", "--no-preview",
           "--seed", "1"]


def _frames(out: Path) -> list[str]:
    return sorted(p.name for p in out.glob("frame_*.ply"))


def test_shorter_rerun_leaves_no_stale_frames(tmp_path):
    out = tmp_path / "run"
    assert main(ANIMATE + ["--frames", "6", "--out", str(out)]) == 0
    assert len(_frames(out)) == 6
    (out / "notes.txt").write_text("mine")  # not a run file: kept
    assert main(ANIMATE + ["--frames", "2", "--out", str(out)]) == 0
    assert _frames(out) == ["frame_00000.ply", "frame_00001.ply"]
    man = json.loads((out / "manifest.json").read_text())
    assert man["frames"] == _frames(out)
    assert json.loads((out / "report.json").read_text())["frames"] == 2
    assert (out / "notes.txt").read_text() == "mine" and not (out / MARKER).exists()
    check_complete(out)


def test_layered_rerun_replaces_a_ply_run(tmp_path):
    out = tmp_path / "run"
    assert main(ANIMATE + ["--frames", "3", "--out", str(out)]) == 0
    assert main(ANIMATE + ["--frames", "2", "--compress", "--out", str(out)]) == 0
    assert _frames(out) == []  # the PLY run's frames went with it
    assert json.loads((out / "manifest.json").read_text())["layout"] == "layered"
    assert len(list(out.glob("hair_*.compressed.ply"))) == 2


def test_foreign_files_refused_without_force(tmp_path, capsys):
    out = tmp_path / "theirs"
    out.mkdir()
    (out / "frame_00000.ply").write_bytes(b"somebody else's frame")
    (out / "frame_00099.ply").write_bytes(b"and another")
    assert main(ANIMATE + ["--frames", "2", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "frame_00000.ply" in err and "no dgh run" in err and "--force" in err
    assert (out / "frame_00099.ply").read_bytes() == b"and another" and not (out / MARKER).exists()
    assert main(ANIMATE + ["--frames", "2", "--force", "--out", str(out)]) == 0
    assert _frames(out) == ["frame_00000.ply", "frame_00001.ply"]  # frame_00099 replaced with the rest


def test_out_that_is_a_file_is_refused(tmp_path):
    f = tmp_path / "x"
    f.write_text("")
    with pytest.raises(RunFolderError, match="not a folder"):
        start_run(f, "test")


def test_marker_is_up_during_a_run_and_readers_refuse(tmp_path):
    out = tmp_path / "run"
    start_run(out, "dgh animate --frames 9")
    (out / "frame_00000.ply").write_bytes(b"partial")
    with pytest.raises(IncompleteRunError, match=r"interrupted run .*dgh animate --frames 9.*rerun the command"):
        check_complete(out)
    from dgh_avatar.viewer.sources import SequenceSource

    with pytest.raises(IncompleteRunError):
        SequenceSource(out)
    from dgh_avatar.adapters.compressed_ply import LayeredSequence

    with pytest.raises(IncompleteRunError):
        LayeredSequence(out)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT])
def test_killed_animate_leaves_marker_that_view_and_render_refuse(tmp_path, sig):
    """A real `dgh animate` killed (SIGKILL) or interrupted (SIGINT, as Ctrl-C) after its first frame:
    the marker stays, dgh view and dgh render answer one line naming it, and a rerun of the same command
    replaces the partial run."""
    out = tmp_path / "killed"
    args = [sys.executable, "-m", "dgh_avatar.cli"] + ANIMATE + ["--frames", "3000", "--out", str(out)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    log = open(tmp_path / "stderr.txt", "w+b")  # a file, not a pipe: tqdm's output cannot fill a buffer and block
    # SIGINT at its default in the child: a shell without job control starts background jobs with
    # SIGINT ignored, Python then keeps it ignored, and the Ctrl-C case would run to the end (seen when
    # the suite itself ran as `cmd &`)
    p = subprocess.Popen(args, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=log,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 600
        while not (out / "frame_00001.ply").exists():
            assert p.poll() is None, (tmp_path / "stderr.txt").read_text()
            assert time.monotonic() < deadline, "no frame in 600 s"
            time.sleep(0.2)
        p.send_signal(sig)
    finally:
        p.wait(timeout=600)
    log.close()
    err = (tmp_path / "stderr.txt").read_text()
    if sig == signal.SIGINT:
        assert p.returncode == 130 and err.rstrip().splitlines()[-1] == "dgh animate: interrupted (Ctrl-C)", err[-500:]
    assert (out / MARKER).is_file() and json.loads((out / MARKER).read_text())["command"] == "dgh animate"
    assert not (out / "manifest.json").exists()
    for cmd in (["view", str(out), "--headless", "--screenshot", str(tmp_path / "s.png")],
                ["render", str(out), "--out", str(tmp_path / "r.png")]):
        r = subprocess.run([sys.executable, "-m", "dgh_avatar.cli"] + cmd, cwd=tmp_path, capture_output=True,
                           text=True, timeout=600)
        assert r.returncode == 1, (cmd, r.stderr)
        lines = [ln for ln in r.stderr.strip().splitlines() if ln]
        assert len(lines) == 1 and "interrupted run" in lines[0] and MARKER in lines[0], (cmd, r.stderr)
    assert main(ANIMATE + ["--frames", "2", "--out", str(out)]) == 0  # the same command again: replaced
    assert _frames(out) == ["frame_00000.ply", "frame_00001.ply"] and not (out / MARKER).exists()


def test_view_and_render_refuse_one_ply_of_an_interrupted_run(tmp_path, capsys):
    """One PLY of a folder whose run did not finish is refused like the folder: one line, exit 1,
    before torch loads (cli early_check); without the marker the same file renders."""
    from dgh_avatar.adapters.ply import write_ply
    from dgh_avatar.toy import toy_body_gaussians

    out = tmp_path / "run"
    start_run(out, "dgh animate --frames 9")
    ply = out / "frame_00000.ply"
    write_ply(ply, toy_body_gaussians(count=300, seed=0))  # a whole file, but of a partial run
    capsys.readouterr()
    for cmd in (["view", str(ply), "--headless", "--screenshot", str(tmp_path / "s.png")],
                ["render", str(ply), "--resolution", "32", "--out", str(tmp_path / "r.png")]):
        assert main(cmd) == 1, cmd
        lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(lines) == 1, lines
        assert lines[0].startswith(f"dgh {cmd[0]}: error: {ply}: a file of an interrupted run in {out}"), lines
        assert MARKER in lines[0] and "dgh animate --frames 9" in lines[0]
    (out / MARKER).unlink()
    assert main(["render", str(ply), "--resolution", "32", "--out", str(tmp_path / "r.png")]) == 0
    assert (tmp_path / "r.png").stat().st_size > 0


def test_ctrl_c_message_names_the_interrupt(capsys):
    from types import SimpleNamespace

    from dgh_avatar.train.loop import interrupt_exit

    assert interrupt_exit(SimpleNamespace(command="demo"), KeyboardInterrupt()) == 130
    assert capsys.readouterr().err.strip() == "dgh demo: interrupted (Ctrl-C)"
    interrupt_exit(SimpleNamespace(command="animate"), KeyboardInterrupt("SIGTERM"))
    assert capsys.readouterr().err.strip() == "dgh animate: interrupted (SIGTERM)"


def test_size_estimate_matches_the_written_files(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(ANIMATE + ["--frames", "3", "--sh-degree", "1", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    man = json.loads((out / "manifest.json").read_text())
    n = man["gaussians_per_frame"]
    # Inria layout at SH 1: xyz, normals, 3 x 4 SH, opacity, 3 scales, 4 quaternion, layer = 27 x 4 bytes
    assert ply_bytes_per_gaussian(1) == 108 and ply_bytes_per_gaussian(3) == 252 and ply_bytes_per_gaussian(0, 0) == 68
    for f in out.glob("frame_*.ply"):
        header = f.read_bytes().index(b"end_header\n") + len(b"end_header\n")
        assert f.stat().st_size - header == n * 108
    with __import__("numpy").load(out / "strands_hair.npz") as z:
        points = z["points"].shape[1] * z["points"].shape[2]
    est = estimate_sequence_size(3, n, 1, points, video=False)
    assert est.parts["ply"] == 3 * n * 108 and est.parts["strands_npz"] == 3 * points * 12
    assert f"will write 3 frames x {n:,} Gaussians at SH degree 1" in err and "the first frame took" in err
    # the time estimate comes from a whole frame (frame 2, frame 1's PLY write included), after the size line
    assert "a frame takes" in err and "for the 1 left" in err
    assert err.index("will write 3 frames") < err.index("a frame takes")


def test_plausibility_of_rigid_hair_is_clean(tmp_path):
    out = tmp_path / "run"
    assert main(ANIMATE + ["--frames", "2", "--out", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())
    pl = rep["plausibility"]
    assert pl["training_range"] is None  # no learned model
    assert pl["rms_displacement_from_rigid_m"] == [0.0, 0.0] and pl["physical"]["frames"] == [] and rep["warnings"] == []


def test_plausibility_flags_hair_beyond_training_and_physics():
    """Hand-made: a 2-segment strand (arc lengths 0, 0.1, 0.2 m), training RMS 1 cm."""
    import numpy as np

    from dgh_avatar.animate import _plausibility

    class Coarse:
        displacement_scale = 0.01

    class Dyn:
        coarse = Coarse()

    from dgh_avatar.layer import HairLayer

    def learned(dynamics):  # a learned layer (the check reads only its dynamics' training scale), no weights loaded
        h = HairLayer.__new__(HairLayer)
        h.dynamics = dynamics
        return h

    def Hair():
        return learned(Dyn())

    rest = np.array([[0.1, 0.1]])
    info, warn = _plausibility(Hair(), {"rms_m": [0.01, 0.05], "impossible": [0.0, 1 / 3]}, rest)
    assert info["training_range"]["frames_beyond"] == [1] and info["training_range"]["max_ratio"] == 5.0
    assert info["physical"]["frames"] == [1]
    assert len(warn) == 2 and "5.0x the training data's 1.0 cm" in warn[0] and "physically impossible" in warn[1]
    info, warn = _plausibility(Hair(), {"rms_m": [0.02], "impossible": [0.0]}, rest)
    assert warn == [] and info["training_range"]["frames_beyond"] == []

    class Fast:  # a distilled model: the scale is in its meta
        meta = {"fit": {"rms_displacement_m": 0.02}}

    def FastHair():
        return learned(Fast())

    info, warn = _plausibility(FastHair(), {"rms_m": [0.04, 0.06], "impossible": [0.0, 0.0]}, rest)
    assert info["training_range"]["frames_beyond"] == [1] and "distilled" in info["training_range"]["source"]


def test_animate_avatar_folder_message(tmp_path, capsys):
    assert main(ANIMATE + ["--avatar", str(tmp_path), "--frames", "1", "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "is a folder" in err and "one 3DGS PLY file" in err and "no such" not in err


def test_stage_lines_without_a_terminal():
    import io

    from dgh_avatar.progress import Stage, format_seconds

    buf = io.StringIO()
    with Stage("dgh demo", "loading", stream=buf):
        pass
    lines = buf.getvalue().splitlines()
    assert lines[0] == "dgh demo: loading ..." and lines[1].startswith("dgh demo: loading: done (")
    buf = io.StringIO()
    with pytest.raises(KeyboardInterrupt), Stage("x", "y", stream=buf):
        raise KeyboardInterrupt
    assert buf.getvalue() == "x: y ...\n"  # no 'done' after an interrupt (interrupt_exit says what happened)
    assert format_seconds(4.25) == "4.2 s" and format_seconds(75) == "1 min 15 s" and format_seconds(3725) == "1 h 02 min"


def test_script_paths_resolve_against_the_callers_folder(tmp_path):
    r = subprocess.run(["bash", "-c", f'source "{REPO}/scripts/_paths.sh"; WORK=mine; SHIP=/abs/x; '
                        'caller_paths WORK SHIP RESULTS; echo "$WORK|$SHIP|${RESULTS-unset}"'],
                       cwd=tmp_path, capture_output=True, text=True, check=True)
    assert r.stdout.strip() == f"{tmp_path}/mine|/abs/x|unset"
    for script in ("scripts/demo.sh", "examples/train_new_groom.sh"):  # no `cd` to the repository any more
        text = (REPO / script).read_text()
        assert "\ncd " not in text and 'REPO=$(cd "$(dirname "$0")/.." && pwd)' in text, script


def test_convert_sequence_reads_the_manifest_frames_and_refuses_an_interrupted_run(tmp_path):
    from dgh_avatar.layer import LayeredAvatar, RigidHairLayer
    from dgh_avatar.motion import random_motion
    from dgh_avatar.toy import make_groom, toy_body_gaussians

    seq = tmp_path / "seq"
    LayeredAvatar(toy_body_gaussians(count=200), {"hair": RigidHairLayer(make_groom("short", 20))}).export_sequence(
        random_motion(2, seed=0), seq)
    (seq / "frame_00007.ply").write_bytes((seq / "frame_00000.ply").read_bytes())  # a stray older frame
    conv = [sys.executable, str(REPO / "examples" / "convert_sequence.py"), str(seq), str(tmp_path / "out")]
    subprocess.run(conv, capture_output=True, text=True, check=True, timeout=600)
    assert _frames(tmp_path / "out") == ["frame_00000.ply", "frame_00001.ply"]
    start_run(seq, "dgh animate")
    r = subprocess.run(conv, capture_output=True, text=True, timeout=600)
    assert r.returncode != 0 and "interrupted run" in r.stderr


def test_a_failed_rerun_puts_the_previous_run_back(tmp_path):
    from dgh_avatar.run_folder import PREVIOUS, abort_run, finish_run

    out = tmp_path / "run"
    assert main(ANIMATE + ["--frames", "3", "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    start_run(out, "dgh animate")
    assert _frames(out) == [] and (out / MARKER).exists() and len(list((out / PREVIOUS).iterdir())) == len(before)
    (out / "frame_00000.ply").write_bytes(b"new, partial")
    abort_run(out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # marker, new frame and backup gone
    start_run(out, "dgh animate")
    finish_run(out)  # a whole new run: the previous files go
    assert not any(out.iterdir())
