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

from taichi_garment.garments import outlines
from taichi_garment.garments.outlines import Pattern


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


@dataclasses.dataclass(frozen=True, kw_only=True)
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
    # Unless given, the generator replaces the sampled value by
    # generate.default_layer_gap(resolution) = max(12 mm, 1.2 x resolution).
    ShapeParam(
        name="layer_gap",
        unit="m",
        low=0.012,
        high=0.012,
        vmin=0.0,
        vmax=0.1,
        doc="rest separation of front and back layers away from seams",
    ),
)


@dataclasses.dataclass(frozen=True, kw_only=True)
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


# ---------------------------------------------------------------- parameter tables


def _upper_params(
    *,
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
        ShapeParam(
            name="length",
            unit="m",
            low=length_range[0],
            high=length_range[1],
            vmin=0.2,
            vmax=1.5,
            doc="side-neck point to lowest hem",
        ),
        ShapeParam(
            name="width",
            unit="m",
            low=width_range[0],
            high=width_range[1],
            vmin=0.15,
            vmax=1.0,
            doc="flat chest width",
        ),
        ShapeParam(
            name="armhole_depth",
            unit="m",
            low=armhole[0],
            high=armhole[1],
            vmin=0.05,
            vmax=0.5,
            doc="shoulder point to underarm",
        ),
        ShapeParam(
            name="shoulder_drop",
            unit="m",
            low=drop[0],
            high=drop[1],
            vmin=0.0,
            vmax=0.15,
            doc="side-neck point to shoulder point",
        ),
        ShapeParam(
            name="sleeve_length",
            unit="m",
            low=sleeve_range[0],
            high=sleeve_range[1],
            vmin=0.04,
            vmax=0.9,
            doc="shoulder to cuff",
        ),
        ShapeParam(
            name="sleeve_width",
            unit="m",
            low=sleeve_w[0],
            high=sleeve_w[1],
            vmin=0.04,
            vmax=0.3,
            doc="flat cuff width",
        ),
        ShapeParam(
            name="sleeve_angle",
            unit="deg",
            low=lambda q: min(8.0, outlines.max_sleeve_angle(dict(q, sleeve_angle=0.0), top(q))),
            high=lambda q: min(45.0, outlines.max_sleeve_angle(dict(q, sleeve_angle=0.0), top(q))),
            vmin=0.0,
            vmax=60.0,
            doc="sleeve axis below horizontal",
        ),
        ShapeParam(
            name="neck_width",
            unit="m",
            low=neck_w[0],
            high=neck_w[1],
            vmin=0.05,
            vmax=0.5,
            doc="flat neck opening width",
        ),
        ShapeParam(
            name="neck_depth",
            unit="m",
            low=neck_d[0],
            high=neck_d[1],
            vmin=0.005,
            vmax=0.3,
            doc="neckline dip below side-neck",
        ),
    )


def _length(q):
    return q["length"]


_SPECS: dict[GarmentCategory, CategorySpec] = {}


def _register(spec: CategorySpec) -> None:
    _SPECS[spec.category] = dataclasses.replace(spec, params=spec.params + COMMON_PARAMS)


_register(
    CategorySpec(
        category=GarmentCategory.TOP,
        params=_upper_params(
            length_range=(0.60, 0.75),
            width_range=(0.44, 0.56),
            sleeve_range=(0.14, 0.62),
            sleeve_w=(0.11, 0.16),
            armhole=(0.20, 0.25),
            drop=(0.03, 0.06),
            neck_w=(0.16, 0.21),
            neck_d=(0.02, 0.08),
            top=_length,
        ),
        openings=("neck", "sleeve_left", "sleeve_right", "waist"),
        default_resolution=0.024,
        size_axis=1,
        size_range=(0.60, 0.75),
        description="adult T-shirt/long-sleeve top; length along y (side-neck to hem)",
        build=outlines.top,
    )
)

_register(
    CategorySpec(
        category=GarmentCategory.ONESIE,
        params=_upper_params(
            length_range=(0.50, 0.80),
            width_range=(0.26, 0.36),
            sleeve_range=(0.08, 0.32),
            sleeve_w=(0.07, 0.10),
            armhole=(0.10, 0.14),
            drop=(0.01, 0.03),
            neck_w=(0.09, 0.13),
            neck_d=(0.015, 0.04),
            top=_length,
        )
        + (
            ShapeParam(
                name="leg_length",
                unit="m",
                low=0.06,
                high=lambda q: 0.40 * q["length"],
                vmin=0.03,
                vmax=0.6,
                doc="crotch to leg hem",
            ),
            ShapeParam(
                name="leg_width",
                unit="m",
                low=0.08,
                high=lambda q: min(0.12, 0.5 * q["width"] - 0.05),
                vmin=0.03,
                vmax=0.4,
                doc="flat leg hem width",
            ),
            ShapeParam(
                name="crotch_radius",
                unit="m",
                low=0.025,
                high=0.035,
                vmin=0.005,
                vmax=0.1,
                doc="rounding of the crotch",
            ),
        ),
        openings=("leg_left", "leg_right", "neck", "sleeve_left", "sleeve_right"),
        default_resolution=0.016,
        size_axis=1,
        size_range=(0.50, 0.80),
        description=(
            "baby/child romper (size ~3 months to 4 years): sleeves and legs; length along y"
        ),
        build=outlines.onesie,
    )
)

_register(
    CategorySpec(
        category=GarmentCategory.DRESS,
        params=(
            ShapeParam(
                name="length",
                unit="m",
                low=0.80,
                high=1.20,
                vmin=0.4,
                vmax=1.8,
                doc="side-neck point to hem",
            ),
            ShapeParam(
                name="bust_width",
                unit="m",
                low=0.38,
                high=0.48,
                vmin=0.2,
                vmax=0.8,
                doc="flat width at the underarm",
            ),
            ShapeParam(
                name="waist_width",
                unit="m",
                low=0.32,
                high=lambda q: q["bust_width"],
                vmin=0.15,
                vmax=0.8,
                doc="flat width at the waist",
            ),
            ShapeParam(
                name="hem_width",
                unit="m",
                low=lambda q: q["bust_width"],
                high=lambda q: q["bust_width"] + 0.45,
                vmin=0.2,
                vmax=2.0,
                doc="flat width at the hem (flare)",
            ),
            ShapeParam(
                name="bodice_length",
                unit="m",
                low=0.34,
                high=0.42,
                vmin=0.15,
                vmax=0.8,
                doc="side-neck point to waist",
            ),
            ShapeParam(
                name="armhole_depth",
                unit="m",
                low=0.17,
                high=0.22,
                vmin=0.05,
                vmax=0.5,
                doc="shoulder point to underarm",
            ),
            ShapeParam(
                name="shoulder_drop",
                unit="m",
                low=0.03,
                high=0.05,
                vmin=0.0,
                vmax=0.15,
                doc="side-neck to shoulder point",
            ),
            ShapeParam(
                name="shoulder_width",
                unit="m",
                low=0.28,
                high=lambda q: min(0.36, q["bust_width"] - 0.04),
                vmin=0.1,
                vmax=0.8,
                doc="flat width between shoulder points",
            ),
            ShapeParam(
                name="neck_width",
                unit="m",
                low=0.16,
                high=lambda q: min(0.22, q["shoulder_width"] - 0.06),
                vmin=0.05,
                vmax=0.6,
                doc="flat neck opening width",
            ),
            ShapeParam(
                name="neck_depth",
                unit="m",
                low=0.04,
                high=0.14,
                vmin=0.005,
                vmax=0.4,
                doc="neckline dip",
            ),
        ),
        openings=("armhole_left", "armhole_right", "hem", "neck"),
        default_resolution=0.027,
        size_axis=1,
        size_range=(0.80, 1.20),
        description="sleeveless A-line dress; length along y (side-neck to hem)",
        build=outlines.dress,
    )
)

_register(
    CategorySpec(
        category=GarmentCategory.TROUSERS,
        params=(
            ShapeParam(
                name="length", unit="m", low=0.90, high=1.10, vmin=0.3, vmax=1.5, doc="waist to hem"
            ),
            ShapeParam(
                name="waist_width",
                unit="m",
                low=0.34,
                high=0.44,
                vmin=0.15,
                vmax=0.8,
                doc="flat waist width",
            ),
            ShapeParam(
                name="hip_width",
                unit="m",
                low=lambda q: q["waist_width"] + 0.03,
                high=lambda q: q["waist_width"] + 0.10,
                vmin=0.15,
                vmax=0.9,
                doc="flat hip width",
            ),
            ShapeParam(
                name="rise",
                unit="m",
                low=0.24,
                high=0.32,
                vmin=0.1,
                vmax=0.6,
                doc="waist to crotch",
            ),
            ShapeParam(
                name="crotch_radius",
                unit="m",
                low=0.03,
                high=0.045,
                vmin=0.005,
                vmax=0.15,
                doc="rounding of the crotch",
            ),
            ShapeParam(
                name="hem_flare",
                unit="m",
                low=0.0,
                high=0.04,
                vmin=-0.1,
                vmax=0.3,
                doc="outer hem beyond the hip line",
            ),
            ShapeParam(
                name="hem_width",
                unit="m",
                low=0.15,
                high=lambda q: min(
                    0.24, 0.5 * q["hip_width"] + q["hem_flare"] - q["crotch_radius"] - 0.01
                ),
                vmin=0.05,
                vmax=0.6,
                doc="flat width of each leg at the hem",
            ),
        ),
        openings=("leg_left", "leg_right", "waist"),
        default_resolution=0.026,
        size_axis=1,
        size_range=(0.90, 1.10),
        description="long trousers; length along y (waist to hem)",
        build=outlines.trousers,
    )
)

_register(
    CategorySpec(
        category=GarmentCategory.UNDERPANTS,
        params=(
            ShapeParam(
                name="width",
                unit="m",
                low=0.26,
                high=0.34,
                vmin=0.12,
                vmax=0.6,
                doc="flat waist width (x extent)",
            ),
            ShapeParam(
                name="height",
                unit="m",
                low=0.20,
                high=0.27,
                vmin=0.1,
                vmax=0.5,
                doc="waist to crotch",
            ),
            ShapeParam(
                name="crotch_width",
                unit="m",
                low=0.06,
                high=0.11,
                vmin=0.02,
                vmax=0.3,
                doc="flat gusset width",
            ),
            ShapeParam(
                name="side_height",
                unit="m",
                low=0.04,
                high=0.10,
                vmin=0.0,
                vmax=0.4,
                doc="side seam length",
            ),
        ),
        openings=("leg_left", "leg_right", "waist"),
        default_resolution=0.0095,
        size_axis=0,
        size_range=(0.25, 0.35),
        description="briefs; width (waist) along x, waist at +y",
        build=outlines.underpants,
    )
)

_register(
    CategorySpec(
        category=GarmentCategory.SKIRT,
        params=(
            ShapeParam(
                name="length",
                unit="m",
                low=0.40,
                high=0.62,
                vmin=0.15,
                vmax=1.4,
                doc="waist to hem along the centre",
            ),
            ShapeParam(
                name="waist_width",
                unit="m",
                low=0.30,
                high=0.42,
                vmin=0.15,
                vmax=0.8,
                doc="flat waist width (chord)",
            ),
            ShapeParam(
                name="hem_width",
                unit="m",
                low=lambda q: q["waist_width"] + 0.05,
                high=lambda q: q["waist_width"] + min(0.5, 1.2 * q["length"]),
                vmin=0.17,
                vmax=2.5,
                doc="flat hem width (chord)",
            ),
        ),
        openings=("hem", "waist"),
        default_resolution=0.02,
        size_axis=1,
        size_range=(0.40, 0.70),
        description="flared (A-line) skirt: concentric waist and hem arcs; waist at +y",
        build=outlines.skirt,
    )
)

_register(
    CategorySpec(
        category=GarmentCategory.HAT,
        params=(
            ShapeParam(
                name="width",
                unit="m",
                low=0.20,
                high=0.30,
                vmin=0.1,
                vmax=0.6,
                doc="flat width at the opening (x extent)",
            ),
            ShapeParam(
                name="height",
                unit="m",
                low=0.16,
                high=0.24,
                vmin=0.08,
                vmax=0.5,
                doc="opening to crown top",
            ),
            ShapeParam(
                name="brim_depth",
                unit="m",
                low=0.0,
                high=0.06,
                vmin=0.0,
                vmax=0.2,
                doc="height of the flared brim band",
            ),
            ShapeParam(
                name="brim_flare",
                unit="m",
                low=0.0,
                high=lambda q: min(0.04, q["brim_depth"]),
                vmin=0.0,
                vmax=0.1,
                doc="brim overhang beyond the crown, each side",
            ),
        ),
        openings=("head",),
        default_resolution=0.0085,
        size_axis=0,
        size_range=(0.20, 0.30),
        description="beanie (brim_depth 0) to bucket hat; crown at +y, head opening at -y",
        build=outlines.hat,
    )
)

_register(
    CategorySpec(
        category=GarmentCategory.SCARF,
        params=(
            ShapeParam(
                name="length",
                unit="m",
                low=1.20,
                high=1.80,
                vmin=0.3,
                vmax=3.0,
                doc="end to end (y extent)",
            ),
            ShapeParam(
                name="width",
                unit="m",
                low=0.15,
                high=0.30,
                vmin=0.05,
                vmax=0.8,
                doc="flat width (x extent)",
            ),
            ShapeParam(
                name="corner_radius",
                unit="m",
                low=0.005,
                high=0.03,
                vmin=0.0,
                vmax=0.2,
                doc="rounding of the corners",
            ),
        ),
        openings=(),
        default_resolution=0.021,
        size_axis=1,
        size_range=(1.20, 1.80),
        description=(
            "flat two-layer closed strip (a flattened knit tube): no openings; length along y"
        ),
        build=outlines.scarf,
    )
)

_register(
    CategorySpec(
        category=GarmentCategory.GLOVE,
        params=(
            ShapeParam(
                name="length",
                unit="m",
                low=0.22,
                high=0.28,
                vmin=0.1,
                vmax=0.5,
                doc="wrist edge to middle fingertip",
            ),
            ShapeParam(
                name="palm_width",
                unit="m",
                low=0.085,
                high=0.11,
                vmin=0.05,
                vmax=0.2,
                doc="flat palm/cuff width",
            ),
            ShapeParam(
                name="finger_length",
                unit="m",
                low=0.07,
                high=0.095,
                vmin=0.03,
                vmax=0.15,
                doc="middle finger length",
            ),
            ShapeParam(
                name="finger_gap",
                unit="m",
                low=0.007,
                high=0.011,
                vmin=0.002,
                vmax=0.03,
                doc="gap between fingers",
            ),
            ShapeParam(
                name="thumb_length",
                unit="m",
                low=0.05,
                high=0.07,
                vmin=0.02,
                vmax=0.12,
                doc="thumb (lower edge) length",
            ),
            ShapeParam(
                name="thumb_width",
                unit="m",
                low=0.020,
                high=0.026,
                vmin=0.01,
                vmax=0.05,
                doc="flat thumb width",
            ),
            ShapeParam(
                name="thumb_angle",
                unit="deg",
                low=35.0,
                high=55.0,
                vmin=20.0,
                vmax=80.0,
                doc="thumb axis from +y",
            ),
            ShapeParam(
                name="thumb_offset",
                unit="m",
                low=0.065,
                high=0.085,
                vmin=0.02,
                vmax=0.2,
                doc="knuckle line to the thumb's lower root",
            ),
        ),
        openings=("wrist",),
        default_resolution=0.006,
        size_axis=1,
        size_range=(0.22, 0.28),
        description="five-finger glove, thumb on +x; wrist at -y, fingers at +y",
        build=outlines.glove,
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
