"""Scenes: fixtures, pile generation, observation, USD output and the build CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest

from scenes.config import BoxRegion, CylinderRegion, get_scene, scene_names
from scenes.fixtures import build_fixture
from scenes.pile import build_pile, outside_fractions
from taichi_garment.colliders import ColliderSet
from taichi_garment.garments import GarmentCategory

COARSE = 0.04  # garment edge length for tests, m
# Compact categories keep the coarse (hence bulky) test piles inside small fixtures.
SMALL = (
    GarmentCategory.SKIRT,
    GarmentCategory.UNDERPANTS,
    GarmentCategory.HAT,
    GarmentCategory.TOP,
)


def small_config(name):
    return get_scene(name).replace(max_pile_attempts=8, categories=SMALL)


@pytest.fixture(scope="module")
def piles(ti_cpu):
    """One small settled pile per scene (2 garments, coarse), built once for the module."""
    return {
        name: build_pile(
            small_config(name), seed=3, num_garments=2, resolution=COARSE, record_every=4
        )
        for name in scene_names()
    }


def test_registry_lists_valid_names_on_error():
    assert set(scene_names()) == {"washer", "sofa", "basket"}
    with pytest.raises(ValueError, match="valid scenes: basket, sofa, washer"):
        get_scene("kitchen")


def test_configs_are_frozen_and_validated():
    cfg = get_scene("washer")
    with pytest.raises(AttributeError):
        cfg.name = "other"
    with pytest.raises(ValueError, match="num_garments"):
        cfg.replace(num_garments=(4, 2))
    with pytest.raises(ValueError, match="lo < hi"):
        BoxRegion(lo=(0, 0, 0), hi=(0, 1, 1))


def test_regions_contain():
    box = BoxRegion(lo=(0, 0, 0), hi=(1, 1, 1))
    assert box.contains(np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5]])).tolist() == [True, False]
    cyl = CylinderRegion(center=(0, 0, 0), axis=(1, 0, 0), radius=0.2, half_length=0.5)
    pts = np.array([[0.4, 0.1, 0.1], [0.6, 0, 0], [0, 0.25, 0]])
    assert cyl.contains(pts).tolist() == [True, False, False]


@pytest.mark.parametrize("name", ["washer", "sofa", "basket"])
def test_fixture_meshes_lie_on_collider_surfaces(name):
    fixture = build_fixture(get_scene(name).fixture, 0.5)
    colliders = ColliderSet.from_colliders(fixture.colliders)
    for part, verts, tris in fixture.meshes():
        assert len(tris) > 0, part
        d = colliders.sdf_and_grad(verts)[0]
        assert np.abs(d).max() < 2e-3, part  # the render mesh is what the cloth touches


@pytest.mark.parametrize("name", ["washer", "sofa", "basket"])
def test_pile_settles_inside_fixture(piles, name):
    pile = piles[name]
    cfg = pile.config
    x = pile.positions()
    assert pile.num_garments == 2
    assert np.all(np.isfinite(x))
    assert outside_fractions(cfg, pile.model, x).max() <= cfg.max_outside_fraction
    # At rest, and no particle inside the fixture deeper than a few millimetres.
    v = pile.state.velocities()
    assert np.sqrt((v**2).sum(1).mean()) < 3 * cfg.settle.rest_speed
    sdf = ColliderSet.from_colliders(pile.fixture.colliders).sdf_and_grad(x)[0]
    assert sdf.min() > -0.005


def test_same_seed_same_pile(piles, ti_cpu):
    first = piles["basket"]
    again = build_pile(small_config("basket"), seed=3, num_garments=2, resolution=COARSE)
    assert [g.name for g in again.garments] == [g.name for g in first.garments]
    assert np.array_equal(again.positions(), first.positions())


def test_a_pile_with_garments_through_each_other_is_redrawn(ti_cpu, monkeypatch):
    # The last guard of pile acceptance: the first drawn pile is reported with 3 edges
    # through another garment; at the default limit (0) it is redrawn, with the check off
    # it is accepted.
    import scenes.pile as pile_module
    from taichi_garment.diagnostics import Crossings

    calls = []

    def crossings(model, x, garment_enabled=None):
        calls.append(len(calls))
        between = 3 if len(calls) == 1 else 0
        return Crossings(np.zeros((between, 2), np.int64), np.zeros(between, np.int64), between)

    monkeypatch.setattr(pile_module, "model_crossings", crossings)
    config = small_config("basket")
    assert config.max_crossings_between_garments == 0
    pile = build_pile(config, seed=5, num_garments=1, resolution=COARSE)
    assert pile.attempts == 2 and len(calls) == 2
    calls.clear()
    off = build_pile(config.replace(max_crossings_between_garments=None), seed=5,
                     num_garments=1, resolution=COARSE)
    assert off.attempts == 1 and calls == []
    with pytest.raises(ValueError, match="max_crossings_between_garments"):
        config.replace(max_crossings_between_garments=-1)


def test_observation_ids_match_visible_garments(piles):
    from scenes.observe import observation_cloud, render_scene

    pile = piles["sofa"]
    render = render_scene(pile.config.camera.camera(), pile.fixture, pile.model, pile.positions())
    cloud = observation_cloud(render, n=1024)
    assert cloud.points.shape == (1024, 3) and cloud.garment_ids.shape == (1024,)
    assert set(np.unique(cloud.garment_ids)) <= set(range(pile.num_garments))
    x = pile.positions()
    for g in np.unique(cloud.garment_ids):
        pts = cloud.points[cloud.garment_ids == g]
        mine = x[pile.model.garment_slice(int(g))]
        dist = np.linalg.norm(pts[:, None] - mine[None], axis=2).min(axis=1)
        assert np.percentile(dist, 95) < 0.03  # each labelled point lies on its garment


def test_washer_camera_sees_garments_through_the_door(piles):
    from scenes.observe import observation_cloud, render_scene

    pile = piles["washer"]
    render = render_scene(pile.config.camera.camera(), pile.fixture, pile.model, pile.positions())
    assert (render.labels >= 0).sum() > 200  # garments visible
    assert (render.labels == -2).sum() > (render.labels >= 0).sum()  # the cabinet occludes
    cloud = observation_cloud(render)
    assert cloud.points.shape == (4096, 3)


def test_outputs_usd_round_trip(piles, tmp_path):
    from pxr import Usd, UsdGeom

    from scenes.build import write_outputs
    from taichi_garment.usd import check_compliance

    pile = piles["washer"]
    scores = np.linspace(0.0, 1.0, 4096, dtype=np.float32)  # as a caller with a model would
    summary = write_outputs(pile, tmp_path, usda=True, max_frames=20, scores=scores)
    stage = Usd.Stage.Open(str(tmp_path / "scene.usda"))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    meshes = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    garments = [p for p in meshes if "/Garments/" in str(p.GetPath())]
    assert len(garments) == 2 and len(meshes) >= 5
    cams = [p for p in stage.Traverse() if p.IsA(UsdGeom.Camera)]
    assert len(cams) == 1
    points = UsdGeom.Mesh(garments[0]).GetPointsAttr()
    times = points.GetTimeSamples()
    assert 2 <= len(times) <= 20
    last = np.asarray(points.Get(times[-1]))
    o = pile.model.particle_offsets
    assert np.allclose(last, pile.positions()[o[0] : o[1]], atol=1e-6)
    assert check_compliance(tmp_path / "scene.usda") == []
    data = np.load(tmp_path / "pointcloud.npz")
    assert data["points"].shape == (4096, 3) and data["points"].dtype == np.float32
    assert data["depth"].shape == (512, 512)
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["particles"] == summary["particles"]
    # The summary reports crossings from the exact edge-triangle test of the pile it wrote.
    from taichi_garment.diagnostics import model_crossings

    expected = model_crossings(pile.model, pile.positions(), pile.control.garment_enabled)
    assert written["crossing_edges"] == expected.count
    assert written["dropped_contact_candidates"] == 0
    for png in ("rgb.png", "depth.png", "pointcloud.png"):
        assert (tmp_path / png).stat().st_size > 1000
    # What the robot saw and what it thought: the observed cloud, ids and scores per point.
    cloud = UsdGeom.Points(stage.GetPrimAtPath("/World/Observations/point_cloud"))
    np.testing.assert_array_equal(np.asarray(cloud.GetPointsAttr().Get()), data["points"])
    primvars = UsdGeom.PrimvarsAPI(cloud)
    ids = np.asarray(primvars.GetPrimvar("garment_id").Get())
    np.testing.assert_array_equal(ids, data["garment_ids"])
    np.testing.assert_array_equal(np.asarray(primvars.GetPrimvar("affordance").Get()), scores)
    # The washer's loading phase is a stage of its own, in the upright drum.
    assert {"scene.usda", "loading.usda"} <= set(written["files"])
    assert written["loading_usd_frames"] >= 2
    loading = Usd.Stage.Open(str(tmp_path / "loading.usda"))
    assert loading.GetEndTimeCode() <= stage.GetStartTimeCode()
    assert check_compliance(tmp_path / "loading.usda") == []


def _garment_samples(path, pile):
    """{garment: [(time code, points (V,3) or None when hidden)]} read back from a USD."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    out = {}
    for g, m in enumerate(pile.garments):
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"/World/Garments/g{g}_{m.category.value}"))
        vis = mesh.GetVisibilityAttr()
        out[g] = [
            (t, None if vis.Get(t) == UsdGeom.Tokens.invisible
             else np.asarray(mesh.GetPointsAttr().Get(t), dtype=np.float64))
            for t in sorted(set(mesh.GetPointsAttr().GetTimeSamples())
                            | set(vis.GetTimeSamples()))
        ]  # fmt: skip
    return out


def _check_physical(samples, fixture, region=None, max_outside=0.0, fps=60.0):
    """Every shown sample clear of the fixture's solids (and inside ``region``), and no
    particle faster than 10 m/s between two shown samples (a fall from 2 m reaches 6.3)."""
    colliders = ColliderSet.from_colliders(fixture.colliders)
    shown = 0
    for track in samples.values():
        previous = None
        for t, x in track:
            if x is None:
                previous = None
                continue
            shown += 1
            assert colliders.sdf_and_grad(x)[0].min() > -0.01, f"inside the fixture at {t}"
            if region is not None:
                assert 1.0 - region.contains(x).mean() <= max_outside, f"outside at {t}"
            if previous is not None:
                speed = np.linalg.norm(x - previous[1], axis=1).max() * fps / (t - previous[0])
                assert speed < 10.0, f"a jump of {speed:.1f} m/s at time code {t}"
            previous = (t, x)
    assert shown >= 2


@pytest.mark.parametrize("name", ["washer", "sofa", "basket"])
def test_usd_replay_stays_in_the_scene(piles, name, tmp_path):
    from scenes.build import scene_stage, subsample

    pile = piles[name]
    frames, times, enabled = subsample(pile.recording)
    scene_stage(tmp_path / "s.usd", pile, frames=frames, times=times, enabled=enabled).save()
    samples = _garment_samples(tmp_path / "s.usd", pile)
    cfg = pile.config
    # The washer's scene stage starts once the loaded pile is turned into the machine: from
    # then on every garment stays inside the drum (never inside the cabinet wall).
    region = cfg.pile_region if cfg.loading is not None else None
    _check_physical(samples, pile.fixture, region, cfg.max_outside_fraction)
    # A garment not dropped yet is hidden, not shown where it is parked.
    if cfg.loading is None:
        first = [track[0][1] is None for track in samples.values()]
        assert first == [False] + [True] * (pile.num_garments - 1)
    else:
        assert all(track[0][1] is not None for track in samples.values())
        lf, lt, le = subsample(pile.loading)
        scene_stage(
            tmp_path / "l.usd", pile, frames=lf, times=lt, enabled=le,
            fixture=pile.loading.fixture,
        ).save()  # fmt: skip
        _check_physical(_garment_samples(tmp_path / "l.usd", pile), pile.loading.fixture)
        assert lt[-1] == times[0]  # the loading stage ends where the scene stage starts


def test_depth_scale_is_set_by_the_pile():
    from scenes.build import pile_depth_range

    depth = np.full((4, 4), 4.8)  # the floor, far away
    depth[1:3, 1:3] = [[2.00, 2.05], [2.10, 2.20]]  # the garments
    depth[0, 0] = np.inf  # background
    labels = np.full((4, 4), -2)
    labels[1:3, 1:3] = 0
    lo, hi = pile_depth_range(depth, labels)
    assert 1.98 < lo < 2.0 and 2.2 < hi < 2.22
    # No garment in view: every finite pixel sets the scale.
    assert pile_depth_range(depth, np.full((4, 4), -2)) == pytest.approx((1.86, 4.94))


@pytest.mark.parametrize(
    "args, message",
    [(["kitchen"], "unknown scene 'kitchen'; valid scenes: basket, sofa, washer"),
     (["washer", "--garments", "0"], "--garments must be an integer in [1, 9]"),
     (["washer", "--garments", "many"], "--garments must be an integer in [1, 9]")],
)  # fmt: skip
def test_cli_bad_input_is_one_line(args, message):
    out = subprocess.run(
        [sys.executable, "-m", "scenes.build", *args], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 2
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and message in lines[0], out.stderr


def _cli(main, argv, capsys) -> tuple[int, list[str]]:
    """Exit status and non-empty stderr lines of a CLI's main(argv), run in-process."""
    try:
        code = main(argv)
    except SystemExit as stop:  # argparse's own errors
        code = stop.code
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    return code, lines


@pytest.fixture
def an_existing_file(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_text("not a folder")
    return path


@pytest.mark.parametrize("cli", ["build", "retrieve"])
@pytest.mark.parametrize(
    "args, message",
    [(["--seed", "-1"], "--seed must be an integer >= 0, got '-1'"),
     (["--garments", "many"], "--garments must be an integer in [1, 9]"),
     (["--resolution", "nan"], "--resolution must be in [0.005, 0.2] m"),
     (["--arch", "tpu"], "--arch: invalid choice: 'tpu'"),
     (["--out", "{file}"], "is an existing file; give a folder"),
     (["--out", "{file}/pile"], "is a file, not a folder"),
     (["--out", "{tmp}"], "is a non-empty folder without")],
)  # fmt: skip
def test_scene_clis_check_every_argument_before_simulating(
    cli, args, message, an_existing_file, capsys, monkeypatch
):
    import importlib

    import taichi_garment

    # Any of these reaching the simulator would be a bug: make that loud, not slow.
    monkeypatch.setattr(taichi_garment, "init", lambda *a, **k: pytest.fail("simulated"))
    main = importlib.import_module(f"scenes.{cli}").main
    argv = [a.format(file=an_existing_file, tmp=an_existing_file.parent) for a in args]
    extra = ["--random"] if cli == "retrieve" else []
    code, lines = _cli(main, ["washer", *argv, *extra], capsys)
    assert code == 2
    assert len(lines) == 1 and message in lines[0], lines


def test_retrieve_point_must_be_finite(capsys):
    from scenes.retrieve import main

    code, lines = _cli(main, ["washer", "--point", "nan,0,0"], capsys)
    assert code == 2 and lines == ["error: --point must be three finite numbers x,y,z in m, "
                                   "got 'nan,0,0'"]  # fmt: skip


def test_failed_build_leaves_no_files_and_keeps_the_old_run(tmp_path, capsys, monkeypatch):
    import taichi_garment
    from scenes import pile as pile_module
    from scenes.build import main

    out = tmp_path / "washer-0"
    out.mkdir()
    (out / "summary.json").write_text("{}")  # an older run's output
    monkeypatch.setattr(taichi_garment, "init", lambda *a, **k: None)

    def rejected(*args, **kwargs):
        raise pile_module.PileError("no pile after 6 attempts")

    monkeypatch.setattr(pile_module, "build_pile", rejected)
    code, lines = _cli(main, ["washer", "--out", str(out)], capsys)
    assert code == 2 and lines[-1] == "error: no pile after 6 attempts"  # after the bar
    assert sorted(p.name for p in tmp_path.iterdir()) == ["washer-0"]  # no staging left
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]
