"""The shipped checkpoints in the installed package's share (ament index; no rclpy, no
Node), for the policy node and for the scripts that drive it without importing it."""

from __future__ import annotations

from pathlib import Path

from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

DEFAULT_CHECKPOINT = 'models/dagger_image_free_map.pt'


def default_checkpoint() -> Path:
    """The shipped default policy in the installed package's share (raises if missing)."""
    try:
        share = Path(get_package_share_directory('gsdrive_policy'))
    except PackageNotFoundError as exc:
        raise FileNotFoundError(
            'gsdrive_policy is not installed (colcon build, then source '
            'the install), so its default policy cannot be found; pass '
            '-p checkpoint:=FILE'
        ) from exc
    return share / DEFAULT_CHECKPOINT
