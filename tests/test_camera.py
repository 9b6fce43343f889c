"""Depth camera: rasteriser geometry, labels/occlusion, noise, FPS and observations."""

import math

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from taichi_garment import camera as C
from taichi_garment import pointcloud as PC
from taichi_garment import viz


def grid_plane(half: float, n: int, z: float = 0.0):
    """Square (2 half) x (2 half) m plane at height z: ((n*n, 3) vertices, triangles)."""
    xs = np.linspace(-half, half, n)
    x, y = np.meshgrid(xs, xs)
    verts = np.stack([x.ravel(), y.ravel(), np.full(n * n, z)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:]
    d = d.ravel()
    tris = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return verts, tris


def box_mesh(size: float):
    """Axis-aligned cube of edge ``size`` m centred at the origin: (8, 3), (12, 3)."""
    h = size / 2
    verts = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = [t for q in quads for t in ((q[0], q[1], q[2]), (q[0], q[2], q[3]))]
    return verts, np.array(tris)


def rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def ray_dirs(cam: C.Camera) -> np.ndarray:
    """(H, W, 3) world direction of each pixel ray, scaled so its camera z is 1."""
    intr = cam.intrinsics
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float64)
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
    return d @ cam.rotation.T


# -- camera model ------------------------------------------------------------------------


def test_look_at_conventions():
    intr = C.CameraIntrinsics.from_fov(101, 81, 50.0)
    cam = C.Camera.look_at([1.0, 2.0, 3.0], [1.0, 5.0, 3.0], intrinsics=intr)
    np.testing.assert_allclose(cam.forward, [0, 1, 0], atol=1e-12)
    uv, z = cam.project(np.array([[1.0, 5.0, 3.0], [1.0, 5.0, 3.5], [0.5, 5.0, 3.0]]))
    np.testing.assert_allclose(uv[0], [intr.cx, intr.cy], atol=1e-9)
    np.testing.assert_allclose(z, 3.0)
    assert uv[1, 1] < intr.cy  # world up is image up (smaller row)
    assert uv[2, 0] < intr.cx  # looking along +y with z up, -x is on the left
    np.testing.assert_allclose(cam.world_to_camera @ cam.extrinsics, np.eye(4), atol=1e-12)
    assert math.isclose(intr.fov_y_deg, 50.0)


def test_position_pitch_matches_paper_washer_camera():
    cam = C.Camera.from_position_pitch([-1.70, 0.0, 1.225], 0.0, 22.0)
    a = math.radians(22.0)
    np.testing.assert_allclose(cam.forward, [math.cos(a), 0, -math.sin(a)], atol=1e-12)
    np.testing.assert_allclose(cam.position, [-1.70, 0.0, 1.225])
    top = C.Camera.from_position_pitch([0, 0, 2], 0.0, 90.0)
    np.testing.assert_allclose(top.forward, [0, 0, -1], atol=1e-12)
    uv, _ = top.project(np.array([[0.3, 0.0, 0.0]]))
    assert uv[0, 1] < top.intrinsics.cy  # +x (the yaw direction) is at the image top


def test_bad_input_raises():
    with pytest.raises(ValueError, match="parallel"):
        C.Camera.look_at([0, 0, 1], [0, 0, 0], up=(0, 0, 1))
    with pytest.raises(ValueError, match="fov_y_deg"):
        C.CameraIntrinsics.from_fov(64, 64, 190.0)
    with pytest.raises(ValueError, match="width"):
        C.CameraIntrinsics(0, 10, 1.0, 1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="orthonormal"):
        C.Camera(C.DEFAULT_INTRINSICS, np.diag([2.0, 1.0, 1.0, 1.0]))
    cam = C.Camera.look_at([0, 0, 1], [0, 0, 0], up=(0, 1, 0))
    verts, tris = box_mesh(0.1)
    with pytest.raises(ValueError, match="triangle indices"):
        C.render_depth(cam, verts, tris + 10, 0)
    with pytest.raises(ValueError, match="triangle_labels"):
        C.render_depth(cam, verts, tris, np.zeros(3, int))
    with pytest.raises(ValueError, match="NaN"):
        C.render_depth(cam, np.full((8, 3), np.nan), tris, 0)
    with pytest.raises(ValueError, match="reserved"):
        C.render_depth(cam, verts, tris, C.BACKGROUND_LABEL)
    with pytest.raises(ValueError, match="dropout"):
        C.DepthNoise(dropout=1.5)


# -- rasteriser --------------------------------------------------------------------------


def test_plane_depth_and_backprojection(ti_cpu):
    """A tilted view of a plane made of 2 huge triangles that reach behind the camera:
    exercises near-plane clipping and perspective-correct depth."""
    intr = C.CameraIntrinsics.from_fov(160, 120, 60.0)
    eye = np.array([0.3, -2.0, 1.5])
    cam = C.Camera.look_at(eye, [0.0, 0.5, 0.0], intrinsics=intr)
    verts, tris = grid_plane(10.0, 2)
    res = C.render_depth(cam, verts, tris, 3)

    w = ray_dirs(cam)
    with np.errstate(divide="ignore"):
        t = np.where(w[..., 2] < 0, -eye[2] / w[..., 2], np.inf)
    hit = eye + w * t[..., None]
    inside = np.isfinite(t) & (np.abs(hit[..., 0]) < 9.9) & (np.abs(hit[..., 1]) < 9.9)
    outside = ~np.isfinite(t) | (np.abs(hit[..., 0]) > 10.1) | (np.abs(hit[..., 1]) > 10.1)
    assert inside.sum() > 0.5 * inside.size
    assert np.all(np.isfinite(res.depth[inside]))
    assert np.all(np.isinf(res.depth[outside]))
    np.testing.assert_allclose(res.depth[inside], t[inside], atol=1e-3, rtol=0)
    assert np.all(res.labels[inside] == 3) and np.all(res.labels[outside] == C.BACKGROUND_LABEL)

    points, pixels = C.backproject(cam, res.depth)
    assert len(points) == np.isfinite(res.depth).sum()
    assert np.max(np.abs(points[:, 2])) < 1e-3
    near = res.depth[pixels[:, 0], pixels[:, 1]] < 5.0
    assert np.max(np.abs(points[near, 2])) < 2e-4


def test_fronto_parallel_plane_depth(ti_cpu):
    intr = C.CameraIntrinsics.from_fov(64, 48, 70.0)
    cam = C.Camera.look_at([0, 0, 1.25], [0, 0, 0], up=(0, 1, 0), intrinsics=intr)
    verts, tris = grid_plane(3.0, 31)
    res = C.render_depth(cam, verts, tris, 0)
    assert np.all(res.valid)
    assert np.max(np.abs(res.depth - 1.25)) < 1e-6
    pts, labels = res.point_cloud()
    assert pts.shape == (64 * 48, 3) and np.all(labels == 0)
    assert np.max(np.abs(pts[:, 2])) < 1e-6


def test_box_face_depth_and_silhouette(ti_cpu):
    size, dist = 0.4, 1.6
    rot = rot_z(30.0)
    centre = np.array([0.2, -0.1, 0.8])
    verts, tris = box_mesh(size)
    world = verts @ rot.T + centre
    intr = C.CameraIntrinsics.from_fov(101, 101, 40.0)
    eye = centre + rot @ np.array([-(size / 2 + dist), 0.0, 0.0])
    cam = C.Camera.look_at(eye, centre, intrinsics=intr)
    res = C.render_depth(cam, world, tris, 5)

    assert abs(res.depth[50, 50] - dist) < 1e-4  # principal point is pixel (50, 50)
    uv, _ = cam.project(world)
    hull = ConvexHull(uv)  # the silhouette of a convex box is its projected hull
    v, u = np.mgrid[0:101, 0:101]
    centres = np.stack([u.ravel(), v.ravel()], 1).astype(float)
    signed = (centres @ hull.equations[:, :2].T + hull.equations[:, 2]).max(axis=1)
    strictly_in = (signed < -1e-6).reshape(101, 101)
    strictly_out = (signed > 1e-6).reshape(101, 101)
    assert strictly_in.sum() > 500
    assert np.all(res.valid[strictly_in]) and np.all(res.labels[strictly_in] == 5)
    assert not np.any(res.valid[strictly_out])


def test_occlusion_labels(ti_cpu):
    intr = C.CameraIntrinsics.from_fov(80, 60, 60.0)
    cam = C.Camera.look_at([0, 0, 2.0], [0, 0, 0], up=(0, 1, 0), intrinsics=intr)
    gv, gt = grid_plane(2.0, 11, z=0.0)
    # A fixture triangle 1 m from the camera covering the image centre.
    fv = np.array([[-0.2, -0.2, 1.0], [0.3, -0.2, 1.0], [0.0, 0.3, 1.0]])
    ft = np.array([[0, 1, 2]])
    for parts in (
        [(gv, gt, 0), (fv, ft, C.FIXTURE_LABEL)],
        [(fv, ft, C.FIXTURE_LABEL), (gv, gt, 0)],
    ):
        verts, tris, labels = C.merge_meshes(parts)
        res = C.render_depth(cam, verts, tris, labels)
        assert res.labels[30, 40] == C.FIXTURE_LABEL
        assert abs(res.depth[30, 40] - 1.0) < 1e-6
        assert res.labels[2, 2] == 0 and abs(res.depth[2, 2] - 2.0) < 1e-6
        fixture = res.labels == C.FIXTURE_LABEL
        assert 100 < fixture.sum() < 0.5 * fixture.size
        assert np.all(np.abs(res.depth[fixture] - 1.0) < 1e-6)
        pts, lab = res.point_cloud(C.LabelFilter.GARMENTS)
        assert len(pts) == (res.labels == 0).sum() and np.all(lab == 0)
        assert np.all(np.abs(pts[:, 2]) < 1e-6)  # nothing from the fixture leaks in
        fpts, _ = res.point_cloud(C.LabelFilter.FIXTURES)
        assert len(fpts) == fixture.sum()
        assert len(res.point_cloud(lambda lab: lab == 0)[0]) == len(pts)
        assert len(res.point_cloud("garments")[0]) == len(pts)
        assert len(res.point_cloud([0, C.FIXTURE_LABEL])[0]) == res.valid.sum()


def test_render_is_bit_identical(ti_cpu, rng):
    """Many overlapping triangles, including exact depth ties, rendered twice."""
    intr = C.CameraIntrinsics.from_fov(128, 128, 60.0)
    cam = C.Camera.look_at([0, 0, 3.0], [0, 0, 0], up=(0, 1, 0), intrinsics=intr)
    centres = rng.uniform(-1, 1, (3000, 3)) * [1, 1, 0.2]
    verts = (centres[:, None, :] + rng.normal(0, 0.15, (3000, 3, 3))).reshape(-1, 3)
    tris = np.arange(len(verts)).reshape(-1, 3)
    dup = tris[:500]  # duplicated triangles: identical depths, tie broken by id
    tris = np.concatenate([tris, dup])
    labels = rng.integers(0, 7, len(tris))
    a = C.render_depth(cam, verts, tris, labels)
    b = C.render_depth(cam, verts, tris, labels)
    assert a.depth.tobytes() == b.depth.tobytes()
    assert a.labels.tobytes() == b.labels.tobytes()
    assert np.array_equal(a.triangle_ids, b.triangle_ids)
    assert np.all(a.triangle_ids < 3000)  # the duplicate never beats the lower id


def test_empty_and_behind_camera(ti_cpu):
    cam = C.Camera.look_at([0, 0, 1.0], [0, 0, 0], up=(0, 1, 0))
    res = C.render_depth(cam, np.zeros((0, 3)), np.zeros((0, 3), int), np.zeros(0, int))
    assert not res.valid.any() and np.all(res.labels == C.BACKGROUND_LABEL)
    verts, tris = box_mesh(0.2)
    res = C.render_depth(cam, verts + [0, 0, 2.0], tris, 0)  # entirely behind the camera
    assert not res.valid.any()


# -- noise -------------------------------------------------------------------------------


def test_depth_noise_seeded(ti_cpu):
    intr = C.CameraIntrinsics.from_fov(64, 64, 60.0)
    cam = C.Camera.look_at([0, 0, 1.0], [0, 0, 0], up=(0, 1, 0), intrinsics=intr)
    verts, tris = grid_plane(2.0, 5)
    clean = C.render_depth(cam, verts, tris, 0)
    noise = C.DepthNoise(sigma_m=0.002, dropout=0.1, seed=7)
    a = C.render_depth(cam, verts, tris, 0, noise=noise)
    b = noise.apply(clean)
    c = C.DepthNoise(sigma_m=0.002, dropout=0.1, seed=8).apply(clean)
    assert a.depth.tobytes() == b.depth.tobytes() and np.array_equal(a.labels, b.labels)
    assert a.depth.tobytes() != c.depth.tobytes()
    lost = ~a.valid
    assert 0.05 < lost.mean() < 0.15
    assert np.all(a.labels[lost] == C.BACKGROUND_LABEL) and np.all(a.triangle_ids[lost] == -1)
    err = a.depth[a.valid] - clean.depth[a.valid]
    assert 0.0015 < err.std() < 0.0025
    assert C.DepthNoise().apply(clean).depth.tobytes() == clean.depth.tobytes()


# -- farthest point sampling -------------------------------------------------------------


def brute_force_fps(points: np.ndarray, n: int, start: int) -> np.ndarray:
    mind = np.full(len(points), np.inf)
    out = [start]
    mind[start] = -1.0
    for _ in range(n - 1):
        d = ((points - points[out[-1]]) ** 2).sum(axis=1)
        mind = np.minimum(mind, d)
        nxt = int(np.argmax(mind))
        mind[nxt] = -1.0
        out.append(nxt)
    return np.array(out)


@pytest.mark.parametrize("m,n,start", [(300, 64, 0), (1000, 200, 17), (50, 50, 3), (5000, 300, 9)])
def test_fps_matches_brute_force(ti_cpu, rng, m, n, start):
    pts = rng.normal(size=(m, 3)) * [1.0, 0.5, 0.1]
    got = PC.farthest_point_sample(pts, n, start=start)
    want = brute_force_fps(pts, n, start)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, want)
    assert len(set(got.tolist())) == n


def test_fps_exact_ties_on_grid(ti_cpu):
    """Integer grid: many exactly equal distances, so the tie-break (lowest index) shows."""
    g = np.arange(40, dtype=np.float64)
    x, y = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)[::-1].copy()
    for start in (0, 777):
        got = PC.farthest_point_sample(pts, 150, start=start)
        np.testing.assert_array_equal(got, brute_force_fps(pts, 150, start))


def test_fps_seed_duplicates_and_errors(ti_cpu, rng):
    pts = np.repeat(rng.normal(size=(10, 3)), 5, axis=0)  # 50 points, 10 distinct
    idx = PC.farthest_point_sample(pts, 50, start=0)
    assert len(set(idx.tolist())) == 50
    assert len({tuple(p) for p in pts[idx[:10]]}) == 10  # distinct locations come first
    a = PC.farthest_point_sample(pts, 20, seed=3)
    b = PC.farthest_point_sample(pts, 20, seed=3)
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="n must be"):
        PC.farthest_point_sample(pts, 51)
    with pytest.raises(ValueError, match="shape"):
        PC.farthest_point_sample(pts[:, :2], 5)


# -- observations ------------------------------------------------------------------------


def _scene():
    intr = C.CameraIntrinsics.from_fov(96, 72, 60.0)
    cam = C.Camera.look_at([0, 0, 2.0], [0, 0, 0], up=(0, 1, 0), intrinsics=intr)
    floor = grid_plane(3.0, 3, z=-0.01)
    small = grid_plane(0.05, 3, z=0.0)  # ~ a few dozen pixels
    big = grid_plane(0.5, 6, z=0.05)
    return cam, floor, small, big


def test_observe_point_cloud_and_padding(ti_cpu):
    cam, floor, small, big = _scene()
    verts, tris, labels = C.merge_meshes(
        [(*floor, C.FIXTURE_LABEL), (small[0] + [0.8, 0, 0], small[1], 1), (*big, 0)]
    )
    res = C.render_depth(cam, verts, tris, labels)
    pc = PC.observe_point_cloud(res, n=256, seed=0)
    assert pc.points.shape == (256, 3) and pc.points.dtype == np.float32
    assert pc.garment_ids.dtype == np.int32 and set(pc.garment_ids.tolist()) <= {0, 1}
    assert not pc.padded and pc.num_visible == (res.labels >= 0).sum()
    again = PC.observe_point_cloud(res, n=256, seed=0)
    assert again.points.tobytes() == pc.points.tobytes()

    only_small = PC.observe_point_cloud(res, n=256, seed=0, label_filter=1)
    k = only_small.num_visible
    assert 0 < k < 256 and only_small.padded
    assert only_small.points.shape == (256, 3) and np.all(only_small.garment_ids == 1)
    np.testing.assert_array_equal(only_small.points[:k], only_small.points[k : 2 * k])
    assert len(np.unique(only_small.points[:k], axis=0)) == k


def test_observe_empty(ti_cpu):
    cam, floor, _, _ = _scene()
    res = C.render_depth(cam, *floor, C.FIXTURE_LABEL)
    with pytest.raises(PC.NoVisiblePointsError):
        PC.observe_point_cloud(res, n=64)
    pc = PC.observe_point_cloud(res, n=64, allow_empty=True)
    assert pc.empty and pc.points.shape == (0, 3) and not pc.padded


def test_shade_and_save_png(ti_cpu, renders_dir):
    cam, floor, small, big = _scene()
    verts, tris, labels = C.merge_meshes(
        [(*floor, C.FIXTURE_LABEL), (small[0] + [0.8, 0, 0], small[1], 1), (*big, 0)]
    )
    res = C.render_depth(cam, verts, tris, labels)
    img = viz.shade(res)
    assert img.shape == (72, 96, 3) and img.dtype == np.uint8
    assert len(np.unique(img.reshape(-1, 3), axis=0)) >= 3
    path = renders_dir / "camera_shade.png"
    viz.save_png(path, img)
    assert path.stat().st_size > 0
    with pytest.raises(ValueError, match="uint8"):
        viz.save_png(path, img.astype(float))


def test_caption_and_gif(tmp_path):
    from PIL import Image

    img = np.full((40, 60, 3), 200, np.uint8)
    out = viz.caption(img, "t = 1.25 s  success", height=16)
    assert out.shape == (56, 60, 3) and np.array_equal(out[:40], img)
    band = out[40:]
    assert band.min() < 100 and band.max() == 255  # dark text on a white band
    frames = [viz.caption(np.full((40, 60, 3), 20 * k, np.uint8), f"t = {k}") for k in range(4)]
    path = tmp_path / "v.gif"
    viz.save_gif(path, frames, fps=10)
    with Image.open(path) as gif:
        assert gif.n_frames == 4 and gif.size == (60, 62) and gif.info["duration"] == 100
        assert gif.info["loop"] == 0
    assert [p.name for p in tmp_path.iterdir()] == ["v.gif"]
    with pytest.raises(ValueError, match="one size"):
        viz.save_gif(path, [frames[0], frames[1][:30]])
    with pytest.raises(ValueError, match="at least one"):
        viz.save_gif(path, [])
