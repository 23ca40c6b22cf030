"""QoS presets of the stack and their rosbag2 YAML form.

- Cameras (Image, CameraInfo) are published RELIABLE with a short KEEP_LAST queue (images
  are large; depth 2 bounds memory), and subscribed BEST_EFFORT so a subscriber works with
  the simulator and with real camera drivers (which publish best effort) alike.
- Commands, plans, actions, detections and odometry: RELIABLE, KEEP_LAST(10).
- Static metadata (camera rig, route, /tf_static): RELIABLE + TRANSIENT_LOCAL (latched).
"""

from __future__ import annotations

import yaml
from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

CAMERA_PUB_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=2,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
CAMERA_SUB_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=2,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
RELIABLE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
LATCHED_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
CLOCK_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)

_HISTORY = {
    HistoryPolicy.KEEP_LAST: 'keep_last',
    HistoryPolicy.KEEP_ALL: 'keep_all',
    HistoryPolicy.SYSTEM_DEFAULT: 'system_default',
    HistoryPolicy.UNKNOWN: 'unknown',
}
_RELIABILITY = {
    ReliabilityPolicy.RELIABLE: 'reliable',
    ReliabilityPolicy.BEST_EFFORT: 'best_effort',
    ReliabilityPolicy.SYSTEM_DEFAULT: 'system_default',
    ReliabilityPolicy.UNKNOWN: 'unknown',
}
_DURABILITY = {
    DurabilityPolicy.VOLATILE: 'volatile',
    DurabilityPolicy.TRANSIENT_LOCAL: 'transient_local',
    DurabilityPolicy.SYSTEM_DEFAULT: 'system_default',
    DurabilityPolicy.UNKNOWN: 'unknown',
}
_LIVELINESS = {
    LivelinessPolicy.AUTOMATIC: 'automatic',
    LivelinessPolicy.MANUAL_BY_TOPIC: 'manual_by_topic',
    LivelinessPolicy.SYSTEM_DEFAULT: 'system_default',
    LivelinessPolicy.UNKNOWN: 'unknown',
}
# rosbag2 (Jazzy) writes infinite durations as this pair.
_INFINITE = {'sec': 9223372036, 'nsec': 854775807}


def _duration_dict(d: Duration) -> dict:
    ns = d.nanoseconds
    if ns <= 0 or ns >= 9223372036854775807:
        return dict(_INFINITE)
    return {'sec': ns // 1_000_000_000, 'nsec': ns % 1_000_000_000}


def _duration_from(d: dict) -> Duration:
    sec, nsec = int(d.get('sec', 0)), int(d.get('nsec', 0))
    if (sec, nsec) == (_INFINITE['sec'], _INFINITE['nsec']) or sec >= 2147483647:
        return Duration(nanoseconds=0)  # 0 is rclpy's "unspecified / infinite"
    return Duration(seconds=sec, nanoseconds=nsec)


def _policy(table: dict, value: object, what: str) -> object:
    if isinstance(value, int):  # Humble-era bags store the enum integers
        for policy in table:
            if int(policy) == value:
                return policy
    for policy, name in table.items():
        if name == value:
            return policy
    raise ValueError(f'unknown QoS {what} {value!r} in offered_qos_profiles')


def qos_to_dict(qos: QoSProfile) -> dict:
    return {
        'history': _HISTORY[qos.history],
        'depth': int(qos.depth),
        'reliability': _RELIABILITY[qos.reliability],
        'durability': _DURABILITY[qos.durability],
        'deadline': _duration_dict(qos.deadline),
        'lifespan': _duration_dict(qos.lifespan),
        'liveliness': _LIVELINESS[qos.liveliness],
        'liveliness_lease_duration': _duration_dict(qos.liveliness_lease_duration),
        'avoid_ros_namespace_conventions': bool(qos.avoid_ros_namespace_conventions),
    }


def offered_qos_yaml(profiles: list[QoSProfile]) -> str:
    """The `offered_qos_profiles` channel metadata string that rosbag2 writes."""
    return yaml.safe_dump([qos_to_dict(q) for q in profiles], sort_keys=False)


def qos_from_yaml(text: str) -> list[QoSProfile]:
    """Parse `offered_qos_profiles` (string or integer enums) back into profiles."""
    try:
        entries = yaml.safe_load(text) or []
    except yaml.YAMLError as exc:
        raise ValueError(f'offered_qos_profiles is not YAML: {exc}') from exc
    if not isinstance(entries, list):
        raise ValueError('offered_qos_profiles must be a YAML list')
    out = []
    for e in entries:
        depth = int(e.get('depth', 10)) or 10
        # What the ROS graph reports of a publisher (what recorders store, rosbag2's too)
        # has history 'unknown' and depth 0: DDS discovery does not carry them. A
        # publisher needs real ones: keep_last 10, and the documented defaults for any
        # other policy the graph left unknown.
        history = _policy(_HISTORY, e.get('history', 'keep_last'), 'history')
        if history in (HistoryPolicy.UNKNOWN, HistoryPolicy.SYSTEM_DEFAULT):
            history = HistoryPolicy.KEEP_LAST
        reliability = _policy(_RELIABILITY, e.get('reliability', 'reliable'), 'reliability')
        if reliability == ReliabilityPolicy.UNKNOWN:
            reliability = ReliabilityPolicy.RELIABLE
        durability = _policy(_DURABILITY, e.get('durability', 'volatile'), 'durability')
        if durability == DurabilityPolicy.UNKNOWN:
            durability = DurabilityPolicy.VOLATILE
        liveliness = _policy(_LIVELINESS, e.get('liveliness', 'automatic'), 'liveliness')
        if liveliness == LivelinessPolicy.UNKNOWN:
            liveliness = LivelinessPolicy.AUTOMATIC
        out.append(
            QoSProfile(
                history=history,
                depth=depth,
                reliability=reliability,
                durability=durability,
                deadline=_duration_from(e.get('deadline', {})),
                lifespan=_duration_from(e.get('lifespan', {})),
                liveliness=liveliness,
                liveliness_lease_duration=_duration_from(e.get('liveliness_lease_duration', {})),
                avoid_ros_namespace_conventions=bool(
                    e.get('avoid_ros_namespace_conventions', False)
                ),
            )
        )
    return out


def adapt_subscription_qos(offered: list[QoSProfile]) -> QoSProfile:
    """A subscription QoS that matches every offered profile without losing data.

    As rosbag2 does: RELIABLE only when every publisher is reliable, TRANSIENT_LOCAL only
    when every publisher is, and a deep queue so a recorder keeps up with bursts.
    """
    reliable = bool(offered) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    latched = bool(offered) and all(
        q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered
    )
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=100,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE),
    )
