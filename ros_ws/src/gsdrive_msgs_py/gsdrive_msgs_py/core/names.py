"""Topic, service and frame names of the stack, under one namespace.

`Topics('/gsdrive')` gives every absolute name a sim, policy, recorder or trainer uses
under `/gsdrive`; `Topics.relative_names()` gives the same names relative (`camera/front/
image_raw`, `sim/reset`), which is what the nodes create, so that the standard
`--ros-args -r __ns:=/sim1` moves a node with all its topics and services. Several
simulators in one DDS domain each run in their own namespace ('/sim0', '/sim1', ...);
their clocks live at `<ns>/clock` too, and nodes that follow one of them remap `/clock` to
it (`--ros-args -r /clock:=/sim0/clock -p use_sim_time:=true`).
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
        raise ValueError(
            f'invalid ROS namespace {namespace!r}: use letters, digits and _ '
            'in /-separated tokens that start with a letter'
        )
    return ns


@dataclass(frozen=True)
class Topics:
    """All names of one stack instance. Camera topics are per rig camera name.

    Attributes:
        namespace: The stack's namespace ('' for the root); ignored when `relative`.
        relative: Names relative to the node that uses them (no leading '/'), resolved by
            rcl in the node's namespace: what the nodes create (`Topics.relative_names()`).
    """

    namespace: str = DEFAULT_NAMESPACE
    relative: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(
            self, 'namespace', '' if self.relative else normalize_namespace(self.namespace)
        )

    @classmethod
    def relative_names(cls) -> Topics:
        """The names relative to a node's namespace (`camera/front/image_raw`, ...)."""
        return cls('', relative=True)

    def _n(self, rel: str) -> str:
        return rel if self.relative else f'{self.namespace}/{rel}'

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
    def route_left_edge(self) -> str:
        """Latched nav_msgs/Path in the world frame: the drivable area's boundary on the
        route's left, one pose per route vertex (`Route.left_edge_xy`), stamped as the
        route."""
        return self._n('route/left_edge')

    @property
    def route_right_edge(self) -> str:
        """Latched nav_msgs/Path: the boundary on the route's right (`Route.right_edge_xy`)."""
        return self._n('route/right_edge')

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

    # TF is global, as tf2, RViz and Foxglove expect it (absolute even in relative names):
    # written into every episode MCAP and published live by the sim node. Several sims on
    # one domain keep theirs apart the way nav2's multi-robot launch does:
    # `-r /tf:=tf -r /tf_static:=tf_static` puts each under its namespace.
    @property
    def tf(self) -> str:
        return '/tf'

    @property
    def tf_static(self) -> str:
        return '/tf_static'

    def sensor_topics(self, cameras: tuple[str, ...] = CAMERA_NAMES) -> tuple[str, ...]:
        """Every topic a sim publishes for an episode (what `record` takes by default)."""
        per_cam = tuple(t for cam in cameras for t in (self.image(cam), self.camera_info(cam)))
        return per_cam + (
            self.camera_rig,
            self.detections,
            self.detection_markers,
            self.odometry,
            self.route,
            self.route_left_edge,
            self.route_right_edge,
            self.clock,
            self.step_info,
        )

    def all_topics(self, cameras: tuple[str, ...] = CAMERA_NAMES) -> tuple[str, ...]:
        return self.sensor_topics(cameras) + (
            self.trajectories,
            self.plan,
            self.action,
            self.tf,
            self.tf_static,
        )

    def owns(self, topic: str) -> bool:
        """True when `topic` lies under this namespace (an absolute name)."""
        if self.relative:
            raise ValueError('relative Topics own no absolute names')
        prefix = self.namespace + '/'
        return topic.startswith(prefix)
