"""USD export of simulated scenes: static fixtures, time-sampled garments and cameras.

Stages are written with a ``/World`` Xform default prim, ``upAxis = Z`` and
``metersPerUnit = 1`` by default, so positions in metres go in unchanged. Prims live
under ``/World/Fixtures/<name>``, ``/World/Garments/<name>``, ``/World/Cameras/<name>``,
``/World/Observations/<name>`` (point clouds, with per-point ``garment_id`` and
``affordance`` primvars) and ``/World/Grippers/<name>`` (a moving handle and its path).
Time codes are frame numbers: time code ``t`` is ``t / fps`` seconds.

A ``.usda`` path writes text; ``.usd`` and ``.usdc`` write the binary crate format. The
file appears atomically: the stage is exported to a temporary file in the same directory
and moved over ``path`` with ``os.replace`` (:func:`taichi_garment.atomic.atomic_path`).
"""

from __future__ import annotations

import enum
import math
import os
import pathlib
from collections.abc import Mapping, Sequence

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdUtils, Vt

from taichi_garment.atomic import atomic_path
from taichi_garment.camera import Camera

_FORMATS = {".usd": "usdc", ".usdc": "usdc", ".usda": "usda"}
# OpenCV camera axes (x right, y down, z forward) -> USD camera axes (x right, y up,
# looking down -z): flip y and z.
_CV_TO_USD = np.diag([1.0, -1.0, -1.0, 1.0])


class UpAxis(enum.Enum):
    """Stage up axis."""

    Y = "Y"
    Z = "Z"


def _color(value, name: str) -> Gf.Vec3f:
    rgb = np.asarray(value, dtype=np.float64)
    if rgb.shape != (3,) or not np.all(np.isfinite(rgb)) or rgb.min() < 0 or rgb.max() > 1:
        raise ValueError(f"{name} must be 3 floats in [0, 1] (linear RGB), got {value!r}")
    return Gf.Vec3f(*rgb.tolist())


def _points(value, name: str, count: int | None = None) -> np.ndarray:
    pts = np.ascontiguousarray(value, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{name} must have shape (V, 3), got {pts.shape}")
    if count is not None and len(pts) != count:
        raise ValueError(f"{name} must have {count} vertices, got {len(pts)}")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{name} contain NaN or inf")
    return pts


def _triangles(value, num_vertices: int | None, name: str) -> np.ndarray:
    tris = np.asarray(value)
    if tris.ndim != 2 or tris.shape[1] != 3 or tris.dtype.kind not in "iu" or len(tris) == 0:
        raise ValueError(f"{name} must be a non-empty int array of shape (F, 3), got {tris.shape}")
    if tris.min() < 0 or (num_vertices is not None and tris.max() >= num_vertices):
        raise ValueError(f"{name} indices must be in [0, {num_vertices})")
    return np.ascontiguousarray(tris, dtype=np.int32)


def _extent(pts: np.ndarray) -> Vt.Vec3fArray:
    return Vt.Vec3fArray([Gf.Vec3f(*pts.min(axis=0).tolist()), Gf.Vec3f(*pts.max(axis=0).tolist())])


def _time(value) -> float:
    t = float(value)
    if not math.isfinite(t):
        raise ValueError(f"time code must be finite, got {value!r}")
    return t


class StageWriter:
    """Builds a USD stage in memory and writes it with :meth:`save`.

    Args:
        path: output file, ending in ``.usd``/``.usdc`` (binary) or ``.usda`` (text).
        fps: frames per second; also the time codes per second.
        up_axis: "Z" (default) or "Y" (or an :class:`UpAxis`).
        meters_per_unit: stage linear unit, m per unit (1.0: positions are metres).

    Usable as a context manager: the stage is saved on a clean exit.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        fps: float = 60.0,
        up_axis: str | UpAxis = UpAxis.Z,
        meters_per_unit: float = 1.0,
    ):
        self.path = pathlib.Path(path)
        ext = self.path.suffix.lower()
        if ext not in _FORMATS:
            raise ValueError(f"USD path must end in .usd, .usdc or .usda, got {self.path.name!r}")
        if not (math.isfinite(float(fps)) and fps > 0):
            raise ValueError(f"fps must be > 0, got {fps!r}")
        try:
            axis = up_axis if isinstance(up_axis, UpAxis) else UpAxis(str(up_axis).upper())
        except ValueError:
            raise ValueError(f"up_axis must be 'Y' or 'Z', got {up_axis!r}") from None
        if not (math.isfinite(float(meters_per_unit)) and meters_per_unit > 0):
            raise ValueError(f"meters_per_unit must be > 0, got {meters_per_unit!r}")
        self.fps = float(fps)
        self._format = _FORMATS[ext]
        self._stage = Usd.Stage.CreateInMemory()
        stage = self._stage
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if axis is UpAxis.Z else UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, float(meters_per_unit))
        stage.SetTimeCodesPerSecond(self.fps)
        stage.SetFramesPerSecond(self.fps)
        world = UsdGeom.Xform.Define(stage, "/World")
        stage.SetDefaultPrim(world.GetPrim())
        self._garments: dict[str, tuple[UsdGeom.Mesh, int]] = {}
        self._names: set[str] = set()
        self._times: list[float] = []
        self._range: tuple[float, float] | None = None

    @property
    def stage(self) -> Usd.Stage:
        """The in-memory ``Usd.Stage`` (for authoring anything not covered here)."""
        return self._stage

    # -- prims --------------------------------------------------------------------------

    def _prim_path(self, group: str, name: str) -> str:
        if not isinstance(name, str) or not Sdf.Path.IsValidIdentifier(name):
            raise ValueError(
                f"name must be a valid USD identifier (letters, digits, _), got {name!r}"
            )
        if name in self._names:
            raise ValueError(f"a prim named {name!r} was already added")
        self._names.add(name)
        if not self._stage.GetPrimAtPath(f"/World/{group}"):
            UsdGeom.Scope.Define(self._stage, f"/World/{group}")
        return f"/World/{group}/{name}"

    def _define_mesh(self, path: str, tris: np.ndarray, color) -> UsdGeom.Mesh:
        mesh = UsdGeom.Mesh.Define(self._stage, path)
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(tris), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(tris.reshape(-1)))
        # Triangles straight from the simulator: no subdivision surface, no back faces.
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateDoubleSidedAttr(True)
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(
            Vt.Vec3fArray([_color(color, "color")])
        )
        return mesh

    def add_static_mesh(
        self,
        name: str,
        vertices: np.ndarray,
        triangles: np.ndarray,
        color: Sequence[float] = (0.6, 0.6, 0.6),
    ) -> str:
        """Add a fixture mesh that does not move.

        Args:
            name: prim name (USD identifier); the prim is ``/World/Fixtures/<name>``.
            vertices: (V, 3) positions, stage units (m by default).
            triangles: (F, 3) int vertex indices.
            color: display colour, linear RGB in [0, 1].

        Returns:
            The prim path.
        """
        pts = _points(vertices, "vertices")
        tris = _triangles(triangles, len(pts), "triangles")
        path = self._prim_path("Fixtures", name)
        mesh = self._define_mesh(path, tris, color)
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts))
        mesh.CreateExtentAttr(_extent(pts))
        return path

    add_fixture = add_static_mesh

    def add_garment(
        self,
        name: str,
        triangles: np.ndarray,
        color: Sequence[float] = (0.8, 0.3, 0.2),
        *,
        num_vertices: int | None = None,
        rest_points: np.ndarray | None = None,
    ) -> str:
        """Add a garment mesh whose points are time-sampled by :meth:`set_points`.

        Args:
            name: prim name (USD identifier); the prim is ``/World/Garments/<name>``.
            triangles: (F, 3) int vertex indices.
            color: display colour, linear RGB in [0, 1].
            num_vertices: V; default ``len(rest_points)`` or ``triangles.max() + 1``.
            rest_points: optional (V, 3) positions written as the untimed default value.

        Returns:
            The prim path.
        """
        if rest_points is not None:
            rest = _points(rest_points, "rest_points", num_vertices)
            num_vertices = len(rest)
        tris = _triangles(triangles, num_vertices, "triangles")
        count = int(tris.max()) + 1 if num_vertices is None else int(num_vertices)
        path = self._prim_path("Garments", name)
        mesh = self._define_mesh(path, tris, color)
        points_attr, extent_attr = mesh.CreatePointsAttr(), mesh.CreateExtentAttr()
        if rest_points is not None:
            points_attr.Set(Vt.Vec3fArray.FromNumpy(rest))
            extent_attr.Set(_extent(rest))
        self._garments[name] = (mesh, count)
        return path

    def set_points(self, name: str, points: np.ndarray, time_code: float) -> None:
        """Write one time sample of garment ``name``: points (V, 3), stage units, and the
        matching extent."""
        if name not in self._garments:
            raise KeyError(f"no garment named {name!r}; add it with add_garment first")
        mesh, count = self._garments[name]
        pts = _points(points, f"points of {name!r}", count)
        t = _time(time_code)
        mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(pts), Usd.TimeCode(t))
        mesh.GetExtentAttr().Set(_extent(pts), Usd.TimeCode(t))
        self._times.append(t)

    def add_frame(self, time_code: float, points_by_garment: Mapping[str, np.ndarray]) -> None:
        """Write one time sample for several garments: ``{name: points (V, 3)}``."""
        for name, points in points_by_garment.items():
            self.set_points(name, points, time_code)

    def set_visible(self, name: str, visible: bool, time_code: float) -> None:
        """Time-sample garment ``name``'s visibility (``inherited`` or ``invisible``): a
        garment not yet in the simulation is hidden, not shown where it is parked."""
        if name not in self._garments:
            raise KeyError(f"no garment named {name!r}; add it with add_garment first")
        mesh, _ = self._garments[name]
        token = UsdGeom.Tokens.inherited if visible else UsdGeom.Tokens.invisible
        t = _time(time_code)
        mesh.GetVisibilityAttr().Set(token, Usd.TimeCode(t))
        self._times.append(t)

    def add_points(
        self,
        name: str,
        points: np.ndarray,
        *,
        garment_ids: np.ndarray | None = None,
        scores: np.ndarray | None = None,
        colors: np.ndarray | None = None,
        width: float = 0.006,
    ) -> str:
        """Add a point cloud (what a camera saw) as a ``UsdGeom.Points`` prim.

        Args:
            name: prim name; the prim is ``/World/Observations/<name>``.
            points: (N, 3) positions, stage units.
            garment_ids: optional (N,) int per-point garment index: primvar ``garment_id``
                (int, vertex interpolation).
            scores: optional (N,) float per-point score, e.g. a model's affordance in
                [0, 1]: primvar ``affordance`` (float, vertex interpolation).
            colors: optional (N, 3) per-point display colours, linear RGB in [0, 1].
            width: point diameter, stage units (> 0).

        Returns:
            The prim path.
        """
        pts = _points(points, "points")
        n = len(pts)
        if not (math.isfinite(float(width)) and width > 0):
            raise ValueError(f"width must be > 0, got {width!r}")
        path = self._prim_path("Observations", name)
        prim = UsdGeom.Points.Define(self._stage, path)
        prim.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts))
        prim.CreateWidthsAttr(Vt.FloatArray([float(width)]))
        prim.SetWidthsInterpolation(UsdGeom.Tokens.constant)
        lo = pts.min(axis=0) - width / 2 if n else np.zeros(3, np.float32)
        hi = pts.max(axis=0) + width / 2 if n else np.zeros(3, np.float32)
        prim.CreateExtentAttr(_extent(np.stack([lo, hi])))
        primvars = UsdGeom.PrimvarsAPI(prim)
        if garment_ids is not None:
            ids = np.asarray(garment_ids)
            if ids.shape != (n,) or ids.dtype.kind not in "iu":
                raise ValueError(f"garment_ids must be ({n},) ints, got {ids.shape} {ids.dtype}")
            primvars.CreatePrimvar(
                "garment_id", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.vertex
            ).Set(Vt.IntArray.FromNumpy(np.ascontiguousarray(ids, dtype=np.int32)))
        if scores is not None:
            sc = np.asarray(scores, dtype=np.float32)
            if sc.shape != (n,) or not np.all(np.isfinite(sc)):
                raise ValueError(f"scores must be ({n},) finite floats, got shape {sc.shape}")
            primvars.CreatePrimvar(
                "affordance", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex
            ).Set(Vt.FloatArray.FromNumpy(np.ascontiguousarray(sc)))
        if colors is not None:
            rgb = np.asarray(colors, dtype=np.float32)
            ok = rgb.shape == (n, 3) and np.all(np.isfinite(rgb))
            if not ok or (n and (rgb.min() < 0 or rgb.max() > 1)):
                raise ValueError(f"colors must be ({n}, 3) floats in [0, 1]")
            prim.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(
                Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(rgb))
            )
        return path

    def add_path(
        self,
        name: str,
        positions: np.ndarray,
        time_codes: Sequence[float],
        *,
        active: Sequence[bool] | None = None,
        radius: float = 0.015,
        color: Sequence[float] = (0.1, 0.1, 0.1),
    ) -> str:
        """Add a moving handle (a gripper) under ``/World/Grippers/<name>``: ``handle``,
        an Xform whose translation is time-sampled at ``time_codes`` from ``positions``
        (T, 3) stage units, with a sphere of ``radius`` as its ``marker``; and ``path``,
        the whole path as a linear ``BasisCurves`` (not moving). ``active`` (T,)
        optionally hides the marker while the handle holds nothing.

        Returns:
            The group's prim path.
        """
        pos = _points(positions, "positions")
        times = [_time(t) for t in time_codes]
        if len(times) != len(pos) or len(pos) < 1:
            raise ValueError(f"need one time code per position, got {len(times)} for {len(pos)}")
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError("time codes must increase")
        if not (math.isfinite(float(radius)) and radius > 0):
            raise ValueError(f"radius must be > 0, got {radius!r}")
        path = self._prim_path("Grippers", name)
        UsdGeom.Xform.Define(self._stage, path)
        op = UsdGeom.Xform.Define(self._stage, f"{path}/handle").AddTranslateOp()
        for p, t in zip(pos.astype(np.float64), times):
            op.Set(Gf.Vec3d(*p.tolist()), Usd.TimeCode(t))
        sphere = UsdGeom.Sphere.Define(self._stage, f"{path}/handle/marker")
        sphere.CreateRadiusAttr(float(radius))
        sphere.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(-radius), Gf.Vec3f(radius)]))
        sphere.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(
            Vt.Vec3fArray([_color(color, "color")])
        )
        if active is not None:
            flags = [bool(a) for a in active]
            if len(flags) != len(times):
                raise ValueError("active must have one flag per position")
            vis = sphere.CreateVisibilityAttr()
            for flag, t in zip(flags, times):
                vis.Set(UsdGeom.Tokens.inherited if flag else UsdGeom.Tokens.invisible,
                        Usd.TimeCode(t))  # fmt: skip
        curve = UsdGeom.BasisCurves.Define(self._stage, f"{path}/path")
        curve.CreateTypeAttr(UsdGeom.Tokens.linear)
        curve.CreateCurveVertexCountsAttr(Vt.IntArray([len(pos)]))
        curve.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pos))
        curve.CreateWidthsAttr(Vt.FloatArray([float(radius) / 3]))
        curve.SetWidthsInterpolation(UsdGeom.Tokens.constant)
        curve.CreateExtentAttr(_extent(pos))
        curve.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(
            Vt.Vec3fArray([_color(color, "color")])
        )
        self._times.extend(times)
        return path

    def add_camera(self, name: str, camera: Camera, *, focal_length: float = 24.0) -> str:
        """Add a ``UsdGeom.Camera`` matching a :class:`taichi_garment.camera.Camera`.

        USD derives the projection from focal length / aperture ratios, so
        ``focal_length`` (in USD lens units, read as mm by most tools) only sets the scale
        of the apertures: ``horizontalAperture = width * focal_length / fx``. The principal
        point becomes an aperture offset; the OpenCV pose is turned into USD's -z-forward,
        +y-up camera frame. Clipping range is (near, far).

        Returns:
            The prim path ``/World/Cameras/<name>``.
        """
        if not isinstance(camera, Camera):
            raise TypeError("camera must be a taichi_garment.camera.Camera")
        if not (math.isfinite(float(focal_length)) and focal_length > 0):
            raise ValueError(f"focal_length must be > 0, got {focal_length!r}")
        path = self._prim_path("Cameras", name)
        intr = camera.intrinsics
        f = float(focal_length)
        pitch_x, pitch_y = f / intr.fx, f / intr.fy  # aperture units per pixel
        cam = UsdGeom.Camera.Define(self._stage, path)
        cam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
        cam.CreateFocalLengthAttr(f)
        cam.CreateHorizontalApertureAttr(intr.width * pitch_x)
        cam.CreateVerticalApertureAttr(intr.height * pitch_y)
        # Offsets move the film window: principal point right of centre -> window left;
        # below centre (image y down) -> window up. Centre of pixel space is (W/2 - 0.5).
        cam.CreateHorizontalApertureOffsetAttr((intr.width / 2 - 0.5 - intr.cx) * pitch_x)
        cam.CreateVerticalApertureOffsetAttr((intr.cy + 0.5 - intr.height / 2) * pitch_y)
        cam.CreateClippingRangeAttr(Gf.Vec2f(camera.near, camera.far))
        pose = np.asarray(camera.extrinsics) @ _CV_TO_USD
        # Gf matrices act on row vectors: store the transpose of the column-vector pose.
        cam.AddTransformOp().Set(Gf.Matrix4d(pose.T.tolist()))
        return path

    # -- output -------------------------------------------------------------------------

    def set_time_range(self, start: float, end: float) -> None:
        """Override the stage start/end time codes (default: the authored sample range)."""
        s, e = _time(start), _time(end)
        if e < s:
            raise ValueError(f"end time code {e} is before start {s}")
        self._range = (s, e)

    def save(self) -> pathlib.Path:
        """Write the stage to ``path`` atomically and return the path."""
        if self._range is not None:
            start, end = self._range
        elif self._times:
            start, end = min(self._times), max(self._times)
        else:
            start = end = 0.0
        self._stage.SetStartTimeCode(start)
        self._stage.SetEndTimeCode(end)
        with atomic_path(self.path, keep_suffix=True) as tmp:
            ok = self._stage.GetRootLayer().Export(str(tmp), "", {"format": self._format})
            if not ok:
                raise OSError(f"USD export to {tmp} failed")
        return self.path

    def __enter__(self) -> StageWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.save()


def check_compliance(path: str | os.PathLike, *, include_warnings: bool = False) -> list[str]:
    """Validate a USD file; return one message per problem (empty list: compliant).

    Uses ``pxr.UsdUtils.ComplianceChecker`` where it exists (usd-core < 26) and the
    ``UsdValidation`` framework that replaced it otherwise, with every registered
    validator. Errors always count; warnings only with ``include_warnings``.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        return [f"no such file: {path}"]
    checker_cls = getattr(UsdUtils, "ComplianceChecker", None)
    if checker_cls is not None:
        checker = checker_cls()
        checker.CheckCompliance(path)
        problems = list(checker.GetErrors()) + list(checker.GetFailedChecks())
        if include_warnings:
            problems += list(checker.GetWarnings())
        return [str(p) for p in problems]

    from pxr import UsdValidation

    try:
        stage = Usd.Stage.Open(path)
    except Exception as exc:  # pxr raises Tf.ErrorException with the reason
        reason = " ".join(line.strip() for line in str(exc).splitlines() if line.strip())
        return [f"cannot open {path}: {reason}"]
    if stage is None:
        return [f"cannot open {path}"]
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    context = UsdValidation.ValidationContext(validators)
    kinds = {UsdValidation.ValidationErrorType.Error}
    if include_warnings:
        kinds.add(UsdValidation.ValidationErrorType.Warn)
    return [e.GetErrorAsString() for e in context.Validate(stage) if e.GetType() in kinds]


def read_mesh_points(
    path: str | os.PathLike, prim_path: str, time: float | None = None
) -> np.ndarray:
    """Points (V, 3) float32 of the mesh at ``prim_path`` in a USD file, at time code
    ``time`` (None: the untimed default value, falling back to the earliest sample)."""
    stage = Usd.Stage.Open(os.fspath(path))
    if stage is None:
        raise OSError(f"cannot open USD file {path}")
    prim = stage.GetPrimAtPath(prim_path)
    if not prim or not prim.IsA(UsdGeom.Mesh):
        raise KeyError(f"no mesh prim at {prim_path!r} in {path}")
    attr = UsdGeom.Mesh(prim).GetPointsAttr()
    value = attr.Get(Usd.TimeCode.Default() if time is None else Usd.TimeCode(_time(time)))
    if value is None and time is None:
        value = attr.Get(Usd.TimeCode.EarliestTime())
    if value is None:
        raise KeyError(f"mesh {prim_path!r} has no points at time {time}")
    return np.asarray(value, dtype=np.float32).reshape(-1, 3)


__all__ = ["StageWriter", "UpAxis", "check_compliance", "read_mesh_points"]
