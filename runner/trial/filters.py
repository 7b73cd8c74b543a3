"""A causal Butterworth low-pass for the loop's stop criterion (scalar state, no allocation per tick).

The filter is designed here (`butter_lowpass_sos`) rather than by scipy.signal.butter: importing
scipy.signal costs ~0.5 s, paid by every `valve` command and by every dry-run process before its
first tick, for four coefficients (tests/test_bench.py checks them against scipy's).
"""

from __future__ import annotations

import cmath
import math

import numpy as np


def butter_lowpass_sos(order: int, cutoff_hz: float, rate_hz: float) -> list[tuple[float, ...]]:
    """Second-order sections (b0, b1, b2, 1, a1, a2) of a digital Butterworth low-pass.

    The analog prototype's poles, pre-warped to the cutoff and mapped by the bilinear transform
    (scipy.signal.butter's route); every zero at z = −1, each section scaled to unit gain at DC.
    """
    if not (isinstance(order, int) and order >= 1):
        raise ValueError(f"order must be an integer >= 1, got {order!r}")
    if not 0 < cutoff_hz < rate_hz / 2:
        raise ValueError(f"cutoff_hz must be in (0, rate_hz/2 = {rate_hz / 2}), got {cutoff_hz}")
    fs2 = 2.0 * rate_hz
    warped = fs2 * math.tan(math.pi * cutoff_hz / rate_hz)
    sections: list[tuple[float, ...]] = []
    for k in range(order // 2):  # conjugate pairs: the upper-half-plane pole of each
        s = warped * cmath.exp(1j * math.pi * (2 * k + order + 1) / (2 * order))
        z = (fs2 + s) / (fs2 - s)
        a1, a2 = -2.0 * z.real, abs(z) ** 2
        g = (1.0 + a1 + a2) / 4.0  # (1 + z⁻¹)² has gain 4 at DC
        sections.append((g, 2.0 * g, g, 1.0, a1, a2))
    if order % 2:  # the real pole
        z = (fs2 - warped) / (fs2 + warped)
        g = (1.0 - z) / 2.0
        sections.append((g, g, 0.0, 1.0, -z, 0.0))
    return sections


class LowPass:
    """Second-order-sections Butterworth filter over `channels` independent scalar signals."""

    def __init__(self, cutoff_hz: float, rate_hz: float, *, order: int = 2, channels: int = 2) -> None:
        if not 0 < cutoff_hz < rate_hz / 2:
            raise ValueError(f"cutoff_hz must be in (0, rate_hz/2 = {rate_hz / 2}), got {cutoff_hz}")
        self._sos = butter_lowpass_sos(order, cutoff_hz, rate_hz)
        self._state = [[[0.0, 0.0] for _ in self._sos] for _ in range(channels)]
        self._primed = False

    def __call__(self, values: list[float]) -> list[float]:
        if not self._primed:  # start at steady state on the first value: no start-up transient
            self._prime(values)
        out = []
        sos = self._sos
        for x, states in zip(values, self._state, strict=True):
            for (b0, b1, b2, _a0, a1, a2), z in zip(sos, states, strict=True):
                y = b0 * x + z[0]  # direct form II transposed
                z[0] = b1 * x - a1 * y + z[1]
                z[1] = b2 * x - a2 * y
                x = y
            out.append(x)
        return out

    def _prime(self, values: list[float]) -> None:
        for ch, x in enumerate(values):
            for (b0, b1, b2, _a0, a1, a2), z in zip(self._sos, self._state[ch], strict=True):
                gain = (b0 + b1 + b2) / (1.0 + a1 + a2)  # DC gain of the section (1 for a low-pass)
                y = gain * x
                z[1] = b2 * x - a2 * y
                z[0] = b1 * x - a1 * y + z[1]
                x = y
        self._primed = True


class LowPassBatch:
    """`LowPass` for N conditions, each with its own rate (the batch on the last axis): the same sections,
    the same direct form II transposed, the same steady-state start (tests/test_control.py holds it to LowPass)."""

    def __init__(self, cutoff_hz: float, rate_hz, *, order: int = 2, channels: int = 2) -> None:
        rates = np.atleast_1d(np.asarray(rate_hz, dtype=float))
        designs = {r: butter_lowpass_sos(order, cutoff_hz, r) for r in set(rates.tolist())}
        # (sections, 6, N): the coefficients of each condition's design
        self._sos = np.stack([np.array(designs[r]) for r in rates.tolist()], axis=-1)
        self._state = np.zeros((self._sos.shape[0], 2, channels, rates.size))
        self.primed = np.zeros(rates.size, dtype=bool)

    def __call__(self, values: np.ndarray, active: np.ndarray) -> np.ndarray:
        """values (channels, N) → filtered (channels, N); only the `active` conditions' state moves (the others'
        outputs are not meaningful). A condition's first active call starts it at steady state."""
        prime = active & ~self.primed
        if prime.any():
            self._prime(values, prime)
        x = values
        st = self._state
        full = bool(active.all())
        for k in range(self._sos.shape[0]):
            b0, b1, b2, _a0, a1, a2 = self._sos[k]
            z0, z1 = st[k, 0], st[k, 1]
            y = b0 * x + z0  # direct form II transposed
            new0, new1 = b1 * x - a1 * y + z1, b2 * x - a2 * y
            st[k, 0] = new0 if full else np.where(active, new0, z0)
            st[k, 1] = new1 if full else np.where(active, new1, z1)
            x = y
        return x

    def _prime(self, values: np.ndarray, mask: np.ndarray) -> None:
        x = values
        st = self._state
        for k in range(self._sos.shape[0]):
            b0, b1, b2, _a0, a1, a2 = self._sos[k]
            gain = (b0 + b1 + b2) / (1.0 + a1 + a2)
            y = gain * x
            z1 = b2 * x - a2 * y
            st[k, 1] = np.where(mask, z1, st[k, 1])
            st[k, 0] = np.where(mask, b1 * x - a1 * y + z1, st[k, 0])
            x = y
        self.primed |= mask
