"""benchmarks/pile_difficulty.py: its summary and its refusals (no pile is built here)."""

import importlib.util
import json
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def difficulty():
    spec = importlib.util.spec_from_file_location(
        "pile_difficulty", ROOT / "benchmarks" / "pile_difficulty.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _try(reason, grown):
    return dict(reason=reason, target=0, held=[0], others_grown=grown, wall_s=1.0, sim_s=4.0)


def test_summary_counts_success_and_the_stricter_judges(difficulty):
    records = [
        dict(garment_scale=0.5, counts=[3, 5], seed=0, grasp_radius=0.02, garments=4,
             particles=1000, tries=[_try("success", 0.0), _try("success", 0.07),
                                    _try("success", 0.2), _try("others_dragged_out", 0.6)]),
        dict(garment_scale=0.5, counts=[3, 5], seed=1, grasp_radius=0.02, garments=0,
             particles=0, tries=[], error="could not place a garment"),
        dict(garment_scale=0.8, counts=[3, 5], seed=0, grasp_radius=0.02, garments=3,
             particles=900, tries=[_try("target_touched_floor", 0.0)]),
    ]
    rows = difficulty.summarize(records, dragged_fraction=0.25)
    first, second = rows
    assert (first["garment_scale"], first["piles"], first["unbuilt_piles"]) == (0.5, 1, 1)
    assert first["retrievals"] == 4 and first["success"] == pytest.approx(0.75)
    # at 0.1 the try whose neighbour grew 0.2 fails too; at 0.05 also the one of 0.07
    assert first["success_if_dragged_fraction"] == {"0.1": 0.5, "0.05": 0.25}
    lo, hi = first["success_interval"]
    assert lo < 0.75 < hi
    assert first["reasons"] == {"success": 3, "others_dragged_out": 1}
    assert second["success"] == 0.0 and second["reasons"] == {"target_touched_floor": 1}
    # a record that names its grasp radius is a setting of its own
    wider = dict(records[0], grasp_radius=0.04)
    rows = difficulty.summarize([*records, wider], dragged_fraction=0.25)
    assert [(r["garment_scale"], r["grasp_radius"]) for r in rows] == [
        (0.5, 0.02), (0.5, 0.04), (0.8, 0.02)]


@pytest.mark.parametrize("argv, message", [
    (["washer", "--garment-scales", "5"], "--garment-scales"),
    (["washer", "--garment-counts", "4-2"], "--garment-counts"),
    (["washer", "--garment-counts", "x"], "garment count range"),
    (["washer", "--points", "0"], "--points"),
    (["washer", "--resolution-scale", "0.1"], "--resolution-scale"),
    (["washer", "--grasp-radii", "0"], "--grasp-radii"),
])
def test_bad_settings_are_refused_in_one_line(difficulty, tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        difficulty.main([*argv, "--out", str(tmp_path / "run")])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_another_runs_records_are_refused(difficulty, tmp_path, capsys):
    (tmp_path / "records.json").write_text(json.dumps([dict(
        garment_scale=0.5, counts=[3, 5], seed=0, grasp_radius=0.02, garments=3,
        particles=1, tries=[], settings=dict(scene="sofa", points=6, resolution_scale=2.0))]))
    with pytest.raises(SystemExit) as e:
        difficulty.main(["washer", "--out", str(tmp_path)])
    assert e.value.code == 2
    assert "another run" in capsys.readouterr().err


def test_unreadable_records_are_refused_in_one_line(difficulty, tmp_path, capsys):
    (tmp_path / "records.json").write_text('[{"garment_scale": 0.5, "cou')
    with pytest.raises(SystemExit) as e:
        difficulty.main(["washer", "--out", str(tmp_path)])
    assert e.value.code == 2
    assert "cannot read" in capsys.readouterr().err


def test_a_finished_run_prints_its_summary_as_a_script(tmp_path):
    # Run as a script (benchmarks/ first on the path, where affordance.py would hide the
    # package); every pile is recorded already, so nothing is built.
    import subprocess
    import sys

    (tmp_path / "records.json").write_text(json.dumps([dict(
        garment_scale=0.5, counts=[3, 5], seed=0, grasp_radius=0.02, garments=4,
        particles=1000, build_s=1.0, tries=[_try("success", 0.0), _try("success", 0.3)],
        settings=dict(scene="washer", points=2, resolution_scale=2.0))]))
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "pile_difficulty.py"), "washer",
         "--piles", "1", "--points", "2", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "random success 1.00" in out.stdout and "0.50 at 0.1" in out.stdout
