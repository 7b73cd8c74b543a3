"""The end window: the samples of the last half revolution of the spin, over which end values are medians.

Numpy only, no pandas or scipy: the sweep's workers import it (`analysis.metrics` re-exports it).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["last_revolution"]


def last_revolution(theta_rad: np.ndarray, turns: float = 0.5) -> tuple[np.ndarray, bool]:
    """Mask of the samples within ``turns`` revolutions (of unwrapped θ) of the last one.

    The default is half a turn: the torque-plane radius and the kinks of n repeat twice a turn, so
    half a turn holds one whole cycle — and no more of the approach than a trial that stops half a
    turn after converging has. Returns (mask, complete): ``complete`` is False when θ spans less
    than that, and the mask then selects every sample.
    """
    th = np.asarray(theta_rad, dtype=float)
    ok = np.isfinite(th)
    if th.size == 0 or not ok.all():
        return np.ones(th.size, dtype=bool), False
    # np.unwrap changes nothing where no step reaches π (a logged, already unwrapped θ): then skip its passes
    u = th if (np.abs(np.diff(th)) < math.pi).all() else np.unwrap(th)
    span = abs(u[-1] - u[0])
    window = 2 * math.pi * turns
    if span < window:
        return np.ones(th.size, dtype=bool), False
    if u[-1] >= u[0]:
        return u >= u[-1] - window, True
    return u <= u[-1] + window, True
