"""Stage I training, checkpoints, streaming inference, evaluation and the CLI on small synthetic data."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dgh_avatar.dynamics import DynamicsError, HairDynamics, restore_lengths
from dgh_avatar.metrics import l2_error
from dgh_avatar.models.config import preset
from dgh_avatar.motion import HeadPose
from dgh_avatar.train.checkpoint import CheckpointError, build_model, load_checkpoint
from dgh_avatar.train.stage1 import (DataError, Stage1Data, split_data, synthetic_data, train_stage1)

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]
# The models of these tests: the toy preset on a 16^3 grid with a three-level U-Net and a narrower MLP
# (about 8x fewer voxels than toy's 32^3), so that a training step takes milliseconds. The toy preset
# itself trains in test_end_to_end_toy_preset_learns_coarse_and_fine (marked slow) and in the CLI tests.
TINY = dict(volume=dict(resolution=16), unet_levels=3, mlp_hidden=(32, 32, 32, 16), pe_freqs=4)
FAST = dict(points_per_step=512, log_every=10, save_every=1000)


def tiny(kind: str = "coarse", **overrides):
    """The tests' config of stage ``kind``: the toy preset with :data:`TINY` and :data:`FAST`, then ``overrides``."""
    return preset("toy", kind, **{**TINY, **FAST, **overrides})


def _data(num_sequences: int = 7, frames: int = 24, num_strands: int = 60, seed: int = 2):
    return synthetic_data(num_sequences=num_sequences, frames=frames, num_strands=num_strands, num_vertices=12, seed=seed)


@pytest.fixture(scope="module", autouse=True)
def _one_numba_thread():
    """numba's parallel kernels (the hair distance volumes) on one thread beside torch's one: with
    torch imported before dgh_avatar (as here) the thread policy's passive wait comes too late, and
    numba's idle workers spinning beside each training step took 289 instead of 22 ms of CPU per
    step (toy preset at 16^3, measured under load). Restored after this module."""
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(before)


@pytest.fixture(scope="module")
def data():
    return _data()


def _train_three(d: Path, train, make=tiny, coarse_steps: int = 150, fine_steps: int = 120):
    coarse = train_stage1("coarse", train, make("coarse", steps=coarse_steps), d / "coarse.pt", progress=False)
    fine = train_stage1("fine", train, make("fine", steps=fine_steps), d / "fine.pt", progress=False,
                        coarse_checkpoint=d / "coarse.pt")
    fine_na = train_stage1("fine", train, make("fine", steps=10, use_attention=False), d / "fine_na.pt",
                           progress=False, coarse_checkpoint=d / "coarse.pt")
    return {"dir": d, "train": train, "coarse": coarse, "fine": fine, "fine_na": fine_na}


@pytest.fixture(scope="module")
def trained(tmp_path_factory, data):
    """A tiny coarse model (150 steps), a fine model (120 steps) and one without attention (10 steps)."""
    train, test = split_data(data, 2)
    return {**_train_three(tmp_path_factory.mktemp("stage1"), train), "test": test}


def _log(path):
    return [json.loads(x) for x in Path(path).read_text().splitlines()]


def _check_coarse_learns(result, train) -> None:
    """The coarse loss falls below the rigid error of the same batches, and the model beats rigid on training frames."""
    rows = _log(result.log)  # one frame per step: compare with the rigid error of the same batches
    ratio = [r["point"] / r["rigid_point"] for r in rows]
    assert np.mean(ratio[-3:]) < 0.7 and np.mean(ratio[-3:]) < ratio[0]
    assert Path(result.plot).stat().st_size > 1000  # loss curve PNG
    dyn = HairDynamics.from_checkpoints(result.checkpoint, collider=train.collider)
    diag = train.bbox_diagonal()
    err_model, err_rigid = [], []
    for i, s in enumerate(train.sequences[:3]):
        for t in range(4, len(s), 5):
            dyn.reset()
            err_model.append(l2_error(dyn.step(s.pose(t)), s.positions[t], diag))
            err_rigid.append(l2_error(train.rigid(i, t), s.positions[t], diag))
    assert np.mean(err_model) < 0.85 * np.mean(err_rigid)


def _check_fine_learns(result) -> None:
    rows = _log(result.log)
    # the default fine model corrects the coarse anchor: it must improve on "jump to the coarse
    # prediction" on its own (noisy) training samples, and more so as it trains
    ratio = [r["flow"] / r["anchor_only"] for r in rows]
    assert np.mean(ratio[-3:]) < 0.8 and np.mean(ratio[-3:]) < ratio[0]


def test_coarse_loss_falls_and_beats_rigid_on_training_data(trained):
    _check_coarse_learns(trained["coarse"], trained["train"])


def test_fine_loss_below_trivial_baselines(trained):
    _check_fine_learns(trained["fine"])


@pytest.mark.slow
def test_end_to_end_toy_preset_learns_coarse_and_fine(tmp_path):
    """The toy preset itself (32^3 volumes, four-level U-Nets) on the data size these tests used before
    the tiny configs: the coarse and the fine model learn, and the evaluation report has every method."""
    from dgh_avatar.eval.deformation import Checkpoints, evaluate_deformation

    train, test = split_data(_data(num_sequences=7, frames=24, num_strands=120), 2)
    toy = lambda kind, **kw: preset("toy", kind, **{**FAST, "points_per_step": 1024, **kw})  # noqa: E731
    t = _train_three(tmp_path, train, make=toy)
    _check_coarse_learns(t["coarse"], train)
    _check_fine_learns(t["fine"])
    d = t["dir"]
    ck = Checkpoints(str(d / "coarse.pt"), str(d / "fine.pt"), str(d / "coarse.pt"), str(d / "fine_na.pt"))
    rep = evaluate_deformation({"straight": (test, ck)}, chamfer_every=8, max_sequences=1, progress=False)
    for m in ("rigid", "coarse", "full", "no_attention", "no_sdf", "xpbd", "full_projected"):
        assert set(rep["methods"][m]) >= {"l2", "chamfer", "flow", "penetration"}, m
    assert rep["methods"]["xpbd"]["l2"] == 0.0 and rep["methods"]["rigid"]["l2"] > 0


def test_streaming_any_strand_count_and_projection(trained, data):
    c, f = trained["coarse"].checkpoint, trained["fine"].checkpoint
    test = trained["test"]
    s = test.sequences[0]
    dyn = HairDynamics.from_checkpoints(c, f, collider=data.collider)
    assert dyn.num_strands == data.canonical.shape[0]  # the training groom travels in the checkpoint
    out = dyn.run(s.motion())
    assert out.shape == s.positions.shape and np.isfinite(out).all()
    assert set(dyn.timings) == {"volumes", "encode", "points", "projection"}
    # fewer and more strands than in training (implicit model): a subset, and a jittered copy
    sub = HairDynamics.from_checkpoints(c, f, groom=data.canonical[:17], collider=data.collider)
    assert sub.run(s.motion()).shape == (len(s), 17, 12, 3)
    more = np.concatenate([data.canonical, data.canonical + 1e-3])
    dense = HairDynamics.from_checkpoints(c, f, groom=more, collider=data.collider)
    assert dense.step(s.pose(0)).shape == (more.shape[0], 12, 3)
    # projection: exact rest lengths, roots on the head, fewer points inside the body
    proj = HairDynamics.from_checkpoints(c, f, collider=data.collider, projection="output")
    pp = proj.run(s.motion())
    seg = np.linalg.norm(np.diff(pp, axis=2), axis=-1)
    np.testing.assert_allclose(seg, np.broadcast_to(proj.rest_len, seg.shape), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(pp[5][:, 0], s.pose(5).apply(data.canonical[:, 0]), atol=1e-5)
    inside = lambda x, t: float((data.collider.sdf(x[t].reshape(-1, 3), s.pose(t)) < 0).mean())  # noqa: E731
    assert np.mean([inside(pp, t) for t in range(len(s))]) <= np.mean([inside(out, t) for t in range(len(s))]) + 1e-9


def test_dynamics_bad_input(trained, data):
    c, f = trained["coarse"].checkpoint, trained["fine"].checkpoint
    dyn = HairDynamics.from_checkpoints(c, f, collider=data.collider)
    with pytest.raises(DynamicsError, match="HeadPose"):
        dyn.step(np.zeros(3))
    pose = HeadPose.identity()
    pose.translation = np.array([np.nan, 0, 0])
    with pytest.raises(DynamicsError, match="NaN"):
        dyn.step(pose)
    with pytest.raises(DynamicsError, match="12 vertices"):
        HairDynamics.from_checkpoints(c, f, groom=data.canonical[:, :8], collider=data.collider)
    assert HairDynamics.from_checkpoints(c, f, groom=data.canonical[:, :8], collider=data.collider, resample=True).canonical.shape[1] == 12
    with pytest.raises(DynamicsError, match="outside"):
        HairDynamics.from_checkpoints(c, f, groom=data.canonical + 5.0, collider=data.collider)
    with pytest.raises(CheckpointError, match="'fine' checkpoint"):
        HairDynamics.from_checkpoints(f, None, collider=data.collider)


def test_restore_lengths():
    x = np.array([[[0, 0, 0], [2, 0, 0], [2, 3, 0.0]]])
    y = restore_lengths(x, np.array([[1.0, 1.0]]))
    # follow-the-leader: each segment keeps its direction from the already moved parent vertex
    np.testing.assert_allclose(y, [[[0, 0, 0], [1, 0, 0], [1 + 1 / np.sqrt(10), 3 / np.sqrt(10), 0]]])


def test_resume_continues_the_same_run(tmp_path, data):
    cfg = tiny("coarse", steps=12, points_per_step=512, log_every=3, save_every=100)
    a = train_stage1("coarse", data, cfg, tmp_path / "a.pt", progress=False, seed=5)
    train_stage1("coarse", data, cfg, tmp_path / "b.pt", progress=False, seed=5, stop_after=7)  # "killed" at step 7
    assert load_checkpoint(tmp_path / "b.pt")["step"] == 7
    b = train_stage1("coarse", data, cfg, tmp_path / "b.pt", progress=False, seed=5)
    assert b.start_step == 7 and b.steps == 12
    sa, sb = load_checkpoint(a.checkpoint)["model"], load_checkpoint(b.checkpoint)["model"]
    for k in sa:
        assert torch.allclose(sa[k], sb[k], atol=1e-6), k
    la, lb = _log(a.log), _log(b.log)
    assert [r["step"] for r in la] == [r["step"] for r in lb] == [3, 6, 9, 12]
    hosts = load_checkpoint(b.checkpoint)["meta"]["hosts"]  # resumed on the same machine: one host record
    assert len(hosts) == 1 and hosts[0]["from_step"] == 0 and hosts[0]["torch"] == str(torch.__version__)
    assert la[-1]["loss"] == pytest.approx(lb[-1]["loss"], rel=1e-5)
    # a finished run is a no-op
    c = train_stage1("coarse", data, cfg, tmp_path / "b.pt", progress=False, seed=5)
    assert c.steps == 12 and c.start_step == 12
    # its step time still comes from the run's log, not from this call's zero steps
    assert c.log_seconds_per_step > 0
    assert c.log_seconds_per_step == pytest.approx(np.mean([r["step_s"] for r in lb]))


def test_checkpoint_errors(tmp_path, trained, data):
    c = trained["coarse"].checkpoint
    ck = torch.load(c, weights_only=True)  # loads without executing pickled code
    assert ck["format"] == "dgh-stage1" and ck["kind"] == "coarse" and "optimizer" in ck and ck["rng"]
    assert isinstance(build_model(load_checkpoint(c)), torch.nn.Module)
    with pytest.raises(CheckpointError, match="different model configuration"):
        train_stage1("coarse", trained["train"], preset("cpu", "coarse", steps=1), c, progress=False)
    other = synthetic_data(num_sequences=3, frames=10, num_strands=50, num_vertices=12, seed=9)
    with pytest.raises(CheckpointError, match="another groom"):
        train_stage1("coarse", other, tiny("coarse", steps=300), c, progress=False)
    with pytest.raises(CheckpointError, match="expected a 'fine'"):
        load_checkpoint(c, "fine")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt: not a checkpoint"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="no such"):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({"hello": 1}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a dgh"):
        load_checkpoint(tmp_path / "other.pt")


def test_geometry_dataset_reader_and_training(tmp_path):
    from dgh_avatar.data.geometry import preset_config, write_geometry_dataset
    from dgh_avatar.train.stage1 import load_geometry_data

    root = tmp_path / "gds"
    write_geometry_dataset(root, preset_config("toy", num_sequences=3, frames=6, num_strands=40, num_vertices=12,
                                               test_fraction=0.34), progress=False)
    train, test = load_geometry_data(root, "train"), load_geometry_data(root, "test")
    assert len(train.sequences) == 2 and len(test.sequences) == 1 and train.groom_hash == test.groom_hash
    np.testing.assert_allclose(train.sequences[0].positions[0], train.rigid(0, 0), atol=1e-5)  # starts settled, at rest
    r = train_stage1("coarse", train, tiny("coarse", steps=2, points_per_step=256), tmp_path / "c.pt", progress=False)
    assert r.steps == 2 and load_checkpoint(r.checkpoint)["meta"]["data"]["dataset_preset"] == "toy"
    with pytest.raises(DataError, match="no manifest"):
        load_geometry_data(tmp_path / "nothing", "train")


def test_data_errors(data):
    with pytest.raises(DataError, match="no sequences"):
        Stage1Data(data.canonical, [], data.collider)
    s = data.sequences[0]
    bad = type(s)(s.positions[:, :10], s.rotvecs, s.translations, s.pivot)
    with pytest.raises(DataError, match="another groom"):
        Stage1Data(data.canonical, [bad], data.collider)
    with pytest.raises(DataError, match="NaN"):
        type(s)(s.positions, np.full_like(s.rotvecs, np.nan), s.translations, s.pivot)


def test_evaluation_report(tmp_path, trained):
    from dgh_avatar.eval.deformation import Checkpoints, evaluate_deformation, write_reports

    d = trained["dir"]
    ck = Checkpoints(str(d / "coarse.pt"), str(d / "fine.pt"), str(d / "coarse.pt"), str(d / "fine_na.pt"))
    rep = evaluate_deformation({"straight": (trained["test"], ck)}, chamfer_every=8, max_sequences=1, progress=False)
    for m in ("rigid", "coarse", "full", "no_attention", "no_sdf", "xpbd", "full_projected"):
        assert set(rep["methods"][m]) >= {"l2", "chamfer", "flow", "penetration"}, m
    assert rep["methods"]["xpbd"]["l2"] == 0.0 and rep["methods"]["rigid"]["l2"] > 0
    assert "units" in rep and "full_l2_over_rigid" in rep["ratios"]
    paths = write_reports(rep, tmp_path, command="dgh eval deformation ...")
    md = Path(paths["markdown"]).read_text()
    assert "Table 2" in md and "Table 3" in md and "Ours w/o atten." in md
    assert json.loads(Path(paths["json"]).read_text())["methods"].keys() == rep["methods"].keys()
    assert Path(paths["plot"]).stat().st_size > 1000


def test_cli_train_and_eval(tmp_path):
    from dgh_avatar.cli import main

    out = tmp_path / "c.pt"
    rc = main(["train", "coarse", "--data", "synthetic", "--preset", "toy", "--steps", "3", "--points", "256",
               "--out", str(out), "--json", str(tmp_path / "c.json"), "--quiet", "--seed", "1"])
    assert rc == 0 and out.exists()
    info = json.loads((tmp_path / "c.json").read_text())
    assert info["steps"] == 3 and info["config"]["preset"] == "toy"
    rc = main(["train", "fine", "--data", "synthetic", "--preset", "toy", "--steps", "2", "--points", "256",
               "--coarse", str(out), "--out", str(tmp_path / "f.pt"), "--quiet", "--seed", "1"])
    assert rc == 0
    rc = main(["eval", "deformation", "--data", "synthetic", "--coarse", str(out), "--fine", str(tmp_path / "f.pt"),
               "--out", str(tmp_path / "res"), "--json", str(tmp_path / "e.json"), "--quiet", "--seed", "1",
               "--max-sequences", "1", "--max-frames", "4", "--chamfer-every", "2", "--threads", "1"])
    assert rc == 0
    rep = json.loads((tmp_path / "e.json").read_text())
    assert {"rigid", "coarse", "full", "xpbd"} <= set(rep["methods"])
    assert (tmp_path / "res" / "deformation.md").exists()
    # a mismatched resume is a clear error, not a traceback
    assert main(["train", "coarse", "--data", "synthetic", "--preset", "cpu", "--steps", "1", "--out", str(out), "--quiet",
                 "--seed", "1"]) == 2


def test_torchrun_ddp_two_processes_stay_in_sync(tmp_path):
    # PYTHONFAULTHANDLER: should a rank abort at exit (seen intermittently in full-suite runs, exit -6 after
    # the run finished), its stderr below shows the Python threads alive at that moment
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO), "PYTHONFAULTHANDLER": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "dgh_avatar.cli", "train", "coarse", "--data", "synthetic", "--preset", "toy", "--steps", "4",
           "--points", "512", "--out", str(tmp_path / "ddp.pt"), "--json", str(tmp_path / "ddp.json"), "--quiet"]
    r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    info = json.loads((tmp_path / "ddp.json").read_text())
    assert info["world_size"] == 2 and info["steps"] == 4
    assert info["replica_max_difference"] == 0.0
    ck = load_checkpoint(tmp_path / "ddp.pt")
    assert len(ck["rng"]) == 2 and ck["meta"]["world_size"] == 2


def test_rollout_chains_run_the_model_as_inference_does(trained):
    """A chain started at frame 0 holds exactly the states streaming inference produces (coarse at
    t = 0, the t = 1 case, then the recurrence), and restarts after ``length`` frames."""
    from dgh_avatar.train.stage1 import RolloutChains, VolumeMaker

    train = trained["train"]
    coarse = build_model(load_checkpoint(trained["coarse"].checkpoint))
    fine = build_model(load_checkpoint(trained["fine"].checkpoint))
    vm = VolumeMaker(fine.grid, train.collider, fine.cfg.volume.truncation_voxels)
    chains = RolloutChains(1, length=5, gt_start=0.0)  # always the inference start
    rng = np.random.default_rng(0)
    c = chains.take(0, train, vm, coarse, rng)
    i = c["seq"]
    s = train.sequences[i]
    dyn = HairDynamics.from_checkpoints(trained["coarse"].checkpoint, trained["fine"].checkpoint, collider=train.collider,
                                        projection="none")
    dyn.reset()
    ref = [dyn.step(s.pose(t)).reshape(-1, 3) for t in range(6)]
    assert c["t"] == 1 and c["t1"]
    np.testing.assert_allclose(c["p1"], ref[0], atol=1e-5)
    for t in range(1, 6):
        chains.advance(0, fine, coarse, vm, train)
        c = chains.chains[0]
        assert c["t"] == t + 1 and c["age"] == t and not c["t1"]
        np.testing.assert_allclose(c["p1"], ref[t], atol=1e-4)
        np.testing.assert_allclose(c["prev"], ref[t] - ref[t - 1], atol=1e-4)
    assert chains.take(0, train, vm, coarse, rng)["age"] == 0  # length reached: a new chain


def test_fine_training_with_rollout_chains_resumes_exactly(tmp_path, trained):
    train = trained["train"]
    cfg = tiny("fine", steps=6, points_per_step=512, log_every=2, save_every=100, rollout_probability=1.0,
                 rollout_length=4)
    kw = dict(progress=False, seed=3, coarse_checkpoint=trained["coarse"].checkpoint)
    a = train_stage1("fine", train, cfg, tmp_path / "a.pt", **kw)
    assert all(r["rollout_share"] == 1.0 for r in _log(a.log))
    train_stage1("fine", train, cfg, tmp_path / "b.pt", stop_after=4, **kw)  # "killed" mid-chain
    ck = load_checkpoint(tmp_path / "b.pt")
    # one slot (toy preset: one frame per step), used at every step: started at step 1, advanced 4 times
    assert [c["age"] for c in ck["train_state"]["rollout_chains"][0]] == [4]
    b = train_stage1("fine", train, cfg, tmp_path / "b.pt", **kw)
    assert b.start_step == 4
    sa, sb = load_checkpoint(a.checkpoint)["model"], load_checkpoint(b.checkpoint)["model"]
    for k in sa:
        assert torch.allclose(sa[k], sb[k], atol=1e-6), k


def test_init_from_another_flow_base_starts_at_constant_velocity(tmp_path, trained):
    train = trained["train"]
    src = trained["fine"].checkpoint  # flow_base "anchor"
    cfg = tiny("fine", steps=0, flow_base="previous")
    r = train_stage1("fine", train, cfg, tmp_path / "prev.pt", progress=False, init_from=src,
                     coarse_checkpoint=trained["coarse"].checkpoint)
    ck = load_checkpoint(r.checkpoint)
    assert ck["meta"]["initialised_from"]["path"] == str(src) and ck["step"] == 0
    a, b = load_checkpoint(src)["model"], ck["model"]
    assert all(torch.equal(a[k], b[k]) for k in a if k.startswith("e_hair."))  # the encoders come along
    model = build_model(ck)
    g = torch.Generator().manual_seed(0)
    R = model.resolution[0]
    vol = torch.rand(1, R, R, R, generator=g) * 0.05
    pts = torch.from_numpy(train.canonical.reshape(-1, 3)[:50].copy())[None]
    prev = torch.randn(1, 50, 3, generator=g) * 1e-3
    flow = model(vol, vol, vol, pts, torch.zeros(1, 6), prev, torch.randn(1, 50, 3, generator=g) * 1e-3)
    torch.testing.assert_close(flow, prev)  # D* = 0: the previous flow carried on
    other = synthetic_data(num_sequences=3, frames=10, num_strands=50, num_vertices=12, seed=9)
    with pytest.raises(CheckpointError, match="groom"):
        train_stage1("fine", other, tiny("fine", steps=0, anchor="none", flow_base="zero"),
                     tmp_path / "x.pt", progress=False, init_from=src)


def test_sigterm_saves_a_checkpoint_and_the_run_resumes(tmp_path, data):
    """A background run (which ignores SIGINT) stopped with SIGTERM keeps its steps."""
    import signal
    import time

    out = tmp_path / "c.pt"
    code = ("import sys, torch; torch.set_num_threads(1)\n"
            "from dgh_avatar.models.config import preset\n"
            "from dgh_avatar.train.stage1 import synthetic_data, train_stage1\n"
            "d = synthetic_data(num_sequences=3, frames=10, num_strands=60, num_vertices=12, seed=2)\n"
            f"train_stage1('coarse', d, preset('toy', 'coarse', **{TINY!r}, steps=100000, points_per_step=256, log_every=1,"
            " save_every=100000), sys.argv[1], progress=False)\n")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", code, str(out)], cwd=REPO, env=env)
    log = out.with_suffix(".metrics.jsonl")
    deadline = time.time() + 300
    while time.time() < deadline and not (log.exists() and len(log.read_text().splitlines()) >= 3):
        time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=120) != 0  # stopped, not finished
    step = load_checkpoint(out)["step"]
    assert step >= 3  # the steps done before the signal were saved (no save_every checkpoint was due)
    d = synthetic_data(num_sequences=3, frames=10, num_strands=60, num_vertices=12, seed=2)
    r = train_stage1("coarse", d, tiny("coarse", steps=step + 2, points_per_step=256, log_every=1,
                                         save_every=100000), out, progress=False)
    assert r.start_step == step and r.steps == step + 2


def test_coarse_history_fine_model_depends_on_the_last_three_poses_only(tmp_path, trained):
    train = trained["train"]
    cfg = tiny("fine", steps=5, history="coarse")
    r = train_stage1("fine", train, cfg, tmp_path / "h.pt", progress=False, coarse_checkpoint=trained["coarse"].checkpoint)
    dyn = HairDynamics.from_checkpoints(trained["coarse"].checkpoint, r.checkpoint, collider=train.collider, projection="none")
    a, b = train.sequences[0], train.sequences[1]
    poses_a = [a.pose(t) for t in range(6)]
    poses_b = [b.pose(t) for t in range(3)] + poses_a[3:]  # another past, the same last three poses
    def roll(d, poses):
        d.reset()
        return [d.step(q) for q in poses]

    out_a, out_b = roll(dyn, poses_a), roll(dyn, poses_b)
    np.testing.assert_allclose(out_a[5], out_b[5], atol=1e-5)
    assert np.abs(out_a[2] - out_b[2]).max() > 1e-3  # (the earlier frames do differ)
    own = HairDynamics.from_checkpoints(trained["coarse"].checkpoint, trained["fine"].checkpoint, collider=train.collider,
                                        projection="none")
    assert np.abs(roll(own, poses_a)[5] - roll(own, poses_b)[5]).max() > 1e-4  # the recurrence remembers
    with pytest.raises(ValueError, match="rollout"):
        preset("toy", "fine", history="coarse", rollout_probability=0.5)


def test_learning_rate_decay_schedule_and_a_continued_run_decaying_over_its_new_steps(tmp_path, data):
    from dgh_avatar.models.config import ConfigError
    from dgh_avatar.train.loop import exponential_lr

    assert [exponential_lr(1e-3, 0.1, s, 10, start=4) for s in (0, 3, 4)] == [1e-3, 1e-3, 1e-3]
    assert exponential_lr(1e-3, 0.1, 7, 10, start=4) == pytest.approx(1e-3 * 0.1 ** 0.5)
    assert exponential_lr(1e-3, 0.1, 10, 10, start=4) == pytest.approx(1e-4)
    assert exponential_lr(3e-3, 0.1, 250, 500) == pytest.approx(3e-3 * 0.1 ** 0.5)  # Stage II: from step 0
    cfg = preset("toy", "coarse")
    assert (cfg.lr_final_ratio, cfg.lr_decay_start) == (1.0, 0)  # default: constant, the paper's
    with pytest.raises(ConfigError, match="lr_final_ratio"):
        preset("toy", "coarse", lr_final_ratio=0.0)
    # a run trained at a constant rate, then continued with a decay over its new steps only
    base = tiny("coarse", steps=6, points_per_step=512, log_every=2, save_every=100, lr=1e-3)
    train_stage1("coarse", data, base, tmp_path / "c.pt", progress=False, seed=1)
    more = base.replace(steps=12, lr_final_ratio=0.01, lr_decay_start=6)
    train_stage1("coarse", data, more, tmp_path / "c.pt", progress=False, seed=1)
    rows = _log(tmp_path / "c.metrics.jsonl")
    assert [r["step"] for r in rows] == [2, 4, 6, 8, 10, 12]
    # each row records the rate of the last step it averages (steps are 0-based: row 8 ends with step 7):
    # 1e-3 x 0.01 ** ((step - 1 - 6) / 6)
    assert [r["lr"] for r in rows[:3]] == [1e-3] * 3
    for r in rows[3:]:
        assert r["lr"] == pytest.approx(1e-3 * 0.01 ** ((r["step"] - 7) / 6))
    assert load_checkpoint(tmp_path / "c.pt")["optimizer"]["param_groups"][0]["lr"] == pytest.approx(1e-3 * 0.01 ** (5 / 6))


def test_extra_data_adds_training_sequences_of_the_same_groom(tmp_path):
    """`--extra-data`: a second folder (``first_sequence``) adds training sequences; a continued
    run records which data each stretch of steps saw; other grooms and overlaps are refused."""
    from dgh_avatar.data.geometry import preset_config, write_geometry_dataset
    from dgh_avatar.cli import main
    from dgh_avatar.train.stage1 import load_geometry_data, merge_data

    kw = dict(num_strands=30, num_vertices=8, frames=6, voxel_size=0.012)
    a, b, other = tmp_path / "a", tmp_path / "b", tmp_path / "other"
    write_geometry_dataset(a, preset_config("toy", num_sequences=3, test_fraction=0.34, **kw), progress=False)
    write_geometry_dataset(b, preset_config("toy", num_sequences=2, first_sequence=3, test_fraction=0.0, **kw),
                           progress=False)
    write_geometry_dataset(other, preset_config("toy", num_sequences=2, style="short", **kw), progress=False)
    da, db = load_geometry_data(a, "train"), load_geometry_data(b, "train")
    merged = merge_data([da, db])
    assert [s.name for s in merged.sequences] == [s.name for s in da.sequences] + ["seq_00003", "seq_00004"]
    assert merged.groom_hash == da.groom_hash and merged.summary()["sequences"] == 4
    assert merged.extra["roots"] == [str(a), str(b)]
    with pytest.raises(DataError, match="another groom"):
        merge_data([da, load_geometry_data(other, "train")])
    with pytest.raises(DataError, match="overlap"):
        merge_data([da, da])

    out = tmp_path / "c.pt"
    common = ["train", "coarse", "--data", str(a), "--preset", "toy", "--points", "128", "--out", str(out), "--quiet"]
    assert main(common + ["--steps", "2"]) == 0
    assert load_checkpoint(out)["meta"]["data"]["sequences"] == 2
    assert main(common + ["--steps", "4", "--extra-data", str(b)]) == 0  # continue on more data
    meta = load_checkpoint(out)["meta"]
    assert meta["data"]["sequences"] == 4 and meta["data"]["roots"] == [str(a), str(b)]
    assert [(h["from_step"], h["data"]["sequences"]) for h in meta["data_history"]] == [(0, 2), (2, 4)]
    assert main(common + ["--steps", "5", "--extra-data", str(other)]) == 2  # another groom: a clear error


def test_init_from_keeps_the_source_grid_on_other_data(tmp_path, trained):
    from dgh_avatar.train.stage1 import data_grid

    train = trained["train"]
    fewer, _ = split_data(train, 2)  # the same groom, fewer sequences: a grid of its own would differ
    cfg = tiny("coarse", steps=0)
    assert data_grid(fewer, cfg.volume.resolution, cfg.volume.padding).to_dict() != build_model(
        load_checkpoint(trained["coarse"].checkpoint)).grid.to_dict()
    r = train_stage1("coarse", fewer, cfg, tmp_path / "c.pt", progress=False, init_from=trained["coarse"].checkpoint)
    assert build_model(load_checkpoint(r.checkpoint)).grid.to_dict() == build_model(
        load_checkpoint(trained["coarse"].checkpoint)).grid.to_dict()


def test_head_motion_features_known_answer():
    from dgh_avatar.models.fine import head_motion

    T, w = 6, 0.05  # a constant turn about the vertical axis and a constant drift along x
    rv = np.stack([[0.0, w * t, 0.0] for t in range(T)])
    tr = np.stack([[0.01 * t, 0.0, 0.0] for t in range(T)])
    m = head_motion(rv, tr, 4, 3).reshape(3, 2, 3)  # newest first: (k, [rotation, translation], xyz)
    np.testing.assert_allclose(m[:, 0], [[0, w, 0]] * 3, atol=1e-7)  # about the head's own vertical axis too
    c, s = np.cos(4 * w), np.sin(4 * w)  # the drift seen from the head at t = 4: R^T [0.01, 0, 0]
    np.testing.assert_allclose(m[:, 1], [[0.01 * c, 0, 0.01 * s]] * 3, atol=1e-7)
    start = head_motion(rv, tr, 1, 3).reshape(3, 2, 3)  # before frame 0 the head stood still
    np.testing.assert_allclose(start[0, 0], [0, w, 0], atol=1e-7)
    assert np.abs(start[1:]).max() == 0


def test_fine_model_with_head_motion_starts_from_its_source_and_trains_and_streams_as_it_trains(tmp_path, trained):
    from dgh_avatar.train.stage1 import RolloutChains, VolumeMaker

    train = trained["train"]
    s = train.sequences[0]
    src = trained["fine"].checkpoint
    cfg = tiny("fine", steps=0, motion_history=3)
    r = train_stage1("fine", train, cfg, tmp_path / "m0.pt", progress=False, init_from=src,
                     coarse_checkpoint=trained["coarse"].checkpoint)
    run = lambda f: HairDynamics.from_checkpoints(trained["coarse"].checkpoint, f, collider=train.collider,  # noqa: E731
                                                  projection="none").run(s.motion())
    np.testing.assert_allclose(run(r.checkpoint), run(src), atol=1e-6)  # the new inputs start at zero weight
    r = train_stage1("fine", train, cfg.replace(steps=30), tmp_path / "m.pt", progress=False, init_from=src,
                     coarse_checkpoint=trained["coarse"].checkpoint)
    ck = load_checkpoint(r.checkpoint)
    assert ck["config"]["motion_history"] == 3 and float(ck["model"]["motion_scale"]) > 0
    w0 = ck["model"]["mlp.layers.0.weight"]
    assert w0[:, -18:].abs().max() > 0  # the motion columns were trained
    # training's one-step path (rollout chains) and streaming inference see the same head motion
    coarse = build_model(load_checkpoint(trained["coarse"].checkpoint))
    fine = build_model(ck)
    vm = VolumeMaker(fine.grid, train.collider, fine.cfg.volume.truncation_voxels)
    chains = RolloutChains(1, length=8, gt_start=0.0)
    c = chains.take(0, train, vm, coarse, np.random.default_rng(0))
    seq = train.sequences[c["seq"]]
    dyn = HairDynamics.from_checkpoints(trained["coarse"].checkpoint, r.checkpoint, collider=train.collider, projection="none")
    dyn.reset()
    ref = [dyn.step(seq.pose(t)).reshape(-1, 3) for t in range(6)]
    for t in range(1, 6):
        chains.advance(0, fine, coarse, vm, train)
        np.testing.assert_allclose(chains.chains[0]["p1"], ref[t], atol=1e-4)
    with pytest.raises(ValueError, match="head motion"):
        fine.decode_points(*fine.encode(torch.zeros(1, *fine.resolution), torch.zeros(1, *fine.resolution),
                                        torch.zeros(1, *fine.resolution)),
                           torch.zeros(1, 4, 3), torch.zeros(1, 6), torch.zeros(1, 4, 3), torch.zeros(1, 4, 3))


def test_decoder_stage_freezes_the_encoders_caches_exact_features_and_improves_the_fit(tmp_path, trained):
    from dgh_avatar.train.stage1 import FeaturePool, VolumeMaker, coarse_predict

    train = trained["train"]
    src = load_checkpoint(trained["coarse"].checkpoint)
    model = build_model(src)
    vm = VolumeMaker(model.grid, train.collider, model.cfg.volume.truncation_voxels)
    pool = FeaturePool(model, train, vm, 6, seed=3)
    assert len(pool) == 6 and len(set(pool.frames)) == 6
    i, t = pool.frames[2]
    s = train.sequences[i]
    body = vm.body_sdf(s.pose(t))
    with torch.no_grad():
        live = model.encode(torch.from_numpy(vm.hair(train.rigid(i, t).reshape(-1, 3)))[None], torch.from_numpy(body)[None])[0]
    assert torch.allclose(pool.features[2].float(), live, atol=2e-3 * live.abs().max().item())  # float16 storage
    assert torch.allclose(pool.body[2].float(), torch.from_numpy(body), atol=1e-3)
    assert FeaturePool(model, train, vm, 6, seed=3).frames == pool.frames  # a resume rebuilds the same pool

    cfg = tiny("coarse", steps=120, feature_pool=40, frames_per_step=16, points_per_step=1024, log_every=10,
                 save_every=1000)
    r = train_stage1("coarse", train, cfg, tmp_path / "dec.pt", progress=False, init_from=trained["coarse"].checkpoint)
    new = load_checkpoint(r.checkpoint)["model"]
    for k, v in src["model"].items():
        if k.startswith(("e_hair.", "e_pose.")):
            assert torch.equal(new[k], v), k  # frozen
    assert any(not torch.equal(new[k], src["model"][k]) for k in new if k.startswith("mlp."))
    # the decoder stage continues from the jointly trained model and fits the training data better
    diag = train.bbox_diagonal()
    before, after = build_model(src), build_model(load_checkpoint(r.checkpoint))
    err = {"before": [], "after": []}
    for i, s in enumerate(train.sequences):
        for t in range(2, len(s), 4):
            rig = train.rigid(i, t).reshape(-1, 3)
            bv = vm.body_sdf(s.pose(t))
            for name, m in (("before", before), ("after", after)):
                err[name].append(l2_error(coarse_predict(m, vm, rig, bv, s.pose(t)), s.positions[t].reshape(-1, 3), diag))
    assert np.mean(err["after"]) < 0.97 * np.mean(err["before"])
    # killed and resumed: the same run (the pool comes from its own random stream)
    train_stage1("coarse", train, cfg.replace(steps=20), tmp_path / "a.pt", progress=False, seed=4,
                 init_from=trained["coarse"].checkpoint)
    train_stage1("coarse", train, cfg.replace(steps=20), tmp_path / "b.pt", progress=False, seed=4, stop_after=9,
                 init_from=trained["coarse"].checkpoint)
    train_stage1("coarse", train, cfg.replace(steps=20), tmp_path / "b.pt", progress=False, seed=4)
    sa, sb = load_checkpoint(tmp_path / "a.pt")["model"], load_checkpoint(tmp_path / "b.pt")["model"]
    for k in sa:
        assert torch.allclose(sa[k], sb[k], atol=1e-6), k


def test_head_frame_points_invert_the_head_pose():
    from dgh_avatar.models.coarse import CoarseModel
    from dgh_avatar.models.mlp import pose_vector
    from dgh_avatar.volume import Grid

    cfg = preset("toy", "coarse", pe_head_frame=True)
    pivot = (0.02, 1.45, -0.01)
    m = CoarseModel(cfg, Grid(np.array([-0.4, 1.1, -0.4]), np.array([0.4, 1.9, 0.4]), (32,) * 3), 0.01, pivot)
    rng = np.random.default_rng(0)
    can = rng.normal(size=(2, 40, 3)) * 0.1 + [0.0, 1.6, 0.0]
    poses = [HeadPose.from_euler(0.5, -0.3, 0.2, degrees=False, pivot=pivot, translation=(0.01, 0.02, -0.03)),
             HeadPose.from_euler(-1.1, 0.4, 0.0, degrees=False, pivot=pivot)]
    rigid = np.stack([p.apply(c) for p, c in zip(poses, can)])
    pv = torch.stack([pose_vector(p.rotvec, p.translation) for p in poses]).double()
    back = m.head_frame_points(torch.from_numpy(rigid), pv)
    np.testing.assert_allclose(back.numpy(), can, atol=1e-6)  # float32 pose vector
    # another pivot given at inference (an avatar whose neck sits elsewhere) is used instead
    other = HeadPose.from_euler(0.3, 0.2, 0.1, degrees=False, pivot=(0.0, 1.3, 0.05))
    got = m.head_frame_points(torch.from_numpy(other.apply(can[0]))[None], pose_vector(other.rotvec, other.translation)[None].double(),
                              torch.tensor(other.pivot))
    np.testing.assert_allclose(got[0].numpy(), can[0], atol=1e-6)


def test_coarse_model_with_head_frame_input_starts_from_its_source_and_trains(tmp_path, trained):
    train = trained["train"]
    s = train.sequences[0]
    src = trained["coarse"].checkpoint
    cfg = tiny("coarse", steps=0, pe_head_frame=True)
    r = train_stage1("coarse", train, cfg, tmp_path / "h0.pt", progress=False, init_from=src)
    run = lambda c: HairDynamics.from_checkpoints(c, collider=train.collider, projection="none").run(s.motion())  # noqa: E731
    np.testing.assert_allclose(run(r.checkpoint), run(src), atol=1e-6)  # the new inputs start at zero weight
    ck = load_checkpoint(r.checkpoint)
    np.testing.assert_allclose(build_model(ck).head_pivot.numpy(), s.pivot)  # from the meta
    with pytest.raises(CheckpointError, match="head pivot"):
        build_model({**ck, "meta": {k: v for k, v in ck["meta"].items() if k != "pivot"}})
    r = train_stage1("coarse", train, cfg.replace(steps=20), tmp_path / "h.pt", progress=False, init_from=src)
    ck = load_checkpoint(r.checkpoint)
    assert ck["config"]["pe_head_frame"] is True
    pe = ck["model"]["mlp.layers.0.weight"].shape[1] - build_model(load_checkpoint(src)).mlp.in_dim
    assert pe == 3 + 2 * 3 * cfg.pe_freqs and ck["model"]["mlp.layers.0.weight"][:, -pe:].abs().max() > 0
    # a checkpoint with the input does not load under a config without it, and the reverse
    with pytest.raises(CheckpointError, match="pe_head_frame"):
        train_stage1("coarse", train, tiny("coarse", steps=25), tmp_path / "h.pt", progress=False)
    with pytest.raises(CheckpointError, match="do not fit"):
        train_stage1("coarse", train, tiny("coarse", steps=0), tmp_path / "back.pt", progress=False,
                     init_from=r.checkpoint)


def test_a_dataset_with_two_head_pivots_is_refused(data):
    from dgh_avatar.train.stage1 import Sequence

    s = data.sequences[0]
    moved = Sequence(s.positions, s.rotvecs, s.translations, s.pivot + [0.0, 0.01, 0.0], s.fps, "moved")
    with pytest.raises(DataError, match="one head pivot"):
        Stage1Data(data.canonical, [s, moved], data.collider)


def test_cli_trains_and_evaluates_a_coarse_model_with_the_head_frame_input(tmp_path):
    from dgh_avatar.cli import main

    out = tmp_path / "hf.pt"
    assert main(["train", "coarse", "--data", "synthetic", "--preset", "toy", "--steps", "2", "--points", "256",
                 "--pe-head-frame", "--out", str(out), "--json", str(tmp_path / "hf.json"), "--quiet", "--seed", "1"]) == 0
    assert json.loads((tmp_path / "hf.json").read_text())["config"]["pe_head_frame"] is True
    assert main(["eval", "deformation", "--data", "synthetic", "--coarse", str(out), "--out", str(tmp_path / "res"),
                 "--json", str(tmp_path / "e.json"), "--quiet", "--seed", "1", "--max-sequences", "1",
                 "--max-frames", "4", "--chamfer-every", "2", "--threads", "1"]) == 0
    rep = json.loads((tmp_path / "e.json").read_text())
    assert np.isfinite(rep["methods"]["coarse"]["l2"])


def test_coarse_model_with_head_motion_starts_from_its_source_and_training_sees_what_inference_sees(tmp_path, trained):
    from dgh_avatar.train.stage1 import RolloutChains, VolumeMaker, coarse_predict, motion_input

    train = trained["train"]
    s = train.sequences[0]
    src = trained["coarse"].checkpoint
    cfg = tiny("coarse", steps=0, motion_history=3)
    r0 = train_stage1("coarse", train, cfg, tmp_path / "m0.pt", progress=False, init_from=src)
    run = lambda c, f=None: HairDynamics.from_checkpoints(c, f, collider=train.collider, projection="none").run(s.motion())  # noqa: E731
    np.testing.assert_allclose(run(r0.checkpoint), run(src), atol=1e-6)  # the new inputs start at zero weight
    r = train_stage1("coarse", train, cfg.replace(steps=20), tmp_path / "m.pt", progress=False, init_from=src)
    ck = load_checkpoint(r.checkpoint)
    assert ck["config"]["motion_history"] == 3 and float(ck["model"]["motion_scale"]) > 0
    assert ck["model"]["mlp.layers.0.weight"][:, -18:].abs().max() > 0  # the motion columns were trained
    coarse = build_model(ck)
    # streaming inference (coarse only) gives what training's coarse_predict gives with the sequence's head motion
    vm = VolumeMaker(coarse.grid, train.collider, coarse.cfg.volume.truncation_voxels)
    streamed = run(r.checkpoint)
    for t in (0, 1, 4, 9):
        pose = s.pose(t)
        p = coarse_predict(coarse, vm, train.rigid(0, t).reshape(-1, 3), vm.body_sdf(pose), pose, motion=motion_input(coarse.cfg, s, t))
        np.testing.assert_allclose(streamed[t].reshape(-1, 3), p, atol=1e-5)
    # the motion matters: the same pose after another head motion gives another shape
    assert np.abs(coarse_predict(coarse, vm, train.rigid(0, 9).reshape(-1, 3), vm.body_sdf(s.pose(9)), s.pose(9),
                                 motion=np.zeros(18, np.float32)) - streamed[9].reshape(-1, 3)).max() > 1e-6
    with pytest.raises(ValueError, match="head motion of the last 3 frames"):
        coarse_predict(coarse, vm, train.rigid(0, 1).reshape(-1, 3), vm.body_sdf(s.pose(1)), s.pose(1))
    # a fine model anchored on it: its training chains see the coarse model's motion input as streaming does
    fr = train_stage1("fine", train, tiny("fine", steps=0), tmp_path / "f.pt", progress=False,
                      init_from=trained["fine"].checkpoint, coarse_checkpoint=r.checkpoint)
    fine = build_model(load_checkpoint(fr.checkpoint))
    chains = RolloutChains(1, length=8, gt_start=0.0)
    c = chains.take(0, train, vm, coarse, np.random.default_rng(0))
    seq = train.sequences[c["seq"]]
    dyn = HairDynamics.from_checkpoints(r.checkpoint, fr.checkpoint, collider=train.collider, projection="none")
    dyn.reset()
    ref = [dyn.step(seq.pose(t)).reshape(-1, 3) for t in range(6)]
    np.testing.assert_allclose(c["p1"], ref[0], atol=1e-5)
    for t in range(1, 6):
        chains.advance(0, fine, coarse, vm, train)
        np.testing.assert_allclose(chains.chains[0]["p1"], ref[t], atol=1e-4)
    # the decoder stage gives M the pooled frames' head motion
    dec = tiny("coarse", steps=6, motion_history=3, feature_pool=8, frames_per_step=4, points_per_step=512,
                 log_every=2, save_every=1000)
    rd = train_stage1("coarse", train, dec, tmp_path / "dec.pt", progress=False, init_from=r.checkpoint)
    dk = load_checkpoint(rd.checkpoint)["model"]
    assert not torch.equal(dk["mlp.layers.0.weight"][:, -18:], ck["model"]["mlp.layers.0.weight"][:, -18:])
    # E(H^-1 p) would land before the motion columns: refused, not silently misplaced
    with pytest.raises(CheckpointError, match="head-frame input"):
        train_stage1("coarse", train, cfg.replace(pe_head_frame=True), tmp_path / "hm.pt", progress=False,
                     init_from=r.checkpoint)


def test_cli_trains_a_coarse_model_with_head_motion(tmp_path):
    from dgh_avatar.cli import main

    out = tmp_path / "hm.pt"
    assert main(["train", "coarse", "--data", "synthetic", "--preset", "toy", "--steps", "2", "--points", "256",
                 "--motion-history", "4", "--out", str(out), "--json", str(tmp_path / "hm.json"), "--quiet", "--seed", "1"]) == 0
    assert json.loads((tmp_path / "hm.json").read_text())["config"]["motion_history"] == 4
    assert main(["train", "coarse", "--data", "synthetic", "--preset", "toy", "--steps", "2", "--points", "256",
                 "--motion-history", "-1", "--out", str(tmp_path / "bad.pt"), "--quiet"]) == 2


def test_removing_a_fine_models_attention_keeps_everything_else_and_it_can_continue(tmp_path, trained):
    from dgh_avatar.train.checkpoint import without_attention

    train = trained["train"]
    s = train.sequences[0]
    src = trained["fine"].checkpoint
    dst = without_attention(src, tmp_path / "noatt.pt")
    ck = load_checkpoint(dst)
    assert ck["config"]["use_attention"] is False and not any(k.startswith("attention.") for k in ck["model"])
    assert ck["step"] == load_checkpoint(src)["step"] and ck["meta"]["attention_removed_from"]["path"] == str(src)
    # the same function as the source with the attention's residual output at zero
    parent = load_checkpoint(src)
    zeroed = {k: (torch.zeros_like(v) if k.startswith("attention.out.") else v) for k, v in parent["model"].items()}
    torch.save({**parent, "model": zeroed}, tmp_path / "zeroed.pt")
    run = lambda f: HairDynamics.from_checkpoints(trained["coarse"].checkpoint, f, collider=train.collider,  # noqa: E731
                                                  projection="none").run(s.motion())
    np.testing.assert_allclose(run(dst), run(tmp_path / "zeroed.pt"), atol=1e-6)
    assert np.abs(run(dst) - run(src)).max() > 0  # the attention did contribute
    # it continues as a no-attention run (resumed: the step goes on)
    cfg = tiny("fine", steps=ck["step"] + 5, use_attention=False)
    r = train_stage1("fine", train, cfg, dst, progress=False, coarse_checkpoint=trained["coarse"].checkpoint)
    assert load_checkpoint(r.checkpoint)["step"] == ck["step"] + 5
    with pytest.raises(CheckpointError, match="no attention"):
        without_attention(dst, tmp_path / "again.pt")


def test_a_fine_model_without_its_correction_returns_its_anchor_and_can_continue(tmp_path, trained):
    from dgh_avatar.train.checkpoint import without_correction

    train = trained["train"]
    s = train.sequences[0]
    src = trained["fine"].checkpoint
    parent = load_checkpoint(src)
    assert parent["config"]["flow_base"] == "anchor" and parent["config"]["anchor"] == "coarse"
    dst = without_correction(src, tmp_path / "zero.pt")
    ck = load_checkpoint(dst)
    assert not ck["model"]["mlp.last.weight"].any() and ck["meta"]["correction_zeroed_from"]["step"] == parent["step"]
    run = lambda f: HairDynamics.from_checkpoints(trained["coarse"].checkpoint, f, collider=train.collider,  # noqa: E731
                                                  projection="none").run(s.motion())
    out, full, expected = run(dst), run(src), run(None)  # every frame is the coarse model's prediction
    np.testing.assert_allclose(out, expected, atol=1e-5)
    assert np.abs(full - expected).max() > 1e-4  # the source did correct its anchor
    cfg = tiny("fine", steps=ck["step"] + 5)  # it resumes, and the correction starts to learn
    r = train_stage1("fine", train, cfg, dst, progress=False, coarse_checkpoint=trained["coarse"].checkpoint)
    assert load_checkpoint(r.checkpoint)["model"]["mlp.last.weight"].abs().max() > 0
    bad = {**parent, "config": {**parent["config"], "flow_base": "zero"}}
    torch.save(bad, tmp_path / "zero_base.pt")
    with pytest.raises(CheckpointError, match="flow_base"):
        without_correction(tmp_path / "zero_base.pt", tmp_path / "again.pt")


def test_a_run_stopped_by_sigterm_saves_between_steps_and_resumes_bitwise(tmp_path):
    """`kill` (SIGTERM) mid-run: the step in flight finishes, the checkpoint is saved, the command
    exits 130 with one line; rerunning it ends with the weights of an uninterrupted run. The killed
    run is a process of its own; the uninterrupted run and the rerun are the same command in this one."""
    import signal
    import time

    from dgh_avatar.cli import main

    steps = 60
    args = ["train", "coarse", "--data", "synthetic", "--preset", "toy", "--steps", str(steps), "--points", "256",
            "--seed", "3", "--threads", "1", "--quiet"]
    assert main(args + ["--out", str(tmp_path / "ref.pt")]) == 0
    out = tmp_path / "run.pt"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "dgh_avatar.cli", *args, "--out", str(out)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = out.with_suffix(".metrics.jsonl")
    t0 = time.time()
    while not (log.exists() and log.read_text().strip()) and time.time() - t0 < 300:  # a first log row (10 steps) done
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    stopped = load_checkpoint(out)["step"]
    assert 0 < stopped < steps and f"dgh train coarse: stopped at step {stopped}; {out} saved" in err
    assert "Traceback" not in err
    assert main(args + ["--out", str(out)]) == 0
    a, b = load_checkpoint(tmp_path / "ref.pt"), load_checkpoint(out)
    assert b["step"] == steps
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k


@pytest.mark.parametrize("case", ["empty", "text", "truncated", "object"])
def test_unreadable_checkpoint_files_give_one_line_naming_the_file(tmp_path, trained, case):
    from dgh_avatar.train.appearance import AppearanceCheckpointError, load_appearance_checkpoint

    good = Path(trained["coarse"].checkpoint).read_bytes()
    p = tmp_path / f"{case}.pt"
    if case == "empty":
        p.write_bytes(b"")
    elif case == "text":
        p.write_text("garbage\n")
    elif case == "truncated":
        p.write_bytes(good[: len(good) // 2])
    else:  # a torch file holding a class instance: weights-only loading refuses it
        torch.save({"model": Path("x")}, p)
    expected = {"empty": "empty file", "text": "not a torch zip file", "truncated": "not a torch zip file",
                "object": "holds a pathlib.PosixPath object"}[case]
    for load, err in ((load_checkpoint, CheckpointError), (load_appearance_checkpoint, AppearanceCheckpointError)):
        with pytest.raises(err) as ei:
            load(p)
        msg = str(ei.value)
        assert msg.startswith(str(p)) and expected in msg and "\n" not in msg, msg


def test_eval_of_one_frame_reports_flow_as_not_measured(trained):
    from dgh_avatar.eval.deformation import Checkpoints, evaluate_deformation, markdown_report

    ck = Checkpoints(coarse=trained["coarse"].checkpoint, fine=trained["fine"].checkpoint)
    rep = evaluate_deformation({"g": (trained["test"], ck)}, max_sequences=1, max_frames=1, progress=False)
    for m in ("rigid", "coarse", "full"):
        assert rep["methods"][m]["flow"] is None and rep["methods"][m]["l2"] is not None  # flow needs 2 frames
    assert "full_flow_over_rigid" not in rep["ratios"]  # (frame 0 is the settled groom: rigid l2 is 0 too)
    assert "n/a" in markdown_report(rep)
