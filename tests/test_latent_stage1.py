"""The latent Stage I model (quasi-static coarse + recurrent fine stage in a per-groom basis): training,
files, resume, and the SDK's streaming path (FastHairDynamics) against the model's own rollout."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dgh_avatar.dynamics import DynamicsError
from dgh_avatar.fast import FastHairDynamics, load_fast_checkpoint
from dgh_avatar.metrics import l2_error
from dgh_avatar.models.latent import LatentDynamics
from dgh_avatar.train.latent import LatentTrainConfig, fit_latent, save_latent_checkpoint
from dgh_avatar.train.stage1_data import split_data, synthetic_data

CFG = LatentTrainConfig(rank=16, hidden=32, steps=120, lr=1e-3, batch=6, save_every=40)


@pytest.fixture(scope="module")
def spring():
    # damped-spring hair: lags the head, overshoots and settles (synthetic_data's "spring" dynamics)
    data = synthetic_data(num_sequences=40, frames=50, num_strands=60, num_vertices=8, seed=3)
    return split_data(data, 4)


@pytest.fixture(scope="module")
def fitted(spring):
    train, test = spring
    model, report = fit_latent(train, CFG, test=test, log=lambda s: None)
    return model, report


def test_fine_stage_learns_the_dynamics(spring, fitted):
    train, test = spring
    model, rep = fitted
    # the basis holds the data (rank 16 of 60 x 8 x 3 coordinates)
    assert rep["explained_variance"] > 0.99
    # held out: the recurrent fine stage explains part of what the current pose alone cannot (lag and
    # swing; measured 1.08 vs 1.32 mm RMS)
    assert rep["test_rms_full_m"] < 0.9 * rep["test_rms_coarse_m"], rep
    # rollout training improves on the teacher-forced closed form, on the training rollouts
    assert rep["train_rms_full_m"] < rep["train_rms_closed_form_m"], rep


def test_streaming_path_matches_the_model(spring, fitted, tmp_path):
    train, test = spring
    model, _ = fitted
    path = tmp_path / "latent.pt"
    save_latent_checkpoint(path, model, {"note": "test"})
    assert load_fast_checkpoint(path)["meta"]["note"] == "test"
    seq = test.sequences[0]
    diag = test.bbox_diagonal()
    results = {}
    for fine in (False, True):
        dyn = FastHairDynamics.from_checkpoint(path, collider=test.collider, projection="none", use_fine=fine)
        assert (dyn.fine is not None) == fine
        results[fine] = dyn.run(seq.motion())
        # by hand: coefficients -> head-frame displacement -> world, frame by frame
        m = LatentDynamics.from_state(torch.load(path, weights_only=True)["state"])
        from dgh_avatar.models.fine import head_motion

        for t in (0, 7, len(seq) - 1):
            m.reset()
            for j in range(t + 1):
                c = m.step(seq.rotvecs[j], seq.translations[j], head_motion(seq.rotvecs, seq.translations, j, 3), fine=fine)
            pose = seq.pose(t)
            want = pose.apply(test.canonical) + (m.displacement(c).numpy().reshape(-1, 3) @ pose.rotation.T).reshape(test.canonical.shape)
            np.testing.assert_allclose(results[fine][t], want, atol=2e-5)
    # the full model is closer to the simulated sequence than the quasi-static one
    assert l2_error(results[True], seq.positions, diag) < l2_error(results[False], seq.positions, diag)
    # a reset starts from rest again: the same run twice gives the same frames
    dyn.reset()
    np.testing.assert_allclose(dyn.run(seq.motion()), results[True], atol=1e-6)


def test_resume_continues_bitwise(spring, tmp_path):
    train, _ = spring
    res = tmp_path / "r.pt"
    full, _ = fit_latent(train, CFG, log=lambda s: None)

    class Stop(Exception):
        pass

    def stop_at(step, info):
        if step == 80:
            raise Stop

    with pytest.raises(Stop):
        fit_latent(train, CFG, resume=res, on_step=stop_at, log=lambda s: None)
    assert torch.load(res, weights_only=True)["step"] == 80
    resumed, _ = fit_latent(train, CFG, resume=res, log=lambda s: None)
    for k, v in full.flow.state_dict().items():
        assert torch.equal(v, resumed.flow.state_dict()[k]), k
    # another configuration is refused, not silently mixed
    with pytest.raises(ValueError, match="another configuration"):
        fit_latent(train, LatentTrainConfig(rank=8, steps=10), resume=res, log=lambda s: None)


def test_bad_files(tmp_path, fitted):
    model, _ = fitted
    bad = tmp_path / "bad.pt"
    st = model.state()
    st["basis"] = st["basis"][:, :-3]
    torch.save({"format": "dgh-stage1-latent/1", "state": st, "meta": {}}, bad)
    with pytest.raises(DynamicsError, match="bad.pt"):
        FastHairDynamics.from_checkpoint(bad)
    trunc = tmp_path / "trunc.pt"
    save_latent_checkpoint(trunc, model, {})
    trunc.write_bytes(trunc.read_bytes()[:1000])
    with pytest.raises(DynamicsError, match="trunc.pt"):
        FastHairDynamics.from_checkpoint(trunc)


def test_compact_copy_moves_its_guides_as_the_full_model(spring, fitted, tmp_path):
    # a smaller file: every 2nd strand as a guide, the basis in float16; the kept guides move as before
    train, test = spring
    model, _ = fitted
    rows = np.arange(0, model.num_guides, 2)
    path = tmp_path / "small.pt"
    save_latent_checkpoint(path, model.guide_subset(rows), {}, half_basis=True)
    seq = test.sequences[1]
    full = FastHairDynamics(model, collider=test.collider, projection="none").run(seq.motion())
    small = FastHairDynamics.from_checkpoint(path, groom=test.canonical, collider=test.collider, projection="none")
    assert small.model.num_guides == len(rows)
    out = small.run(seq.motion())
    scale = np.abs(full[:, rows] - np.stack([seq.pose(t).apply(test.canonical[rows]) for t in range(len(seq))])).max()
    assert np.abs(out[:, rows] - full[:, rows]).max() <= 2e-3 * scale + 1e-6
    # the other strands follow their guides: near the full model, far nearer than rigid hair
    diag = test.bbox_diagonal()
    assert l2_error(out, full, diag) < 0.5 * l2_error(np.stack([seq.pose(t).apply(test.canonical) for t in range(len(seq))]), full, diag)
    # the basis is stored in float16, read back as float32
    assert torch.load(path, weights_only=True)["state"]["basis"].dtype == torch.float16
    assert small.model.basis.dtype == torch.float32


def test_given_basis_skips_the_pca(spring, fitted):
    train, _ = spring
    model, _ = fitted
    cfg = LatentTrainConfig(rank=16, hidden=0, steps=5, batch=4)
    lin, rep = fit_latent(train, cfg, basis=(model.mean.numpy(), model.basis.numpy()), log=lambda s: None)
    assert torch.equal(lin.basis, model.basis)
    with pytest.raises(ValueError, match="expected"):
        fit_latent(train, LatentTrainConfig(rank=8, steps=1), basis=(model.mean.numpy(), model.basis.numpy()), log=lambda s: None)


def test_one_state_ablation_ignores_the_older_state(spring, fitted, tmp_path):
    # the paper's "w/o attention" row: the flow sees the hair at t-1 only; its file keeps that
    train, _ = spring
    model, _ = fitted
    cfg = LatentTrainConfig(rank=16, hidden=8, steps=3, batch=4, states=1)
    one, _ = fit_latent(train, cfg, basis=(model.mean.numpy(), model.basis.numpy()), log=lambda s: None)
    assert one.flow.states == 1 and one.flow.linear.in_features == 2 * 16 + 18
    g = torch.Generator().manual_seed(0)
    e1, e2a, e2b, q0, q1, q2a, q2b = (torch.randn(3, 16, generator=g) for _ in range(7))
    k = torch.randn(3, 18, generator=g)
    with torch.no_grad():
        np.testing.assert_array_equal(one.flow(e1, e2a, q0, q1, q2a, k).numpy(), one.flow(e1, e2b, q0, q1, q2b, k).numpy())
        # the two-state model does look at t-2
        assert not torch.equal(model.flow(e1, e2a, q0, q1, q2a, k), model.flow(e1, e2b, q0, q1, q2b, k))
    path = tmp_path / "one.pt"
    save_latent_checkpoint(path, one, {})
    back = LatentDynamics.from_state(torch.load(path, weights_only=True)["state"])
    assert back.flow.states == 1
    with torch.no_grad():
        np.testing.assert_array_equal(back.flow(e1, e2a, q0, q1, q2a, k).numpy(), one.flow(e1, e2a, q0, q1, q2a, k).numpy())
    with pytest.raises(ValueError, match="states"):
        from dgh_avatar.models.latent import LatentFlow

        LatentFlow(16, 0, states=3)
