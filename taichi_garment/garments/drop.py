"""Drop garments onto a floor with the cloth engine (settling check and contact sheets)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from taichi_garment.garments.materials import material_for
from taichi_garment.garments.mesh import GarmentMesh
from taichi_garment.geometry.transform import Transform


@dataclasses.dataclass(frozen=True, eq=False)
class DropResult:
    """Outcome of dropping one garment.

    Attributes:
        name: the garment's name.
        positions: (V, 3) float64 final particle positions, m (world frame; the garment was
            translated to its own spot on the floor, see ``offset``).
        offset: (3,) translation that was applied to the garment's canonical pose before
            the (random) tilt was applied around its centre, m.
        max_speed: fastest particle at the end, m/s.
        peak_stretch: largest edge strain l / l_rest - 1 over the recorded frames (every 5th;
            includes the transient at impact).
        final_stretch: largest edge strain at the end (the settled state).
        min_z: lowest particle at the end, m.
        finite: False if any position became NaN/inf.
        stand: (x, y, z, radius) m of the ball it was dropped over (None: floor only).
    """

    name: str
    positions: np.ndarray
    offset: np.ndarray
    max_speed: float
    peak_stretch: float
    final_stretch: float
    min_z: float
    finite: bool
    stand: tuple[float, float, float, float] | None = None


#: Substeps per frame for drops (see ``drop_on_floor``'s ``config``).
DROP_SUBSTEPS = 20


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def place_for_drop(
    meshes: Sequence[GarmentMesh],
    *,
    height: float = 0.1,
    tilt_deg: tuple[float, float] = (10.0, 35.0),
    spacing: float = 0.3,
    seed: int = 0,
    stand: float = 0.0,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Initial poses for a drop: each garment tilted about a random horizontal axis by an
    angle drawn from ``tilt_deg`` (deg), laid out in a row along x ``spacing`` m apart
    (no overlap in x-y), lowest point ``height`` m above z = 0 (above the top of its
    ball, see :func:`stand_for`, when ``stand`` > 0).

    Returns:
        per garment (positions (V, 3) m, offset (3,) m).
    """
    rng = np.random.default_rng(seed)
    out, cursor = [], 0.0
    for mesh in meshes:
        phi = rng.uniform(0.0, 2 * math.pi)
        tilt = math.radians(rng.uniform(*tilt_deg))
        r = _rotation(np.array([math.cos(phi), math.sin(phi), 0.0]), tilt)
        x = mesh.vertices @ r.T
        radius = float(np.linalg.norm(x[:, :2], axis=1).max())
        top = 2.0 * stand * radius
        offset = np.array([cursor + radius, 0.0, top + height - float(x[:, 2].min())])
        cursor += 2.0 * radius + spacing
        out.append((x + offset, offset))
    return out


def stand_for(positions: np.ndarray, stand: float) -> tuple[float, float, float, float]:
    """The ball a garment posed by :func:`place_for_drop` drapes over: (x, y, z, radius)
    m, resting on the floor under the garment's x-y centre, radius ``stand`` times the
    garment's x-y half-extent."""
    x = np.asarray(positions, dtype=np.float64)
    centre = 0.5 * (x[:, :2].min(axis=0) + x[:, :2].max(axis=0))
    half = float(np.linalg.norm(x[:, :2] - centre, axis=1).max())
    r = stand * half
    return float(centre[0]), float(centre[1]), r, r


def _strain(mesh: GarmentMesh, edges: np.ndarray, rest: np.ndarray, x: np.ndarray) -> float:
    return float(np.max(np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1) / rest - 1.0))


def drop_on_floor(
    meshes: Sequence[GarmentMesh],
    *,
    seconds: float = 2.0,
    fps: int = 60,
    height: float = 0.1,
    tilt_deg: tuple[float, float] = (10.0, 35.0),
    seed: int = 0,
    floor_friction: float = 0.6,
    materials=None,
    config=None,
    arch: str = "cpu",
    progress: bool = False,
    stand: float = 0.0,
) -> list[DropResult]:
    """Simulate ``meshes`` falling onto the plane z = 0 for ``seconds`` s, all in one model.

    Args:
        meshes: garments in their canonical pose.
        seconds: simulated time, s. fps: frames per second (one ``Solver.step`` each).
        height: lowest point's initial height above the floor, m.
        tilt_deg: range of the random initial tilt, deg; seed: its RNG seed.
        floor_friction: Coulomb coefficient of the floor.
        materials: one ClothMaterial per mesh (default: :func:`material_for` its category).
        config: ``taichi_garment.SolverConfig`` (default: :data:`DROP_SUBSTEPS` substeps).
            With the engine's 10 substeps, the impact of a tilted drop sometimes tucks a
            seam of a fine mesh (e.g. a glove's) between its layers, where distance-only
            springs hold it for good (edges stay >50 % stretched).
        arch: passed to ``taichi_garment.ensure_init`` if Taichi is not yet initialised.
        progress: show a tqdm bar over frames.
        stand: > 0 drops each garment over a ball on the floor (radius ``stand`` times
            the garment's half-extent, :func:`stand_for`) so that it drapes; 0: the flat
            floor only.

    Returns:
        one :class:`DropResult` per mesh, in order.
    """
    import taichi_garment as tg

    meshes = list(meshes)
    if not meshes:
        raise ValueError("drop_on_floor needs at least one garment")
    if not (seconds > 0 and fps > 0):
        raise ValueError("seconds and fps must be > 0")
    if materials is None:
        materials = [
            material_for(m.category) if m.category is not None else tg.ClothMaterial()
            for m in meshes
        ]
    if len(materials) != len(meshes):
        raise ValueError(f"got {len(materials)} materials for {len(meshes)} garments")
    tg.ensure_init(arch)
    if not (math.isfinite(stand) and 0.0 <= stand < 1.0):
        raise ValueError(f"stand must be in [0, 1), got {stand!r}")
    poses = place_for_drop(meshes, height=height, tilt_deg=tilt_deg, seed=seed, stand=stand)
    builder = tg.ModelBuilder()
    stands = [stand_for(x0, stand) if stand > 0 else None for x0, _ in poses]
    for k, (mesh, (x0, _), mat) in enumerate(zip(meshes, poses, materials)):
        builder.add_cloth(x0, mesh.triangles, material=mat, name=mesh.name)
        if stands[k] is not None:
            cx, cy, cz, r = stands[k]
            ball = tg.colliders.Sphere(radius=r, transform=Transform(position=(cx, cy, cz)))
            builder.add_collider(
                tg.colliders.Collider(ball, friction=floor_friction, name=f"stand{k}")
            )
    builder.add_collider(
        tg.colliders.Collider(
            tg.colliders.Plane(normal=(0.0, 0.0, 1.0), offset=0.0),
            friction=floor_friction,
            name="floor",
        )
    )
    model = builder.finalize()
    s0, s1 = model.state(), model.state()
    control = model.control()
    solver = tg.Solver(model, config or tg.SolverConfig(substeps=DROP_SUBSTEPS))
    offsets = model.particle_offsets
    edges = [m.edges() for m in meshes]
    rest = [m.edge_lengths() for m in meshes]
    worst = np.full(len(meshes), -np.inf)
    frames = max(1, int(round(seconds * fps)))
    steps = range(frames)
    if progress:
        from tqdm import tqdm

        steps = tqdm(steps, desc="drop", unit="frame", leave=False)
    finite = True
    for k in steps:
        try:
            solver.step(s0, s1, control, 1.0 / fps)
        except tg.SimulationDiverged:
            finite = False
            s0, s1 = s1, s0
            break
        s0, s1 = s1, s0
        # Strain is sampled every 5th frame: the peak comes at impact and lasts many frames.
        if k % 5 == 4 or k == frames - 1:
            x = s0.positions().astype(np.float64)
            for g, m in enumerate(meshes):
                xg = x[offsets[g] : offsets[g + 1]]
                if np.isfinite(xg).all():
                    worst[g] = max(worst[g], _strain(m, edges[g], rest[g], xg))
    x = s0.positions().astype(np.float64)
    v = s0.velocities().astype(np.float64)
    results = []
    for g, m in enumerate(meshes):
        xg, vg = x[offsets[g] : offsets[g + 1]], v[offsets[g] : offsets[g + 1]]
        ok = finite and bool(np.isfinite(xg).all() and np.isfinite(vg).all())
        results.append(
            DropResult(
                name=m.name,
                positions=xg,
                offset=poses[g][1],
                max_speed=float(np.linalg.norm(vg, axis=1).max()) if ok else math.inf,
                peak_stretch=float(worst[g]) if ok else math.inf,
                final_stretch=_strain(m, edges[g], rest[g], xg) if ok else math.inf,
                min_z=float(xg[:, 2].min()) if ok else math.nan,
                finite=ok,
                stand=stands[g],
            )
        )
    return results
