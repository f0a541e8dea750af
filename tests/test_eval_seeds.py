"""dgh_avatar.eval.seeds: Stage II reports of several training seeds gathered into one table."""
import json

import pytest

from dgh_avatar.eval.seeds import SeedTableError, seed_markdown, seed_table


def _report(path, data, methods, groom="ponytail"):
    grooms = {groom: {"data": str(data), "images": 2,
                      "methods": {m: {"psnr": p, "ssim": s, "lpips": None, "psnr_mask": p - 10.0} for m, (p, s) in methods.items()}}}
    path.write_text(json.dumps({"grooms": grooms, "methods": {}}))
    return path


def _dataset(tmp_path, name, fingerprint):
    d = tmp_path / name
    d.mkdir()
    (d / "manifest.json").write_text(json.dumps({"fingerprint": fingerprint}))
    return d


def test_means_spreads_and_gaps_over_seeds_match_a_hand_computation(tmp_path):
    data = _dataset(tmp_path, "data", "abc")
    runs = [(0, _report(tmp_path / "r0.json", data, {"full": (30.0, 0.95), "no_blend": (30.5, 0.94), "gs3d": (26.0, 0.9)})),
            (1, _report(tmp_path / "r1.json", data, {"full": (31.0, 0.96), "no_blend": (30.5, 0.95)})),
            (2, _report(tmp_path / "r2.json", data, {"full": (32.0, 0.97)}))]
    t = seed_table(runs)["ponytail"]
    full = t["summary"]["full"]["psnr"]
    assert full["n"] == 3 and full["mean"] == pytest.approx(31.0) and full["sd"] == pytest.approx(1.0)
    assert (full["min"], full["max"]) == (30.0, 32.0)
    assert t["summary"]["full"]["ssim"]["mean"] == pytest.approx(0.96)
    assert t["summary"]["full"]["psnr_mask"]["mean"] == pytest.approx(21.0)
    assert t["summary"]["no_blend"]["psnr"]["sd"] == pytest.approx(0.0)
    assert t["summary"]["gs3d"]["psnr"]["sd"] is None  # one seed: no spread
    gap = t["gaps"]["full_minus_no_blend_psnr"]  # seeds 0 and 1 evaluated both; seed 2 only full
    assert gap["per_seed"] == {"0": pytest.approx(-0.5), "1": pytest.approx(0.5)}
    assert gap["n"] == 2 and gap["mean"] == pytest.approx(0.0) and gap["sd"] == pytest.approx(2 ** 0.5 / 2)
    assert gap["positive_in"] == 1
    assert "no_blend_minus_no_tangent_blend_psnr" not in t["gaps"]  # no seed evaluated no_tangent_blend
    assert t["data"]["2"]["fingerprint"] == "abc"
    md = seed_markdown(seed_table(runs), "cmd")
    assert "| full | 0, 1, 2 | 31.00 ± 1.00 | 0.9600 ± 0.0100 | 21.00 ± 1.00 | 30.00, 31.00, 32.00 |" in md
    assert "| full - no_blend | 0, 1 | +0.00 ± 0.71 | -0.50, +0.50 | 1 of 2 |" in md


def test_refuses_other_datasets_duplicate_seeds_missing_and_broken_reports(tmp_path):
    a, b = _dataset(tmp_path, "a", "fp-a"), _dataset(tmp_path, "b", "fp-b")
    r0 = _report(tmp_path / "r0.json", a, {"full": (30.0, 0.95)})
    r1 = _report(tmp_path / "r1.json", b, {"full": (31.0, 0.96)})
    with pytest.raises(SeedTableError, match="another dataset"):
        seed_table([(0, r0), (1, r1)])
    with pytest.raises(SeedTableError, match="seed 0 of ponytail/full is given twice"):
        seed_table([(0, r0), (0, r0)])
    with pytest.raises(SeedTableError, match="no such evaluation report"):
        seed_table([(0, tmp_path / "missing.json")])
    bad = tmp_path / "bad.json"
    bad.write_text("{ not json")
    with pytest.raises(SeedTableError, match="bad.json: not a JSON report"):
        seed_table([(0, bad)])
    no_ssim = tmp_path / "no_ssim.json"
    no_ssim.write_text(json.dumps({"grooms": {"g": {"data": str(a), "methods": {"full": {"psnr": 30.0}}}}}))
    with pytest.raises(SeedTableError, match="g/full lacks ssim, psnr_mask"):
        seed_table([(0, no_ssim)])
    with pytest.raises(SeedTableError, match="no groom to report"):
        seed_table([(0, r0)], grooms=["straight"])
