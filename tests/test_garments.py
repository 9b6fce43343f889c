"""Procedural garments, import/export and a settling drop of every category."""

from __future__ import annotations

import functools
import pathlib

import numpy as np
import pytest
from scipy.spatial import cKDTree

from taichi_garment import ClothMaterial
from taichi_garment.garments import (
    GarmentCategory,
    GarmentImportError,
    GarmentMesh,
    all_specs,
    auto_scale_factor,
    check_topology,
    load_garment,
    make_garment,
    material_for,
    spec,
)
from taichi_garment.garments.generate import GAP_TAPER

CATEGORIES = list(GarmentCategory)
SEEDS = (0, 1, 2, 3)
PARTICLES = (800, 3000)


@functools.cache
def garment(cat: GarmentCategory, seed: int) -> GarmentMesh:
    return make_garment(cat, seed=seed)


def _edge_face_counts(tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)


def _boundary_edges(tri: np.ndarray) -> set[tuple[int, int]]:
    edges, counts = _edge_face_counts(tri)
    return {(int(a), int(b)) for a, b in edges[counts == 1]}


# ------------------------------------------------------------------ generation


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("cat", CATEGORIES, ids=lambda c: c.value)
def test_generated_mesh_is_valid(cat, seed):
    m = garment(cat, seed)
    sp = spec(cat)
    assert m.vertices.dtype == np.float64 and m.vertices.shape[1] == 3
    assert m.triangles.dtype == np.int64 and m.triangles.shape[1] == 3
    assert m.panels.shape == (m.num_triangles,)
    assert set(np.unique(m.panels)) <= set(range(len(m.panel_names)))
    assert m.seam_mask.shape == (m.num_particles,)
    # Edge-manifold, single component, consistent orientation, expected openings.
    _, counts = _edge_face_counts(m.triangles)
    assert counts.max() <= 2
    assert check_topology(m, expected_loops=len(sp.openings)) is None
    assert np.unique(m.triangles).size == m.num_particles  # no unused vertex
    # No degenerate triangles.
    assert m.triangle_areas().min() > 1e-3 * m.resolution**2
    # Openings: the expected names, each a cycle of boundary edges.
    assert sorted(m.loop_names) == sorted(sp.openings)
    bnd = _boundary_edges(m.triangles)
    covered = set()
    for loop in m.boundary_loops:
        v = loop.vertices
        for a, b in zip(v, np.roll(v, -1)):
            key = (min(a, b), max(a, b))
            assert key in bnd, f"{loop.name}: ({a}, {b}) is not a boundary edge"
            covered.add(key)
    assert covered == bnd
    # Size within the category's range; canonical pose.
    extent = m.extent
    lo, hi = sp.size_range
    assert lo - 1e-6 <= extent[sp.size_axis] <= hi + 1e-6
    centre = 0.5 * (m.bounds[0] + m.bounds[1])
    assert np.allclose(centre[:2], 0.0, atol=1e-9)
    assert extent[2] <= m.shape["layer_gap"] + 1e-9
    assert PARTICLES[0] <= m.num_particles <= PARTICLES[1]
    assert m.name == f"{cat.value}-seed{seed}"
    assert m.category is cat


@pytest.mark.parametrize("cat", CATEGORIES, ids=lambda c: c.value)
def test_layers_outward_seams_shared_and_separated(cat):
    m = garment(cat, 1)
    n = np.cross(
        m.vertices[m.triangles[:, 1]] - m.vertices[m.triangles[:, 0]],
        m.vertices[m.triangles[:, 2]] - m.vertices[m.triangles[:, 0]],
    )
    front = np.array([m.panel_names[p].startswith("front_") for p in m.panels])
    assert front.sum() == (~front).sum()
    assert (n[front, 2] > 0).all() and (n[~front, 2] < 0).all()  # outward normals
    # Seam vertices lie on z = 0 and belong to both layers.
    assert np.allclose(m.vertices[m.seam_mask, 2], 0.0)
    in_front = np.zeros(m.num_particles, bool)
    in_back = np.zeros(m.num_particles, bool)
    in_front[m.triangles[front].ravel()] = True
    in_back[m.triangles[~front].ravel()] = True
    assert np.array_equal(in_front & in_back, m.seam_mask)
    # Away from seams the layers are at least ~1 cm apart (no rest-shape contact exclusion).
    seam_xy = m.pattern_xy[m.seam_mask]
    d_seam, _ = cKDTree(seam_xy).query(m.pattern_xy)
    taper = max(GAP_TAPER, m.resolution)
    far = (d_seam > taper + m.resolution) & ~m.seam_mask
    fv = np.flatnonzero(far & in_front & ~in_back)
    bv = np.flatnonzero(in_back & ~in_front)
    if len(fv):
        d, _ = cKDTree(m.vertices[bv]).query(m.vertices[fv])
        assert d.min() >= 0.0099


@pytest.mark.parametrize("cat", CATEGORIES, ids=lambda c: c.value)
def test_deterministic_per_seed_and_varied_across_seeds(cat):
    a, b = make_garment(cat, seed=5), make_garment(cat.value.upper(), seed=5)
    assert np.array_equal(a.vertices, b.vertices)
    assert np.array_equal(a.triangles, b.triangles)
    assert np.array_equal(a.panels, b.panels)
    assert dict(a.shape) == dict(b.shape)
    c = make_garment(cat, seed=6)
    assert dict(a.shape) != dict(c.shape)
    assert a.num_particles != c.num_particles or not np.allclose(a.vertices, c.vertices)


def test_openings_are_where_the_body_goes():
    top = garment(GarmentCategory.TOP, 0)
    y = {lp.name: top.vertices[lp.vertices, 1].mean() for lp in top.boundary_loops}
    assert y["neck"] > y["waist"]
    x = {lp.name: top.vertices[lp.vertices, 0].mean() for lp in top.boundary_loops}
    assert x["sleeve_left"] < 0 < x["sleeve_right"]
    trousers = garment(GarmentCategory.TROUSERS, 0)
    y = {lp.name: trousers.vertices[lp.vertices, 1].mean() for lp in trousers.boundary_loops}
    assert y["waist"] > y["leg_left"] and y["waist"] > y["leg_right"]
    glove = garment(GarmentCategory.GLOVE, 0)
    assert glove.vertices[glove.loop("wrist"), 1].max() < glove.bounds[0][1] + 0.01
    assert {"front_thumb", "front_index", "back_little"} <= set(glove.panel_names)
    scarf = garment(GarmentCategory.SCARF, 0)
    assert scarf.boundary_loops == () and scarf.to_trimesh().is_watertight
    with pytest.raises(KeyError, match="openings"):
        top.loop("hood")


def test_shape_overrides_and_validation():
    m = make_garment("top", seed=0, sleeve_length=0.5, layer_gap=0.02)
    assert m.shape["sleeve_length"] == 0.5 and m.shape["layer_gap"] == 0.02
    ref = make_garment("top", seed=0)
    assert m.shape["width"] == ref.shape["width"]  # other draws unchanged
    assert np.isclose(m.extent[2], 0.02)
    with pytest.raises(ValueError, match="unknown garment category 'shirt'; valid: dress"):
        make_garment("shirt", seed=0)
    with pytest.raises(ValueError, match="unknown shape parameter.*valid: length"):
        make_garment("top", seed=0, hood=1.0)
    with pytest.raises(ValueError, match="sleeve_length=5 m outside"):
        make_garment("top", seed=0, sleeve_length=5.0)
    with pytest.raises(ValueError, match="glove: fingers narrower"):
        make_garment("glove", seed=0, finger_gap=0.03)
    with pytest.raises(ValueError, match="seed"):
        make_garment("top", seed=-1)
    with pytest.raises(ValueError, match="resolution"):
        make_garment("top", seed=0, resolution=0.0)
    coarse = make_garment("trousers", seed=0, resolution=0.06)
    assert coarse.num_particles < garment(GarmentCategory.TROUSERS, 0).num_particles
    assert check_topology(coarse, expected_loops=3) is None


def test_specs_and_materials():
    assert [s.category for s in all_specs()] == CATEGORIES
    for cat in CATEGORIES:
        mat = material_for(cat)
        assert isinstance(mat, ClothMaterial)
        assert 0.12 <= mat.density <= 0.45
        assert material_for(cat.value) is mat
    assert material_for("trousers").bend_stiffness > material_for("top").bend_stiffness
    assert material_for("trousers").density > material_for("top").density
    with pytest.raises(ValueError, match="valid:"):
        material_for("sock")


def test_mesh_container_validates_and_is_read_only():
    m = garment(GarmentCategory.SKIRT, 0)
    with pytest.raises(ValueError):
        m.vertices[0, 0] = 1.0
    with pytest.raises(TypeError):
        m.shape["length"] = 1.0
    with pytest.raises(ValueError, match="index out of range"):
        GarmentMesh(
            m.vertices,
            m.triangles + m.num_particles,
            m.panels,
            m.panel_names,
            m.seam_mask,
            (),
            None,
            "bad",
        )
    tm = m.to_trimesh()
    assert len(tm.vertices) == m.num_particles and tm.is_winding_consistent
    # Picklable (worker processes), and still read-only afterwards.
    import pickle

    p = pickle.loads(pickle.dumps(m))
    assert np.array_equal(p.vertices, m.vertices) and dict(p.shape) == dict(m.shape)
    assert p.loop_names == m.loop_names == ("hem", "waist")
    assert not p.vertices.flags.writeable


# ------------------------------------------------------------------ import / export


@pytest.mark.parametrize("suffix", [".obj", ".usda", ".ply", ".usdc"])
def test_export_round_trip(tmp_path, suffix):
    m = garment(GarmentCategory.TOP, 2)
    path = m.export(tmp_path / f"top{suffix}")
    g = load_garment(path, category="top")
    assert g.num_particles == m.num_particles
    assert g.num_triangles == m.num_triangles
    assert np.allclose(g.bounds, m.bounds, atol=1e-6)
    assert g.category is GarmentCategory.TOP and g.name == "top"
    assert sorted(len(lp.vertices) for lp in g.boundary_loops) == sorted(
        len(lp.vertices) for lp in m.boundary_loops
    )
    assert g.source.scale == 1.0 and g.source.merged_vertices == 0
    assert check_topology(g, expected_loops=4) is None


def test_auto_scale_of_a_100x_file(tmp_path):
    m = garment(GarmentCategory.DRESS, 0)
    big = m.to_trimesh()
    big.apply_scale(100.0)
    big.export(tmp_path / "dress_cm.obj")
    g = load_garment(tmp_path / "dress_cm.obj")
    assert g.source.scale == pytest.approx(0.01)
    assert np.allclose(g.bounds, m.bounds, atol=1e-6)
    explicit = load_garment(tmp_path / "dress_cm.obj", scale=0.5)
    assert np.allclose(explicit.extent, 50.0 * m.extent, rtol=1e-6)
    for diag in (0.3, 2.5, 5.0, 5.1, 26.0, 30.0, 180.0, 2400.0):
        f = auto_scale_factor(diag)
        assert (f == 1.0) if diag <= 5.0 else (0.2 <= diag * f <= 2.5)


def test_usd_transform_and_polygons(tmp_path):
    from pxr import Gf, Usd, UsdGeom

    path = tmp_path / "quad.usda"
    stage = Usd.Stage.CreateNew(str(path))
    xf = UsdGeom.Xform.Define(stage, "/World")
    xf.AddTranslateOp().Set(Gf.Vec3d(1.0, 2.0, 3.0))
    xf.AddScaleOp().Set(Gf.Vec3f(0.5, 0.5, 0.5))
    mesh = UsdGeom.Mesh.Define(stage, "/World/cloth")
    n = 5
    g = np.linspace(0.0, 1.0, n)
    pts = [(x, y, 0.0) for y in g for x in g]
    quads = [
        (j * n + i, j * n + i + 1, (j + 1) * n + i + 1, (j + 1) * n + i)
        for j in range(n - 1)
        for i in range(n - 1)
    ]
    mesh.CreatePointsAttr(pts)
    mesh.CreateFaceVertexCountsAttr([4] * len(quads))
    mesh.CreateFaceVertexIndicesAttr([k for q in quads for k in q])
    stage.GetRootLayer().Save()
    m = load_garment(path)
    assert m.num_triangles == 2 * len(quads)
    assert np.allclose(m.bounds, [[1.0, 2.0, 3.0], [1.5, 2.5, 3.0]])
    assert len(m.boundary_loops) == 1


def test_cleaning_is_reported(tmp_path):
    import trimesh

    m = garment(GarmentCategory.HAT, 0)
    v, f = m.vertices, m.triangles
    # Triangle soup (duplicated vertices), one flipped face, a degenerate and a duplicate
    # face, and a small detached triangle far away.
    soup_v = v[f].reshape(-1, 3)
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    soup_f[0] = soup_f[0][::-1]
    extra_v = np.array([[5.0, 5.0, 0.0], [5.1, 5.0, 0.0], [5.0, 5.1, 0.0]])
    all_v = np.concatenate([soup_v, extra_v])
    k = len(soup_v)
    all_f = np.concatenate([soup_f, [[0, 0, 1], soup_f[5], [k, k + 1, k + 2]]])
    trimesh.Trimesh(all_v, all_f, process=False).export(tmp_path / "messy.obj")
    g = load_garment(tmp_path / "messy.obj", scale=1.0)
    r = g.source
    assert g.num_particles == m.num_particles and g.num_triangles == m.num_triangles
    assert r.merged_vertices == len(soup_v) - m.num_particles
    assert r.dropped_degenerate_faces == 1 and r.dropped_duplicate_faces == 1
    assert r.components == 2 and r.dropped_components == 1 and r.dropped_component_faces == 1
    assert check_topology(g, expected_loops=1) is None  # the flipped face was fixed


def test_subdivide_to_target_edge(tmp_path):
    m = make_garment("skirt", seed=0, resolution=0.05)
    path = m.export(tmp_path / "skirt.obj")
    g = load_garment(path, target_edge=0.03)
    assert g.source.subdivided
    assert g.edge_lengths().max() <= 0.03 + 1e-9
    assert g.num_particles > m.num_particles
    assert np.allclose(g.bounds, m.bounds, atol=1e-9)
    assert check_topology(g, expected_loops=2) is None
    fine = load_garment(path, target_edge=0.5)
    assert not fine.source.subdivided and "coarsening is not supported" in fine.source.note


def _one_line_error(path: pathlib.Path, match: str, **kw) -> None:
    with pytest.raises(GarmentImportError) as info:
        load_garment(path, **kw)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg and match in msg, msg


def test_bad_files_raise_one_line_errors(tmp_path):
    assert issubclass(GarmentImportError, ValueError)
    _one_line_error(tmp_path / "missing.obj", "file not found")
    (tmp_path / "empty.obj").write_text("")
    _one_line_error(tmp_path / "empty.obj", "file is empty")
    (tmp_path / "garbage.obj").write_text("this is not\na mesh at all\n")
    _one_line_error(tmp_path / "garbage.obj", "no mesh data")
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    _one_line_error(tmp_path / "points.obj", "no")
    (tmp_path / "broken.usda").write_text("#usda 1.0\n(((garbage")
    _one_line_error(tmp_path / "broken.usda", "cannot read USD")
    (tmp_path / "broken.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\n\x00\x01")
    _one_line_error(tmp_path / "broken.ply", "cannot read mesh")
    (tmp_path / "mesh.xyz").write_text("1 2 3\n")
    _one_line_error(tmp_path / "mesh.xyz", "unsupported format")
    # 20 triangles hinged on one edge: 18 would have to go, far beyond repair.
    fan = "v 0 0 0\nv 0 0 1\n" + "".join(
        f"v {np.cos(a):.4f} {np.sin(a):.4f} 0.5\n" for a in np.linspace(0, 6, 20)
    )
    fan += "".join(f"f 1 2 {k + 3}\n" for k in range(20))
    (tmp_path / "fan.obj").write_text(fan)
    _one_line_error(tmp_path / "fan.obj", "non-manifold beyond repair")
    with pytest.raises(ValueError, match="scale"):
        load_garment(tmp_path / "fan.obj", scale=-1.0)


# ------------------------------------------------------------------ drop (engine)


def test_every_category_settles_on_the_floor(ti_cpu):
    from taichi_garment.garments import drop_on_floor

    # Coarse meshes (2x the default edge) keep this ~10 s on two cores.
    meshes = [
        make_garment(c, seed=k, resolution=2.0 * spec(c).default_resolution)
        for k, c in enumerate(CATEGORIES)
    ]
    results = drop_on_floor(meshes, seconds=2.0, seed=3)
    for m, r in zip(meshes, results):
        assert r.finite, m.name
        assert r.final_stretch <= 0.10, (m.name, r.final_stretch)
        assert r.peak_stretch < 0.5, (m.name, r.peak_stretch)
        assert r.max_speed < 0.15, (m.name, r.max_speed)
        assert -1e-3 <= r.min_z and r.positions[:, 2].max() < 0.1, m.name
        # It fell and stayed put: xy centroid near where it was dropped.
        moved = r.positions[:, :2].mean(axis=0) - r.offset[:2]
        assert np.linalg.norm(moved) < 0.2, m.name


# ------------------------------------------------------------------ CLI


def test_cli_list_and_contact_sheet(tmp_path, capsys):
    from taichi_garment.garments.cli import main

    assert main(["--list", "--seeds", "1"]) == 0
    out = capsys.readouterr().out
    assert all(c.value in out for c in CATEGORIES)
    assert (
        main(["--out", str(tmp_path), "--no-sim", "--seeds", "1", "--categories", "top,scarf"]) == 0
    )
    assert (tmp_path / "contact_sheet.png").stat().st_size > 10_000
    assert sorted(p.name for p in tmp_path.glob("*.obj")) == ["scarf-seed0.obj", "top-seed0.obj"]
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0


def test_shape_tables_are_built_by_keyword():
    # A positional ShapeParam("w", "m", 0.1, 0.2, 0.0, 1.0, "doc") hid which number is
    # the sampling range and which the valid range; both dataclasses now refuse it.
    from taichi_garment.garments import CategorySpec, ShapeParam

    with pytest.raises(TypeError):
        ShapeParam("w", "m", 0.1, 0.2, 0.0, 1.0, "doc")
    param = ShapeParam(name="w", unit="m", low=0.1, high=0.2, vmin=0.0, vmax=1.0, doc="d")
    assert param.sample_range({}) == (0.1, 0.2)
    with pytest.raises(TypeError):
        CategorySpec(CATEGORIES[0], (param,), (), 0.02, 0, (0.1, 0.2), "d", lambda p: None)


@pytest.mark.parametrize(
    "args, message",
    [(["--seeds", "0"], "--seeds must be an integer >= 1, got '0'"),
     (["--seconds", "nan"], "--seconds must be a finite number > 0 s"),
     (["--categories", "sock"], "unknown garment category 'sock'"),
     (["--resolution-scale", "1000"], "outside [0.001, 0.25] m"),
     (["--arch", "tpu"], "--arch: invalid choice: 'tpu'"),
     (["--out", "{file}"], "is an existing file; give a folder"),
     (["--out", "{file}/sheets"], "is a file, not a folder"),
     (["--out", "{tmp}"], "is a non-empty folder without summary.json")],
)  # fmt: skip
def test_cli_bad_input_is_one_line_before_any_work(args, message, tmp_path, capsys):
    from taichi_garment.garments.cli import main

    existing = tmp_path / "notes.txt"
    existing.write_text("not a folder")
    argv = [a.format(file=existing, tmp=tmp_path) for a in args]
    try:
        code = main(argv)
    except SystemExit as stop:  # argparse's own errors
        code = stop.code
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and message in lines[0], lines
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]  # nothing written


def test_cli_rerun_replaces_the_old_folder_and_a_failed_run_keeps_it(tmp_path, monkeypatch):
    from taichi_garment.garments import cli

    out = tmp_path / "sheets"
    args = ["--out", str(out), "--no-sim", "--seeds", "1", "--categories", "scarf"]
    assert cli.main(args + ["--categories", "top"]) == 0
    assert (out / "top-seed0.obj").is_file()
    assert cli.main(args) == 0  # a second run into the same folder: only its own files
    assert sorted(p.name for p in out.iterdir()) == [
        "contact_sheet.png", "scarf-seed0.obj", "summary.json"
    ]  # fmt: skip

    def full_disk(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(cli, "render_contact_sheet", full_disk)
    with pytest.raises(OSError, match="No space"):
        cli.main(args[:-1] + ["top"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sheets"]  # no staging left behind
    assert not (out / "top-seed0.obj").exists()  # the old run is untouched


def test_drop_over_a_ball_drapes(ti_cpu, tmp_path):
    from taichi_garment.garments import drop_on_floor
    from taichi_garment.garments.cli import DROP_STAND, render_contact_sheet

    top = GarmentCategory.TOP
    mesh = make_garment(top, seed=0, resolution=3.0 * spec(top).default_resolution)
    draped = drop_on_floor([mesh], seconds=1.0, seed=3, stand=DROP_STAND)[0]
    x, y, z, r = draped.stand
    assert draped.finite and r > 0.05
    # Over the ball, not flat: it rises to the ball's top and hangs down towards the floor,
    # its footprint (bounding box) smaller than the flat garment's.
    assert draped.positions[:, 2].max() > 2 * r and draped.positions[:, 2].min() < r
    footprint = np.prod(np.ptp(draped.positions[:, :2], axis=0))
    assert footprint < 0.9 * np.prod(np.ptp(mesh.vertices[:, :2], axis=0))
    sheet = render_contact_sheet(
        [mesh], tmp_path / "s.png", dropped=[draped.positions], stands=[draped.stand],
        seeds_per_row=1,
    )  # fmt: skip
    assert sheet.stat().st_size > 5_000


def test_obj_face_index_zero_and_nan_vertices_are_reported(tmp_path):
    square = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\n"
    (tmp_path / "zero.obj").write_text(square + "f 0 1 2\nf 2 3 4\n")
    _one_line_error(tmp_path / "zero.obj", "face index 0 on line 5 ('f 0 1 2')")
    (tmp_path / "zero_vt.obj").write_text(square + "vt 0 0\nf 1/1 2/0 3/1\n")
    _one_line_error(tmp_path / "zero_vt.obj", "OBJ vertex indices start at 1")
    # A strip of 4 triangles plus one on a NaN vertex: that one is dropped and counted.
    strip = "".join(f"v {x} {y} 0\n" for x in range(3) for y in range(2)) + "v nan 0 0\n"
    strip += "f 1 2 3\nf 2 4 3\nf 3 4 5\nf 4 6 5\nf 5 6 7\n"
    (tmp_path / "nan.obj").write_text(strip)
    g = load_garment(tmp_path / "nan.obj")
    assert g.num_triangles == 4 and g.source.dropped_nonfinite_faces == 1
    assert g.source.dropped_degenerate_faces == 0
