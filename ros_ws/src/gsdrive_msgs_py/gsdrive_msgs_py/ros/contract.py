"""The wire contract in one import: topic/frame names and QoS presets.

    from gsdrive_msgs_py.ros.contract import Topics, CAMERA_PUB_QOS, EGO_FRAME
"""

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
    if topic.endswith('/image_raw') or topic.endswith('/camera_info') \
            or topic.endswith('/image_raw/compressed') or topic == topics.lidar:
        return CAMERA_PUB_QOS
    if topic in (topics.camera_rig, topics.route, topics.tf_static):
        return LATCHED_QOS
    if topic == topics.clock or topic == '/clock':
        return CLOCK_QOS
    return RELIABLE_QOS
