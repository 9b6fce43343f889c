"""Physics of the cloth engine, asserted with tolerances."""

import json
import pathlib
import pickle
import subprocess
import sys

import numpy as np
import pytest
from physics_helpers import grid_cloth, run

import taichi_garment as tg
from taichi_garment.colliders import Box, Collider, Plane, Transform
from taichi_garment.solver import SimulationDiverged, Solver, SolverConfig

G = 9.81


def floor(friction=0.6):
    return Collider(Plane(normal=(0, 0, 1), offset=0.0), friction=friction)


def test_import_does_not_initialise_taichi():
    code = "import taichi_garment as tg; assert not tg.is_initialized(); print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr


def test_json_benchmark_output_is_pure_json(checkout_env):
    # Taichi prints a banner and "Starting on arch" to stdout; --json consumers need JSON only.
    bench = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "cloth_step.py"
    out = subprocess.run(
        [sys.executable, str(bench), "--arch", "cpu", "--cloths", "1", "--seconds", "0.05",
         "--json"], capture_output=True, text=True, timeout=600, env=checkout_env,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    rows = json.loads(out.stdout)
    assert {r["contact"] for r in rows} == {True, False} and rows[0]["particles"] == 2025


def test_unknown_arch_is_one_line_error():
    with pytest.raises(ValueError, match="unknown arch 'tpu'"):
        tg.init("tpu")


def test_free_fall_matches_analytic(ti_cpu):
    b = tg.ModelBuilder()
    v, f = grid_cloth(6, 0.2, origin=(0, 0, 2.0))
    b.add_cloth(v, f)
    model = b.finalize()
    state, control = model.state(), model.control()
    solver = Solver(model)
    run(solver, state, control, 60)
    drop = 2.0 - state.positions()[:, 2]
    assert np.allclose(drop, G / 2, rtol=0.01)
    assert np.allclose(state.velocities()[:, 2], -G, rtol=0.01)


def test_cloth_comes_to_rest_on_box(ti_cpu):
    b = tg.ModelBuilder()
    v, f = grid_cloth(16, 0.3, origin=(-0.15, -0.15, 0.35))
    b.add_cloth(v, f, tg.ClothMaterial(thickness=0.004))
    box = Box(half_extents=(0.25, 0.25, 0.15), transform=Transform(position=(0, 0, 0.15)))
    b.add_collider(Collider(box, friction=0.8))
    b.add_collider(floor())
    model = b.finalize()
    state, control = model.state(), model.control()
    solver = Solver(model)
    run(solver, state, control, 90)
    x = state.positions()
    assert x[:, 2].min() > 0.30 + 0.004 - 1e-3  # on top, at its thickness
    assert np.abs(x[:, 2] - 0.304).max() < 0.01  # flat on the top face
    assert solver.max_speeds(state, control).max() < 0.02  # at rest
    run(solver, state, control, 30)
    assert np.abs(state.positions() - x).max() < 2e-3  # and stays


@pytest.mark.parametrize("mu, slides", [(1.0, False), (0.05, True)])
def test_friction_on_tilted_plane(ti_cpu, mu, slides):
    angle = np.radians(20.0)  # tan 20 deg = 0.36: held by mu 1.0, not by 0.05
    normal = (np.sin(angle), 0.0, np.cos(angle))
    b = tg.ModelBuilder()
    v, f = grid_cloth(10, 0.2, origin=(-0.1, -0.1, 0.0))
    v[:, 2] = -np.tan(angle) * v[:, 0] + 0.005
    b.add_cloth(v, f, tg.ClothMaterial(friction=mu, thickness=0.004))
    b.add_collider(Collider(Plane(normal=normal, offset=0.0), friction=mu))
    model = b.finalize()
    state, control = model.state(), model.control()
    solver = Solver(model)
    run(solver, state, control, 60)
    start = state.positions().mean(axis=0)
    run(solver, state, control, 30)
    moved = np.linalg.norm(state.positions().mean(axis=0) - start)
    if slides:
        # Kinetic friction: a = g (sin - mu cos) ~ 2.9 m/s^2, so well over 0.1 m in 0.5 s.
        assert moved > 0.1
    else:
        assert moved < 2e-3


def test_hanging_cloth_stretch_bound(ti_cpu):
    n = 25
    v, f = grid_cloth(n, 1.0, origin=(0, 0, 2.0), plane="xz")
    b = tg.ModelBuilder()
    b.add_cloth(v, f, tg.ClothMaterial(density=0.2))
    model = b.finalize()
    state, control = model.state(), model.control()
    idx = np.arange(n * n).reshape(n, n)
    for corner in (idx[0, 0], idx[-1, 0]):
        control.grasp(control.add_gripper(), state, v[corner], radius=1e-3)
    solver = Solver(model)
    run(solver, state, control, 150)
    x = state.positions().astype(np.float64)

    def length(path):
        return np.linalg.norm(np.diff(x[path], axis=0), axis=1).sum()

    for side in (idx[:, 0], idx[:, -1], idx[0, :], idx[-1, :]):
        assert length(side) <= 1.05 * 1.0
    assert x[:, 2].min() < 2.0 - 0.95  # it really hangs
    assert solver.max_speeds(state, control).max() < 0.5


def test_energy_never_grows_without_input(ti_cpu):
    b = tg.ModelBuilder()
    v, f = grid_cloth(12, 0.3, origin=(0, 0, 0.3))
    v[:, 2] += 0.1 * v[:, 0]  # tilted so it hits the floor unevenly
    b.add_cloth(v, f)
    b.add_collider(floor())
    model = b.finalize()
    mass = model.data.masses
    state, control = model.state(), model.control()
    solver = Solver(model)
    energies = []
    for _ in range(90):
        solver.step(state, state, control, 1 / 60)
        x, vel = state.positions(), state.velocities()
        energies.append(float((0.5 * mass * (vel**2).sum(1) + mass * G * x[:, 2]).sum()))
    e = np.asarray(energies)
    scale = mass.sum() * G * 0.3
    assert np.all(np.diff(e) <= 1e-3 * scale)
    assert e[-1] < e[0] - 0.5 * scale  # impact dissipates


def test_stacked_sheets_stay_separated(ti_cpu):
    b = tg.ModelBuilder()
    v0, f0 = grid_cloth(18, 0.4, origin=(-0.2, -0.2, 0.05))
    v1, f1 = grid_cloth(18, 0.4, origin=(-0.1, -0.15, 0.15))
    v1[:, 2] += 0.1 * np.sin(6 * v1[:, 0])  # wavy, so it lands unevenly
    b.add_cloth(v0, f0)
    b.add_cloth(v1, f1)
    b.add_collider(floor())
    model = b.finalize()
    state, control = model.state(), model.control()
    solver = Solver(model)
    run(solver, state, control, 90)
    x = state.positions()
    lower, upper = x[model.garment_slice(0)], x[model.garment_slice(1)]
    # Where they overlap in x-y, every upper particle stays above the lower sheet.
    inside = (np.abs(upper[:, 0]) < 0.18) & (np.abs(upper[:, 1]) < 0.18)
    assert inside.sum() > 50
    for p in upper[inside]:
        near = np.linalg.norm(lower[:, :2] - p[:2], axis=1) < 0.03
        assert p[2] > lower[near, 2].max()
    gap = np.min(np.linalg.norm(upper[:, None] - lower[None], axis=2))
    assert gap > 0.5 * model.data.contact_radius.min() * 2


def test_gripper_lifts_and_releases(ti_cpu):
    b = tg.ModelBuilder()
    v, f = grid_cloth(12, 0.3, origin=(-0.15, -0.15, 0.004))
    b.add_cloth(v, f)
    b.add_collider(floor())
    model = b.finalize()
    state, control = model.state(), model.control()
    solver = Solver(model)
    run(solver, state, control, 10)
    gripper = control.add_gripper(speed=0.5)
    held = control.grasp(gripper, state, (0.0, 0.0, 0.004), radius=0.03)
    assert held.size > 0
    control.move_to(gripper, (0.0, 0.0, 0.6))
    run(solver, state, control, 90)
    x = state.positions()
    assert x[:, 2].min() > 0.05  # clear of the floor
    assert np.allclose(x[held, 2], 0.6, atol=0.01)
    control.release(gripper)
    run(solver, state, control, 60)
    assert state.positions()[:, 2].max() < 0.1  # fell back down


def test_grasp_takes_particles_of_any_garment(ti_cpu):
    b = tg.ModelBuilder()
    v, f = grid_cloth(8, 0.2, origin=(-0.1, -0.1, 0.004))
    b.add_cloth(v, f)
    b.add_cloth(v + (0, 0, 0.012), f)
    model = b.finalize()
    state, control = model.state(), model.control()
    held = control.grasp(control.add_gripper(), state, (0.0, 0.0, 0.01), radius=0.03)
    garments = set(model.data.particle_garment[held].tolist())
    assert garments == {0, 1}


def test_grasp_between_surfaces_reaches_the_layer_below(ti_cpu):
    # Two sheets one contact distance apart: a 5 mm grasp between particle centres holds
    # the top sheet only; between cloth surfaces it reaches the sheet it rests on, and
    # not a third sheet a further contact distance down.
    b = tg.ModelBuilder()
    v, f = grid_cloth(8, 0.2, origin=(-0.1, -0.1, 0.0))
    for layer in range(3):
        b.add_cloth(v + (0, 0, -layer * 0.02), f)
    model = b.finalize()
    gap = 2.0 * float(model.data.contact_radius.max())
    b = tg.ModelBuilder()
    for layer in range(3):
        b.add_cloth(v + (0, 0, -layer * gap), f)
    model = b.finalize()
    state, control = model.state(), model.control()
    gripper = control.add_gripper()
    top = state.positions()[model.garment_slice(0)][20]
    centres = control.grasp(gripper, state, top, radius=0.005)
    surfaces = control.grasp(gripper, state, top, radius=0.005, between_surfaces=True)
    assert set(model.data.particle_garment[centres].tolist()) == {0}
    assert set(model.data.particle_garment[surfaces].tolist()) == {0, 1}
    assert centres.size < surfaces.size


def test_snapshot_restore_is_bit_identical(ti_cpu):
    b = tg.ModelBuilder()
    v, f = grid_cloth(14, 0.3, origin=(-0.15, -0.15, 0.1))
    b.add_cloth(v, f)
    b.add_cloth(v + (0.05, 0.02, 0.05), f)
    b.add_collider(floor())
    model = b.finalize()
    state, control = model.state(), model.control()
    solver = Solver(model)
    run(solver, state, control, 20)
    gripper = control.add_gripper(speed=0.4)
    control.grasp(gripper, state, state.positions()[100], radius=0.03)
    control.move_to(gripper, (0.0, 0.0, 0.4))
    snap = pickle.loads(pickle.dumps(solver.snapshot(state, control)))
    run(solver, state, control, 25)
    first = state.positions()
    solver.restore(snap, state, control)
    run(solver, state, control, 25)
    assert np.array_equal(first, state.positions())
    # Restoring into a second solver and state of the same model gives the same result.
    other_state, other_control = model.state(), model.control()
    other = Solver(model)
    other.restore(snap, other_state, other_control)
    run(other, other_state, other_control, 25)
    assert np.array_equal(first, other_state.positions())


def test_nan_raises_simulation_diverged(ti_cpu):
    b = tg.ModelBuilder()
    v, f = grid_cloth(6, 0.2)
    b.add_cloth(v, f, name="shirt")
    b.add_cloth(v + (0, 0, 0.5), f, name="sock")
    model = b.finalize()
    state, control = model.state(), model.control()
    x = state.positions()
    x[model.garment_slice(1)][3] = np.nan
    x[model.garment_slice(1).start + 3] = np.nan
    state.set_positions(x)
    solver = Solver(model)
    with pytest.raises(SimulationDiverged, match=r"step 1: garment 1 \(sock\)") as err:
        solver.step(state, state, control, 1 / 60)
    assert err.value.garment == 1


def test_speed_limit_raises(ti_cpu):
    b = tg.ModelBuilder()
    v, f = grid_cloth(6, 0.2)
    b.add_cloth(v, f, name="towel")
    model = b.finalize()
    state, control = model.state(), model.control()
    state.set_velocities(np.tile([0.0, 0.0, -30.0], (model.num_particles, 1)))
    solver = Solver(model, SolverConfig(max_speed=20.0))
    with pytest.raises(SimulationDiverged, match="towel.*max_speed"):
        solver.step(state, state, control, 1 / 60)


def test_builder_rejects_bad_meshes():
    b = tg.ModelBuilder()
    v, f = grid_cloth(4, 0.1)
    with pytest.raises(ValueError, match="index out of range"):
        b.add_cloth(v, f + 100)
    with pytest.raises(ValueError, match="NaN"):
        b.add_cloth(np.full_like(v, np.nan), f)
    with pytest.raises(ValueError, match="density"):
        tg.ClothMaterial(density=-1)
    with pytest.raises(ValueError, match="no cloth"):
        tg.ModelBuilder().build_data()


def test_builder_springs_and_masses():
    v, f = grid_cloth(5, 0.4)
    b = tg.ModelBuilder()
    b.add_cloth(v, f, tg.ClothMaterial(density=0.25))
    data = b.build_data()
    assert data.masses.sum() == pytest.approx(0.25 * 0.4 * 0.4)
    kinds = np.bincount(data.spring_kind, minlength=3)
    assert kinds[tg.SpringKind.STRETCH] == 4 * 5 * 2 + 16  # grid edges + diagonals
    assert kinds[tg.SpringKind.SHEAR] > 0 and kinds[tg.SpringKind.BEND] > 0
    # No two springs of one colour share a particle.
    o = data.spring_color_offsets
    for c in range(len(o) - 1):
        p = data.spring_pairs[o[c] : o[c + 1]].ravel()
        assert len(np.unique(p)) == len(p)


def test_auto_arch_starts_without_crashing():
    # A plain ti.gpu probe segfaults on some machines without a GPU driver.
    code = "import taichi_garment as tg; print(tg.init('auto').value)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] in {a.value for a in tg.Arch}


def _two_sheets_dropped(schedule, frames=45):
    """(model, state, solver) after two stacked sheets fell ``frames`` frames on a floor."""
    b = tg.ModelBuilder()
    v0, f0 = grid_cloth(16, 0.4, origin=(-0.2, -0.2, 0.05))
    v1, f1 = grid_cloth(16, 0.4, origin=(-0.15, -0.15, 0.12))
    b.add_cloth(v0, f0)
    b.add_cloth(v1, f1)
    b.add_collider(floor())
    model = b.finalize()
    state, control = model.state(), model.control()
    solver = Solver(model, SolverConfig(spring_schedule=schedule))
    run(solver, state, control, frames)
    return model, state, solver


def _two_sheet_drop(schedule, frames=45):
    model, state, _ = _two_sheets_dropped(schedule, frames)
    return model, state.positions()


def test_cpu_and_gpu_spring_schedules_agree(ti_cpu):
    # PARTITIONED (CPU: blocks of springs on a few threads, contact folded into the block
    # tasks) and COLORED (GPU: colour by colour, separate contact passes) order the
    # Gauss-Seidel projections differently; the physics must not depend on it.
    model, xp = _two_sheet_drop("partitioned")
    _, xc = _two_sheet_drop("colored")
    for g in range(2):
        sl = model.garment_slice(g)
        assert abs(xp[sl, 2].mean() - xc[sl, 2].mean()) < 2e-3
        assert np.abs(xp[sl] - xc[sl]).max() < 0.02
    lower, upper = xp[model.garment_slice(0)], xp[model.garment_slice(1)]
    gap = np.min(np.linalg.norm(upper[:, None] - lower[None], axis=2))
    assert gap > model.data.contact_radius.min()


def test_serial_schedule_gives_the_partitioned_results_bit_for_bit(ti_cpu, monkeypatch):
    # SERIAL runs PARTITIONED's blocks one after another, a frame per launch, with the
    # list checks and builds inside the launch: the same operations in the same order.
    # Lists of 2 slots make builds inside a frame outgrow their rows (the launch stops,
    # the rows grow, the frame goes on from that substep).
    from taichi_garment import solver as solver_mod

    for capacity in (solver_mod.INITIAL_NEIGHBOR_CAPACITY, 2):
        monkeypatch.setattr(solver_mod, "INITIAL_NEIGHBOR_CAPACITY", capacity)
        runs = {}
        for schedule in ("partitioned", "serial"):
            _, state, solver = _two_sheets_dropped(schedule, frames=30)
            assert solver.schedule.value == schedule
            runs[schedule] = (state.positions(), state.velocities(), solver.stats)
        (xp, vp, sp), (xs, vs, ss) = runs["partitioned"], runs["serial"]
        np.testing.assert_array_equal(xs, xp)
        np.testing.assert_array_equal(vs, vp)
        assert ss == sp and ss.builds > 1
        if capacity == 2:
            assert ss.regrowths >= 1 and ss.longest_list > 2
        # the sheets did meet: contact decided the result
        assert sp.longest_list >= 1


def test_collider_rooms_skip_only_what_would_not_move(ti_cpu):
    # Each particle skips the colliders while within its room (kernels._collide); with
    # the rooms thrown away before every frame, the drop must end bit for bit the same.
    # A sheet falls onto a box and the floor and slides off: rooms shrink, grow, run out.
    from taichi_garment.colliders import Box, Transform

    def drop(forget_rooms):
        b = tg.ModelBuilder()
        v, f = grid_cloth(12, 0.5, origin=(-0.1, -0.25, 0.3))
        b.add_cloth(v, f)
        b.add_collider(floor())
        b.add_collider(Collider(Box(half_extents=(0.1, 0.1, 0.1),
                                    transform=Transform(position=(0.0, 0.0, 0.1)))))
        model = b.finalize()
        state, control = model.state(), model.control()
        solver = Solver(model)
        for _ in range(60):
            if forget_rooms:
                solver._room_for = None
            solver.step(state, state, control, 1.0 / 60.0)
        return state.positions()

    kept, forgotten = drop(False), drop(True)
    np.testing.assert_array_equal(kept, forgotten)
    assert kept[:, 2].min() > -1e-3  # on the floor, not through it


def test_moved_colliders_reach_particles_that_had_room(ti_cpu):
    # A sheet hangs still, 0.2 m above the floor, in zero gravity: its particles have
    # room. Moving the floor up through the sheet (ColliderArrays.update) must push it.
    b = tg.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    v, f = grid_cloth(6, 0.3, origin=(-0.15, -0.15, 0.2))
    b.add_cloth(v, f)
    b.add_collider(floor())
    model = b.finalize()
    state, control = model.state(), model.control()
    solver = Solver(model)
    run(solver, state, control, 5)
    assert np.allclose(state.positions()[:, 2], 0.2, atol=1e-5)
    from taichi_garment.colliders import ColliderSet

    thickness = float(model.data.collider_thickness.min())
    raised = Collider(Plane(normal=(0, 0, 1), offset=0.2 - thickness / 2), friction=0.6)
    model.colliders.update(ColliderSet.from_colliders([raised]))
    run(solver, state, control, 1)
    assert state.positions()[:, 2].min() > 0.2 + thickness / 4


def test_auto_schedule_runs_small_cpu_models_serially(ti_cpu):
    from taichi_garment.solver import SERIAL_MAX_PARTICLES, SpringSchedule

    b = tg.ModelBuilder()
    v, f = grid_cloth(8, 0.4)
    b.add_cloth(v, f)
    model = b.finalize()
    assert model.num_particles < SERIAL_MAX_PARTICLES
    assert Solver(model).schedule is SpringSchedule.SERIAL


def test_cached_kernel_launch_matches_plain_call(ti_cpu):
    import taichi as ti

    from taichi_garment.launch import Launcher

    @ti.kernel
    def axpy(a: ti.f32, x: ti.types.ndarray(), y: ti.types.ndarray()) -> ti.f32:
        total = 0.0
        for i in x:
            y[i] = a * x[i] + y[i]
            total += y[i]
        return total

    x = ti.ndarray(ti.f32, shape=8)
    x.from_numpy(np.arange(8, dtype=np.float32))
    y = ti.ndarray(ti.f32, shape=8)
    launch = Launcher(axpy)
    assert launch(2.0, x, y) == pytest.approx(56.0)  # first call: Taichi's own path
    assert launch._compiled is not None
    assert launch(1.0, x, y) == pytest.approx(56.0 + 28.0)  # cached instance, fresh scalar
    np.testing.assert_allclose(y.to_numpy(), 3 * np.arange(8))
    z = ti.ndarray(ti.f32, shape=8)
    assert launch(0.5, x, z) == pytest.approx(14.0)  # another ndarray: written, y untouched
    np.testing.assert_allclose(z.to_numpy(), 0.5 * np.arange(8))
    np.testing.assert_allclose(y.to_numpy(), 3 * np.arange(8))

    calls = []

    def plain(*args):  # no Taichi internals: the launcher keeps to the plain call
        calls.append(args)
        return len(calls)

    fallback = Launcher(plain)
    assert fallback(1) == 1 and fallback(2) == 2 and fallback._plain


def test_default_cpu_threads():
    from taichi_garment.runtime import default_cpu_threads

    assert [default_cpu_threads(c) for c in (1, 2, 3, 8)] == [2, 4, 3, 8]
