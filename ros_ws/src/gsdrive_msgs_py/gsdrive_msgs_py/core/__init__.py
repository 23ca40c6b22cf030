"""Pure types of the GSDrive wire contract: no rclpy, no message modules."""

from gsdrive_msgs_py.core.anchors import (
    ANCHOR_GRIDS,
    DEFAULT_ANCHOR_GRID,
    RELEASE_ANCHOR_GRID,
    TRAJECTORY_SPEC,
    AnchorGrid,
    AnchorGridMismatch,
    TrajectorySpec,
    check_grid_hash,
)
from gsdrive_msgs_py.core.names import (
    DEFAULT_NAMESPACE,
    EGO_FRAME,
    WORLD_FRAME,
    Topics,
    normalize_namespace,
)
from gsdrive_msgs_py.core.rig import (
    CAMERA_NAMES,
    Camera,
    CameraIntrinsics,
    CameraRig,
    nuscenes_rig,
    optical_frame_id,
)
from gsdrive_msgs_py.core.types import (
    STATIC_TRACK_ID_BASE,
    STEP_REWARD_TERMS,
    AnchorAction,
    Detections,
    EgoState,
    MultiModeTrajectory,
    Route,
    StepReport,
)

__all__ = [
    'ANCHOR_GRIDS',
    'CAMERA_NAMES',
    'DEFAULT_ANCHOR_GRID',
    'DEFAULT_NAMESPACE',
    'EGO_FRAME',
    'RELEASE_ANCHOR_GRID',
    'STATIC_TRACK_ID_BASE',
    'STEP_REWARD_TERMS',
    'TRAJECTORY_SPEC',
    'WORLD_FRAME',
    'AnchorAction',
    'AnchorGrid',
    'AnchorGridMismatch',
    'Camera',
    'CameraIntrinsics',
    'CameraRig',
    'Detections',
    'EgoState',
    'MultiModeTrajectory',
    'Route',
    'StepReport',
    'Topics',
    'TrajectorySpec',
    'check_grid_hash',
    'normalize_namespace',
    'nuscenes_rig',
    'optical_frame_id',
]
