"""Stage II training, checkpoints, inference API and evaluation on a tiny appearance dataset."""
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from dgh_avatar.appearance import HairAppearance
from dgh_avatar.data.appearance import AppearanceDataset, preset_config, write_appearance_dataset
from dgh_avatar.metrics import psnr
from dgh_avatar.models.appearance import appearance_preset
from dgh_avatar.train.appearance import (AppearanceCheckpointError, build_from_checkpoint, export_appearance,
                                         load_appearance_checkpoint, render_output, train_appearance)


def swinging_strands(T, S=40, V=8, seed=0, phase=0.0):
    rng = np.random.default_rng(seed)
    ang = rng.uniform(0, 2 * np.pi, S)
    roots = np.stack([0.06 * np.cos(ang), 1.7 + 0.01 * rng.standard_normal(S), 0.06 * np.sin(ang)], -1)
    s = np.linspace(0, 0.2, V)[None, :, None]
    frames = []
    for t in range(T):
        sw = 0.3 * math.sin(phase + 1.3 * t)
        bend = np.stack([np.sin(sw + 2.0 * s[..., 0]), -np.cos(sw + 2.0 * s[..., 0]), 0 * s[..., 0]], -1)  # curved
        frames.append(roots[:, None, :] + np.cumsum(bend * (0.2 / (V - 1)), 1) - bend[:, :1] * (0.2 / (V - 1)))
    return np.asarray(frames, np.float32)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("app") / "ds"
    cfg = preset_config("toy", resolution=32, train_frames=3, test_frames=2, supersample=1, ring_views=4,
                        random_views=2, body_mode="none", render={"shadow_grid": 16, "shadow_map": 32})
    colors = np.random.default_rng(0).uniform(0.2, 0.6, (40, 3)).astype(np.float32)
    write_appearance_dataset(root, swinging_strands(3), swinging_strands(2, phase=0.7), colors=colors, config=cfg,
                             progress=False)
    return root


def cfg_for(method="full", steps=40, **kw):
    return appearance_preset("toy", method, steps=steps, log_every=5, save_every=10, sample_every=20, **kw)


def mean_psnr(model, ds):
    bg = torch.tensor(ds.config.background)
    vals = []
    with torch.no_grad():
        for s in ds:
            img = render_output(model(s.points, s.camera.position), s.camera, bg).rgb.clamp(0, 1)
            vals.append(psnr(img.numpy(), s.image))
    return float(np.mean(vals))


def test_training_lowers_the_loss_and_beats_the_untrained_model(data, tmp_path):
    out = tmp_path / "full.pt"
    res = train_appearance(data, cfg_for(steps=40), out, progress=False, message=None)
    rows = [json.loads(x) for x in (tmp_path / "full.metrics.jsonl").read_text().splitlines()]
    assert "LPIPS" in rows[0]["note"]
    losses = [r["loss"] for r in rows if "loss" in r]
    assert losses[-1] < losses[0]
    ds = AppearanceDataset(data, "train")
    trained, _ = build_from_checkpoint(load_appearance_checkpoint(out))
    torch.manual_seed(0)
    fresh = type(trained)(trained.cfg, trained.grid, init_color=load_appearance_checkpoint(out)["meta"]["init_color"])
    assert mean_psnr(trained, ds) > mean_psnr(fresh, ds) + 0.5
    assert list((tmp_path / "full_samples").glob("step_*.png"))  # sample renders written during training
    assert res.steps == 40 and res.seconds_per_step > 0


def test_resume_after_interruption_continues_the_same_run(data, tmp_path):
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    train_appearance(data, cfg_for(steps=12), a, progress=False, message=None)
    first = train_appearance(data, cfg_for(steps=12), b, progress=False, stop_after=7, message=None)
    assert first.steps == 7 and load_appearance_checkpoint(b)["step"] == 7
    second = train_appearance(data, cfg_for(steps=12), b, progress=False, message=None)
    assert second.start_step == 7 and second.steps == 12
    ma, mb = load_appearance_checkpoint(a)["model"], load_appearance_checkpoint(b)["model"]
    for k in ma:
        assert torch.allclose(ma[k], mb[k], atol=1e-5), k
    la = [json.loads(x)["step"] for x in (tmp_path / "a.metrics.jsonl").read_text().splitlines()]
    lb = [json.loads(x)["step"] for x in (tmp_path / "b.metrics.jsonl").read_text().splitlines()]
    assert la == lb
    hosts = load_appearance_checkpoint(b)["meta"]["hosts"]  # resumed on the same machine: one host record
    assert len(hosts) == 1 and hosts[0]["from_step"] == 0 and hosts[0]["torch"] == str(torch.__version__)
    with pytest.raises(AppearanceCheckpointError, match="different appearance configuration"):
        train_appearance(data, cfg_for("no_blend", steps=12), b, progress=False, message=None)


def test_checkpoint_round_trip_inference_api_and_errors(data, tmp_path):
    out = tmp_path / "m.pt"
    train_appearance(data, cfg_for(steps=5), out, progress=False, message=None)
    small = export_appearance(out, tmp_path / "ship.pt", record={"how": "test"})
    ck = load_appearance_checkpoint(small)
    assert ck["optimizer"] is None and ck["meta"]["record"] == {"how": "test"}
    app = HairAppearance.from_checkpoint(small)
    assert app.meta["num_vertices"] == 8 and app.meta["preset"] == "toy" and "groom_hash" in app.meta
    ds = AppearanceDataset(data, "test")
    s = ds[0]
    cloud = app.gaussians(s.points, view_origin=s.camera.position)
    model, _ = build_from_checkpoint(load_appearance_checkpoint(out))
    with torch.no_grad():
        ref = model(s.points, s.camera.position)
    assert torch.allclose(cloud.sh, ref.sh, atol=1e-6) and torch.allclose(cloud.opacities(), ref.opacities, atol=1e-5)
    assert cloud.sh_degree == 3 and set(cloud.extras) == {"strand", "segment"} and len(cloud) == 40 * 7
    other = swinging_strands(1, S=13, seed=4)[0]  # another strand count (numpy input)
    c2 = app.gaussians(other)
    assert len(c2) == 13 * 7 and c2.extras["strand"].max() == 12 and len(c2.nonfinite_rows()) == 0
    with pytest.raises(ValueError, match="vertices"):
        app.gaussians(swinging_strands(1, V=6)[0])
    bad = other.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        app.gaussians(bad)
    with pytest.raises(ValueError, match=r"\[S>=1, V>=2, 3\]"):
        app.gaussians(other[0])
    junk = tmp_path / "junk.pt"
    torch.save({"format": "dgh-stage1"}, junk)
    with pytest.raises(AppearanceCheckpointError, match="not a dgh appearance checkpoint"):
        HairAppearance.from_checkpoint(junk)
    with pytest.raises(AppearanceCheckpointError, match="no such"):
        HairAppearance.from_checkpoint(tmp_path / "missing.pt")


def test_eval_writes_tables_json_and_strip_via_cli(data, tmp_path):
    from dgh_avatar.cli import main

    cks = {}
    for m in ("full", "gs3d", "haircut"):
        cks[m] = tmp_path / f"{m}.pt"
        assert main(["train", "appearance", "--data", str(data), "--method", m, "--preset", "toy", "--steps", "6",
                     "--out", str(cks[m]), "--quiet"]) == 0
    rc = main(["eval", "appearance", "--data", str(data), "--full", str(cks["full"]), "--gs3d", str(cks["gs3d"]),
               "--haircut", str(cks["haircut"]), "--out", str(tmp_path / "res"), "--json", str(tmp_path / "r.json"), "--quiet"])
    assert rc == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    for m in ("full", "gs3d", "haircut"):
        v = rep["methods"][m]
        assert set(v) == {"psnr", "ssim", "lpips", "psnr_mask"} and v["psnr"] > 5 and 0 < v["ssim"] <= 1
        assert v["lpips"] is None or v["lpips"] >= 0
    assert list(rep["grooms"]) == [Path(data).resolve().name]  # without --name: the dataset folder's name
    assert rep["grooms"][Path(data).resolve().name]["images"] == 2
    md = (tmp_path / "res" / "appearance.md").read_text()
    assert "Table 1" in md and "Table 3" in md
    from PIL import Image

    strip = np.asarray(Image.open(tmp_path / "res" / "appearance_strip.png"))
    assert strip.shape[0] == (14 + 2) + (32 + 2) and strip.shape[1] == 4 * 32 + 3 * 2


def test_root_input_model_trains_and_takes_roots_from_the_pose(data, tmp_path):
    from dgh_avatar.motion import HeadPose

    out = tmp_path / "r.pt"
    res = train_appearance(data, cfg_for(steps=6, pe_root=3), out, progress=False, message=None)
    assert res.steps == 6
    app = HairAppearance.from_checkpoint(out)
    assert app.needs_roots and app.cfg.pe_root == 3
    ds = AppearanceDataset(data, "test")
    s = ds[1]
    np.testing.assert_allclose(ds.roots, swinging_strands(1)[0][:, 0], atol=0)  # no poses: frame 0's roots
    with pytest.raises(ValueError, match="pass pose="):
        app.gaussians(s.points, view_origin=s.camera.position)
    model, _ = build_from_checkpoint(load_appearance_checkpoint(out))
    with torch.no_grad():
        ref = model(s.points, s.camera.position, roots=ds.roots)
    by_roots = app.gaussians(s.points, view_origin=s.camera.position, roots=ds.roots)
    by_pose = app.gaussians(s.points, view_origin=s.camera.position, pose=HeadPose.identity())
    assert torch.allclose(by_roots.sh, ref.sh, atol=1e-6) and torch.allclose(by_pose.sh, ref.sh, atol=1e-6)


def test_a_continued_run_can_decay_its_learning_rate_over_its_new_steps(data, tmp_path):
    """``lr_decay_start``: a run continued from step 10 to 20 with the decay starting at 10 restarts
    at the full rate and decays to lr_final_ratio of it at its last step (a second cycle)."""
    from dgh_avatar.train.loop import exponential_lr

    out = tmp_path / "c.pt"
    train_appearance(data, cfg_for(steps=10).replace(log_every=1), out, progress=False, message=None)
    cfg = cfg_for(steps=20, lr_decay_start=10).replace(log_every=1)
    train_appearance(data, cfg, out, progress=False, message=None)
    rows = {r["step"]: r["lr"] for r in map(json.loads, (tmp_path / "c.metrics.jsonl").read_text().splitlines())
            if "lr" in r}
    lr0, ratio = cfg.lr, cfg.lr_final_ratio
    # a row of step k logs the rate of its last step, k - 1
    assert rows[10] == pytest.approx(exponential_lr(lr0, ratio, 9, 10))  # first cycle ends near lr0 * ratio
    assert rows[11] == pytest.approx(lr0)  # restart
    assert rows[20] == pytest.approx(exponential_lr(lr0, ratio, 19, 20, 10))
    assert rows[20] < rows[15] < rows[11]
    with pytest.raises(Exception, match="lr_decay_start"):
        cfg_for(lr_decay_start=-1)
