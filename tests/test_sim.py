"""Physical checks of the XPBD strand simulator (small grooms on the analytic sphere-and-capsules
body of :mod:`dgh_avatar.sim.analytic`, plus the toy body where it matters)."""
import numpy as np
import pytest

from dgh_avatar.motion import DEFAULT_PIVOT, HeadMotion, HeadPose, random_motion
from dgh_avatar.sim import (
    SUBSTEP_RANGE,
    BodyCollider,
    HairSimulator,
    SimConfig,
    SimResult,
    SimulationError,
    rigid_sequence,
)
from dgh_avatar.sim.analytic import analytic_collider, make_strands, posed_sdf


@pytest.fixture(scope="module")
def collider():
    return analytic_collider(voxel_size=0.006)


def _lengths(P):
    return np.linalg.norm(np.diff(np.asarray(P, np.float64), axis=-2), axis=-1)


def _end_to_arc(P):
    P = np.asarray(P, np.float64)
    return float((np.linalg.norm(P[:, -1] - P[:, 0], axis=-1) / _lengths(P).sum(-1)).mean())


def _motion(rotvecs, fps=30.0):
    rv = np.asarray(rotvecs, np.float64)
    return HeadMotion(rv, np.zeros_like(rv), DEFAULT_PIVOT, fps)


def test_config_checks_and_round_trip():
    cfg = SimConfig(substeps=12, bend_stiffness=1e-3)
    assert SimConfig.from_dict(cfg.to_dict()) == cfg
    for bad in (dict(substeps=SUBSTEP_RANGE[0] - 1), dict(substeps=SUBSTEP_RANGE[1] + 1), dict(fps=0),
                dict(friction=-1), dict(max_velocity=float("nan")), dict(shape_window=2)):
        with pytest.raises(SimulationError):
            SimConfig(**bad)
    with pytest.raises(SimulationError, match="unknown"):
        SimConfig.from_dict({"substep": 3})


def test_bad_groom_gives_clear_error():
    pts = make_strands(3, 8)
    pts[1, 4, 0] = np.nan
    with pytest.raises(SimulationError, match="non-finite"):
        HairSimulator(pts)
    with pytest.raises(SimulationError, match=r"\[S, V, 3\]"):
        HairSimulator(np.zeros((4, 3)))


def test_rest_shape_is_an_equilibrium_without_gravity():
    """No gravity, head held at any pose: the canonical (curly) groom must not move at all."""
    pts = make_strands(20, 24, 0.25, "curly")
    sim = HairSimulator(pts, None, SimConfig(gravity=(0.0, 0.0, 0.0)))
    pose = HeadPose.from_euler(35, -15, 10)
    sim.reset(pts, pose)
    for _ in range(5):
        sim.step(pose)
    np.testing.assert_allclose(sim.x, pose.apply(pts.astype(np.float64)), atol=1e-6)


@pytest.mark.parametrize("substeps", [SUBSTEP_RANGE[0], 16, 32, SUBSTEP_RANGE[1]])
def test_hanging_strand_comes_to_rest_along_gravity(substeps):
    """A horizontal strand from a fixed root falls, swings, and comes to rest hanging down; its
    length stays within 1% of the rest length at every frame."""
    V, length = 16, 0.3
    pts = np.zeros((1, V, 3))
    pts[0, :, 0] = np.linspace(0, length, V)
    pts[0, :, 1] = 1.7
    sim = HairSimulator(pts, None, SimConfig(substeps=substeps, bend_stiffness=2e-4))
    rest = sim.rest_len[0]
    tips = []
    for _ in range(150):
        P = sim.step(sim.pose)
        err = np.abs(_lengths(P[0]) / rest - 1).max()
        assert err < 0.01, f"segment length off by {err:.2%} at {substeps} substeps"
        tips.append(P[0, -1].copy())
    tips = np.asarray(tips)
    assert np.linalg.norm(np.diff(tips[-10:], axis=0), axis=-1).max() < 2e-3  # at rest (< 6 cm/s)
    d = tips[-1] - P[0, 1]
    direction = d / np.linalg.norm(d)
    assert direction[1] < -0.95, f"tip direction {direction} is not along gravity"
    assert tips[:, 0].min() < 0.05  # it swung down (and under) rather than creeping


def test_curly_groom_keeps_its_curls_when_the_head_is_still(collider):
    pts = make_strands(60, 24, 0.25, "curly", seed=2)
    sim = HairSimulator(pts, collider)
    settled = sim.settle()
    sim.reset(settled)
    P = None
    for _ in range(45):
        P = sim.step(sim.pose)
    drift = np.linalg.norm(P - settled, axis=-1).mean()
    assert drift < 2e-3, f"mean drift {drift * 1e3:.2f} mm from the settled shape with the head still"
    # the curls are still there. They stretch under their own weight as a helical spring does: a free
    # 25 cm hair (80 um, G ~ 1.2 GPa) coiled at 12 mm radius / 4 cm pitch extends by ~50% of its coil
    # length under its weight (close-coiled spring, k = G d^4 / (8 D^3 n), load = half its weight), i.e.
    # end-to-end over arc ~0.44 -> ~0.65. (The Gauss-Seidel solver before 2026-12 held them at < 1.15x
    # the model, stiffer than a real hair; a straightened strand would be near 1.)
    assert _end_to_arc(P) < 0.8


def test_no_vertex_ends_inside_the_body_under_fast_motion(collider):
    pts = make_strands(120, 16, 0.3, "straight", seed=4)
    sim = HairSimulator(pts, collider, SimConfig(settle_frames=60))
    sim.settle()
    motion = random_motion(45, 30.0, seed=3, amplitude=1.4)
    assert np.degrees(motion.angular_speed().max()) > 150  # fast: well beyond casual head turns
    res = sim.simulate(motion, progress=False)
    depth = np.stack([posed_sdf(res.positions[t, :, 2:].reshape(-1, 3), motion[t]) for t in range(len(motion))])
    assert depth.min() > -2.5e-3, f"a vertex is {-depth.min() * 1e3:.1f} mm inside the body"
    assert (depth < -1e-3).mean() < 1e-3
    L = _lengths(res.positions)
    assert np.abs(L / sim.rest_len[None] - 1).max() < 0.01


def test_head_turn_and_stop_swings_past_and_settles():
    """Nod the head 40 degrees in a third of a second and hold: hanging strands lag, swing past
    their new equilibrium (inertia) and the swing dies out (damping)."""
    S, V = 8, 16
    ang = np.linspace(0, 2 * np.pi, S, endpoint=False)
    roots = np.stack([0.08 * np.cos(ang), np.full(S, 1.70), 0.08 * np.sin(ang)], -1)
    pts = roots[:, None, :] + np.linspace(0, 0.25, V)[None, :, None] * np.array([0.0, -1.0, 0.0])
    sim = HairSimulator(pts, None)
    settled = sim.settle()
    T, stop = 110, 10
    a = np.clip(np.arange(T) / stop, 0, 1)
    a = a * a * (3 - 2 * a)
    motion = _motion(np.stack([np.radians(40) * a, 0 * a, 0 * a], -1))
    res = sim.simulate(motion, progress=False)
    M = motion.matrices()
    tip = res.positions[:, :, -1].astype(np.float64)
    local = np.einsum("tji,tsj->tsi", M[:, :3, :3], tip - M[:, None, :3, 3])  # tips in the head frame
    dev = (local - settled[None, :, -1])[:, :, 2].mean(1)
    final = dev[-10:].mean()
    swing = dev[stop:] - final
    peak = np.abs(swing).max()
    assert peak > 0.02, "the tips did not lag behind the head"
    crossings = np.sum(np.diff(np.sign(swing[np.abs(swing) > 0.05 * peak])) != 0)
    assert crossings >= 2, "no swing past the equilibrium"
    assert np.abs(swing[-20:]).max() < 0.3 * peak, "the swing does not die out"


def test_extreme_input_stays_finite_and_bounded():
    """1000 deg/s spin, 2 m strands and zero-length segments: finite, no explosion, lengths kept."""
    fps, T = 30.0, 30
    yaw = np.radians(1000.0) / fps * np.arange(T)
    motion = _motion(np.stack([0 * yaw, yaw, 0 * yaw], -1), fps)
    normal = make_strands(20, 24, 0.3, "straight").astype(np.float64)
    long_ = make_strands(6, 24, 2.0, "straight", seed=3).astype(np.float64)
    zero = make_strands(6, 24, 0.3, "curly", seed=5).astype(np.float64)
    zero[:, 5] = zero[:, 4]
    zero[:, 10:13] = zero[:, 10:11]
    zero[0, 2:] = zero[0, 1:2]  # everything after the root edge collapsed to one point
    pts = np.concatenate([normal, long_, zero])
    sim = HairSimulator(pts, analytic_collider(voxel_size=0.01))
    res = sim.simulate(motion, progress=False)
    P = res.positions
    assert np.isfinite(P).all()
    reach = np.linalg.norm(P - P[:, :, :1], axis=-1).max((0, 2))
    assert (reach <= sim.rest_len.sum(1) * 1.01 + 1e-4).all()
    L = _lengths(P)
    assert np.abs(L - sim.rest_len[None]).max() < 0.01 * max(float(sim.rest_len.max()), 1e-3)
    speed = np.linalg.norm(np.diff(P, axis=0), axis=-1) * fps
    assert speed.max() <= sim.config.max_velocity * 1.5


def test_deterministic_and_thread_count_independent(collider):
    import numba

    pts = make_strands(40, 12, 0.25, "wavy", seed=6)
    motion = random_motion(12, 30.0, seed=1)

    def run():
        sim = HairSimulator(pts, collider, SimConfig(settle_frames=10))
        sim.settle()
        return sim.simulate(motion, progress=False).positions

    a = run()
    b = run()
    old = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        c = run()
    finally:
        numba.set_num_threads(old)
    assert np.array_equal(a, b) and np.array_equal(a, c)


def test_settle_then_sequence_starts_from_the_settled_state(collider):
    pts = make_strands(30, 12, 0.2, "straight", seed=8)
    sim = HairSimulator(pts, collider, SimConfig(settle_frames=40))
    settled = sim.settle()
    assert settled.shape == pts.shape and settled.dtype == np.float32
    assert (settled[:, -1, 1] <= pts[:, -1, 1] + 1e-3).all()  # gravity pulled the tips down, if anything
    np.testing.assert_allclose(settled[:, :2], pts[:, :2], atol=1e-6)  # kinematic root edge
    motion = random_motion(8, 30.0, seed=2)
    res = sim.simulate(motion, progress=False)
    np.testing.assert_allclose(res.positions[0], motion[0].apply(settled), atol=1e-5)
    # roots follow the head exactly
    np.testing.assert_allclose(res.positions[:, :, 0], rigid_sequence(pts, motion)[:, :, 0], atol=1e-5)


def test_sim_result_round_trip(tmp_path, collider):
    pts = make_strands(10, 8, 0.2)
    sim = HairSimulator(pts, collider, SimConfig(settle_frames=5))
    sim.settle()
    res = sim.simulate(random_motion(5, 30.0, seed=0), progress=False)
    res.save(tmp_path / "seq.npz")
    back = SimResult.load(tmp_path / "seq.npz")
    assert np.array_equal(back.positions, res.positions)
    np.testing.assert_allclose(back.head_matrices(), res.head_matrices())
    assert back.config["substeps"] == sim.config.substeps
    np.save(tmp_path / "bad.npy", np.zeros(3))
    with pytest.raises(SimulationError, match="bad.npy"):
        SimResult.load(tmp_path / "bad.npy")


def test_collider_matches_the_analytic_sdf(collider, tmp_path):
    rng = np.random.default_rng(9)
    pose = HeadPose.from_euler(40, 20, -10)
    p = rng.uniform([-0.25, 1.0, -0.2], [0.25, 1.8, 0.2], (3000, 3))
    exact = posed_sdf(p, pose)
    d, n = collider.sdf(p, pose, normals=True)
    near = np.abs(exact) < 0.05
    np.testing.assert_allclose(d[near], exact[near], atol=2e-3)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-5)
    collider.save(tmp_path / "c.npz")
    back = BodyCollider.load(tmp_path / "c.npz")
    assert np.array_equal(back.sdf(p, pose), d)


def test_collider_from_the_toy_body_agrees_with_body_sdf():
    import dgh_avatar.toy as toy
    body = toy.toy_body()
    col = BodyCollider.from_body(body, voxel_size=0.012)
    rng = np.random.default_rng(10)
    pose = HeadPose.from_euler(30, 15, 5)
    lo, hi = body.bounds(padding=0.03)
    p = rng.uniform(lo, hi, (4000, 3))
    exact = body.sdf(p, pose)
    d = col.sdf(p, pose)
    near = np.abs(exact) < 0.03
    assert np.abs(d[near] - exact[near]).max() < 0.012  # about a voxel
    assert (np.sign(d[np.abs(exact) > 0.015]) == np.sign(exact[np.abs(exact) > 0.015])).mean() > 0.99
