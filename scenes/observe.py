"""Render a scene from its camera: depth, garment-id mask, and the observation cloud."""

from __future__ import annotations

import numpy as np

from scenes.config import OBSERVATION_POINTS
from taichi_garment.camera import FIXTURE_LABEL, DepthNoise, RenderResult, render_depth
from taichi_garment.pointcloud import PointCloud, observe_point_cloud


def scene_mesh(
    fixture_meshes,
    triangles: np.ndarray,
    triangle_garment: np.ndarray,
    positions: np.ndarray,
    garment_enabled: np.ndarray | None = None,
):
    """Merge fixture meshes and the (enabled) garments into one labelled triangle soup.

    Returns vertices (V,3) m, triangles (F,3), labels (F,) int32: garment index for
    garments, FIXTURE_LABEL for the fixture.
    """
    verts = [np.asarray(positions, dtype=np.float64)]
    keep = (
        np.ones(len(triangles), bool)
        if garment_enabled is None
        else garment_enabled[triangle_garment]
    )
    tris = [triangles[keep]]
    labels = [triangle_garment[keep].astype(np.int32)]
    base = len(positions)
    for _, v, f in fixture_meshes:
        verts.append(v)
        tris.append(f + base)
        labels.append(np.full(len(f), FIXTURE_LABEL, np.int32))
        base += len(v)
    return np.concatenate(verts), np.concatenate(tris), np.concatenate(labels)


def render_scene(
    camera, fixture, model, positions, garment_enabled=None, noise: DepthNoise | None = None
) -> RenderResult:
    """Depth and labels of garments and fixture together (the fixture occludes)."""
    v, f, labels = scene_mesh(
        fixture.meshes(), model.triangles, model.data.triangle_garment, positions, garment_enabled
    )
    return render_depth(camera, v, f, labels, noise=noise)


def observation_cloud(
    render: RenderResult, n: int = OBSERVATION_POINTS, seed: int = 0
) -> PointCloud:
    """Garment points only, FPS-downsampled to ``n`` (padded by repetition if fewer)."""
    return observe_point_cloud(render, n=n, seed=seed, allow_empty=True)
