"""Closed-form physical checks of the XPBD strand simulator at the default solver settings
(16 substeps x 1 iteration per 30 fps frame, the settings every dataset uses).

Units: metres, seconds; masses and energies per unit linear density (the simulator's convention).
- cantilever: static tip deflection of a clamped horizontal strand vs Euler-Bernoulli
  delta = q L^4 / (8 E I) = g L^4 / (8 B), B = E I / (rho A);
- pendulum: a stiff strand pinned at its root swings as a compound pendulum,
  T = 2 pi sqrt(2 L / (3 g)), and its amplitude decays as exp(-c t / 2) under air drag c;
- energy: with all damping off, a swinging strand keeps its mechanical energy.
"""
import numpy as np
import pytest

from dgh_avatar.sim import HairSimulator, SimConfig
from dgh_avatar.sim.config import hair_bend_stiffness

G = 9.81
Y0 = 1.7


def _horizontal(L, V=24):
    pts = np.zeros((1, V, 3))
    pts[0, :, 0] = np.linspace(0.0, L, V)
    pts[0, :, 1] = Y0
    return pts


def _static_tip_drop(L, B, V=24, frames=150):
    sim = HairSimulator(_horizontal(L, V), None, SimConfig(bend_stiffness=B))
    for _ in range(frames):
        sim.step(sim.pose, damping=8.0)  # strong drag only to reach the static state sooner
    before = sim.x.copy()
    sim.step(sim.pose, damping=8.0)
    assert np.abs(sim.x - before).max() < 1e-7, "not static yet"
    return Y0 - float(sim.x[0, -1, 1])


@pytest.mark.parametrize("L,B", [(0.02, None), (0.03, None), (0.04, None), (0.25, 0.38)])
def test_cantilever_matches_euler_bernoulli(L, B):
    """Small deflection (delta / L <= 0.1) of a clamped 24-vertex strand. Default human-hair stiffness
    for 2-4 cm; the 25 cm case (a stiff wire, B = 0.38) checks the global bending of a long strand at
    the dataset's segment length, which Gauss-Seidel bending left ~10x too soft."""
    B = hair_bend_stiffness() if B is None else B
    V = 24
    eb = G * L**4 / (8 * B)
    assert eb / L <= 0.1
    tip = _static_tip_drop(L, B, V)
    assert abs(tip / eb - 1) < 0.10, f"tip {tip * 1e3:.3f} mm vs Euler-Bernoulli {eb * 1e3:.3f} mm"
    # the discrete clamp is the kinematic root segment, so the free beam starts at its midpoint:
    # against that length the discretisation is within 3%
    Le = L - L / (V - 1) / 2
    eb_e = G * Le**4 / (8 * B)
    assert abs(tip / eb_e - 1) < 0.03, f"tip {tip * 1e3:.3f} mm vs {eb_e * 1e3:.3f} mm (clamp at the root segment's midpoint)"


def _pendulum(L=0.05, V=16, theta0_deg=8.0, seconds=3.0, **cfg):
    """A very stiff strand pinned at its root, released at rest ``theta0`` from hanging straight down.
    Returns times [T], tip angle [T] (radians, from the vertical) and the simulator."""
    th = np.radians(theta0_deg)
    s = np.linspace(0.0, L, V)
    pts = np.zeros((1, V, 3))
    pts[0, :, 0] = s * np.sin(th)
    pts[0, :, 1] = Y0 - s * np.cos(th)
    sim = HairSimulator(pts, None, SimConfig(root="pinned", bend_stiffness=1.0, **cfg))
    frames = int(round(seconds * sim.config.fps))
    ang = [th]
    energy = [_energy(sim)]
    for _ in range(frames):
        sim.step(sim.pose)
        d = sim.x[0, -1] - sim.x[0, 0]
        ang.append(np.arctan2(d[0], -d[1]))
        energy.append(_energy(sim))
    return np.arange(frames + 1) / sim.config.fps, np.asarray(ang), np.asarray(energy), sim


def _energy(sim):
    """Kinetic + gravitational (+ bending, for straight rest shapes) energy per unit linear density."""
    m = sim.mass[0]
    ke = 0.5 * float((m * (sim.v[0] ** 2).sum(-1)).sum())
    pe = G * float((m * sim.x[0, :, 1]).sum())
    e = sim.x[0, 1:] - sim.x[0, :-1]
    t = e * sim.inv_len[0][:, None]
    k = t[1:] - t[:-1]
    be = 0.5 * sim.config.bend_stiffness * float(((k ** 2).sum(-1) / sim.seg_mid[0, 1:-1]).sum())
    return ke + pe + be


def _crossings(t, a):
    """Times of upward zero crossings (linear interpolation)."""
    i = np.nonzero((a[:-1] < 0) & (a[1:] >= 0))[0]
    return t[i] - a[i] * (t[i + 1] - t[i]) / (a[i + 1] - a[i])


def _peaks(a):
    i = np.nonzero((a[1:-1] > a[:-2]) & (a[1:-1] >= a[2:]) & (a[1:-1] > 0))[0] + 1
    return i


@pytest.mark.parametrize("damping", [0.5, 2.0])
def test_pendulum_period_and_log_decrement(damping):
    """Small-angle period within 5% of the compound pendulum's, and the amplitude ratio of successive
    swings within 10% of exp(-c T / 2) (log decrement c T / 2) for the air drag c. Internal damping is
    at its default: it damps deformation only, so a rigid swing does not feel it."""
    L = 0.05
    t, a, _, sim = _pendulum(L, damping=damping)
    T_expected = 2 * np.pi * np.sqrt(2 * L / (3 * G))
    T = np.diff(_crossings(t, a)).mean()
    assert abs(T / T_expected - 1) < 0.05, f"period {T:.4f} s vs {T_expected:.4f} s"
    pk = _peaks(a)
    # parabolic refinement of each peak's height
    y0, y1, y2 = a[pk - 1], a[pk], a[pk + 1]
    amp = y1 - 0.25 * (y0 - y2) ** 2 / (y0 - 2 * y1 + y2)
    per_swing = np.log(amp[:-1] / amp[1:])
    expected = damping * T / 2
    assert abs(per_swing.mean() / expected - 1) < 0.10, f"log decrement {per_swing.mean():.4f} vs {expected:.4f}"
    assert sim.config.internal_damping > 0


def _check_energy(E, seconds):
    """Verlet-like schemes keep a bounded oscillation of the measured energy (velocities are chords):
    compare means over the first and the last 10 frames, and bound the oscillation."""
    first, last = E[:10].mean(), E[-10:].mean()
    assert E.max() < 1.03 * E[0], f"energy rose to {E.max() / E[0]:.3f}x"
    assert last < 1.01 * first, f"energy gain {last / first - 1:.2%} in {seconds} s"
    assert last > (1 - 0.05 * seconds) * first, f"lost {1 - last / first:.2%} in {seconds} s"


def test_energy_is_kept_without_damping():
    """Damping off: a stiff pinned strand swinging 30 degrees and a flexible (human-hair) 25 cm strand
    pinned at its root swinging from 20 degrees neither gain energy nor lose more than 5% of it per
    second. (Known limit, not asserted: a clamped strand dropped from horizontal whips, and the
    implicit bending step damps the fast bending modes it excites: it loses ~35% in 2 s.)"""
    _, _, E, sim = _pendulum(0.05, 16, 30.0, 2.0, damping=0.0, internal_damping=0.0)
    s_ = np.linspace(0.0, 0.05, 16)
    _check_energy(E - G * float((sim.mass[0] * (Y0 - s_)).sum()), 2.0)  # above the hanging rest state

    L, V, th = 0.25, 24, np.radians(20.0)
    s_ = np.linspace(0.0, L, V)
    pts = np.zeros((1, V, 3))
    pts[0, :, 0] = s_ * np.sin(th)
    pts[0, :, 1] = Y0 - s_ * np.cos(th)
    sim = HairSimulator(pts, None, SimConfig(root="pinned", damping=0.0, internal_damping=0.0))
    rest = G * float((sim.mass[0] * (Y0 - s_)).sum())
    es = [_energy(sim) - rest]
    for _ in range(60):
        sim.step(sim.pose)
        es.append(_energy(sim) - rest)
    _check_energy(np.asarray(es), 2.0)
