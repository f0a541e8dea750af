"""dgh_avatar.eval.dynamics: overshoot and settling on hand-made tip trajectories with known answers."""
import numpy as np
import pytest

from dgh_avatar.eval.dynamics import MOTIONS, evaluate_motion, farthest_strands, stop_frame, stop_metrics
from dgh_avatar.motion import HeadMotion, nod_stop, shake_stop


def _line(xs):
    """Trajectory of one tip moving along x: [T, 1, 3]."""
    P = np.zeros((len(xs), 1, 3))
    P[:, 0, 0] = xs
    return P


def test_overshoot_and_settling_of_a_hand_made_swing():
    # stop at frame 2 while 30 mm short of rest (rest = 0), swing 12 mm past it, back 4 mm short, then rest
    xs = [-0.05, -0.04, -0.03, 0.0, 0.012, 0.006, -0.004, -0.001, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    m = stop_metrics(_line(xs), stop=2, fps=10.0, band=0.002)
    np.testing.assert_allclose(m.overshoot, [0.012])
    # last frame at or beyond 2 mm is frame 6 (-4 mm): settled from frame 7, i.e. 0.5 s after the stop
    np.testing.assert_allclose(m.settle, [0.5])
    assert m.settled.all()


def test_creeping_tip_has_no_overshoot_and_a_tip_already_at_rest_settles_at_once():
    xs = -0.02 * np.exp(-np.arange(20) / 3.0)  # exponential approach from below: never passes rest
    xs[-5:] = 0.0
    m = stop_metrics(_line(xs), stop=0, fps=30.0, band=0.002)
    assert m.overshoot[0] == 0.0
    first_in = int(np.nonzero(np.abs(xs) < 0.002)[0][0])
    np.testing.assert_allclose(m.settle, [first_in / 30.0])
    m = stop_metrics(_line(np.zeros(10)), stop=3, fps=30.0)
    assert m.overshoot[0] == 0.0 and m.settle[0] == 0.0


def test_overshoot_is_measured_along_the_approach_direction_in_3d():
    P = np.zeros((8, 2, 3))
    P[:, 0] = [[0, 0.03, 0]] * 2 + [[0, -0.01, 0.005]] + [[0, 0, 0]] * 5  # 10 mm past along -y, 5 mm sideways
    P[:, 1] = [[0.01, 0, 0]] * 8  # never moves: rest from the start
    m = stop_metrics(P, stop=1, fps=10.0)
    np.testing.assert_allclose(m.overshoot, [0.01, 0.0], atol=1e-12)


def test_still_oscillating_tip_is_reported_unsettled():
    t = np.arange(40) / 30.0
    xs = 0.01 * np.sin(2 * np.pi * 2 * t)
    m = stop_metrics(_line(xs), stop=0, fps=30.0)
    assert not m.settled[0]
    with pytest.raises(ValueError, match="no frames after"):
        stop_metrics(_line(xs), stop=39, fps=30.0)


def test_stop_frames_of_the_table_motions():
    assert stop_frame(nod_stop(76, 30.0, 30.0, 0.4, 0.1)) == 15  # 0.5 s
    assert stop_frame(shake_stop(106, 30.0)) == 60  # 2 s
    for name, make in MOTIONS.items():
        m = make()
        assert 0 < stop_frame(m) < len(m) - 30, name  # at least a second of stillness after the stop


def test_farthest_strands_and_rigid_hair_in_the_table():
    """Rigid hair has no motion in the head frame: zero overshoot, settled at once, and its L2 to itself is 0."""
    rng = np.random.default_rng(0)
    S, V = 30, 5
    settled = np.cumsum(rng.normal(0, 0.01, (S, V, 3)), axis=1) + np.array([0, 1.6, 0])
    sel = farthest_strands(settled, 20)
    reach = np.linalg.norm(settled[:, -1] - settled[:, 0], axis=-1)
    assert len(sel) == 20 and reach[sel].min() >= np.delete(reach, sel).max()
    motion = nod_stop(40, 30.0)
    from dgh_avatar.sim import rigid_sequence

    P = rigid_sequence(settled, motion)
    row = evaluate_motion({"xpbd": P, "rigid": P}, motion, sel, diag=0.5)
    for r in row["methods"].values():
        assert r["overshoot_mm"] < 1e-3 and r["settle_s"] == 0.0 and r["l2"] == 0.0


def test_cli_choices_match_the_library():
    from dgh_avatar.commands import eval as cmd
    from dgh_avatar.eval import dynamics

    assert cmd.DYN_MOTIONS == tuple(dynamics.MOTIONS) and cmd.DYN_METHODS == dynamics.METHODS


def test_cli_refuses_unknown_motions(capsys):
    from dgh_avatar.cli import main

    rc = main(["eval", "dynamics", "--motions", "wobble", "--json", "/nonexistent/x.json"])
    assert rc == 2 and "unknown motions" in capsys.readouterr().err
