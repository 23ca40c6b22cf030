"""Procedural Gaussian street scenes, deterministic from a seed.

`build_street(seed, StreetConfig(...))` returns a `GaussianScene` whose `road_map` carries
what the driving simulation needs (drivable area, lanes, obstacles, spawn points); the
vehicle assets (`vehicle_asset`) also serve for actors added later. `street_map(seed, config)`
gives the same road map and actor boxes without building any Gaussian (cheap: scenarios).
"""

from gsdrive_sim.core.procedural.assets import VEHICLE_STYLES, Asset, asset_size, vehicle_asset
from gsdrive_sim.core.procedural.builder import (
    StreetConfig,
    StreetMap,
    build_street,
    plan_street,
    street_map,
)
from gsdrive_sim.core.procedural.layout import LAYOUTS, CrossSection

__all__ = [
    'LAYOUTS',
    'VEHICLE_STYLES',
    'Asset',
    'CrossSection',
    'StreetConfig',
    'StreetMap',
    'asset_size',
    'build_street',
    'plan_street',
    'street_map',
    'vehicle_asset',
]
