"""Pile generation: one code path for every scene, driven by its :class:`SceneConfig`.

Garments are generated from a seed, dropped one after another into the fixture (random
yaw, tilted towards hanging so they fold onto themselves and each other), and each drop
is simulated until the pile is at rest. Scenes with a loading pose (the washer) build the
pile in that pose and turn it rigidly into place before a final settle. A pile that
diverged or spilled out of the fixture's region is rejected and redrawn.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np

import taichi_garment as tg
from scenes.config import GARMENT_COUNT_RANGE, SceneConfig
from scenes.fixtures import Fixture, build_fixture, washer_loading
from taichi_garment.colliders import ColliderSet
from taichi_garment.diagnostics import model_crossings
from taichi_garment.garments import default_resolution, make_garment, material_for
from taichi_garment.garments.mesh import GarmentMesh
from taichi_garment.solver import SimulationDiverged

FRAME_DT = 1.0 / 60.0


Progress = Callable[[str, int, "int | None"], None]
"""``progress(line, done, total)``: a status line, stages done, stages in all (None:
unchanged)."""

_PROGRESS: contextvars.ContextVar[Progress | None] = contextvars.ContextVar(
    "pile_progress", default=None
)


@contextlib.contextmanager
def reporting_to(progress: Progress | None):
    """Within the block, piles built without a ``progress`` argument (e.g. by an
    environment's ``reset``) report to ``progress``."""
    token = _PROGRESS.set(progress)
    try:
        yield
    finally:
        _PROGRESS.reset(token)


class PileError(RuntimeError):
    """No acceptable pile could be made within the configured number of attempts."""


class _Rejected(Exception):
    """This attempt's pile is unacceptable; draw another."""


@dataclasses.dataclass(kw_only=True)
class Recording:
    """Time samples of one phase of a pile's making, all in one frame of reference.

    Attributes:
        fixture: the fixture the garments moved in during this phase.
        frames: particle positions, each (N, 3) float32 m, every particle of the model.
        times: s of simulated time since the first drop, one per frame.
        enabled: (G,) bool per frame: the garments in the simulation at that time (a
            garment not yet dropped is parked out of the way and shown nowhere).
    """

    fixture: Fixture
    frames: list[np.ndarray]
    times: list[float]
    enabled: list[np.ndarray]


@dataclasses.dataclass(kw_only=True)
class Pile:
    """A settled pile and the live simulation holding it.

    ``recording`` holds the time samples in the scene's own frame: every drop for a
    scene without a loading pose; for the washer, from the moment the loaded pile is
    turned into the machine to the end of the final settle. ``loading`` (scenes with a
    loading pose, when recording) holds the loading phase in the loading frame, with the
    upright drum as its fixture; it is never turned into the scene.
    """

    config: SceneConfig
    seed: int
    garments: list[GarmentMesh]
    fixture: Fixture
    model: tg.Model
    state: tg.State
    control: tg.Control
    solver: tg.Solver
    recording: Recording
    loading: Recording | None
    sim_time: float
    wall_time: float
    attempts: int

    @property
    def frames(self) -> list[np.ndarray]:
        """Recorded positions in the scene's frame (``recording.frames``)."""
        return self.recording.frames

    @property
    def frame_times(self) -> list[float]:
        return self.recording.times

    @property
    def num_garments(self) -> int:
        return len(self.garments)

    def positions(self) -> np.ndarray:
        return self.state.positions()

    def garment_positions(self, g: int) -> np.ndarray:
        return self.positions()[self.model.garment_slice(g)]


def choose_garments(
    config: SceneConfig,
    rng: np.random.Generator,
    num_garments: int | None,
    resolution: float | None,
) -> list[GarmentMesh]:
    """k garments of distinct categories (repeats only when k exceeds the categories)."""
    lo, hi = config.num_garments
    k = int(rng.integers(lo, hi + 1)) if num_garments is None else int(num_garments)
    cats = list(config.categories)
    picks = rng.choice(len(cats), size=k, replace=k > len(cats))
    garments = []
    # Largest first: small garments then fill the gaps instead of big ones piling on top.
    areas = []
    for idx in picks:
        cat = cats[int(idx)]
        res = resolution or default_resolution(cat) * config.resolution_scale
        mesh = make_garment(cat, seed=int(rng.integers(2**31 - 1)), resolution=res)
        if config.garment_scale != 1.0:
            k = config.garment_scale
            mesh = dataclasses.replace(
                mesh, vertices=np.asarray(mesh.vertices) * k, resolution=mesh.resolution * k
            )
        garments.append(mesh)
        ext = np.ptp(np.asarray(mesh.vertices), axis=0)
        areas.append(float(ext[0] * ext[1]))
    order = np.argsort(-np.asarray(areas), kind="stable")
    return [garments[i] for i in order]


def drop_pose(
    mesh: GarmentMesh, config: SceneConfig, rng: np.random.Generator, pile_top: float
) -> np.ndarray:
    """Vertices (V,3) m of ``mesh`` posed for its drop above the pile: tilted towards
    hanging (so it folds onto itself as it lands) and turned by a random yaw."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    v = v - v.mean(axis=0)
    spawn = config.spawn
    ext = v.max(axis=0) - v.min(axis=0)
    if ext[0] > ext[1]:  # long axis along y, so a tilt hangs it lengthwise
        v = v[:, [1, 0, 2]] * np.array([1.0, -1.0, 1.0])
    tilt = math.radians(rng.uniform(*spawn.tilt_deg)) * (1 if rng.random() < 0.5 else -1)
    yaw = rng.uniform(0.0, 2 * math.pi)
    ct, st = math.cos(tilt), math.sin(tilt)
    tilt_x = np.array([[1, 0, 0], [0, ct, -st], [0, st, ct]])
    cy, sy = math.cos(yaw), math.sin(yaw)
    yaw_z = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    v = v @ (yaw_z @ tilt_x).T
    offset = np.asarray(spawn.center, dtype=np.float64).copy()
    offset[:2] += rng.uniform(-spawn.jitter_xy, spawn.jitter_xy, size=2)
    offset[2] = max(pile_top + spawn.drop_gap, spawn.min_drop_height) - v[:, 2].min()
    return v + offset


def clear_of_fixture(
    vertices: np.ndarray,
    fixture: Fixture,
    clearance: float = 0.03,
    step: float = 0.02,
    max_lift: float = 2.0,
) -> np.ndarray:
    """Lift posed vertices (V,3) m straight up until every one is ``clearance`` m outside
    the fixture: a garment spawned inside a backrest or a rim would be shot out."""
    colliders = ColliderSet.from_colliders(fixture.colliders)
    v = vertices.copy()
    lifted = 0.0
    while colliders.sdf_and_grad(v)[0].min() < clearance:
        if lifted >= max_lift:
            raise PileError("could not place a garment clear of the fixture")
        v[:, 2] += step
        lifted += step
    return v


def _build_model(garments, fixture: Fixture) -> tg.Model:
    b = tg.ModelBuilder()
    for g in garments:
        b.add_cloth(g.vertices, g.triangles, material_for(g.category), name=g.name)
    for c in fixture.colliders:
        b.add_collider(c)
    return b.finalize()


class _Recorder:
    """Keeps every ``every``-th sample offered, in the frame it is given."""

    def __init__(self, every: int):
        self.every = max(1, int(every))
        self.frames: list[np.ndarray] = []
        self.times: list[float] = []
        self.enabled: list[np.ndarray] = []
        self.count = 0

    def __call__(self, state: tg.State, control: tg.Control, t: float, force: bool = False):
        if force or self.count % self.every == 0:
            self.frames.append(state.positions())
            self.times.append(t)
            self.enabled.append(control.garment_enabled.copy())
        self.count += 1

    def recording(self, fixture: Fixture) -> Recording:
        return Recording(
            fixture=fixture, frames=self.frames, times=self.times, enabled=self.enabled
        )


def _settle(
    solver,
    state,
    control,
    *,
    t: float,
    min_time: float,
    max_time: float,
    rest_speed: float,
    enabled: np.ndarray,
    record: _Recorder | None,
) -> float:
    """Step frames from time ``t`` s for at least ``min_time`` s and at most ``max_time`` s,
    until the RMS speed of the ``enabled`` particles (N,) bool is below ``rest_speed`` m/s;
    return the time reached."""
    steps_min = int(round(min_time / FRAME_DT))
    steps_max = max(steps_min, int(round(max_time / FRAME_DT)))
    for k in range(steps_max):
        solver.step(state, state, control, FRAME_DT)
        t += FRAME_DT
        if record is not None:
            record(state, control, t)
        if k + 1 >= steps_min and (k + 1) % 10 == 0:
            v = state.velocities()[enabled]
            if v.size == 0 or float(np.sqrt((v**2).sum(axis=1).mean())) < rest_speed:
                break
    return t


def outside_fractions(config: SceneConfig, model: tg.Model, x: np.ndarray) -> np.ndarray:
    """(G,) fraction of each garment's particles outside the scene's pile region."""
    inside = config.pile_region.contains(x)
    return np.array(
        [1.0 - inside[model.garment_slice(g)].mean() for g in range(model.num_garments)]
    )


def build_pile(
    config: SceneConfig,
    seed: int,
    *,
    num_garments: int | None = None,
    resolution: float | None = None,
    record_every: int = 0,
    progress: Progress | None = None,
) -> Pile:
    """Generate, drop and settle a pile; same (config, seed, arguments), same pile.

    Args:
        num_garments: k; default drawn from ``config.num_garments``.
        resolution: garment edge length m for every garment (default per category, times
            ``config.resolution_scale``).
        record_every: keep positions every this many frames for playback (0: final only).
        progress: called as ``progress(line, done, total)`` after each stage: a short
            status line, stages done and the stages of this attempt (one per drop, one
            for the final settle); a redrawn attempt starts again at 0. Default: the
            callback of an enclosing :func:`reporting_to` (none: silent).
    """
    lo, hi = GARMENT_COUNT_RANGE
    if num_garments is not None and not lo <= num_garments <= hi:
        raise ValueError(f"num_garments must be in [{lo}, {hi}], got {num_garments}")
    tg.ensure_init()
    progress = progress or _PROGRESS.get()
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    last_error = ""
    for attempt in range(1, config.max_pile_attempts + 1):
        attempt_rng = np.random.default_rng(rng.integers(2**63 - 1))
        try:
            pile = _try_pile(
                config,
                attempt_rng,
                num_garments=num_garments,
                resolution=resolution,
                record_every=record_every,
                progress=progress,
            )
            pile.seed = seed
        except (SimulationDiverged, _Rejected) as err:
            last_error = str(err)
            if progress:
                progress(f"attempt {attempt}: {err}; redrawing", 0, None)
            continue
        last_error = _rejection(config, pile)
        if last_error is None:
            pile.attempts = attempt
            pile.wall_time = time.perf_counter() - start
            return pile
        if progress:
            progress(f"attempt {attempt}: {last_error}; redrawing", 0, None)
    raise PileError(
        f"no acceptable {config.name} pile in {config.max_pile_attempts} attempts: {last_error}"
    )


def _rejection(config: SceneConfig, pile: Pile) -> str | None:
    """Why a settled pile is not accepted (a garment outside the region, garments through
    each other), or None."""
    x = pile.positions()
    out = outside_fractions(config, pile.model, x)
    if out.max() > config.max_outside_fraction:
        g = int(out.argmax())
        return f"garment {g} ({pile.garments[g].name}) {out[g]:.0%} outside the region"
    limit = config.max_crossings_between_garments
    if limit is not None:
        between = model_crossings(pile.model, x).between_garments
        if between > limit:
            return f"{between} mesh edges pass through another garment (at most {limit})"
    return None


def _try_pile(config, rng, *, num_garments, resolution, record_every, progress) -> Pile:
    garments = choose_garments(config, rng, num_garments, resolution)
    fixture = build_fixture(config.fixture, config.fixture_friction)
    loading = config.loading
    if loading is not None:
        drop_fixture = washer_loading(config.fixture_friction, loading.pivot, loading.funnel)
        transform = loading.apply
    else:
        drop_fixture, transform = fixture, None
    # Samples are kept in the frame they are simulated in: a loading phase is its own
    # recording, never turned into the scene (it would pass through the cabinet).
    record = _Recorder(record_every) if record_every else None
    loading_record = None
    model = _build_model(garments, drop_fixture)
    state, control = model.state(), model.control()
    solver = tg.Solver(model, config.solver)
    settle = config.settle
    stages = len(garments) + (settle.final_time > 0)
    if progress:
        progress(f"dropping {len(garments)} garments", 0, stages)
    for g in range(model.num_garments):
        control.set_garment_enabled(g, False)
    x = state.positions().astype(np.float64)
    t = 0.0
    enabled_particles = np.zeros(model.num_particles, dtype=bool)
    for g, mesh in enumerate(garments):
        top = float(x[enabled_particles, 2].max()) if enabled_particles.any() else 0.0
        x = state.positions().astype(np.float64)
        x[model.garment_slice(g)] = clear_of_fixture(
            drop_pose(mesh, config, rng, top), drop_fixture
        )
        state.set_positions(x)
        v = state.velocities()
        v[model.garment_slice(g)] = 0.0
        state.set_velocities(v)
        control.set_garment_enabled(g, True)
        enabled_particles[model.garment_slice(g)] = True
        t = _settle(
            solver,
            state,
            control,
            t=t,
            min_time=settle.min_time_per_garment,
            max_time=settle.max_time_per_garment,
            rest_speed=settle.rest_speed,
            enabled=enabled_particles,
            record=record,
        )
        x = state.positions().astype(np.float64)
        # Reject as soon as a garment landed outside: later drops cannot bring it back.
        placed = x if transform is None else transform(x)
        out = outside_fractions(config, model, placed)[: g + 1]
        if out.max() > config.max_outside_fraction:
            k = int(out.argmax())
            raise _Rejected(f"garment {k} ({garments[k].name}) {out[k]:.0%} outside the region")
        if progress:
            progress(f"dropped {mesh.name} ({g + 1}/{len(garments)}), t = {t:.2f} s",
                     g + 1, stages)  # fmt: skip
    if loading is not None:
        # Turn the settled pile into the machine and let it settle there; a pile that
        # rose above the real drum would land in the cabinet wall, so reject it first.
        if record is not None:
            if record.times[-1] != t:
                record(state, control, t, force=True)  # the loaded pile, loading frame
            loading_record = record.recording(drop_fixture)
        x = loading.apply(state.positions().astype(np.float64))
        model = _build_model(garments, fixture)
        state, control = model.state(positions=x), model.control()
        solver = tg.Solver(model, config.solver)
        if record is not None:
            record = _Recorder(record_every)
            record(state, control, t, force=True)  # the scene's first sample: turned pile
    if settle.final_time > 0:
        t = _settle(
            solver,
            state,
            control,
            t=t,
            min_time=min(0.3, settle.final_time),
            max_time=settle.final_time,
            rest_speed=settle.rest_speed,
            enabled=np.ones(model.num_particles, dtype=bool),
            record=record,
        )
        if progress:
            progress(f"final settle done, t = {t:.2f} s", stages, stages)
    if record is None:
        record = _Recorder(1)
    if not record.times or record.times[-1] != t:
        record(state, control, t, force=True)
    return Pile(
        config=config,
        seed=0,
        garments=garments,
        fixture=fixture,
        model=model,
        state=state,
        control=control,
        solver=solver,
        recording=record.recording(fixture),
        loading=loading_record,
        sim_time=t,
        wall_time=0.0,
        attempts=0,
    )
