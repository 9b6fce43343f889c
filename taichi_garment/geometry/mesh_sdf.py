"""Signed distance from triangle meshes: exact point-triangle distances, with the sign
from ray parity (grids, :class:`GridSDF`) or the generalised winding number
(:func:`mesh_signed_distance`)."""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from taichi_garment.geometry.marching import marching_tetrahedra
from taichi_garment.geometry.shapes import DIRECTION_EPS, Shape
from taichi_garment.geometry.transform import IDENTITY, Transform
from taichi_garment.validation import as_finite_vec3, as_points, as_positive, require


@dataclasses.dataclass(frozen=True, eq=False)
class GridSDF(Shape):
    """Signed distances sampled on a regular grid, trilinearly interpolated.

    Node ``(i, j, k)`` sits at local ``origin + voxel_size * (i, j, k)``. Outside the grid
    box the value is the distance to the box plus the value at the clamped point.

    Attributes:
        values: (nx, ny, nz) signed distances, m, each n >= 2 (stored read-only float64).
        origin: local position of node (0, 0, 0), m.
        voxel_size: node spacing, m.
    """

    values: np.ndarray
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    voxel_size: float = 0.01
    transform: Transform = IDENTITY

    def __post_init__(self):
        v = np.array(self.values, dtype=np.float64)
        require(v.ndim == 3 and min(v.shape) >= 2, "values must be (nx, ny, nz), each >= 2")
        require(bool(np.all(np.isfinite(v))), "values must be finite")
        v.setflags(write=False)
        object.__setattr__(self, "values", v)
        object.__setattr__(self, "origin", as_finite_vec3(self.origin, "origin"))
        object.__setattr__(self, "voxel_size", as_positive(self.voxel_size, "voxel_size"))

    @property
    def dims(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.values.shape)

    @staticmethod
    def from_mesh(
        mesh: trimesh.Trimesh,
        voxel_size: float,
        padding: float | None = None,
        transform: Transform = IDENTITY,
        chunk_pairs: int = 1_000_000,
    ) -> GridSDF:
        """Sample the signed distance of a watertight mesh (vertices in local m).

        Distance is exact point-triangle distance; the sign is the parity of crossings
        of a +z ray per grid column (orientation-independent).

        Args:
            mesh: watertight triangle mesh.
            voxel_size: node spacing, m.
            padding: margin around the mesh bounds, m (default 2 voxels).
            transform: local -> world pose of the result.
            chunk_pairs: points x faces per numpy batch (memory ~ 100 B per pair).
        """
        h = as_positive(voxel_size, "voxel_size")
        if not mesh.is_watertight:
            raise ValueError(
                f"GridSDF.from_mesh needs a watertight mesh; this one ({len(mesh.faces)} faces)"
                " has open or non-manifold edges (try trimesh repair.fill_holes)"
            )
        pad = 2 * h if padding is None else float(padding)
        require(pad >= 0, "padding must be >= 0 m")
        lo = mesh.bounds[0] - pad
        dims = np.ceil((mesh.bounds[1] + pad - lo) / h).astype(int) + 1
        dims = np.maximum(dims, 2)
        axes = [lo[i] + h * np.arange(dims[i]) for i in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        md = _MeshDistance(mesh)
        p_all = pts - md.centre
        d = np.empty(len(pts))
        step = max(1, int(chunk_pairs) // max(md.num_faces, 1))
        for s0 in range(0, len(p_all), step):
            d[s0 : s0 + step] = md.unsigned(p_all[s0 : s0 + step])
        inside = _grid_inside_by_rays(md, axes, h).reshape(-1)
        return GridSDF(np.where(inside, -d, d).reshape(dims), tuple(lo), h, transform)

    @staticmethod
    def from_shape(shape: Shape, voxel_size: float, padding: float | None = None) -> GridSDF:
        """Bake a bounded shape's world-frame SDF into a grid (identity transform)."""
        box = shape.aabb()
        require(box is not None, "from_shape needs a bounded shape")
        h = as_positive(voxel_size, "voxel_size")
        pad = 2 * h if padding is None else float(padding)
        lo = box[0] - pad
        dims = np.maximum(np.ceil((box[1] + pad - lo) / h).astype(int) + 1, 2)
        axes = [lo[i] + h * np.arange(dims[i]) for i in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        return GridSDF(shape.sdf(pts).reshape(dims), tuple(lo), h)

    def _local_sdf_grad(self, q):
        v = self.values
        n = np.asarray(v.shape)
        h = self.voxel_size
        u = (q - np.asarray(self.origin)) / h
        uc = np.clip(u, 0.0, n - 1)
        i0 = np.minimum(np.floor(uc).astype(int), n - 2)
        f = uc - i0
        ix, iy, iz = i0.T
        fx, fy, fz = f.T
        c = {(a, b, e): v[ix + a, iy + b, iz + e] for a in (0, 1) for b in (0, 1) for e in (0, 1)}
        c00 = c[0, 0, 0] * (1 - fx) + c[1, 0, 0] * fx
        c01 = c[0, 0, 1] * (1 - fx) + c[1, 0, 1] * fx
        c10 = c[0, 1, 0] * (1 - fx) + c[1, 1, 0] * fx
        c11 = c[0, 1, 1] * (1 - fx) + c[1, 1, 1] * fx
        c0 = c00 * (1 - fy) + c10 * fy
        c1 = c01 * (1 - fy) + c11 * fy
        val = c0 * (1 - fz) + c1 * fz
        e00 = c[1, 0, 0] - c[0, 0, 0]
        e01 = c[1, 0, 1] - c[0, 0, 1]
        e10 = c[1, 1, 0] - c[0, 1, 0]
        e11 = c[1, 1, 1] - c[0, 1, 1]
        gx = (e00 * (1 - fy) + e10 * fy) * (1 - fz) + (e01 * (1 - fy) + e11 * fy) * fz
        gy = (c10 - c00) * (1 - fz) + (c11 - c01) * fz
        gz = c1 - c0
        g = np.stack([gx, gy, gz], 1) / h
        inside_axis = (u >= 0) & (u <= n - 1)
        e = (u - uc) * h
        de = np.linalg.norm(e, axis=1)
        g = g * inside_axis + e / np.where(de > 0, de, 1.0)[:, None]
        gn = np.linalg.norm(g, axis=1)
        ok = gn > DIRECTION_EPS
        g = np.where(ok[:, None], g / np.where(ok, gn, 1.0)[:, None], [0.0, 0.0, 1.0])
        return val + de, g

    def _local_aabb(self):
        o = np.asarray(self.origin)
        return o, o + self.voxel_size * (np.asarray(self.values.shape) - 1)

    def mesh(self, resolution: int | None = None, *, voxel_size: float | None = None,
             project: bool = True, **kwargs) -> trimesh.Trimesh:
        """Marching tetrahedra on the grid's own nodes unless resolution/voxel_size is given."""
        if resolution is not None or voxel_size is not None:
            return self._marching_mesh(resolution or 48, voxel_size=voxel_size,
                                       project=project, **kwargs)
        verts, faces = marching_tetrahedra(self.values, np.asarray(self.origin), self.voxel_size)
        verts = self.transform.apply(verts) if len(verts) else verts
        if project and len(verts):
            for _ in range(4):
                d, g = self.sdf_and_grad(verts)
                verts = verts - np.clip(d, -self.voxel_size, self.voxel_size)[:, None] * g
        return trimesh.Trimesh(verts, faces, process=False)


class _MeshDistance:
    """Per-mesh tables for batched exact point-triangle distances.

    The closest point of a mesh is either inside a face (where the point's projection falls
    inside the triangle) or on an edge, so the distance is the minimum of face-plane
    distances (masked by the inside test) and unique-edge distances. Every pairwise term
    is affine or quadratic in the point, hence one matrix product per chunk; constants are
    folded in as a fourth coordinate, which BLAS also runs faster than 3-wide products.
    """

    def __init__(self, mesh: trimesh.Trimesh):
        # Centring shrinks coordinates so the expanded |p - a|^2 loses no precision.
        self.centre = np.asarray(mesh.bounds, float).mean(axis=0)
        v = np.asarray(mesh.vertices, float) - self.centre
        f = np.asarray(mesh.faces, int)
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        n = np.cross(b - a, c - a)
        nn = np.linalg.norm(n, axis=1)
        good = nn > 1e-20
        nu = n / np.where(good, nn, 1.0)[:, None]
        cols = [np.c_[nu, -np.sum(nu * a, axis=1)]]  # signed plane distance
        # Edge functions (n x (q - p)) . (x - p) >= 0 on all three edges <=> inside;
        # degenerate faces get an always-negative function.
        for e0, e1 in ((a, b), (b, c), (c, a)):
            d = np.cross(n, e1 - e0)
            cols.append(np.c_[d, np.where(good, -np.sum(d * e0, axis=1), -1.0)])
        self.face_w = np.concatenate([m.T for m in cols], axis=1)  # (4, 4F)
        self.num_faces = len(f)
        edges = np.asarray(mesh.edges_unique, int)
        ea, eb = v[edges[:, 0]], v[edges[:, 1]]
        eab = eb - ea
        self.eab2 = np.maximum(np.sum(eab * eab, axis=1), 1e-30)
        self.inv_eab2 = 1.0 / self.eab2
        # Columns: (p - a) . ab and |a|^2 - 2 p . a (add |p|^2 per point).
        self.edge_w = np.concatenate([np.c_[eab, -np.sum(ea * eab, axis=1)].T,
                                      np.c_[-2.0 * ea, np.sum(ea * ea, axis=1)].T], axis=1)
        self.num_edges = len(edges)
        self.v, self.f, self.a, self.b, self.c = v, f, a, b, c

    def unsigned(self, p: np.ndarray) -> np.ndarray:
        """Distance (n,) m from centred points p (n, 3) to the surface."""
        p4 = np.c_[p, np.ones(len(p))]
        p2 = np.sum(p * p, axis=1)
        ne = self.num_edges
        ew = p4 @ self.edge_w
        pa_ab, pa2 = ew[:, :ne], ew[:, ne:]
        pa2 += p2[:, None]
        t = np.clip(pa_ab * self.inv_eab2, 0.0, 1.0)
        pa_ab *= 2.0
        pa_ab -= t * self.eab2
        pa2 -= t * pa_ab
        d2 = pa2.min(axis=1)
        nf = self.num_faces
        fw = p4 @ self.face_w
        inside = (fw[:, nf : 2 * nf] >= 0) & (fw[:, 2 * nf : 3 * nf] >= 0) & (fw[:, 3 * nf :] >= 0)
        plane2 = np.where(inside, np.square(fw[:, :nf]), np.inf).min(axis=1)
        return np.sqrt(np.maximum(np.minimum(d2, plane2), 0.0))

    def winding(self, p: np.ndarray) -> np.ndarray:
        """Generalised winding number (n,) at centred points p (n, 3) (solid angles / 4 pi)."""
        a, b, c = self.a - p[:, None], self.b - p[:, None], self.c - p[:, None]
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        num = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("nfi,nfi->nf", a, b) * lc
               + np.einsum("nfi,nfi->nf", a, c) * lb + np.einsum("nfi,nfi->nf", b, c) * la)
        return np.arctan2(num, den).sum(axis=1) / (2.0 * np.pi)


def mesh_signed_distance(mesh: trimesh.Trimesh, points, chunk_pairs: int = 1_000_000):
    """Signed distance (N,), m, from points (N, 3) to a closed mesh; negative inside.

    Exact point-triangle distance; the sign is the generalised winding number
    (|w| > 0.5 inside), so inward-facing meshes work too. ``chunk_pairs`` bounds the
    points x faces evaluated per batch (memory ~ 100 B per pair).
    """
    md = _MeshDistance(mesh)
    p_all = as_points(points) - md.centre
    out = np.empty(len(p_all))
    step = max(1, int(chunk_pairs) // max(md.num_faces, 1))
    for s0 in range(0, len(p_all), step):
        p = p_all[s0 : s0 + step]
        d = md.unsigned(p)
        out[s0 : s0 + step] = np.where(np.abs(md.winding(p)) > 0.5, -d, d)
    return out


def _grid_inside_by_rays(md: _MeshDistance, axes, h: float) -> np.ndarray:
    """Inside mask (nx, ny, nz) of grid nodes by parity of +z ray crossings per column.

    Rays are shifted by ~1e-4 voxel (incommensurate in x and y) so they miss mesh edges
    and vertices that lie exactly on grid lines; only nodes within that shift of a wall
    can get the wrong sign, an error of < 1e-3 voxel in the distance.
    """
    xs, ys, zs = (ax - c for ax, c in zip(axes, md.centre))
    cx, cy = np.meshgrid(xs + 1.2345e-4 * h, ys + 0.8765e-4 * h, indexing="ij")
    cx, cy = cx.reshape(-1), cy.reshape(-1)
    a, b, c = md.a, md.b, md.c
    nrm = np.cross(b - a, c - a)
    hit_faces = np.nonzero(np.abs(nrm[:, 2]) > 1e-20)[0]  # vertical faces never cross
    delta = np.zeros((len(cx), len(zs) + 1), np.int32)
    step = max(1, 1_000_000 // max(len(hit_faces), 1))
    fa, fb, fc, fn = a[hit_faces], b[hit_faces], c[hit_faces], nrm[hit_faces]

    def edge(p0, p1, x, y):  # 2-D cross product sign of (p1 - p0) x (q - p0)
        return (p1[:, 0] - p0[:, 0]) * (y - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (x - p0[:, 0])

    for s0 in range(0, len(cx), step):
        x = cx[s0 : s0 + step, None]
        y = cy[s0 : s0 + step, None]
        w0, w1, w2 = edge(fa, fb, x, y), edge(fb, fc, x, y), edge(fc, fa, x, y)
        hit = ((w0 >= 0) & (w1 >= 0) & (w2 >= 0)) | ((w0 <= 0) & (w1 <= 0) & (w2 <= 0))
        col, face = np.nonzero(hit)
        px, py = x[col, 0], y[col, 0]
        z_hit = fa[face, 2] - (fn[face, 0] * (px - fa[face, 0])
                               + fn[face, 1] * (py - fa[face, 1])) / fn[face, 2]
        # Nodes below a crossing gain one: +1 at column start, -1 from the first node above.
        np.add.at(delta, (col + s0, np.zeros_like(col)), 1)
        np.add.at(delta, (col + s0, np.searchsorted(zs, z_hit, side="left")), -1)
    crossings = np.cumsum(delta[:, :-1], axis=1)
    return (crossings % 2 == 1).reshape(len(xs), len(ys), len(zs))


__all__ = ["GridSDF", "mesh_signed_distance"]
