"""3-vector helpers in scalars: numpy's per-call overhead dominates on arrays this small (np.cross ~10 µs)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def cross(a: Sequence[float], b: Sequence[float]) -> np.ndarray:
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0))
