"""Procedural Gaussian street scenes, deterministic from a seed.

`build_street(seed, StreetConfig(...))` returns a `GaussianScene` whose `road_map` carries
what the driving simulation needs (drivable area, lanes, obstacles, spawn points); the
vehicle assets (`vehicle_asset`) also serve for actors added later.
"""

from gsdrive_sim.core.procedural.assets import VEHICLE_STYLES, Asset, vehicle_asset
from gsdrive_sim.core.procedural.builder import StreetConfig, build_street, plan_street
from gsdrive_sim.core.procedural.layout import LAYOUTS, CrossSection

__all__ = ['LAYOUTS', 'VEHICLE_STYLES', 'Asset', 'CrossSection', 'StreetConfig',
           'build_street', 'plan_street', 'vehicle_asset']
