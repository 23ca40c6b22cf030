"""Test-wide settings: the project's ROS environment, a DDS domain of the suite's own, the
test tiers, and cleanup of leaked FastDDS shared-memory segments.

Tiers (markers registered in pyproject.toml): `ros` marks what starts ROS 2 processes or
nodes (DDS on localhost), `slow` what compiles or trains. A test that uses the `spawn` or
`rclpy_node` fixture is `ros` by that alone; the slow tests are listed in SLOW_TESTS (by
file or test id), so the tier is one list to read. `make unit` runs
`-m 'not ros and not slow'`; only a selection that holds a `ros` test needs the ROS
environment (`source scripts/env.sh` after `make build`)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
INSTALL = ROOT / 'ros_ws' / 'install'
SRC_DIR = ROOT / 'ros_ws' / 'src'
HELPERS = Path(__file__).resolve().parent / 'helpers'


# What compiles or trains (the `slow` tier): test files, or test ids without parameters.
SLOW_TESTS = frozenset(
    {
        'tests/sim/test_state_probe.py::test_one_compiled_probe_graph_serves_every_scenario_and_batch',
        'tests/sim/test_recon.py',
        'tests/policy/test_policy_training.py',
        'tests/training/test_il.py::test_train_resume_evaluate',
        'tests/training/test_il.py::test_a_damaged_file_stops_training_with_one_line_naming_skip_damaged',
        'tests/training/test_ppo_ddp.py',
        'tests/training/test_ppo_train.py',
        'tests/training/test_ppo_diagnostics.py',
        'tests/training/test_dagger.py',
        'tests/training/test_compare.py::test_smoke_two_methods_two_seeds_and_a_sweep',
        'tests/training/test_demo.py',
    }
)
# Fixtures that start DDS participants or ROS processes: their tests are `ros`.
ROS_FIXTURES = frozenset({'spawn', 'rclpy_node'})


def _ros_environment_missing() -> str | None:
    missing = [
        v for v in ('AMENT_PREFIX_PATH', 'FASTRTPS_DEFAULT_PROFILES_FILE') if not os.environ.get(v)
    ]
    if missing or not INSTALL.is_dir():
        return ', '.join(missing) or 'no ros_ws/install'
    return None


def pytest_configure(config: pytest.Config) -> None:
    missing = _ros_environment_missing()
    if missing is None:
        return
    if 'not ros' not in (config.option.markexpr or ''):  # the ros tests' modules import rclpy
        pytest.exit(_missing_message(missing), returncode=4)
    # Without the ROS environment the pure cores import from the source tree (no message
    # packages: a test that needs them is `ros` or fails at import).
    for pkg in sorted(SRC_DIR.iterdir()):
        if (pkg / pkg.name / '__init__.py').is_file() and str(pkg) not in sys.path:
            sys.path.insert(0, str(pkg))


os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ['RCUTILS_LOGGING_BUFFERED_STREAM'] = '0'  # child logs reach us at once
os.environ['PYTHONUNBUFFERED'] = '1'
os.environ.setdefault('ROS_DOMAIN_ID', str(100 + os.getpid() % 100))


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark the tiers before `-m` selects (see the module docstring)."""
    for item in items:
        path = item.nodeid.split('::')[0]
        name = item.nodeid.split('[')[0]
        if path in SLOW_TESTS or name in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)
        if ROS_FIXTURES & set(getattr(item, 'fixturenames', ())):
            item.add_marker(pytest.mark.ros)


def pytest_collection_finish(session: pytest.Session) -> None:
    """A selection that holds a `ros` test needs the project's ROS environment."""
    missing = _ros_environment_missing()
    if missing and any(item.get_closest_marker('ros') for item in session.items):
        pytest.exit(_missing_message(missing), returncode=4)


def _missing_message(missing: str) -> str:
    return (
        f'ROS environment missing ({missing}) for the `ros` tests: run the suite with '
        '`make test` (or `source scripts/env.sh` after `make build`), or only the pure '
        "tier with `-m 'not ros'`"
    )


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    fastdds = Path(sys.executable).parent / 'fastdds'
    if fastdds.exists():
        subprocess.run(
            [str(fastdds), 'shm', 'clean'], capture_output=True, timeout=60, check=False
        )


def executable(pkg: str, exe: str) -> Path:
    """Where `ros2 run <pkg> <exe>` finds an executable."""
    return INSTALL / pkg / 'lib' / pkg / exe


class Proc:
    """A child process with its output captured to a file (read it with `.output()`)."""

    def __init__(self, argv: list[str], log_path: Path, env: dict | None = None) -> None:
        self.log_path = log_path
        self._log = open(log_path, 'wb')
        self.popen = subprocess.Popen(
            argv,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=env or os.environ.copy(),
            start_new_session=True,
        )

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors='replace')

    def wait_for_output(self, text: str, timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.output():
                return
            if self.popen.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(
            f'{text!r} not printed within {timeout_s} s '
            f'(exit {self.popen.poll()}):\n{self.output()}'
        )

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 60.0) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
        try:
            rc = self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            try:  # the test helpers register faulthandler on SIGUSR1: where it hangs, in its log
                os.kill(self.popen.pid, signal.SIGUSR1)
                time.sleep(1.0)
            except ProcessLookupError:
                pass
            os.killpg(self.popen.pid, signal.SIGKILL)
            rc = self.popen.wait()
            raise AssertionError(f'process did not exit on {sig}:\n{self.output()}') from None
        finally:
            self._log.close()
        return rc


@pytest.fixture
def spawn(tmp_path: Path) -> Iterator:
    """spawn(argv) -> Proc; every process still running at teardown is killed."""
    procs: list[Proc] = []

    def _spawn(argv: list[str], name: str = 'proc') -> Proc:
        proc = Proc([str(a) for a in argv], tmp_path / f'{name}_{len(procs)}.log')
        procs.append(proc)
        return proc

    yield _spawn
    for proc in procs:
        if proc.popen.poll() is None:
            os.killpg(proc.popen.pid, signal.SIGKILL)
            proc.popen.wait()


@pytest.fixture
def rclpy_node(request: pytest.FixtureRequest) -> Iterator:
    """An rclpy node on its own context, spun by a background executor thread."""
    import threading

    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(
        f'test_{request.node.name[:40]}'.replace('[', '_').replace(']', '_').replace('-', '_'),
        context=ctx,
    )
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    yield node
    executor.shutdown()
    thread.join(timeout=5)
    node.destroy_node()
    rclpy.shutdown(context=ctx)


def wait_until(predicate, timeout_s: float = 15.0, what: str = 'condition') -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f'timed out after {timeout_s} s waiting for {what}')


def wait_for_services(clients, timeout_s: float = 30.0) -> None:
    """wait_for_service on every client, then a settle time: wait_for_service only sees the
    request direction; a response sent before the server has matched the client's reply
    reader is lost (the call then never returns), which happened under load."""
    for c in clients:
        assert c.wait_for_service(timeout_sec=timeout_s), f'{c.srv_name} never appeared'
    time.sleep(1.0)
