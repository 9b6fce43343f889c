"""Load external garment meshes (ClothesNet-style .obj/.ply/.glb/.gltf/.stl, and USD).

Cleaning, in order: refuse an OBJ face index 0 (OBJ counts from 1), triangulate polygons,
drop faces on non-finite vertices, apply the scale, merge duplicate vertices, drop degenerate
and duplicate faces, remove faces on edges shared by more than two faces, keep the largest
edge-connected component, make the winding consistent and outward, optionally split long
edges to a target length. Every step is counted in the
:class:`ImportReport` attached as ``GarmentMesh.source``.

Scale rule (``scale="auto"``): ClothesNet raw files are ~100x too large (centimetre-like
units). If the bounding-box diagonal D exceeds 5 m, the mesh is divided by 10**k for the
smallest k >= 1 with D / 10**k <= 2.5 m; since [0.2, 2.5] spans more than a decade, the
result lands in 0.25-2.5 m. Meshes with D <= 5 m are left as they are.
"""

from __future__ import annotations

import math
import pathlib

import numpy as np

from taichi_garment.garments.mesh import (
    TRIMESH_SUFFIXES,
    USD_SUFFIXES,
    BoundaryLoop,
    GarmentMesh,
    ImportReport,
)
from taichi_garment.garments.patterns import GarmentCategory

AUTO_SCALE_TRIGGER = 5.0  # m: diagonals above this are taken to be in the wrong unit
AUTO_SCALE_TARGET = 2.5  # m: largest diagonal after auto scaling
#: Repairs that would drop more than this fraction of faces are refused as beyond repair.
MAX_REPAIR_FRACTION = 0.05
SUPPORTED_SUFFIXES = TRIMESH_SUFFIXES + USD_SUFFIXES


class GarmentImportError(ValueError):
    """A garment file that cannot be used; the message names the file and the problem."""


def _fail(path: pathlib.Path, problem: str) -> GarmentImportError:
    # One line only: callers log these per file when sweeping whole datasets.
    problem = " ".join(str(problem).split())
    if len(problem) > 300:
        problem = problem[:297] + "..."
    return GarmentImportError(f"{path}: {problem}")


def auto_scale_factor(diagonal: float) -> float:
    """Factor that the ``scale="auto"`` rule applies to a mesh of bounding-box ``diagonal`` m."""
    if not diagonal > AUTO_SCALE_TRIGGER:
        return 1.0
    k = max(1, math.ceil(math.log10(diagonal / AUTO_SCALE_TARGET) - 1e-12))
    return 10.0 ** (-k)


# ------------------------------------------------------------------ readers


def _triangulate_polygons(
    counts: np.ndarray, indices: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, int]:
    """Faces (F, 3) from a polygon soup; returns also how many polygons had < 3 corners."""
    import mapbox_earcut

    counts = np.asarray(counts, dtype=np.int64)
    indices = np.asarray(indices, dtype=np.int64)
    if counts.sum() != len(indices):
        raise ValueError("faceVertexCounts do not sum to len(faceVertexIndices)")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    tris = [indices[starts[counts == 3, None] + np.arange(3)]]
    quads = indices[starts[counts == 4, None] + np.arange(4)]
    tris += [quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]
    for s, c in zip(starts[counts > 4], counts[counts > 4]):
        poly = indices[s : s + c]
        p = points[poly]
        # Ear-clip in the polygon's best-fit plane; a fan would fold concave polygons.
        centred = p - p.mean(axis=0)
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        uv = centred @ vt[:2].T
        ear = np.asarray(mapbox_earcut.triangulate_float64(uv, np.array([c], dtype=np.uint32)))
        if len(ear):
            tris.append(poly[ear.reshape(-1, 3)])
    return np.concatenate(tris).reshape(-1, 3), int((counts < 3).sum())


def _read_usd(path: pathlib.Path) -> tuple[np.ndarray, np.ndarray]:
    from pxr import Usd, UsdGeom

    try:
        stage = Usd.Stage.Open(str(path))
    except Exception as exc:  # pxr raises Tf.ErrorException with multi-line text
        text = " ".join(str(exc).split())
        # Drop pxr's "Error in '<C++ function>' at line N in file <header> : " preamble.
        text = text.split(" : ", 1)[-1].strip(" '")
        raise _fail(path, f"cannot read USD ({text})") from None
    if stage is None:
        raise _fail(path, "cannot read USD")
    # USD's default unit is the centimetre, but files that never say so are usually metres
    # (and "auto" scale catches the rest), so only an authored metersPerUnit is applied.
    mpu = 1.0
    if stage.HasAuthoredMetadata(UsdGeom.Tokens.metersPerUnit):
        mpu = float(UsdGeom.GetStageMetersPerUnit(stage))
    verts, faces, offset = [], [], 0
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Mesh):
            continue
        mesh = UsdGeom.Mesh(prim)
        pts = mesh.GetPointsAttr().Get()
        counts = mesh.GetFaceVertexCountsAttr().Get()
        idx = mesh.GetFaceVertexIndicesAttr().Get()
        if pts is None or counts is None or idx is None or len(pts) == 0:
            continue
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        xf = np.asarray(
            UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()),
            dtype=np.float64,
        )
        # Gf matrices act on row vectors: p' = [p, 1] @ M.
        p = (np.concatenate([p, np.ones((len(p), 1))], axis=1) @ xf)[:, :3]
        try:
            f, _ = _triangulate_polygons(np.asarray(counts), np.asarray(idx), p)
        except ValueError as exc:
            raise _fail(path, f"mesh {prim.GetPath()}: {exc}") from None
        if len(f) and (f.max() >= len(p) or f.min() < 0):
            raise _fail(path, f"mesh {prim.GetPath()}: face index out of range")
        if mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded:
            f = f[:, ::-1]
        verts.append(p)
        faces.append(f + offset)
        offset += len(p)
    if not verts:
        raise _fail(path, "no UsdGeom.Mesh with points and faces in the stage")
    return np.concatenate(verts) * mpu, np.concatenate(faces)


def _check_obj_indices(path: pathlib.Path) -> None:
    """Refuse an OBJ face with index 0: OBJ counts from 1 (negative: from the end), and a
    0 would silently point at another vertex once read."""
    with open(path, "rb") as fh:
        for number, line in enumerate(fh, start=1):
            if not line.startswith((b"f ", b"f\t")):
                continue
            for token in line.split()[1:]:
                if token.startswith(b"#"):
                    break
                if any(part == b"0" for part in token.split(b"/")):
                    raise _fail(
                        path,
                        f"face index 0 on line {number} ({line.decode(errors='replace').strip()!r})"
                        ": OBJ vertex indices start at 1",
                    )


def _read_trimesh(path: pathlib.Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    try:
        geom = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise _fail(path, f"cannot read mesh ({msg})") from None
    if isinstance(geom, trimesh.Scene):
        if not geom.geometry:
            raise _fail(path, "file contains no geometry")
        geom = geom.to_geometry() if hasattr(geom, "to_geometry") else geom.dump(concatenate=True)
    if not isinstance(geom, trimesh.Trimesh):
        raise _fail(path, f"not a triangle mesh (got {type(geom).__name__})")
    v = np.asarray(geom.vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(geom.faces, dtype=np.int64).reshape(-1, 3)
    return v, f


# ------------------------------------------------------------------ cleaning


def _edge_face_table(faces: np.ndarray, nv: int):
    """Undirected edge key per face corner edge (3F,), and per-key counts."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.sort(e, axis=1)
    keys = e[:, 0] * nv + e[:, 1]
    uniq, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    return uniq, inverse, counts


def _merge_vertices(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0))) if len(v) else 0.0
    tol = max(1e-9, 1e-7 * diag)
    q = np.round(v / tol).astype(np.int64)
    _, first, inverse = np.unique(q, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    # Keep first-occurrence order so an already clean file keeps its vertex order.
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return v[first[order]], rank[inverse][f], len(v) - len(first)


def _largest_component(f: np.ndarray, nv: int) -> tuple[np.ndarray, int, int]:
    from scipy import sparse
    from scipy.sparse import csgraph

    _, inverse, counts = _edge_face_table(f, nv)
    face = np.tile(np.arange(len(f)), 3)
    order = np.argsort(inverse, kind="stable")
    inv_sorted, face_sorted = inverse[order], face[order]
    same = inv_sorted[1:] == inv_sorted[:-1]
    a, b = face_sorted[:-1][same], face_sorted[1:][same]
    g = sparse.coo_matrix((np.ones(len(a)), (a, b)), shape=(len(f), len(f)))
    ncomp, label = csgraph.connected_components(g, directed=False)
    sizes = np.bincount(label)
    keep = label == int(np.argmax(sizes))
    return f[keep], int(ncomp), int((~keep).sum())


def _drop_nonmanifold(f: np.ndarray, nv: int) -> tuple[np.ndarray, int]:
    """Remove, per over-shared edge, the faces beyond the first two (repeat until clean)."""
    dropped = 0
    for _ in range(10):
        _, inverse, counts = _edge_face_table(f, nv)
        bad_corner = counts[inverse] > 2
        if not bad_corner.any():
            return f, dropped
        face = np.tile(np.arange(len(f)), 3)
        order = np.lexsort((face, inverse))
        inv_s, face_s = inverse[order], face[order]
        start = np.flatnonzero(np.concatenate([[True], inv_s[1:] != inv_s[:-1]]))
        group = np.cumsum(np.isin(np.arange(len(inv_s)), start)) - 1
        rank = np.arange(len(inv_s)) - start[group]
        # Keep the two lowest-numbered faces of each over-shared edge, drop the rest.
        kill = np.unique(face_s[(rank >= 2) & (counts[inv_s] > 2)])
        keep = np.ones(len(f), dtype=bool)
        keep[kill] = False
        dropped += int((~keep).sum())
        f = f[keep]
    return f, dropped


def _orient(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, int] | None:
    """Consistent winding by BFS over shared edges, then outward; None if non-orientable."""
    from collections import deque

    nv = len(v)
    _, inverse, counts = _edge_face_table(f, nv)
    corner_edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    face = np.tile(np.arange(len(f)), 3)
    order = np.argsort(inverse, kind="stable")
    inv_s = inverse[order]
    pair_start = np.flatnonzero(np.concatenate([inv_s[1:] == inv_s[:-1], [False]]))
    ca, cb = order[pair_start], order[pair_start + 1]
    fa, fb = face[ca], face[cb]
    # Two faces agree when they traverse their shared edge in opposite directions.
    same_dir = corner_edges[ca, 0] == corner_edges[cb, 0]
    nbrs: list[list[tuple[int, bool]]] = [[] for _ in range(len(f))]
    for a, b, s in zip(fa.tolist(), fb.tolist(), same_dir.tolist()):
        nbrs[a].append((b, s))
        nbrs[b].append((a, s))
    flip = np.zeros(len(f), dtype=bool)
    seen = np.zeros(len(f), dtype=bool)
    for root in range(len(f)):
        if seen[root]:
            continue
        seen[root] = True
        queue = deque([root])
        while queue:
            a = queue.popleft()
            for b, s in nbrs[a]:
                want = flip[a] ^ s
                if not seen[b]:
                    seen[b] = True
                    flip[b] = want
                    queue.append(b)
                elif flip[b] != want:
                    return None
    f = f.copy()
    f[flip] = f[flip][:, ::-1]
    # Outward: closed surfaces have positive signed volume; for open ones, normals should
    # on balance point away from the centroid.
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    centre = v[np.unique(f)].mean(axis=0)
    score = float(np.einsum("ij,ij->", cross, (a + b + c) / 3.0 - centre))
    nflip = int(flip.sum())
    if score < 0:
        f = f[:, ::-1]
        nflip = len(f) - nflip
    return f, nflip


def subdivide_to_edge(
    v: np.ndarray, f: np.ndarray, max_edge: float, max_rounds: int = 16
) -> tuple[np.ndarray, np.ndarray]:
    """Split edges longer than ``max_edge`` (m) at their midpoints, conformingly.

    Unlike ``trimesh.remesh.subdivide_to_size`` (a triangle soup that can leave T-junctions),
    each long edge gets one shared midpoint and every face is split by the pattern of its
    split edges, so the mesh stays watertight where it was. Orientation is preserved.
    """
    v = np.asarray(v, dtype=np.float64)
    f = np.asarray(f, dtype=np.int64)
    for _ in range(max_rounds):
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        length = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
        long_e = np.unique(e[length > max_edge], axis=0)
        if len(long_e) == 0:
            break
        mid_index = {(int(a), int(b)): len(v) + k for k, (a, b) in enumerate(long_e)}
        v = np.concatenate([v, 0.5 * (v[long_e[:, 0]] + v[long_e[:, 1]])])

        out = []
        for tri in f.tolist():
            stack = [tri]
            while stack:
                a, b, c = stack.pop()
                for u, w, x in ((a, b, c), (b, c, a), (c, a, b)):
                    m = mid_index.get((u, w) if u < w else (w, u))
                    if m is not None:
                        # Halves of an edge are never split again in this round.
                        # The halves (u, m), (m, w) are not in mid_index: this terminates.
                        stack.append([u, m, x])
                        stack.append([m, w, x])
                        break
                else:
                    out.append([a, b, c])
        f = np.array(out, dtype=np.int64)
    return v, f


def _boundary_loops(f: np.ndarray, nv: int) -> tuple[BoundaryLoop, ...]:
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    _, inverse, counts = _edge_face_table(f, nv)
    b = e[counts[inverse] == 1]
    if len(b) == 0:
        return ()
    nxt: dict[int, list[int]] = {}
    for a, c in b.tolist():
        nxt.setdefault(a, []).append(c)
    loops = []
    for start in sorted(nxt):
        while nxt.get(start):
            loop, cur = [start], nxt[start].pop()
            while cur != start and nxt.get(cur):
                loop.append(cur)
                cur = nxt[cur].pop()
            if len(loop) >= 3:
                loops.append(np.array(loop))
    loops.sort(key=len, reverse=True)
    return tuple(BoundaryLoop(f"opening_{k}", lp) for k, lp in enumerate(loops))


def load_garment(
    path: str | pathlib.Path,
    *,
    scale: str | float = "auto",
    target_edge: float | None = None,
    category: GarmentCategory | str | None = None,
) -> GarmentMesh:
    """Load and clean a garment mesh file.

    Args:
        path: .obj/.ply/.glb/.gltf/.stl/.off (trimesh) or .usd/.usda/.usdc (every
            UsdGeom.Mesh in the stage, local-to-world transforms and an authored
            metersPerUnit applied, polygons triangulated).
        scale: "auto" (see the module docstring) or a positive factor to multiply by.
        target_edge: if given (m), split edges until none is longer. Coarsening is not
            supported: a mesh already finer than this is left as it is (see ``source.note``).
        category: optional category to tag the mesh with.

    Returns:
        A :class:`GarmentMesh` named after the file stem, with one "imported" panel, no seam
        vertices, openings named "opening_0".. (longest first) and the cleaning counts in
        ``.source`` (an :class:`ImportReport`).

    Raises:
        GarmentImportError: one line naming the file and the problem (missing, unreadable,
            unsupported format, not a mesh, empty, no faces, not repairable).
        ValueError: bad ``scale``/``target_edge``/``category`` arguments.
    """
    path = pathlib.Path(path)
    cat = None if category is None else GarmentCategory.parse(category)
    if not (
        scale == "auto"
        or (
            isinstance(scale, int | float)
            and not isinstance(scale, bool)
            and math.isfinite(scale)
            and scale > 0
        )
    ):
        raise ValueError(f"scale must be 'auto' or a positive number, got {scale!r}")
    if target_edge is not None and not (math.isfinite(target_edge) and target_edge > 0):
        raise ValueError(f"target_edge must be a positive length in m, got {target_edge!r}")
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise _fail(
            path,
            f"unsupported format {suffix or '(none)'!r}; supported: "
            f"{', '.join(SUPPORTED_SUFFIXES)}",
        )
    if not path.exists():
        raise _fail(path, "file not found")
    if not path.is_file():
        raise _fail(path, "not a regular file")
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            fh.read(1)
    except OSError as exc:
        raise _fail(path, f"cannot open ({exc.strerror or exc})") from None
    if size == 0:
        raise _fail(path, "file is empty")

    if suffix == ".obj":
        _check_obj_indices(path)
    v, f = _read_usd(path) if suffix in USD_SUFFIXES else _read_trimesh(path)
    n_in_v, n_in_f = len(v), len(f)
    if n_in_f == 0:
        raise _fail(path, "mesh has no faces" if n_in_v else "no mesh data (no vertices/faces)")
    finite = np.isfinite(v).all(axis=1)
    f = f[finite[f].all(axis=1)]
    n_nonfinite = n_in_f - len(f)
    if len(f) == 0:
        raise _fail(path, "all faces touch non-finite vertices")
    used = np.unique(f)
    diag = float(np.linalg.norm(v[used].max(axis=0) - v[used].min(axis=0)))
    if not diag > 0:
        raise _fail(path, "mesh has zero extent")
    factor = auto_scale_factor(diag) if scale == "auto" else float(scale)
    v = v * factor
    v = np.where(np.isfinite(v), v, 0.0)

    v, f, merged = _merge_vertices(v, f)
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    area2 = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    degenerate |= area2 <= 1e-12 * (diag * factor) ** 2
    f = f[~degenerate]
    if len(f) == 0:
        raise _fail(path, "every face is degenerate")
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    n_dup = len(f) - len(first)
    f = f[np.sort(first)]

    n_before = len(f)
    f, n_nonmanifold = _drop_nonmanifold(f, len(v))
    f, ncomp, dropped_comp = _largest_component(f, len(v))
    _, inverse, counts = _edge_face_table(f, len(v))
    if counts.max() > 2:
        raise _fail(path, "non-manifold edges remain after repair")
    if n_nonmanifold > MAX_REPAIR_FRACTION * n_before:
        raise _fail(
            path,
            f"non-manifold beyond repair ({n_nonmanifold} of {n_before} faces "
            "sit on edges shared by more than two faces)",
        )
    oriented = _orient(v, f)
    if oriented is None:
        raise _fail(path, "surface is non-orientable (Moebius-like), cannot be simulated")
    f, flipped = oriented

    note, subdivided = "", False
    if target_edge is not None:
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        lengths = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
        if lengths.max() > target_edge:
            v, f = subdivide_to_edge(v, f, float(target_edge))
            subdivided = True
        if float(np.median(lengths)) < 0.5 * target_edge:
            note = (
                f"median edge {np.median(lengths):.4g} m is finer than target_edge "
                f"{target_edge:g} m; coarsening is not supported"
            )

    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    v, f = v[used], remap[f]
    report = ImportReport(
        path=str(path),
        scale=factor,
        input_vertices=n_in_v,
        input_faces=n_in_f,
        merged_vertices=merged,
        dropped_nonfinite_faces=int(n_nonfinite),
        dropped_degenerate_faces=int(degenerate.sum()),
        dropped_duplicate_faces=int(n_dup),
        dropped_nonmanifold_faces=int(n_nonmanifold),
        components=ncomp,
        dropped_component_faces=dropped_comp,
        flipped_faces=flipped,
        subdivided=subdivided,
        note=note,
    )
    loops = _boundary_loops(f, len(v))
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    mean_edge = float(np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1).mean())
    return GarmentMesh(
        vertices=v,
        triangles=f,
        panels=np.zeros(len(f), dtype=np.int32),
        panel_names=("imported",),
        seam_mask=np.zeros(len(v), dtype=bool),
        boundary_loops=loops,
        category=cat,
        name=path.stem,
        shape={},
        resolution=float(target_edge) if target_edge is not None else mean_edge,
        source=report,
    )
