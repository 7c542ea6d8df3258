"""Phase arithmetic in cycles (a phase of 1.25 is the phase 0.25), numpy only."""

from __future__ import annotations

import numpy as np


def circular_difference(a, b) -> np.ndarray:
    """a - b in cycles, wrapped to [-0.5, 0.5)."""
    return np.mod(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64) + 0.5, 1.0) - 0.5


__all__ = ["circular_difference"]
