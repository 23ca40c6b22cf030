"""`make demo` on two short held-out scenes: the installed nodes drive them over ROS (the
second after a reset, with its recorder started between the episodes), the same scenes run
in-process, and the IL policy's episodes agree (lockstep is deterministic)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gsdrive_msgs_py.core import Topics
from training.demo import Args, DemoError, run
from training.driving_metrics import episode_log_from_mcap

pytestmark = pytest.mark.ros
SCENES = (10000, 10001)  # the shipped policy's episodes there are 14 and 28 steps


@pytest.mark.timeout(600)
def test_ros_and_in_process_episodes_agree_on_test_scenes(tmp_path: Path) -> None:
    out = tmp_path / 'demo'
    report = run(Args(out=out, scenes=2, namespace='/demo_test', video=False))
    assert report['meta']['seeds'] == list(SCENES)
    rows = {(e['method'], e['scene_seed']): e for e in report['episodes']}
    assert set(rows) == {
        (m, s)
        for s in SCENES
        for m in ('policy_ros', 'policy', 'il_policy', 'rl_policy', 'expert', 'constant_velocity')
    }
    for scene in SCENES:
        ros, local = rows['policy_ros', scene], rows['policy', scene]
        # The same episode: same steps, outcome and metrics, the same path to the bit.
        assert ros['steps'] == local['steps'] >= 2
        assert ros['outcome'] == local['outcome']
        assert local['agreement_with_ros']['max_position_diff_m'] == 0.0
        assert local['agreement_with_ros']['samples_ros'] == local['steps'] + 1
        for key in (
            'episode_reward',
            'mean_speed_mps',
            'max_abs_accel_mps2',
            'success',
            'collided',
        ):
            assert ros[key] == pytest.approx(local[key], rel=1e-9, abs=1e-9), key
        # The privileged expert completes these scenes; the artifacts are on disk.
        assert rows['expert', scene]['success'] is True
        mcap = Path(ros['mcap'])
        assert mcap.is_file() and mcap.parent == out / 'episodes'
        log = episode_log_from_mcap(mcap, Topics('/demo_test'))
        assert log.t_s.shape[0] == ros['steps'] + 1
        assert np.all(np.diff(log.t_s) == pytest.approx(0.5))
        pictures = report['meta']['pictures'][str(scene)]
        assert Path(pictures['bev']).is_file() and Path(pictures['cameras']).is_file()
    saved = json.loads((out / 'metrics.json').read_text())
    assert saved['summary']['policy_ros']['success_rate'] == pytest.approx(
        np.mean([rows['policy_ros', s]['success'] for s in SCENES])
    )
    md = (out / 'report.md').read_text()
    assert '| default policy, over ROS |' in md and '| expert (privileged) |' in md
    assert '| GSDrive RL policy, in-process |' in md
    assert Path(report['meta']['rl_checkpoint']).name == 'gsdrive_small.pt'
    assert (out / 'logs' / 'sim_node.log').is_file()


@pytest.mark.timeout(300)
def test_a_policy_node_that_cannot_start_fails_the_demo(tmp_path: Path) -> None:
    missing = tmp_path / 'no_such_policy.pt'
    with pytest.raises(DemoError, match='policy_node exited with code 2'):
        run(
            Args(
                out=tmp_path / 'demo',
                scenes=1,
                namespace='/demo_fail',
                checkpoint=missing,
                in_process=False,
                video=False,
                start_timeout_s=120.0,
            )
        )
