"""The resolution study (affordance.resolution) and the --resolution-scale setting."""

from __future__ import annotations

import json

import numpy as np
import pytest

from affordance import resolution as study
from scenes.config import RESOLUTION_SCALE_RANGE, get_scene, pile_settings_problem


def _record(scale, seed, garments, tries):
    """A pile record: garments as (index, resting_on_it), tries as (garment, success)."""
    return {"scale": scale, "pile_seed": seed, "particles": 100, "crossings": 0,
            "build_s": 1.0,
            "garments": [{"index": g, "category": "tshirt", "visible_points": 10,
                          "resting_on_it": n} for g, n in garments],
            "retrievals": [{"garment": g, "target": g, "success": ok,
                            "reason": "success" if ok else "target_touched_floor",
                            "wall_s": 2.0, "sim_s": 4.0} for g, ok in tries]}


def test_summary_separates_covered_garments_and_compares_with_the_finest_scale():
    fine = _record(1.0, 0, [(0, 0), (1, 1)], [(0, True), (0, True), (1, False), (1, True)])
    # At the coarse scale garment 1 is no longer covered and garment 0 fails.
    coarse = _record(2.0, 0, [(0, 0), (1, 0)], [(0, False), (0, False), (1, False), (1, False)])
    failed = {"scale": 2.0, "pile_seed": 1, "error": "no acceptable pile", "build_s": 3.0}
    rows = study.summarize([coarse, failed, fine])
    assert [r["scale"] for r in rows] == [1.0, 2.0]
    f, c = rows
    assert f["success"] == pytest.approx(0.75)
    assert f["success_uncovered"] == pytest.approx(1.0)
    assert f["success_covered"] == pytest.approx(0.5)
    assert f["covered_share"] == pytest.approx(0.5)
    assert f["mixed_garments"] == pytest.approx(0.5)  # garment 1: one success, one failure
    assert f["agree_covered_vs_finest"] is None  # the finest scale is the reference
    assert (c["piles"], c["piles_failed"]) == (1, 1)
    assert c["success_covered"] is None and c["success_uncovered"] == 0.0
    assert c["agree_covered_vs_finest"] == pytest.approx(0.5)  # garment 1 changed
    # Majorities: garment 0 success -> failure; garment 1 a tie (counts as success) -> failure.
    assert c["agree_outcome_vs_finest"] == pytest.approx(0.0)
    assert c["reasons"] == {"target_touched_floor": 4}
    assert c["comparable_piles"] == 1
    md = study.summary_markdown(study.StudyConfig(scene="sofa", out="x"), rows)
    assert "| 2 | 1 (+1 failed) |" in md and "| 1 | 0.50 / 0.00 |" in md
    # A pile redrawn into other garments at one scale is not compared garment by garment.
    other = _record(2.0, 0, [(0, 0), (1, 0)], [(0, False), (1, False)])
    other["garments"][1]["category"] = "scarf"
    row = study.summarize([fine, other])[1]
    assert row["comparable_piles"] == 0 and row["agree_covered_vs_finest"] is None
    assert row["success"] == 0.0  # still counted in the scale's own figures


@pytest.mark.parametrize("settings, message", [
    (dict(scales=(0.1,)), "--scales must be numbers in"),
    (dict(scales=(2.0, 2.0)), "repeats a scale"),
    (dict(scales=(float("nan"),)), "--scales must be numbers in"),
    (dict(piles=0), ">= 1"),
    (dict(scene="kitchen"), "unknown scene 'kitchen'"),
    (dict(garments=99), "--garments must be in"),
])
def test_bad_study_settings_are_refused(settings, message):
    with pytest.raises(study.StudyError, match=message):
        study.StudyConfig(**{"scene": "sofa", "out": "x", **settings})


def test_cli_refuses_bad_input_in_one_line_before_any_work(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(study, "run_study", lambda *a, **k: pytest.fail("work started"))
    assert study.main(["sofa", "--scales", "0.1", "--out", str(tmp_path)]) == 2
    assert study.main(["sofa", "--out", str(tmp_path / "f"), "--piles", "0"]) == 2
    other = tmp_path / "other"
    cfg = study.StudyConfig(scene="washer", out=str(other))
    study._save_records(other / study.RECORDS, cfg, [])
    assert study.main(["sofa", "--out", str(other)]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 3 and "a study with other settings" in err[2], err


def test_an_interrupted_study_resumes_without_redoing_or_losing_a_pile(tmp_path, monkeypatch):
    calls = []

    def fake_pile(config, scale, seed, *, on_retrieval=None):
        if len(calls) == 2 and not monkeypatch_state["resumed"]:
            raise KeyboardInterrupt
        calls.append((scale, seed))
        on_retrieval()
        return _record(scale, seed, [(0, 0)], [(0, scale < 2)])

    monkeypatch_state = {"resumed": False}
    monkeypatch.setattr(study, "study_pile", fake_pile)
    monkeypatch.setattr("taichi_garment.ensure_init", lambda *a, **k: None)
    cfg = study.StudyConfig(scene="sofa", out=str(tmp_path), scales=(2.0, 1.0), piles=2)
    with pytest.raises(KeyboardInterrupt):
        study.run_study(cfg, progress=False)
    saved = json.loads((tmp_path / study.RECORDS).read_text())["records"]
    assert [(r["scale"], r["pile_seed"]) for r in saved] == [(1.0, 0), (1.0, 1)]
    monkeypatch_state["resumed"] = True
    rows = study.run_study(cfg, progress=False)
    assert calls == [(1.0, 0), (1.0, 1), (2.0, 0), (2.0, 1)]  # nothing twice
    assert [(r["scale"], r["piles"], r["success"]) for r in rows] == [(1.0, 2, 1.0),
                                                                      (2.0, 2, 0.0)]
    assert (tmp_path / "summary.md").is_file()
    assert json.loads((tmp_path / "summary.json").read_text()) == rows


def test_resolution_scale_coarsens_every_category_and_is_checked():
    from scenes.pile import choose_garments

    cfg = get_scene("sofa")
    fine = choose_garments(cfg, np.random.default_rng(3), 2, None)
    coarse = choose_garments(cfg.replace(resolution_scale=2.0), np.random.default_rng(3), 2, None)
    assert [m.name for m in fine] == [m.name for m in coarse]  # same seed, same garments
    for a, b in zip(fine, coarse):
        assert b.resolution == pytest.approx(2 * a.resolution)
        assert len(b.vertices) < 0.45 * len(a.vertices)
    lo, hi = RESOLUTION_SCALE_RANGE
    with pytest.raises(ValueError, match="resolution_scale"):
        cfg.replace(resolution_scale=hi * 2)
    assert pile_settings_problem(resolution_scale=2.0) is None
    assert "not both" in pile_settings_problem(resolution=0.02, resolution_scale=2.0)
    assert "--resolution-scale must be in" in pile_settings_problem(resolution_scale=float("nan"))
    assert "--garments must be in" in pile_settings_problem(garments=0)


def test_resolution_scale_reaches_the_env_and_the_collector(ti_cpu):
    from affordance.collect import CollectConfig, CollectError, _parser, config_from_args
    from scenes.env import GarmentPileEnv

    env = GarmentPileEnv("basket", resolution_scale=2.0)
    assert env.config.resolution_scale == 2.0
    with pytest.raises(ValueError, match="not both"):
        GarmentPileEnv("basket", resolution=0.02, resolution_scale=2.0)
    args = _parser().parse_args(["sofa", "--out", "o", "--piles", "1",
                                 "--resolution-scale", "2.5"])
    cfg = config_from_args(args)
    assert cfg.resolution_scale == 2.5 and cfg.sample_settings()["resolution_scale"] == 2.5
    assert "resolution_scale" not in CollectConfig(scene="sofa", out="o", piles=1).sample_settings()
    with pytest.raises(CollectError, match="not both"):
        CollectConfig(scene="sofa", out="o", piles=1, resolution=0.02, resolution_scale=2.0)


def test_resolution_and_its_scale_are_one_or_the_other_on_every_cli(capsys):
    from affordance.collect import _parser

    with pytest.raises(SystemExit) as stop:
        _parser().parse_args(["sofa", "--out", "o", "--piles", "1", "--resolution", "0.03",
                              "--resolution-scale", "2"])
    assert stop.value.code == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "not allowed with argument" in err[0], err
