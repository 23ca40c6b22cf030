"""Validation shared by the packages' config dataclasses."""

from __future__ import annotations

import math
from collections.abc import Iterable


def require_finite(obj: object, names: Iterable[str], *, positive: bool) -> None:
    """Raise ValueError unless every named attribute of `obj` is finite and > 0
    (positive) or >= 0 (not positive); the message names the class and the attribute."""
    for name in names:
        v = getattr(obj, name)
        if not (math.isfinite(v) and (v > 0 if positive else v >= 0)):
            bound = '> 0' if positive else '>= 0'
            raise ValueError(f'{type(obj).__name__}.{name} must be finite and {bound}, got {v}')
