"""Message classes by ROS type name ('sensor_msgs/msg/Image'), both ways.

rosidl_runtime_py is not on PyPI for Jazzy; this is the small part of it the recorder and
replay need.
"""

from __future__ import annotations

import importlib


def typename_of(msg_type: type) -> str:
    """rclpy message class -> 'pkg/msg/Type'."""
    parts = msg_type.__module__.split('.')
    if len(parts) < 2 or parts[1] not in ('msg', 'srv', 'action'):
        raise ValueError(f'{msg_type!r} is not a generated ROS message class')
    return f'{parts[0]}/{parts[1]}/{msg_type.__name__}'


def import_message_type(typename: str) -> type:
    """'pkg/msg/Type' -> the rclpy message class; ImportError when it is not installed."""
    parts = typename.split('/')
    if len(parts) != 3 or not all(parts):
        raise ValueError(f'{typename!r} is not a ROS type name of the form pkg/msg/Type')
    pkg, kind, name = parts
    try:
        module = importlib.import_module(f'{pkg}.{kind}')
        return getattr(module, name)
    except (ImportError, AttributeError) as exc:
        raise ImportError(f'message type {typename} is not installed here: {exc}') from exc
