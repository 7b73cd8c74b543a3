"""Signal helpers shared by the metrics and the figures."""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import butter, sosfilt, sosfilt_zi, sosfiltfilt

DEFAULT_FILTER_HZ = 2.0  # the torque loops run at 2ω^G/2π ≈ 0.16 Hz at 0.5 rad/s; sensor noise is white


def lowpass(t_s: np.ndarray, x: np.ndarray, cutoff_hz: float, order: int = 2) -> np.ndarray:
    """Zero-phase Butterworth low-pass (scipy sosfiltfilt) at the samples' median rate.

    Returns ``x`` unchanged when the cutoff is at or above Nyquist, or the trace is too short to
    filter (fewer samples than the filter's padding needs).
    """
    x = np.asarray(x, dtype=float)
    t = np.asarray(t_s, dtype=float)
    if x.size < 2 or cutoff_hz is None or cutoff_hz <= 0:
        return x
    dt = float(np.median(np.diff(t)))
    if not (dt > 0 and math.isfinite(dt)):
        return x
    fs = 1.0 / dt
    if cutoff_hz >= 0.5 * fs:
        return x
    sos = butter(order, cutoff_hz, btype="low", fs=fs, output="sos")
    padlen = 3 * (2 * len(sos) + 1)
    if x.size <= padlen or not np.isfinite(x).all():
        return x
    return sosfiltfilt(sos, x)




def causal_lowpass(t_s: np.ndarray, x: np.ndarray, cutoff_hz: float | None, order: int = 2) -> np.ndarray:
    """The runner's in-loop filter (runner/trial/filters.py), offline: a causal Butterworth low-pass
    started at steady state on the first sample. ``x`` unchanged when there is nothing to filter."""
    x = np.asarray(x, dtype=float)
    t = np.asarray(t_s, dtype=float)
    if x.size < 2 or not cutoff_hz or cutoff_hz <= 0 or not np.isfinite(x).all():
        return x
    dt = float(np.median(np.diff(t)))
    if not (dt > 0 and math.isfinite(dt)) or cutoff_hz >= 0.5 / dt:
        return x
    sos = butter(order, cutoff_hz, btype="low", fs=1.0 / dt, output="sos")
    y, _ = sosfilt(sos, x, zi=sosfilt_zi(sos) * x[0])
    return y
