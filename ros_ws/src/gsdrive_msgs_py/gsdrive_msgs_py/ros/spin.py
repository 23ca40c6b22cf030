"""Spin a node until SIGINT/SIGTERM, the way every gsdrive executable does.

rclpy 7.1.6 shuts the context down from its signal handler; depending on where the
executor is at that moment, spin ends with KeyboardInterrupt, ExternalShutdownException,
or (a race inside the executor building its wait set) an RCLError about an invalid context.
All three mean "shut down": only an RCLError while the context is still valid is a failure.
"""

from __future__ import annotations

from collections.abc import Callable

import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node

# What a node constructor raises when its inputs are bad: logged, exit code 2.
START_ERRORS = (FileNotFoundError, FileExistsError, ValueError)


def spin_until_shutdown(node: Node) -> None:
    """rclpy.spin(node), returning normally on SIGINT/SIGTERM.

    A message the executor cannot take (rclpy raises a RuntimeError converting it, seen
    once in a suite run when a camera publisher was stopped while the node was reading
    its images) is logged and dropped: one bad message must not end a node, as a bad input
    does not.
    """
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    try:
        while node.context.ok():
            try:
                executor.spin_once(timeout_sec=0.25)
            except (KeyboardInterrupt, ExternalShutdownException):
                break
            except RCLError:
                if node.context.ok():
                    raise
                break
            except RuntimeError as exc:
                if not node.context.ok():
                    break
                node.get_logger().error(
                    f'dropped a message that could not be taken: {exc}', throttle_duration_sec=5.0
                )
    finally:
        executor.shutdown(timeout_sec=1.0)


def run_node(make_node: Callable[[], Node], args: list[str] | None, name: str) -> None:
    """The main() of a node executable: init, build, spin until a signal, clean up.

    A node that cannot start because of its inputs (a missing file, an output that exists,
    a bad parameter: FileNotFoundError / FileExistsError / ValueError from its constructor)
    logs why and exits with code 2.
    """
    rclpy.init(args=args)
    node = None
    try:
        node = make_node()
        spin_until_shutdown(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except START_ERRORS as exc:
        if node is not None:
            raise
        rclpy.logging.get_logger(name).error(str(exc))
        raise SystemExit(2) from exc
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
