"""A causal Butterworth low-pass for the loop's stop criterion (scalar state, no allocation per tick)."""

from __future__ import annotations

from scipy.signal import butter


class LowPass:
    """Second-order-sections Butterworth filter over `channels` independent scalar signals."""

    def __init__(self, cutoff_hz: float, rate_hz: float, *, order: int = 2, channels: int = 2) -> None:
        if not 0 < cutoff_hz < rate_hz / 2:
            raise ValueError(f"cutoff_hz must be in (0, rate_hz/2 = {rate_hz / 2}), got {cutoff_hz}")
        self._sos = [tuple(map(float, row)) for row in butter(order, cutoff_hz, fs=rate_hz, output="sos")]
        self._state = [[[0.0, 0.0] for _ in self._sos] for _ in range(channels)]
        self._primed = False

    def __call__(self, values: list[float]) -> list[float]:
        if not self._primed:  # start at steady state on the first value: no start-up transient
            self._prime(values)
        out = []
        for ch, x in enumerate(values):
            for (b0, b1, b2, _a0, a1, a2), z in zip(self._sos, self._state[ch], strict=True):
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
