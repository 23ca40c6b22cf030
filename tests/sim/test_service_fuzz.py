"""Every sim service answers anything: random strings, numbers, paths, NaNs and sizes out of
range get `success: false` with a reason, and the node keeps serving (a good request after
each bad one is answered). In-process (a node and a client on one context): seconds."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.parameter import Parameter

from gsdrive_interfaces.srv import Probe, Reset, Restore, Snapshot, Step
from gsdrive_msgs_py.core import DEFAULT_ANCHOR_GRID, AnchorAction, MultiModeTrajectory
from gsdrive_msgs_py.ros import codecs

pytestmark = pytest.mark.ros
GRID = DEFAULT_ANCHOR_GRID


def _strings(rng: np.random.Generator, tmp_path: Path) -> list[str]:
    text = tmp_path / 'notes.txt'
    text.write_text('not a scene')
    npz = tmp_path / 'weights.npz'
    np.savez(npz, w=np.zeros(3))
    unicode_digits = ['\u00b2', '\u0663', '\u0e51\u0e52', '\uff13', '\u2467', '\u00b9\u00b2']
    numbers = [
        '99999999999999999999999',
        str(2**31),
        str(2**31 - 1) + '0',
        '-1',
        '+3',
        '3.0',
        ' 3',
        '3 ',
        '0x10',
        '1e3',
        'nan',
        'inf',
        '0' * 400 + '1',
    ]
    paths = [
        '/',
        '.',
        '..',
        '/dev/null',
        '/proc/self/status',
        str(text),
        str(npz),
        str(tmp_path),
        'a' * 5000,
        '/' + 'b/' * 3000,
        'x\ty',
        '\u00e9\u00e8.npz',
    ]
    rand = [
        ''.join(chr(int(c)) for c in rng.integers(1, 0xD7FF, int(n)))
        for n in rng.integers(1, 40, 12)
    ]
    return unicode_digits + numbers + paths + rand


def _action(x: float = 4.0, y: float = 0.0) -> object:
    ix, iy = GRID.nearest(np.array(x), np.array(y))
    return codecs.action_to_msg(AnchorAction.from_indices(GRID, int(ix), int(iy), 0))


def _bad_actions() -> list[object]:
    out = []
    for field, value in (
        ('waypoint_x_m', math.nan),
        ('waypoint_y_m', math.inf),
        ('waypoint_x_m', -math.inf),
        ('waypoint_x_m', 1e308),
        ('anchor_x_index', 2**32 - 1),
        ('anchor_y_index', 2**31),
        ('anchor_grid_hash', 'x' * 1000),
        ('anchor_grid_hash', '\u00b2'),
    ):
        a = _action()
        setattr(a, field, value)
        out.append(a)
    framed = _action()
    framed.header.frame_id = '\u0663' * 50
    return out + [framed]


def _probes() -> list[Probe.Request]:
    t = np.arange(1, 7) * 0.5
    good = MultiModeTrajectory(0, np.stack([np.stack([4 * t, 0 * t], -1)] * 3), np.full(3, 1 / 3))
    out = []
    for horizon, gamma in (
        (0, 0.9),
        (2**32 - 1, 0.9),
        (6, math.nan),
        (6, math.inf),
        (6, 0.0),
        (6, -1.0),
        (6, 1.0000001),
    ):
        out.append(
            Probe.Request(
                candidates=codecs.trajectory_to_msg(good), horizon_steps=horizon, gamma=gamma
            )
        )
    for bad in (math.nan, math.inf):
        msg = codecs.trajectory_to_msg(good)
        msg.points_xy[3] = bad
        out.append(Probe.Request(candidates=msg, horizon_steps=6, gamma=0.9))
    ragged = codecs.trajectory_to_msg(good)
    ragged.points_xy = ragged.points_xy[:-1]
    many = MultiModeTrajectory(0, np.zeros((65, 6, 2)), np.full(65, 1 / 65))
    none = codecs.trajectory_to_msg(good)
    none.mode_scores, none.points_xy = [], []
    framed = codecs.trajectory_to_msg(good)
    framed.header.frame_id = 'map'
    for msg in (ragged, codecs.trajectory_to_msg(many), none, framed):
        out.append(Probe.Request(candidates=msg, horizon_steps=6, gamma=0.9))
    return out


def test_every_service_survives_fuzzing(tmp_path: Path) -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from gsdrive_sim.ros.sim_node import SimNode

    rng = np.random.default_rng(25)
    ctx = rclpy.Context()
    ctx.init()
    errors: list[BaseException] = []
    stop = threading.Event()
    thread = None
    try:
        node = SimNode(
            '/fuzz',
            context=ctx,
            parameter_overrides=[
                Parameter('width', value=32),
                Parameter('height', value=16),
                Parameter('scenario_seed', value=3),
                Parameter('lidar_stride', value=8),
                Parameter('lockstep_republish_s', value=0.0),
            ],
        )
        client_node = rclpy.create_node('fuzzer', context=ctx)
        clients = {
            name: client_node.create_client(srv, f'/fuzz/sim/{name}')
            for name, srv in (
                ('reset', Reset),
                ('step', Step),
                ('snapshot', Snapshot),
                ('restore', Restore),
                ('probe', Probe),
            )
        }
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        executor.add_node(client_node)

        def spin() -> None:
            try:
                while not stop.is_set():
                    executor.spin_once(timeout_sec=0.05)
            except BaseException as exc:  # noqa: BLE001 (the test reports it)
                errors.append(exc)

        thread = threading.Thread(target=spin, daemon=True)
        thread.start()

        def call(name: str, request) -> object:
            future = clients[name].call_async(request)
            deadline = time.monotonic() + 60
            while not future.done():
                assert not errors, f'the node died on {name}({request!r:.200}): {errors[0]!r}'
                assert time.monotonic() < deadline, f'no answer to {name}({request!r:.200})'
                time.sleep(0.002)
            return future.result()

        for c in clients.values():
            assert c.wait_for_service(timeout_sec=30)
        assert call('reset', Reset.Request(scene_id='3', seed=1)).success

        def alive_after(name: str, request, what: str) -> None:
            res = call(name, request)
            assert not res.success, f'{name} {what} {request!r:.200} succeeded'
            assert res.message and len(res.message) < 2000, res.message[:300]
            assert call('snapshot', Snapshot.Request()).success  # still serving

        for scene in _strings(rng, tmp_path):
            alive_after('reset', Reset.Request(scene_id=scene, seed=0), 'of scene')
        alive_after('reset', Reset.Request(scene_id='3', seed=2**64 - 1), 'of seed')
        res = call('reset', Reset.Request(scene_id='\u00b2', seed=0))
        assert 'not found' in res.message, res.message[:300]
        res = call('reset', Reset.Request(scene_id='99999999999999999999999', seed=0))
        assert 'out of range' in res.message and '2147483647' in res.message, res.message[:300]
        res = call('reset', Reset.Request(scene_id=str(tmp_path / 'notes.txt'), seed=0))
        assert 'not a GSDrive scene file' in res.message, res.message[:300]
        assert call('reset', Reset.Request(scene_id=str(2**31 - 1), seed=0)).success

        assert call('reset', Reset.Request(scene_id='3', seed=1)).success
        for action in _bad_actions():
            alive_after('step', Step.Request(action=action), 'of action')
        for token in _strings(rng, tmp_path)[:20] + ['e0-s0', 'e99-s99', 'e1-s' + '9' * 30]:
            alive_after('restore', Restore.Request(token=token), 'of token')
        for probe in _probes():
            alive_after('probe', probe, 'of')
        far = codecs.trajectory_to_msg(
            MultiModeTrajectory(0, np.full((2, 6, 2), 3e38), np.full(2, 0.5))
        )  # finite: snapped to an anchor
        call('probe', Probe.Request(candidates=far, horizon_steps=6, gamma=0.9))
        assert call('snapshot', Snapshot.Request()).success
        # An unforeseen failure inside a handler: an error answer, a logged traceback.
        session_probe = node.session.probe
        node.session.probe = lambda *a: (_ for _ in ()).throw(ZeroDivisionError('boom'))
        good = _probes()[0]
        good.horizon_steps = 6
        alive_after('probe', good, 'when broken')
        node.session.probe = session_probe
        # Still a working simulator: a good step and a good probe.
        assert call('probe', good).success
        assert call('step', Step.Request(action=_action())).success
        assert not errors
    finally:
        stop.set()
        if thread is not None:
            thread.join(timeout=10)
        ctx.try_shutdown()


class _Log:
    """Stands in for a node's logger: keeps what was said, by level."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def __getattr__(self, level: str):
        return lambda text, **_: self.lines.append((level, text))


def test_auto_reset_repeats_the_last_reset_scene_and_late_answers_are_silent() -> None:
    """After `sim/reset` to another scene, an automatic reset returns to that scene (with
    the next seed), not to `scenario_seed`; a policy's late answer to the ended episode's
    last observation is no warning, an answer to no observation still is."""
    import rclpy

    from gsdrive_sim.ros.sim_node import SimNode

    ctx = rclpy.Context()
    ctx.init()
    try:
        node = SimNode(
            '/auto',
            context=ctx,
            parameter_overrides=[
                Parameter('width', value=32),
                Parameter('height', value=16),
                Parameter('scenario_seed', value=3),
                Parameter('auto_reset', value=True),
                Parameter('time_limit_steps', value=2),
                Parameter('lidar_stride', value=0),
            ],
        )
        log = _Log()
        node.get_logger = lambda: log
        res = node._on_reset(Reset.Request(scene_id='5', seed=7), Reset.Response())
        assert res.success, res.message
        last = None
        for _ in range(2):
            last = node.session.stamp_ns()
            assert node._on_step(Step.Request(action=_action()), Step.Response()).success
        final = node._previous_ns and max(node._previous_ns)
        assert node.session.sim.scenario.seed == 5 and node.session.seed == 8
        assert any('reset: procedural scenario 5, seed 8' in t for _, t in log.lines), log.lines
        log.lines.clear()
        for stamp in (final, last):  # answers to the ended episode: silent
            late = _action()
            late.header.stamp = codecs.ns_to_stamp(stamp)
            node._on_action(late)
        assert not [t for lv, t in log.lines if lv in ('warning', 'warn')], log.lines
        unknown = _action()
        unknown.header.stamp = codecs.ns_to_stamp(final + 10_000_000_000)
        node._on_action(unknown)
        assert any('ignoring action for stamp' in t for _, t in log.lines), log.lines
        node.destroy_node()
    finally:
        ctx.try_shutdown()


def test_what_the_node_keeps_does_not_grow_with_episodes(monkeypatch) -> None:
    """Auto-reset episodes with snapshots taken in each: every per-episode container of the
    node stays within its bound, and each reset hands freed heap back (malloc_trim)."""
    import rclpy

    import gsdrive_sim.ros.sim_node as sim_node_module
    from gsdrive_sim.ros.sim_node import SimNode

    trims = []
    release = sim_node_module.release_freed_memory
    monkeypatch.setattr(
        sim_node_module, 'release_freed_memory', lambda: trims.append(release()) or True
    )
    ctx = rclpy.Context()
    ctx.init()
    try:
        node = SimNode(
            '/bounded',
            context=ctx,
            parameter_overrides=[
                Parameter('width', value=16),
                Parameter('height', value=16),
                Parameter('scenario_seed', value=3),
                Parameter('auto_reset', value=True),
                Parameter('time_limit_steps', value=1),
                Parameter('lidar_stride', value=0),
                Parameter('max_snapshots', value=4),
            ],
        )
        node._on_reset(Reset.Request(scene_id='3', seed=0), Reset.Response())
        for _ in range(40):
            for _ in range(6):
                node._on_snapshot(Snapshot.Request(), Snapshot.Response())
            assert node._on_step(Step.Request(action=_action()), Step.Response()).success
        assert node.session.seed == 40 and len(trims) == 41
        assert all(isinstance(t, bool) for t in trims)
        assert len(node.snapshots) <= 4 and len(node._previous_ns) <= 64
        assert len(node._observed_ns) <= 64 and len(node.session._sims) <= 4
        kept = [v for v in vars(node.snapshots).values() if isinstance(v, (set, dict, list))]
        assert max(len(v) for v in kept) <= 4
        node.destroy_node()
    finally:
        ctx.try_shutdown()


def test_default_cameras_are_what_the_shipped_camera_policy_trained_on() -> None:
    """Realtime holds 10 Hz at the defaults: the sim renders 224x128 unless told otherwise
    (the shipped camera policies' training rig; a 448x256 render alone outlasts a 10 Hz tick on 2
    cores: README, bench/soak.py)."""
    import rclpy

    from gsdrive_policy.core.checkpoint import load_checkpoint
    from gsdrive_policy.ros.share import default_checkpoint
    from gsdrive_sim.ros.sim_node import SimNode

    camera_policy = default_checkpoint().with_name('il_small.pt')  # the shipped camera policy
    trained = load_checkpoint(camera_policy).rig.cameras[0].intrinsics
    ctx = rclpy.Context()
    ctx.init()
    try:
        node = SimNode('/defaults', context=ctx)
        intr = node.rig.cameras[0].intrinsics
        assert (intr.width, intr.height) == (trained.width, trained.height) == (224, 128)
        node.destroy_node()
    finally:
        ctx.try_shutdown()
