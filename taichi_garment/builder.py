"""Numpy-only model construction: cloth meshes -> particles, springs, masses, colliders.

The builder never touches Taichi: it can run before ``taichi_garment.init`` and in worker
processes that only prepare data. :meth:`ModelBuilder.finalize` hands the arrays to
:class:`taichi_garment.model.Model`, which uploads them.
"""

from __future__ import annotations

import dataclasses
import enum
import math

import numpy as np

from taichi_garment.validation import require

_MAX_SPRING_COLORS = 64


@dataclasses.dataclass(frozen=True)
class ClothMaterial:
    """Physical parameters of one cloth, in SI units.

    Stiffnesses are 2-D moduli (N/m): the force per metre of cloth width at unit strain
    of that spring family. The builder turns them into per-spring stiffness
    ``k = modulus * area_share / rest_length**2`` (N/m), so refining a mesh does not
    stiffen the cloth. ``None`` stiffness means inextensible (a hard XPBD constraint).

    Attributes:
        density: areal density, kg/m^2 (cotton shirting ~0.12-0.2, denim ~0.35-0.45).
        stretch_stiffness: along mesh edges, N/m (or None for inextensible).
        shear_stiffness: across quad diagonals (opposite vertices of adjacent triangles), N/m.
        bend_stiffness: along nearly straight two-edge paths (skip springs), N/m.
        damping: decay rate of relative velocity along springs, 1/s.
        friction: Coulomb friction coefficient (kinetic) of this cloth, dimensionless.
        static_friction: static coefficient; None means 1.25 x friction.
        thickness: contact thickness, m: the distance this cloth keeps from colliders and,
            together with the mesh spacing, from other cloth (see ``ModelBuilder``).
    """

    density: float = 0.2
    stretch_stiffness: float | None = 2.0e4
    shear_stiffness: float = 2.0e3
    bend_stiffness: float = 20.0
    damping: float = 2.0
    friction: float = 0.5
    static_friction: float | None = None
    thickness: float = 0.004

    def __post_init__(self):
        for name in ("density", "stretch_stiffness", "shear_stiffness", "bend_stiffness",
                     "damping", "friction", "static_friction", "thickness"):
            value = getattr(self, name)
            require(value is None or math.isfinite(value), f"{name} must be finite")
        require(self.density > 0, "density must be > 0 kg/m^2")
        if self.stretch_stiffness is not None:
            require(self.stretch_stiffness > 0, "stretch_stiffness must be > 0 N/m or None")
        require(self.shear_stiffness >= 0, "shear_stiffness must be >= 0 N/m")
        require(self.bend_stiffness >= 0, "bend_stiffness must be >= 0 N/m")
        require(self.damping >= 0, "damping must be >= 0 1/s")
        require(self.friction >= 0, "friction must be >= 0")
        if self.static_friction is not None:
            require(self.static_friction >= self.friction, "static_friction must be >= friction")
        require(0 < self.thickness < 0.1, "thickness must be in (0, 0.1) m")

    @property
    def mu_static(self) -> float:
        return self.friction * 1.25 if self.static_friction is None else self.static_friction


class SpringKind(enum.IntEnum):
    """Spring family; stored per spring so kernels and diagnostics can tell them apart."""

    STRETCH = 0
    SHEAR = 1
    BEND = 2


@dataclasses.dataclass(frozen=True)
class ModelData:
    """Everything a :class:`~taichi_garment.model.Model` uploads, as numpy arrays.

    N particles, S springs, G garments, F triangles. Springs are sorted by colour: no two
    springs of one colour share a particle, so a colour can be projected in parallel with
    no write conflicts (Gauss-Seidel across colours, deterministic by construction).
    """

    rest_positions: np.ndarray  # (N,3) float64 m: the mesh as given
    masses: np.ndarray  # (N,) kg, lumped from triangle areas
    particle_garment: np.ndarray  # (N,) int32 garment index
    contact_radius: np.ndarray  # (N,) m: cloth-cloth contact distance 2 max(r_i, r_j)
    collider_thickness: np.ndarray  # (N,) m: distance kept from colliders
    particle_friction: np.ndarray  # (N,2) [static, kinetic] coefficients
    spring_pairs: np.ndarray  # (S,2) int32 particle indices
    spring_rest_length: np.ndarray  # (S,) m
    spring_compliance: np.ndarray  # (S,) m/N (1/k; 0 = inextensible)
    spring_damping: np.ndarray  # (S,) 1/s
    spring_kind: np.ndarray  # (S,) int8 SpringKind
    spring_color_offsets: np.ndarray  # (C+1,) int32: springs of colour c are [o[c], o[c+1])
    contact_exclusion_offsets: np.ndarray  # (N+1,) int32 CSR over spring neighbours
    contact_exclusion_indices: np.ndarray  # (E,) int32, sorted within each row
    triangles: np.ndarray  # (F,3) int32 global particle indices
    triangle_garment: np.ndarray  # (F,) int32
    garment_names: tuple[str, ...]
    garment_materials: tuple[ClothMaterial, ...]
    particle_offsets: np.ndarray  # (G+1,) int32: garment g owns [o[g], o[g+1])
    gravity: np.ndarray  # (3,) m/s^2
    colliders: tuple  # tuple[colliders.Collider, ...]

    @property
    def num_particles(self) -> int:
        return int(self.masses.shape[0])

    @property
    def num_springs(self) -> int:
        return int(self.spring_pairs.shape[0])

    @property
    def num_garments(self) -> int:
        return len(self.garment_names)

    @property
    def num_colors(self) -> int:
        return int(self.spring_color_offsets.shape[0] - 1)


@dataclasses.dataclass
class _Cloth:
    vertices: np.ndarray
    triangles: np.ndarray
    material: ClothMaterial
    name: str
    derived: dict


class ModelBuilder:
    """Collects cloth meshes and colliders; :meth:`finalize` builds the Taichi-side Model.

    Cloth-cloth contact distance between particles i and j is ``2 max(r_i, r_j)`` with
    ``r_i = max(thickness / 2, CONTACT_SPACING_FACTOR * mean incident edge length)``: with
    particle-only contact a particle could slip through the gap between the particles of
    another sheet unless the contact distance covers the largest in-plane gap
    (``edge / sqrt(2)`` on a right-triangle grid) of the coarser of the two sheets. With
    ``r_i + r_j`` a glove (6 mm edges) passed through a dress (27 mm edges) wherever it
    lay on one. Finer meshes therefore allow thinner cloth. Self contact skips particles
    joined by any spring and pairs closer than their contact distance in the rest shape
    (those would fight the rest shape forever).

    Args:
        gravity: (3,) m/s^2, default -9.81 along z (z is up everywhere in taichi-garment).
    """

    CONTACT_SPACING_FACTOR = 0.4
    BEND_MIN_ANGLE_DEG = 150.0

    def __init__(self, gravity=(0.0, 0.0, -9.81)):
        self.gravity = np.asarray(gravity, dtype=np.float64).reshape(3)
        self._cloths: list[_Cloth] = []
        self._colliders: list = []

    @property
    def num_garments(self) -> int:
        return len(self._cloths)

    @property
    def num_particles(self) -> int:
        return sum(c.vertices.shape[0] for c in self._cloths)

    def add_cloth(
        self,
        vertices,
        triangles,
        material: ClothMaterial | None = None,
        *,
        name: str | None = None,
        rest_vertices=None,
    ) -> int:
        """Add one cloth mesh and return its garment index.

        Args:
            vertices: (V,3) initial positions, m.
            triangles: (F,3) vertex indices, consistently oriented.
            material: physical parameters; default :class:`ClothMaterial()`.
            name: label for errors and exports; default ``"garment<g>"``.
            rest_vertices: (V,3) rest shape, m, when the initial pose is deformed (e.g. a
                crumpled garment): springs, masses and self-contact exclusions use the
                rest shape. Default: ``vertices``.
        """
        material = material or ClothMaterial()
        name = name or f"garment{len(self._cloths)}"
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(triangles)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
            raise ValueError(f"{name}: vertices must have shape (V>=3, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1:
            raise ValueError(f"{name}: triangles must have shape (F>=1, 3), got {f.shape}")
        if not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"{name}: triangles must be integer indices")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name}: vertices contain NaN or inf")
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise ValueError(f"{name}: triangle index out of range [0, {v.shape[0]})")
        rest = v if rest_vertices is None else np.asarray(rest_vertices, dtype=np.float64)
        if rest.shape != v.shape:
            raise ValueError(f"{name}: rest_vertices shape {rest.shape} != vertices {v.shape}")
        f = f.astype(np.int64)
        derived = _derive_cloth(rest, f, material, self.BEND_MIN_ANGLE_DEG)
        if derived["used"].sum() != v.shape[0]:
            raise ValueError(f"{name}: {v.shape[0] - derived['used'].sum()} vertices are unused")
        self._cloths.append(_Cloth(v.copy(), f, material, name, derived))
        return len(self._cloths) - 1

    def add_collider(self, collider) -> int:
        """Add a static scene collider (:class:`taichi_garment.colliders.Collider`)."""
        from taichi_garment.colliders import Collider

        if not isinstance(collider, Collider):
            raise TypeError(f"expected a colliders.Collider, got {type(collider).__name__}")
        self._colliders.append(collider)
        return len(self._colliders) - 1

    def build_data(self) -> ModelData:
        """Assemble all cloths into global arrays (numpy only)."""
        if not self._cloths:
            raise ValueError("the builder holds no cloth: add_cloth() at least once")
        offsets = np.zeros(len(self._cloths) + 1, dtype=np.int64)
        for g, c in enumerate(self._cloths):
            offsets[g + 1] = offsets[g] + c.vertices.shape[0]
        rest = np.concatenate([c.vertices for c in self._cloths])
        masses = np.concatenate([c.derived["masses"] for c in self._cloths])
        garment = np.repeat(np.arange(len(self._cloths)), np.diff(offsets)).astype(np.int32)
        radius = np.concatenate(
            [
                np.maximum(
                    c.material.thickness / 2,
                    self.CONTACT_SPACING_FACTOR * c.derived["mean_edge"],
                )
                for c in self._cloths
            ]
        )
        thickness = np.concatenate(
            [np.full(c.vertices.shape[0], c.material.thickness) for c in self._cloths]
        )
        friction = np.concatenate(
            [
                np.tile([c.material.mu_static, c.material.friction], (c.vertices.shape[0], 1))
                for c in self._cloths
            ]
        )
        # Springs: colours are per cloth; cloths share no particle, so colour c of every
        # cloth can run in the same parallel pass.
        per_color: dict[int, list[np.ndarray]] = {}
        for g, c in enumerate(self._cloths):
            d = c.derived
            for color in range(d["num_colors"]):
                sel = d["color"] == color
                per_color.setdefault(color, []).append(
                    np.concatenate(
                        [
                            d["pairs"][sel] + offsets[g],
                            d["rest_length"][sel, None],
                            d["compliance"][sel, None],
                            d["damping"][sel, None],
                            d["kind"][sel, None],
                        ],
                        axis=1,
                    )
                )
        blocks, color_offsets = [], [0]
        for color in sorted(per_color):
            block = np.concatenate(per_color[color])
            # Within a colour, visit springs in particle order: neighbouring threads then
            # touch neighbouring memory.
            block = block[np.lexsort((block[:, 1], block[:, 0]))]
            blocks.append(block)
            color_offsets.append(color_offsets[-1] + block.shape[0])
        springs = np.concatenate(blocks)
        excl_offsets = [np.zeros(1, dtype=np.int64)]
        excl_indices = []
        base = 0
        for g, c in enumerate(self._cloths):
            o, idx = c.derived["exclusion"]
            excl_offsets.append(o[1:] + base)
            excl_indices.append(idx + offsets[g])
            base += idx.shape[0]
        triangles = np.concatenate([c.triangles + offsets[g] for g, c in enumerate(self._cloths)])
        tri_garment = np.concatenate(
            [np.full(c.triangles.shape[0], g) for g, c in enumerate(self._cloths)]
        )
        return ModelData(
            rest_positions=rest,
            masses=masses,
            particle_garment=garment,
            contact_radius=radius,
            collider_thickness=thickness,
            particle_friction=friction,
            spring_pairs=springs[:, :2].astype(np.int32),
            spring_rest_length=springs[:, 2],
            spring_compliance=springs[:, 3],
            spring_damping=springs[:, 4],
            spring_kind=springs[:, 5].astype(np.int8),
            spring_color_offsets=np.asarray(color_offsets, dtype=np.int32),
            contact_exclusion_offsets=np.concatenate(excl_offsets).astype(np.int32),
            contact_exclusion_indices=np.concatenate(excl_indices).astype(np.int32),
            triangles=triangles.astype(np.int32),
            triangle_garment=tri_garment.astype(np.int32),
            garment_names=tuple(c.name for c in self._cloths),
            garment_materials=tuple(c.material for c in self._cloths),
            particle_offsets=offsets.astype(np.int32),
            gravity=self.gravity.copy(),
            colliders=tuple(self._colliders),
        )

    def finalize(self):
        """Build the Taichi-side :class:`~taichi_garment.model.Model` (needs ``init``)."""
        from taichi_garment.model import Model

        return Model(self.build_data())


def _derive_cloth(rest: np.ndarray, tris: np.ndarray, material: ClothMaterial, bend_deg: float):
    """Masses, springs, colours and self-contact exclusions of one cloth (local indices)."""
    v = rest
    nv = v.shape[0]
    e1 = v[tris[:, 1]] - v[tris[:, 0]]
    e2 = v[tris[:, 2]] - v[tris[:, 0]]
    areas = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    if np.any(areas <= 1e-12):
        bad = int(np.argmax(areas <= 1e-12))
        raise ValueError(f"triangle {bad} is degenerate (area {areas[bad]:.3g} m^2)")
    vertex_area = np.zeros(nv)
    np.add.at(vertex_area, tris.ravel(), np.repeat(areas / 3.0, 3))
    masses = vertex_area * material.density
    used = vertex_area > 0

    # Unique undirected edges with their adjacent triangles.
    half = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    opposite = np.concatenate([tris[:, 2], tris[:, 0], tris[:, 1]])
    tri_of = np.tile(np.arange(tris.shape[0]), 3)
    key = np.sort(half, axis=1)
    edges, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    if counts.max() > 2:
        raise ValueError(f"mesh is not edge-manifold: an edge is shared by {counts.max()} faces")
    edge_area = np.zeros(edges.shape[0])
    np.add.at(edge_area, inverse, areas[tri_of])

    # Shear: the two opposite vertices of each interior edge (the quad's other diagonal).
    order = np.argsort(inverse, kind="stable")
    inv_sorted = inverse[order]
    interior = np.flatnonzero(counts == 2)
    first = np.searchsorted(inv_sorted, interior)
    shear = np.sort(np.stack([opposite[order[first]], opposite[order[first + 1]]], 1), axis=1)

    # Bend: skip springs i-k through j where the path i-j-k is nearly straight.
    nbr_offsets, nbr = _csr(np.concatenate([edges, edges[:, ::-1]]), nv)
    cos_max = math.cos(math.radians(bend_deg))
    bend = []
    for j in range(nv):
        ring = nbr[nbr_offsets[j] : nbr_offsets[j + 1]]
        if ring.shape[0] < 2:
            continue
        d = v[ring] - v[j]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        cos = d @ d.T
        np.fill_diagonal(cos, 1.0)
        best = np.argmin(cos, axis=1)
        ok = cos[np.arange(ring.shape[0]), best] < cos_max
        for a in np.flatnonzero(ok):
            bend.append((ring[a], ring[best[a]]))
    bend = np.sort(np.asarray(bend, dtype=np.int64).reshape(-1, 2), axis=1)

    families = [
        (edges, SpringKind.STRETCH, material.stretch_stiffness, edge_area),
        (shear, SpringKind.SHEAR, material.shear_stiffness, None),
        (bend, SpringKind.BEND, material.bend_stiffness, None),
    ]
    pairs_list, kinds, compliance = [], [], []
    seen: set[tuple[int, int]] = set()
    for pairs, kind, modulus, area in families:
        pairs = np.unique(pairs, axis=0) if pairs.shape[0] else pairs
        if area is None:
            area = vertex_area[pairs[:, 0]] + vertex_area[pairs[:, 1]]
        length = np.linalg.norm(v[pairs[:, 0]] - v[pairs[:, 1]], axis=1)
        keep = np.array([(int(a), int(b)) not in seen for a, b in pairs], dtype=bool)
        keep &= length > 1e-9
        if modulus == 0:
            keep[:] = False
        seen.update((int(a), int(b)) for a, b in pairs[keep])
        pairs, length, area = pairs[keep], length[keep], area[keep]
        pairs_list.append(pairs)
        kinds.append(np.full(pairs.shape[0], int(kind)))
        if modulus is None:
            compliance.append(np.zeros(pairs.shape[0]))
        else:
            compliance.append(length**2 / (modulus * area))
    pairs = np.concatenate(pairs_list)
    rest_length = np.linalg.norm(v[pairs[:, 0]] - v[pairs[:, 1]], axis=1)
    color = _greedy_edge_coloring(pairs, nv)
    excl = _csr(np.concatenate([pairs, pairs[:, ::-1]]), nv)
    return dict(
        rest=v,
        masses=masses,
        used=used,
        pairs=pairs,
        rest_length=rest_length,
        compliance=np.concatenate(compliance),
        damping=np.full(pairs.shape[0], material.damping),
        kind=np.concatenate(kinds),
        color=color,
        num_colors=int(color.max()) + 1,
        exclusion=excl,
        mean_edge=_mean_incident_edge(edges, v, nv),
    )


def _csr(directed_pairs: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR rows of ``directed_pairs[:, 1]`` keyed by ``[:, 0]``, unique and sorted per row."""
    pairs = np.unique(directed_pairs, axis=0)
    offsets = np.zeros(n + 1, dtype=np.int64)
    np.add.at(offsets, pairs[:, 0] + 1, 1)
    return np.cumsum(offsets), pairs[:, 1].astype(np.int64)


def _mean_incident_edge(edges: np.ndarray, v: np.ndarray, n: int) -> np.ndarray:
    lengths = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    total = np.zeros(n)
    count = np.zeros(n)
    for col in (0, 1):
        np.add.at(total, edges[:, col], lengths)
        np.add.at(count, edges[:, col], 1)
    return total / np.maximum(count, 1)


def _greedy_edge_coloring(pairs: np.ndarray, n: int) -> np.ndarray:
    """Colour springs so that no two springs of one colour share a particle.

    Greedy in spring order with a per-particle bitmask of used colours: deterministic, and
    at most 2 * max_degree - 1 colours.
    """
    used = np.zeros(n, dtype=np.uint64)
    color = np.empty(pairs.shape[0], dtype=np.int64)
    masks = [np.uint64(1) << np.uint64(c) for c in range(_MAX_SPRING_COLORS)]
    for s, (a, b) in enumerate(pairs.tolist()):
        taken = int(used[a] | used[b])
        c = (~taken & (taken + 1)).bit_length() - 1
        if c >= _MAX_SPRING_COLORS:
            raise ValueError(f"spring colouring needs more than {_MAX_SPRING_COLORS} colours")
        color[s] = c
        used[a] |= masks[c]
        used[b] |= masks[c]
    return color
