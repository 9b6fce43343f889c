"""Flat outlines of the nine garment categories: shape parameters (m, deg) -> Pattern.

Canonical frame: the pattern lies in the x-y plane, metres, the garment's "up" as worn
along +y, "_left" the -x side; outlines start with their lowest point at y = 0 (the
generator re-centres them). Which parameters each category takes, and their ranges, are
in :mod:`taichi_garment.garments.patterns`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping

import numpy as np

from taichi_garment.garments._geometry import (
    Segment,
    arc,
    bezier,
    line,
    mirror_right_half,
    rotate_to_tag_change,
)
from taichi_garment.validation import require


@dataclasses.dataclass(frozen=True)
class Pattern:
    """A garment's flat outline plus how to label its triangles.

    Attributes:
        segments: closed counter-clockwise chain of outline pieces.
        regions: region names (panel names without the front/back prefix).
        region_of: maps (n, 2) pattern points (m) to (n,) int indices into ``regions``.
    """

    segments: tuple[Segment, ...]
    regions: tuple[str, ...]
    region_of: Callable[[np.ndarray], np.ndarray]


class ShapeError(ValueError):
    """Shape parameters that produce an impossible pattern."""


# Shape checks raise ShapeError, so the generator can tell bad shapes from other errors.
require_shape = functools.partial(require, error=ShapeError)


def _all(regions: int) -> Callable[[np.ndarray], np.ndarray]:
    return lambda p: np.zeros(len(p), dtype=np.int64) + regions


# ---------------------------------------------------------------- shared pieces


def _neck(half_w: float, top: float, depth: float) -> Segment:
    """Right half of a scooped neckline from the side-neck point to the centre front."""
    return bezier(
        (half_w, top),
        (half_w, top - 0.6 * depth),
        (0.5 * half_w, top - depth),
        (0.0, top - depth),
        opening="neck",
    )


def _sleeve_frame(p: Mapping[str, float], top: float):
    """Shoulder S, underarm U, cuff C1 (lower) and C2 (upper) of the +x sleeve, m."""
    half_w = 0.5 * p["width"]
    theta = math.radians(p["sleeve_angle"])
    d = np.array([math.cos(theta), -math.sin(theta)])
    nrm = np.array([-math.sin(theta), -math.cos(theta)])
    s = np.array([half_w - 0.01, top - p["shoulder_drop"]])
    u = np.array([half_w, top - p["shoulder_drop"] - p["armhole_depth"]])
    c2 = s + p["sleeve_length"] * d
    c1 = c2 + p["sleeve_width"] * nrm
    return s, u, c1, c2, d


def max_sleeve_angle(p: Mapping[str, float], top: float) -> float:
    """Steepest sleeve angle (deg) that keeps an underarm seam and the cuff above y = 0."""
    best = 0.0
    for deg in np.arange(0.0, 50.01, 0.5):
        q = dict(p, sleeve_angle=float(deg))
        s, u, c1, _, d = _sleeve_frame(q, top)
        if float(np.dot(c1 - u, d)) >= 0.03 and c1[1] >= 0.03:
            best = float(deg)
    return best


def _upper_body(p: Mapping[str, float], top: float) -> tuple[list[Segment], np.ndarray]:
    """Right half from the underarm U up to the centre neck: sleeve, shoulder, neckline."""
    s, u, c1, c2, d = _sleeve_frame(p, top)
    require_shape(
        float(np.dot(c1 - u, d)) >= 0.01,
        "sleeve too short for its angle/armhole (no underarm seam left)",
    )
    require_shape(c1[1] > 0.0, "sleeve cuff reaches below the garment's lowest edge")
    n = np.array([0.5 * p["neck_width"], top])
    require_shape(n[0] < s[0] - 0.02, "neck_width leaves no shoulder seam")
    require_shape(p["neck_depth"] < p["armhole_depth"], "neck_depth must be < armhole_depth")
    segs = [
        line(u, c1),
        line(c1, c2, "sleeve_right"),
        line(c2, s),
        line(s, n),
        _neck(n[0], top, p["neck_depth"]),
    ]
    return segs, np.stack([u, s])


def _sleeve_regions(u: np.ndarray, s: np.ndarray, extra: Callable | None = None):
    """Region labeller: 0 body, 1 sleeve_left, 2 sleeve_right (outside the armhole line U-S)."""
    us = s - u

    def region_of(pts: np.ndarray) -> np.ndarray:
        ax = np.abs(pts[:, 0])
        rel = np.stack([ax - u[0], pts[:, 1] - u[1]], axis=1)
        sleeve = (us[0] * rel[:, 1] - us[1] * rel[:, 0]) < 0
        out = np.zeros(len(pts), dtype=np.int64)
        out[sleeve & (pts[:, 0] < 0)] = 1
        out[sleeve & (pts[:, 0] >= 0)] = 2
        if extra is not None:
            out = extra(pts, out)
        return out

    return region_of


# ---------------------------------------------------------------- categories


def top(p: Mapping[str, float]) -> Pattern:
    length, half_w = p["length"], 0.5 * p["width"]
    upper, (u, s) = _upper_body(p, length)
    right = [line((0.0, 0.0), (half_w, 0.0), "waist"), line((half_w, 0.0), u)] + upper
    segs = rotate_to_tag_change(mirror_right_half(right))
    return Pattern(tuple(segs), ("body", "sleeve_left", "sleeve_right"), _sleeve_regions(u, s))


def onesie(p: Mapping[str, float]) -> Pattern:
    length, half_w = p["length"], 0.5 * p["width"]
    upper, (u, s) = _upper_body(p, length)
    r = p["crotch_radius"]
    apex = p["leg_length"]
    x_in = half_w - p["leg_width"]
    require_shape(x_in >= r, "leg_width too large: legs would overlap at the crotch")
    require_shape(apex - r >= 0.02, "leg_length must exceed crotch_radius + 0.02 m")
    require_shape(u[1] > apex + 0.08, "leg_length too long for this body length")
    right = [
        arc((0.0, apex - r), r, r, 0.5 * math.pi, 0.0),
        line((r, apex - r), (x_in, 0.0)),
        line((x_in, 0.0), (half_w, 0.0), "leg_right"),
        line((half_w, 0.0), u),
    ] + upper
    segs = rotate_to_tag_change(mirror_right_half(right))

    def legs(pts, out):
        leg = pts[:, 1] < apex - r
        out[leg & (pts[:, 0] < 0)] = 3
        out[leg & (pts[:, 0] >= 0)] = 4
        return out

    regions = ("body", "sleeve_left", "sleeve_right", "leg_left", "leg_right")
    return Pattern(tuple(segs), regions, _sleeve_regions(u, s, legs))


def dress(p: Mapping[str, float]) -> Pattern:
    length = p["length"]
    hb, hw, hh = 0.5 * p["bust_width"], 0.5 * p["waist_width"], 0.5 * p["hem_width"]
    hs, hn = 0.5 * p["shoulder_width"], 0.5 * p["neck_width"]
    y_waist = length - p["bodice_length"]
    y_shoulder = length - p["shoulder_drop"]
    y_arm = y_shoulder - p["armhole_depth"]
    require_shape(y_arm > y_waist + 0.03, "armhole_depth + shoulder_drop must be < bodice_length")
    require_shape(y_waist > 0.15, "bodice_length leaves less than 0.15 m of skirt")
    require_shape(hs < hb - 0.01, "shoulder_width must be < bust_width - 0.02 m")
    require_shape(hn < hs - 0.02, "neck_width must be < shoulder_width - 0.04 m")
    require_shape(p["neck_depth"] < y_shoulder - y_waist, "neck_depth reaches the waist")
    armhole = bezier(
        (hb, y_arm),
        (hb - 0.6 * (hb - hs), y_arm),
        (hs, y_arm + 0.5 * (y_shoulder - y_arm)),
        (hs, y_shoulder),
        opening="armhole_right",
    )
    right = [
        line((0.0, 0.0), (hh, 0.0), "hem"),
        line((hh, 0.0), (hw, y_waist)),
        line((hw, y_waist), (hb, y_arm)),
        armhole,
        line((hs, y_shoulder), (hn, length)),
        _neck(hn, length, p["neck_depth"]),
    ]
    segs = rotate_to_tag_change(mirror_right_half(right))

    def region_of(pts):
        return (pts[:, 1] < y_waist).astype(np.int64)

    return Pattern(tuple(segs), ("bodice", "skirt"), region_of)


def trousers(p: Mapping[str, float]) -> Pattern:
    length, rise, r = p["length"], p["rise"], p["crotch_radius"]
    hw, hh = 0.5 * p["waist_width"], 0.5 * p["hip_width"]
    x_out = hh + p["hem_flare"]
    x_in = x_out - p["hem_width"]
    apex = length - rise
    require_shape(hh >= hw, "hip_width must be >= waist_width")
    require_shape(
        x_in >= r, "hem_width too large: legs would overlap (needs x_in >= crotch_radius)"
    )
    right = [
        arc((0.0, apex - r), r, r, 0.5 * math.pi, 0.0),
        line((r, apex - r), (x_in, 0.0)),
        line((x_in, 0.0), (x_out, 0.0), "leg_right"),
        line((x_out, 0.0), (hh, length - 0.55 * rise)),
        line((hh, length - 0.55 * rise), (hw, length)),
        line((hw, length), (0.0, length), "waist"),
    ]
    segs = rotate_to_tag_change(mirror_right_half(right))

    def region_of(pts):
        return (pts[:, 0] >= 0).astype(np.int64)

    return Pattern(tuple(segs), ("left", "right"), region_of)


def underpants(p: Mapping[str, float]) -> Pattern:
    hw, height = 0.5 * p["width"], p["height"]
    hc, side = 0.5 * p["crotch_width"], p["side_height"]
    y_leg = height - side
    require_shape(hc < hw - 0.04, "crotch_width must be < width - 0.08 m")
    require_shape(y_leg > 0.05, "side_height leaves no leg opening (needs height - side > 0.05 m)")
    leg = bezier(
        (hc, 0.0),
        (hc, 0.45 * y_leg),
        (hc + 0.35 * (hw - hc), y_leg),
        (hw, y_leg),
        opening="leg_right",
    )
    right = [
        line((0.0, 0.0), (hc, 0.0)),
        leg,
        line((hw, y_leg), (hw, height)),
        line((hw, height), (0.0, height), "waist"),
    ]
    segs = rotate_to_tag_change(mirror_right_half(right))

    def region_of(pts):
        return (pts[:, 1] < 0.5 * y_leg).astype(np.int64)

    return Pattern(tuple(segs), ("body", "gusset"), region_of)


def skirt(p: Mapping[str, float]) -> Pattern:
    # A flared skirt is a cone frustum; flattened, waist and hem are concentric arcs.
    length = p["length"]
    a, b = 0.5 * p["waist_width"], 0.5 * p["hem_width"]
    require_shape(b - a >= 0.01, "hem_width must be >= waist_width + 0.02 m")
    sin_phi = (b - a) / length
    require_shape(sin_phi <= 0.8, "flare too large for this length ((hem-waist)/2 <= 0.8 length)")
    phi = math.asin(sin_phi)
    r1 = a / sin_phi
    r2 = r1 + length
    apex = np.array([0.0, r2])
    n = 24
    hem = arc(apex, r2, r2, -0.5 * math.pi, -0.5 * math.pi + phi, "hem", n)
    waist = arc(apex, r1, r1, -0.5 * math.pi + phi, -0.5 * math.pi, "waist", n)
    right = [hem, line(hem.points[-1], waist.points[0]), waist]
    segs = rotate_to_tag_change(mirror_right_half(right))
    return Pattern(tuple(segs), ("body",), _all(0))


def hat(p: Mapping[str, float]) -> Pattern:
    half_w, height = 0.5 * p["width"], p["height"]
    hb, flare = p["brim_depth"], p["brim_flare"]
    require_shape(flare <= hb + 1e-12, "brim_flare must be <= brim_depth")
    require_shape(height - hb >= 0.06, "height - brim_depth must be >= 0.06 m")
    hc = half_w - flare
    dome = min(0.8 * hc, height - hb - 0.01)
    side = height - hb - dome
    right = [line((0.0, 0.0), (half_w, 0.0), "head")]
    if hb > 1e-6:
        right.append(line((half_w, 0.0), (hc, hb)))
    if side > 1e-6:
        right.append(line((hc, hb), (hc, hb + side)))
    right.append(arc((0.0, hb + side), hc, dome, 0.0, 0.5 * math.pi))
    segs = rotate_to_tag_change(mirror_right_half(right))

    def region_of(pts):
        return (pts[:, 1] < hb).astype(np.int64)

    return Pattern(tuple(segs), ("crown", "brim"), region_of)


def scarf(p: Mapping[str, float]) -> Pattern:
    length, half_w, rc = p["length"], 0.5 * p["width"], p["corner_radius"]
    require_shape(rc < half_w - 0.01, "corner_radius must be < width / 2 - 0.01 m")
    # Counter-clockwise rounded rectangle; every edge is sewn (a closed two-layer tube).
    x0, x1, y0, y1 = -half_w, half_w, 0.0, length
    h = 0.5 * math.pi
    segs = [
        line((x0 + rc, y0), (x1 - rc, y0)),
        arc((x1 - rc, y0 + rc), rc, rc, -h, 0.0, n=8),
        line((x1, y0 + rc), (x1, y1 - rc)),
        arc((x1 - rc, y1 - rc), rc, rc, 0.0, h, n=8),
        line((x1 - rc, y1), (x0 + rc, y1)),
        arc((x0 + rc, y1 - rc), rc, rc, h, 2 * h, n=8),
        line((x0, y1 - rc), (x0, y0 + rc)),
        arc((x0 + rc, y0 + rc), rc, rc, 2 * h, 3 * h, n=8),
    ]
    return Pattern(tuple(segs), ("body",), _all(0))


_FINGER_RATIO = (0.88, 1.0, 0.94, 0.74)  # index, middle, ring, little relative to middle
_FINGERS = ("index", "middle", "ring", "little")


def glove(p: Mapping[str, float]) -> Pattern:
    length, half_w = p["length"], 0.5 * p["palm_width"]
    gap, flen = p["finger_gap"], p["finger_length"]
    knuckle = length - flen
    fw = (p["palm_width"] - 3.0 * gap) / 4.0
    require_shape(fw >= 0.01, "fingers narrower than 0.01 m: reduce finger_gap or widen palm")
    beta = math.radians(p["thumb_angle"])
    tw, tl = p["thumb_width"], p["thumb_length"]
    axis = np.array([math.sin(beta), math.cos(beta)])
    a = np.array([half_w, knuckle - p["thumb_offset"]])
    b = a + np.array([0.0, tw / math.sin(beta)])
    require_shape(a[1] >= 0.03, "thumb_offset puts the thumb below the wrist")
    require_shape(b[1] <= knuckle - 0.005, "thumb too wide/low-angled for thumb_offset")
    a_tip = a + tl * axis
    b_len = tl - (b[1] - a[1]) * math.cos(beta)
    require_shape(b_len >= 0.01, "thumb_length too short for its width and angle")
    b_tip = b + b_len * axis
    centre = 0.5 * (a_tip + b_tip)
    a0 = math.atan2(*(a_tip - centre)[::-1])

    segs = [
        line((-half_w, 0.0), (half_w, 0.0), "wrist"),
        line((half_w, 0.0), a),
        line(a, a_tip),
        arc(centre, 0.5 * tw, 0.5 * tw, a0, a0 + math.pi, n=16),
        line(b_tip, b),
    ]
    # Fingers from the thumb side (+x) to the little finger (-x).
    rg = 0.5 * gap
    x_right = half_w
    finger_x = []
    for i, ratio in enumerate(_FINGER_RATIO):
        x_left = x_right - fw
        finger_x.append((x_left, x_right))
        top = knuckle + ratio * flen - 0.5 * fw
        base_r = knuckle if i == 0 else knuckle + rg
        base_l = knuckle if i == 3 else knuckle + rg
        start = b if i == 0 else (x_right, base_r)
        segs.append(line(start, (x_right, top)))
        segs.append(arc((x_right - 0.5 * fw, top), 0.5 * fw, 0.5 * fw, 0.0, math.pi, n=16))
        segs.append(line((x_left, top), (x_left, base_l)))
        if i < 3:
            # Concave notch between fingers, traversed clockwise.
            segs.append(arc((x_left - rg, knuckle + rg), rg, rg, 0.0, -math.pi, n=8))
        x_right = x_left - gap
    segs.append(line((-half_w, knuckle), (-half_w, 0.0)))

    def region_of(pts):
        out = np.zeros(len(pts), dtype=np.int64)
        out[pts[:, 0] > half_w] = 1
        above = pts[:, 1] > knuckle
        for k, (xl, xr) in enumerate(finger_x):
            out[above & (pts[:, 0] >= xl - rg) & (pts[:, 0] <= xr + rg)] = 2 + k
        return out

    return Pattern(tuple(segs), ("palm", "thumb") + _FINGERS, region_of)


__all__ = [
    "Pattern",
    "ShapeError",
    "dress",
    "glove",
    "hat",
    "max_sleeve_angle",
    "onesie",
    "scarf",
    "skirt",
    "top",
    "trousers",
    "underpants",
]
