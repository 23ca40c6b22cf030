"""Imitation-learning samples from episode MCAPs (any source: sim, replayed drive, importer).

Each frame of an episode becomes a sample when the episode continues for the whole
trajectory horizon after it: the expert's future trajectory is the ego's own future poses
at +0.5 s ... +3.0 s, expressed in the ego frame of the frame; the expert action is the
action recorded for that frame (the sim's expert) or, in logs without actions, the anchor
pair nearest to the first future point.

Images are resized to the policy's input once, when an episode is loaded; intrinsics are
scaled to match.

A file holding several episodes (a live recording across `sim/reset`: the stamps restart)
gives the samples of each; a future trajectory never crosses an episode boundary
(`EpisodeReader` splits the file and labels each frame with its `episode_index`).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from gsdrive_msgs_py.core import (
    DEFAULT_ANCHOR_GRID,
    TRAJECTORY_SPEC,
    AnchorGrid,
    CameraIntrinsics,
    CameraRig,
    Detections,
    EgoState,
    Route,
    TrajectorySpec,
    geometry,
)
from gsdrive_msgs_py.core.episode import EpisodeReader, EpisodeReadError, Frame

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DatasetConfig:
    """How episodes become samples.

    Attributes:
        image_width, image_height: Policy input size [px] (0 x 0: no images, for the
            image-free variant).
        spec: Trajectory spec of the expert futures.
        grid: Anchor grid of the expert actions.
        stamp_tolerance_ns: Largest error of a future pose's stamp vs the spec's times.
    """

    image_width: int = 112
    image_height: int = 64
    spec: TrajectorySpec = field(default_factory=lambda: TRAJECTORY_SPEC)
    grid: AnchorGrid = field(default_factory=lambda: DEFAULT_ANCHOR_GRID)
    stamp_tolerance_ns: int = 50_000_000

    def __post_init__(self) -> None:
        if (
            (self.image_width == 0) != (self.image_height == 0)
            or self.image_width < 0
            or self.image_height < 0
        ):
            raise ValueError(
                f'image size must be positive (or 0x0 for none), got '
                f'{self.image_width}x{self.image_height}'
            )

    @property
    def with_images(self) -> bool:
        return self.image_width > 0


@dataclass(frozen=True)
class Sample:
    """One IL example.

    Attributes:
        episode: Source file.
        stamp_ns: Frame stamp.
        images: Camera name -> [H, W, 3] uint8 at the policy size (empty without images).
        intrinsics: Camera name -> intrinsics at the policy size.
        rig: Camera rig (extrinsics) of the episode.
        detections: Agents at the frame (ego frame).
        ego: Ego state at the frame (world frame).
        route: The route (world frame).
        future_xy: [T, 2] expert trajectory in the ego frame [m].
        action_xy: (index_x, index_y) expert anchor indices.
        episode_index: Which episode of the file the sample is from (0: the first).
    """

    episode: str
    stamp_ns: int
    images: dict[str, np.ndarray]
    intrinsics: dict[str, CameraIntrinsics]
    rig: CameraRig | None
    detections: Detections
    ego: EgoState
    route: Route | None
    future_xy: np.ndarray  # [T, 2]
    action_xy: tuple[int, int]
    episode_index: int = 0


def world_to_ego(points_xy: np.ndarray, ego: EgoState) -> np.ndarray:  # [N, 2]
    """World-frame points [N, 2] -> the ego frame of `ego`."""
    return geometry.world_to_ego(points_xy, (ego.x_m, ego.y_m), ego.yaw_rad)


def _resize(frame: Frame, config: DatasetConfig) -> tuple[dict, dict]:
    if not config.with_images:
        return {}, {}
    size = (config.image_width, config.image_height)
    images = {
        name: cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        for name, img in frame.images.items()
    }
    intr = {name: i.scaled(*size) for name, i in frame.intrinsics.items()}
    return images, intr


def episode_samples(
    path: str | Path, config: DatasetConfig = DatasetConfig(), on_error: str = 'raise'
) -> list[Sample]:
    """Every complete sample of an episode MCAP, in file order (episode by episode when
    it holds several).

    Args:
        path: Episode file.
        config: Sample construction.
        on_error: 'raise' on a damaged file, or 'stop' (use its readable part).
    """
    return _episode_samples(path, config, on_error)[0]


def _episode_samples(
    path: str | Path, config: DatasetConfig, on_error: str
) -> tuple[list[Sample], str]:
    """`episode_samples`, and why there are none ('' when there are some)."""
    reader = EpisodeReader(path, on_error=on_error)
    read = list(reader)
    frames = [f for f in read if f.ego is not None]
    spec = config.spec
    dt_ns = int(round(spec.dt_s * 1e9))
    # Futures are looked up within the frame's own episode (stamps restart in the next).
    by_stamp: dict[int, dict[int, Frame]] = {}
    for f in frames:
        by_stamp.setdefault(f.episode_index, {})[f.stamp_ns] = f
    stamps = {e: np.array(sorted(fs), dtype=np.int64) for e, fs in by_stamp.items()}
    samples = []
    for f in frames:
        own, own_stamps = by_stamp[f.episode_index], stamps[f.episode_index]
        future = []
        for j in range(1, spec.num_points + 1):
            target = f.stamp_ns + j * dt_ns
            k = int(np.searchsorted(own_stamps, target))
            near = [
                s
                for s in own_stamps[max(k - 1, 0) : k + 1]
                if abs(s - target) <= config.stamp_tolerance_ns
            ]
            if not near:
                break
            future.append(own[int(near[0])].ego)
        if len(future) < spec.num_points:
            continue
        fut = world_to_ego(np.array([(e.x_m, e.y_m) for e in future]), f.ego)
        if f.action is not None:
            config.grid.check_indices(f.action.index_x, f.action.index_y)
            action = (f.action.index_x, f.action.index_y)
        else:
            ix, iy = config.grid.nearest(fut[0, 0], fut[0, 1])
            action = (int(ix), int(iy))
        images, intr = _resize(f, config)
        samples.append(
            Sample(
                str(path),
                f.stamp_ns,
                images,
                intr,
                f.rig,
                f.detections,
                f.ego,
                f.route,
                fut.astype(np.float32),
                action,
                f.episode_index,
            )
        )
    log.info(
        '%s: %d episode(s), %d frames, %d samples', path, len(by_stamp), len(frames), len(samples)
    )
    return samples, '' if samples else _why_no_samples(reader, read, frames, config)


def _why_no_samples(
    reader: EpisodeReader, read: list[Frame], frames: list[Frame], config: DatasetConfig
) -> str:
    """What an episode file without samples lacks, in words."""
    t = reader.topics
    if not read:
        return (
            f'no frames: no camera images under {t.namespace or "/"} (the topics the '
            f'file was recorded with; {reader.frames_dropped} frames dropped for '
            'missing cameras)'
        )
    if not frames:
        return f'{len(read)} frames, none with odometry ({t.odometry})'
    longest = max(
        sum(1 for f in frames if f.episode_index == e) for e in {f.episode_index for f in frames}
    )
    return (
        f'{len(frames)} frames, but no frame has the {config.spec.num_points} future '
        f'poses ({config.spec.num_points * config.spec.dt_s:.1f} s) of a sample within '
        f'its episode (the longest has {longest} frames)'
    )


class DamagedEpisodeError(EpisodeReadError):
    """A damaged episode file stopped loading (an `EpisodeReadError` whose message also
    names `--skip-damaged`)."""

    def __init__(self, cause: EpisodeReadError) -> None:
        ValueError.__init__(
            self, f'{cause} (--skip-damaged skips damaged files, with a warning naming each)'
        )
        self.path, self.messages_read = cause.path, cause.messages_read
        self.readable_until_ns, self.byte_offset, self.file_size = (
            cause.readable_until_ns,
            cause.byte_offset,
            cause.file_size,
        )


def _sample_file(path: str | Path, config: DatasetConfig) -> list[Sample]:
    """The samples of a sample file, checked against the dataset config (its labels are
    stored, its images already at the policy's size)."""
    from training.sample_file import load_sample_file  # it imports Sample from here

    samples = load_sample_file(path)
    for s in samples[:1]:
        if config.with_images:
            sizes = {img.shape[:2] for img in s.images.values()}
            want = (config.image_height, config.image_width)
            if sizes != {want}:
                raise ValueError(
                    f'{path}: images of {sorted(sizes)} [h, w], the config wants '
                    f'{want} (a sample file keeps the size it was made at)'
                )
        if s.future_xy.shape != (config.spec.num_points, 2):
            raise ValueError(
                f'{path}: trajectories of {s.future_xy.shape}, the spec wants '
                f'{(config.spec.num_points, 2)}'
            )
    for s in samples:
        config.grid.check_indices(*s.action_xy)
    return samples


def load_samples(
    paths: Sequence[str | Path],
    config: DatasetConfig = DatasetConfig(),
    skip_damaged: bool = False,
) -> list[Sample]:
    """Samples of several episodes (in the order given).

    Args:
        paths: Episode files (.mcap), or sample files (.npz, `training.sample_file`: the
            aggregated datasets DAgger writes, labels included).
        config: Sample construction.
        skip_damaged: Skip a truncated or corrupt file with a warning that names it (and
            what was wrong) instead of raising `DamagedEpisodeError`.

    Raises:
        DamagedEpisodeError: A damaged file, without `skip_damaged` (its message says how
            to skip it).
        ValueError: No file gave a sample; the message says, per file, why.
    """
    out: list[Sample] = []
    skipped = []
    empty: dict[str, str] = {}  # file -> why it gave no sample
    for p in paths:
        if Path(p).suffix == '.npz':  # an aggregated sample file (training.sample_file)
            out.extend(_sample_file(p, config))
            continue
        try:
            samples, why = _episode_samples(p, config, 'raise')
        except EpisodeReadError as exc:
            if not skip_damaged:
                raise DamagedEpisodeError(exc) from None
            skipped.append(str(p))
            log.warning('skipping damaged episode %s: %s', p, exc)
            continue
        out.extend(samples)
        if why:
            empty[str(p)] = why
            log.warning('%s gave no samples: %s', p, why)
    if skipped:
        log.warning(
            'skipped %d damaged episode(s) of %d: %s', len(skipped), len(paths), ', '.join(skipped)
        )
    if not out:
        reasons = '; '.join(f'{p}: {w}' for p, w in empty.items()) or 'no files'
        raise ValueError(
            f'no samples in {len(paths)} episode file(s) ({len(skipped)} damaged): {reasons}'
        )
    return out
