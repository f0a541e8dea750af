"""`dgh animate --avatar`: every groom, shipped or given, is fitted to the avatar's scalp by default.

Known answers: a real-style capture built from the toy avatar (tests/avatar_captures.py: a head
8 % bigger than the toy's, with a nose and a jaw, written y-down in centimetres). The shipped
groom's roots are the toy head's, so on this head 31 % of its points are inside the body as
shipped; fitted, the roots lie on the scalp (body SDF ~ +1 mm at every frame's pose) and < 1 % of
the animated hair points are inside the body. ``--no-fit-groom`` keeps the groom as given (and
its penetration), which shows the bound can fail.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from avatar_captures import R_YDOWN, capture, with_face
from dgh_avatar.cli import main

FLAGS = ["--up=-y", "--front=-z", "--scale", "0.01"]  # the capture's axes and units (no estimation refusal)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from dgh_avatar.adapters.avatar import prepare_avatar
    from dgh_avatar.adapters.ply import write_ply
    from dgh_avatar.adapters.strands import write_strands
    from dgh_avatar.motion import random_motion
    from dgh_avatar.toy import make_groom, toy_body, toy_body_gaussians

    d = tmp_path_factory.mktemp("fit_groom")
    canon = with_face(toy_body_gaussians(count=12000, seed=0)).transform(np.eye(3), scale=1.08)
    write_ply(d / "capture.ply", capture(canon, R_YDOWN, 100.0))
    # a curly groom in millimetres, strands along +y: given the toy head's roots, like the shipped one
    curly = make_groom("curly", 160, 16, seed=2, body=toy_body())
    write_strands(d / "curly.npz", type(curly)([s * 1000.0 for s in curly.strands], curly.colors, curly.thickness))
    random_motion(5, seed=3).save(d / "motion.npz")
    # the collider dgh animate builds (prepare_avatar is deterministic), to check the roots
    pa = prepare_avatar(d / "capture.ply", up="-y", front="-z", scale=0.01)
    return d, pa


def _animate(d: Path, out: str, *extra: str) -> tuple[dict, np.ndarray, str]:
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["animate", "--avatar", str(d / "capture.ply"), *FLAGS, "--motion", str(d / "motion.npz"),
                   "--no-video", "--no-preview", "--out", str(d / out), *extra])
    assert rc == 0
    rep = json.loads((d / out / "report.json").read_text())
    with np.load(d / out / "strands_hair.npz") as z:
        pts = z["points"]  # [T, S, V, 3] world
    return rep, pts, buf.getvalue()


def _roots_sdf(pa, pts: np.ndarray, motion_path: Path) -> np.ndarray:
    from dgh_avatar.motion import HeadMotion

    m = HeadMotion.load(motion_path)
    return np.stack([pa.collider.sdf(pts[t, :, 0], m[t]) for t in range(len(pts))])  # [T, S] metres


def _printed_shares(out: str) -> tuple[float, float]:
    line = next(ln for ln in out.splitlines() if ln.startswith("fitted "))
    before = float(line.split("% of the hair points inside the body before")[0].rsplit(" ", 1)[1])
    after = float(line.split("% after")[0].rsplit(" ", 1)[1])
    return before / 100, after / 100


@pytest.mark.slow
def test_shipped_learned_groom_is_fitted_by_default(scene):
    d, pa = scene
    rep, pts, out = _animate(d, "learned", "--strands", "200")
    before, after = _printed_shares(out)
    print(f"\nshipped straight groom on a 1.08x head: {before:.2%} inside as shipped, {after:.2%} fitted; "
          f"animated penetration mean {rep['metrics']['penetration']:.3%} max {rep['metrics']['penetration_max']:.3%}")
    assert before > 0.10  # the shipped toy roots are inside this bigger head
    assert after < 0.01
    assert rep["metrics"]["penetration_max"] < 0.01
    assert "groom fitted to the avatar" in rep["hair_model"] and rep["groom_fit"]["inside"] == after
    h = pa.grid.size.min()
    sdf = _roots_sdf(pa, pts, d / "motion.npz")
    assert np.abs(sdf).max() < h, np.abs(sdf).max()  # on the head surface at every pose (within a voxel)


@pytest.mark.slow
def test_given_groom_fitted_for_xpbd_and_opt_out(scene):
    d, pa = scene
    common = ["--groom", str(d / "curly.npz"), "--groom-scale", "0.001", "--vertices", "16"]
    rep, pts, out = _animate(d, "xpbd", "--model", "xpbd", "--guides", "80", *common)
    before, after = _printed_shares(out)
    print(f"\ncurly groom file: {before:.2%} inside as given, {after:.2%} fitted; xpbd penetration max "
          f"{rep['metrics']['penetration_max']:.3%}")
    assert before > 0.05 and after < 0.01
    assert rep["metrics"]["penetration_max"] < 0.01
    assert np.abs(_roots_sdf(pa, pts, d / "motion.npz")).max() < pa.grid.size.min()
    # --no-fit-groom: the groom as given, rigidly on the head: its roots stay inside this head
    rep0, pts0, out0 = _animate(d, "asis", "--model", "rigid", "--no-fit-groom", *common)
    assert not any(ln.startswith("fitted ") for ln in out0.splitlines()) and "groom_fit" not in rep0
    assert rep0["metrics"]["penetration"] > 0.05
    assert np.median(_roots_sdf(pa, pts0, d / "motion.npz")) < -0.003


def test_fit_groom_help_states_the_default():
    from dgh_avatar.commands import animate

    import argparse

    p = argparse.ArgumentParser()
    animate.register(p.add_subparsers())
    sub = p._subparsers._group_actions[0].choices["animate"]
    act = {a.dest: a for a in sub._actions}
    assert act["fit_groom"].default is None and "default: on with --avatar" in act["fit_groom"].help
    assert "--no-fit-groom" in sub.format_help()
    assert act["baked_hair"].default == "keep"
