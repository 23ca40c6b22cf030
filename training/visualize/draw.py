"""The bird's-eye view's and the camera grid's shared look: colours, text and sub-pixel
lines, and the title bar over every picture.

Colours are BGR (OpenCV's order), like every image of `training.visualize`. The cv2
drawing calls take fixed-point pixels with `SHIFT` fractional bits (`fixed_px`).
"""

from __future__ import annotations

import cv2
import numpy as np

Color = tuple[int, int, int]  # BGR

# Colours (BGR).
BACKGROUND: Color = (38, 34, 32)
ROAD: Color = (78, 74, 72)
ROAD_EDGE: Color = (170, 170, 170)
LANE_LINE: Color = (120, 150, 160)
OBSTACLE: Color = (105, 95, 90)
ROUTE: Color = (220, 60, 220)
AGENT: Color = (215, 205, 190)
AGENT_TRAIL: Color = (170, 160, 150)
EGO_FILL: Color = (255, 255, 255)
EGO_EDGE: Color = ROUTE
FAILURE: Color = (0, 0, 255)
GOAL: Color = (80, 200, 80)
BAR: Color = (24, 22, 20)
TEXT: Color = (235, 235, 235)
TEXT_DIM: Color = (170, 170, 170)

FONT = cv2.FONT_HERSHEY_SIMPLEX
SHIFT = 4  # sub-pixel bits of the cv2 drawing calls
ONE = 1 << SHIFT


def fixed_px(px: np.ndarray) -> np.ndarray:  # [..., 2] float -> int32 with SHIFT bits
    """Pixel coordinates in the fixed point of the cv2 drawing calls (`SHIFT` bits)."""
    return np.round(np.asarray(px) * ONE).astype(np.int32)


def polyline(
    img: np.ndarray, px: np.ndarray, color: Color, thickness: int, closed: bool = False
) -> None:
    """An anti-aliased sub-pixel polyline through `px` [P, 2], in place."""
    cv2.polylines(img, [fixed_px(px)], closed, color, thickness, cv2.LINE_AA, SHIFT)


def put_text(
    img: np.ndarray,
    text: str,
    org: tuple[int, int],
    scale: float,
    color: Color,
    thickness: int = 1,
) -> None:
    """Anti-aliased text with its baseline's left end at `org`, in place."""
    cv2.putText(img, text, org, FONT, scale, color, thickness, cv2.LINE_AA)


def put_label(
    img: np.ndarray,
    text: str,
    org: tuple[int, int],
    scale: float,
    color: Color,
    thickness: int = 1,
    pad: int = 3,
) -> None:
    """Text on a filled dark box; `org` is the box's top-left corner."""
    (tw, th), base = cv2.getTextSize(text, FONT, scale, thickness)
    x, y = org
    cv2.rectangle(img, (x, y), (x + tw + 2 * pad, y + th + base + 2 * pad), BAR, -1)
    put_text(img, text, (x + pad, y + pad + th), scale, color, thickness)


def text_width(text: str, scale: float, thickness: int = 1) -> int:
    """The width [px] `put_text` gives `text`."""
    return cv2.getTextSize(text, FONT, scale, thickness)[0][0]


def wrap_text(text: str, width_px: int, scale: float) -> list[str]:
    """Lines of `text` (split at newlines, then at spaces) that fit `width_px`."""
    lines = []
    for para in text.split('\n'):
        line = ''
        for word in para.split(' '):
            trial = word if not line else f'{line} {word}'
            if line and text_width(trial, scale) > width_px:
                lines.append(line)
                line = word
            else:
                line = trial
        lines.append(line)
    return lines


def even_size(img: np.ndarray) -> np.ndarray:
    """Pad the bottom / right edge by a row / column so both sizes are even (codecs)."""
    h, w = img.shape[:2]
    return np.pad(img, ((0, h % 2), (0, w % 2), (0, 0)), mode='edge')


def title_bar(text: str, width_px: int, scale: float = 0.55) -> np.ndarray:  # [h, W, 3]
    """A dark bar with `text` in lines that fit (newlines and word wrap)."""
    lines = wrap_text(text, width_px - 16, scale)
    step = int(round(34 * scale)) + 4
    bar = np.full((step * len(lines) + 10, width_px, 3), BAR, dtype=np.uint8)
    for i, line in enumerate(lines):
        put_text(bar, line, (8, 6 + step * (i + 1) - 6), scale, TEXT)
    return bar
