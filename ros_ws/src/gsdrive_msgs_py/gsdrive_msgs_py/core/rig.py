"""The surround camera rig that the simulator renders and the policy sees.

One definition for both sides: camera names, pinhole intrinsics and the pose of each
camera's optical frame in the ego frame (rear-axle midpoint, x forward, y left, z up).
The optical frame follows the ROS convention: z forward, x right, y down.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

CAMERA_NAMES: tuple[str, ...] = (
    'front',
    'front_left',
    'front_right',
    'back',
    'back_left',
    'back_right',
)

# Rotation taking optical-frame vectors (z fwd, x right, y down) to a body frame looking
# along +x (x fwd, y left, z up): columns are the optical axes expressed in the body frame.
R_BODY_OPTICAL = np.array(
    [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]],
)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of one camera (no distortion).

    Attributes:
        width: Image width [px].
        height: Image height [px].
        fx, fy: Focal lengths [px].
        cx, cy: Principal point [px].
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f'image size must be positive, got {self.width}x{self.height}')
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(math.isfinite(v) for v in values) or self.fx <= 0 or self.fy <= 0:
            raise ValueError(f'intrinsics must be finite with positive focal lengths: {values}')

    @property
    def K(self) -> np.ndarray:  # [3, 3]
        """The 3x3 intrinsic matrix."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]],
        )

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> CameraIntrinsics:
        """Build from a 3x3 (or 9-element row-major) intrinsic matrix."""
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        if K[0, 1] != 0.0 or K[1, 0] != 0.0 or K[2, 0] != 0.0 or K[2, 1] != 0.0 or K[2, 2] != 1.0:
            raise ValueError(f'K is not a skew-free pinhole matrix: {K.tolist()}')
        return cls(
            int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        )

    @classmethod
    def from_hfov(cls, width: int, height: int, hfov_rad: float) -> CameraIntrinsics:
        """Square pixels, centred principal point, given horizontal field of view."""
        f = 0.5 * width / math.tan(0.5 * hfov_rad)
        return cls(width, height, f, f, 0.5 * width, 0.5 * height)

    def scaled(self, width: int, height: int) -> CameraIntrinsics:
        """The same camera resampled to another image size."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(
            width, height, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy
        )


@dataclass(frozen=True)
class Camera:
    """One camera of the rig.

    Attributes:
        name: Rig name, one of CAMERA_NAMES for the nuScenes rig.
        frame_id: Optical frame id carried by its Image and CameraInfo.
        intrinsics: Pinhole intrinsics.
        T_ego_camera: [4, 4] pose of the optical frame in the ego frame
            (p_ego = R @ p_cam + t).
    """

    name: str
    frame_id: str
    intrinsics: CameraIntrinsics
    T_ego_camera: np.ndarray = field(repr=False)  # [4, 4]

    def __post_init__(self) -> None:
        T = np.asarray(self.T_ego_camera, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f'camera {self.name!r}: T_ego_camera must be [4, 4], got {T.shape}')
        if not np.isfinite(T).all():
            raise ValueError(f'camera {self.name!r}: T_ego_camera has NaN/inf')
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or abs(np.linalg.det(R) - 1) > 1e-6:
            raise ValueError(f'camera {self.name!r}: T_ego_camera rotation is not orthonormal')
        if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
            raise ValueError(f'camera {self.name!r}: T_ego_camera last row must be 0 0 0 1')
        T = T.copy()
        T.setflags(write=False)
        object.__setattr__(self, 'T_ego_camera', T)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            self.name == other.name
            and self.frame_id == other.frame_id
            and self.intrinsics == other.intrinsics
            and np.array_equal(self.T_ego_camera, other.T_ego_camera)
        )

    def __hash__(self) -> int:
        return hash((self.name, self.frame_id, self.intrinsics, self.T_ego_camera.tobytes()))


def optical_frame_id(name: str) -> str:
    """Optical frame id of a rig camera, e.g. 'cam_front_optical'."""
    return f'cam_{name}_optical'


def pose_ego_camera(
    x_m: float, y_m: float, z_m: float, yaw_rad: float, pitch_rad: float = 0.0
) -> np.ndarray:  # [4, 4]
    """T_ego_camera of an optical frame at (x, y, z) looking along yaw (and down by pitch)."""
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    R_yaw = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    R_pitch = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    T = np.eye(4)
    T[:3, :3] = R_yaw @ R_pitch @ R_BODY_OPTICAL
    T[:3, 3] = (x_m, y_m, z_m)
    return T


@dataclass(frozen=True)
class CameraRig:
    """An ordered set of cameras with unique names and frame ids."""

    cameras: tuple[Camera, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, 'cameras', tuple(self.cameras))
        if not self.cameras:
            raise ValueError('a camera rig needs at least one camera')
        names = [c.name for c in self.cameras]
        frames = [c.frame_id for c in self.cameras]
        if len(set(names)) != len(names) or len(set(frames)) != len(frames):
            raise ValueError(f'camera names and frame ids must be unique: {names} {frames}')

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def __len__(self) -> int:
        return len(self.cameras)

    def __getitem__(self, name: str) -> Camera:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f'no camera {name!r} in rig {self.names}')

    def camera_for_frame(self, frame_id: str) -> Camera:
        for cam in self.cameras:
            if cam.frame_id == frame_id:
                return cam
        raise KeyError(f'no camera with frame id {frame_id!r} in rig {self.names}')

    @property
    def K(self) -> np.ndarray:  # [C, 3, 3]
        return np.stack([c.intrinsics.K for c in self.cameras])

    @property
    def T_ego_camera(self) -> np.ndarray:  # [C, 4, 4]
        return np.stack([c.T_ego_camera for c in self.cameras])

    def scaled(self, width: int, height: int) -> CameraRig:
        """The same rig with every camera resampled to width x height."""
        return CameraRig(
            tuple(
                Camera(c.name, c.frame_id, c.intrinsics.scaled(width, height), c.T_ego_camera)
                for c in self.cameras
            )
        )

    def to_dict(self) -> dict:
        """Plain-data form (the calibration YAML layout)."""
        return {
            'cameras': [
                {
                    'name': c.name,
                    'frame_id': c.frame_id,
                    'width': c.intrinsics.width,
                    'height': c.intrinsics.height,
                    'K': [float(v) for v in c.intrinsics.K.reshape(-1)],
                    'T_ego_camera': [[float(v) for v in row] for row in c.T_ego_camera],
                }
                for c in self.cameras
            ]
        }

    @classmethod
    def from_dict(cls, data: dict) -> CameraRig:
        try:
            entries = data['cameras']
            cameras = tuple(
                Camera(
                    str(e['name']),
                    str(e['frame_id']),
                    CameraIntrinsics.from_K(
                        np.asarray(e['K'], dtype=np.float64), int(e['width']), int(e['height'])
                    ),
                    np.asarray(e['T_ego_camera'], dtype=np.float64),
                )
                for e in entries
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f'malformed camera rig description: missing or bad {exc}') from exc
        return cls(cameras)

    def digest(self) -> str:
        """Short stable hash of names, frames, intrinsics and extrinsics (6 decimals)."""
        canon = json.dumps(_round_floats(self.to_dict()), sort_keys=True)
        return hashlib.sha256(canon.encode()).hexdigest()[:16]

    def save_yaml(self, path: str | Path) -> None:
        """Write the calibration YAML that `load_yaml` reads."""
        Path(path).write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))

    @classmethod
    def load_yaml(cls, path: str | Path) -> CameraRig:
        """Read a calibration YAML (as written by `save_yaml`)."""
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as exc:
            raise ValueError(f'cannot read camera calibration {path}: {exc}') from exc
        if not isinstance(data, dict):
            raise ValueError(f'camera calibration {path} is not a mapping')
        return cls.from_dict(data)


def _round_floats(value: object) -> object:
    if isinstance(value, float):
        return round(value, 6) + 0.0  # + 0.0 folds -0.0 into 0.0
    if isinstance(value, list):
        return [_round_floats(v) for v in value]
    if isinstance(value, dict):
        return {k: _round_floats(v) for k, v in value.items()}
    return value


# nuScenes-like mounting: (x, y, z) [m] in the rear-axle ego frame, yaw [deg], horizontal FOV
# [deg]. Positions follow nuScenes' calibrated sensors; the back camera is the wide one.
_NUSCENES_MOUNTS: dict[str, tuple[float, float, float, float, float]] = {
    'front': (1.70, 0.00, 1.51, 0.0, 70.0),
    'front_left': (1.52, 0.49, 1.51, 55.0, 70.0),
    'front_right': (1.52, -0.49, 1.51, -55.0, 70.0),
    'back': (0.03, 0.00, 1.58, 180.0, 110.0),
    'back_left': (1.03, 0.48, 1.56, 110.0, 70.0),
    'back_right': (1.04, -0.48, 1.56, -110.0, 70.0),
}

DEFAULT_WIDTH = 448
DEFAULT_HEIGHT = 256


def nuscenes_rig(width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT) -> CameraRig:
    """The six-camera nuScenes-style rig of the project at the given image size."""
    cams = []
    for name in CAMERA_NAMES:
        x, y, z, yaw_deg, hfov_deg = _NUSCENES_MOUNTS[name]
        intr = CameraIntrinsics.from_hfov(width, height, math.radians(hfov_deg))
        cams.append(
            Camera(
                name, optical_frame_id(name), intr, pose_ego_camera(x, y, z, math.radians(yaw_deg))
            )
        )
    return CameraRig(tuple(cams))
