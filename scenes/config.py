"""Scene configuration: frozen, validated dataclasses, and the registry of scenes.

A scene is data: which fixture, where the camera is, where garments spawn, how the pile
settles, the retrieval trajectory and the regions that judge success. The one code path
in :mod:`scenes.pile` builds every scene from its config.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Callable

import numpy as np

from taichi_garment.garments import GarmentCategory
from taichi_garment.solver import SolverConfig
from taichi_garment.validation import require as _require

# ---------------------------------------------------------------------------------------
# Limits and sizes every scene, environment and command line shares (one home each).

GARMENT_COUNT_RANGE = (1, 9)
"""Garments a pile may hold: the limit of ``SceneConfig.num_garments`` and of every
``--garments`` flag."""
RESOLUTION_RANGE_M = (0.005, 0.2)
"""Garment edge lengths (m) a scene accepts: finer takes hours, coarser is not cloth."""
RESOLUTION_SCALE_RANGE = (0.5, 8.0)
"""Multiples of each category's default edge length a scene accepts
(``SceneConfig.resolution_scale`` and every ``--resolution-scale`` flag)."""
OBSERVATION_POINTS = 4096
"""Points of an observed cloud (the paper's N): the default ``--num-points``."""
MIN_OBSERVATION_POINTS = 16
"""The smallest observation a network can take (PointNet++ samples from it)."""


def pile_settings_problem(*, garments: int | None = None, resolution: float | None = None,
                          resolution_scale: float | None = None) -> str | None:
    """What is wrong with the pile settings of a run (None: nothing; None settings are the
    scene's own): a garment count outside :data:`GARMENT_COUNT_RANGE`, an edge length
    outside :data:`RESOLUTION_RANGE_M`, a scale outside :data:`RESOLUTION_SCALE_RANGE`, or
    both an edge length and a scale."""
    g_lo, g_hi = GARMENT_COUNT_RANGE
    if garments is not None and not g_lo <= garments <= g_hi:
        return f"--garments must be in [{g_lo}, {g_hi}], got {garments}"
    r_lo, r_hi = RESOLUTION_RANGE_M
    s_lo, s_hi = RESOLUTION_SCALE_RANGE
    if resolution is not None and not r_lo <= resolution <= r_hi:  # also refuses nan
        return f"--resolution must be in [{r_lo:g}, {r_hi:g}] m, got {resolution}"
    if resolution_scale is not None and not s_lo <= resolution_scale <= s_hi:
        return f"--resolution-scale must be in [{s_lo:g}, {s_hi:g}], got {resolution_scale}"
    if resolution is not None and resolution_scale is not None:
        return "give --resolution or --resolution-scale, not both"
    return None


def _default_arch() -> str:
    import inspect

    from taichi_garment.runtime import Arch, init

    return Arch(inspect.signature(init).parameters["arch"].default).value


DEFAULT_ARCH = _default_arch()
"""Taichi backend of a command or config that names none: ``taichi_garment.init``'s own
(``auto``: a GPU if found, else the CPU)."""


def _vec(value, name: str, n: int = 3) -> tuple[float, ...]:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    _require(arr.shape == (n,) and np.all(np.isfinite(arr)), f"{name} must be {n} finite floats")
    return tuple(float(a) for a in arr)


class FixtureKind(enum.Enum):
    WASHER = "washer"
    SOFA = "sofa"
    BASKET = "basket"


class Approach(enum.Enum):
    """Heuristic gripper orientation for a retrieval (the paper's per-scene rule)."""

    CAMERA_RAY = "camera_ray"  # washer: reach in along the viewing ray
    TOP_DOWN = "top_down"  # sofa, basket: from above


@dataclasses.dataclass(frozen=True)
class BoxRegion:
    """Axis-aligned box [lo, hi] in m (world frame)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self):
        object.__setattr__(self, "lo", _vec(self.lo, "lo"))
        object.__setattr__(self, "hi", _vec(self.hi, "hi"))
        _require(all(a < b for a, b in zip(self.lo, self.hi)), "BoxRegion needs lo < hi")

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,3) m -> (N,) bool."""
        p = np.asarray(points)
        return np.all((p >= self.lo) & (p <= self.hi), axis=1)


@dataclasses.dataclass(frozen=True)
class CylinderRegion:
    """Solid cylinder: points within ``radius`` m of the axis through ``center`` along the
    unit ``axis``, and within ``half_length`` m of the centre along it."""

    center: tuple[float, float, float]
    axis: tuple[float, float, float]
    radius: float
    half_length: float

    def __post_init__(self):
        object.__setattr__(self, "center", _vec(self.center, "center"))
        a = np.asarray(_vec(self.axis, "axis"))
        _require(np.linalg.norm(a) > 0, "axis must be non-zero")
        object.__setattr__(self, "axis", tuple(float(c) for c in a / np.linalg.norm(a)))
        _require(self.radius > 0 and self.half_length > 0, "radius, half_length must be > 0")

    def contains(self, points: np.ndarray) -> np.ndarray:
        d = np.asarray(points) - self.center
        along = d @ np.asarray(self.axis)
        radial = np.linalg.norm(d - along[:, None] * np.asarray(self.axis), axis=1)
        return (np.abs(along) <= self.half_length) & (radial <= self.radius)


Region = BoxRegion | CylinderRegion


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera: position m, yaw about +z from +x (deg), pitch down (deg), image size
    in pixels and vertical field of view (deg)."""

    position: tuple[float, float, float]
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    width: int = 512
    height: int = 512
    fov_y_deg: float = 40.0

    def __post_init__(self):
        object.__setattr__(self, "position", _vec(self.position, "camera position"))
        _require(16 <= self.width <= 4096 and 16 <= self.height <= 4096, "bad image size")
        _require(1.0 < self.fov_y_deg < 170.0, "fov_y_deg must be in (1, 170)")

    def camera(self):
        from taichi_garment.camera import Camera, CameraIntrinsics

        intr = CameraIntrinsics.from_fov(self.width, self.height, self.fov_y_deg)
        return Camera.from_position_pitch(
            self.position, self.yaw_deg, self.pitch_deg, intrinsics=intr
        )


@dataclasses.dataclass(frozen=True)
class LoadingConfig:
    """Build the pile in a loading pose of the container, then turn it into place.

    Front-loading washers are filled through the door, but a pile is simplest to make by
    dropping garments into an upright drum: the pile is settled in the upright drum
    (``pivot`` m is the drum centre there), then rotated rigidly (an isometry, so no spring
    is strained) by ``angle_deg`` about ``axis`` and moved to ``target`` m. While loading,
    the container's wall extends ``funnel`` m higher so long garments fall in.
    """

    pivot: tuple[float, float, float]
    axis: tuple[float, float, float]
    angle_deg: float
    target: tuple[float, float, float]
    funnel: float = 0.5

    def __post_init__(self):
        _require(0 <= self.funnel <= 3, "funnel must be in [0, 3] m")
        for name in ("pivot", "axis", "target"):
            object.__setattr__(self, name, _vec(getattr(self, name), name))

    def rotation(self) -> np.ndarray:
        a = np.asarray(self.axis) / np.linalg.norm(self.axis)
        t = math.radians(self.angle_deg)
        k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        return np.eye(3) + math.sin(t) * k + (1 - math.cos(t)) * (k @ k)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points) - self.pivot) @ self.rotation().T + self.target


@dataclasses.dataclass(frozen=True)
class SpawnConfig:
    """Where and how garments are dropped into the fixture, one after another.

    Attributes:
        center: (3,) m, x-y centre of the drop and the floor of the stack height search.
        jitter_xy: m, uniform random x-y offset of each drop.
        drop_gap: m, clearance between the lowest point of a garment and the pile top.
        tilt_deg: (min, max) tilt of the garment plane from horizontal; 90 drops it
            hanging, so it folds onto itself as it lands (cluttered, not flat).
        min_drop_height: m, lowest point of a garment is at least this high.
    """

    center: tuple[float, float, float]
    jitter_xy: float = 0.05
    drop_gap: float = 0.05
    tilt_deg: tuple[float, float] = (60.0, 90.0)
    min_drop_height: float = 0.5

    def __post_init__(self):
        object.__setattr__(self, "center", _vec(self.center, "spawn center"))
        _require(self.jitter_xy >= 0 and self.drop_gap >= 0, "jitter_xy, drop_gap must be >= 0")
        lo, hi = self.tilt_deg
        _require(0.0 <= lo <= hi <= 90.0, "tilt_deg must be 0 <= min <= max <= 90")


@dataclasses.dataclass(frozen=True)
class SettleConfig:
    """When a pile counts as at rest.

    Attributes:
        rest_speed: m/s; at rest when the RMS particle speed stays below it.
        max_time_per_garment: s of simulation allowed after each drop.
        final_time: s, cap of the final settle (after loading, if any).
        min_time_per_garment: s, always simulated after a drop (it must land first).
    """

    rest_speed: float = 0.03
    max_time_per_garment: float = 2.0
    min_time_per_garment: float = 0.6
    final_time: float = 2.0

    def __post_init__(self):
        _require(self.rest_speed > 0, "rest_speed must be > 0 m/s")
        _require(0 < self.min_time_per_garment <= self.max_time_per_garment, "bad settle times")
        _require(self.final_time >= 0, "final_time must be >= 0 s")


@dataclasses.dataclass(frozen=True)
class RetrievalConfig:
    """The fixed retrieval trajectory and the pick-and-place motion.

    ``waypoints`` are visited after the grasp; a ``None`` coordinate keeps the handle's
    current value (e.g. lift straight up: ``(None, None, 1.05)``). A retrieval ends over
    ``target_region`` (the basket or washer beside the fixture); the rules that judge it
    are the scene's :class:`JudgeConfig`.

    Attributes:
        grasp_radius: m between cloth surfaces; every particle whose surface is this close
            to the grasped particle's is attached (its centre within grasp_radius plus the
            contact distance of the two, see ``Control.grasp(between_surfaces=True)``).
            Layers rest one contact distance apart (~2 cm at ``--resolution-scale 2``,
            the paper's PhysX ~8 mm), so a radius between centres would reach the layer
            below in the paper and never here; between surfaces it does in both.
        grasp_stiffness: N/m of the grasp, shared by the particles it holds (None: a
            rigid grasp, ``Control.grasp(stiffness=...)``). A rigid grasp pushes what is in
            its way with unbounded force: random sofa pick-and-places crushed cloth
            against the pile and, let go, threw it metres up (a quarter of them). 500 N/m
            holds a 0.2 kg garment 4 mm below the handle.
        snap_distance: m; an action point farther than this from every garment grasps
            nothing.
        speed: gripper speed, m/s.
        place_lift: m, height above the pick and place points of a pick-and-place move.
        release_clearance: m; after the waypoints a retrieval lowers the target until its
            lowest particle is this high above the floor of ``target_region`` (or rests on
            something), then releases: a garment dropped from the carry height swings
            and lands half outside the region.
        release_time: s over which a compliant grasp loosens when it lets go
            (``Control.release(duration=...)``), part of ``release_settle_time``.
        release_settle_time: s simulated after a release.
    """

    approach: Approach
    waypoints: tuple[tuple[float | None, float | None, float | None], ...]
    target_region: Region
    grasp_radius: float = 0.02
    grasp_stiffness: float | None = 500.0
    snap_distance: float = 0.05
    speed: float = 0.6
    place_lift: float = 0.15
    release_clearance: float = 0.05
    release_time: float = 0.2
    release_settle_time: float = 1.0

    def __post_init__(self):
        _require(0 < self.place_lift < 1, "place_lift must be in (0, 1) m")
        _require(len(self.waypoints) > 0, "a retrieval needs at least one waypoint")
        _require(0 < self.grasp_radius < 0.2, "grasp_radius must be in (0, 0.2) m")
        _require(self.grasp_stiffness is None or (math.isfinite(self.grasp_stiffness)
                                                  and self.grasp_stiffness > 0),
                 "grasp_stiffness must be None or > 0 N/m")
        _require(0 < self.speed <= 5, "speed must be in (0, 5] m/s")
        _require(self.release_settle_time >= 0, "release_settle_time must be >= 0 s")
        _require(0 <= self.release_time <= self.release_settle_time,
                 "release_time must be in [0, release_settle_time] s")
        _require(0 <= self.release_clearance < 1, "release_clearance must be in [0, 1) m")


@dataclasses.dataclass(frozen=True)
class JudgeConfig:
    """The success rules of an action (applied by :mod:`scenes.judge`).

    Amounts of cloth are areas (rest area of a garment's particles, m^2) or area fractions,
    never particle counts, so a verdict is the same at every garment resolution. The
    paper's code counts particles: the target touched the floor at >= 50 particles (of
    ~2,500, i.e. 2 %) below 0.05 m.

    Attributes:
        floor_height: m; cloth below this height and outside the pile region lies on the
            floor (not on the fixture's own bottom: a basket's is near z = 0).
        floor_fraction: the target touched the floor when more than this fraction of its
            area lies on the floor (the paper's 50 of ~2,500 particles) ...
        floor_min_area: m^2, ... and more than this area: the floor patch that any garment
            needs (a 6 cm square by default), so that a small garment at a coarse
            resolution does not fail on one or two particles.
        dragged_fraction: another garment was dragged out by an action when its fraction
            of area outside the pile region grew by more than this during the action
            (measured against the action's start, so an earlier action's leftovers do not
            fail later ones).
        placed_outside_fraction: a pick-and-place fails when more than this fraction of its
            garment's area ends outside the pile region.
        target_fraction: a retrieval succeeded when more than this fraction of the target's
            area ends in the retrieval's target region.
    """

    floor_height: float = 0.05
    floor_fraction: float = 0.02
    floor_min_area: float = 0.004
    dragged_fraction: float = 0.25
    placed_outside_fraction: float = 0.25
    target_fraction: float = 0.5

    def __post_init__(self):
        _require(0 <= self.floor_height < 1, "floor_height must be in [0, 1) m")
        _require(0 < self.floor_fraction < 1, "floor_fraction must be in (0, 1)")
        _require(0 <= self.floor_min_area < 1, "floor_min_area must be in [0, 1) m^2")
        for name in ("dragged_fraction", "placed_outside_fraction", "target_fraction"):
            _require(0 < getattr(self, name) < 1, f"{name} must be in (0, 1)")


@dataclasses.dataclass(frozen=True)
class SupportConfig:
    """The ground-truth support relation (:func:`scenes.judge.support_relation`): garment b
    rests on garment a when more than ``min_area`` m^2 of b's cloth lies on a. A particle
    of b lies on a when a particle of a is within ``radius`` m of it horizontally and
    below it by less than ``gap`` m, both measured between cloth surfaces: the garments'
    contact radii (which keep layers apart and grow with the edge length) are added, so
    the relation is the same at every garment resolution."""

    radius: float = 0.02
    gap: float = 0.02
    min_area: float = 0.003

    def __post_init__(self):
        _require(0 < self.radius < 0.5, "support radius must be in (0, 0.5) m")
        _require(0 < self.gap < 0.5, "support gap must be in (0, 0.5) m")
        _require(self.min_area >= 0, "support min_area must be >= 0 m^2")


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Everything that distinguishes one scene from another.

    ``garment_scale`` uniformly scales generated garments (and their edge length, so the
    particle count is unchanged): particle contact keeps cloth layers about 0.8 edge
    lengths apart, so a pile is bulkier than real laundry and a small container holds
    smaller garments.

    ``resolution_scale`` multiplies every category's default edge length (2: about a
    quarter of the particles); an explicit ``resolution`` (m) given to the pile builder
    overrides it. ``python -m affordance.resolution`` measures what coarser garments do to
    the retrieval outcomes.

    ``max_crossings_between_garments``: pile acceptance's last guard: a settled pile in
    which more than this many mesh edges of one garment pass through another garment's
    triangles (:func:`taichi_garment.diagnostics.model_crossings`) is redrawn, as is one
    with a garment outside the region (``max_outside_fraction``); None turns the check off.
    Garments threaded through each other would be dragged out together by any retrieval.
    Self-crossings within a garment are not counted: they entangle no two garments. (The
    scenes' solver keeps frames from making either kind: ``SolverConfig.crossing_guard``.)
    """

    name: str
    fixture: FixtureKind
    camera: CameraConfig
    spawn: SpawnConfig
    pile_region: Region
    retrieval: RetrievalConfig
    loading: LoadingConfig | None = None
    judge: JudgeConfig = JudgeConfig()
    support: SupportConfig = SupportConfig()
    settle: SettleConfig = SettleConfig()
    # Piles are made and garments retrieved with as many more substeps as fast garments
    # need (SolverConfig.max_substeps). Garments land at ~3 m/s: at a fixed 40 substeps
    # the washer's seed-3 pile settled with 127 edges through the scarf, with the rule 14.
    # A garment that falls or snaps back in a retrieval does as much: retrievals from the
    # seed-3 piles left 76 crossing edges in the basket (none before, none with the rule)
    # and 64 in the sofa (15 before, 18 with it), for 32 % and 16 % more substeps.
    # What the rule does not catch, layers pressed through each other at low speed (the
    # washer's seed-1 pile, turned into the drum, ended with 52 edges through the
    # underpants, its seed-3 pile with 14), the crossing guard does: a frame that made a
    # crossing is run again with more substeps (0 and 0 after 26 and 1 such frames).
    solver: SolverConfig = SolverConfig(max_substeps=200, crossing_guard=True)
    fixture_friction: float = 0.6
    num_garments: tuple[int, int] = (3, 5)
    categories: tuple[GarmentCategory, ...] = tuple(GarmentCategory)
    resolution_scale: float = 1.0
    garment_scale: float = 1.0
    max_outside_fraction: float = 0.05
    max_crossings_between_garments: int | None = 0
    max_pile_attempts: int = 6

    def __post_init__(self):
        lo, hi = self.num_garments
        g_lo, g_hi = GARMENT_COUNT_RANGE
        _require(g_lo <= lo <= hi <= g_hi,
                 f"num_garments must satisfy {g_lo} <= min <= max <= {g_hi}")
        _require(len(self.categories) >= 1, "at least one garment category")
        s_lo, s_hi = RESOLUTION_SCALE_RANGE
        _require(s_lo <= self.resolution_scale <= s_hi,
                 f"resolution_scale must be in [{s_lo:g}, {s_hi:g}]")
        _require(0.2 <= self.garment_scale <= 2.0, "garment_scale must be in [0.2, 2]")
        _require(0 <= self.max_outside_fraction < 1, "max_outside_fraction in [0, 1)")
        _require(self.max_crossings_between_garments is None
                 or (isinstance(self.max_crossings_between_garments, int)
                     and self.max_crossings_between_garments >= 0),
                 "max_crossings_between_garments must be None or an int >= 0")
        _require(self.fixture_friction >= 0, "fixture_friction must be >= 0")

    def replace(self, **changes) -> SceneConfig:
        return dataclasses.replace(self, **changes)


_REGISTRY: dict[str, Callable[[], SceneConfig]] = {}


def register(name: str):
    """Decorator: register a zero-argument factory of a :class:`SceneConfig`."""

    def deco(factory):
        _REGISTRY[name] = factory
        return factory

    return deco


def scene_names() -> tuple[str, ...]:
    from scenes import library  # noqa: F401  (registers the built-in scenes)

    return tuple(sorted(_REGISTRY))


def get_scene(name: str) -> SceneConfig:
    """The config of a registered scene; an unknown name lists the valid ones."""
    names = scene_names()
    if name not in _REGISTRY:
        raise ValueError(f"unknown scene {name!r}; valid scenes: {', '.join(names)}")
    return _REGISTRY[name]()
