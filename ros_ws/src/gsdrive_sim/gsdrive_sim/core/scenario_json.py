"""Scenarios as plain JSON, and a log scenario stored in a scene file.

`scenario_to_json` / `scenario_from_json` write and read any `Scenario` (procedural ones
too) as plain JSON types; floats are written as Python floats, so float64 values
round-trip exactly. `attach_log_scenario` stores a scenario in a scene file: its road map
in `GaussianScene.road_map`, the rest in `GaussianScene.metadata['log_scenario']`, which
the sim node's session then drives. `check_scenario` is the shape check both the reader
and `gsdrive_sim.core.log_scenario.scenario_from_frames` apply.
"""

from __future__ import annotations

import dataclasses
import typing

import numpy as np

from gsdrive_sim.core.road_map import OBSTACLE_COLUMNS, Lane, RoadMap
from gsdrive_sim.core.scenario import Scenario, ScenarioConfig
from gsdrive_sim.core.scene import GaussianScene

LOG_SCENARIO_FORMAT = 'gsdrive.log_scenario'
LOG_SCENARIO_VERSION = 1
# Key of the scenario in `GaussianScene.metadata`.
METADATA_KEY = 'log_scenario'


def check_scenario(s: Scenario) -> None:
    """Raise ValueError naming the first field whose shape disagrees with the others."""
    a, rows = len(s.agent_ids), s.log_s_m.shape[0] if np.ndim(s.log_s_m) == 2 else -1
    want = {
        'agent_sizes': (a, 3),
        'agent_desired_speed_mps': (a,),
        'log_s_m': (rows, a),
        'log_speed_mps': (rows, a),
        'log_pose': (rows, a, 3),
        'log_valid': (rows, a),
        'ego_log': (rows, 4),
        'ego_route_s_m': (rows,),
    }
    if rows < 1:
        raise ValueError(f'log_s_m must be [T + 1, A], got shape {list(np.shape(s.log_s_m))}')
    for name, shape in want.items():
        got = np.shape(getattr(s, name))
        if got != shape:
            raise ValueError(
                f'scenario {name} has shape {list(got)}, expected {list(shape)} '
                f'({a} agents, {rows} log rows)'
            )
        if name != 'log_valid' and not np.isfinite(getattr(s, name)).all():
            raise ValueError(f'scenario {name} has NaN/inf')
    if len(s.agent_categories) != a or len(s.agent_paths) != a:
        raise ValueError(
            f'{a} agent ids but {len(s.agent_categories)} categories and '
            f'{len(s.agent_paths)} paths'
        )
    for i, p in enumerate(s.agent_paths):
        if np.ndim(p) != 2 or np.shape(p)[1] != 2 or len(p) < 2:
            raise ValueError(f'agent path {i} must be [P >= 2, 2], got {list(np.shape(p))}')
    r = np.shape(s.route_xy)
    if len(r) != 2 or r[1] != 2 or r[0] < 2:
        raise ValueError(f'route_xy must be [R >= 2, 2], got {list(r)}')
    if not 1 <= s.expert_steps <= rows - 1 or s.time_limit_steps < 1:
        raise ValueError(
            f'expert_steps {s.expert_steps} must be in 1..{rows - 1} and '
            f'time_limit_steps {s.time_limit_steps} >= 1'
        )


def road_map_to_json(m: RoadMap) -> dict:
    """A RoadMap as plain JSON types (exact float64)."""
    return {
        'drivable_polygons': [p.tolist() for p in m.drivable_polygons],
        'lanes': [{**ln.to_json(), 'centreline': ln.centreline.tolist()} for ln in m.lanes],
        'obstacles': m.obstacles.tolist(),
        'obstacle_categories': list(m.obstacle_categories),
        'spawn_points': m.spawn_points.tolist(),
        'spawn_lane_ids': m.spawn_lane_ids.tolist(),
        'spawn_s_m': m.spawn_s_m.tolist(),
        'raster_resolution_m': m.raster_resolution_m,
    }


def road_map_from_json(data: dict) -> RoadMap:
    """The inverse of `road_map_to_json` (ValueError on missing or malformed entries)."""
    try:
        lanes = tuple(
            Lane(
                int(ln['lane_id']),
                int(ln['road_id']),
                np.array(ln['centreline'], float),
                float(ln['width_m']),
                int(ln['left_id']),
                int(ln['right_id']),
                tuple(ln['successors']),
                tuple(ln['predecessors']),
                bool(ln['in_junction']),
                float(ln['speed_limit_mps']),
            )
            for ln in data['lanes']
        )
        return RoadMap(
            tuple(np.array(p, dtype=np.float64) for p in data['drivable_polygons']),
            lanes,
            np.array(data['obstacles'], dtype=np.float64).reshape(-1, len(OBSTACLE_COLUMNS)),
            tuple(str(c) for c in data['obstacle_categories']),
            np.array(data['spawn_points'], dtype=np.float64).reshape(-1, 3),
            np.array(data['spawn_lane_ids'], dtype=np.int64),
            np.array(data['spawn_s_m'], dtype=np.float64),
            float(data['raster_resolution_m']),
        )
    except (KeyError, TypeError) as exc:
        raise ValueError(f'malformed road map JSON ({type(exc).__name__}: {exc})') from exc


def _config_to_json(config: object) -> dict:
    return _json_plain(dataclasses.asdict(config))


def _json_plain(value: object) -> object:
    """Dicts, lists and tuples (as lists) of JSON scalars, recursively."""
    if isinstance(value, dict):
        return {str(k): _json_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_plain(v) for v in value]
    return value


_T = typing.TypeVar('_T')


def _dataclass_from_json(cls: type[_T], data: dict) -> _T:
    """A (nested) config dataclass from `dataclasses.asdict` output with lists for tuples."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue  # a field added since: its default
        value, hint = data[f.name], hints[f.name]
        if dataclasses.is_dataclass(hint):
            value = _dataclass_from_json(hint, value)
        elif isinstance(value, list):
            value = _tuples(value)
        kwargs[f.name] = value
    unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f'{cls.__name__} has no fields {sorted(unknown)}')
    return cls(**kwargs)


def _tuples(value: object) -> object:
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


_ARRAYS: dict[str, type] = {
    'agent_sizes': np.float64,
    'agent_desired_speed_mps': np.float64,
    'log_s_m': np.float64,
    'log_speed_mps': np.float64,
    'log_pose': np.float64,
    'log_valid': np.bool_,
    'ego_log': np.float64,
    'ego_route_s_m': np.float64,
    'route_xy': np.float64,
}
_FLOATS = ('ego_initial_steer_rad', 'ego_desired_speed_mps', 'route_start_s_m', 'goal_s_m')
_INTS = ('seed', 'expert_steps', 'time_limit_steps')


def scenario_to_json(scenario: Scenario, include_road_map: bool = True) -> dict:
    """A scenario as plain JSON types; float64 values round-trip exactly.

    Args:
        scenario: Any scenario (procedural ones too).
        include_road_map: Also write the road map (False where it is stored elsewhere, as
            `attach_log_scenario` does with the scene file's map).

    Returns:
        {'format', 'version', 'config', every Scenario field, ['road_map']}.
    """
    s = scenario
    out: dict = {
        'format': LOG_SCENARIO_FORMAT,
        'version': LOG_SCENARIO_VERSION,
        'config': _config_to_json(s.config),
        'agent_ids': list(s.agent_ids),
        'agent_categories': list(s.agent_categories),
        'agent_paths': [np.asarray(p, dtype=np.float64).tolist() for p in s.agent_paths],
        'removed_agents': [int(i) for i in s.removed_agents],
    }
    for name, dtype in _ARRAYS.items():
        out[name] = np.asarray(getattr(s, name), dtype=dtype).tolist()
    for name in _FLOATS:
        out[name] = float(getattr(s, name))
    for name in _INTS:
        out[name] = int(getattr(s, name))
    if include_road_map:
        out['road_map'] = road_map_to_json(s.road_map)
    return out


def scenario_from_json(data: dict, road_map: RoadMap | None = None) -> Scenario:
    """The scenario of `scenario_to_json` output.

    Args:
        data: The JSON dict.
        road_map: The scenario's road map (e.g. the scene file's); None: the one in `data`.

    Returns:
        The scenario (shapes checked by `check_scenario`).

    Raises:
        ValueError: not a log scenario of a known version, missing or malformed fields, no
            road map in either place, or inconsistent shapes.
    """
    if not isinstance(data, dict) or data.get('format') != LOG_SCENARIO_FORMAT:
        raise ValueError(f'not a {LOG_SCENARIO_FORMAT!r} JSON object')
    version = data.get('version')
    if not isinstance(version, int) or not 1 <= version <= LOG_SCENARIO_VERSION:
        raise ValueError(
            f'unsupported log scenario version {version!r} (this reader knows '
            f'1..{LOG_SCENARIO_VERSION})'
        )
    try:
        if road_map is None:
            if 'road_map' not in data:
                raise ValueError('the log scenario JSON holds no road map and none was given')
            road_map = road_map_from_json(data['road_map'])
        arrays = {name: np.array(data[name], dtype=dtype) for name, dtype in _ARRAYS.items()}
        a = len(data['agent_ids'])
        arrays['agent_sizes'] = arrays['agent_sizes'].reshape(a, 3)
        rows = len(data['ego_log'])
        for name, tail in (
            ('log_s_m', ()),
            ('log_speed_mps', ()),
            ('log_valid', ()),
            ('log_pose', (3,)),
        ):
            arrays[name] = arrays[name].reshape(rows, a, *tail)
        scenario = Scenario(
            config=_dataclass_from_json(ScenarioConfig, data['config']),
            road_map=road_map,
            agent_ids=tuple(str(v) for v in data['agent_ids']),
            agent_categories=tuple(str(v) for v in data['agent_categories']),
            agent_paths=tuple(np.array(p, dtype=np.float64) for p in data['agent_paths']),
            removed_agents=tuple(int(i) for i in data['removed_agents']),
            **arrays,
            **{n: float(data[n]) for n in _FLOATS},
            **{n: int(data[n]) for n in _INTS},
        )
    except (KeyError, TypeError) as exc:
        raise ValueError(f'malformed log scenario JSON ({type(exc).__name__}: {exc})') from exc
    except ValueError as exc:
        raise ValueError(f'malformed log scenario JSON: {exc}') from exc
    check_scenario(scenario)
    return scenario


def attach_log_scenario(scene: GaussianScene, scenario: Scenario) -> GaussianScene:
    """The scene with the scenario's road map and `metadata['log_scenario']` set, ready to
    save: the sim node's session then drives the scenario in it (no seed needed).

    Args:
        scene: A scene whose actor k is agent k (same count and box sizes).
        scenario: The scenario (usually `scenario_from_frames`).

    Returns:
        A new GaussianScene (the same Gaussians; other metadata kept).

    Raises:
        ValueError: the actors do not match the agents.
    """
    sizes = scene.actor_sizes().numpy()
    want = np.asarray(scenario.agent_sizes, dtype=np.float64).reshape(-1, 3)
    if sizes.shape != want.shape or not np.allclose(sizes, want):
        raise ValueError(
            f'scene actors {sizes.tolist()} ({scene.num_actors}) do not match '
            f'the scenario agents {want.tolist()} ({scenario.num_agents}): actor '
            'k must be agent k, with its box size'
        )
    metadata = {**scene.metadata, METADATA_KEY: scenario_to_json(scenario, include_road_map=False)}
    return GaussianScene(scene.background, scene.actors, scenario.road_map, metadata)
