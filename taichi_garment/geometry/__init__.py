"""Geometry without Taichi: rigid transforms, SDF shapes and CSG (numpy reference), signed
distance from triangle meshes, and marching tetrahedra.

=================  ===========================================================
``transform``      :class:`Transform` (local -> world), ``IDENTITY``
``shapes``         :class:`Shape` and the primitives (plane, box, sphere, drum...)
``csg``            :class:`Union`, :class:`Intersection`, :class:`Subtraction`
``mesh_sdf``       :class:`GridSDF` (baked from a mesh), :func:`mesh_signed_distance`
``marching``       :func:`marching_tetrahedra` (level set -> closed mesh)
=================  ===========================================================

:mod:`taichi_garment.colliders` packs these shapes for the solver and evaluates them in
Taichi kernels.
"""

from taichi_garment.geometry.csg import (
    Intersection,
    Subtraction,
    Union,
    intersection,
    subtract,
    union,
)
from taichi_garment.geometry.marching import marching_tetrahedra
from taichi_garment.geometry.mesh_sdf import GridSDF, mesh_signed_distance
from taichi_garment.geometry.shapes import (
    DIRECTION_EPS,
    Box,
    Capsule,
    Cylinder,
    HollowCylinder,
    Plane,
    RoundedBox,
    Shape,
    Sphere,
)
from taichi_garment.geometry.transform import IDENTITY, Transform

__all__ = [
    "DIRECTION_EPS",
    "IDENTITY",
    "Box",
    "Capsule",
    "Cylinder",
    "GridSDF",
    "HollowCylinder",
    "Intersection",
    "Plane",
    "RoundedBox",
    "Shape",
    "Sphere",
    "Subtraction",
    "Transform",
    "Union",
    "intersection",
    "marching_tetrahedra",
    "mesh_signed_distance",
    "subtract",
    "union",
]
