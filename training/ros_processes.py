"""The stack's installed executables as child processes (what `make demo` and the soak
benchmark start, the way a user does with `ros2 run`).

`NodeProcess` starts one executable in its own process group with its output in a log
file, tells whether it is still alive, waits for a line it prints, and stops it with
SIGINT (SIGKILL only when it does not exit in time).
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path

from ament_index_python.packages import PackageNotFoundError, get_package_prefix


def executable(package: str, name: str) -> Path:
    """Where `ros2 run <package> <name>` finds an executable (the colcon install)."""
    try:
        prefix = Path(get_package_prefix(package))
    except PackageNotFoundError as exc:
        raise FileNotFoundError(
            f'package {package} is not installed: run `make build` and `source scripts/env.sh`'
        ) from exc
    path = prefix / 'lib' / package / name
    if not path.is_file():
        raise FileNotFoundError(f'{path} does not exist (rebuild with `make build`)')
    return path


class NodeProcessError(RuntimeError):
    """A child process died, or did not do what was waited for in time."""


class NodeProcess:
    """One executable running as a child process, its output in `log_path`.

    Args:
        name: What to call it in messages.
        argv: The command line (executable first).
        log_path: File that receives its stdout and stderr.
        env: Environment (default: this process's).
    """

    def __init__(
        self,
        name: str,
        argv: Sequence[str | Path],
        log_path: Path,
        env: dict[str, str] | None = None,
    ) -> None:
        self.name = name
        self.argv = [str(a) for a in argv]
        self.log_path = Path(log_path)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, 'wb')  # noqa: SIM115 (closed in stop)
        self.popen = subprocess.Popen(
            self.argv,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=env if env is not None else os.environ.copy(),
            start_new_session=True,
        )

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors='replace')

    def tail(self, lines: int = 20) -> str:
        return '\n'.join(self.output().splitlines()[-lines:])

    def check_alive(self) -> None:
        """Raise NodeProcessError (with the end of its log) if it has exited."""
        rc = self.popen.poll()
        if rc is not None:
            raise NodeProcessError(
                f'{self.name} exited with code {rc}; the end of {self.log_path}:\n{self.tail()}'
            )

    def wait_for_output(self, text: str, timeout_s: float) -> None:
        """Wait until the process prints `text` (raise if it exits or time runs out)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.output():
                return
            self.check_alive()
            time.sleep(0.05)
        raise NodeProcessError(
            f'{self.name} did not print {text!r} within {timeout_s:.0f} s; '
            f'the end of {self.log_path}:\n{self.tail()}'
        )

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 30.0) -> int:
        """Send `sig`, wait for the exit and return its code (SIGKILL after `timeout_s`:
        then the code is -9)."""
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
        try:
            rc = self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(self.popen.pid, signal.SIGKILL)
            rc = self.popen.wait()
        finally:
            self._log.close()
        return rc

    def kill(self) -> None:
        """SIGKILL the whole process group if it still runs (clean-up on errors)."""
        if self.popen.poll() is None:
            os.killpg(self.popen.pid, signal.SIGKILL)
            self.popen.wait()
        self._log.close()
