"""The cloth solver: ``step(state_in, state_out, control, dt)``.

Scheme: XPBD with small steps (Macklin et al. 2019). Each frame of ``dt`` s is split into
``substeps``; each substep predicts positions under gravity, projects the spring
constraints (Gauss-Seidel: colour by colour on many threads, block by block on a few, see
:class:`SpringSchedule`) interleaved with averaged Jacobi cloth-cloth contact for
``iterations`` rounds, pushes particles out of the SDF colliders with Coulomb friction,
derives velocities from the position change and damps relative motion along springs.
Many small substeps with few iterations converge stiff cloth faster than few substeps
with many iterations, at the same cost. Each substep is one kernel launch, or on one CPU
thread each frame is (:attr:`SpringSchedule.SERIAL`, the same results). Collider pushes
are skipped for particles that cannot have reached a collider since it was last
evaluated for them (see :func:`kernels._collide`), again without changing a result.

Cloth contact reads neighbour lists built with a margin and rebuilt only when particles
near each other may have closed in by more than it (see :func:`kernels.lists_excess`);
the lists grow to hold every candidate, never drop one. That check looks one free substep
ahead; springs, tethers and contacts can move a particle further, so each substep also
checks the positions its contact passes actually read, and a substep whose lists were not
valid for them is undone, the lists built and the substep run again
(``ContactStats.redos``; where lists built at its start were not valid either, with a
wider margin): the contact passes see every pair in reach, so the margin changes the
cost, not the physics (not a bit of the result under ``init(fast_math=False)``; with
fast math LLVM may reorder a contact sum by the list's other pairs). A grasp adds
long-range attachments (tethers to the grasped particles at their rest geodesic
distance), which bound the stretch of a lifted garment.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import warnings

import numpy as np
import taichi as ti

from taichi_garment import kernels
from taichi_garment.builder import ModelData
from taichi_garment.crossing_guard import CrossingFlags
from taichi_garment.launch import Launcher
from taichi_garment.model import MAX_GRIPPERS, Control, Model, State, _ndarray


class SimulationDiverged(RuntimeError):
    """The simulation produced NaN/inf or a particle faster than the configured limit."""

    def __init__(self, garment: int, name: str, step: int, detail: str):
        super().__init__(f"simulation diverged at step {step}: garment {garment} ({name}) {detail}")
        self.garment = garment
        self.garment_name = name
        self.step = step


class SpringSchedule(enum.Enum):
    """How the spring projections of one iteration are spread over threads.

    COLORED: colour by colour, parallel within a colour (many threads: GPUs).
    PARTITIONED: particles split into contiguous blocks (about BLOCKS_PER_THREAD per CPU
        thread, so results depend on the thread count), one serial Gauss-Seidel task per
        block, then one for the few springs joining blocks: two barriers per iteration
        instead of one per colour (few CPU threads). Uses the Model's springs as they
        were when the Solver was made.
    SERIAL: PARTITIONED's blocks one after another on the calling thread, a whole frame
        (its substeps and the neighbour-list checks and builds between them) in one kernel
        launch: the same results as PARTITIONED with as many threads, without its ~0.3 ms
        per substep of launches and thread wake-ups. For one thread, or piles too small
        to keep several threads busy.
    AUTO: on the CPU, SERIAL with one thread or below :data:`SERIAL_MAX_PARTICLES`
        particles, else PARTITIONED; COLORED elsewhere.
    """

    AUTO = "auto"
    COLORED = "colored"
    PARTITIONED = "partitioned"
    SERIAL = "serial"


#: Runs of one frame at most under SolverConfig.crossing_guard: as it is, then as 2, 4
#: and 8 frames of 1/2, 1/4 and 1/8 of its time (2, 4 and 8 times the substeps). The
#: sofa's seed-3 pile needed no third run in any of its 63 frames run again; a sheet
#: thrown at 30 m/s through another at 10 substeps did (tests/test_contact_safety.py);
#: the washer's seed-7 pile kept 11 crossing edges with at most 4x, none with 8x.
CROSSING_RUNS = 4

#: Particles below which AUTO runs a CPU Solver on one thread (SpringSchedule.SERIAL).
SERIAL_MAX_PARTICLES = 2000


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """Solver settings.

    Attributes:
        substeps: substeps per ``step`` call (frame), at least.
        max_substeps: the most substeps a frame may take (None: always ``substeps``).
            Where garments move fast, a frame takes as many as keep every particle's
            travel in one substep within ``substep_travel`` of its garment's typical
            (median) contact distance, from the garments' top speeds at the frame's start.
        substep_travel: the largest travel per substep, as a fraction of the contact
            distance (see ``max_substeps``).
        iterations: constraint iterations per substep.
        cloth_contact: cloth-cloth and self contact on/off (collider contact is always on).
        contact_iterations: how many of the last iterations of a substep end with a
            cloth contact pass (None: all). Fewer is faster, but dense stacks need all:
            10 dropped sheets interpenetrate with 1 of 2.
        contact_margin: m, extra reach of the neighbour lists; they are rebuilt whenever
            particles near each other may have closed in by more.
        contact_relaxation: over-relaxation of the averaged Jacobi contact pass.
        long_range_attachments: tether the free particles of a grasped garment to the
            grasped particles at their rest geodesic distance (bounds stretch).
        max_speed: m/s; a faster particle raises :class:`SimulationDiverged`.
        check_divergence: measure NaN and speed after every frame (one small readback).
        spring_schedule: :class:`SpringSchedule` (or its value as a string).
        crossing_guard: after every frame, find the mesh edges passing through triangles
            (the exact test of :mod:`taichi_garment.diagnostics`, on the device: ~17
            ms for a 6k-particle pile); a frame that made one that did not before is
            undone and run again with 2, 4, then 8 times the substeps (see
            :data:`CROSSING_RUNS`).
    """

    # 40 x 1, not 10 x 2 (Macklin et al.'s small steps): at 10 x 2 each of the 9 garment
    # categories dropped at 90 deg on a plane ended with 43-272 crossing edges (a
    # particle moved through another layer within one substep), at 40 x 1 with none, for
    # about the same cost per simulated second when builds dominated. Now substeps are
    # 59-73 % of a retrieval's kernel time, and 20 x 1 or 10 x 2 let garments pass
    # through each other under a pull (README "Benchmarks").
    substeps: int = 40
    # A scarf dropped 0.6 m into the washer's drum (3.1 m/s at impact, 7.3 mm contact
    # distance) crossed itself with 107-182 edges at 40 substeps a frame (travel 0.18 of
    # the contact distance per substep), 17-39 at 60 (0.12), none at 80 (0.09); a glove
    # 31-32 at 40, 0-8 at 80. One Jacobi contact pass stops only part of an approach, so
    # what a layer must not outrun in a substep is a fraction of the contact distance.
    # Off here, so that a frame of the engine costs what ``substeps`` says; the scenes
    # take it (SceneConfig.solver) for their drops and retrievals, which it kept from
    # crossing (README "Solver design").
    max_substeps: int | None = None
    substep_travel: float = 0.08
    iterations: int = 1
    cloth_contact: bool = True
    contact_iterations: int | None = None
    contact_margin: float = 0.006
    contact_relaxation: float = 1.0
    long_range_attachments: bool = True
    max_speed: float = 40.0
    check_divergence: bool = True
    spring_schedule: SpringSchedule = SpringSchedule.AUTO
    crossing_guard: bool = False

    def __post_init__(self):
        try:
            object.__setattr__(self, "spring_schedule", SpringSchedule(self.spring_schedule))
        except ValueError:
            valid = ", ".join(m.value for m in SpringSchedule)
            raise ValueError(f"spring_schedule must be one of {valid}") from None
        if not (isinstance(self.substeps, int) and 1 <= self.substeps <= 200):
            raise ValueError("substeps must be an int in [1, 200]")
        if self.max_substeps is not None and not (
            isinstance(self.max_substeps, int) and self.substeps <= self.max_substeps <= 1000
        ):
            raise ValueError("max_substeps must be None or an int in [substeps, 1000]")
        if not 0 < self.substep_travel <= 1:
            raise ValueError("substep_travel must be in (0, 1]")
        if not (isinstance(self.iterations, int) and 1 <= self.iterations <= 50):
            raise ValueError("iterations must be an int in [1, 50]")
        if self.contact_iterations is not None and not (
            isinstance(self.contact_iterations, int)
            and 1 <= self.contact_iterations <= self.iterations
        ):
            raise ValueError("contact_iterations must be None or an int in [1, iterations]")
        if not 0 < self.contact_margin < 0.1:
            raise ValueError("contact_margin must be in (0, 0.1) m")
        if not 0 < self.contact_relaxation <= 2:
            raise ValueError("contact_relaxation must be in (0, 2]")
        if self.max_speed <= 0:
            raise ValueError("max_speed must be > 0 m/s")


@dataclasses.dataclass(frozen=True)
class Snapshot:
    """Complete, picklable simulation state: restore + the same steps = the same result."""

    positions: np.ndarray  # (N,3) float32 m
    velocities: np.ndarray  # (N,3) float32 m/s
    control: dict
    step_count: int
    contact_counts: np.ndarray | None = None  # (N,) int32: contacts per particle, last pass


class Solver:
    """Advances a :class:`State` of one :class:`Model`; holds only scratch buffers."""

    def __init__(self, model: Model, config: SolverConfig | None = None):
        model.check()
        self.model = model
        self.config = config or SolverConfig()
        n = model.num_particles
        self.step_count = 0
        self._x_prev = ti.ndarray(ti.math.vec3, shape=n)
        self._x_pred = ti.ndarray(ti.math.vec3, shape=n)
        self._x_build = ti.ndarray(ti.math.vec3, shape=n)
        self._v_start = ti.ndarray(ti.math.vec3, shape=n)  # m/s, at the substep's start
        self._w = ti.ndarray(ti.f32, shape=n)
        # COLORED: the contact corrections (m); PARTITIONED: the positions (m) its folded
        # contact passes read (see kernels.substep_partitioned).
        self._dx = ti.ndarray(ti.math.vec3, shape=n)
        self._lam = ti.ndarray(ti.f32, shape=max(model.num_springs, 1))
        buckets = 1 << max(10, int(math.ceil(math.log2(2 * n))))
        self._bucket_of = ti.ndarray(ti.i32, shape=n)
        self._bucket_start = ti.ndarray(ti.i32, shape=buckets + 2)
        self._bucket_items = ti.ndarray(ti.math.ivec2, shape=n)
        self._bucket_points = ti.ndarray(ti.math.vec4, shape=n)
        self._nbr = ti.ndarray(ti.i32, shape=(n, INITIAL_NEIGHBOR_CAPACITY))
        # Each contact pass's partners in reach, row by row (see kernels._gather_contact).
        self._hits = ti.ndarray(ti.i32, shape=self._nbr.shape)
        self._nbr_count = ti.ndarray(ti.i32, shape=n)
        # Each particle's contact count in the last contact pass (row ``_read``) and the
        # pass now running (the other row), see kernels._gather_contact; they belong to
        # one State (``_counts_of``) and go into its snapshots.
        self._contacts = ti.ndarray(ti.i32, shape=(2, n))  # zeroed by the first step
        self._read = 0
        self._counts_of = None
        self._own_count = ti.ndarray(ti.i32, shape=n)
        self._moved = ti.ndarray(ti.i32, shape=n)  # 1: the last build made its row anew
        self._longest = ti.ndarray(ti.i32, shape=1)
        spread, spread_starts = spread_blocks(model.data)
        self._spread = _ndarray(spread, ti.i32)
        self._spread_starts = _ndarray(spread_starts, ti.i32)
        self._boxes = ti.ndarray(ti.math.vec3, shape=(6, spread_starts.shape[0] - 1))
        self._measure = ti.ndarray(ti.f32, shape=(model.num_garments, 2))
        # The margin (m) the lists held were built with: the config's, or a wider one
        # for a substep run again (kernels._redo_margin); builds write it, checks read it.
        self._list_margin = ti.ndarray(ti.f32, shape=1)
        self._list_margin.fill(self.config.contact_margin)
        # m, the same on the host, as the last build of _build_neighbors left it (what
        # decides whether a build may be partial); SERIAL's in-launch builds keep their own.
        self._built_margin = None
        self.stats = ContactStats()
        # m: each garment's typical (median) self-contact distance, what its particles may
        # travel a fraction of per substep (SolverConfig.max_substeps). Not the smallest:
        # a few fine particles at a seam or a strap would set the pace for a whole garment
        # (a onesie falling over took more substeps, for none of its layers' sake).
        radius = model.radius_d.to_numpy()[:n].astype(np.float64)
        self._garment_contact = np.array([
            2.0 * np.median(radius[model.garment_slice(g)]) for g in range(model.num_garments)
        ])  # fmt: skip
        self.substep_count = 0
        """Substeps run since the Solver was made (each frame at least ``substeps``)."""
        self._built_for = None
        self._crossings = None  # SolverConfig.crossing_guard: the edges' flags
        self._crossings_for = None  # the _crossings_key they are of
        self._substep_partitioned = Launcher(kernels.substep_partitioned)
        self._substep_colored = Launcher(kernels.substep_colored)
        self._lists_excess = Launcher(kernels.lists_excess)
        self._build = Launcher(kernels.build_neighbors)
        self._measure_particles = Launcher(kernels.measure_particles)
        self._undo_substep = Launcher(kernels.undo_substep)
        self._redo_margin = Launcher(kernels.redo_margin)
        self._step_frame_serial = Launcher(kernels.step_frame_serial)
        self._copy_frame = Launcher(kernels.copy_frame)
        self._frame_out = ti.ndarray(ti.i32, shape=8)
        self._num_colors = model.num_colors
        self._nbr_count.fill(0)
        # The Model's static per-particle arrays in one (see kernels.Props).
        props = np.column_stack([
            model.inv_mass_d.to_numpy()[:n], model.radius_d.to_numpy()[:n],
            model.thickness_d.to_numpy()[:n], np.sqrt(model.friction_d.to_numpy()[:n]),
        ])  # fmt: skip
        self._props = _ndarray(props, ti.f32, kernels.Props.n)
        # Where each particle may move without meeting a collider (kernels._collide): a
        # cache of the colliders' geometry, so no part of any State or Snapshot.
        self._room = ti.ndarray(ti.math.vec4, shape=n)
        self._room_for = None
        self.schedule = self._resolve_schedule()
        if self.config.crossing_guard:
            self._crossings = CrossingFlags(
                model.data.rest_positions, model.data.triangles,
                serial=self.schedule is SpringSchedule.SERIAL)
            self._frame_x = ti.ndarray(ti.math.vec3, shape=n)
            self._frame_v = ti.ndarray(ti.math.vec3, shape=n)
            self._frame_contacts = ti.ndarray(ti.i32, shape=(2, n))
        if self.schedule in (SpringSchedule.PARTITIONED, SpringSchedule.SERIAL):
            threads = int(ti.lang.impl.current_cfg().cpu_max_num_threads)
            order, blocks = partition_springs(model.data, BLOCKS_PER_THREAD * threads)
            d = model.data
            params = np.stack([d.spring_rest_length, d.spring_compliance, d.spring_damping], 1)
            self._pairs = _ndarray(d.spring_pairs[order], ti.i32, 2)
            self._params = _ndarray(params[order], ti.f32, 3)
            self._blocks = _ndarray(blocks, ti.i32, 2)

    def _resolve_schedule(self) -> SpringSchedule:
        schedule = self.config.spring_schedule
        if schedule is SpringSchedule.AUTO:
            cfg = ti.lang.impl.current_cfg()
            if cfg.arch not in (ti.x64, ti.arm64):
                schedule = SpringSchedule.COLORED
            elif (cfg.cpu_max_num_threads == 1
                  or self.model.num_particles < SERIAL_MAX_PARTICLES):
                schedule = SpringSchedule.SERIAL
            else:
                schedule = SpringSchedule.PARTITIONED
        return schedule

    # ------------------------------------------------------------------------------------
    def step(self, state_in: State, state_out: State, control: Control, dt: float) -> None:
        """Advance ``state_in`` by ``dt`` seconds into ``state_out`` (may be the same)."""
        model = self.model
        model.check()
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive number of seconds, got {dt}")
        for what, obj in (("state_in", state_in), ("state_out", state_out), ("control", control)):
            if obj.model is not model:
                raise ValueError(f"{what} belongs to another Model than this Solver's")
        if state_out is not state_in:
            state_out.assign(state_in)
        if self._crossings is None:
            self._run_frame(state_out, control, dt)
        else:
            self._run_guarded_frame(state_out, control, dt)
        self.step_count += 1
        if self.config.check_divergence:
            self._check_divergence(state_out, control)

    def _run_guarded_frame(self, state: State, control: Control, dt: float) -> None:
        """The frame of :meth:`_run_frame` under SolverConfig.crossing_guard: where it made
        a mesh edge pass through a triangle that did not before, it is undone and run
        again as 2, 4, then 8 frames of dt / 2, dt / 4 and dt / 8 (CROSSING_RUNS); the
        last run is kept whatever it gives (``stats.crossings_kept``)."""
        flags = self._crossings
        if self._crossings_for != _crossings_key(state, control):
            # set from outside since: flag where it starts
            control.sync()
            flags.update(state.x, control.enabled_d)
            flags.keep()
        start = self._save_frame(state, control)
        for run in range(CROSSING_RUNS):
            pieces = 1 << run
            for _ in range(pieces):
                self._run_frame(state, control, dt / pieces)
            new = flags.update(state.x, control.enabled_d)
            if new == 0:
                break
            if run + 1 == CROSSING_RUNS:
                if self.stats.crossings_kept == 0:
                    warnings.warn(
                        f"cloth contact: a frame made {new} mesh edges pass through "
                        f"triangles even at {pieces}x its substeps; kept (Solver.stats."
                        "crossings_kept counts such edges)", RuntimeWarning, stacklevel=3,
                    )  # fmt: skip
                self.stats.crossings_kept += new
                break
            self.stats.crossing_reruns += 1
            self._restore_frame(start, state, control)
        flags.keep()
        self._crossings_for = _crossings_key(state, control)

    def _save_frame(self, state: State, control: Control):
        """What :meth:`_restore_frame` needs to run a frame again from here: positions,
        velocities and contact counts (device copies) and the grippers' motion."""
        self._copy_frame(state.x, state.v, self._contacts, self._frame_x, self._frame_v,
                         self._frame_contacts, self.schedule is SpringSchedule.SERIAL)
        grippers = [(g.position.copy(), [w.copy() for w in g.waypoints], g.release_elapsed)
                    for g in control.grippers]
        return grippers, self._read, self._counts_of

    def _restore_frame(self, saved, state: State, control: Control) -> None:
        grippers, self._read, self._counts_of = saved
        self._copy_frame(self._frame_x, self._frame_v, self._frame_contacts, state.x, state.v,
                         self._contacts, self.schedule is SpringSchedule.SERIAL)
        for g, (position, waypoints, elapsed) in zip(control.grippers, grippers):
            g.position, g.waypoints[:] = position.copy(), [w.copy() for w in waypoints]
            g.release_elapsed = elapsed
        self._built_for = None  # built for positions of the run undone

    def _run_frame(self, state_out: State, control: Control, dt: float) -> None:
        """Advance ``state_out`` by one frame of ``dt`` s (the body of :meth:`step`)."""
        model = self.model
        cfg = self.config
        control.sync()
        handles = control.advance(dt)
        if control.grippers:  # else no particle is attached: the kernels never read them
            control.handle_d.from_numpy(handles)
        x, v = state_out.x, state_out.v
        substeps = self._frame_substeps(state_out, control, handles, dt)
        self.substep_count += substeps
        h = dt / substeps
        colliders = model.colliders
        # Lists stay valid while no two particles near each other can have closed in by
        # more than the margin by the next substep's contact passes (checked on where a
        # free substep takes them); a restore, another state or a change of enabled
        # garments invalidates them. Valid lists hold every contact, sorted, so a replay
        # from a snapshot sums the same terms in the same order however they were built.
        key = (id(state_out), id(control), control.enabled_version)
        contact_from = cfg.iterations
        if cfg.cloth_contact:
            contact_from -= cfg.contact_iterations or cfg.iterations
        tether = control.tether_d if cfg.long_range_attachments else control.no_tether_d
        if self._room_for != (id(colliders), colliders.version):  # new, or moved
            self._room.fill(-1.0)
            self._room_for = (id(colliders), colliders.version)
        if self._counts_of != id(state_out):
            self._contacts.fill(0)
            self._read, self._counts_of = 0, id(state_out)
        step_frame = (self._step_serial if self.schedule is SpringSchedule.SERIAL
                      else self._step_substeps)
        step_frame(x, v, control, tether, contact_from, substeps, h, key)

    def _frame_substeps(self, state: State, control: Control, handles: np.ndarray,
                        dt: float) -> int:
        """Substeps for the next frame of ``dt`` s (see SolverConfig.max_substeps): from
        each garment's top speed now, plus what gravity adds in the frame, and the
        grippers' speeds in it. A function of the state, so replays stay identical."""
        cfg = self.config
        if (cfg.max_substeps is None or cfg.max_substeps == cfg.substeps
                or self.model.num_garments == 0):
            return cfg.substeps
        speed = self.max_speeds(state, control).astype(np.float64)
        if control.grippers:
            travel = np.linalg.norm(handles[1, :, :3] - handles[0, :, :3], axis=-1)
            speed = np.maximum(speed, float(travel.max()) / dt)
        speed = speed + float(np.linalg.norm(self.model.gravity)) * dt
        if not np.all(np.isfinite(speed)):
            return cfg.max_substeps  # the divergence check after the frame reports it
        needed = speed * dt / (cfg.substep_travel * self._garment_contact)
        return int(min(cfg.max_substeps, max(cfg.substeps, math.ceil(needed.max()))))

    def _step_substeps(self, x, v, control: Control, tether, contact_from: int,
                       substeps: int, h: float, key) -> None:
        """One frame of the PARTITIONED or COLORED schedule: a launch per substep, with the
        neighbour-list checks and builds between them, and each substep whose contact
        passes read positions its lists were not valid for undone and run again."""
        cfg, model = self.config, self.model
        gx, gy, gz = model.gravity
        colliders = model.colliders
        partitioned = self.schedule is SpringSchedule.PARTITIONED
        contact = 2.0 * model.max_contact_radius
        contact_passes = cfg.iterations - contact_from
        excess = 0.0
        for sub in range(substeps):
            fresh = False  # lists built at this substep's start
            if cfg.cloth_contact:
                if self._built_for == key and (sub == 0 or not partitioned):
                    # The partitioned substep returns the check for the next one; at a frame
                    # start the state may have been set from outside since.
                    excess = self._lists_excess(
                        x, v, self._x_build, control.enabled_d, self._spread,
                        self._spread_starts, self._boxes, self._list_margin, gx, gy, gz, h,
                        contact,
                    )  # fmt: skip
                if self._built_for != key or excess > 0.0:
                    # Lists valid for this state need only the moved particles' rows anew.
                    self._build_neighbors(x, control, partial=self._built_for == key)
                    self._built_for, fresh = key, True
            alpha = (sub + 1) / substeps
            for run in range(kernels.MAX_SUBSTEP_RUNS):
                if partitioned:
                    result = self._substep_partitioned(
                        cfg.iterations, contact_from, x, v, self._x_prev, self._x_pred,
                        self._w, self._dx, self._lam, self._props, self._room,
                        control.enabled_d, control.attach_d, control.attach_offset_d,
                        control.handle_d, tether, control.tether_length_d, self._pairs,
                        self._params, self._blocks, self._nbr, self._nbr_count,
                        self._hits, self._contacts, self._x_build, self._v_start, self._spread,
                        self._spread_starts, self._boxes, *colliders.args,
                        colliders.num_colliders, alpha, gx, gy, gz, h, 1.0 / h,
                        cfg.contact_relaxation, self._read, self._list_margin, contact,
                    )  # fmt: skip
                else:
                    result = self._substep_colored(
                        self._num_colors, cfg.iterations, contact_from, x, v, self._x_prev,
                        self._x_pred, self._w, self._dx, self._lam, self._props, self._room,
                        control.enabled_d, control.attach_d, control.attach_offset_d,
                        control.handle_d, tether, control.tether_length_d,
                        model.spring_pairs_d, model.spring_params_d, model.color_offsets_d,
                        self._nbr, self._nbr_count, self._hits, self._contacts,
                        self._x_build, self._v_start, self._spread, self._spread_starts,
                        self._boxes, self._list_margin, *colliders.args,
                        colliders.num_colliders, alpha, gx, gy, gz, h, 1.0 / h,
                        cfg.contact_relaxation, self._read, contact,
                    )  # fmt: skip
                if result < kernels.LISTS_MISSED:
                    break
                if run + 1 == kernels.MAX_SUBSTEP_RUNS:
                    self._missed()
                    self._built_for = None  # not valid for what comes next either
                    break
                # Undo it and run it again on new lists: where they were built at its start,
                # the substep itself closed particles in by more than their margin, so the
                # next ones get a wider one (kernels._redo_margin).
                margin = cfg.contact_margin
                if fresh:
                    margin = self._redo_margin(self._boxes, self._list_margin)
                    self.stats.widened += 1
                self._undo_substep(x, v, self._x_prev, self._v_start)
                self.stats.redos += 1
                self._build_neighbors(x, control, margin)
                fresh = True
            excess = result if partitioned else 0.0
            self._read = (self._read + contact_passes) % 2

    def _step_serial(self, x, v, control: Control, tether, contact_from: int,
                     substeps: int, h: float, key) -> None:
        """One frame of :attr:`SpringSchedule.SERIAL` (see :func:`kernels.step_frame_serial`):
        one launch, and where a list outgrew its row, a regrowth and a launch on from
        that substep."""
        cfg, m = self.config, self.model
        gx, gy, gz = m.gravity
        colliders = m.colliders
        first, lists_state = 0, 1 if self._built_for == key else 0
        while True:
            self._step_frame_serial(
                cfg.iterations, contact_from, first, substeps, lists_state,
                self._frame_out, x, v, self._x_prev, self._x_pred, self._w, self._dx,
                self._lam, self._props, self._room, control.enabled_d, control.attach_d,
                control.attach_offset_d, control.handle_d, tether, control.tether_length_d,
                self._pairs, self._params, self._blocks, self._nbr, self._nbr_count,
                self._hits, self._contacts, self._x_build, self._v_start, self._spread,
                self._spread_starts, self._boxes, m.rest_d, m.radius_d, m.garment_d,
                m.excl_offsets_d, m.excl_indices_d, self._bucket_of, self._bucket_start,
                self._bucket_items, self._bucket_points, self._moved, self._own_count,
                self._longest,
                self._list_margin, *colliders.args, colliders.num_colliders, gx, gy, gz, h,
                1.0 / h, cfg.contact_relaxation, self._read, cfg.contact_margin,
                2.0 * m.max_contact_radius,
            )  # fmt: skip
            stopped, valid, builds, longest, redos, widened, missed, partials = (
                int(a) for a in self._frame_out.to_numpy())
            self.stats.builds += builds
            self.stats.partial_builds += partials
            self.stats.redos += redos
            self.stats.widened += widened
            self.stats.longest_list = max(self.stats.longest_list, longest)
            for _ in range(missed):
                self._missed()
            self._built_for = key if valid else None
            if stopped >= substeps:
                # each substep's contact passes flipped the count row (see the kernel)
                self._read = (self._read + substeps * (cfg.iterations - contact_from)) % 2
                return
            # A list outgrew its row: grow the rows (the regular build does) and go on,
            # with the margin that build was for.
            self.stats.regrowths += 1
            self._grow_lists(longest)
            self._build_neighbors(x, control, float(self._list_margin.to_numpy()[0]))
            self._built_for = key
            first, lists_state = stopped, 2

    def _missed(self) -> None:
        """A substep still found its lists invalid for its contact passes after
        kernels.MAX_SUBSTEP_RUNS runs on ever wider margins: kept (counted in
        ``stats.missed``, warned about once)."""
        if self.stats.missed == 0:
            warnings.warn(
                "cloth contact: particles closed in by more than the neighbour lists' "
                f"margin (up to {kernels.MAX_REDO_MARGIN} m) within one substep, so a "
                "contact may have been missed; raise substeps (Solver.stats.missed counts "
                "such substeps)", RuntimeWarning, stacklevel=4,
            )  # fmt: skip
        self.stats.missed += 1

    def _build_neighbors(self, x, control: Control, margin: float | None = None, *,
                         partial: bool = False) -> None:
        """Build the neighbour lists with ``margin`` m (None: the config's); while a list
        did not fit its row, grow the rows and build again (the kernel counts what each
        list needed). ``partial``: the lists are valid for ``x``'s state and complete, so
        where they hold this margin only the moved particles' rows are built anew
        (kernels._build_lists)."""
        m = self.model
        if margin is None:
            margin = self.config.contact_margin
        partial = partial and margin == self._built_margin
        while True:
            self._build(
                x, self._x_build, m.rest_d, m.radius_d, m.garment_d, control.enabled_d,
                m.excl_offsets_d, m.excl_indices_d, self._bucket_of, self._bucket_start,
                self._bucket_items, self._bucket_points, self._moved, self._own_count,
                self._nbr, self._nbr_count, self._longest, self._spread, self._spread_starts,
                self._boxes, self._list_margin, 2.0 * m.max_contact_radius, margin,
                int(partial),
            )  # fmt: skip
            self._built_margin = margin
            longest = int(self._longest.to_numpy()[0])
            self.stats.longest_list = max(self.stats.longest_list, longest)
            if longest <= self._nbr.shape[1]:
                break
            self._grow_lists(longest)  # new, empty rows: a full build
            self.stats.regrowths += 1
            partial = False
        self.stats.builds += 1
        self.stats.partial_builds += int(partial)

    def _grow_lists(self, longest: int) -> None:
        """Rows of the neighbour lists (and of the contact passes' partners) for
        ``longest`` partners and more (see :func:`_grown`)."""
        shape = (self.model.num_particles, _grown(longest))
        self._nbr = ti.ndarray(ti.i32, shape=shape)
        self._hits = ti.ndarray(ti.i32, shape=shape)

    def _check_divergence(self, state: State, control: Control) -> None:
        self._measure_particles(
            state.x, state.v, self.model.garment_d, control.enabled_d, self._measure
        )
        stats = self._measure.to_numpy()
        for g in range(self.model.num_garments):
            speed, bad = stats[g]
            name = self.model.garment_names[g]
            if bad > 0:
                raise SimulationDiverged(g, name, self.step_count, f"has {int(bad)} NaN/inf values")
            if speed > self.config.max_speed:
                raise SimulationDiverged(
                    g, name, self.step_count,
                    f"moves at {speed:.1f} m/s > max_speed {self.config.max_speed} m/s",
                )  # fmt: skip

    @property
    def neighbor_builds(self) -> int:
        """Neighbour-list builds since the Solver was made (``stats.builds``)."""
        return self.stats.builds

    def neighbor_overflow(self) -> int:
        """Contact candidates dropped at the last neighbour build: always 0 (the lists grow
        to hold every candidate); kept for the benchmarks' reports."""
        return 0

    def contact_pairs(self) -> int:
        """Particle pairs (each counted from both ends) in the current neighbour lists."""
        return int(self._nbr_count.to_numpy().sum())

    def max_speeds(self, state: State, control: Control) -> np.ndarray:
        """(G,) max particle speed per garment, m/s."""
        self._measure_particles(
            state.x, state.v, self.model.garment_d, control.enabled_d, self._measure
        )
        return self._measure.to_numpy()[:, 0].copy()

    # ------------------------------------------------------------------------------------
    def snapshot(self, state: State, control: Control) -> Snapshot:
        """Copy out everything that determines the future of ``state`` under ``control``."""
        if self._counts_of == id(state):
            counts = self._contacts.to_numpy()[self._read]
        else:
            counts = np.zeros(self.model.num_particles, np.int32)
        return Snapshot(state.positions(), state.velocities(), control.snapshot(),
                        self.step_count, counts)

    def restore(self, snap: Snapshot, state: State, control: Control) -> None:
        state.set_positions(snap.positions)
        state.set_velocities(snap.velocities)
        control.restore(snap.control)
        self.step_count = snap.step_count
        self._built_for = None
        counts = np.zeros((2, self.model.num_particles), np.int32)
        if snap.contact_counts is not None:
            counts[0] = snap.contact_counts
        self._contacts.from_numpy(counts)
        self._read, self._counts_of = 0, id(state)


#: Neighbour slots per particle to start with; rows grow when a list needs more.
INITIAL_NEIGHBOR_CAPACITY = 32


@dataclasses.dataclass
class ContactStats:
    """Counters of the cloth-contact neighbour lists since the Solver was made.

    Attributes:
        builds: list builds.
        partial_builds: of them, builds that made only the moved particles' rows anew
            (the lists were valid, of the config's margin: kernels._build_lists).
        regrowths: builds redone because a list was longer than its row (the rows then
            grew: no candidate is ever dropped).
        longest_list: the most partners one particle had.
        redos: substeps undone and run again because their contact passes read
            positions the lists were not valid for (moved further than the free substep
            the check before them predicted).
        widened: builds for such a substep with a wider margin than the config's: lists
            built at its start were not valid for it either (it closed particles in by
            more than the margin itself).
        missed: substeps kept although their last run (of kernels.MAX_SUBSTEP_RUNS, on
            ever wider margins) still found its lists invalid, so a contact may have been
            missed (warned about once); 0 unless particles move centimetres in a substep.
    """

    builds: int = 0
    partial_builds: int = 0
    regrowths: int = 0
    longest_list: int = 0
    redos: int = 0
    widened: int = 0
    missed: int = 0
    crossing_reruns: int = 0
    crossings_kept: int = 0


def _crossings_key(state: State, control: Control) -> tuple:
    """What the crossing guard's flags are of: a State as the host last wrote it, and a
    Control's enabled garments."""
    return id(state), state.version, id(control), control.enabled_version


def _grown(needed: int) -> int:
    """Row capacity for ``needed`` items with room to spare (a power of two >= 5/4 of it)."""
    return 1 << int(math.ceil(math.log2(max(needed, 1) * 1.25)))


#: Particles per block of the neighbour-list validity check (at most). The check bounds
#: how far two particles may have closed in by the spread of their blocks' displacements,
#: so blocks are compact patches of one garment: a swinging or unfolding garment moves
#: each patch nearly rigidly. In mesh order (outline first) a block of 256 spanned a whole
#: garment: a sofa retrieval rebuilt the lists 11.8 times a frame, 8.4 with patches.
SPREAD_BLOCK_PARTICLES = 64


def spread_blocks(
    data: ModelData, size: int = SPREAD_BLOCK_PARTICLES
) -> tuple[np.ndarray, np.ndarray]:
    """Blocks of at most ``size`` particles for the neighbour-list check: each garment's
    particles split by recursive median bisection of their rest positions along the
    longest side. Returns ``spread`` (N,) int32, the particles block by block, and
    ``starts`` (B+1,) int32, where each block starts in it. Deterministic."""
    rest = np.asarray(data.rest_positions, dtype=np.float64)
    blocks: list[np.ndarray] = []
    for g in range(data.num_garments):
        pending = [np.arange(data.particle_offsets[g], data.particle_offsets[g + 1])]
        while pending:
            part = pending.pop()
            if part.size <= size:
                if part.size:
                    blocks.append(part)
                continue
            pieces = -(-part.size // size)
            p = rest[part]
            axis = int(np.argmax(p.max(axis=0) - p.min(axis=0)))
            part = part[np.argsort(p[:, axis], kind="stable")]
            cut = part.size * (pieces // 2) // pieces
            pending += [part[cut:], part[:cut]]  # the first half is split first
    spread = np.concatenate(blocks) if blocks else np.zeros(0, np.int64)
    starts = np.concatenate([[0], np.cumsum([b.size for b in blocks])])
    return spread.astype(np.int32), starts.astype(np.int32)


BLOCKS_PER_THREAD = 4
MIN_BLOCK_SPRINGS = 2048
MAX_CROSSING_FRACTION = 0.1


def partition_springs(
    data: ModelData, target_blocks: int, min_springs: int = MIN_BLOCK_SPRINGS,
    max_crossing: float = MAX_CROSSING_FRACTION,
) -> tuple[np.ndarray, np.ndarray]:
    """Split particles into contiguous blocks for :attr:`SpringSchedule.PARTITIONED`.

    Each garment gets blocks in proportion to its springs (at least ``min_springs`` each),
    cut at spring-count quantiles of the particle index; a garment whose cuts would make
    more than ``max_crossing`` of its springs cross blocks (an index order that is not
    spatially coherent) stays one block. Returns ``order`` (S,): springs in schedule
    order (block by block, then the crossing springs; colour order kept within each), and
    ``blocks`` (B+2, 2) int32 of (first particle, first spring), see
    :func:`kernels.substep_partitioned`.
    """
    pairs = data.spring_pairs.astype(np.int64)
    n, total = data.num_particles, max(data.num_springs, 1)
    low = pairs.min(axis=1) if pairs.size else np.zeros(0, np.int64)
    cuts = [0]
    for g in range(data.num_garments):
        a, b = int(data.particle_offsets[g]), int(data.particle_offsets[g + 1])
        mine = np.sort(low[(low >= a) & (low < b)])
        k = max(1, min(round(target_blocks * mine.size / total), mine.size // min_springs))
        inner = sorted({int(mine[(q * mine.size) // k]) for q in range(1, k)} - {a})
        if inner:
            edges = np.asarray([a, *inner, b])
            sel = (low >= a) & (low < b)
            side = np.searchsorted(edges, pairs[sel], side="right")
            if np.mean(side[:, 0] != side[:, 1]) > max_crossing:
                inner = []
        cuts.extend([*inner, b])
    cuts = np.asarray(cuts, dtype=np.int64)
    num_blocks = cuts.shape[0] - 1
    block_of = np.searchsorted(cuts, np.arange(n), side="right") - 1
    bi, bj = block_of[pairs[:, 0]], block_of[pairs[:, 1]]
    key = np.where(bi == bj, bi, num_blocks)
    order = np.argsort(key, kind="stable")
    starts = np.concatenate([[0], np.cumsum(np.bincount(key, minlength=num_blocks + 1))])
    blocks = np.stack([np.concatenate([cuts, [n]]), starts], axis=1).astype(np.int32)
    return order, blocks


__all__ = [
    "MAX_GRIPPERS", "ContactStats", "SimulationDiverged", "Snapshot", "Solver", "SolverConfig",
    "SpringSchedule",
]  # fmt: skip
