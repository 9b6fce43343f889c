"""Pinhole depth camera: Taichi z-buffer rasteriser, back-projection, depth noise.

Point clouds (FPS, :class:`~taichi_garment.pointcloud.PointCloud`) live in
:mod:`taichi_garment.pointcloud`, shading and PNGs in :mod:`taichi_garment.viz`.

Conventions (SI units throughout):

* Camera frame is OpenCV: +x right, +y down in the image, +z forward (the optical axis).
  ``Camera.extrinsics`` is the camera-to-world pose, a (4, 4) homogeneous matrix whose
  columns 0..2 are the camera axes expressed in world coordinates.
* Pixel (row v, column u) has its centre at image coordinates (u, v): the top-left pixel
  centre is (0, 0) and the image spans [-0.5, W - 0.5] x [-0.5, H - 0.5].
* Depth is z-depth along the optical axis (metres), not range along the ray. Background
  pixels have depth ``+inf`` (:data:`BACKGROUND_DEPTH`) and label :data:`BACKGROUND_LABEL`.
* Labels: garment ids are ``>= 0``; fixtures use :data:`FIXTURE_LABEL` (-2) or any other
  value ``<= -2`` if a caller wants to tell fixtures apart; -1 is reserved for background.

Rasterisation is deterministic: every covered pixel does an ``atomic_min`` on a 64-bit key
``(float32 depth bits << 32) | triangle id``. Positive float32 bit patterns sort like the
floats themselves, so the minimum is the nearest surface (ties broken by the lower
triangle id) no matter in which order threads arrive, and the result is bit-identical run
to run.
"""

import dataclasses
import enum
import math
from collections.abc import Callable, Iterable, Sequence
from typing import Final

import numpy as np
import taichi as ti

from taichi_garment.runtime import ensure_init

FIXTURE_LABEL: Final[int] = -2
BACKGROUND_LABEL: Final[int] = -1
BACKGROUND_DEPTH: Final[float] = math.inf

_EMPTY_KEY: Final[int] = int(np.iinfo(np.int64).max)
# Barycentric slack so pixel centres lying exactly on a shared edge are never dropped by
# both neighbours (FMA contraction can make both edge functions round slightly negative).
_EDGE_EPS: Final[float] = 1e-9


# --------------------------------------------------------------------------------------
# Camera model
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels.

    Attributes:
        width, height: image size, pixels.
        fx, fy: focal lengths, pixels.
        cx, cy: principal point, pixels (pixel centres at integer coordinates, so a
            centred principal point is ((width - 1) / 2, (height - 1) / 2)).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
            object.__setattr__(self, name, int(value))
        for name in ("fx", "fy"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite focal length > 0 px, got {value!r}")
            object.__setattr__(self, name, value)
        for name in ("cx", "cy"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
            object.__setattr__(self, name, value)

    @classmethod
    def from_fov(cls, width: int, height: int, fov_y_deg: float) -> "CameraIntrinsics":
        """Square pixels, centred principal point, vertical field of view ``fov_y_deg``
        (degrees, edge to edge of the image, in (0, 180))."""
        if not (0.0 < float(fov_y_deg) < 180.0):
            raise ValueError(f"fov_y_deg must be in (0, 180) degrees, got {fov_y_deg!r}")
        f = 0.5 * height / math.tan(math.radians(float(fov_y_deg)) / 2.0)
        return cls(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape (height, width), pixels."""
        return (self.height, self.width)

    @property
    def matrix(self) -> np.ndarray:
        """The (3, 3) float64 intrinsic matrix K."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def fov_y_deg(self) -> float:
        """Vertical field of view, degrees."""
        return math.degrees(2.0 * math.atan(0.5 * self.height / self.fy))

    @property
    def fov_x_deg(self) -> float:
        """Horizontal field of view, degrees."""
        return math.degrees(2.0 * math.atan(0.5 * self.width / self.fx))


DEFAULT_INTRINSICS: Final[CameraIntrinsics] = CameraIntrinsics.from_fov(512, 512, 60.0)


def _vec3(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers (m), got {value!r}")
    return arr


@dataclasses.dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera: intrinsics plus a camera-to-world pose (OpenCV axes).

    Attributes:
        intrinsics: :class:`CameraIntrinsics`.
        extrinsics: (4, 4) float64 camera-to-world transform, metres; rotation must be
            orthonormal with det +1. Stored as a read-only copy.
        near: near clipping distance along +z, m (> 0). Geometry in front of it is clipped.
        far: far clipping distance along +z, m (> near).
    """

    intrinsics: CameraIntrinsics
    extrinsics: np.ndarray
    near: float = 0.01
    far: float = 100.0

    def __post_init__(self):
        if not isinstance(self.intrinsics, CameraIntrinsics):
            raise TypeError("intrinsics must be a CameraIntrinsics")
        pose = np.array(self.extrinsics, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError(f"extrinsics must be a finite (4, 4) matrix, got shape {pose.shape}")
        if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
            raise ValueError("extrinsics last row must be [0, 0, 0, 1]")
        rot = pose[:3, :3]
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
            raise ValueError("extrinsics rotation must be orthonormal with det +1")
        pose.setflags(write=False)
        object.__setattr__(self, "extrinsics", pose)
        near, far = float(self.near), float(self.far)
        if not (math.isfinite(near) and near > 0):
            raise ValueError(f"near must be > 0 m, got {self.near!r}")
        if not (math.isfinite(far) and far > near):
            raise ValueError(f"far must be finite and > near ({near} m), got {self.far!r}")
        object.__setattr__(self, "near", near)
        object.__setattr__(self, "far", far)

    # -- constructors -------------------------------------------------------------------

    @classmethod
    def look_at(
        cls,
        eye,
        target,
        up=(0.0, 0.0, 1.0),
        *,
        intrinsics: CameraIntrinsics = DEFAULT_INTRINSICS,
        near: float = 0.01,
        far: float = 100.0,
    ) -> "Camera":
        """Camera at ``eye`` (m) looking at ``target`` (m); ``up`` is the world direction
        that appears upwards in the image (must not be parallel to the view direction)."""
        eye, target, up = _vec3(eye, "eye"), _vec3(target, "target"), _vec3(up, "up")
        forward = target - eye
        dist = np.linalg.norm(forward)
        if dist < 1e-9:
            raise ValueError("target must differ from eye")
        z = forward / dist
        x = np.cross(z, up)
        nx = np.linalg.norm(x)
        if nx < 1e-6 * max(np.linalg.norm(up), 1e-12):
            raise ValueError("up is parallel to the viewing direction; pass another up vector")
        x /= nx
        y = np.cross(z, x)  # image-down: completes a right-handed (x right, y down, z fwd)
        pose = np.eye(4)
        pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
        return cls(intrinsics, pose, near, far)

    @classmethod
    def from_position_pitch(
        cls,
        position,
        yaw_deg: float,
        pitch_deg: float,
        *,
        intrinsics: CameraIntrinsics = DEFAULT_INTRINSICS,
        near: float = 0.01,
        far: float = 100.0,
    ) -> "Camera":
        """Camera at ``position`` (m), world z up, no roll.

        ``yaw_deg`` turns the view direction about +z from +x (counter-clockwise seen from
        above); ``pitch_deg`` tilts it down (positive) towards -z, in [-90, 90]. Pitch 90
        is a top-down view whose image top points along the yaw direction. The paper's
        washer camera is ``from_position_pitch([-1.70, 0, 1.225], 0, 22)``.
        """
        pos = _vec3(position, "position")
        if not (-90.0 <= float(pitch_deg) <= 90.0):
            raise ValueError(f"pitch_deg must be in [-90, 90], got {pitch_deg!r}")
        yaw, pitch = math.radians(float(yaw_deg)), math.radians(float(pitch_deg))
        forward = np.array(
            [math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)]
        )
        # The camera's own up axis, well defined even when looking straight down.
        up = np.array(
            [math.sin(pitch) * math.cos(yaw), math.sin(pitch) * math.sin(yaw), math.cos(pitch)]
        )
        return cls.look_at(pos, pos + forward, up, intrinsics=intrinsics, near=near, far=far)

    # -- geometry -----------------------------------------------------------------------

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) camera-to-world rotation; columns are the camera x, y, z axes."""
        return self.extrinsics[:3, :3]

    @property
    def position(self) -> np.ndarray:
        """(3,) optical centre in world coordinates, m."""
        return self.extrinsics[:3, 3]

    @property
    def forward(self) -> np.ndarray:
        """(3,) unit viewing direction (camera +z) in world coordinates."""
        return self.extrinsics[:3, 2]

    @property
    def world_to_camera(self) -> np.ndarray:
        """(4, 4) world-to-camera transform (inverse of ``extrinsics``)."""
        inv = np.eye(4)
        inv[:3, :3] = self.rotation.T
        inv[:3, 3] = -self.rotation.T @ self.position
        return inv

    def to_camera_frame(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) m -> camera-frame points (N, 3) float64 m."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return (pts - self.position) @ self.rotation

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points (N, 3) m to pixel coordinates.

        Returns:
            uv: (N, 2) float64 (u = column, v = row), pixels; meaningless where z <= 0.
            z: (N,) float64 z-depth, m.
        """
        cam = self.to_camera_frame(points)
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.intrinsics.fx * cam[:, 0] / z + self.intrinsics.cx
            v = self.intrinsics.fy * cam[:, 1] / z + self.intrinsics.cy
        return np.stack([u, v], axis=1), z


# --------------------------------------------------------------------------------------
# Rasteriser
# --------------------------------------------------------------------------------------


@ti.kernel
def _raster_kernel(
    tri: ti.types.ndarray(dtype=ti.f64, ndim=3),
    tri_id: ti.types.ndarray(dtype=ti.i32, ndim=1),
    zbuf: ti.types.ndarray(dtype=ti.i64, ndim=2),
    fx: ti.f64,
    fy: ti.f64,
    cx: ti.f64,
    cy: ti.f64,
    far: ti.f64,
    eps: ti.f64,
):
    """tri: (F, 3, 3) camera-frame vertices with z >= near (m); zbuf: (H, W) packed keys."""
    h = zbuf.shape[0]
    w = zbuf.shape[1]
    for f in range(tri.shape[0]):
        u0 = fx * tri[f, 0, 0] / tri[f, 0, 2] + cx
        v0 = fy * tri[f, 0, 1] / tri[f, 0, 2] + cy
        u1 = fx * tri[f, 1, 0] / tri[f, 1, 2] + cx
        v1 = fy * tri[f, 1, 1] / tri[f, 1, 2] + cy
        u2 = fx * tri[f, 2, 0] / tri[f, 2, 2] + cx
        v2 = fy * tri[f, 2, 1] / tri[f, 2, 2] + cy
        # 1/z is affine in screen space: interpolating it gives perspective-correct depth.
        iz0 = 1.0 / tri[f, 0, 2]
        iz1 = 1.0 / tri[f, 1, 2]
        iz2 = 1.0 / tri[f, 2, 2]
        area = (u1 - u0) * (v2 - v0) - (u2 - u0) * (v1 - v0)
        # Clamp in floating point first: near-plane vertices can project far off screen.
        umin = ti.max(ti.min(u0, u1, u2), -1.0)
        umax = ti.min(ti.max(u0, u1, u2), ti.cast(w, ti.f64))
        vmin = ti.max(ti.min(v0, v1, v2), -1.0)
        vmax = ti.min(ti.max(v0, v1, v2), ti.cast(h, ti.f64))
        x0 = ti.max(ti.cast(ti.ceil(umin), ti.i32), 0)
        x1 = ti.min(ti.cast(ti.floor(umax), ti.i32), w - 1)
        y0 = ti.max(ti.cast(ti.ceil(vmin), ti.i32), 0)
        y1 = ti.min(ti.cast(ti.floor(vmax), ti.i32), h - 1)
        if ti.abs(area) > 1e-14 and x0 <= x1 and y0 <= y1:
            inv_area = 1.0 / area
            tid = ti.cast(tri_id[f], ti.i64)
            for py in range(y0, y1 + 1):
                y = ti.cast(py, ti.f64)
                for px in range(x0, x1 + 1):
                    x = ti.cast(px, ti.f64)
                    b0 = ((u1 - x) * (v2 - y) - (u2 - x) * (v1 - y)) * inv_area
                    b1 = ((u2 - x) * (v0 - y) - (u0 - x) * (v2 - y)) * inv_area
                    b2 = ((u0 - x) * (v1 - y) - (u1 - x) * (v0 - y)) * inv_area
                    if b0 >= -eps and b1 >= -eps and b2 >= -eps:
                        z = 1.0 / (b0 * iz0 + b1 * iz1 + b2 * iz2)
                        if z > 0.0 and z <= far:
                            bits = ti.bit_cast(ti.cast(z, ti.f32), ti.i32)
                            key = (ti.cast(bits, ti.i64) << 32) | tid
                            ti.atomic_min(zbuf[py, px], key)


def _clip_near(tri: np.ndarray, ids: np.ndarray, near: float) -> tuple[np.ndarray, np.ndarray]:
    """Clip camera-frame triangles (F, 3, 3) against z = near; returns the pieces in front
    (F', 3, 3) and the triangle id of each piece (F',)."""
    inside = tri[:, :, 2] >= near
    count = inside.sum(axis=1)
    pieces, piece_ids = [tri[count == 3]], [ids[count == 3]]

    def cut(a, b):
        # Point on segment a->b where z == near (a and b straddle the plane).
        t = (near - a[:, 2]) / (b[:, 2] - a[:, 2])
        p = a + (b - a) * t[:, None]
        p[:, 2] = near
        return p

    rows = np.arange(3)
    one = count == 1
    if np.any(one):
        k = np.argmax(inside[one], axis=1)
        order = (k[:, None] + rows) % 3
        t = np.take_along_axis(tri[one], order[:, :, None], axis=1)
        a, b, c = t[:, 0], t[:, 1], t[:, 2]
        pieces.append(np.stack([a, cut(a, b), cut(a, c)], axis=1))
        piece_ids.append(ids[one])
    two = count == 2
    if np.any(two):
        k = np.argmin(inside[two], axis=1)
        order = (k[:, None] + 1 + rows) % 3
        t = np.take_along_axis(tri[two], order[:, :, None], axis=1)
        a, b, c = t[:, 0], t[:, 1], t[:, 2]  # c is the vertex behind the plane
        qb, qa = cut(b, c), cut(a, c)
        pieces.append(np.stack([a, b, qb], axis=1))
        pieces.append(np.stack([a, qb, qa], axis=1))
        piece_ids += [ids[two], ids[two]]
    return np.concatenate(pieces, axis=0), np.concatenate(piece_ids, axis=0)


def _check_mesh(vertices, triangles, triangle_labels) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    verts = np.asarray(vertices, dtype=np.float64)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {verts.shape}")
    if not np.all(np.isfinite(verts)):
        raise ValueError("vertices contain NaN or inf")
    tris = np.asarray(triangles)
    if tris.ndim != 2 or tris.shape[1] != 3 or (tris.size and tris.dtype.kind not in "iu"):
        raise ValueError(f"triangles must be an integer array of shape (F, 3), got {tris.shape}")
    tris = tris.astype(np.int64, copy=False)
    if tris.size and (tris.min() < 0 or tris.max() >= len(verts)):
        raise ValueError(f"triangle indices must be in [0, {len(verts)})")
    if len(tris) >= 2**31:
        raise ValueError("at most 2**31 - 1 triangles are supported")
    labels = np.asarray(triangle_labels)
    if labels.ndim == 0:
        labels = np.full(len(tris), int(labels), dtype=np.int32)
    if labels.shape != (len(tris),) or (labels.size and labels.dtype.kind not in "iu"):
        raise ValueError(
            f"triangle_labels must be ints of shape ({len(tris)},), got {labels.shape}"
        )
    labels = labels.astype(np.int32, copy=False)
    if np.any(labels == BACKGROUND_LABEL):
        raise ValueError(f"label {BACKGROUND_LABEL} is reserved for background")
    return verts, tris, labels


def merge_meshes(
    parts: Iterable[tuple[np.ndarray, np.ndarray, int]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate ``(vertices (V_i, 3) m, triangles (F_i, 3) int, label)`` parts into one
    mesh for :func:`render_depth`; returns vertices (V, 3) float64, triangles (F, 3) int64
    and per-triangle labels (F,) int32."""
    verts, tris, labels, offset = [], [], [], 0
    for v, t, label in parts:
        v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
        t = np.asarray(t, dtype=np.int64).reshape(-1, 3)
        verts.append(v)
        tris.append(t + offset)
        labels.append(np.full(len(t), int(label), dtype=np.int32))
        offset += len(v)
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int32)
    return np.concatenate(verts), np.concatenate(tris), np.concatenate(labels)


class LabelFilter(enum.Enum):
    """Which non-background pixels :meth:`RenderResult.point_cloud` keeps."""

    ALL = "all"  # every surface pixel
    GARMENTS = "garments"  # label >= 0
    FIXTURES = "fixtures"  # label <= FIXTURE_LABEL


LabelSelector = LabelFilter | Callable[[np.ndarray], np.ndarray] | Sequence[int] | int | None


def _label_mask(labels: np.ndarray, label_filter: LabelSelector) -> np.ndarray:
    surface = labels != BACKGROUND_LABEL
    if isinstance(label_filter, str):
        try:
            label_filter = LabelFilter(label_filter.lower())
        except ValueError:
            valid = ", ".join(f.value for f in LabelFilter)
            raise ValueError(f"unknown label_filter {label_filter!r}; valid: {valid}") from None
    if label_filter is None or label_filter is LabelFilter.ALL:
        return surface
    if label_filter is LabelFilter.GARMENTS:
        return labels >= 0
    if label_filter is LabelFilter.FIXTURES:
        return labels <= FIXTURE_LABEL
    if callable(label_filter):
        mask = np.asarray(label_filter(labels), dtype=bool)
        if mask.shape != labels.shape:
            raise ValueError("label_filter callable must return a mask shaped like labels")
        return mask & surface
    if isinstance(label_filter, (int, np.integer)):
        return labels == int(label_filter)
    return np.isin(labels, np.asarray(list(label_filter), dtype=np.int64)) & surface


@dataclasses.dataclass(frozen=True, eq=False)
class RenderResult:
    """One rendered view.

    Attributes:
        camera: the :class:`Camera` used.
        depth: (H, W) float32 z-depth, m; ``+inf`` where nothing was hit.
        labels: (H, W) int32 label of the visible triangle; BACKGROUND_LABEL (-1) if none.
        triangle_ids: (H, W) int32 index of the visible triangle in the input mesh; -1 if
            none (also -1 where depth noise dropped a pixel).
    """

    camera: Camera
    depth: np.ndarray
    labels: np.ndarray
    triangle_ids: np.ndarray

    def __post_init__(self):
        shape = self.camera.intrinsics.shape
        for name, dtype in (
            ("depth", np.float32),
            ("labels", np.int32),
            ("triangle_ids", np.int32),
        ):
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray) or arr.shape != shape or arr.dtype != dtype:
                raise ValueError(f"{name} must be a {np.dtype(dtype).name} array of shape {shape}")

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool, True where a surface was seen."""
        return np.isfinite(self.depth)

    def point_cloud(self, label_filter: LabelSelector = LabelFilter.ALL):
        """World points of the pixels whose label passes ``label_filter``.

        ``label_filter`` is a :class:`LabelFilter`, one label, a collection of labels, or a
        callable mapping the (H, W) label image to a bool mask. Background never passes.

        Returns:
            points: (N, 3) float64 world coordinates, m, in row-major pixel order.
            labels: (N,) int32 label of each point.
        """
        mask = _label_mask(self.labels, label_filter) & self.valid
        points, pixels = backproject(self.camera, self.depth, mask)
        return points, self.labels[pixels[:, 0], pixels[:, 1]]


def render_depth(
    camera: Camera,
    vertices: np.ndarray,
    triangles: np.ndarray,
    triangle_labels: np.ndarray | int,
    *,
    noise: "DepthNoise | None" = None,
) -> RenderResult:
    """Rasterise a triangle mesh into a z-depth and label image.

    Args:
        camera: the :class:`Camera`.
        vertices: (V, 3) world positions, m.
        triangles: (F, 3) vertex indices (any winding; no back-face culling).
        triangle_labels: (F,) int labels (garment id >= 0, fixtures <= -2), or one int for
            all triangles.
        noise: optional :class:`DepthNoise` applied after rendering.

    Triangles crossing the near plane are clipped; depth beyond ``camera.far`` is dropped.
    """
    verts, tris, labels = _check_mesh(vertices, triangles, triangle_labels)
    intr = camera.intrinsics
    zbuf = np.full(intr.shape, _EMPTY_KEY, dtype=np.int64)
    if len(tris):
        cam = camera.to_camera_frame(verts)
        tri = cam[tris]
        ids = np.arange(len(tris), dtype=np.int32)
        z = tri[:, :, 2]
        keep = (z.max(axis=1) >= camera.near) & (z.min(axis=1) <= camera.far)
        tri, ids = tri[keep], ids[keep]
        if np.any(tri[:, :, 2] < camera.near):
            tri, ids = _clip_near(tri, ids, camera.near)
        if len(tri):
            ensure_init()
            _raster_kernel(
                np.ascontiguousarray(tri),
                np.ascontiguousarray(ids),
                zbuf,
                intr.fx,
                intr.fy,
                intr.cx,
                intr.cy,
                camera.far,
                _EDGE_EPS,
            )
    empty = zbuf == _EMPTY_KEY
    depth = (zbuf >> 32).astype(np.uint32).view(np.float32)
    depth[empty] = BACKGROUND_DEPTH
    tri_ids = (zbuf & 0xFFFFFFFF).astype(np.int32)
    tri_ids[empty] = -1
    pix_labels = np.full(intr.shape, BACKGROUND_LABEL, dtype=np.int32)
    pix_labels[~empty] = labels[tri_ids[~empty]]
    result = RenderResult(camera, depth, pix_labels, tri_ids)
    return noise.apply(result) if noise is not None else result


def backproject(
    camera: Camera, depth: np.ndarray, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Lift a z-depth image to world points.

    Args:
        camera: the camera that produced ``depth``.
        depth: (H, W) z-depth, m; non-finite or <= 0 pixels are skipped.
        mask: optional (H, W) bool; only True pixels are lifted.

    Returns:
        points: (N, 3) float64 world coordinates, m, in row-major pixel order.
        pixels: (N, 2) int64 (row v, column u) of each point.
    """
    intr = camera.intrinsics
    depth = np.asarray(depth)
    if depth.shape != intr.shape:
        raise ValueError(f"depth must have shape {intr.shape}, got {depth.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != intr.shape:
            raise ValueError(f"mask must have shape {intr.shape}, got {mask.shape}")
        valid &= mask
    rows, cols = np.nonzero(valid)
    z = depth[rows, cols].astype(np.float64)
    cam = np.empty((len(z), 3), dtype=np.float64)
    cam[:, 0] = (cols - intr.cx) / intr.fx * z
    cam[:, 1] = (rows - intr.cy) / intr.fy * z
    cam[:, 2] = z
    points = cam @ camera.rotation.T + camera.position
    return points, np.stack([rows, cols], axis=1).astype(np.int64)


# --------------------------------------------------------------------------------------
# Depth noise
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DepthNoise:
    """Sensor noise model applied to a rendered view.

    Attributes:
        sigma_m: standard deviation of additive Gaussian depth noise, m (>= 0).
        dropout: probability that a surface pixel is lost (becomes background), in [0, 1).
        seed: seed of the numpy Generator used when :meth:`apply` gets no ``rng``.
    """

    sigma_m: float = 0.0
    dropout: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if not (math.isfinite(float(self.sigma_m)) and self.sigma_m >= 0):
            raise ValueError(f"sigma_m must be >= 0 m, got {self.sigma_m!r}")
        if not (0.0 <= float(self.dropout) < 1.0):
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise ValueError(f"seed must be an int, got {self.seed!r}")

    def apply(self, result: RenderResult, rng: np.random.Generator | None = None) -> RenderResult:
        """Return a noisy copy of ``result``. Draws for every pixel (surface or not) so the
        noise depends only on the seed and image size, not on what is visible."""
        rng = np.random.default_rng(self.seed) if rng is None else rng
        shape = result.depth.shape
        depth = result.depth.copy()
        labels = result.labels.copy()
        tri_ids = result.triangle_ids.copy()
        surface = np.isfinite(depth)
        if self.sigma_m > 0:
            jitter = rng.normal(0.0, self.sigma_m, size=shape).astype(np.float32)
            # Noise must not push a point behind the camera or before the near plane.
            depth[surface] = np.maximum(depth[surface] + jitter[surface], result.camera.near)
        if self.dropout > 0:
            lost = (rng.random(size=shape) < self.dropout) & surface
            depth[lost] = BACKGROUND_DEPTH
            labels[lost] = BACKGROUND_LABEL
            tri_ids[lost] = -1
        return RenderResult(result.camera, depth, labels, tri_ids)


__all__ = [
    "BACKGROUND_DEPTH",
    "BACKGROUND_LABEL",
    "DEFAULT_INTRINSICS",
    "FIXTURE_LABEL",
    "Camera",
    "CameraIntrinsics",
    "DepthNoise",
    "LabelFilter",
    "LabelSelector",
    "RenderResult",
    "backproject",
    "merge_meshes",
    "render_depth",
]
