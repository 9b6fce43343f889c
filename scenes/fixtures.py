"""Fixtures: washing machine, sofa and basket as compositions of SDF primitives.

Dimensions are data (frozen dataclasses, metres, z up, the floor at z = 0). Each fixture
gives the colliders the solver uses and triangle meshes (from the same shapes) for the
camera and the USD stage, so what is rendered is what the cloth touches.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from scenes.config import FixtureKind
from taichi_garment.colliders import Collider
from taichi_garment.geometry import (
    Box,
    Cylinder,
    HollowCylinder,
    Plane,
    RoundedBox,
    Shape,
    Subtraction,
    Transform,
)

FLOOR_FRICTION = 0.6
# Turns local +z (the axis of cylinders and drums) into world -x: the drum opens to the door.
_Z_TO_MINUS_X = (0.0, 1.0, 0.0), -math.pi / 2


Mesh = tuple[np.ndarray, np.ndarray]  # vertices (V,3) m, triangles (F,3)


@dataclasses.dataclass(frozen=True, eq=False)
class Fixture:
    """Colliders plus render meshes of one fixture (the floor included).

    ``parts`` are (name, shape, mesh): the mesh is given where marching a CSG shape would
    waste triangles on flat faces, else None and the shape meshes itself.
    """

    kind: FixtureKind
    colliders: tuple[Collider, ...]
    parts: tuple[tuple[str, Shape, Mesh | None], ...]

    def meshes(self) -> tuple[tuple[str, np.ndarray, np.ndarray], ...]:
        """(name, vertices (V,3) m, triangles (F,3)) per part."""
        return _meshes(self)


@functools.lru_cache(maxsize=16)
def _meshes(fixture: Fixture):
    out = []
    for name, shape, given in fixture.parts:
        if given is not None:
            out.append((name, *given))
            continue
        if isinstance(shape, Plane):
            mesh = shape.mesh(resolution=4, size=6.0, center=(0.0, 0.0, 0.0))
        else:
            mesh = shape.mesh(resolution=24)
        out.append((name, np.asarray(mesh.vertices), np.asarray(mesh.faces)))
    return tuple(out)


def _quad_faces(quads: np.ndarray) -> np.ndarray:
    return np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])


def _box_faces(lo, hi, skip=(), inward=False) -> Mesh:
    """Axis-aligned box faces as quads; ``skip`` names faces ('-x', '+z', ...) to omit."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[hi[i] if (k >> i) & 1 else lo[i] for i in range(3)] for k in range(8)])
    faces = {
        "-x": [0, 4, 6, 2], "+x": [1, 3, 7, 5], "-y": [0, 1, 5, 4],
        "+y": [2, 6, 7, 3], "-z": [0, 2, 3, 1], "+z": [4, 5, 7, 6],
    }  # fmt: skip
    quads = np.array([q for name, q in faces.items() if name not in skip])
    tris = _quad_faces(quads)
    return corners, (tris[:, ::-1] if inward else tris)


def _merge(meshes: list[Mesh]) -> Mesh:
    verts, tris, base = [], [], 0
    for v, f in meshes:
        verts.append(v)
        tris.append(f + base)
        base += len(v)
    return np.concatenate(verts), np.concatenate(tris)


def _washer_cabinet_mesh(geom: WasherGeometry, sections: int = 64) -> Mesh:
    """Box without its front, a front panel with the round door hole, and the door tunnel."""
    sx, sy, sz = geom.cabinet_size
    _, cy, cz = geom.drum_center
    body = _box_faces((0, -sy / 2, 0), (sx, sy / 2, sz), skip=("-x",))
    ang = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    dirs = np.stack([np.cos(ang), np.sin(ang)], 1)
    # Where each ray from the door centre meets the square outline of the front.
    half = np.array([sy / 2, sz / 2])
    centre = np.array([cy, cz])
    reach = np.min(
        np.where(
            np.abs(dirs) > 1e-9,
            (np.sign(dirs) * half - (centre - [0, sz / 2]))
            / np.where(np.abs(dirs) > 1e-9, dirs, 1),
            np.inf,
        ),
        axis=1,
    )
    inner = centre + geom.door_radius * dirs
    outer = centre + reach[:, None] * dirs
    depth = geom.front_panel / 2
    ring = np.concatenate(
        [
            np.column_stack([np.zeros(sections), inner]),
            np.column_stack([np.zeros(sections), outer]),
            np.column_stack([np.full(sections, depth), inner]),
        ]
    )
    k = np.arange(sections)
    k1 = (k + 1) % sections
    front = _quad_faces(np.stack([k, sections + k, sections + k1, k1], 1))
    tunnel = _quad_faces(np.stack([k, k1, 2 * sections + k1, 2 * sections + k], 1))
    return _merge([body, (ring, np.concatenate([front, tunnel]))])


def _basket_mesh(geom: BasketGeometry) -> Mesh:
    sx, sy, sz = geom.size
    t = geom.wall
    outer = _box_faces((-sx / 2, -sy / 2, 0), (sx / 2, sy / 2, sz), skip=("+z",))
    inner = _box_faces(
        (-sx / 2 + t, -sy / 2 + t, t), (sx / 2 - t, sy / 2 - t, sz), skip=("+z",), inward=True
    )
    ov = np.array([[-sx / 2, -sy / 2], [sx / 2, -sy / 2], [sx / 2, sy / 2], [-sx / 2, sy / 2]])
    iv = ov - np.sign(ov) * t
    rim_v = np.column_stack([np.concatenate([ov, iv]), np.full(8, sz)])
    k = np.arange(4)
    rim = _quad_faces(np.stack([k, (k + 1) % 4, 4 + (k + 1) % 4, 4 + k], 1))
    return _merge([outer, inner, (rim_v, rim)])


@dataclasses.dataclass(frozen=True)
class WasherGeometry:
    """Front loader: cabinet front face at x = 0 facing -x (towards the camera), drum axis
    along x at ``drum_center``, a circular door opening smaller than the drum."""

    cabinet_size: tuple[float, float, float] = (0.60, 0.60, 0.85)
    drum_center: tuple[float, float, float] = (0.32, 0.0, 0.45)
    drum_radius: float = 0.24
    drum_wall: float = 0.015
    drum_depth: float = 0.44
    door_radius: float = 0.18
    front_panel: float = 0.06

    def drum(self, transform: Transform) -> HollowCylinder:
        return HollowCylinder(
            inner_radius=self.drum_radius,
            outer_radius=self.drum_radius + self.drum_wall,
            half_height=self.drum_depth / 2,
            bottom_thickness=self.drum_wall,
            transform=transform,
        )

    def drum_transform(self) -> Transform:
        axis, angle = _Z_TO_MINUS_X
        return Transform.from_axis_angle(axis, angle, position=self.drum_center)


@dataclasses.dataclass(frozen=True)
class SofaGeometry:
    seat_depth: float = 0.60
    width: float = 1.60
    seat_height: float = 0.45
    back_depth: float = 0.20
    back_height: float = 0.90
    arm_width: float = 0.20
    arm_height: float = 0.65
    rounding: float = 0.04


@dataclasses.dataclass(frozen=True)
class BasketGeometry:
    size: tuple[float, float, float] = (0.60, 0.45, 0.38)
    wall: float = 0.015


def floor_collider(friction: float = FLOOR_FRICTION):
    plane = Plane(normal=(0.0, 0.0, 1.0), offset=0.0)
    return Collider(plane, friction=friction, name="floor"), ("floor", plane, None)


def washer(friction: float, geom: WasherGeometry = WasherGeometry()) -> Fixture:
    sx, sy, sz = geom.cabinet_size
    cx, cy, cz = geom.drum_center
    axis, angle = _Z_TO_MINUS_X
    cabinet = Box(
        half_extents=(sx / 2, sy / 2, sz / 2), transform=Transform(position=(sx / 2, 0, sz / 2))
    )
    door = Cylinder(
        radius=geom.door_radius,
        half_height=geom.front_panel,
        transform=Transform.from_axis_angle(axis, angle, position=(0.0, cy, cz)),
    )
    # The cavity hugs the drum's outside, so no cloth can slip between drum and cabinet.
    cavity_start = geom.front_panel / 2
    cavity_end = sx - 0.02
    cavity = Cylinder(
        radius=geom.drum_radius + geom.drum_wall,
        half_height=(cavity_end - cavity_start) / 2,
        transform=Transform.from_axis_angle(
            axis, angle, position=((cavity_start + cavity_end) / 2, cy, cz)
        ),
    )
    body = Subtraction(Subtraction(cabinet, door), cavity)
    drum = geom.drum(geom.drum_transform())
    floor, floor_part = floor_collider()
    colliders = (
        floor,
        Collider(body, friction=friction, name="cabinet"),
        Collider(drum, friction=friction, name="drum"),
    )
    parts = (floor_part, ("cabinet", body, _washer_cabinet_mesh(geom)), ("drum", drum, None))
    return Fixture(FixtureKind.WASHER, colliders, parts)


def washer_loading(
    friction: float, center, extension: float = 0.0, geom: WasherGeometry = WasherGeometry()
) -> Fixture:
    """The drum alone standing upright (open towards +z) at ``center``: the loading pose.

    ``extension`` m lengthens its wall upwards like a funnel, so long garments fall in
    instead of draping over the rim; the pile settles at the bottom, inside the real drum.
    """
    tall = dataclasses.replace(geom, drum_depth=geom.drum_depth + extension)
    bottom = np.asarray(center, float) - (0.0, 0.0, geom.drum_depth / 2)
    drum = tall.drum(Transform(position=tuple(bottom + (0.0, 0.0, tall.drum_depth / 2))))
    return Fixture(
        FixtureKind.WASHER,
        (Collider(drum, friction=friction, name="drum"),),
        (("drum", drum, None),),
    )


def sofa(friction: float, geom: SofaGeometry = SofaGeometry()) -> Fixture:
    """Seat towards -x (camera above), backrest at +x, armrests at +-y."""
    d, w, h, r = geom.seat_depth, geom.width, geom.seat_height, geom.rounding

    def block(lo, hi):
        lo, hi = np.asarray(lo), np.asarray(hi)
        return RoundedBox(
            half_extents=tuple((hi - lo) / 2),
            radius=r,
            transform=Transform(position=tuple((hi + lo) / 2)),
        )

    seat = block((0.0, -w / 2, 0.0), (d, w / 2, h))
    back = block(
        (d, -w / 2 - geom.arm_width, 0.0),
        (d + geom.back_depth, w / 2 + geom.arm_width, geom.back_height),
    )
    arm_l = block((0.0, -w / 2 - geom.arm_width, 0.0), (d, -w / 2, geom.arm_height))
    arm_r = block((0.0, w / 2, 0.0), (d, w / 2 + geom.arm_width, geom.arm_height))
    floor, floor_part = floor_collider()
    parts = [
        ("seat", seat, None), ("backrest", back, None),
        ("armrest_left", arm_l, None), ("armrest_right", arm_r, None),
    ]  # fmt: skip
    colliders = (floor,) + tuple(Collider(s, friction=friction, name=n) for n, s, _ in parts)
    return Fixture(FixtureKind.SOFA, colliders, (floor_part, *parts))


def basket(friction: float, geom: BasketGeometry = BasketGeometry()) -> Fixture:
    """Open-top box basket centred at the origin on the floor."""
    sx, sy, sz = geom.size
    t = geom.wall
    outer = Box(half_extents=(sx / 2, sy / 2, sz / 2), transform=Transform(position=(0, 0, sz / 2)))
    inner = Box(
        half_extents=(sx / 2 - t, sy / 2 - t, sz / 2),
        transform=Transform(position=(0, 0, sz / 2 + t)),
    )
    shell = Subtraction(outer, inner)
    floor, floor_part = floor_collider()
    colliders = (floor, Collider(shell, friction=friction, name="basket"))
    return Fixture(
        FixtureKind.BASKET, colliders, (floor_part, ("basket", shell, _basket_mesh(geom)))
    )


_BUILDERS = {FixtureKind.WASHER: washer, FixtureKind.SOFA: sofa, FixtureKind.BASKET: basket}


def build_fixture(kind: FixtureKind, friction: float) -> Fixture:
    return _BUILDERS[kind](friction)
