"""Crossing diagnostics, complete contact lists, stretch, free fall and input checks."""

import numpy as np
import pytest
from physics_helpers import grid_cloth, run

import taichi_garment as tg
from taichi_garment import kernels
from taichi_garment.colliders import Collider, Plane
from taichi_garment.diagnostics import count_crossings, mesh_edges, model_crossings
from taichi_garment.garments import GarmentCategory, make_garment, material_for
from taichi_garment.solver import Solver, SolverConfig

G = 9.81


def _two_triangles(offset):
    """Triangle A in the z = 0 plane and triangle B standing across it, B's vertical edge
    shifted by ``offset`` (m) along x."""
    x = np.array(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2 + offset, 0.2, -0.5], [0.2 + offset, 0.2, 0.5],
         [0.2 + offset, 2.0, 0.0]], dtype=np.float64,
    )  # fmt: skip
    tris = np.array([[0, 1, 2], [3, 4, 5]])
    return x, tris


def test_crossing_count_finds_a_known_crossing_and_nothing_in_a_clean_stack():
    x, tris = _two_triangles(0.0)
    c = count_crossings(x, tris, np.array([0, 0, 0, 1, 1, 1]))
    # Two intersecting triangles: B's edge (3,4) pierces A and A's edge (1,2) pierces B.
    assert c.count == 2 and c.between_garments == 2
    assert {tuple(e) for e in c.edges} == {(1, 2), (3, 4)}
    x_far, _ = _two_triangles(5.0)
    assert count_crossings(x_far, tris).count == 0
    v0, f0 = grid_cloth(10, 0.3)
    v1, f1 = grid_cloth(10, 0.3, origin=(0.05, 0.02, 0.004))
    stack = np.concatenate([v0, v1])
    faces = np.concatenate([f0, f1 + len(v0)])
    assert count_crossings(stack, faces).count == 0
    # Push one vertex of the upper sheet through the lower one: its edges now cross.
    stack[len(v0) + 44, 2] = -0.004
    assert count_crossings(stack, faces).count > 0


def test_an_edge_through_its_own_and_another_garment_counts_between_garments():
    # Edges PQ and PR (garment 1) pierce triangle A (garment 0) and triangle B (their own
    # garment): two crossing edges, between garments, reported with A, in any order.
    x = np.array(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0],  # A, z = 0
         [0, 0, 0.5], [1, 0, 0.5], [0, 1, 0.5],  # B, z = 0.5
         [0.2, 0.2, -1], [0.2, 0.2, 1], [0.3, 0.3, 1]], dtype=np.float64,  # P, Q, R
    )  # fmt: skip
    garment = np.array([0, 0, 0, 1, 1, 1, 1, 1, 1])
    for order in ([0, 1, 2], [2, 1, 0]):
        tris = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8]])[order]
        c = count_crossings(x, tris, garment)
        assert c.count == 2 and c.between_garments == 2 and c.self_crossings == 0
        assert c.edges.tolist() == [[6, 7], [6, 8]]
        assert all(list(tris[t]) == [0, 1, 2] for t in c.triangles)


def test_disabled_garments_are_not_counted():
    x, tris = _two_triangles(0.0)
    enabled = np.array([True, True, True, False, False, False])
    assert count_crossings(x, tris, enabled=enabled).count == 0


def test_free_fall_error_is_the_integrators_lag_and_shrinks_with_substeps(ti_cpu):
    errors = []
    for substeps in (10, 40, 100):
        b = tg.ModelBuilder()
        v, f = grid_cloth(6, 0.2, origin=(0, 0, 1.0))
        b.add_cloth(v, f)
        model = b.finalize()
        state, control = model.state(), model.control()
        run(Solver(model, SolverConfig(substeps=substeps)), state, control, 30)
        t = 0.5
        drop = 1.0 - state.positions()[:, 2].astype(np.float64)
        lag = G * (1 / 60 / substeps) * t / 2  # semi-implicit Euler: g h t / 2
        error = np.abs(drop - G * t * t / 2).max()
        assert error <= lag * 1.05 + 2e-5, (substeps, error, lag)
        errors.append(error)
    assert errors[0] > errors[1] > errors[2]


def _falling_sheet(config: SolverConfig, frames: int):
    """(substeps per frame, end positions (N,3) m) of a sheet falling from 1 m onto a
    plane for ``frames`` frames."""
    b = tg.ModelBuilder()
    b.add_cloth(*grid_cloth(30, 0.3, origin=(-0.15, -0.15, 1.0)))
    b.add_collider(Collider(Plane((0, 0, 1), 0.0), friction=0.6))
    model = b.finalize()
    state, control = model.state(), model.control()
    solver = Solver(model, config)
    per_frame = []
    for _ in range(frames):
        before = solver.substep_count
        solver.step(state, state, control, 1 / 60)
        per_frame.append(solver.substep_count - before)
    return per_frame, state.positions()


def test_fast_garments_take_more_substeps_and_replay_identically(ti_cpu):
    cfg = SolverConfig(max_substeps=120)
    per_frame, x = _falling_sheet(cfg, 60)
    # travel per substep <= 0.08 of the contact distance (0.8 x 10 mm edges): 40 while
    # slower than 1.6 m/s, up to ~114 as the fall reaches 4.4 m/s, 40 again at rest.
    assert per_frame[0] == 40 and max(per_frame) > 80 and per_frame[-1] == 40
    assert all(40 <= k <= 120 for k in per_frame)
    again, x2 = _falling_sheet(cfg, 60)
    assert again == per_frame and np.array_equal(x, x2)
    fixed, _ = _falling_sheet(SolverConfig(), 5)
    assert fixed == [40] * 5  # off by default
    with pytest.raises(ValueError, match="max_substeps"):
        SolverConfig(substeps=40, max_substeps=20)


def _corner_lift(long_range: bool) -> float:
    n = 25
    v, f = grid_cloth(n, 0.5, origin=(0, 0, 0.01))
    b = tg.ModelBuilder()
    b.add_cloth(v, f)
    model = b.finalize()
    state, control = model.state(), model.control()
    solver = Solver(model, SolverConfig(long_range_attachments=long_range))
    g = control.add_gripper(speed=0.5)
    control.grasp(g, state, v[0], radius=1e-3)
    control.move_to(g, v[0] + (0, 0, 0.8))
    edges = mesh_edges(f)
    rest = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    strains = []
    for frame in range(150):
        run(solver, state, control, 1)
        if frame >= 120:  # the last 0.5 s, at rest after the lift
            x = state.positions()
            strains.append((np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1) / rest)
                           .max() - 1)
    # The mean over frames: one frame's largest edge moved by 10 % with float rounding
    # alone (fast math or not, or the same sums compiled from other code).
    return float(np.mean(strains))


def test_long_range_attachments_bound_the_stretch_of_a_corner_lift(ti_cpu):
    free, tethered = _corner_lift(False), _corner_lift(True)
    # At rest after the lift, default settings: 4.7 % without, 3.5-3.8 % with. Not yet
    # the bound at every frame: the peaks during the lift are 12.1 % and 6.0 %.
    assert tethered < 0.045
    assert tethered < 0.85 * free


# The crumple bursts open at metres per second: substeps move particles further than
# any list margin, and the solver says so (Solver.stats.missed); not what this tests.
@pytest.mark.filterwarnings("ignore:cloth contact")
def test_neighbour_lists_grow_instead_of_dropping(ti_cpu):
    # A dense crumple: many partners per particle, more than the initial rows hold.
    rng = np.random.default_rng(0)
    v, f = grid_cloth(20, 0.4)
    v = v * 0.15 + rng.normal(0, 0.004, v.shape) + (0, 0, 0.05)
    b = tg.ModelBuilder()
    b.add_cloth(v, f, rest_vertices=grid_cloth(20, 0.4)[0])
    b.add_collider(Collider(Plane((0, 0, 1), 0.0)))
    model = b.finalize()
    state, control = model.state(), model.control()
    solver = Solver(model)
    run(solver, state, control, 2)
    assert solver.stats.longest_list > 32 and solver.stats.regrowths >= 1
    assert solver.neighbor_overflow() == 0


def _brute_force_partners(model, x, margin):
    """Every listed pair by the rule itself: enabled particles closer than
    2 max(r_i, r_j) + margin (+ kernels.LIST_SLACK), of different garments or, in one
    garment, neither joined by a spring nor closer than that contact distance at rest."""
    d = model.data
    r, g, rest = d.contact_radius, d.particle_garment, d.rest_positions
    reach = 2.0 * np.maximum(r[:, None], r[None, :])
    dist = np.linalg.norm(x[:, None] - x[None, :], axis=2)
    rest_dist = np.linalg.norm(rest[:, None] - rest[None, :], axis=2)
    same = g[:, None] == g[None, :]
    ok = (dist < reach + margin + kernels.LIST_SLACK) & ~(same & (rest_dist < reach))
    np.fill_diagonal(ok, False)
    off, idx = d.contact_exclusion_offsets, d.contact_exclusion_indices
    for i in range(len(x)):
        ok[i, idx[off[i] : off[i + 1]]] = False
    return [set(np.flatnonzero(row)) for row in ok]


def _crumpled_coarse_and_fine_sheets_listed():
    """(model, state, control, solver) of a coarse and a fine sheet crumpled into each
    other, with the solver's neighbour lists built once (a full build)."""
    rng = np.random.default_rng(1)
    b = tg.ModelBuilder()
    for n, size in ((9, 0.24), (14, 0.12)):
        v, f = grid_cloth(n, size)
        b.add_cloth(v * 0.5 + rng.normal(0, 0.01, v.shape) + (0, 0, 0.1), f, rest_vertices=v)
    model = b.finalize()
    state, control = model.state(), model.control()
    solver = Solver(model)
    control.sync()  # the enabled flags the build reads
    solver._build_neighbors(state.x, control)
    return model, state, control, solver


def test_neighbour_lists_hold_exactly_the_pairs_in_reach_from_both_ends(ti_cpu):
    # A coarse and a fine sheet crumpled into each other: each pair is found once, by its
    # particle of larger radius, and added to the other's list (kernels._owns); the lists
    # must equal the rule's pairs, row by row, sorted.
    model, state, control, solver = _crumpled_coarse_and_fine_sheets_listed()
    counts, rows = solver._nbr_count.to_numpy(), solver._nbr.to_numpy()
    expected = _brute_force_partners(model, state.positions().astype(np.float64),
                                     solver.config.contact_margin)
    assert sum(len(e) for e in expected) > 100  # the crumple has contacts to find
    for i, want in enumerate(expected):
        row = rows[i, : counts[i]]
        assert list(row) == sorted(want), i


def test_a_partial_build_remakes_the_moved_rows_and_lists_what_a_full_build_does(ti_cpu):
    # The coarse and fine sheets crumpled into each other; the fine one then moves 8 mm
    # (more than the kept drift, less than its reach), the coarse one stays: a partial
    # build makes only the fine sheet's rows anew, and every row must hold exactly the
    # rule's pairs at the new positions, as a full build's would.
    model, state, control, solver = _crumpled_coarse_and_fine_sheets_listed()
    x = state.positions()
    fine = model.garment_slice(1)
    x[fine] += np.float32(0.008) * np.array([0.6, 0.0, -0.8], np.float32)
    state.set_positions(x)
    solver._build_neighbors(state.x, control, partial=True)
    assert solver.stats.builds == 2 and solver.stats.partial_builds == 1
    moved = solver._moved.to_numpy().astype(bool)
    assert moved[fine].all() and not moved[model.garment_slice(0)].any()
    counts, rows = solver._nbr_count.to_numpy(), solver._nbr.to_numpy()
    expected = _brute_force_partners(model, x.astype(np.float64),
                                     solver.config.contact_margin)
    across = sum(len(e - set(range(fine.start, fine.stop))) for e in expected[fine])
    assert across > 20  # pairs between the sheets, found from the moved side
    for i, want in enumerate(expected):
        assert list(rows[i, : counts[i]]) == sorted(want), i


def test_partial_builds_change_the_cost_never_the_result(ti_cpu, monkeypatch):
    # The yanked sheet moves, the other one stays: most builds remake only the moving
    # rows. Builds that remake every row must give the same motion bit for bit.
    x, stats = _corner_yanked_over_a_sheet(0.006, "partitioned")
    assert stats.partial_builds > stats.builds // 2 and stats.missed == 0
    full = Solver._build_neighbors
    monkeypatch.setattr(Solver, "_build_neighbors",
                        lambda self, x, control, margin=None, partial=False:
                        full(self, x, control, margin))
    x_full, stats_full = _corner_yanked_over_a_sheet(0.006, "partitioned")
    assert stats_full.partial_builds == 0
    np.testing.assert_array_equal(x, x_full)


def test_spread_blocks_are_compact_patches_covering_every_particle_once(ti_cpu):
    from taichi_garment.solver import SPREAD_BLOCK_PARTICLES, spread_blocks

    b = tg.ModelBuilder()
    b.add_cloth(*grid_cloth(40, 1.0))  # 25 mm edges: 1 m across, 1,600 particles
    b.add_cloth(*grid_cloth(10, 0.05))
    model = b.finalize()
    spread, starts = spread_blocks(model.data)
    assert sorted(spread) == list(range(model.num_particles))
    rest, garment = model.data.rest_positions, model.data.particle_garment
    for lo, hi in zip(starts[:-1], starts[1:]):
        block = spread[lo:hi]
        assert 1 <= block.size <= SPREAD_BLOCK_PARTICLES
        if garment[block[0]] == 0:  # a patch, not a strip: about 8 x 8 of its 25 mm edges
            assert np.ptp(rest[block], axis=0).max() <= 12 * 0.025
        assert len(set(garment[block])) == 1


def test_state_or_control_of_another_model_is_refused(ti_cpu):
    def model_of(n):
        b = tg.ModelBuilder()
        b.add_cloth(*grid_cloth(n, 0.2))
        return b.finalize()

    big, small = model_of(20), model_of(6)
    solver = Solver(big)
    with pytest.raises(ValueError, match="another Model"):
        solver.step(small.state(), small.state(), big.control(), 1 / 60)
    with pytest.raises(ValueError, match="another Model"):
        state = big.state()
        solver.step(state, state, small.control(), 1 / 60)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), 0.0, -1.0])
def test_gripper_speed_and_grasp_radius_must_be_positive_and_finite(ti_cpu, bad):
    b = tg.ModelBuilder()
    b.add_cloth(*grid_cloth(6, 0.2))
    model = b.finalize()
    state, control = model.state(), model.control()
    with pytest.raises(ValueError, match="speed"):
        control.add_gripper(speed=bad)
    g = control.add_gripper()
    with pytest.raises(ValueError, match="radius"):
        control.grasp(g, state, (0, 0, 0), radius=bad)
    with pytest.raises(ValueError, match="speed"):
        control.move_to(g, (0, 0, 1), speed=bad)


@pytest.mark.parametrize("field", ["density", "thickness", "friction", "damping"])
def test_material_values_must_be_finite(field):
    with pytest.raises(ValueError, match=field):
        tg.ClothMaterial(**{field: float("inf")})
    with pytest.raises(ValueError, match=field):
        tg.ClothMaterial(**{field: float("nan")})


def _sheets_on_the_floor(*sheets):
    """(model, state, control) of grid sheets (n, size m, origin m), one garment each,
    above a floor plane at z = 0."""
    b = tg.ModelBuilder()
    for n, size, origin in sheets:
        b.add_cloth(*grid_cloth(n, size, origin=origin))
    b.add_collider(Collider(Plane((0, 0, 1), 0.0)))
    model = b.finalize()
    return model, model.state(), model.control()


def test_model_crossings_of_a_settled_two_sheet_drop_is_zero(ti_cpu):
    model, state, control = _sheets_on_the_floor(
        (16, 0.4, (-0.2, -0.2, 0.03)), (16, 0.4, (-0.15, -0.15, 0.1)))
    run(Solver(model), state, control, 40)
    assert model_crossings(model, state.positions()).count == 0


@pytest.mark.parametrize("category", [c.value for c in GarmentCategory])
def test_every_category_dropped_on_its_side_does_not_cross_itself(ti_cpu, category):
    # The drop: 90 deg tilt (the garment stands on a seam or edge), 5 cm above a
    # plane, default settings, 2 s. At the old 10 x 2 substeps 43-272 edges crossed.
    mesh = make_garment(category, seed=0)
    stand = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    v = np.asarray(mesh.vertices, dtype=np.float64) @ stand.T
    v[:, 2] += 0.05 - v[:, 2].min()
    b = tg.ModelBuilder()
    b.add_cloth(v, mesh.triangles, material_for(category), name=category)
    b.add_collider(Collider(Plane((0, 0, 1), 0.0), friction=0.6))
    model = b.finalize()
    state, control = model.state(), model.control()
    run(Solver(model), state, control, 120)
    x = state.positions()
    assert x[:, 2].max() < v[:, 2].max() - 0.05  # it fell over
    assert model_crossings(model, x).count == 0


def test_cloth_contact_conserves_momentum(ti_cpu):
    # Weightless: a fine sheet thrown at 1 m/s onto a coarse one at rest. Its particles
    # have a contact or two each, the coarse ones many: each particle's sum averaged by
    # its own count pushed the coarse sheet back with half the momentum (49 % lost).
    b = tg.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    b.add_cloth(*grid_cloth(20, 0.3, origin=(-0.15, -0.15, 0.0)))
    b.add_cloth(*grid_cloth(12, 0.06, origin=(-0.03, -0.03, 0.03)))
    model = b.finalize()
    state, control = model.state(), model.control()
    fine = slice(20 * 20, None)
    v = state.velocities()
    v[fine, 2] = -1.0
    state.set_velocities(v)
    mass = 1.0 / model.inv_mass_d.to_numpy()[: model.num_particles, None]
    before = (mass * state.velocities()).sum(axis=0)
    run(Solver(model), state, control, 30)
    after = (mass * state.velocities()).sum(axis=0)
    x = state.positions()
    assert x[fine, 2].min() > x[: 20 * 20, 2].max()  # they met and the fine one stayed above
    assert np.linalg.norm(after - before) < 0.01 * np.linalg.norm(before)


def test_a_fine_sheet_does_not_fall_through_a_coarse_one(ti_cpu):
    # Glove-like 6 mm edges on dress-like 27 mm edges: with the contact distance r_i + r_j
    # (13 mm) the fine particles fell through the 19 mm gaps of the coarse grid; the
    # coarser sheet's spacing must decide (2 max(r_i, r_j)).
    b = tg.ModelBuilder()
    b.add_cloth(*grid_cloth(15, 0.378, origin=(-0.19, -0.19, 0.01)))
    b.add_cloth(*grid_cloth(16, 0.09, origin=(-0.045, -0.045, 0.06)))
    b.add_collider(Collider(Plane((0, 0, 1), 0.0), friction=0.6))
    model = b.finalize()
    state, control = model.state(), model.control()
    run(Solver(model), state, control, 60)
    x = state.positions()
    coarse, fine = x[: 15 * 15], x[15 * 15 :]
    assert fine[:, 2].min() > coarse[:, 2].max() + 0.005
    assert model_crossings(model, x).count == 0


def _corner_yanked_over_a_sheet(margin, schedule, gap=0.03, frames=24):
    """(positions, ContactStats) after the top one of two stacked sheets (``gap`` m above
    the other) was yanked by one corner at 2 m/s across it (list margin ``margin`` m)."""
    model, state, control = _sheets_on_the_floor(
        (12, 0.3, (-0.15, -0.15, 0.01)), (12, 0.3, (-0.12, -0.12, 0.01 + gap)))
    solver = Solver(model, SolverConfig(spring_schedule=schedule, contact_margin=margin))
    run(solver, state, control, 6)
    gripper = control.add_gripper(speed=2.0)
    control.grasp(gripper, state, state.positions()[model.garment_slice(1)][0], radius=0.01)
    control.follow(gripper, [(0.0, 0.0, 0.06), (0.3, 0.3, 0.04)])
    run(solver, state, control, frames)
    return state.positions(), solver.stats


@pytest.mark.parametrize("schedule", ["serial", "partitioned", "colored"])
def test_the_list_margin_changes_the_cost_never_the_result(ti_cpu, schedule):
    # Valid lists hold every pair in reach, only pairs in contact act (summed in index
    # order), and a substep whose contact passes read positions its lists were not valid
    # for runs again: the margin must not change a result. Before that rule a 1 mm margin
    # ended up to ~9 mm away from 6 mm (springs and tethers move particles further within
    # a substep than the free substep the check before it bounds).
    runs = {m: _corner_yanked_over_a_sheet(m, schedule) for m in (0.001, 0.006, 0.02)}
    reference = runs[0.006][0]
    for margin, (x, stats) in runs.items():
        np.testing.assert_array_equal(x, reference, err_msg=f"margin {margin}")
        assert stats.missed == 0
    small, default, large = (runs[m][1] for m in (0.001, 0.006, 0.02))
    assert small.redos > 0 and small.widened > 0
    assert large.builds < default.builds < small.builds


def test_sheets_started_inside_each_others_reach_end_the_same_at_any_margin(ti_cpu):
    # Sheets started 20 mm apart, inside their ~24 mm contact distance, are thrown apart
    # at several m/s: substeps close particles in by more than a 1 or 6 mm margin within
    # themselves and run again on wider lists, still the same motion bit for bit.
    reference, stats = _corner_yanked_over_a_sheet(0.006, "serial", gap=0.02, frames=12)
    assert stats.widened > 0 and stats.missed == 0
    for margin in (0.001, 0.02):
        x, stats = _corner_yanked_over_a_sheet(margin, "serial", gap=0.02, frames=12)
        np.testing.assert_array_equal(x, reference, err_msg=f"margin {margin}")
        assert stats.missed == 0


def test_a_grasp_never_snaps_a_stretched_garment_back(ti_cpu):
    # A weightless sheet stretched 10 % (as a pile can press one) grasped by a corner:
    # tethers at the rest distance pulled its far particles back within one substep and
    # the first frame diverged (45 m/s); tethers no shorter than the distance at the grasp
    # leave the springs' own pull (7.5 m/s).
    v, f = grid_cloth(20, 0.4, origin=(0, 0, 0.5))
    b = tg.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    b.add_cloth(v, f)
    model = b.finalize()
    x = np.asarray(v) * [1.1, 1.1, 1.0]
    state, control = model.state(positions=x), model.control()
    solver = Solver(model)
    g = control.add_gripper(speed=0.5)
    control.grasp(g, state, x[0], radius=1e-3)
    solver.step(state, state, control, 1 / 60)
    assert solver.max_speeds(state, control).max() < 15.0
    control.sync()
    far = control.tether >= 0
    anchor = x[control.tether[far]]
    assert np.all(control.tether_length[far] >= np.linalg.norm(x[far] - anchor, axis=1) - 1e-6)


def test_device_crossing_flags_are_the_exact_counts_edges(ti_cpu):
    # Two sheets crumpled into each other (crossing often), then with one disabled.
    from taichi_garment.crossing_guard import CrossingFlags

    rng = np.random.default_rng(2)
    b = tg.ModelBuilder()
    for n, size in ((9, 0.24), (14, 0.12)):
        v, f = grid_cloth(n, size)
        b.add_cloth(v * 0.5 + rng.normal(0, 0.01, v.shape), f, rest_vertices=v)
    model = b.finalize()
    state, control = model.state(), model.control()
    flags = CrossingFlags(model.data.rest_positions, model.data.triangles)
    for enabled in ([True, True], [True, False]):
        control.set_garment_enabled(1, enabled[1])
        control.sync()
        exact = model_crossings(model, state.positions(), control.garment_enabled)
        assert exact.count > 0
        assert flags.update(state.x, control.enabled_d) == exact.count  # none kept before
        assert flags.crossing().tolist() == exact.edges.tolist()
    flags.keep()
    assert flags.update(state.x, control.enabled_d) == 0  # no new ones since the keep
    # A vertex pulled 1 m away: its triangles span more cells than any grid lists them
    # in, and are tested by every edge; a NaN takes its edges and triangles out.
    x = state.positions()
    x[5] += 1.0
    state.set_positions(x)
    exact = model_crossings(model, x, control.garment_enabled)
    assert flags.update(state.x, control.enabled_d) >= 0
    assert flags.crossing().tolist() == exact.edges.tolist()
    x[5] = np.nan
    state.set_positions(x)
    assert flags.update(state.x, control.enabled_d) >= 0


def _sheet_thrown_through_a_sheet(speed, guard):
    """(positions, solver) after a small sheet thrown down at ``speed`` m/s onto a larger
    one lying on the floor, 10 frames at 10 substeps."""
    model, state, control = _sheets_on_the_floor(
        (10, 0.2, (-0.1, -0.1, 0.02)), (8, 0.12, (-0.06, -0.06, 0.08)))
    v = state.velocities()
    v[model.garment_slice(1), 2] = -speed
    state.set_velocities(v)
    solver = Solver(model, SolverConfig(substeps=10, crossing_guard=guard))
    run(solver, state, control, 10)
    return state.positions(), solver


def test_the_crossing_guard_runs_a_frame_that_crossed_again_with_more_substeps(ti_cpu):
    # At 30 m/s a substep of 1/600 s carries the sheet 5 cm, through the other.
    x, solver = _sheet_thrown_through_a_sheet(30.0, guard=False)
    assert model_crossings(solver.model, x).count > 20
    x, solver = _sheet_thrown_through_a_sheet(30.0, guard=True)
    assert model_crossings(solver.model, x).count == 0
    assert solver.stats.crossing_reruns >= 1 and solver.stats.crossings_kept == 0
    assert solver.substep_count > 100  # the frames run again took 2x or 4x the substeps
    again, _ = _sheet_thrown_through_a_sheet(30.0, guard=True)
    np.testing.assert_array_equal(again, x)  # reruns replay identically


def test_the_crossing_guard_changes_nothing_where_nothing_crosses(ti_cpu):
    x, solver = _sheet_thrown_through_a_sheet(3.0, guard=True)
    assert solver.stats.crossing_reruns == 0
    plain, _ = _sheet_thrown_through_a_sheet(3.0, guard=False)
    np.testing.assert_array_equal(x, plain)
