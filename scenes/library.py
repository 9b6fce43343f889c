"""The built-in scenes of the paper: washer, sofa, basket. Each is only data."""

from __future__ import annotations

from scenes.config import (
    Approach,
    BoxRegion,
    CameraConfig,
    CylinderRegion,
    FixtureKind,
    LoadingConfig,
    RetrievalConfig,
    SceneConfig,
    SpawnConfig,
    register,
)
from scenes.fixtures import BasketGeometry, SofaGeometry, WasherGeometry

_W = WasherGeometry()
_S = SofaGeometry()
_B = BasketGeometry()
# Where the upright drum stands while it is loaded (well away from the washer's cabinet).
_LOADING_DRUM = (0.0, 0.0, _W.drum_depth / 2 + 0.05)


@register("washer")
def washer() -> SceneConfig:
    cx, cy, cz = _W.drum_center
    return SceneConfig(
        name="washer",
        fixture=FixtureKind.WASHER,
        # The paper's camera: in front of the door, pitched down 22 deg. A 22 deg field of
        # view frames the door opening and the cabinet around it.
        camera=CameraConfig(position=(-1.70, 0.0, 1.225), pitch_deg=22.0, fov_y_deg=22.0),
        spawn=SpawnConfig(
            center=(0.0, 0.0, 0.0),
            jitter_xy=0.03,
            drop_gap=0.05,
            tilt_deg=(75.0, 90.0),
            min_drop_height=_W.drum_depth + 0.15,
        ),  # fmt: skip
        loading=LoadingConfig(
            pivot=_LOADING_DRUM, axis=(0.0, 1.0, 0.0), angle_deg=-90.0, target=_W.drum_center
        ),
        # The drum and the door tunnel, up to the cabinet's front face at x = 0.
        pile_region=CylinderRegion(
            center=(cx / 2 + _W.drum_depth / 4, cy, cz),
            axis=(1.0, 0.0, 0.0),
            radius=_W.drum_radius + 0.01,
            half_length=cx / 2 + _W.drum_depth / 4,
        ),  # fmt: skip
        retrieval=RetrievalConfig(
            approach=Approach.CAMERA_RAY,
            # Back to the drum axis, out through the door, lift to 0.85 m, carry aside.
            waypoints=((None, cy, cz), (-0.35, cy, cz), (-0.35, cy, 0.85), (-0.6, 0.6, 0.85)),
            target_region=BoxRegion(lo=(-1.5, 0.2, -0.01), hi=(-0.05, 1.5, 1.5)),
        ),
        fixture_friction=0.5,
        garment_scale=0.5,
        max_outside_fraction=0.05,
    )


@register("sofa")
def sofa() -> SceneConfig:
    d, w, h = _S.seat_depth, _S.width, _S.seat_height
    return SceneConfig(
        name="sofa",
        fixture=FixtureKind.SOFA,
        camera=CameraConfig(
            position=(d / 2, 0.0, 2.2),
            yaw_deg=0.0,
            pitch_deg=90.0,
            width=640,
            height=480,
            fov_y_deg=50.0,
        ),  # fmt: skip
        spawn=SpawnConfig(
            center=(d / 2, 0.0, h),
            jitter_xy=0.1,
            drop_gap=0.05,
            tilt_deg=(0.0, 40.0),
            min_drop_height=h + 0.1,
        ),  # fmt: skip
        # On the sofa: seat, armrests and backrest, and hanging over the front edge, but
        # clear of the floor.
        pile_region=BoxRegion(
            lo=(-0.3, -w / 2 - _S.arm_width, 0.05),
            hi=(d + _S.back_depth, w / 2 + _S.arm_width, 1.6),
        ),
        retrieval=RetrievalConfig(
            approach=Approach.TOP_DOWN,
            # Lift to 1.05 m, carry over a basket beside the sofa, release.
            waypoints=((None, None, 1.05), (-0.5, -1.3, 1.05)),
            target_region=BoxRegion(lo=(-0.85, -1.65, -0.01), hi=(-0.15, -0.95, 1.2)),
        ),
        fixture_friction=0.8,
    )


@register("basket")
def basket() -> SceneConfig:
    sx, sy, sz = _B.size
    return SceneConfig(
        name="basket",
        fixture=FixtureKind.BASKET,
        camera=CameraConfig(
            position=(0.0, 0.0, 1.6), pitch_deg=90.0, width=640, height=480, fov_y_deg=40.0
        ),
        spawn=SpawnConfig(
            center=(0.0, 0.0, 0.0),
            jitter_xy=0.04,
            drop_gap=0.05,
            tilt_deg=(70.0, 90.0),
            min_drop_height=sz + 0.1,
        ),  # fmt: skip
        # Garments may hang over the rim: the footprint plus a hand's width counts as inside.
        pile_region=BoxRegion(
            lo=(-sx / 2 - 0.05, -sy / 2 - 0.05, 0.0), hi=(sx / 2 + 0.05, sy / 2 + 0.05, 1.0)
        ),
        retrieval=RetrievalConfig(
            approach=Approach.TOP_DOWN,
            # Lift to 1.1 m, carry over a washer standing beside the basket, release.
            waypoints=((None, None, 1.1), (0.9, 0.0, 1.1)),
            target_region=BoxRegion(lo=(0.55, -0.45, -0.01), hi=(1.25, 0.45, 1.3)),
        ),
        fixture_friction=0.5,
        # At 0.8 a dress, trousers or scarf often hung over the rim: seeds 0-6 needed 2-6
        # pile attempts and seed 7 had none acceptable in 14. At 0.7 seeds 0-9 need 1-4,
        # and seed 5 needs 7 (dress and trousers still overhang), hence 10 attempts
        # (README "Scenes").
        garment_scale=0.7,
        max_outside_fraction=0.03,
        max_pile_attempts=10,
    )
