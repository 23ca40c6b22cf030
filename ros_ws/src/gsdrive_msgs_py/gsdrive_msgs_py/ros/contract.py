"""The wire contract in one import: topic/frame names and QoS presets.

    from gsdrive_msgs_py.ros.contract import Topics, CAMERA_PUB_QOS, EGO_FRAME

Every stack node (sim, policy, record, replay) starts in `DEFAULT_NAMESPACE` and creates
its topics and services with relative names, so the standard `--ros-args -r __ns:=/sim1`
(or a launch file's `namespace:=`) moves it with everything it offers, and node names are
unique per namespace. The former `namespace` parameters are gone: a node given one refuses
to start and names the remap (`refuse_namespace_parameter`).
"""

from collections.abc import Iterable, Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import QoSProfile

from gsdrive_msgs_py.core.names import (  # noqa: F401
    DEFAULT_NAMESPACE,
    EGO_FRAME,
    WORLD_FRAME,
    Topics,
    normalize_namespace,
)
from gsdrive_msgs_py.ros.qos import (  # noqa: F401
    CAMERA_PUB_QOS,
    CAMERA_SUB_QOS,
    CLOCK_QOS,
    LATCHED_QOS,
    RELIABLE_QOS,
)


def publisher_qos(topics: Topics, topic: str) -> QoSProfile:
    """The QoS a stack node publishes `topic` with (what episode MCAPs record as offered)."""
    if (
        topic.endswith('/image_raw')
        or topic.endswith('/camera_info')
        or topic.endswith('/image_raw/compressed')
        or topic == topics.lidar
    ):
        return CAMERA_PUB_QOS
    if topic in (
        topics.camera_rig,
        topics.route,
        topics.route_left_edge,
        topics.route_right_edge,
        topics.tf_static,
    ):
        return LATCHED_QOS
    if topic == topics.clock or topic == '/clock':
        return CLOCK_QOS
    return RELIABLE_QOS


def declare_startup_parameter(
    node: Node,
    name: str,
    default: object,
    description: str,
    lo: float | None = None,
    hi: float | None = None,
    dynamic_typing: bool = False,
) -> object:
    """Declare a parameter that the node reads once, at start-up, and return its value.

    Read-only, so `ros2 param set` says so instead of reporting success and changing
    nothing. `lo`..`hi` (inclusive) is an integer range for an integer default, a
    floating-point one otherwise; `dynamic_typing` takes a value of any type.
    """
    d = ParameterDescriptor(
        description=description + ' (read at start-up)',
        read_only=True,
        dynamic_typing=dynamic_typing,
    )
    if lo is not None and isinstance(default, int) and not isinstance(default, bool):
        d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
    elif lo is not None:
        d.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
    return node.declare_parameter(name, default, d).value


def declare_startup_parameters(node: Node, specs: Iterable[Sequence[object]]) -> dict[str, object]:
    """`declare_startup_parameter` for each spec (its positional arguments after the node:
    name, default, description[, lo, hi, ...]), in order: name -> value."""
    return {str(spec[0]): declare_startup_parameter(node, *spec) for spec in specs}


def refuse_namespace_parameter(node: Node) -> None:
    """Declare the removed `namespace` parameter, and refuse a value for it.

    Left undeclared, `-p namespace:=/sim1` would be ignored without a word and the node
    would run under the default namespace, beside the other stack it was meant to leave.

    Raises:
        ValueError: A `namespace` was given; the message names the standard remap.
    """
    value = node.declare_parameter(
        'namespace',
        '',
        ParameterDescriptor(
            description='Removed: start the node in a namespace with --ros-args -r __ns:=/NS '
            '(a value here is refused)',
            read_only=True,
        ),
    ).value
    if value:
        raise ValueError(
            f'the namespace parameter is gone: start the node with '
            f'`--ros-args -r __ns:={value}` instead of `-p namespace:={value}` '
            f'(it moves the node with all its topics and services)'
        )
