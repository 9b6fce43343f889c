"""Sewing patterns of the nine garment categories: shape parameters and 2-D outlines.

Canonical frame (all categories): the flat pattern lies in the x-y plane, metres. The
garment's "up" as worn (neck, waist, wrist side... see each category) points to +y; x is
across the body, "_left" names the -x side and "_right" the +x side. The glove's thumb is on
+x. Outlines are built with their lowest point at y = 0; the generator re-centres them.

Each category draws its shape parameters from seeded ranges (uniform); any parameter may be
overridden by keyword, and is then checked against its valid range. Ranges may depend on
parameters listed earlier (e.g. the steepest sleeve angle a short sleeve allows).
"""

from __future__ import annotations

import dataclasses
import enum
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


class GarmentCategory(enum.Enum):
    """The nine GarmentPile (ClothesNet) categories."""

    DRESS = "dress"
    ONESIE = "onesie"
    GLOVE = "glove"
    HAT = "hat"
    SCARF = "scarf"
    TROUSERS = "trousers"
    UNDERPANTS = "underpants"
    SKIRT = "skirt"
    TOP = "top"

    @classmethod
    def parse(cls, value: GarmentCategory | str) -> GarmentCategory:
        """Accept an enum member or its (case-insensitive) name/value; else ValueError."""
        if isinstance(value, cls):
            return value
        if isinstance(value, str):
            key = value.strip().lower()
            for member in cls:
                if key in (member.value, member.name.lower()):
                    return member
        valid = ", ".join(m.value for m in cls)
        raise ValueError(f"unknown garment category {value!r}; valid: {valid}")


Bound = float | Callable[[Mapping[str, float]], float]


@dataclasses.dataclass(frozen=True)
class ShapeParam:
    """One shape parameter.

    Attributes:
        name: keyword name.
        unit: "m", "deg" or "1".
        low, high: seeded sampling range; a callable gets the parameters resolved so far.
        vmin, vmax: valid range for explicit overrides.
        doc: one-line meaning.
    """

    name: str
    unit: str
    low: Bound
    high: Bound
    vmin: float
    vmax: float
    doc: str

    def __post_init__(self):
        if not self.vmin <= self.vmax:
            raise ValueError(f"shape parameter {self.name}: vmin > vmax")

    def sample_range(self, resolved: Mapping[str, float]) -> tuple[float, float]:
        lo = self.low(resolved) if callable(self.low) else float(self.low)
        hi = self.high(resolved) if callable(self.high) else float(self.high)
        lo = min(max(lo, self.vmin), self.vmax)
        hi = min(max(hi, self.vmin), self.vmax)
        # A dependent upper bound below the nominal lower one is a geometric limit: obey it.
        return min(lo, hi), hi


#: Every category also accepts these (not randomised).
COMMON_PARAMS = (
    # The generator replaces the sampled value by max(0.012, 0.9 x resolution) unless given.
    ShapeParam(
        "layer_gap",
        "m",
        0.012,
        0.012,
        0.0,
        0.1,
        "rest separation of front and back layers away from seams",
    ),
)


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


@dataclasses.dataclass(frozen=True)
class CategorySpec:
    """Static description of a category.

    Attributes:
        category: the category.
        params: shape parameters in resolution order (category-specific, then common).
        openings: names of the boundary loops the sewn garment has, sorted.
        default_resolution: target edge length, m (gives ~800-3,000 particles).
        size_axis: 0 (x) or 1 (y): the axis ``size_range`` refers to.
        size_range: (min, max) extent along ``size_axis`` over the seeded ranges, m.
        description: what the flat pattern looks like.
        build: shape parameters (m, deg) -> Pattern.
    """

    category: GarmentCategory
    params: tuple[ShapeParam, ...]
    openings: tuple[str, ...]
    default_resolution: float
    size_axis: int
    size_range: tuple[float, float]
    description: str
    build: Callable[[Mapping[str, float]], Pattern]

    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)


class ShapeError(ValueError):
    """Shape parameters that produce an impossible pattern."""


def _require(cond: bool, message: str) -> None:
    if not cond:
        raise ShapeError(message)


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


def _max_sleeve_angle(p: Mapping[str, float], top: float) -> float:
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
    _require(
        float(np.dot(c1 - u, d)) >= 0.01,
        "sleeve too short for its angle/armhole (no underarm seam left)",
    )
    _require(c1[1] > 0.0, "sleeve cuff reaches below the garment's lowest edge")
    n = np.array([0.5 * p["neck_width"], top])
    _require(n[0] < s[0] - 0.02, "neck_width leaves no shoulder seam")
    _require(p["neck_depth"] < p["armhole_depth"], "neck_depth must be < armhole_depth")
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


def _top(p: Mapping[str, float]) -> Pattern:
    length, half_w = p["length"], 0.5 * p["width"]
    upper, (u, s) = _upper_body(p, length)
    right = [line((0.0, 0.0), (half_w, 0.0), "waist"), line((half_w, 0.0), u)] + upper
    segs = rotate_to_tag_change(mirror_right_half(right))
    return Pattern(tuple(segs), ("body", "sleeve_left", "sleeve_right"), _sleeve_regions(u, s))


def _onesie(p: Mapping[str, float]) -> Pattern:
    length, half_w = p["length"], 0.5 * p["width"]
    upper, (u, s) = _upper_body(p, length)
    r = p["crotch_radius"]
    apex = p["leg_length"]
    x_in = half_w - p["leg_width"]
    _require(x_in >= r, "leg_width too large: legs would overlap at the crotch")
    _require(apex - r >= 0.02, "leg_length must exceed crotch_radius + 0.02 m")
    _require(u[1] > apex + 0.08, "leg_length too long for this body length")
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


def _dress(p: Mapping[str, float]) -> Pattern:
    length = p["length"]
    hb, hw, hh = 0.5 * p["bust_width"], 0.5 * p["waist_width"], 0.5 * p["hem_width"]
    hs, hn = 0.5 * p["shoulder_width"], 0.5 * p["neck_width"]
    y_waist = length - p["bodice_length"]
    y_shoulder = length - p["shoulder_drop"]
    y_arm = y_shoulder - p["armhole_depth"]
    _require(y_arm > y_waist + 0.03, "armhole_depth + shoulder_drop must be < bodice_length")
    _require(y_waist > 0.15, "bodice_length leaves less than 0.15 m of skirt")
    _require(hs < hb - 0.01, "shoulder_width must be < bust_width - 0.02 m")
    _require(hn < hs - 0.02, "neck_width must be < shoulder_width - 0.04 m")
    _require(p["neck_depth"] < y_shoulder - y_waist, "neck_depth reaches the waist")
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


def _trousers(p: Mapping[str, float]) -> Pattern:
    length, rise, r = p["length"], p["rise"], p["crotch_radius"]
    hw, hh = 0.5 * p["waist_width"], 0.5 * p["hip_width"]
    x_out = hh + p["hem_flare"]
    x_in = x_out - p["hem_width"]
    apex = length - rise
    _require(hh >= hw, "hip_width must be >= waist_width")
    _require(x_in >= r, "hem_width too large: legs would overlap (needs x_in >= crotch_radius)")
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


def _underpants(p: Mapping[str, float]) -> Pattern:
    hw, height = 0.5 * p["width"], p["height"]
    hc, side = 0.5 * p["crotch_width"], p["side_height"]
    y_leg = height - side
    _require(hc < hw - 0.04, "crotch_width must be < width - 0.08 m")
    _require(y_leg > 0.05, "side_height leaves no leg opening (needs height - side > 0.05 m)")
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


def _skirt(p: Mapping[str, float]) -> Pattern:
    # A flared skirt is a cone frustum; flattened, waist and hem are concentric arcs.
    length = p["length"]
    a, b = 0.5 * p["waist_width"], 0.5 * p["hem_width"]
    _require(b - a >= 0.01, "hem_width must be >= waist_width + 0.02 m")
    sin_phi = (b - a) / length
    _require(sin_phi <= 0.8, "flare too large for this length ((hem-waist)/2 <= 0.8 length)")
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


def _hat(p: Mapping[str, float]) -> Pattern:
    half_w, height = 0.5 * p["width"], p["height"]
    hb, flare = p["brim_depth"], p["brim_flare"]
    _require(flare <= hb + 1e-12, "brim_flare must be <= brim_depth")
    _require(height - hb >= 0.06, "height - brim_depth must be >= 0.06 m")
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


def _scarf(p: Mapping[str, float]) -> Pattern:
    length, half_w, rc = p["length"], 0.5 * p["width"], p["corner_radius"]
    _require(rc < half_w - 0.01, "corner_radius must be < width / 2 - 0.01 m")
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


def _glove(p: Mapping[str, float]) -> Pattern:
    length, half_w = p["length"], 0.5 * p["palm_width"]
    gap, flen = p["finger_gap"], p["finger_length"]
    knuckle = length - flen
    fw = (p["palm_width"] - 3.0 * gap) / 4.0
    _require(fw >= 0.01, "fingers narrower than 0.01 m: reduce finger_gap or widen palm")
    beta = math.radians(p["thumb_angle"])
    tw, tl = p["thumb_width"], p["thumb_length"]
    axis = np.array([math.sin(beta), math.cos(beta)])
    a = np.array([half_w, knuckle - p["thumb_offset"]])
    b = a + np.array([0.0, tw / math.sin(beta)])
    _require(a[1] >= 0.03, "thumb_offset puts the thumb below the wrist")
    _require(b[1] <= knuckle - 0.005, "thumb too wide/low-angled for thumb_offset")
    a_tip = a + tl * axis
    b_len = tl - (b[1] - a[1]) * math.cos(beta)
    _require(b_len >= 0.01, "thumb_length too short for its width and angle")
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


# ---------------------------------------------------------------- parameter tables


def _upper_params(
    length_range,
    width_range,
    sleeve_range,
    sleeve_w,
    armhole,
    drop,
    neck_w,
    neck_d,
    top: Callable[[Mapping[str, float]], float],
):
    return (
        ShapeParam("length", "m", *length_range, 0.2, 1.5, "side-neck point to lowest hem"),
        ShapeParam("width", "m", *width_range, 0.15, 1.0, "flat chest width"),
        ShapeParam("armhole_depth", "m", *armhole, 0.05, 0.5, "shoulder point to underarm"),
        ShapeParam("shoulder_drop", "m", *drop, 0.0, 0.15, "side-neck point to shoulder point"),
        ShapeParam("sleeve_length", "m", *sleeve_range, 0.04, 0.9, "shoulder to cuff"),
        ShapeParam("sleeve_width", "m", *sleeve_w, 0.04, 0.3, "flat cuff width"),
        ShapeParam(
            "sleeve_angle",
            "deg",
            lambda q: min(8.0, _max_sleeve_angle(dict(q, sleeve_angle=0.0), top(q))),
            lambda q: min(45.0, _max_sleeve_angle(dict(q, sleeve_angle=0.0), top(q))),
            0.0,
            60.0,
            "sleeve axis below horizontal",
        ),
        ShapeParam("neck_width", "m", *neck_w, 0.05, 0.5, "flat neck opening width"),
        ShapeParam("neck_depth", "m", *neck_d, 0.005, 0.3, "neckline dip below side-neck"),
    )


def _length(q):
    return q["length"]


_SPECS: dict[GarmentCategory, CategorySpec] = {}


def _register(spec: CategorySpec) -> None:
    _SPECS[spec.category] = dataclasses.replace(spec, params=spec.params + COMMON_PARAMS)


_register(
    CategorySpec(
        GarmentCategory.TOP,
        _upper_params(
            (0.60, 0.75),
            (0.44, 0.56),
            (0.14, 0.62),
            (0.11, 0.16),
            (0.20, 0.25),
            (0.03, 0.06),
            (0.16, 0.21),
            (0.02, 0.08),
            _length,
        ),
        ("neck", "sleeve_left", "sleeve_right", "waist"),
        0.024,
        1,
        (0.60, 0.75),
        "adult T-shirt/long-sleeve top; length along y (side-neck to hem)",
        _top,
    )
)

_register(
    CategorySpec(
        GarmentCategory.ONESIE,
        _upper_params(
            (0.50, 0.80),
            (0.26, 0.36),
            (0.08, 0.32),
            (0.07, 0.10),
            (0.10, 0.14),
            (0.01, 0.03),
            (0.09, 0.13),
            (0.015, 0.04),
            _length,
        )
        + (
            ShapeParam(
                "leg_length",
                "m",
                0.06,
                lambda q: 0.40 * q["length"],
                0.03,
                0.6,
                "crotch to leg hem",
            ),
            ShapeParam(
                "leg_width",
                "m",
                0.08,
                lambda q: min(0.12, 0.5 * q["width"] - 0.05),
                0.03,
                0.4,
                "flat leg hem width",
            ),
            ShapeParam("crotch_radius", "m", 0.025, 0.035, 0.005, 0.1, "rounding of the crotch"),
        ),
        ("leg_left", "leg_right", "neck", "sleeve_left", "sleeve_right"),
        0.016,
        1,
        (0.50, 0.80),
        "baby/child romper (size ~3 months to 4 years): sleeves and legs; length along y",
        _onesie,
    )
)

_register(
    CategorySpec(
        GarmentCategory.DRESS,
        (
            ShapeParam("length", "m", 0.80, 1.20, 0.4, 1.8, "side-neck point to hem"),
            ShapeParam("bust_width", "m", 0.38, 0.48, 0.2, 0.8, "flat width at the underarm"),
            ShapeParam(
                "waist_width",
                "m",
                0.32,
                lambda q: q["bust_width"],
                0.15,
                0.8,
                "flat width at the waist",
            ),
            ShapeParam(
                "hem_width",
                "m",
                lambda q: q["bust_width"],
                lambda q: q["bust_width"] + 0.45,
                0.2,
                2.0,
                "flat width at the hem (flare)",
            ),
            ShapeParam("bodice_length", "m", 0.34, 0.42, 0.15, 0.8, "side-neck point to waist"),
            ShapeParam("armhole_depth", "m", 0.17, 0.22, 0.05, 0.5, "shoulder point to underarm"),
            ShapeParam("shoulder_drop", "m", 0.03, 0.05, 0.0, 0.15, "side-neck to shoulder point"),
            ShapeParam(
                "shoulder_width",
                "m",
                0.28,
                lambda q: min(0.36, q["bust_width"] - 0.04),
                0.1,
                0.8,
                "flat width between shoulder points",
            ),
            ShapeParam(
                "neck_width",
                "m",
                0.16,
                lambda q: min(0.22, q["shoulder_width"] - 0.06),
                0.05,
                0.6,
                "flat neck opening width",
            ),
            ShapeParam("neck_depth", "m", 0.04, 0.14, 0.005, 0.4, "neckline dip"),
        ),
        ("armhole_left", "armhole_right", "hem", "neck"),
        0.027,
        1,
        (0.80, 1.20),
        "sleeveless A-line dress; length along y (side-neck to hem)",
        _dress,
    )
)

_register(
    CategorySpec(
        GarmentCategory.TROUSERS,
        (
            ShapeParam("length", "m", 0.90, 1.10, 0.3, 1.5, "waist to hem"),
            ShapeParam("waist_width", "m", 0.34, 0.44, 0.15, 0.8, "flat waist width"),
            ShapeParam(
                "hip_width",
                "m",
                lambda q: q["waist_width"] + 0.03,
                lambda q: q["waist_width"] + 0.10,
                0.15,
                0.9,
                "flat hip width",
            ),
            ShapeParam("rise", "m", 0.24, 0.32, 0.1, 0.6, "waist to crotch"),
            ShapeParam("crotch_radius", "m", 0.03, 0.045, 0.005, 0.15, "rounding of the crotch"),
            ShapeParam("hem_flare", "m", 0.0, 0.04, -0.1, 0.3, "outer hem beyond the hip line"),
            ShapeParam(
                "hem_width",
                "m",
                0.15,
                lambda q: min(
                    0.24, 0.5 * q["hip_width"] + q["hem_flare"] - q["crotch_radius"] - 0.01
                ),
                0.05,
                0.6,
                "flat width of each leg at the hem",
            ),
        ),
        ("leg_left", "leg_right", "waist"),
        0.026,
        1,
        (0.90, 1.10),
        "long trousers; length along y (waist to hem)",
        _trousers,
    )
)

_register(
    CategorySpec(
        GarmentCategory.UNDERPANTS,
        (
            ShapeParam("width", "m", 0.26, 0.34, 0.12, 0.6, "flat waist width (x extent)"),
            ShapeParam("height", "m", 0.20, 0.27, 0.1, 0.5, "waist to crotch"),
            ShapeParam("crotch_width", "m", 0.06, 0.11, 0.02, 0.3, "flat gusset width"),
            ShapeParam("side_height", "m", 0.04, 0.10, 0.0, 0.4, "side seam length"),
        ),
        ("leg_left", "leg_right", "waist"),
        0.0095,
        0,
        (0.25, 0.35),
        "briefs; width (waist) along x, waist at +y",
        _underpants,
    )
)

_register(
    CategorySpec(
        GarmentCategory.SKIRT,
        (
            ShapeParam("length", "m", 0.40, 0.62, 0.15, 1.4, "waist to hem along the centre"),
            ShapeParam("waist_width", "m", 0.30, 0.42, 0.15, 0.8, "flat waist width (chord)"),
            ShapeParam(
                "hem_width",
                "m",
                lambda q: q["waist_width"] + 0.05,
                lambda q: q["waist_width"] + min(0.5, 1.2 * q["length"]),
                0.17,
                2.5,
                "flat hem width (chord)",
            ),
        ),
        ("hem", "waist"),
        0.02,
        1,
        (0.40, 0.70),
        "flared (A-line) skirt: concentric waist and hem arcs; waist at +y",
        _skirt,
    )
)

_register(
    CategorySpec(
        GarmentCategory.HAT,
        (
            ShapeParam("width", "m", 0.20, 0.30, 0.1, 0.6, "flat width at the opening (x extent)"),
            ShapeParam("height", "m", 0.16, 0.24, 0.08, 0.5, "opening to crown top"),
            ShapeParam("brim_depth", "m", 0.0, 0.06, 0.0, 0.2, "height of the flared brim band"),
            ShapeParam(
                "brim_flare",
                "m",
                0.0,
                lambda q: min(0.04, q["brim_depth"]),
                0.0,
                0.1,
                "brim overhang beyond the crown, each side",
            ),
        ),
        ("head",),
        0.0085,
        0,
        (0.20, 0.30),
        "beanie (brim_depth 0) to bucket hat; crown at +y, head opening at -y",
        _hat,
    )
)

_register(
    CategorySpec(
        GarmentCategory.SCARF,
        (
            ShapeParam("length", "m", 1.20, 1.80, 0.3, 3.0, "end to end (y extent)"),
            ShapeParam("width", "m", 0.15, 0.30, 0.05, 0.8, "flat width (x extent)"),
            ShapeParam("corner_radius", "m", 0.005, 0.03, 0.0, 0.2, "rounding of the corners"),
        ),
        (),
        0.021,
        1,
        (1.20, 1.80),
        "flat two-layer closed strip (a flattened knit tube): no openings; length along y",
        _scarf,
    )
)

_register(
    CategorySpec(
        GarmentCategory.GLOVE,
        (
            ShapeParam("length", "m", 0.22, 0.28, 0.1, 0.5, "wrist edge to middle fingertip"),
            ShapeParam("palm_width", "m", 0.085, 0.11, 0.05, 0.2, "flat palm/cuff width"),
            ShapeParam("finger_length", "m", 0.07, 0.095, 0.03, 0.15, "middle finger length"),
            ShapeParam("finger_gap", "m", 0.007, 0.011, 0.002, 0.03, "gap between fingers"),
            ShapeParam("thumb_length", "m", 0.05, 0.07, 0.02, 0.12, "thumb (lower edge) length"),
            ShapeParam("thumb_width", "m", 0.020, 0.026, 0.01, 0.05, "flat thumb width"),
            ShapeParam("thumb_angle", "deg", 35.0, 55.0, 20.0, 80.0, "thumb axis from +y"),
            ShapeParam(
                "thumb_offset",
                "m",
                0.065,
                0.085,
                0.02,
                0.2,
                "knuckle line to the thumb's lower root",
            ),
        ),
        ("wrist",),
        0.006,
        1,
        (0.22, 0.28),
        "five-finger glove, thumb on +x; wrist at -y, fingers at +y",
        _glove,
    )
)


def spec(category: GarmentCategory | str) -> CategorySpec:
    """The :class:`CategorySpec` of a category (ValueError for unknown names)."""
    return _SPECS[GarmentCategory.parse(category)]


def all_specs() -> tuple[CategorySpec, ...]:
    """Specs of all nine categories in enum order."""
    return tuple(_SPECS[c] for c in GarmentCategory)


def resolve_shape(
    sp: CategorySpec, rng: np.random.Generator, overrides: Mapping[str, float]
) -> dict[str, float]:
    """Draw the shape parameters of ``sp``, applying and validating ``overrides``.

    One uniform number is drawn per parameter in a fixed order whether or not it is
    overridden, so overriding one parameter leaves the others of the same seed unchanged
    (except those whose range depends on it).
    """
    unknown = sorted(set(overrides) - set(sp.param_names))
    if unknown:
        raise ValueError(
            f"{sp.category.value}: unknown shape parameter(s) {', '.join(unknown)}; "
            f"valid: {', '.join(sp.param_names)}"
        )
    out: dict[str, float] = {}
    for param in sp.params:
        u = float(rng.random())
        if param.name in overrides:
            try:
                v = float(overrides[param.name])
            except (TypeError, ValueError):
                raise ValueError(
                    f"{sp.category.value}: shape parameter {param.name} must be a "
                    f"number, got {overrides[param.name]!r}"
                ) from None
            if not (math.isfinite(v) and param.vmin <= v <= param.vmax):
                raise ValueError(
                    f"{sp.category.value}: {param.name}={v:g} {param.unit} outside the valid "
                    f"range [{param.vmin:g}, {param.vmax:g}]"
                )
        else:
            lo, hi = param.sample_range(out)
            v = lo + u * (hi - lo)
        out[param.name] = v
    return out
