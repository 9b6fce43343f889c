"""SDF colliders: numpy references, their Taichi evaluation, CSG, grids and meshes.

Distances in metres. Taichi runs in float32, so kernel-vs-numpy tolerances are 1e-4 m.
"""

import math

import numpy as np
import pytest
import trimesh

from taichi_garment import colliders as C

POSE = C.Transform.from_euler_xyz(0.4, -0.3, 0.7, position=(0.12, -0.25, 0.31))
TOL = 1e-4  # m, float32 kernel vs float64 numpy


def _primitives(pose: C.Transform) -> dict:
    return {
        "plane": C.Plane((0.1, 0.2, 1.0), 0.05, pose),
        "box": C.Box((0.3, 0.2, 0.1), pose),
        "rounded_box": C.RoundedBox((0.3, 0.2, 0.15), 0.05, pose),
        "sphere": C.Sphere(0.3, pose),
        "capsule": C.Capsule(0.1, 0.3, pose),
        "cylinder": C.Cylinder(0.2, 0.3, pose),
        "hollow_cylinder": C.HollowCylinder(0.3, 0.35, 0.3, 0.05, pose),
    }


PRIMS = _primitives(POSE)
PRIMS_ID = _primitives(C.Transform())
BOX_MESH = trimesh.creation.box(extents=(0.6, 0.4, 0.3))
GRID = C.GridSDF.from_mesh(BOX_MESH, voxel_size=0.02, transform=POSE)
CSG = {
    "union3": C.union(C.Box((0.3, 0.2, 0.1)), C.Sphere(0.2, C.Transform((0.2, 0, 0))),
                      C.Capsule(0.05, 0.3), transform=POSE),
    "intersection": C.intersection(C.Box((0.3, 0.3, 0.3)), C.Sphere(0.38)),
    "subtraction": C.subtract(C.Cylinder(0.3, 0.2), C.Sphere(0.25, C.Transform((0, 0, 0.2)))),
    "nested": C.subtract(
        C.union(C.Box((0.3, 0.2, 0.1), POSE), C.intersection(C.Sphere(0.3), C.Plane())),
        C.Capsule(0.08, 0.4, C.Transform.from_axis_angle((0, 1, 0), math.pi / 2)),
    ),
}
ALL = {**PRIMS, **{f"{k}_id": v for k, v in PRIMS_ID.items()}, "grid": GRID, **CSG}
NAMES = list(ALL)


@pytest.fixture(scope="module")
def uploaded(ti_cpu):
    cols = [C.Collider(s, friction=0.1 * i, name=n) for i, (n, s) in enumerate(ALL.items())]
    cset = C.ColliderSet.from_colliders(cols)
    return cset, cset.upload()


def _sample(shape: C.Shape, rng, n=3000, margin=0.15) -> np.ndarray:
    box = shape.aabb()
    if box is None:
        lo, hi = shape.transform.t - 0.6, shape.transform.t + 0.6
    else:
        lo, hi = box[0] - margin, box[1] + margin
    return rng.uniform(lo, hi, (n, 3))


def _fd_grad(shape: C.Shape, p: np.ndarray, eps=1e-6) -> np.ndarray:
    cols = []
    for k in range(3):
        e = np.zeros(3)
        e[k] = eps
        cols.append((shape.sdf(p + e) - shape.sdf(p - e)) / (2 * eps))
    return np.stack(cols, 1)


# ------------------------------------------------------------------------------ transforms


def test_transform_roundtrip_compose_and_validation(rng):
    a = C.Transform.from_axis_angle((1, 2, 3), 0.7, position=(0.1, 0.2, -0.3))
    b = C.Transform.from_euler_xyz(0.2, -0.5, 1.1, position=(-1.0, 0.0, 2.0))
    p = rng.normal(size=(50, 3))
    np.testing.assert_allclose(a.inverse_apply(a.apply(p)), p, atol=1e-12)
    np.testing.assert_allclose(a.compose(b).apply(p), a.apply(b.apply(p)), atol=1e-12)
    np.testing.assert_allclose(a.inverse().apply(p), a.inverse_apply(p), atol=1e-12)
    quarter = C.Transform.from_axis_angle((0, 0, 1), math.pi / 2)
    np.testing.assert_allclose(quarter.apply([1.0, 0, 0]), [[0, 1, 0]], atol=1e-12)
    rx, rz = C.Transform.from_euler_xyz(0.3, 0, 0), C.Transform.from_euler_xyz(0, 0, 0.3)
    np.testing.assert_allclose(C.Transform.from_euler_xyz(0.3, 0, 0.3).R, rz.R @ rx.R)
    with pytest.raises(ValueError, match="orthonormal"):
        C.Transform(rotation=[[1, 0.1, 0], [0, 1, 0], [0, 0, 1]])
    with pytest.raises(ValueError, match="orthonormal"):
        C.Transform(rotation=np.diag([1.0, 1.0, -1.0]))


# ------------------------------------------------------------------------------ references


def test_known_values():
    assert C.Box((0.3, 0.2, 0.1)).sdf([[0.5, 0, 0], [0, 0, 0]]) == pytest.approx([0.2, -0.1])
    assert C.Box((0.1, 0.1, 0.1)).sdf([[0.4, 0.5, 0.1]])[0] == pytest.approx(0.5)
    assert C.Sphere(0.3).sdf([[0, 0.5, 0]])[0] == pytest.approx(0.2)
    assert C.Capsule(0.1, 0.3).sdf([[0, 0, 0.6], [0.3, 0, 0.2]]) == pytest.approx([0.2, 0.2])
    assert C.Cylinder(0.2, 0.3).sdf([[0.5, 0, 0], [0, 0, -0.4], [0.1, 0, 0]]) == pytest.approx(
        [0.3, 0.1, -0.1])
    assert C.Cylinder(0.2, 0.3).sdf([[0.5, 0, 0.7]])[0] == pytest.approx(0.5)
    assert C.RoundedBox((0.3, 0.2, 0.1), 0.05).sdf([[0.5, 0.4, 0]])[0] == pytest.approx(
        math.hypot(0.25, 0.25) - 0.05)
    plane = C.Plane((0, 0, 2.0), 0.1)
    assert plane.normal == (0, 0, 1)
    assert plane.sdf([[3, 4, 0.5], [0, 0, 0]]) == pytest.approx([0.4, -0.1])


def test_hollow_cylinder_regions(uploaded):
    ri, ro, h, t = 0.3, 0.35, 0.3, 0.05
    drum = PRIMS["hollow_cylinder"]
    local = np.array([
        [0, 0, 0],  # cavity centre: free, 0.25 m above the bottom's top face
        [0.5 * (ri + ro), 0, 0],  # in the wall
        [0, 0, -h + 0.5 * t],  # in the bottom plate
        [0, 0, h + 0.01],  # just past the open end on the axis: free
        [0, 0, -h - 0.02],  # beyond the bottom: outside
        [0, 0.5, 0],  # outside the wall
    ])
    expected = [min(ri, h - t), -0.5 * (ro - ri), -0.5 * t, math.hypot(ri, 0.01), 0.02,
                0.5 - ro]
    world = POSE.apply(local)
    np.testing.assert_allclose(drum.sdf(world), expected, atol=1e-12)
    cset, arr = uploaded
    d, g = C.query_collider(arr, NAMES.index("hollow_cylinder"), world)
    np.testing.assert_allclose(d, expected, atol=TOL)
    assert d[0] > 0 and d[1] < 0 and d[2] < 0 and d[3] > 0 and d[4] > 0
    # In the cavity the nearest solid is the bottom: gradient points along local +z.
    np.testing.assert_allclose(POSE.inverse().apply_vectors(g[:1]), [[0, 0, 1]], atol=TOL)


# ------------------------------------------------------------------------------ Taichi vs numpy


@pytest.mark.parametrize("name", NAMES)
def test_taichi_matches_numpy(uploaded, rng, name):
    cset, arr = uploaded
    shape = ALL[name]
    p = _sample(shape, rng)
    d, g = C.query_collider(arr, NAMES.index(name), p)
    dn, gn = shape.sdf_and_grad(p)
    assert np.abs(d - dn).max() < TOL
    assert np.abs(g - gn).max() < TOL
    assert np.abs(np.linalg.norm(g, axis=1) - 1).max() < TOL
    assert (dn < 0).mean() > 0.02 and (dn > 0).mean() > 0.02  # both sides were sampled


@pytest.mark.parametrize("name", list(PRIMS))
def test_gradient_is_finite_difference_and_eikonal(rng, name):
    shape = PRIMS[name]
    p = _sample(shape, rng, n=2000)
    g = shape.sdf_grad(p)
    fd = _fd_grad(shape, p)
    # Stencils straddling the medial axis or a zero-measure kink are rare, not absent.
    close = np.linalg.norm(fd - g, axis=1) < 1e-5
    assert close.mean() > 0.98
    unit = np.abs(np.linalg.norm(fd, axis=1) - 1) < 1e-5
    assert unit.mean() > 0.98


@pytest.mark.parametrize("name", list(PRIMS))
def test_rigid_transform_respected(uploaded, rng, name):
    cset, arr = uploaded
    q = _sample(PRIMS_ID[name], rng, n=1000)
    d_id, g_id = C.query_collider(arr, NAMES.index(f"{name}_id"), q)
    d_po, g_po = C.query_collider(arr, NAMES.index(name), POSE.apply(q))
    np.testing.assert_allclose(d_po, d_id, atol=TOL)
    np.testing.assert_allclose(g_po, POSE.apply_vectors(g_id), atol=10 * TOL)
    np.testing.assert_allclose(PRIMS[name].sdf(POSE.apply(q)), PRIMS_ID[name].sdf(q), atol=1e-12)


# ------------------------------------------------------------------------------ CSG


def test_csg_values_are_min_max_of_parts(rng):
    a, b, c = C.Box((0.3, 0.2, 0.1), POSE), C.Sphere(0.25), C.Capsule(0.1, 0.3, POSE)
    p = rng.uniform(-0.6, 0.6, (2000, 3))
    da, db, dc = a.sdf(p), b.sdf(p), c.sdf(p)
    np.testing.assert_allclose(C.union(a, b, c).sdf(p), np.minimum(np.minimum(da, db), dc))
    np.testing.assert_allclose(C.intersection(a, b).sdf(p), np.maximum(da, db))
    np.testing.assert_allclose(C.subtract(a, b).sdf(p), np.maximum(da, -db))
    # The subtracted operand's gradient is negated where it is the active one.
    sel = -db > da
    np.testing.assert_allclose(C.subtract(a, b).sdf_grad(p)[sel], -b.sdf_grad(p)[sel])
    # A CSG node's transform moves its children.
    moved = C.union(a, b, transform=POSE)
    np.testing.assert_allclose(moved.sdf(p), C.union(a.transformed(POSE),
                                                     b.transformed(POSE)).sdf(p), atol=1e-12)
    np.testing.assert_allclose(moved.sdf(p), C.union(a, b).transformed(POSE).sdf(p), atol=1e-12)


def test_csg_stack_depth_limit():
    s = C.Sphere(0.1)
    for _ in range(C.MAX_STACK):
        s = C.subtract(C.Sphere(0.2), s)  # right-nested: one more stack slot per level
    with pytest.raises(ValueError, match="stack"):
        C.ColliderSet.from_colliders([C.Collider(s)])
    flat = C.union(*[C.Sphere(0.1, C.Transform((0.1 * i, 0, 0))) for i in range(20)])
    C.ColliderSet.from_colliders([C.Collider(flat)])  # packed as a binary fold: depth 2


# ------------------------------------------------------------------------------ grids


def test_grid_from_box_mesh_matches_analytic_box(rng):
    h = GRID.voxel_size
    box = C.Box((0.3, 0.2, 0.15), POSE)
    p = POSE.apply(rng.uniform(-0.36, 0.36, (4000, 3)))
    dg, db = GRID.sdf(p), box.sdf(p)
    assert np.abs(dg - db).max() < h
    assert np.all(dg[db < -h] < 0) and np.all(dg[db > h] > 0)
    # At the nodes the values are exact distances, up to the ray shift of the sign.
    lo = np.asarray(GRID.origin)
    nodes = np.stack(np.meshgrid(*[lo[i] + h * np.arange(n) for i, n in enumerate(GRID.dims)],
                                 indexing="ij"), -1).reshape(-1, 3)
    np.testing.assert_allclose(GRID.values.reshape(-1), box.sdf(POSE.apply(nodes)), atol=1e-7)


def test_grid_taichi_trilinear_inside_and_outside_grid(uploaded, rng):
    cset, arr = uploaded
    lo, hi = GRID.aabb()
    p = rng.uniform(lo - 0.3, hi + 0.3, (3000, 3))  # many points beyond the grid box
    d, g = C.query_collider(arr, NAMES.index("grid"), p)
    dn, gn = GRID.sdf_and_grad(p)
    np.testing.assert_allclose(d, dn, atol=TOL)
    np.testing.assert_allclose(g, gn, atol=TOL)
    # Far outside, the value still grows like the distance to the box.
    far = POSE.apply([[2.0, 0, 0]])
    assert C.query_collider(arr, NAMES.index("grid"), far)[0][0] == pytest.approx(1.7, abs=0.02)


def test_grid_from_open_mesh_raises_one_line_error():
    m = BOX_MESH.copy()
    m.update_faces(np.arange(len(m.faces)) != 0)
    with pytest.raises(ValueError, match="watertight") as err:
        C.GridSDF.from_mesh(m, voxel_size=0.05)
    assert "\n" not in str(err.value)


def test_mesh_signed_distance_by_winding_number(rng):
    ico = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    p = rng.uniform(-0.4, 0.4, (800, 3))
    d = C.mesh_signed_distance(ico, p)
    exact = np.linalg.norm(p, axis=1) - 0.3
    assert np.abs(d - exact).max() < 0.01  # faceting of a 320-face sphere
    inverted = ico.copy()
    inverted.invert()
    np.testing.assert_allclose(C.mesh_signed_distance(inverted, p), d, atol=1e-12)
    grid = C.GridSDF.from_mesh(ico, voxel_size=0.03)
    np.testing.assert_allclose(grid.sdf(p[np.abs(d) > 0.03]), d[np.abs(d) > 0.03], atol=0.03)


# ------------------------------------------------------------------------------ meshes


def _rounded_box_volume(he, r):
    a, b, c = np.asarray(he) - r
    return (8 * a * b * c + 8 * r * (a * b + b * c + c * a) + 2 * math.pi * r**2 * (a + b + c)
            + 4 / 3 * math.pi * r**3)


VOLUMES = {
    "box": 8 * 0.3 * 0.2 * 0.1,
    "rounded_box": _rounded_box_volume((0.3, 0.2, 0.15), 0.05),
    "sphere": 4 / 3 * math.pi * 0.3**3,
    "capsule": math.pi * 0.1**2 * 0.6 + 4 / 3 * math.pi * 0.1**3,
    "cylinder": math.pi * 0.2**2 * 0.6,
    "hollow_cylinder": math.pi * (0.35**2 * 0.6 - 0.3**2 * 0.55),
}


@pytest.mark.parametrize("name", list(VOLUMES))
def test_primitive_mesh_on_zero_level_set(name):
    shape = PRIMS[name]
    m = shape.mesh(resolution=48)
    assert isinstance(m, trimesh.Trimesh) and m.is_watertight and m.is_winding_consistent
    assert np.abs(shape.sdf(m.vertices)).max() < 1e-9
    # Inscribed polyhedra lose a little volume; outward winding gives a positive one.
    assert m.volume == pytest.approx(VOLUMES[name], rel=0.02)
    assert np.all(m.vertices >= shape.aabb()[0] - 1e-9)
    assert np.all(m.vertices <= shape.aabb()[1] + 1e-9)


def test_plane_mesh_patch():
    plane = PRIMS["plane"]
    m = plane.mesh(size=6.0)
    assert m.area == pytest.approx(36.0)
    assert np.abs(plane.sdf(m.vertices)).max() < 1e-9
    np.testing.assert_allclose(m.face_normals, plane.sdf_grad(m.triangles_center), atol=1e-9)


@pytest.mark.parametrize("name", ["subtraction", "intersection", "grid"])
def test_marching_mesh_of_csg_and_grid(name):
    shape = ALL[name]
    m = shape.mesh()
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    assert np.abs(shape.sdf(m.vertices)).max() < 1e-4
    # Monte-Carlo volume of the solid in its AABB.
    lo, hi = shape.aabb()
    p = np.random.default_rng(0).uniform(lo, hi, (200_000, 3))
    vol = (shape.sdf(p) < 0).mean() * np.prod(hi - lo)
    assert m.volume == pytest.approx(vol, rel=0.03)


def test_unbounded_mesh_needs_bounds():
    s = C.union(C.Plane(), C.Sphere(0.2, C.Transform((0, 0, 0.1))))
    assert s.aabb() is None
    with pytest.raises(ValueError, match="bounds"):
        s.mesh()
    m = s.mesh(bounds=([-0.5, -0.5, -0.2], [0.5, 0.5, 0.5]), voxel_size=0.02)
    assert len(m.faces) > 0


def test_aabb_contains_the_solid(rng):
    for name, shape in ALL.items():
        box = shape.aabb()
        if name.startswith("plane"):
            assert box is None
            continue
        lo, hi = box
        p = rng.uniform(lo - 0.3, hi + 0.3, (4000, 3))
        inside = shape.sdf(p) < 0
        assert inside.any(), name
        assert np.all((p[inside] >= lo) & (p[inside] <= hi)), name


# ------------------------------------------------------------------------------ colliders


def test_collider_validation_and_friction_packing(uploaded):
    with pytest.raises(ValueError, match="friction"):
        C.Collider(C.Sphere(0.1), friction=-0.1)
    with pytest.raises(ValueError, match="static_friction"):
        C.Collider(C.Sphere(0.1), friction=0.5, static_friction=0.4)
    with pytest.raises(ValueError):
        C.HollowCylinder(0.4, 0.3, 0.3, 0.05)
    with pytest.raises(ValueError):
        C.RoundedBox((0.1, 0.1, 0.1), 0.2)
    col = C.Collider(C.Sphere(0.1), friction=0.4)
    assert col.mu_static == pytest.approx(0.5) and col.mu_kinetic == pytest.approx(0.4)
    cset, arr = uploaded
    assert arr.num_colliders == len(ALL)
    np.testing.assert_allclose(cset.coll_f[:, 1], 0.1 * np.arange(len(ALL)), atol=1e-7)
    np.testing.assert_allclose(cset.coll_f[:, 0], 0.125 * np.arange(len(ALL)), atol=1e-7)
    np.testing.assert_allclose(arr.coll_f.to_numpy(), cset.coll_f)


def test_query_is_min_over_colliders(uploaded, rng):
    cset, arr = uploaded
    p = rng.uniform(-1.0, 1.0, (3000, 3))
    d, g, idx = C.query(arr, p)
    dn, gn, idn = cset.sdf_and_grad(p)
    np.testing.assert_allclose(d, dn, atol=TOL)
    # Indices may differ only where two colliders tie within float32 precision.
    differ = np.nonzero(idx != idn)[0]
    chosen = [ALL[NAMES[idx[k]]].sdf(p[k : k + 1])[0] for k in differ]
    np.testing.assert_allclose(chosen, dn[differ], atol=TOL)
    np.testing.assert_allclose(g[idx == idn], gn[idx == idn], atol=TOL)
    assert len(differ) < 0.05 * len(p) and (idx >= 0).all()


def test_empty_set_and_update(ti_cpu, rng):
    empty = C.ColliderSet.from_colliders([]).upload()
    d, g, idx = C.query(empty, rng.normal(size=(5, 3)))
    assert np.all(d > 1e29) and np.all(idx == -1)
    col = C.Collider(C.Box((0.2, 0.2, 0.2)))
    arr = C.ColliderSet.from_colliders([col]).upload()
    p = rng.uniform(-1, 1, (500, 3))
    moved = C.ColliderSet.from_colliders([col.transformed(POSE)])
    arr.update(moved)
    np.testing.assert_allclose(C.query(arr, p)[0], moved.sdf_and_grad(p)[0], atol=TOL)
    with pytest.raises(ValueError, match="shape"):
        arr.update(C.ColliderSet.from_colliders([col, col]))


def test_colliders_reexports_the_geometry_shapes():
    # Scenes and the solver's tests build colliders from colliders.Plane etc.: the names
    # must stay the very classes of taichi_garment.geometry, not copies.
    from taichi_garment import geometry

    for name in geometry.__all__:
        if name not in ("DIRECTION_EPS", "IDENTITY"):
            assert getattr(C, name) is getattr(geometry, name), name
