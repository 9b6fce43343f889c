"""The garment mesh container and its exporters (.obj/.ply/.stl/.glb via trimesh, .usd*)."""

from __future__ import annotations

import dataclasses
import pathlib
import re
import types
from collections.abc import Mapping

import numpy as np

from taichi_garment.garments.patterns import GarmentCategory

USD_SUFFIXES = (".usd", ".usda", ".usdc")
TRIMESH_SUFFIXES = (".obj", ".ply", ".stl", ".glb", ".gltf", ".off")


@dataclasses.dataclass(frozen=True, eq=False)
class BoundaryLoop:
    """One opening of a garment.

    Attributes:
        name: "neck", "waist", "sleeve_left", ... (imported meshes: "opening_0", ...).
        vertices: (k,) int64 vertex indices in order around the loop, following the
            direction of the adjacent triangles' edges (each loop edge is one triangle's edge).
    """

    name: str
    vertices: np.ndarray

    def __post_init__(self):
        v = np.asarray(self.vertices, dtype=np.int64).copy()
        if v.ndim != 1 or len(v) < 3:
            raise ValueError(f"boundary loop {self.name!r} needs >= 3 vertices, got {v.shape}")
        v.setflags(write=False)
        object.__setattr__(self, "vertices", v)


@dataclasses.dataclass(frozen=True)
class ImportReport:
    """What :func:`load_garment` did to a file.

    Attributes:
        path: the file read.
        scale: factor applied to the file's coordinates (after the USD metersPerUnit).
        input_vertices, input_faces: counts as read (faces after polygon triangulation).
        merged_vertices: vertices removed by merging duplicates.
        dropped_nonfinite_faces: faces dropped because a vertex has a NaN or inf coordinate.
        dropped_degenerate_faces: faces with repeated vertices or ~zero area.
        dropped_duplicate_faces: faces repeating another face's vertex set.
        dropped_nonmanifold_faces: faces removed to make every edge shared by <= 2 faces.
        components: edge-connected components found; only the largest (by faces) is kept.
        dropped_component_faces: faces in the components that were dropped.
        flipped_faces: faces whose winding was flipped to make orientation consistent.
        subdivided: True when edges were split to reach ``target_edge``.
        note: anything worth knowing (e.g. that coarsening is not supported).
    """

    path: str
    scale: float
    input_vertices: int
    input_faces: int
    merged_vertices: int = 0
    dropped_degenerate_faces: int = 0
    dropped_nonfinite_faces: int = 0
    dropped_duplicate_faces: int = 0
    dropped_nonmanifold_faces: int = 0
    components: int = 1
    dropped_component_faces: int = 0
    flipped_faces: int = 0
    subdivided: bool = False
    note: str = ""

    @property
    def dropped_components(self) -> int:
        return max(0, self.components - 1)


def _readonly(a: np.ndarray, dtype) -> np.ndarray:
    a = np.array(a, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class GarmentMesh:
    """A garment as a triangle surface, SI units. Arrays are read-only copies.

    Attributes:
        vertices: (V, 3) float64, m. Canonical pose for generated garments: lying flat,
            x-y bounding box centred at the origin, front layer at +z, back at -z.
        triangles: (F, 3) int64, consistently oriented with outward normals (front +z).
        panels: (F,) int32 index into ``panel_names`` per triangle.
        panel_names: e.g. ("front_body", "front_sleeve_left", ..., "back_body", ...).
        seam_mask: (V,) bool: vertices shared by the front and back layers.
        boundary_loops: the openings, each a named vertex loop.
        category: garment category (None for an import without one).
        name: e.g. "top-seed3".
        shape: shape parameters used (m, deg), read-only mapping.
        resolution: target edge length, m.
        pattern_xy: (V, 2) float64 flat-pattern coordinates, m (front and back copies of a
            point share them), or None for imported meshes.
        source: the :class:`ImportReport` for imported meshes, else None.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    panels: np.ndarray
    panel_names: tuple[str, ...]
    seam_mask: np.ndarray
    boundary_loops: tuple[BoundaryLoop, ...]
    category: GarmentCategory | None
    name: str
    shape: Mapping[str, float] = dataclasses.field(default_factory=dict)
    resolution: float = 0.0
    pattern_xy: np.ndarray | None = None
    source: ImportReport | None = None

    def __post_init__(self):
        v = _readonly(self.vertices, np.float64)
        t = _readonly(self.triangles, np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise ValueError(f"{self.name}: vertices must be (V>0, 3), got {v.shape}")
        if not np.isfinite(v).all():
            raise ValueError(f"{self.name}: vertices contain NaN/inf")
        if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0:
            raise ValueError(f"{self.name}: triangles must be (F>0, 3), got {t.shape}")
        if t.min() < 0 or t.max() >= len(v):
            raise ValueError(f"{self.name}: triangle index out of range [0, {len(v)})")
        p = _readonly(self.panels, np.int32)
        if p.shape != (len(t),):
            raise ValueError(f"{self.name}: panels must be ({len(t)},), got {p.shape}")
        if p.min() < 0 or p.max() >= len(self.panel_names):
            raise ValueError(f"{self.name}: panel index out of range of panel_names")
        s = _readonly(self.seam_mask, bool)
        if s.shape != (len(v),):
            raise ValueError(f"{self.name}: seam_mask must be ({len(v)},), got {s.shape}")
        loops = tuple(self.boundary_loops)
        for loop in loops:
            if loop.vertices.min() < 0 or loop.vertices.max() >= len(v):
                raise ValueError(f"{self.name}: boundary loop {loop.name!r} index out of range")
        if len({loop.name for loop in loops}) != len(loops):
            raise ValueError(f"{self.name}: boundary loop names must be unique")
        if self.pattern_xy is not None:
            uv = _readonly(self.pattern_xy, np.float64)
            if uv.shape != (len(v), 2):
                raise ValueError(f"{self.name}: pattern_xy must be ({len(v)}, 2)")
            object.__setattr__(self, "pattern_xy", uv)
        if not self.resolution >= 0:
            raise ValueError(f"{self.name}: resolution must be >= 0 m")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "triangles", t)
        object.__setattr__(self, "panels", p)
        object.__setattr__(self, "panel_names", tuple(self.panel_names))
        object.__setattr__(self, "seam_mask", s)
        object.__setattr__(self, "boundary_loops", loops)
        object.__setattr__(self, "shape", types.MappingProxyType(dict(self.shape)))

    def __reduce__(self):
        # The read-only shape mapping (a mappingproxy) cannot be pickled; rebuild from a
        # dict so meshes can be sent to worker processes.
        state = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        state["shape"] = dict(self.shape)
        return (_rebuild_garment, (state,))

    # ------------------------------------------------------------ derived quantities

    @property
    def num_particles(self) -> int:
        """Number of vertices (one simulation particle each)."""
        return len(self.vertices)

    @property
    def num_triangles(self) -> int:
        return len(self.triangles)

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) float64 [min, max] corners of the axis-aligned bounding box, m."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def extent(self) -> np.ndarray:
        """(3,) bounding-box size, m."""
        b = self.bounds
        return b[1] - b[0]

    @property
    def loop_names(self) -> tuple[str, ...]:
        return tuple(loop.name for loop in self.boundary_loops)

    def loop(self, name: str) -> np.ndarray:
        """Vertex indices (k,) of the opening called ``name`` (KeyError lists the names)."""
        for lp in self.boundary_loops:
            if lp.name == name:
                return lp.vertices
        raise KeyError(f"{self.name} has no opening {name!r}; openings: {self.loop_names}")

    def edges(self) -> np.ndarray:
        """(E, 2) int64 unique undirected edges, sorted per row."""
        return unique_edges(self.triangles)

    def edge_lengths(self, positions: np.ndarray | None = None) -> np.ndarray:
        """(E,) lengths of :meth:`edges` at ``positions`` (V, 3) m (default: rest), m."""
        x = self.vertices if positions is None else np.asarray(positions, dtype=np.float64)
        e = self.edges()
        return np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)

    def triangle_areas(self) -> np.ndarray:
        """(F,) triangle areas, m^2."""
        a, b, c = (self.vertices[self.triangles[:, k]] for k in range(3))
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)

    @property
    def area(self) -> float:
        """Total surface area (both layers), m^2."""
        return float(self.triangle_areas().sum())

    # ------------------------------------------------------------ conversion / export

    def to_trimesh(self):
        """A ``trimesh.Trimesh`` with the same vertex order (no processing)."""
        import trimesh

        return trimesh.Trimesh(
            vertices=np.array(self.vertices), faces=np.array(self.triangles), process=False
        )

    def export(self, path: str | pathlib.Path) -> pathlib.Path:
        """Write the mesh; the suffix picks the format.

        .obj/.ply/.stl/.glb/.gltf/.off go through trimesh (vertex order kept); .usd/.usda/.usdc
        write one UsdGeom.Mesh (metersPerUnit 1, up axis Z) with a uniform "panel" primvar.
        Returns the path written.
        """
        path = pathlib.Path(path)
        suffix = path.suffix.lower()
        path.parent.mkdir(parents=True, exist_ok=True)
        if suffix in USD_SUFFIXES:
            _write_usd(self, path)
        elif suffix in TRIMESH_SUFFIXES:
            self.to_trimesh().export(str(path))
        else:
            raise ValueError(
                f"{path}: unsupported export format {suffix!r}; use one of "
                f"{', '.join(TRIMESH_SUFFIXES + USD_SUFFIXES)}"
            )
        return path

    def summary(self) -> str:
        lo, hi = self.bounds
        size = " x ".join(f"{s:.3f}" for s in hi - lo)
        return (
            f"{self.name}: {self.num_particles} particles, {self.num_triangles} triangles, "
            f"{size} m, openings: {', '.join(self.loop_names) or 'none'}"
        )


def _rebuild_garment(state: dict) -> GarmentMesh:
    return GarmentMesh(**state)


def unique_edges(triangles: np.ndarray) -> np.ndarray:
    """(E, 2) unique undirected edges of (F, 3) triangles, each row sorted."""
    t = np.asarray(triangles, dtype=np.int64)
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0)


def _usd_name(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_]", "_", name) or "garment"
    return s if not s[0].isdigit() else "_" + s


def _write_usd(mesh: GarmentMesh, path: pathlib.Path) -> None:
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    # An in-memory stage exported to disk sidesteps CreateNew's refusal to reuse a layer
    # that is still open in this process (e.g. right after reading the same file).
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = UsdGeom.Xform.Define(stage, "/Garment")
    stage.SetDefaultPrim(root.GetPrim())
    geom = UsdGeom.Mesh.Define(stage, f"/Garment/{_usd_name(mesh.name)}")
    geom.CreatePointsAttr(
        Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(mesh.vertices, dtype=np.float32))
    )
    geom.CreateFaceVertexCountsAttr(
        Vt.IntArray.FromNumpy(np.full(mesh.num_triangles, 3, dtype=np.int32))
    )
    geom.CreateFaceVertexIndicesAttr(
        Vt.IntArray.FromNumpy(np.ascontiguousarray(mesh.triangles.ravel(), dtype=np.int32))
    )
    geom.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    geom.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    lo, hi = mesh.bounds
    geom.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))
    primvar = UsdGeom.PrimvarsAPI(geom).CreatePrimvar(
        "panel", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.uniform
    )
    primvar.Set(Vt.IntArray.FromNumpy(np.ascontiguousarray(mesh.panels, dtype=np.int32)))
    prim = geom.GetPrim()
    prim.SetCustomDataByKey("garment:panel_names", Vt.StringArray(list(mesh.panel_names)))
    if mesh.category is not None:
        prim.SetCustomDataByKey("garment:category", mesh.category.value)
    if not stage.GetRootLayer().Export(str(path)):
        raise OSError(f"{path}: USD export failed")
