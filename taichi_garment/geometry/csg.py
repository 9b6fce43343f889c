"""Constructive solid geometry on shapes: union (min), intersection (max), subtraction."""

from __future__ import annotations

import dataclasses

import numpy as np

from taichi_garment.geometry.shapes import Shape
from taichi_garment.geometry.transform import IDENTITY, Transform
from taichi_garment.validation import require


class _CSG(Shape):
    def _child_results(self, q):
        return [ch.sdf_and_grad(q) for ch in self.children]

    def transformed(self, pose: Transform) -> Shape:
        return type(self)(*self.children, transform=pose.compose(self.transform))


@dataclasses.dataclass(frozen=True, init=False)
class Union(_CSG):
    """Union of ``children`` (sdf = min); ``transform`` moves them all."""

    children: tuple[Shape, ...]
    transform: Transform = IDENTITY

    def __init__(self, *shapes: Shape, transform: Transform = IDENTITY):
        _init_nary(self, "Union", shapes, transform)

    def _local_sdf_grad(self, q):
        return _select(self._child_results(q), np.argmin)

    def _local_aabb(self):
        boxes = [c.aabb() for c in self.children]
        if any(b is None for b in boxes):
            return None
        return np.min([b[0] for b in boxes], 0), np.max([b[1] for b in boxes], 0)


@dataclasses.dataclass(frozen=True, init=False)
class Intersection(_CSG):
    """Intersection of ``children`` (sdf = max); ``transform`` moves them all."""

    children: tuple[Shape, ...]
    transform: Transform = IDENTITY

    def __init__(self, *shapes: Shape, transform: Transform = IDENTITY):
        _init_nary(self, "Intersection", shapes, transform)

    def _local_sdf_grad(self, q):
        return _select(self._child_results(q), np.argmax)

    def _local_aabb(self):
        boxes = [b for b in (c.aabb() for c in self.children) if b is not None]
        if not boxes:
            return None
        lo = np.max([b[0] for b in boxes], 0)
        return lo, np.maximum(np.min([b[1] for b in boxes], 0), lo)


@dataclasses.dataclass(frozen=True)
class Subtraction(_CSG):
    """``a`` minus ``b`` (sdf = max(a, -b)); ``transform`` moves both."""

    a: Shape
    b: Shape
    transform: Transform = IDENTITY

    def __post_init__(self):
        require(isinstance(self.a, Shape) and isinstance(self.b, Shape),
                 "Subtraction operands must be Shapes")
        require(isinstance(self.transform, Transform), "transform must be a Transform")

    @property
    def children(self) -> tuple[Shape, Shape]:
        return (self.a, self.b)

    def _local_sdf_grad(self, q):
        (da, ga), (db, gb) = self._child_results(q)
        take_b = -db > da
        return np.where(take_b, -db, da), np.where(take_b[:, None], -gb, ga)

    def _local_aabb(self):
        return self.a.aabb()


def _init_nary(obj, name: str, shapes, transform) -> None:
    require(len(shapes) >= 1, f"{name} needs at least one shape")
    require(all(isinstance(s, Shape) for s in shapes), f"{name} operands must be Shapes")
    require(isinstance(transform, Transform), "transform must be a Transform")
    object.__setattr__(obj, "children", tuple(shapes))
    object.__setattr__(obj, "transform", transform)


def _select(results, pick) -> tuple[np.ndarray, np.ndarray]:
    d = np.stack([r[0] for r in results])  # (K, N)
    g = np.stack([r[1] for r in results])  # (K, N, 3)
    k = pick(d, axis=0)  # first extreme wins ties, as in the kernel
    cols = np.arange(d.shape[1])
    return d[k, cols], g[k, cols]


def union(*shapes: Shape, transform: Transform = IDENTITY) -> Union:
    return Union(*shapes, transform=transform)


def intersection(*shapes: Shape, transform: Transform = IDENTITY) -> Intersection:
    return Intersection(*shapes, transform=transform)


def subtract(a: Shape, b: Shape, transform: Transform = IDENTITY) -> Subtraction:
    return Subtraction(a, b, transform)


__all__ = ["Intersection", "Subtraction", "Union", "intersection", "subtract", "union"]
