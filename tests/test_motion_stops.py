"""Head motions with stops, shakes and turns (dgh_avatar.motion): known angles, speeds and stillness."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dgh_avatar.motion import (
    MOTION_KINDS,
    MotionError,
    min_jerk,
    motion_of_kind,
    nod_stop,
    shake_stop,
    slow_turn,
    stop_and_go,
)


def _euler(m):
    return Rotation.from_rotvec(m.rotvecs).as_euler("YXZ", degrees=True)  # yaw, pitch, roll


def test_min_jerk_profile():
    s = np.linspace(0, 1, 1001)
    y = min_jerk(s)
    assert y[0] == 0 and y[-1] == 1 and np.all(np.diff(y) >= 0)
    assert abs(np.gradient(y, s).max() - 1.875) < 1e-3  # peak speed 15/8 of the mean
    assert min_jerk(-1.0) == 0 and min_jerk(2.0) == 1


def test_nod_stop_reaches_the_angle_and_holds():
    m = nod_stop(90, 30.0, angle=30.0, duration=0.4, start=0.1)
    e = _euler(m)
    np.testing.assert_allclose(e[:, 0], 0, atol=1e-9)
    np.testing.assert_allclose(e[0, 1], 0, atol=1e-9)
    end = int(np.ceil((0.1 + 0.4) * 30))
    np.testing.assert_allclose(e[end:, 1], 30.0, atol=1e-9)  # still after the stop
    w = np.degrees(m.angular_speed())
    assert abs(w.max() - 1.875 * 30 / 0.4) < 12  # peak ~140 deg/s (frame sampling)
    assert np.all(w[end:] < 1e-6)


def test_shake_stop_is_the_issue_motion():
    """Yaw 40 deg at 2 Hz for 2 s, then still."""
    m = shake_stop(105, 30.0)
    e = _euler(m)
    t = np.arange(105) / 30.0
    on = t <= 2.0
    np.testing.assert_allclose(e[on, 0], 40 * np.sin(2 * np.pi * 2 * t[on]), atol=1e-6)
    np.testing.assert_allclose(e[~on, 0], 0.0, atol=1e-6)
    assert abs(e[:, 0].max() - 40) < 0.5
    assert np.all(np.degrees(m.angular_speed())[60:] < 1e-6)


def test_slow_turn_is_slow_and_ends_still():
    m = slow_turn(120, 30.0, angle=60.0, duration=2.5, start=0.1)
    e = _euler(m)
    np.testing.assert_allclose(e[-1, 0], 60.0, atol=1e-9)
    w = np.degrees(m.angular_speed())
    assert w.max() < 1.9 * 60 / 2.5 and w.max() > 1.8 * 60 / 2.5
    assert np.all(w[int(np.ceil(2.6 * 30)):] < 1e-6)


def test_stop_and_go_stops_between_moves_within_human_ranges():
    m = stop_and_go(300, 30.0, seed=3)
    e = _euler(m)
    assert np.all(np.abs(e[:, 0]) <= 70 + 1e-6) and np.all(e[:, 1] <= 40 + 1e-6) and np.all(e[:, 1] >= -30 - 1e-6)
    w = np.degrees(m.angular_speed())
    still = w < 1e-6
    # several stops (runs of still frames) between moves, and moves at human speeds
    starts = np.nonzero(np.diff(still.astype(int)) == 1)[0]
    assert len(starts) >= 3
    assert 60 < w.max() < 600
    assert np.array_equal(stop_and_go(300, 30.0, seed=3).rotvecs, m.rotvecs)  # deterministic
    assert not np.array_equal(stop_and_go(300, 30.0, seed=4).rotvecs, m.rotvecs)


@pytest.mark.parametrize("kind", MOTION_KINDS)
@pytest.mark.parametrize("seed", [5, 6, 7])
def test_motion_of_kind(kind, seed):
    m = motion_of_kind(kind, 100, 30.0, seed=seed)
    assert len(m) == 100 and m.fps == 30.0 and np.isfinite(m.rotvecs).all()
    assert np.array_equal(motion_of_kind(kind, 100, 30.0, seed=seed).rotvecs, m.rotvecs)
    assert np.degrees(np.linalg.norm(m.rotvecs, axis=1)).max() < 90
    if kind in ("shake_stop", "nod_stop", "slow_turn"):
        assert np.degrees(m.angular_speed()[-29:]).max() < 1e-6  # still over the last 30% of the sequence
    with pytest.raises(MotionError, match="unknown motion kind"):
        motion_of_kind("wobble", 10)
