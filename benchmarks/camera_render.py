"""Depth-camera benchmark: render + point cloud + FPS for a washer-like view.

Scene: an open drum (fixture) holding crumpled garment sheets, ~15k triangles in all,
seen by the paper's washer camera (512x512, at [-1.70, 0, 1.225] m pitched down 22 deg).
Times are wall-clock medians over ``--frames`` renders after one warm-up render (which
includes Taichi kernel compilation, reported separately); FPS alone is also timed on a
100k-point cloud.

    python benchmarks/camera_render.py [--frames 20] [--json] [--png out.png]
"""

import argparse
import json
import math
import statistics
import time

import numpy as np

from taichi_garment import camera as C
from taichi_garment import pointcloud as PC
from taichi_garment import viz
from taichi_garment.runtime import ensure_init


def open_drum(radius: float, length: float, centre, n_around: int, n_along: int):
    """Open cylinder along x: ((n_around * n_along, 3) vertices m, (F, 3) triangles)."""
    theta = np.linspace(0.0, 2.0 * math.pi, n_around, endpoint=False)
    xs = np.linspace(-length / 2, length / 2, n_along)
    x, th = np.meshgrid(xs, theta, indexing="ij")
    verts = np.stack([x, radius * np.cos(th), radius * np.sin(th)], -1).reshape(-1, 3) + centre
    i, j = np.meshgrid(np.arange(n_along - 1), np.arange(n_around), indexing="ij")
    a = i * n_around + j
    b = i * n_around + (j + 1) % n_around
    c, d = a + n_around, b + n_around
    tris = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)]).reshape(-1, 3)
    return verts, tris


def crumpled_sheet(rng: np.random.Generator, size: float, n: int, centre):
    """An n x n vertex sheet of edge ``size`` m with random smooth folds."""
    s = np.linspace(-size / 2, size / 2, n)
    x, y = np.meshgrid(s, s, indexing="ij")
    z = np.zeros_like(x)
    for _ in range(6):
        k = rng.uniform(5.0, 20.0, 2)
        z += rng.uniform(0.005, 0.03) * np.sin(k[0] * x + rng.uniform(0, 6)) * np.cos(k[1] * y)
    verts = np.stack([x, y, z], -1).reshape(-1, 3) + centre
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    tris = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)]).reshape(-1, 3)
    return verts, tris


def build_scene(seed: int):
    rng = np.random.default_rng(seed)
    parts = [(*open_drum(0.3, 0.6, np.array([0.0, 0.0, 0.6]), 64, 9), C.FIXTURE_LABEL)]
    for g in range(3):
        centre = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.05, 0.05), 0.42 + 0.04 * g])
        parts.append((*crumpled_sheet(rng, 0.4, 50, centre), g))
    return C.merge_meshes(parts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="timed renders")
    parser.add_argument("--points", type=int, default=4096, help="FPS sample count")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--arch", default="cpu", help="taichi arch (cpu, gpu, auto, ...)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--png", default=None, help="also write a shaded render here")
    args = parser.parse_args()
    if args.frames < 1:
        parser.error("--frames must be >= 1")

    arch = ensure_init(args.arch)
    verts, tris, labels = build_scene(args.seed)
    intr = C.CameraIntrinsics.from_fov(512, 512, 45.0)
    cam = C.Camera.from_position_pitch([-1.70, 0.0, 1.225], 0.0, 22.0, intrinsics=intr)

    t0 = time.perf_counter()
    res = C.render_depth(cam, verts, tris, labels)
    PC.observe_point_cloud(res, n=args.points, seed=args.seed)
    warmup = time.perf_counter() - t0

    render, cloud, fps = [], [], []
    for _ in range(args.frames):
        t0 = time.perf_counter()
        res = C.render_depth(cam, verts, tris, labels)
        t1 = time.perf_counter()
        points, _ = res.point_cloud(C.LabelFilter.GARMENTS)
        t2 = time.perf_counter()
        obs = PC.observe_point_cloud(res, n=args.points, seed=args.seed)
        t3 = time.perf_counter()
        render.append(t1 - t0)
        cloud.append(t2 - t1)
        fps.append(t3 - t2)

    # FPS alone at the size the spec targets (M = 100k points, n = --points).
    cloud_100k = np.random.default_rng(args.seed).normal(size=(100_000, 3)) * [0.3, 0.3, 0.05]
    fps_100k = []
    for _ in range(max(3, args.frames // 4)):
        t0 = time.perf_counter()
        PC.farthest_point_sample(cloud_100k, args.points, seed=args.seed)
        fps_100k.append(time.perf_counter() - t0)

    out = {
        "arch": arch.value,
        "triangles": int(len(tris)),
        "width": intr.width,
        "height": intr.height,
        "frames": args.frames,
        "warmup_s": warmup,
        "render_s": statistics.median(render),
        "point_cloud_s": statistics.median(cloud),
        # observe_point_cloud = point cloud extraction + FPS of the garment points
        "observe_s": statistics.median(fps),
        "render_plus_observe_s": statistics.median([r + f for r, f in zip(render, fps)]),
        "fps_100k_s": statistics.median(fps_100k),
        "visible_garment_points": int(len(points)),
        "sampled_points": int(len(obs.points)),
        "covered_fraction": float(res.valid.mean()),
    }
    if args.png:
        viz.save_png(args.png, viz.shade(res))
    if args.json:
        print(json.dumps(out))
        return
    print(f"{out['triangles']} triangles, {intr.width}x{intr.height}, arch {out['arch']}")
    print(f"warm-up (compile + first frame): {warmup:.3f} s")
    print(f"render_depth:        {out['render_s'] * 1e3:7.2f} ms/frame")
    print(f"point_cloud:         {out['point_cloud_s'] * 1e3:7.2f} ms/frame")
    print(
        f"observe_point_cloud: {out['observe_s'] * 1e3:7.2f} ms/frame "
        f"(FPS {out['visible_garment_points']} -> {args.points} points)"
    )
    print(f"render + observe:    {out['render_plus_observe_s'] * 1e3:7.2f} ms/frame")
    print(f"FPS 100000 -> {args.points}:   {out['fps_100k_s'] * 1e3:7.2f} ms")


if __name__ == "__main__":
    main()
