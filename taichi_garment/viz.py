"""Images for inspection: the garment palette, Lambert-shaded views, PNG files."""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from taichi_garment.camera import FIXTURE_LABEL, RenderResult

NUM_TAB10_COLORS = 10
"""Colours of matplotlib's tab10 palette; garment g gets colour ``g % 10``."""


def tab10() -> np.ndarray:
    """matplotlib's tab10 palette: (10, 3) float64 RGB in [0, 1]."""
    from matplotlib import colormaps

    return np.asarray(colormaps["tab10"].colors, dtype=np.float64)


def garment_colors(num_garments: int) -> np.ndarray:
    """(num_garments, 3) float64 RGB in [0, 1]: garment g gets ``tab10()[g % 10]``, the
    colours :func:`shade` gives the same garments by default."""
    return tab10()[np.arange(num_garments) % NUM_TAB10_COLORS]


def shade(
    render_result: RenderResult,
    palette: np.ndarray | Sequence[Sequence[float]] | None = None,
    *,
    fixture_color: tuple[float, float, float] = (0.6, 0.6, 0.6),
    background: tuple[float, float, float] = (1.0, 1.0, 1.0),
    ambient: float = 0.3,
) -> np.ndarray:
    """Colour a view for inspection: garment id g gets ``palette[g % K]``, fixtures grey,
    background flat; Lambert shading with a headlight from normals of the depth image.

    Args:
        palette: (K, 3) RGB in [0, 1] (or uint8 0..255); default matplotlib tab10.
        fixture_color, background: RGB in [0, 1].
        ambient: light level of surfaces facing away from the camera, in [0, 1].

    Returns:
        (H, W, 3) uint8 RGB image.
    """
    pal = tab10() if palette is None else np.asarray(palette, dtype=np.float64)
    if pal.ndim != 2 or pal.shape[1] != 3 or len(pal) == 0:
        raise ValueError(f"palette must have shape (K, 3), got {pal.shape}")
    if pal.max() > 1.0:
        pal = pal / 255.0
    if not (0.0 <= ambient <= 1.0):
        raise ValueError(f"ambient must be in [0, 1], got {ambient}")
    intr = render_result.camera.intrinsics
    labels, depth = render_result.labels, render_result.depth.astype(np.float64)
    valid = np.isfinite(depth)

    # Camera-frame position of every pixel (nan for background) to difference for normals.
    vv, uu = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float64)
    z = np.where(valid, depth, np.nan)
    p = np.stack([(uu - intr.cx) / intr.fx * z, (vv - intr.cy) / intr.fy * z, z], axis=-1)
    du = np.gradient(p, axis=1)
    dv = np.gradient(p, axis=0)
    normal = np.cross(du, dv)
    view = -p
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.abs(np.sum(normal * view, axis=-1)) / (
            np.linalg.norm(normal, axis=-1) * np.linalg.norm(view, axis=-1)
        )
    cos = np.where(np.isfinite(cos), cos, 1.0)  # silhouette pixels: no reliable normal
    light = ambient + (1.0 - ambient) * cos

    rgb = np.empty(labels.shape + (3,), dtype=np.float64)
    rgb[:] = np.asarray(background, dtype=np.float64)
    garments = labels >= 0
    rgb[garments] = pal[labels[garments] % len(pal)]
    fixtures = valid & (labels <= FIXTURE_LABEL)
    rgb[fixtures] = np.asarray(fixture_color, dtype=np.float64)
    lit = valid
    rgb[lit] *= light[lit][:, None]
    return np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)


def save_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write an (H, W, 3) or (H, W, 4) uint8 image to ``path`` as PNG (parents created)."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"image must be uint8 of shape (H, W, 3|4), got {img.dtype} {img.shape}")
    import matplotlib.image

    path = os.fspath(path)
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    matplotlib.image.imsave(path, img, format="png")


def caption(image: np.ndarray, text: str, *, height: int = 22) -> np.ndarray:
    """``image`` (H, W, 3) uint8 with a white band of ``height`` px below it holding
    ``text`` in black (Pillow's default font, 2/3 of the band high); returns
    (H + height, W, 3) uint8."""
    from PIL import Image, ImageDraw, ImageFont

    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image must be uint8 of shape (H, W, 3), got {img.dtype} {img.shape}")
    size = max(8, int(height) * 2 // 3)
    try:
        font = ImageFont.load_default(size=size)  # Pillow >= 10.1: a scalable font
    except TypeError:
        font = ImageFont.load_default()
    band = Image.new("RGB", (img.shape[1], int(height)), (255, 255, 255))
    ImageDraw.Draw(band).text((4, (int(height) - size) // 2), text, fill=(0, 0, 0), font=font)
    return np.concatenate([img, np.asarray(band, dtype=np.uint8)], axis=0)


def save_gif(path: str | os.PathLike, frames: Sequence[np.ndarray], *, fps: float = 10.0) -> None:
    """Write (H, W, 3) uint8 frames as an animated GIF that loops (Pillow), atomically."""
    from PIL import Image

    from taichi_garment.atomic import atomic_path

    if len(frames) == 0:
        raise ValueError("a GIF needs at least one frame")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be > 0, got {fps!r}")
    images, shape = [], np.asarray(frames[0]).shape
    for f in frames:
        a = np.asarray(f)
        if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3 or a.shape != shape:
            raise ValueError("frames must be uint8 (H, W, 3) images of one size")
        images.append(Image.fromarray(a))
    with atomic_path(path, keep_suffix=True) as tmp:
        images[0].save(
            tmp,
            format="GIF",
            save_all=True,
            append_images=images[1:],
            duration=max(20, round(1000 / fps)),
            loop=0,
        )


__all__ = [
    "NUM_TAB10_COLORS",
    "caption",
    "garment_colors",
    "save_gif",
    "save_png",
    "shade",
    "tab10",
]
