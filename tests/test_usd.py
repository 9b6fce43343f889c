"""USD export: round trip, metadata, camera projection and compliance."""

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom

from taichi_garment import camera as C
from taichi_garment import usd


def _write(path, rng):
    fixture_v = rng.uniform(-1, 1, (8, 3))
    fixture_t = np.array([[0, 1, 2], [2, 3, 4], [5, 6, 7]])
    garment_t = np.array([[0, 1, 2], [1, 3, 2]])
    frames = [rng.normal(size=(4, 3)).astype(np.float32) for _ in range(2)]
    intr = C.CameraIntrinsics(640, 480, 500.0, 520.0, 300.0, 250.0)
    cam = C.Camera.from_position_pitch([-1.70, 0.0, 1.225], 10.0, 22.0, intrinsics=intr)
    w = usd.StageWriter(path, fps=30)
    paths = {
        "fixture": w.add_static_mesh("drum", fixture_v, fixture_t, (0.5, 0.5, 0.5)),
        "garment": w.add_garment("shirt_0", garment_t, (0.9, 0.1, 0.1)),
        "camera": w.add_camera("washer_cam", cam),
    }
    w.add_frame(0, {"shirt_0": frames[0]})
    w.set_points("shirt_0", frames[1], 1)
    assert w.save() == path
    return paths, fixture_v, frames, cam


@pytest.mark.parametrize("suffix", [".usd", ".usda"])
def test_round_trip(tmp_path, rng, suffix):
    path = tmp_path / f"scene{suffix}"
    paths, fixture_v, frames, _ = _write(path, rng)
    assert path.read_bytes().startswith(b"#usda" if suffix == ".usda" else b"PXR-USDC")
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temp file left

    stage = Usd.Stage.Open(str(path))
    assert stage.GetDefaultPrim().GetPath() == "/World"
    assert stage.GetDefaultPrim().IsA(UsdGeom.Xform)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 30
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, 1)
    for key in ("fixture", "garment", "camera"):
        assert stage.GetPrimAtPath(paths[key]).IsValid()

    got = usd.read_mesh_points(path, paths["fixture"])
    np.testing.assert_allclose(got, fixture_v, rtol=1e-6, atol=1e-7)
    for t, want in enumerate(frames):
        np.testing.assert_array_equal(usd.read_mesh_points(path, paths["garment"], t), want)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(paths["garment"]))
    assert mesh.GetPointsAttr().GetTimeSamples() == [0.0, 1.0]
    assert mesh.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.none
    extent = np.array(mesh.GetExtentAttr().Get(1))
    np.testing.assert_allclose(extent, [frames[1].min(0), frames[1].max(0)])
    color = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("displayColor")
    np.testing.assert_allclose(np.array(color.Get())[0], [0.9, 0.1, 0.1], rtol=1e-6)

    assert usd.check_compliance(path) == []


def test_camera_projection_matches(tmp_path, rng):
    path = tmp_path / "cam.usda"
    paths, _, _, cam = _write(path, rng)
    stage = Usd.Stage.Open(str(path))
    ucam = UsdGeom.Camera(stage.GetPrimAtPath(paths["camera"]))
    assert 1.0 < ucam.GetFocalLengthAttr().Get() < 300.0
    assert ucam.GetProjectionAttr().Get() == UsdGeom.Tokens.perspective
    np.testing.assert_allclose(ucam.GetClippingRangeAttr().Get(), [cam.near, cam.far], rtol=1e-6)

    frustum = ucam.GetCamera(Usd.TimeCode.Default()).frustum
    view_proj = frustum.ComputeViewMatrix() * frustum.ComputeProjectionMatrix()
    intr = cam.intrinsics
    targets = cam.position + 2.0 * cam.forward + rng.uniform(-0.4, 0.4, (20, 3))
    uv, _ = cam.project(targets)
    for p, want in zip(targets, uv):
        ndc = view_proj.Transform(Gf.Vec3d(*p.tolist()))
        u = (ndc[0] + 1) / 2 * intr.width - 0.5
        v = (1 - ndc[1]) / 2 * intr.height - 0.5
        np.testing.assert_allclose([u, v], want, atol=1e-3)


def test_time_range_override_and_context_manager(tmp_path):
    path = tmp_path / "ctx.usdc"
    with usd.StageWriter(path, fps=60) as w:
        w.add_garment("g", np.array([[0, 1, 2]]), rest_points=np.eye(3))
        for t in range(3):
            w.add_frame(t, {"g": np.eye(3) * (t + 1)})
        w.set_time_range(0, 10)
    stage = Usd.Stage.Open(str(path))
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, 10)
    np.testing.assert_array_equal(usd.read_mesh_points(path, "/World/Garments/g"), np.eye(3))
    np.testing.assert_array_equal(usd.read_mesh_points(path, "/World/Garments/g", 2), np.eye(3) * 3)
    assert usd.check_compliance(path) == []


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match=r"\.usda"):
        usd.StageWriter(tmp_path / "x.obj")
    with pytest.raises(ValueError, match="up_axis"):
        usd.StageWriter(tmp_path / "x.usd", up_axis="W")
    w = usd.StageWriter(tmp_path / "x.usd")
    w.add_garment("g", np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="already"):
        w.add_garment("g", np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="identifier"):
        w.add_static_mesh("bad name", np.eye(3), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="3 vertices"):
        w.set_points("g", np.zeros((4, 3)), 0)
    with pytest.raises(KeyError, match="no garment"):
        w.set_points("h", np.zeros((3, 3)), 0)
    with pytest.raises(ValueError, match="color"):
        w.add_static_mesh("f", np.eye(3), np.array([[0, 1, 2]]), (2.0, 0, 0))
    with pytest.raises(ValueError, match="indices"):
        w.add_static_mesh("f2", np.eye(3), np.array([[0, 1, 3]]))
    assert usd.check_compliance(tmp_path / "missing.usd") != []
    with pytest.raises(KeyError):
        w.save()
        usd.read_mesh_points(tmp_path / "x.usd", "/World/Garments/nope")


def test_visibility_points_and_gripper_path_round_trip(tmp_path, rng):
    path = tmp_path / "obs.usda"
    w = usd.StageWriter(path, fps=60)
    w.add_garment("g", np.array([[0, 1, 2]]))
    w.set_visible("g", False, 0)
    w.set_visible("g", True, 5)
    w.set_points("g", np.eye(3), 5)
    pts = rng.uniform(-1, 1, (50, 3)).astype(np.float32)
    ids = rng.integers(0, 3, 50)
    scores = rng.uniform(0, 1, 50).astype(np.float32)
    cloud = w.add_points("cloud", pts, garment_ids=ids, scores=scores, colors=np.full((50, 3), 0.5))
    bare = w.add_points("bare", pts)
    handle = np.array([[0.0, 0, 0.5], [0.1, 0, 0.5], [0.1, 0, 0.9]])
    grip = w.add_path("gripper", handle, [0, 4, 8], active=[True, True, False])
    w.save()
    assert usd.check_compliance(path) == []

    stage = Usd.Stage.Open(str(path))
    vis = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Garments/g")).GetVisibilityAttr()
    assert vis.Get(0) == UsdGeom.Tokens.invisible and vis.Get(7) == UsdGeom.Tokens.inherited
    assert cloud == "/World/Observations/cloud"
    prim = UsdGeom.Points(stage.GetPrimAtPath(cloud))
    np.testing.assert_array_equal(np.asarray(prim.GetPointsAttr().Get()), pts)
    pv = UsdGeom.PrimvarsAPI(prim)
    gid, aff = pv.GetPrimvar("garment_id"), pv.GetPrimvar("affordance")
    assert gid.GetInterpolation() == UsdGeom.Tokens.vertex
    np.testing.assert_array_equal(np.asarray(gid.Get()), ids)
    np.testing.assert_array_equal(np.asarray(aff.Get()), scores)
    extent = np.asarray(prim.GetExtentAttr().Get())
    assert np.all(extent[0] <= pts.min(0)) and np.all(extent[1] >= pts.max(0))
    assert not UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(bare)).GetPrimvar("affordance")

    xf = UsdGeom.Xformable(stage.GetPrimAtPath(f"{grip}/handle"))
    for t, want in zip(
        [0, 4, 8, 2], [handle[0], handle[1], handle[2], (handle[0] + handle[1]) / 2]
    ):
        got = xf.ComputeLocalToWorldTransform(Usd.TimeCode(t)).ExtractTranslation()
        np.testing.assert_allclose(list(got), want, atol=1e-9)
    marker = UsdGeom.Sphere(stage.GetPrimAtPath(f"{grip}/handle/marker")).GetVisibilityAttr()
    assert marker.Get(4) == UsdGeom.Tokens.inherited and marker.Get(8) == UsdGeom.Tokens.invisible
    curve = UsdGeom.BasisCurves(stage.GetPrimAtPath(f"{grip}/path"))
    assert curve.GetTypeAttr().Get() == UsdGeom.Tokens.linear
    np.testing.assert_allclose(np.asarray(curve.GetPointsAttr().Get()), handle, rtol=1e-6)
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, 8)


def test_points_and_path_reject_bad_input(tmp_path):
    w = usd.StageWriter(tmp_path / "x.usd")
    pts = np.zeros((4, 3))
    with pytest.raises(ValueError, match="garment_ids"):
        w.add_points("a", pts, garment_ids=np.zeros(3, int))
    with pytest.raises(ValueError, match="scores"):
        w.add_points("b", pts, scores=[0.1, np.nan, 0.2, 0.3])
    with pytest.raises(ValueError, match="NaN"):
        w.add_points("c", [[0, 0, np.nan]])
    with pytest.raises(ValueError, match="one time code per position"):
        w.add_path("p", pts, [0, 1])
    with pytest.raises(ValueError, match="increase"):
        w.add_path("q", pts, [0, 1, 1, 2])
    with pytest.raises(KeyError, match="no garment"):
        w.set_visible("nope", True, 0)
