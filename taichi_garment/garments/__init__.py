"""Procedural and imported garments for taichi-garment (SI units: m, kg, s).

Nine GarmentPile categories (:class:`GarmentCategory`) are generated from 2-D sewing
patterns: the flat outline is resampled at the target edge length, filled with a jittered
hex grid and triangulated (conforming Delaunay), then stacked as a front (+z) and a back
(-z) layer that share their vertices along the sewn part of the outline. Unsewn parts become
the openings (boundary loops) a body would go through. Away from seams the layers are
``layer_gap`` apart (default max(12 mm, 1.2 x edge length), more than the engine's cloth
contact distance so the layers collide with each other), tapering to 0 at the seams over
max(10 mm, one edge length), like a slightly inflated flat garment.

Canonical pose: flat in x-y, bounding box centred at the origin, front layer up (+z), the
garment's "up" as worn along +y (neck/waist/crown/fingers at +y); "_left" is -x.

Openings per category: top: neck, sleeve_left/right, waist; dress: neck, armhole_left/right,
hem; onesie: neck, sleeve_left/right, leg_left/right; trousers and underpants: waist,
leg_left/right; skirt: waist, hem; hat: head; glove: wrist; scarf: none (a closed
two-layer strip, like a flattened knit tube).

Entry points::

    from taichi_garment.garments import make_garment, load_garment, material_for
    top = make_garment("top", seed=3)                  # GarmentMesh, ~1,500 particles
    jeans = make_garment("trousers", seed=0, hem_width=0.2, resolution=0.03)
    raw = load_garment("clothesnet/tshirt.obj")        # scale="auto" fixes cm-sized files
"""

from taichi_garment.garments.drop import DropResult, drop_on_floor, place_for_drop
from taichi_garment.garments.generate import (
    check_topology,
    default_layer_gap,
    default_resolution,
    make_garment,
)
from taichi_garment.garments.importer import (
    GarmentImportError,
    auto_scale_factor,
    load_garment,
    subdivide_to_edge,
)
from taichi_garment.garments.materials import MATERIAL_PRESETS, material_for
from taichi_garment.garments.mesh import BoundaryLoop, GarmentMesh, ImportReport
from taichi_garment.garments.patterns import (
    CategorySpec,
    GarmentCategory,
    ShapeParam,
    all_specs,
    spec,
)

__all__ = [
    "MATERIAL_PRESETS",
    "BoundaryLoop",
    "CategorySpec",
    "DropResult",
    "GarmentCategory",
    "GarmentImportError",
    "GarmentMesh",
    "ImportReport",
    "ShapeParam",
    "all_specs",
    "auto_scale_factor",
    "check_topology",
    "default_layer_gap",
    "default_resolution",
    "drop_on_floor",
    "load_garment",
    "make_garment",
    "material_for",
    "place_for_drop",
    "spec",
    "subdivide_to_edge",
]
