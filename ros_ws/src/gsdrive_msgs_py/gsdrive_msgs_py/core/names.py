"""Topic, service and frame names of the stack, under one namespace.

`Topics('/gsdrive')` gives every name a sim, policy, recorder or trainer uses. Several
simulators in one DDS domain each take their own namespace ('/sim0', '/sim1', ...); their
clocks live at `<ns>/clock` too, and nodes that follow one of them remap `/clock` to it
(`--ros-args -r /clock:=/sim0/clock -p use_sim_time:=true`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from gsdrive_msgs_py.core.rig import CAMERA_NAMES

WORLD_FRAME = 'map'
EGO_FRAME = 'base_link'
DEFAULT_NAMESPACE = '/gsdrive'

_NAME_RE = re.compile(r'^(/[A-Za-z][A-Za-z0-9_]*)+$')


def normalize_namespace(namespace: str) -> str:
    """'/gsdrive', 'gsdrive' and '/gsdrive/' -> '/gsdrive'; '' or '/' -> ''."""
    ns = '/' + namespace.strip().strip('/')
    if ns == '/':
        return ''
    if not _NAME_RE.match(ns):
        raise ValueError(f'invalid ROS namespace {namespace!r}: use letters, digits and _ '
                         'in /-separated tokens that start with a letter')
    return ns


@dataclass(frozen=True)
class Topics:
    """All names of one stack instance. Camera topics are per rig camera name."""

    namespace: str = DEFAULT_NAMESPACE

    def __post_init__(self) -> None:
        object.__setattr__(self, 'namespace', normalize_namespace(self.namespace))

    def _n(self, rel: str) -> str:
        return f'{self.namespace}/{rel}'

    # Sensors (published by the sim node, or a replay of a real drive).
    def image(self, camera: str) -> str:
        return self._n(f'camera/{camera}/image_raw')

    def compressed_image(self, camera: str) -> str:
        return self._n(f'camera/{camera}/image_raw/compressed')

    def camera_info(self, camera: str) -> str:
        return self._n(f'camera/{camera}/camera_info')

    @property
    def camera_rig(self) -> str:
        """Latched gsdrive_interfaces/CameraRig: extrinsics camera -> ego."""
        return self._n('camera/rig')

    @property
    def lidar(self) -> str:
        """sensor_msgs/PointCloud2 (float32 x, y, z in the ego frame): LiDAR or depth points."""
        return self._n('lidar/points')

    @property
    def detections(self) -> str:
        return self._n('perception/detections')

    @property
    def detection_markers(self) -> str:
        return self._n('perception/detections/markers')

    @property
    def odometry(self) -> str:
        return self._n('ego/odom')

    @property
    def route(self) -> str:
        """Latched nav_msgs/Path in the world frame."""
        return self._n('route')

    @property
    def clock(self) -> str:
        return self._n('clock')

    # Policy outputs.
    @property
    def trajectories(self) -> str:
        return self._n('policy/trajectories')

    @property
    def plan(self) -> str:
        return self._n('policy/plan')

    @property
    def action(self) -> str:
        return self._n('policy/action')

    @property
    def step_info(self) -> str:
        """What each simulator step did (reward terms, events): `gsdrive_interfaces/StepInfo`."""
        return self._n('sim/step_info')

    # Simulator services.
    @property
    def srv_reset(self) -> str:
        return self._n('sim/reset')

    @property
    def srv_step(self) -> str:
        return self._n('sim/step')

    @property
    def srv_snapshot(self) -> str:
        return self._n('sim/snapshot')

    @property
    def srv_restore(self) -> str:
        return self._n('sim/restore')

    @property
    def srv_probe(self) -> str:
        return self._n('sim/probe')

    # TF is global, as RViz and Foxglove expect it: written into every episode MCAP (one
    # episode per file, so namespaces cannot collide there) and published live only where
    # tf2_msgs imports.
    @property
    def tf(self) -> str:
        return '/tf'

    @property
    def tf_static(self) -> str:
        return '/tf_static'

    def sensor_topics(self, cameras: tuple[str, ...] = CAMERA_NAMES) -> tuple[str, ...]:
        """Every topic a sim publishes for an episode (what `record` takes by default)."""
        per_cam = tuple(t for cam in cameras for t in (self.image(cam), self.camera_info(cam)))
        return per_cam + (self.camera_rig, self.detections, self.detection_markers,
                          self.odometry, self.route, self.clock, self.step_info)

    def all_topics(self, cameras: tuple[str, ...] = CAMERA_NAMES) -> tuple[str, ...]:
        return self.sensor_topics(cameras) + (self.trajectories, self.plan, self.action,
                                              self.tf, self.tf_static)

    def owns(self, topic: str) -> bool:
        """True when `topic` lies under this namespace."""
        prefix = self.namespace + '/'
        return topic.startswith(prefix)
