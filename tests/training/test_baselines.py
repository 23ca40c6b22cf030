"""The comparison's methods (`training.rl.baselines`): each differs from gsdrive exactly where
it should, and RAD's event reward scores hand-built steps as RAD defines it."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from gsdrive_policy.core.config import get_config
from gsdrive_policy.core.heads import pool_queries
from gsdrive_policy.core.observation import synthetic_observation
from gsdrive_policy.core.policy import GSDrivePolicy
from gsdrive_sim.core.reward import (
    RewardConfig,
    RouteEvents,
    base_reward,
    off_route,
    reward_parameter_args,
)
from training.rl.backend import InProcessBackend
from training.rl.baselines import (
    TRAINED_METHODS,
    check_init,
    method_spec,
    rad_reward_config,
    sweep_point,
)
from training.rl.ppo import Args


def flat(obj: object, prefix: str = '') -> dict[str, object]:
    """Every leaf field of nested dataclasses, by dotted name."""
    out: dict[str, object] = {}
    for f in dataclasses.fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out.update(flat(value, f'{prefix}{f.name}.'))
        else:
            out[f'{prefix}{f.name}'] = value
    return out


def diff(a: object, b: object) -> set[str]:
    fa, fb = flat(a), flat(b)
    return {k for k in fa if fa[k] != fb[k]}


BASE = Args(init=None, config='image_free')


def test_gsdrive_is_the_trainer_defaults() -> None:
    spec = method_spec('gsdrive', BASE)
    assert spec.args == BASE and spec.sim_reward is None and spec.action_head == 'residual'
    assert BASE.rl.probe and BASE.reward.w_probe > 0


def test_each_method_differs_from_gsdrive_exactly_where_it_should() -> None:
    gs = method_spec('gsdrive', BASE)
    rad_reward = {
        f'{where}.reward.{k}'
        for where in ('backend', 'ros')
        for k in diff(rad_reward_config(), RewardConfig())
    }
    expected_args = {
        'ppo': {'rl.probe', 'reward.w_probe'},
        'ppo_shuffled': {'rl.probe', 'reward.w_probe', 'rl.shuffle_advantages'},
        'rad': {'rl.probe', 'reward.w_probe'} | rad_reward,
        'direct_head': set(),
        'gsdrive': set(),
    }
    assert set(expected_args) == set(TRAINED_METHODS)
    for name, fields in expected_args.items():
        spec = method_spec(name, BASE)
        assert spec.name == name
        assert diff(spec.args, gs.args) == fields, name
    ppo, rad = method_spec('ppo', BASE), method_spec('rad', BASE)
    assert not ppo.args.rl.probe and ppo.args.reward.w_probe == 0.0
    assert ppo.sim_reward is None and rad.sim_reward == rad_reward_config()
    direct = method_spec('direct_head', BASE)
    assert direct.action_head == 'direct' and direct.sim_reward is None
    cfg = get_config('image_free')
    assert diff(direct.policy_config(cfg), cfg) == {'logits.action_head'}
    assert gs.policy_config(cfg) is cfg and rad.policy_config(cfg) is cfg
    with pytest.raises(ValueError, match='unknown trained method'):
        method_spec('il', BASE)


def test_rad_reward_keeps_only_the_four_events() -> None:
    rad, default = rad_reward_config(), RewardConfig()
    assert diff(rad, default) == {
        'survival_bonus',
        'progress_per_m',
        'completion_bonus',
        'collision_penalty',
        'off_road_penalty',
        'off_route_penalty',
        'deviation_penalty_per_m',
        'heading_penalty_per_rad',
        'accel_penalty_per_mps2',
        'jerk_penalty_per_mps3',
    }
    assert rad.max_deviation_m == default.max_deviation_m  # the evaluation's threshold
    assert rad.wrong_way_rad == default.wrong_way_rad
    assert rad_reward_config(2.0, 3.0, 0.7) == dataclasses.replace(
        rad,
        collision_penalty=2.0,
        off_road_penalty=2.0,
        off_route_penalty=2.0,
        max_deviation_m=3.0,
        wrong_way_rad=0.7,
    )
    with pytest.raises(ValueError, match='penalty'):
        rad_reward_config(0.0)


def test_rad_reward_on_hand_built_steps() -> None:
    # Rows: a clean drive; a dynamic collision; a static collision; lateral 2 m (inside the
    # 5 m threshold: nothing, the dense lane term is off); lateral 6 m (position deviation);
    # heading error 2 rad (heading deviation); a dynamic collision 6 m off the route; off
    # road; the goal reached.
    t, f = True, False
    progress = torch.tensor([5.0, 5, 5, 5, 5, 5, 5, 5, 5], dtype=torch.float64)
    dyn = torch.tensor([f, t, f, f, f, f, t, f, f])
    static = torch.tensor([f, f, t, f, f, f, f, f, f])
    road = torch.tensor([f, f, f, f, f, f, f, t, f])
    lateral = torch.tensor([0.0, 0, 0, 2.0, 6.0, 0, 6.0, 0, 0], dtype=torch.float64)
    heading = torch.tensor([0.0, 0, 0, 0, 0, 2.0, 0, 0, 0], dtype=torch.float64)
    complete = torch.tensor([f, f, f, f, f, f, f, f, t])
    route = RouteEvents(lateral, heading, complete, torch.full((9,), 10.0, dtype=torch.float64))
    accel = torch.tensor([[4.0, 3.0]], dtype=torch.float64).expand(9, 2)  # past comfortable
    cfg = rad_reward_config(penalty=1.0)
    terms, _ = base_reward(progress, dyn, static, road, route, accel, torch.zeros(9, 2), 0.5, cfg)
    expected = torch.tensor([0.0, -1, -1, 0, -1, -1, -2, -1, 0], dtype=torch.float64)
    assert torch.equal(terms.total(), expected)
    # Every event ends the episode (the sim terminates on these flags, `step.transition`).
    deviated, wrong_way = off_route(route, cfg)
    ends = dyn | static | road | deviated | wrong_way
    assert ends.tolist() == [f, t, t, f, t, t, t, t, f]
    # The default reward pays the same clean step (the comparison changes only the reward).
    default, _ = base_reward(
        progress, dyn, static, road, route, accel, torch.zeros(9, 2), 0.5, RewardConfig()
    )
    # survival + progress - accel (|a| 5 past 2) - jerk (|a - 0| / 0.5 s = 10 past 4).
    assert math.isclose(float(default.total()[0]), 0.2 + 0.2 * 5 - 0.05 * 3 - 0.02 * 6)


def test_rad_backend_trains_on_the_event_reward() -> None:
    spec = method_spec(
        'rad',
        dataclasses.replace(
            BASE, ppo=dataclasses.replace(BASE.ppo, num_envs=2, num_steps=2, minibatch_size=2)
        ),
    )
    assert spec.args.backend.reward == spec.args.ros.reward == rad_reward_config()
    policy = GSDrivePolicy(get_config('image_free'), seed=0)
    backend = InProcessBackend(spec.args.backend, 2, policy.cfg, None, 0)
    backend.reset()
    sim = backend._sim(backend.scene_seeds[0])
    assert sim.config.reward == rad_reward_config()
    out = backend.step(torch.tensor([[60, 30], [60, 30]]))
    assert out.reward.shape == (2,) and bool((out.reward <= 0).all())  # penalties only


def test_reward_parameter_words_are_doubles_of_every_field() -> None:
    """The sim node's `reward.<field>` parameters are doubles: every value is written with
    a decimal point (ROS reads '5' as an integer and refuses it for a double)."""
    words = reward_parameter_args(rad_reward_config(penalty=2.0))
    assert words[0::2] == ['-p'] * len(dataclasses.fields(RewardConfig))
    values = dict(w.split(':=') for w in words[1::2])
    assert values['reward.collision_penalty'] == '2.0'
    assert values['reward.survival_bonus'] == '0.0'
    tiny = reward_parameter_args(dataclasses.replace(RewardConfig(), jerk_penalty_per_mps3=1e-05))
    assert dict(w.split(':=') for w in tiny[1::2])['reward.jerk_penalty_per_mps3'] == '1.0e-05'
    for text in values.values():
        assert '.' in text.partition('e')[0], text
    assert {k.removeprefix('reward.'): float(v) for k, v in values.items()} == dataclasses.asdict(
        rad_reward_config(penalty=2.0)
    )


def test_direct_head_policy_has_no_trajectory_logits() -> None:
    spec = method_spec('direct_head', BASE)
    policy = GSDrivePolicy(spec.policy_config(get_config('image_free')), seed=0).eval()
    obs = synthetic_observation(policy.cfg, 2, 1, torch.Generator().manual_seed(0))
    out = policy.act(obs)
    assert torch.count_nonzero(out.traj_logits_x) == 0
    with torch.no_grad():
        mlp = policy.action_mlp(pool_queries(policy.encode(obs)))
    assert torch.allclose(out.logits_x, mlp.x) and torch.allclose(out.logits_y, mlp.y)
    check_init(spec, None)
    check_init(spec, 'direct')
    with pytest.raises(ValueError, match="'direct' action head"):
        check_init(spec, 'residual')


def test_sweep_points() -> None:
    assert sweep_point(BASE).name == 'gsdrive'
    assert sweep_point(BASE, num_candidates=5).name == 'gsdrive'
    k3 = sweep_point(BASE, num_candidates=3)
    assert k3.name == 'gsdrive_K3_H6'
    assert diff(k3.args, BASE) == {'reward.num_candidates'}
    h10 = sweep_point(BASE, horizon=10)
    assert h10.name == 'gsdrive_K5_H10' and diff(h10.args, BASE) == {'reward.horizon'}
