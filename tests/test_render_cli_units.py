"""``dgh render`` / ``dgh view`` on scenes in other units: same images, and blank ones said out loud."""
from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from dgh_avatar.adapters.ply import write_ply
from dgh_avatar.cli import main
from test_render_units import scene


@pytest.fixture(scope="module")
def plys(tmp_path_factory):
    d = tmp_path_factory.mktemp("units")
    paths = {}
    for s in (1.0, 1000.0, 0.001):
        paths[s] = d / f"scene_{s:g}.ply"
        write_ply(paths[s], scene(s, n=600))
    return paths


def png(path) -> np.ndarray:
    return np.asarray(Image.open(path)).astype(int)


@pytest.mark.parametrize("backend", ["cpu", "gl"])
def test_render_gives_the_same_image_in_any_units(plys, tmp_path, backend, capsys):
    if backend == "gl":
        try:
            from dgh_avatar.viewer.gl import create_headless_context

            create_headless_context().release()
        except Exception as e:
            pytest.skip(f"headless EGL context could not be created ({type(e).__name__}: {e})")
    out = {}
    for s, p in plys.items():
        out[s] = tmp_path / f"{s:g}.png"
        assert main(["render", str(p), "--out", str(out[s]), "--resolution", "64", "56", "--backend", backend]) == 0
    assert "warning" not in capsys.readouterr().err
    ref = png(out[1.0])
    assert (np.abs(ref - 255).max(-1) > 40).mean() > 0.1  # a real image on the white background
    for s in (1000.0, 0.001):
        assert np.abs(png(out[s]) - ref).max() <= 1, s  # uint8 rounding of float32 differences only


def test_render_warns_in_one_line_when_the_image_is_blank(plys, tmp_path, capsys):
    j = tmp_path / "r.json"
    # the planes of before (near 0.01, far 100) on a scene 1000 units across
    assert main(["render", str(plys[1000.0]), "--out", str(tmp_path / "k.png"), "--resolution", "48",
                 "--near", "0.01", "--far", "100", "--json", str(j)]) == 0
    progress = (" ...", ": done (", ": will write ")  # the stage and size lines every writing command prints
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if not any(p in ln for p in progress)]
    assert len(err) == 1 and err[0].startswith("dgh render: warning: 1 of 1 image(s) came out empty"), err
    assert "600 beyond far=100" in err[0] and "--near/--far" in err[0]
    res = json.loads(j.read_text())
    assert res["empty_images"] == [0] and "culled by the clip planes" in res["empty_reason"]
    assert png(tmp_path / "k.png").min() == 255  # the blank image is still written
    # a far plane that keeps the scene renders it
    assert main(["render", str(plys[1000.0]), "--out", str(tmp_path / "k2.png"), "--resolution", "48",
                 "--far", "1e5"]) == 0
    assert "warning" not in capsys.readouterr().err and png(tmp_path / "k2.png").min() < 200
    # near >= far is a usage error
    assert main(["render", str(plys[1.0]), "--out", str(tmp_path / "x.png"), "--near", "2", "--far", "1"]) == 2
    assert "--near (2) must be smaller than --far (1)" in capsys.readouterr().err


def test_view_headless_in_other_units_and_its_empty_warning(plys, tmp_path, capsys):
    try:
        from dgh_avatar.viewer.gl import create_headless_context

        create_headless_context().release()
    except Exception as e:
        pytest.skip(f"headless EGL context could not be created ({type(e).__name__}: {e})")
    for s in (1.0, 0.001):
        assert main(["view", str(plys[s]), "--headless", "--size", "64x48", "--screenshot",
                     str(tmp_path / f"v{s:g}.png")]) == 0
    assert "warning" not in capsys.readouterr().err
    # colour mode draws the overlay; the scenes agree pixel for pixel, text included
    assert np.abs(png(tmp_path / "v0.001.png") - png(tmp_path / "v1.png")).max() <= 1
    j = tmp_path / "v.json"
    assert main(["view", str(plys[0.001]), "--headless", "--size", "64x48", "--near", "1", "--far", "2",
                 "--frames", "1", "--json", str(j)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dgh view: warning: nothing visible: all 600 Gaussians are culled"), err
    assert "600 nearer than near=1" in json.loads(j.read_text())["notice"]
