"""Soak: the hair layers stepped for many frames of random and motion-capture head motion.

Checked every frame: no NaN/Inf in the strands or the hair Gaussians; segment lengths stay within
``LENGTH_TOL`` (relative error of every segment against the layer's canonical groom); the share of hair
points inside the body (SDF < 0) stays under ``PENETRATION_MAX``; resident memory stays flat (growth
after the warm-up frames under ``RSS_GROWTH_MB``).

Short versions run in the suite (the physics layer for a few hundred frames; the learned layer for
``LEARNED_FRAMES`` frames: its default is the distilled model, 100 rendered strands with appearance,
22-26 ms a frame at load 12 on 2 shared cores; the 64^3 U-Net reference takes 1-10 s a frame). The
penetration bound holds from frame 0; frame 0 is also reported apart (``first_frame_penetration``).
The worst frame of an earlier learned soak (2.29% inside, seed-7 random motion of 1000 frames, frame
583) is checked on its own in tests/test_projection_crevice.py. The long versions
(10,000 frames) are marked slow and run with ``DGH_SOAK_LONG=1``, or as a script with a JSON report:

    .venv/bin/python tests/test_soak.py --layer physics --frames 10000 --json soak_physics.json
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pytest

from dgh_avatar.motion import HeadMotion, random_motion

BVH = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bvh_mixamo_rig_test_freebvh.bvh"
LENGTH_TOL = {"learned": 0.02, "physics": 0.05}
"""Largest relative segment-length error allowed: the learned layer restores lengths (projection='output'),
XPBD keeps them with compliant constraints."""
PENETRATION_MAX = {"learned": 0.02, "physics": 0.02}
"""Largest share of hair points with body SDF < 0 in any frame (both push rendered points out)."""
RSS_GROWTH_MB = 64.0
"""Allowed resident-memory growth between the end of the warm-up and the last frame."""
WARMUP = 10
LEARNED_FRAMES = int(os.environ.get("DGH_SOAK_LEARNED_FRAMES", "20"))
PHYSICS_FRAMES = int(os.environ.get("DGH_SOAK_FRAMES", "300"))
LONG = os.environ.get("DGH_SOAK_LONG") == "1"


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


@dataclass
class SoakStats:
    layer: str
    motion: str
    frames: int = 0
    nonfinite_frames: int = 0
    max_length_error: float = 0.0  # relative, over all segments and frames
    max_penetration: float = 0.0  # share of hair points with body SDF < 0, worst frame
    worst_frame: int = -1  # the frame of max_penetration
    first_frame_penetration: float = 0.0  # frame 0 (the reset pose), reported apart: see soak()
    mean_penetration: float = 0.0
    rss_start_mb: float = 0.0  # after the warm-up
    rss_end_mb: float = 0.0
    rss_max_mb: float = 0.0
    seconds: float = 0.0
    rss_trace: list[float] = field(default_factory=list)  # every 10% of the frames

    @property
    def rss_growth_mb(self) -> float:
        return self.rss_end_mb - self.rss_start_mb


def mocap_motion(frames: int) -> HeadMotion:
    """The Mixamo clip's head motion played forwards and backwards until ``frames`` (no jump at the ends)."""
    from dgh_avatar.adapters.bvh import read_bvh_head_motion

    m = read_bvh_head_motion(BVH, unit_scale=0.01)
    idx = np.concatenate([np.arange(len(m)), np.arange(len(m) - 2, 0, -1)])
    idx = np.resize(idx, frames)
    return HeadMotion(m.rotvecs[idx], m.translations[idx], m.pivot, m.fps)


def make_motion(kind: str, frames: int) -> HeadMotion:
    if kind == "random":
        return random_motion(frames, fps=30.0, seed=7)
    if not BVH.is_file():
        pytest.skip(f"{BVH} is absent (shared real data); the mocap soak needs it")
    return mocap_motion(frames)


def soak(layer, sdf, canonical: np.ndarray, motion: HeadMotion, name: str, kind: str, progress=None) -> SoakStats:
    """Step ``layer`` through ``motion`` and collect :class:`SoakStats` (``sdf(points, pose)``: the body);
    ``progress(stats)`` is called every 10% of the frames."""
    st = SoakStats(name, kind)
    rest = np.linalg.norm(np.diff(np.asarray(canonical, np.float64), axis=1), axis=-1)  # [S, V-1]
    pen_sum = 0.0
    t0 = time.perf_counter()
    layer.reset()
    every = max(1, len(motion) // 10)
    for i, pose in enumerate(motion):
        f = layer.step(pose)
        pts = np.asarray(f.strands, np.float64)
        c = f.gaussians
        finite = np.isfinite(pts).all() and all(np.isfinite(np.asarray(t.detach())).all() for t in
                                                 (c.means, c.quats, c.log_scales, c.logit_opacities, c.sh))
        st.nonfinite_frames += int(not finite)
        if finite:
            seg = np.linalg.norm(np.diff(pts, axis=1), axis=-1)
            st.max_length_error = max(st.max_length_error, float(np.max(np.abs(seg - rest) / rest)))
            pen = float(np.mean(np.asarray(sdf(pts.reshape(-1, 3).astype(np.float32), pose)) < 0))
            if i == 0:
                # reported apart as well: the physics layer's first frame is the settled groom rigidly
                # posed before any collision step (a clip starting far from rest, the Mixamo file, put
                # 17% of it inside the body until the layer projected that frame out too)
                st.first_frame_penetration = pen
            if pen > st.max_penetration:
                st.max_penetration, st.worst_frame = pen, i
            pen_sum += pen
        st.frames += 1
        if i + 1 == min(WARMUP, max(1, len(motion) // 4)):  # short runs: a quarter of the frames
            st.rss_start_mb = rss_mb()
        if (i + 1) % every == 0:
            st.rss_trace.append(round(rss_mb(), 1))
            if progress is not None:
                st.rss_end_mb, st.seconds = rss_mb(), time.perf_counter() - t0
                progress(st)
        st.rss_max_mb = max(st.rss_max_mb, rss_mb())
    st.rss_end_mb = rss_mb()
    st.mean_penetration = pen_sum / max(1, st.frames - st.nonfinite_frames)
    st.seconds = time.perf_counter() - t0
    return st


def learned_layer():
    from dgh_avatar.models.volumes import body_sdf
    from dgh_avatar.pretrained import available, load_hair_layer

    if "straight" not in available():
        pytest.skip("the shipped straight checkpoints are not installed")
    layer = load_hair_layer("straight", render_strands=100, appearance=True)  # projection='output'
    body = layer.dynamics.body
    return layer, (lambda p, pose: body_sdf(body, p, pose)), layer.canonical


def physics_layer():
    from dgh_avatar.physics_layer import PhysicsHairLayer
    from dgh_avatar.sim import BodyCollider, SimConfig
    from dgh_avatar.toy import make_groom, toy_body

    body = toy_body()
    coll = BodyCollider.from_mesh(body.vertices, body.faces, body.head_weights, pivot=body.pivot, voxel_size=0.008)
    groom = make_groom("straight", 60, 12, seed=0, body=body)
    layer = PhysicsHairLayer(groom, coll, sim_config=SimConfig(settle_frames=30))
    return layer, (lambda p, pose: coll.sdf(p, pose)), layer.canonical


LAYERS = {"learned": learned_layer, "physics": physics_layer}


def check(st: SoakStats) -> None:
    assert st.nonfinite_frames == 0, asdict(st)
    assert st.max_length_error <= LENGTH_TOL[st.layer], asdict(st)
    assert st.max_penetration <= PENETRATION_MAX[st.layer], asdict(st)
    assert st.rss_growth_mb <= RSS_GROWTH_MB, asdict(st)


@pytest.fixture(scope="module", params=list(LAYERS))
def built(request):
    return request.param, LAYERS[request.param]()


@pytest.mark.parametrize("kind", ["random", "mocap"])
def test_soak_short(built, kind):
    name, (layer, sdf, canonical) = built
    frames = LEARNED_FRAMES if name == "learned" else PHYSICS_FRAMES
    check(soak(layer, sdf, canonical, make_motion(kind, frames), name, kind))


@pytest.mark.slow
@pytest.mark.skipif(not LONG, reason="10,000-frame soak: set DGH_SOAK_LONG=1")
@pytest.mark.parametrize("kind", ["random", "mocap"])
def test_soak_long(built, kind):
    name, (layer, sdf, canonical) = built
    check(soak(layer, sdf, canonical, make_motion(kind, 10_000), name, kind))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Soak a hair layer; prints and writes the stats.")
    ap.add_argument("--layer", choices=list(LAYERS), default="physics", help="which layer (default physics)")
    ap.add_argument("--frames", type=int, default=10_000, help="frames per motion (default 10000)")
    ap.add_argument("--motions", default="random,mocap", help="comma-separated: random, mocap (default both)")
    ap.add_argument("--json", default="", help="write the stats here")
    args = ap.parse_args(argv)
    layer, sdf, canonical = LAYERS[args.layer]()
    out = []
    def record(st: SoakStats, final: bool) -> None:
        d = {**asdict(st), "rss_growth_mb": st.rss_growth_mb, "length_tol": LENGTH_TOL[args.layer],
             "penetration_max": PENETRATION_MAX[args.layer], "rss_growth_max_mb": RSS_GROWTH_MB, "final": final}
        print(json.dumps(d), flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(out + [d], indent=2))
        if final:
            out.append(d)

    for kind in args.motions.split(","):
        st = soak(layer, sdf, canonical, make_motion(kind, args.frames), args.layer, kind,
                  progress=lambda s: record(s, False))
        record(st, True)
    return 0


if __name__ == "__main__":
    sys.exit(main())


def test_physics_layer_first_frame_at_a_far_pose_is_outside_the_body():
    """The first frame after reset() at the Mixamo clip's first pose (far from rest): 17.2% of the
    points were inside the body before the layer projected that frame out; now none (the same 60
    strands x 12 on the toy body as the soak)."""
    layer, sdf, _ = physics_layer()
    motion = make_motion("mocap", 2)
    layer.reset()
    for pose in motion:
        pts = np.asarray(layer.step(pose).strands, np.float32).reshape(-1, 3)
        assert float(np.mean(np.asarray(sdf(pts, pose)) < 0)) == 0.0
