"""The six-camera grid: 2 x 3 labelled tiles (`GRID_LAYOUT`) over a caption bar."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from gsdrive_msgs_py.core import CAMERA_NAMES
from training.visualize.draw import (
    BAR,
    TEXT,
    put_label,
    title_bar,
)

# The 2 x 3 camera grid: front row left to right, then the back row as seen facing forward.
GRID_LAYOUT: tuple[tuple[str, ...], ...] = (
    ('front_left', 'front', 'front_right'),
    ('back_left', 'back', 'back_right'),
)


# --- the camera grid --------------------------------------------------------------------------


def camera_grid(
    images: Mapping[str, np.ndarray] | Sequence[np.ndarray] | np.ndarray,
    names: Sequence[str] = CAMERA_NAMES,
    caption: str = '',
    tile_size: tuple[int, int] | None = None,
) -> np.ndarray:  # [H, W, 3] BGR
    """The six cameras in a 2 x 3 grid (`GRID_LAYOUT`), each labelled, over a caption bar.

    Args:
        images: [H, W, 3] uint8 RGB images: a dict by camera name, or a sequence / [N, H, W,
            3] array in the order of `names` (`Simulator.render_rgb8` gives [N_cam, H, W, 3]
            in the rig's order). A camera of the layout that is missing gets a dark tile.
        names: Camera names of a sequence's images (default `CAMERA_NAMES`).
        caption: Text of the bar below the grid ('' : no bar).
        tile_size: Resize every image to (width, height) [px] (default: the first image's
            size; images of different sizes are resized to it).

    Returns:
        [2 * (h + 2) (+ caption bar), 3 * (w + 2), 3] uint8 BGR, one pixel of border around
        every tile.
    """
    if isinstance(images, Mapping):
        by_name = {str(k): np.asarray(v) for k, v in images.items()}
    else:
        seq = list(images)
        if len(seq) != len(names):
            raise ValueError(f'{len(seq)} images but {len(names)} names')
        by_name = {str(n): np.asarray(im) for n, im in zip(names, seq, strict=True)}
    for name, im in by_name.items():
        if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
            raise ValueError(
                f'camera {name!r}: expected [H, W, 3] uint8, got {list(im.shape)} {im.dtype}'
            )
    if not by_name:
        raise ValueError('camera_grid needs at least one image')
    first = next(iter(by_name.values()))
    w, h = tile_size if tile_size is not None else (first.shape[1], first.shape[0])
    scale = max(0.4, min(1.0, h / 360.0))
    rows = []
    for row in GRID_LAYOUT:
        tiles = []
        for name in row:
            if name in by_name:
                tile = cv2.cvtColor(by_name[name], cv2.COLOR_RGB2BGR)
                if tile.shape[:2] != (h, w):
                    tile = cv2.resize(tile, (w, h), interpolation=cv2.INTER_AREA)
                label = name
            else:
                tile = np.full((h, w, 3), BAR, dtype=np.uint8)
                label = f'{name} (no image)'
            put_label(tile, label, (0, 0), scale, TEXT, 1, 4)
            tiles.append(np.pad(tile, ((1, 1), (1, 1), (0, 0))))
        rows.append(np.concatenate(tiles, axis=1))
    grid = np.concatenate(rows, axis=0)
    if caption:
        grid = np.concatenate([grid, title_bar(caption, grid.shape[1], 0.5)])
    return grid


def grid_cell(
    index: int,
    names: Sequence[str],
    tile_size: tuple[int, int],
) -> tuple[int, int, int, int]:
    """Where camera `names[index]` lands in `camera_grid`: (row0, col0, row1, col1) [px]."""
    name = names[index]
    w, h = tile_size
    for r, row in enumerate(GRID_LAYOUT):
        if name in row:
            c = row.index(name)
            return r * (h + 2) + 1, c * (w + 2) + 1, r * (h + 2) + 1 + h, c * (w + 2) + 1 + w
    raise ValueError(f'camera {name!r} is not in the grid layout {GRID_LAYOUT}')
