"""Procedural garments: sewing pattern -> triangulated panels -> two sewn layers."""

from __future__ import annotations

import numpy as np

from taichi_garment.garments._geometry import (
    FlatMesh,
    mesh_outline,
    point_segment_distance,
    resample_outline,
    signed_area,
)
from taichi_garment.garments.mesh import BoundaryLoop, GarmentMesh
from taichi_garment.garments.outlines import Pattern, ShapeError
from taichi_garment.garments.patterns import GarmentCategory, resolve_shape, spec

#: Smallest and largest accepted target edge length, m.
MIN_RESOLUTION, MAX_RESOLUTION = 0.001, 0.25
#: Refuse to build meshes larger than this (a typo like resolution=1e-4 would eat all RAM).
MAX_PARTICLES = 2_000_000
#: Smallest default front-back separation away from seams, m.
BASE_LAYER_GAP = 0.012
#: Distance from a seam over which the layer gap grows from 0 to its full value, m (or one
#: edge length on coarser meshes, so the first row off the seam is not a cliff). Short, so
#: narrow parts (fingers, straps) still get most of the gap.
GAP_TAPER = 0.01


def default_layer_gap(resolution: float) -> float:
    """Default front-back rest separation away from seams, m.

    ``max(12 mm, 1.2 x resolution)``: 1.5 x the engine's cloth contact distance between two
    particles (2 x ModelBuilder.CONTACT_SPACING_FACTOR x edge length). Pairs closer than
    that in the rest shape are excluded from self contact, and a front particle must keep
    colliding with the back particle beneath it, or the layers could pass through each other.
    """
    from taichi_garment.builder import ModelBuilder

    return max(BASE_LAYER_GAP, 3.0 * ModelBuilder.CONTACT_SPACING_FACTOR * resolution)


def default_resolution(category: GarmentCategory | str) -> float:
    """Default target edge length of a category, m."""
    return spec(category).default_resolution


def _gap_profile(d: np.ndarray, half_gap: float, taper: float) -> np.ndarray:
    # Quadratic ease-out: zero at the seam, flat (full gap) past the taper, like a slightly
    # inflated pillow.
    t = np.clip(d / taper, 0.0, 1.0)
    return half_gap * (1.0 - (1.0 - t) ** 2)


def _sew(flat: FlatMesh, pattern: Pattern, layer_gap: float, h: float):
    """Stack front (+z) and back (-z) copies of ``flat`` and share the seam vertices."""
    pts, tri, nb = flat.points, flat.triangles, flat.n_boundary
    n = len(pts)
    seam = np.zeros(n, dtype=bool)
    seam[:nb] = flat.seam_vertex
    back_of = np.arange(n)
    back_of[~seam] = n + np.arange(int((~seam).sum()))
    nv = n + int((~seam).sum())

    tags = flat.edge_opening
    bedge = np.arange(nb)
    seam_edge = np.array([t is None for t in tags])
    a, b = pts[bedge[seam_edge]], pts[(bedge[seam_edge] + 1) % nb]
    d = point_segment_distance(pts, a, b) if len(a) else np.full(n, np.inf)
    z = _gap_profile(d, 0.5 * layer_gap, max(GAP_TAPER, h))
    z[seam] = 0.0

    verts = np.zeros((nv, 3))
    verts[:n, :2] = pts
    verts[:n, 2] = z
    verts[back_of[~seam], :2] = pts[~seam]
    verts[back_of[~seam], 2] = -z[~seam]
    uv = verts[:, :2].copy()

    back_tri = back_of[tri][:, ::-1]
    triangles = np.concatenate([tri, back_tri])

    centroid = pts[tri].mean(axis=1)
    region = pattern.region_of(centroid)
    nr = len(pattern.regions)
    panels = np.concatenate([region, region + nr]).astype(np.int32)
    panel_names = tuple(f"front_{r}" for r in pattern.regions) + tuple(
        f"back_{r}" for r in pattern.regions
    )

    loops = []
    i = 0
    while i < nb:
        tag = tags[i]
        if tag is None or (i > 0 and tags[i - 1] == tag):
            i += 1
            continue
        j = i
        while j < nb and tags[j] == tag:
            j += 1
        # Opening edges i..j-1 join outline vertices i..j; j may wrap to 0.
        front = [k % nb for k in range(i, j + 1)]
        back = [int(back_of[k]) for k in range(j - 1, i, -1)]
        loops.append(BoundaryLoop(tag, np.array(front + back)))
        i = j
    seam_mask = np.zeros(nv, dtype=bool)
    seam_mask[:n] = seam
    loops.sort(key=lambda lp: lp.name)
    return verts, triangles, panels, panel_names, seam_mask, tuple(loops), uv


def make_garment(
    category: GarmentCategory | str, *, seed: int, resolution: float | None = None, **shape: float
) -> GarmentMesh:
    """Generate one garment.

    Args:
        category: a :class:`GarmentCategory` or its name ("top", "Trousers", ...).
        seed: non-negative int; the same (category, seed, resolution, shape) gives a
            bit-identical mesh.
        resolution: target edge length, m (default: the category's, ~800-3,000 particles).
        **shape: shape-parameter overrides in m / deg (see ``patterns.spec(cat).params``);
            ``layer_gap`` (m) sets the front-back rest separation away from seams
            (default :func:`default_layer_gap`).

    Returns:
        A :class:`GarmentMesh` in the canonical pose: flat, x-y bounding box centred at the
        origin, front layer at +z, the garment's "up" along +y.

    Raises:
        ValueError: unknown category or shape parameter, out-of-range value, impossible
            shape combination, bad seed or resolution.
    """
    sp = spec(category)
    cat = sp.category
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"{cat.value}: seed must be a non-negative int, got {seed!r}")
    seed = int(seed)
    h = sp.default_resolution if resolution is None else float(resolution)
    if not (MIN_RESOLUTION <= h <= MAX_RESOLUTION):
        raise ValueError(
            f"{cat.value}: resolution {h:g} m outside [{MIN_RESOLUTION:g}, {MAX_RESOLUTION:g}] m"
        )
    cat_index = list(GarmentCategory).index(cat)
    shape_seq, mesh_seq = np.random.SeedSequence([seed, cat_index]).spawn(2)
    params = resolve_shape(sp, np.random.default_rng(shape_seq), shape)
    if "layer_gap" not in shape:
        params["layer_gap"] = default_layer_gap(h)
    try:
        pattern = sp.build(params)
    except ShapeError as exc:
        raise ValueError(f"{cat.value}: {exc}") from None
    outline, _ = resample_outline(list(pattern.segments), h)
    estimate = 2.4 * signed_area(outline) / h**2
    if estimate > MAX_PARTICLES:
        raise ValueError(
            f"{cat.value}: resolution {h:g} m would give ~{estimate:.0f} "
            f"particles (limit {MAX_PARTICLES})"
        )
    try:
        flat = mesh_outline(list(pattern.segments), h, np.random.default_rng(mesh_seq))
    except ValueError as exc:
        raise ValueError(f"{cat.value}: {exc}") from None
    except RuntimeError as exc:
        raise ValueError(
            f"{cat.value}: meshing failed at resolution {h:g} m ({exc}); try a finer resolution"
        ) from None
    verts, tri, panels, names, seam, loops, uv = _sew(flat, pattern, params["layer_gap"], h)
    centre = 0.5 * (verts[:, :2].min(axis=0) + verts[:, :2].max(axis=0))
    verts[:, :2] -= centre
    uv -= centre
    mesh = GarmentMesh(
        vertices=verts,
        triangles=tri,
        panels=panels,
        panel_names=names,
        seam_mask=seam,
        boundary_loops=loops,
        category=cat,
        name=f"{cat.value}-seed{seed}",
        shape=params,
        resolution=h,
        pattern_xy=uv,
    )
    problem = check_topology(mesh, expected_loops=len(sp.openings))
    if problem:
        raise ValueError(
            f"{cat.value}: generated mesh is invalid at resolution {h:g} m "
            f"({problem}); try a finer resolution"
        )
    return mesh


def check_topology(mesh: GarmentMesh, expected_loops: int | None = None) -> str | None:
    """Return a description of the first topological problem of ``mesh``, or None.

    Checks: every edge in <= 2 triangles, consistent orientation (each shared edge used once
    in each direction), one edge-connected component, no vertex on two openings (a
    boundary bow-tie), and (optionally) the number of boundary loops.
    """
    from scipy import sparse
    from scipy.sparse import csgraph

    t = mesh.triangles
    nv = mesh.num_particles
    directed = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    dkey = directed[:, 0] * nv + directed[:, 1]
    if len(np.unique(dkey)) != len(dkey):
        return "a directed edge is used twice (inconsistent orientation or non-manifold)"
    und = np.sort(directed, axis=1)
    ukey, inverse, counts = np.unique(
        und[:, 0] * nv + und[:, 1], return_inverse=True, return_counts=True
    )
    if counts.max() > 2:
        return "an edge is shared by more than two triangles"
    face = np.tile(np.arange(len(t)), 3)
    shared = counts[inverse] == 2
    order = np.argsort(inverse[shared], kind="stable")
    pairs = face[shared][order].reshape(-1, 2)
    g = sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(t), len(t)))
    ncomp, _ = csgraph.connected_components(g, directed=False)
    if ncomp != 1:
        return f"{ncomp} connected components"
    boundary = directed[counts[inverse] == 1]
    out_deg = np.bincount(boundary[:, 0], minlength=nv)
    if out_deg.max(initial=0) > 1:
        return "a vertex lies on two openings (non-manifold vertex)"
    nloops = count_boundary_loops(boundary, nv)
    if expected_loops is not None and nloops != expected_loops:
        return f"{nloops} boundary loops, expected {expected_loops}"
    if len(mesh.boundary_loops) and sum(len(lp.vertices) for lp in mesh.boundary_loops) != len(
        boundary
    ):
        return "named boundary loops do not cover the boundary"
    return None


def count_boundary_loops(boundary_edges: np.ndarray, nv: int) -> int:
    """Number of cycles formed by directed boundary edges (k, 2)."""
    if len(boundary_edges) == 0:
        return 0
    from scipy import sparse
    from scipy.sparse import csgraph

    e = boundary_edges
    g = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(nv, nv))
    ncomp, label = csgraph.connected_components(g, directed=False)
    return len(np.unique(label[np.unique(e.ravel())]))
