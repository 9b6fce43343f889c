"""Per-category cloth material presets (SI units).

Values are plausible for the fabric each category is usually made of, not measurements:
areal densities from typical fabric weights (g/m^2 / 1000), stretch moduli so that knits are
several times softer than wovens, and bend moduli ordered denim > twill > wool/knit >
shirting > jersey. See :class:`taichi_garment.ClothMaterial` for the meaning of each field.
"""

from __future__ import annotations

import types

from taichi_garment.builder import ClothMaterial
from taichi_garment.garments.patterns import GarmentCategory

_PRESETS = {
    # Cotton single-jersey T-shirt, ~150 g/m^2.
    GarmentCategory.TOP: ClothMaterial(
        density=0.15,
        stretch_stiffness=1.5e4,
        shear_stiffness=1.5e3,
        bend_stiffness=12.0,
        damping=2.0,
        friction=0.5,
        thickness=0.004,
    ),
    # 12 oz denim, ~400 g/m^2: the heaviest and stiffest in bending.
    GarmentCategory.TROUSERS: ClothMaterial(
        density=0.40,
        stretch_stiffness=5.0e4,
        shear_stiffness=5.0e3,
        bend_stiffness=80.0,
        damping=2.0,
        friction=0.6,
        thickness=0.005,
    ),
    # Rib-knit acrylic/wool beanie, ~300 g/m^2, soft in-plane.
    GarmentCategory.HAT: ClothMaterial(
        density=0.30,
        stretch_stiffness=6.0e3,
        shear_stiffness=6.0e2,
        bend_stiffness=25.0,
        damping=2.5,
        friction=0.6,
        thickness=0.006,
    ),
    # Woollen knit scarf, ~280 g/m^2.
    GarmentCategory.SCARF: ClothMaterial(
        density=0.28,
        stretch_stiffness=1.0e4,
        shear_stiffness=1.0e3,
        bend_stiffness=20.0,
        damping=2.5,
        friction=0.6,
        thickness=0.006,
    ),
    # Cotton lawn/poplin dress, ~130 g/m^2, drapey.
    GarmentCategory.DRESS: ClothMaterial(
        density=0.13,
        stretch_stiffness=2.0e4,
        shear_stiffness=1.5e3,
        bend_stiffness=8.0,
        damping=2.0,
        friction=0.45,
        thickness=0.004,
    ),
    # Cotton interlock jersey onesie, ~180 g/m^2.
    GarmentCategory.ONESIE: ClothMaterial(
        density=0.18,
        stretch_stiffness=8.0e3,
        shear_stiffness=8.0e2,
        bend_stiffness=8.0,
        damping=2.0,
        friction=0.5,
        thickness=0.004,
    ),
    # Cotton-elastane underpants, ~170 g/m^2, stretchy.
    GarmentCategory.UNDERPANTS: ClothMaterial(
        density=0.17,
        stretch_stiffness=6.0e3,
        shear_stiffness=6.0e2,
        bend_stiffness=5.0,
        damping=2.0,
        friction=0.5,
        thickness=0.004,
    ),
    # Polyester/cotton twill skirt, ~220 g/m^2.
    GarmentCategory.SKIRT: ClothMaterial(
        density=0.22,
        stretch_stiffness=2.5e4,
        shear_stiffness=2.0e3,
        bend_stiffness=25.0,
        damping=2.0,
        friction=0.4,
        thickness=0.004,
    ),
    # Knit glove, ~300 g/m^2; grippy.
    GarmentCategory.GLOVE: ClothMaterial(
        density=0.30,
        stretch_stiffness=6.0e3,
        shear_stiffness=6.0e2,
        bend_stiffness=15.0,
        damping=2.5,
        friction=0.7,
        thickness=0.004,
    ),
}

#: Read-only view of all presets.
MATERIAL_PRESETS = types.MappingProxyType(_PRESETS)


def material_for(category: GarmentCategory | str) -> ClothMaterial:
    """The :class:`~taichi_garment.ClothMaterial` preset of a category (frozen, shareable)."""
    return _PRESETS[GarmentCategory.parse(category)]
