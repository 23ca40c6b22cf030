"""Closed-loop evaluation in-process: drivers drive procedural scenes, metrics per method.

    python -m training.closed_loop --split val --count 20 --checkpoint runs/il_small/last.pt \
        --out reports/il_small/closed_loop_val.json

Every method drives the same scenes (`split` seeds) through the batched simulator core, one
episode per scene and agent mode, to the episode's end; each episode becomes an `EpisodeLog`
and `training.driving_metrics` scores it (ER, DS, MA, LC, MAJ, MSA, CR, SR, comfort). The
methods:

- `planner`: the privileged expert that plans from the current state (route following and
  IDM against the current agents and obstacles, `gsdrive_sim.core.expert`; DAgger's
  labeller), the upper bound from any state;
- `snapped_planner`: the planner rounded to its nearest anchor pair each step;
- `expert`: the log expert (it replays the scenario's logged speed schedule: right on the
  log only);
- `snapped_expert`: the log expert rounded to its nearest anchor pair each step (what the
  action space lets a perfect imitator do);
- `constant_velocity`: keep the current speed and follow the route (pure pursuit; blind to
  agents), the lane-keeping lower bound;
- `stop`: brake and stand still (what the reward must not pay for);
- `policy` (with `--checkpoint`): the learned policy driving from the six rendered cameras,
  detections, ego state and route, its observation built by the same function the policy
  node uses (`observation_from_core` on `Simulator.ego_state / route / detections`).

Settings (ODE steps, CFG scale) are chosen on the validation split; the test split is for
the final tables, driven on 200 distinct test scenes (`--split test --count 200`).

A scene's two agent modes nearly always end the same way, so 2 x N episodes are about N
independent samples. Every method is therefore also compared with a reference (`--reference`,
default `constant_velocity`) and with `policy`, pair by pair on the same scenes
(`training.paired_stats`): the report's `paired.against.<reference>.<method>` holds, over
all episodes (resampling scenes, with `n_scenes` and `n_episodes`), `sr`, `cr` and `er`,
each `{mean, ref_mean, diff, lo, hi}` (diff = method - reference, [lo, hi] its 95 %
bootstrap interval) with McNemar's exact `mcnemar_p` for SR and CR, and the same per agent
mode under `modes.<mode>`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import tyro
from tqdm import tqdm

from gsdrive_msgs_py.core import (
    Camera,
    CameraRig,
    Detections,
    EgoState,
    Route,
    check_grid_hash,
    nuscenes_rig,
)
from gsdrive_msgs_py.ros import codecs
from gsdrive_policy.core.checkpoint import load_checkpoint
from gsdrive_policy.core.observation import observation_from_core
from gsdrive_policy.core.policy import GSDrivePolicy
from gsdrive_sim.core.drive import (
    Driver,
    EpisodeTrace,
    constant_velocity_driver,
    expert_driver,
    planner_driver,
    run_episodes,
    snapped_driver,
    snapped_planner_driver,
    stop_driver,
)
from gsdrive_sim.core.scenario import ScenarioConfig, cached_scenario, split_seeds
from gsdrive_sim.core.sim import SimConfig, Simulator
from gsdrive_sim.core.state import SimState
from training.driving_metrics import EpisodeLog, EpisodeMetrics, aggregate, episode_metrics
from training.paired_stats import (
    BootstrapConfig,
    Outcomes,
    format_interval,
    outcomes_from_rows,
    paired_comparison,
    paired_table,
)

log = logging.getLogger('training.closed_loop')

# Columns of the report: (aggregate key, header, format).
TABLE = (
    ('episode_reward', 'ER', '{:.2f}'),
    ('mean_speed_mps', 'DS [m/s]', '{:.2f}'),
    ('max_abs_accel_mps2', 'MA [m/s^2]', '{:.2f}'),
    ('lane_changes', 'LC', '{:.2f}'),
    ('max_abs_jerk_mps3', 'MAJ [m/s^3]', '{:.2f}'),
    ('msa_motion_rad', 'MSA [rad]', '{:.3f}'),
    ('max_steer_rad', 'max steer [rad]', '{:.3f}'),
    ('collision_rate', 'CR', '{:.2f}'),
    ('success_rate', 'SR', '{:.2f}'),
    ('comfortable_fraction', 'comfortable', '{:.2f}'),
)


def trace_to_log(trace: EpisodeTrace) -> EpisodeLog:
    """The simulator's episode as the metrics' input (events per transition)."""
    ev = trace.events
    return EpisodeLog(
        t_s=trace.t_s,
        x_m=trace.x_m,
        y_m=trace.y_m,
        yaw_rad=trace.yaw_rad,
        speed_mps=trace.speed_mps,
        yaw_rate_rps=trace.yaw_rate_rps,
        steer_rad=trace.steer_rad,
        reward=trace.reward,
        collided=ev['collided_dynamic'] | ev['collided_static'],
        off_road=ev['off_road'] | ev['deviated'] | ev['wrong_way'],
        route_complete=ev['route_complete'],
        time_limit=ev['time_limit'],
        route_xy=trace.route_xy,
    )


def policy_driver(
    policy: GSDrivePolicy,
    rig: CameraRig,
    cfg_scale: float | None = None,
    ode_steps: int | None = None,
    backend: str = 'auto',
    wire: bool = False,
) -> Driver:
    """The learned policy: render the rig, build the node's observation, act greedily.

    The chosen anchor pair is executed as the sim node executes an `AnchorAction`: its
    waypoint on the sim's grid (float64), not the policy's float32 copy of the anchors.
    With `wire`, the ego state, route, detections and rig first go through the contract's
    messages and back (`as_received`), so the observation is the policy node's to the bit
    (quaternions round the yaw and the camera rotations): the ROS loop and this driver
    then take the same actions, which `make demo` checks.

    Raises (when driving):
        AnchorGridMismatch: The policy's anchor grid is not the simulator's.
    """
    device = next(policy.parameters()).device
    grid_hash = policy.cfg.grid.hash

    def drive(sim: Simulator, state: SimState) -> torch.Tensor:
        check_grid_hash(grid_hash, sim.config.anchor_grid, f'policy {policy.cfg.name!r}')
        actions = []
        for b in range(state.batch_size):
            images = None
            if policy.cfg.use_images:
                images = list(sim.render_rgb8(state, rig, b, backend))
            inputs = (sim.ego_state(state, b), sim.route(state, b), sim.detections(state, b), rig)
            ego, route, dets, cam_rig = as_received(*inputs) if wire else inputs
            obs = observation_from_core(images, cam_rig, ego, route, dets, policy.cfg, device)
            out = policy.act(obs, cfg_scale=cfg_scale, ode_steps=ode_steps)
            actions.append([int(out.action_x[0]), int(out.action_y[0])])
        return sim.waypoint_from_action(np.array(actions)).to(sim.device)

    return drive


def as_received(
    ego: EgoState, route: Route, detections: Detections, rig: CameraRig
) -> tuple[EgoState, Route, Detections, CameraRig]:
    """The inputs as the policy node decodes them from the sim node's messages (Odometry,
    Path, AgentDetectionArray, CameraInfo + CameraRig), in memory (float64 fields survive
    CDR unchanged, so no serialisation is needed). A route with road edges keeps them, as
    the two edge Paths a road-edge policy's node joins to the route (`route_with_edges`)."""
    ego = codecs.ego_from_odometry(codecs.ego_to_odometry(ego))
    plain = codecs.route_from_path(codecs.route_to_path(route))
    route = (
        codecs.route_with_edges(plain, *codecs.route_edges_to_paths(route))
        if route.has_edges
        else plain
    )
    detections = codecs.detections_from_msg(codecs.detections_to_msg(detections))
    extrinsics = codecs.rig_from_msg(codecs.rig_to_msg(rig, ego.stamp_ns))
    cams = []
    for cam, ext in zip(rig.cameras, extrinsics.cameras, strict=True):
        intr, _ = codecs.intrinsics_from_camera_info(
            codecs.camera_info_to_msg(cam.intrinsics, ego.stamp_ns, cam.frame_id)
        )
        cams.append(Camera(cam.name, cam.frame_id, intr, ext.T_ego_camera))
    return ego, route, detections, CameraRig(tuple(cams))


REFERENCE_DRIVERS: dict[str, Driver] = {
    'planner': planner_driver,
    'snapped_planner': snapped_planner_driver,
    'expert': expert_driver,
    'snapped_expert': snapped_driver,
    'constant_velocity': constant_velocity_driver,
    'stop': stop_driver,
}


@dataclass(frozen=True)
class EpisodeResult:
    """One method's episode on one scene: the scene, its agent mode, trace and metrics."""

    method: str
    scene_seed: int
    reactive: bool
    trace: EpisodeTrace
    metrics: EpisodeMetrics


def evaluate_methods(
    drivers: dict[str, Driver],
    seeds: Sequence[int],
    reactive_modes: Sequence[bool] = (False, True),
    sim_config: SimConfig | None = None,
    scenario_config: ScenarioConfig | None = None,
    device: str = 'cpu',
    progress: bool = False,
) -> list[EpisodeResult]:
    """Every driver on every scene and agent mode, one episode each (reset seed 0)."""
    sim_config = sim_config or SimConfig()
    scenario_config = scenario_config or ScenarioConfig()
    results = []
    jobs = [(s, r) for r in reactive_modes for s in seeds]
    for seed, reactive in tqdm(jobs, desc='scenes', disable=not progress):
        scenario = cached_scenario(int(seed), scenario_config)
        sim = Simulator(
            scenario, dataclasses.replace(sim_config, reactive_agents=reactive), device
        )
        for name, driver in drivers.items():
            trace = run_episodes(sim, driver)[0]
            results.append(
                EpisodeResult(
                    name, int(seed), reactive, trace, episode_metrics(trace_to_log(trace))
                )
            )
    return results


def summarise(results: Sequence[EpisodeResult]) -> dict:
    """Per method (and per agent mode): the aggregated metrics and mean return."""
    out: dict = {}
    for name in dict.fromkeys(r.method for r in results):
        mine = [r for r in results if r.method == name]
        entry = {'all': aggregate([r.metrics for r in mine])}
        for reactive in (False, True):
            part = [r.metrics for r in mine if r.reactive == reactive]
            if part:
                entry['reactive' if reactive else 'log_replay'] = aggregate(part)
        out[name] = entry
    return out


# aggregate keys with a paired difference -> `paired_stats` metric names.
PAIRED_KEYS = {'episode_reward': 'er', 'collision_rate': 'cr', 'success_rate': 'sr'}


def markdown_table(
    summary: dict, part: str = 'all', against: dict | None = None, reference: str | None = None
) -> str:
    """Methods x metrics, the means over episodes.

    Args:
        summary: `summarise`'s result.
        part: 'all' or an agent mode.
        against: `paired['against'][reference]` ({method: comparison}): ER, CR and SR cells
            then carry the 95 % interval of the difference to `reference` (mean
            [lo, hi]), the reference's own row is marked.
        reference: The reference's name (with `against`).
    """
    headers = [
        h + (f' [diff vs {reference}]' if against is not None and k in PAIRED_KEYS else '')
        for k, h, _ in TABLE
    ]
    rows = ['| method | ' + ' | '.join(headers) + ' |', '|' + '---|' * (len(TABLE) + 1)]
    for name, entry in summary.items():
        agg = entry[part]
        cells = []
        for k, _, fmt in TABLE:
            cell = fmt.format(agg[k]) if agg.get(k) is not None else '-'
            if against is not None and k in PAIRED_KEYS and cell != '-':
                if name == reference:
                    cell += ' (ref)'
                elif name in against:
                    cmp = against[name] if part == 'all' else against[name]['modes'].get(part)
                    if cmp is not None:
                        cell += ' ' + format_interval(cmp[PAIRED_KEYS[k]])
            cells.append(cell)
        rows.append(f'| {name} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(rows) + '\n'


def method_outcomes(results: Sequence[EpisodeResult]) -> dict[str, Outcomes]:
    """Per method: its episodes' SR, CR and ER by scene seed and agent mode."""
    out = {}
    for name in dict.fromkeys(r.method for r in results):
        out[name] = outcomes_from_rows(
            {'scene_seed': r.scene_seed, 'reactive': r.reactive, **r.metrics.to_dict()}
            for r in results
            if r.method == name
        )
    return out


def paired_report(
    results: Sequence[EpisodeResult], reference: str, config: BootstrapConfig | None = None
) -> dict:
    """Every method against `reference`, and against `policy` when it ran.

    Returns:
        {'reference': reference, 'bootstrap': config, 'against': {reference or 'policy':
        {method: `PairedComparison.to_dict()`}}}.
    """
    config = config or BootstrapConfig()
    outcomes = method_outcomes(results)
    if reference not in outcomes:
        raise ValueError(f'reference {reference!r} did not run; ran {sorted(outcomes)}')
    against = {}
    for ref in dict.fromkeys((reference, 'policy')):
        if ref in outcomes:
            against[ref] = {
                name: paired_comparison(o, outcomes[ref], config).to_dict()
                for name, o in outcomes.items()
                if name != ref
            }
    return {'reference': reference, 'bootstrap': config.to_dict(), 'against': against}


@dataclass(frozen=True)
class Args:
    """Drive a split's scenes with the reference drivers (and a checkpoint) and score them."""

    out: Path
    """JSON report (a Markdown table is written beside it, same name, .md)."""
    split: str = 'val'
    """Scenes: 'val' to choose settings, 'test' for final tables; 'hazard_val' and
    'hazard_test' for the hazard family (`gsdrive_sim.core.scenario.SPLITS`)."""
    count: int = 20
    """The first `count` seeds of the split (final tables: `--split test --count 200`, 200
    distinct scenes; each is one independent sample, whatever the number of modes)."""
    checkpoint: Path | None = None
    """A policy checkpoint to drive beside the references."""
    cfg_scale: float | None = None
    """Guidance scale (default: the checkpoint's config)."""
    ode_steps: int | None = None
    """ODE steps (default: the checkpoint's config)."""
    modes: tuple[str, ...] = ('log_replay', 'reactive')
    """Agent modes to run."""
    methods: tuple[str, ...] = ('planner', 'expert', 'constant_velocity', 'stop')
    """Reference methods to run beside the policy."""
    reference: str | None = None
    """The method every other is paired with (None: `constant_velocity` when it runs, else
    the first method); each is also paired with `policy` when there is one."""
    bootstrap: BootstrapConfig = BootstrapConfig()
    """Resamples, confidence and seed of the paired intervals."""
    width: int = 224
    """Camera width for the policy [px] (its training episodes were 224 x 128)."""
    height: int = 128
    device: str = 'cpu'
    backend: str = 'auto'
    seed: int = 0
    """Torch seed (inference is greedy; this only pins anything left random)."""
    extra: dict[str, str] = field(default_factory=dict)
    """Free-form notes stored in the report."""


def run(args: Args) -> dict:
    torch.manual_seed(args.seed)
    seeds = list(split_seeds(args.split))[: args.count]
    sim_config = SimConfig()
    unknown = set(args.methods) - set(REFERENCE_DRIVERS)
    if unknown:
        raise ValueError(
            f'unknown methods {sorted(unknown)}; choose from {sorted(REFERENCE_DRIVERS)}'
        )
    drivers = {m: REFERENCE_DRIVERS[m] for m in args.methods}
    if args.checkpoint is None and not drivers:
        raise ValueError('nothing to drive: give methods or a checkpoint')
    meta: dict = {
        'split': args.split,
        'seeds': seeds,
        'grid': sim_config.anchor_grid.to_dict(),
        'grid_hash': sim_config.anchor_grid.hash,
        **args.extra,
    }
    if args.checkpoint is not None:
        ck = load_checkpoint(args.checkpoint, args.device)
        rig = (
            ck.rig.scaled(args.width, args.height)
            if ck.rig is not None
            else nuscenes_rig(args.width, args.height)
        )
        drivers['policy'] = policy_driver(
            ck.policy, rig, args.cfg_scale, args.ode_steps, args.backend
        )
        meta.update(
            checkpoint=str(args.checkpoint),
            step=ck.step,
            cfg_scale=args.cfg_scale if args.cfg_scale is not None else ck.config.flow.cfg_scale,
            ode_steps=args.ode_steps if args.ode_steps is not None else ck.config.flow.ode_steps,
        )
    reference = args.reference
    if reference is None:
        reference = 'constant_velocity' if 'constant_velocity' in drivers else next(iter(drivers))
    if reference not in drivers:
        raise ValueError(f'reference {reference!r} is not among the methods {list(drivers)}')
    modes = [m == 'reactive' for m in args.modes]
    t0 = time.perf_counter()
    results = evaluate_methods(
        drivers, seeds, modes, sim_config, device=args.device, progress=True
    )
    summary = summarise(results)
    paired = paired_report(results, reference, args.bootstrap)
    report = {
        'meta': {**meta, 'wall_s': round(time.perf_counter() - t0, 1)},
        'summary': summary,
        'paired': paired,
        'episodes': [
            {
                'method': r.method,
                'scene_seed': r.scene_seed,
                'reactive': r.reactive,
                'outcome': r.trace.outcome,
                'steps': int(r.trace.reward.shape[0]),
                **r.metrics.to_dict(),
            }
            for r in results
        ],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1, default=json_default) + '\n')
    md = [
        f'Closed loop, split {args.split}, {len(seeds)} scenes x {len(modes)} agent modes; '
        f'ER, CR, SR with the 95 % bootstrap interval (over scenes, '
        f'{args.bootstrap.n_resamples} resamples) of the difference to {reference}\n'
    ]
    for part in ('all', 'log_replay', 'reactive'):
        if any(part in e for e in summary.values()):
            md += [
                f'\n{part}:\n\n',
                markdown_table(summary, part, paired['against'][reference], reference),
            ]
            for ref, against in paired['against'].items():
                md += ['\n', paired_table(against, ref, part)]
    args.out.with_suffix('.md').write_text(''.join(md))
    return report


def json_default(value: object) -> object:
    """`json.dumps(default=...)` for the reports: numpy scalars and arrays, paths."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f'not JSON serialisable: {type(value).__name__}')


def main() -> None:
    logging.basicConfig(level=logging.INFO, format='%(message)s')
    report = run(tyro.cli(Args))
    print(markdown_table(report['summary']))  # noqa: T201 (CLI output)


if __name__ == '__main__':
    main()
