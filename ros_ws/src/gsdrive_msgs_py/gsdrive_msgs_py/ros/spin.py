"""Spin a node until SIGINT/SIGTERM, the way every gsdrive executable does.

rclpy 7.1.6 shuts the context down from its signal handler; depending on where the
executor is at that moment, spin ends with KeyboardInterrupt, ExternalShutdownException,
or (a race inside the executor building its wait set) an RCLError about an invalid context.
All three mean "shut down": only an RCLError while the context is still valid is a failure.
"""

from __future__ import annotations

import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


def spin_until_shutdown(node: Node) -> None:
    """rclpy.spin(node), returning normally on SIGINT/SIGTERM."""
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError:
        if node.context.ok():
            raise
