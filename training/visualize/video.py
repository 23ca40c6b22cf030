"""The episode video: per step, the camera grid over the bird's-eye view at that step.

The package docstring (`training.visualize`) says why the frame rate and codec are what
they are.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

from gsdrive_msgs_py.core import CAMERA_NAMES
from training.visualize.bev import (
    BevConfig,
    BevView,
    episode_view,
    follow_view,
    footer_bar,
    render_background,
    render_bev,
)
from training.visualize.cameras import camera_grid
from training.visualize.draw import (
    even_size,
    title_bar,
)
from training.visualize.episode import (
    EpisodeArrays,
    MapArrays,
)

# --- the video --------------------------------------------------------------------------------


@dataclass(frozen=True)
class VideoConfig:
    """How an episode video is written.

    Attributes:
        steps_per_s: Sim steps shown per second of playback (2: real time at 0.5 s a step).
        frames_per_step: Frames written per step (container rate steps_per_s x this: 4 fps
            by default, which players handle better than 2).
        fourcc: OpenCV codec tag ('mp4v' works in this build; see the module docstring).
        follow_m: Width of a bird's-eye window that follows the ego [m] (None: the whole
            episode's fitted view, fixed).
        bev_aspect: Height / width of the bird's-eye panel (its width is the grid's).
        bev: Looks of the bird's-eye panel.
    """

    steps_per_s: float = 2.0
    frames_per_step: int = 2
    fourcc: str = 'mp4v'
    follow_m: float | None = 80.0
    bev_aspect: float = 0.5
    bev: BevConfig = field(default_factory=lambda: BevConfig(margin_m=15.0))

    def __post_init__(self) -> None:
        if not (self.steps_per_s > 0 and self.frames_per_step >= 1):
            raise ValueError('steps_per_s must be > 0 and frames_per_step >= 1')
        if len(self.fourcc) != 4:
            raise ValueError(f'fourcc must be 4 characters, got {self.fourcc!r}')
        if self.follow_m is not None and not self.follow_m > 0:
            raise ValueError(f'follow_m must be > 0 or None, got {self.follow_m}')
        if not 0.1 <= self.bev_aspect <= 2.0:
            raise ValueError(f'bev_aspect must be in [0.1, 2], got {self.bev_aspect}')

    @property
    def fps(self) -> float:
        """Frame rate of the container."""
        return self.steps_per_s * self.frames_per_step


class EpisodeVideo:
    """An MP4 of one episode, written a frame at a time (`add_frame(images, t_index)`).

    Each frame is the camera grid above the bird's-eye view at that step. The episode's
    arrays (small) are given up front; the camera images (large) come one step at a time,
    so nothing but the current frame is held. The writer opens on the first frame (its size
    is the grid's); every later frame must have the same camera image size.

    Args:
        path: The .mp4 to write.
        episode: The ego path, route, agents and failure marker of the whole episode.
        map_: The road map's layer, or None.
        title: First line of the title bar (a caption with the step, time and speed follows).
        config: Rate, codec and layout.
    """

    def __init__(
        self,
        path: str | Path,
        episode: EpisodeArrays,
        map_: MapArrays | None,
        title: str,
        config: VideoConfig = VideoConfig(),
    ) -> None:
        self.path = Path(path)
        self.episode = episode
        self.map = map_
        self.title = title
        self.config = config
        self.frames_written = 0
        self.frame_size: tuple[int, int] | None = None  # (width, height)
        self._writer: cv2.VideoWriter | None = None
        self._fixed: tuple[BevView, np.ndarray] | None = None  # fixed view, background

    def __enter__(self) -> EpisodeVideo:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def frame(
        self,
        images: Mapping[str, np.ndarray] | Sequence[np.ndarray] | np.ndarray | None,
        t_index: int,
        names: Sequence[str] = CAMERA_NAMES,
        caption: str | None = None,
    ) -> np.ndarray:  # [H, W, 3] uint8 BGR, even sizes
        """One frame: the camera grid (if images) above a title bar (the video's title, then
        the caption) and the bird's-eye view at t_index."""
        ep, cfg = self.episode, self.config
        if not 0 <= t_index < ep.num_steps:
            raise ValueError(f't_index {t_index} outside 0..{ep.num_steps - 1}')
        t_s = t_index * ep.dt_s
        text = (
            caption
            if caption is not None
            else (f'step {t_index}  t = {t_s:.1f} s  v = {ep.speed_mps[t_index]:.1f} m/s')
        )
        parts = [] if images is None else [camera_grid(images, names)]
        width = parts[0].shape[1] if parts else cfg.bev.max_size_px[0]
        head = title_bar(f'{self.title}\n{text}', width)
        foot_h = 44
        map_h = max(64, int(round(width * cfg.bev_aspect)) - head.shape[0] - foot_h)
        view, background = self._frame_view(t_index, (width, map_h))
        body = render_bev(ep, self.map, view, t_index, None, cfg.bev, background)
        parts += [head, body, footer_bar(view, width, cfg.bev)]
        return even_size(np.concatenate(parts))

    def _frame_view(
        self,
        t_index: int,
        size_px: tuple[int, int],
    ) -> tuple[BevView, np.ndarray | None]:
        """The bird's-eye view of a frame, and its background when it can be reused."""
        cfg, ep = self.config, self.episode
        if cfg.follow_m is None:
            if (
                self._fixed is None
                or (self._fixed[0].width_px, self._fixed[0].height_px) != size_px
            ):
                view = episode_view(ep, replace(cfg.bev, max_size_px=size_px, min_size_px=size_px))
                self._fixed = view, render_background(ep, self.map, view, cfg.bev)
            return self._fixed
        yaw = float(ep.ego_yaw_rad[t_index])
        ahead = cfg.follow_m / 6.0
        centre = ep.ego_xy_m[t_index] + ahead * np.array([math.cos(yaw), math.sin(yaw)])
        return follow_view(centre, cfg.follow_m, size_px), None

    def add_frame(
        self,
        images: Mapping[str, np.ndarray] | Sequence[np.ndarray] | np.ndarray | None,
        t_index: int,
        names: Sequence[str] = CAMERA_NAMES,
        caption: str | None = None,
    ) -> None:
        """Write the frame of step t_index (`frames_per_step` times).

        Args:
            images: The step's camera images (see `camera_grid`), or None (bird's-eye only).
            t_index: Sample index of the episode arrays.
            names: Camera names of a sequence's images.
            caption: Second line of the title bar (default: step, time and speed).
        """
        img = self.frame(images, t_index, names, caption)
        size = (img.shape[1], img.shape[0])
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            writer = cv2.VideoWriter(
                str(self.path), cv2.VideoWriter_fourcc(*self.config.fourcc), self.config.fps, size
            )
            if not writer.isOpened():
                raise ValueError(
                    f'OpenCV cannot write {self.path} with fourcc {self.config.fourcc!r}'
                )
            self._writer, self.frame_size = writer, size
        elif size != self.frame_size:
            raise ValueError(
                f'frame of step {t_index} is {size[0]}x{size[1]}, the video '
                f'{self.frame_size[0]}x{self.frame_size[1]}'
            )
        for _ in range(self.config.frames_per_step):
            self._writer.write(img)
        self.frames_written += self.config.frames_per_step

    def close(self) -> None:
        """Finish the file (idempotent)."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
