"""Appearance dataset: camera rig, layout, resumable writes, the reader, the CLI subcommand."""
import argparse
import json
import math

import numpy as np
import pytest
import torch

from dgh_avatar.data.appearance import (AppearanceConfig, AppearanceDataset, AppearanceDatasetError,
                                        add_appearance_parser, hair_frame_bounds, preset_config, rig_cameras,
                                        orbit_cameras, write_appearance_dataset)
from dgh_avatar.render.strands import sphere_mesh


def moving_strands(T=3, S=40, V=8, seed=0, phase=0.0):
    """Strands hanging from a small cap, swinging sideways over the frames: [T, S, V, 3]."""
    rng = np.random.default_rng(seed)
    ang = rng.uniform(0, 2 * np.pi, S)
    roots = np.stack([0.08 * np.cos(ang), 1.7 + 0.01 * rng.standard_normal(S), 0.08 * np.sin(ang)], -1)
    frames = []
    for t in range(T):
        swing = 0.3 * math.sin(phase + 1.3 * t)
        d = np.array([math.sin(swing), -math.cos(swing), 0.0])
        s = np.linspace(0, 0.25, V)[None, :, None]
        frames.append(roots[:, None, :] + s * d)
    return np.asarray(frames, np.float32)


def small_config(**kw):
    base = dict(resolution=24, train_frames=2, test_frames=2, supersample=1,
                render={"shadow_grid": 16, "shadow_map": 32})  # small images: keep the shadow passes small too
    base.update(kw)
    return preset_config("toy", **base)


def test_rig_has_12_ring_and_12_upper_hemisphere_cameras_looking_at_the_centre():
    cfg = AppearanceConfig(resolution=32)
    centre = np.array([0.0, 1.6, 0.1])
    cams, kinds = rig_cameras(centre, 1.2, cfg)
    assert len(cams) == 24 and kinds.count("ring") == 12 and kinds.count("random") == 12
    az = []
    for c, k in zip(cams, kinds):
        pos = c.position.double().numpy()
        rel = pos - centre
        assert np.linalg.norm(rel) == pytest.approx(1.2, rel=1e-5)
        el = math.degrees(math.asin(rel[1] / np.linalg.norm(rel)))
        if k == "ring":
            assert el == pytest.approx(0.0, abs=1e-4)
            az.append(math.degrees(math.atan2(rel[0], rel[2])) % 360)
        else:
            assert 5.0 - 1e-6 <= el <= 80.0 + 1e-6
        uv, z = c.project(torch.tensor(centre[None], dtype=torch.float32))
        assert torch.allclose(uv, torch.tensor([[16.0, 16.0]]), atol=1e-3) and z.item() > 0
    assert np.allclose(np.diff(sorted(az)), 30.0, atol=1e-3)
    again, _ = rig_cameras(centre, 1.2, cfg)
    assert all(torch.equal(a.viewmat, b.viewmat) for a, b in zip(cams, again))  # seeded


def test_test_orbit_rises_from_0_to_45_degrees():
    cfg = AppearanceConfig(resolution=32)
    centre = np.zeros(3)
    cams = orbit_cameras(centre, 2.0, 10, cfg)
    el = [math.degrees(math.asin(c[0].position[1].item() / 2.0)) for c in cams]
    assert el[0] == pytest.approx(0.0, abs=1e-4) and el[-1] == pytest.approx(45.0, abs=1e-3)
    assert np.all(np.diff(el) > 0)
    az = [math.degrees(math.atan2(c[0].position[0].item(), c[0].position[2].item())) % 360 for c in cams]
    assert len(set(np.round(az, 3))) == 10  # a horizontal arc: every frame from a new azimuth


def test_write_and_read_back(tmp_path):
    train, test = moving_strands(3), moving_strands(2, phase=1.0)
    body = sphere_mesh((0.0, 1.62, 0.0), 0.07, rings=8, segments=12)
    cfg = small_config()
    mpath = write_appearance_dataset(tmp_path / "ds", train, test, body=body, config=cfg, progress=False,
                                     info={"groom": "hand-made"})
    man = json.loads(mpath.read_text())
    assert man["complete"] and man["format"] == "dgh-appearance/1" and man["body"]
    assert man["splits"]["train"]["images"] == 2 * 24 and man["splits"]["test"]["images"] == 2
    assert man["splits"]["train"]["source_frames"] == [0, 2]  # evenly subsampled
    ds = AppearanceDataset(tmp_path / "ds", "train")
    assert len(ds) == 48 and ds.num_views == 24 and ds.kinds.count("ring") == 12
    s = ds[25]
    assert s.frame == 1 and s.view == 1
    assert s.image.shape == (24, 24, 3) and s.mask.shape == (24, 24) and s.body_mask.shape == (24, 24)
    assert s.image.dtype == np.float32 and 0 <= s.image.min() and s.image.max() <= 1
    assert np.array_equal(s.points, train[2])
    assert torch.equal(s.camera.viewmat, ds.camera(1, 1).viewmat)
    assert all(ds.sample(f, v).mask.max() > 0 for f in range(2) for v in (0, 6, 12, 20))  # the hair is in view
    centre, radius = hair_frame_bounds(np.concatenate([train[[0, 2]], test]))
    uv, _ = s.camera.project(torch.tensor(centre[None], dtype=torch.float32))
    assert torch.allclose(uv, torch.tensor([[12.0, 12.0]]), atol=1e-3)
    te = AppearanceDataset(tmp_path / "ds", "test")
    assert len(te) == 2 and te.per_frame_cameras
    assert not torch.equal(te.camera(0, 0).viewmat, te.camera(1, 0).viewmat)
    with pytest.raises(IndexError):
        ds[48]


def test_resume_renders_only_what_is_missing(tmp_path):
    train, test = moving_strands(2), moving_strands(2, phase=2.0)
    cfg = small_config(body_mode="none")
    root = tmp_path / "ds"
    write_appearance_dataset(root, train, test, config=cfg, progress=False)
    rgb = sorted((root / "train" / "rgb").glob("*.png"))
    keep = rgb[5]
    mtime = keep.stat().st_mtime_ns
    for p in rgb[:3]:
        p.unlink()
    (root / "test" / "mask" / "f00001_v00.png").unlink()
    man = json.loads(write_appearance_dataset(root, train, test, config=cfg, progress=False).read_text())
    assert man["rendered_this_run"] == 4 and man["complete"]
    assert keep.stat().st_mtime_ns == mtime
    assert len(list((root / "train" / "rgb").glob("*.png"))) == 48
    assert not any(p.name.endswith(".tmp.png") for p in (root / "train" / "rgb").iterdir())  # atomic writes
    # other inputs into the same folder: refused, unless overwriting
    with pytest.raises(AppearanceDatasetError, match="other inputs"):
        write_appearance_dataset(root, train * 1.01, test, config=cfg, progress=False)
    man = json.loads(write_appearance_dataset(root, train * 1.01, test, config=cfg, progress=False,
                                              overwrite=True).read_text())
    assert man["rendered_this_run"] == 50


def test_reader_refuses_an_incomplete_dataset(tmp_path):
    train, test = moving_strands(1), moving_strands(1, phase=2.0)
    root = tmp_path / "ds"
    write_appearance_dataset(root, train, test, config=small_config(body_mode="none"), progress=False)
    man = json.loads((root / "manifest.json").read_text())
    man["complete"] = False
    (root / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(AppearanceDatasetError, match="incomplete"):
        AppearanceDataset(root)
    assert len(AppearanceDataset(root, require_complete=False)) == 24
    with pytest.raises(AppearanceDatasetError, match="manifest"):
        AppearanceDataset(tmp_path / "nothing")


def test_bad_inputs():
    with pytest.raises(AppearanceDatasetError, match="T, S, V"):
        write_appearance_dataset("/tmp/never", np.zeros((3, 4, 3)), np.zeros((1, 4, 2, 3)), progress=False)
    with pytest.raises(AppearanceDatasetError, match="differ"):
        write_appearance_dataset("/tmp/never", moving_strands(1, S=5), moving_strands(1, S=6), progress=False)
    with pytest.raises(AppearanceDatasetError, match="preset"):
        preset_config("huge")


def test_cli_from_sequence_files(tmp_path):
    from dgh_avatar.motion import random_motion

    def save(path, pts, seed):
        m = random_motion(len(pts), seed=seed)
        np.savez(path, positions=pts, rotvecs=m.rotvecs, translations=m.translations, pivot=m.pivot, fps=30.0)

    save(tmp_path / "train.npz", moving_strands(2), 0)
    save(tmp_path / "test.npz", moving_strands(2, phase=1.5), 1)
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    ds = sub.add_parser("dataset").add_subparsers(dest="sub")
    add_appearance_parser(ds)
    args = parser.parse_args(["dataset", "appearance", "--out", str(tmp_path / "out"), "--preset", "toy",
                              "--sequence", str(tmp_path / "train.npz"), "--test-sequence", str(tmp_path / "test.npz"),
                              "--resolution", "16", "--frames", "1", "--test-frames", "1", "--supersample", "1",
                              "--body-mode", "none", "--json", str(tmp_path / "r.json")])
    assert args.func(args) == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["train_images"] == 24 and rep["test_images"] == 1 and rep["resolution"] == 16
    d = AppearanceDataset(tmp_path / "out", "train")
    assert d.motion() is not None and len(d.motion()) == 1


def test_cli_from_a_geometry_dataset(tmp_path):
    from dgh_avatar.data import geometry
    cfg = geometry.preset_config("toy", num_strands=30, num_vertices=6, num_sequences=3, frames=4, test_fraction=0.34)
    geometry.write_geometry_dataset(tmp_path / "geo", cfg, workers=1, progress=False)
    parser = argparse.ArgumentParser()
    ds = parser.add_subparsers(dest="command").add_parser("dataset").add_subparsers(dest="sub")
    add_appearance_parser(ds)
    args = parser.parse_args(["dataset", "appearance", "--out", str(tmp_path / "app"), "--preset", "toy",
                              "--geometry", str(tmp_path / "geo"), "--resolution", "16", "--frames", "2",
                              "--test-frames", "2", "--supersample", "1"])
    assert args.func(args) == 0
    d = AppearanceDataset(tmp_path / "app")
    assert len(d) == 48 and d.manifest["body"]  # the body the hair was simulated against
    assert d.manifest["info"]["geometry_dataset"] == str(tmp_path / "geo")
    te = AppearanceDataset(tmp_path / "app", "test")
    assert te.motion() is not None and len(te.motion()) == 2
    # canonical strand roots (the appearance model's strand identity): posed roots moved back by the
    # frame's head pose are the groom's rest roots, in both splits
    rest = geometry.GeometryDataset(tmp_path / "geo").groom().points[:, 0]
    moved = max(np.abs(s.points[:, :, 0] - rest).max() for s in (d, te))
    assert moved > 1e-3  # the roots do move with the head
    np.testing.assert_allclose(d.roots, rest, atol=1e-5)
    np.testing.assert_allclose(te.roots, rest, atol=1e-5)
