"""The policy node's parameters as a frozen config: one ROS parameter per field, read once
at start-up (`policy_node` declares them from `PolicyNodeConfig.parameters()`)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

from gsdrive_msgs_py.core import CAMERA_NAMES, Topics


def _help(text: str) -> dict[str, str]:
    return {'help': text}


@dataclass(frozen=True)
class PolicyNodeConfig:
    """What `ros2 run gsdrive_policy policy_node --ros-args -p NAME:=VALUE` sets.

    A field's `help` is its parameter's description; '{default_checkpoint}' in it names
    the shipped checkpoint. Sequences are kept as tuples.

    Raises:
        ValueError: not one image and one CameraInfo topic per camera, or an unknown
            image transport.
    """

    checkpoint: str = field(
        default='',
        metadata=_help(
            'Policy checkpoint (.pt) to load (default: the shipped {default_checkpoint})'
        ),
    )
    cameras: tuple[str, ...] = field(
        default=tuple(CAMERA_NAMES), metadata=_help("Rig camera names, in the policy's order")
    )
    image_topics: tuple[str, ...] = field(
        default=('',), metadata=_help("Image topic per camera (default: the contract's)")
    )
    camera_info_topics: tuple[str, ...] = field(
        default=('',), metadata=_help('CameraInfo topic per camera (default: contract)')
    )
    image_transport: str = field(
        default='raw',
        metadata=_help(
            "'raw' (sensor_msgs/Image rgb8 or bgr8) or 'compressed' (sensor_msgs/CompressedImage)"
        ),
    )
    calibration_yaml: str = field(
        default='',
        metadata=_help(
            'Camera extrinsics from this YAML instead of the rig topic (CameraRig.save_yaml '
            'layout)'
        ),
    )
    use_detections: bool = field(
        default=True,
        metadata=_help(
            'Subscribe to detections and act on the sets that have them (false: act without '
            'detections)'
        ),
    )
    sync_tolerance_s: float = field(
        default=0.03, metadata=_help('Largest stamp difference within one input set [s]')
    )
    stale_after_s: float = field(
        default=2.0, metadata=_help('Report inputs missing for this long [s]')
    )
    require_route: bool = field(
        default=True,
        metadata=_help(
            'Hold input sets until a route came (false: act on 50 m straight ahead until one '
            'comes)'
        ),
    )
    cfg_scale: float = field(
        default=0.0, metadata=_help("Classifier-free guidance scale (0: the checkpoint config's)")
    )
    ode_steps: int = field(
        default=0, metadata=_help("Flow ODE steps (0: the checkpoint config's)")
    )
    device: str = field(default='cpu', metadata=_help("Torch device, e.g. 'cpu' or 'cuda:0'"))

    def __post_init__(self) -> None:
        for name in ('cameras', 'image_topics', 'camera_info_topics'):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        n, images, infos = len(self.cameras), self.image_topic_names(), self.info_topic_names()
        if len(images) != n or len(infos) != n:
            raise ValueError(
                f'need one image and one camera_info topic per camera '
                f'({n}); got {len(images)} and {len(infos)}'
            )
        if self.image_transport not in ('raw', 'compressed'):
            raise ValueError(
                f"image_transport must be 'raw' or 'compressed', got {self.image_transport!r}"
            )

    @staticmethod
    def parameters() -> list[tuple[str, object, str]]:
        """(name, default, description) of every parameter, in declaration order."""
        out = []
        for f in fields(PolicyNodeConfig):
            default = list(f.default) if isinstance(f.default, tuple) else f.default
            out.append((f.name, default, f.metadata['help']))
        return out

    def image_topic_names(self) -> list[str]:
        """The image topic of each camera: the given ones, else the contract's (relative)."""
        t = Topics.relative_names()
        return [x for x in self.image_topics if x] or [
            t.compressed_image(c) if self.compressed else t.image(c) for c in self.cameras
        ]

    def info_topic_names(self) -> list[str]:
        """The CameraInfo topic of each camera: the given ones, else the contract's."""
        t = Topics.relative_names()
        return [x for x in self.camera_info_topics if x] or [
            t.camera_info(c) for c in self.cameras
        ]

    def sync_streams(self) -> list[str]:
        """The streams one input set joins by stamp: each camera, the odometry and, when
        used, the detections.

        Detections are required when used: as an optional stream they joined a set only
        when their callback happened to run before the odometry's, so the policy acted on
        some frames without the agents it was given (measured in `make demo`).
        """
        return (
            [f'cam:{c}' for c in self.cameras]
            + ['odom']
            + (['dets'] if self.use_detections else [])
        )

    def act_options(self) -> dict[str, float | int | None]:
        """`GSDrivePolicy.act`'s keyword arguments (None: the checkpoint config's)."""
        return {
            'cfg_scale': float(self.cfg_scale) or None,
            'ode_steps': int(self.ode_steps) or None,
        }

    @property
    def compressed(self) -> bool:
        """Images come as sensor_msgs/CompressedImage."""
        return self.image_transport == 'compressed'

    @property
    def sync_tolerance_ns(self) -> int:
        return int(float(self.sync_tolerance_s) * 1e9)

    @property
    def stale_after_ns(self) -> int:
        return int(float(self.stale_after_s) * 1e9)
