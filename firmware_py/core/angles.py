"""Angle helpers shared by every module (one home for wrapping). Radians throughout."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["wrap", "wrap_array"]


def wrap(a: float) -> float:
    """One angle wrapped into (-pi, pi], rad."""
    return math.pi - (math.pi - float(a)) % (2.0 * math.pi)


def wrap_array(a) -> np.ndarray:
    """Angles (any array shape) wrapped into (-pi, pi], rad."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)
