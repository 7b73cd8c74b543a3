"""What "converged" means: the one definition, used by the run's end table, `valve analyze` and the sweep.

A trial converged at the first time t after which the torque-plane radius ‖τ_xy‖ (the loop's causal
low-pass of the torque the law used, logged as ``tau_radius_filtered_nm``) stays below the threshold for
at least the hold: the first sample k such that samples k..j are all below with t_j − t_k ≥ hold. A
trace that dips under the threshold only in its last ticks, for less than the hold, did not converge.

- threshold: the caller's, else the protocol's ``controller.stop.torque_radius_nm`` when > 0, else
  1.3e-3 N·m (Table I's "final displayed torque plane distance");
- hold: the caller's, else the protocol's ``controller.stop.hold_s`` when > 0, else half a revolution of
  the spin (π / |ω^G|): the radius dips to zero twice a turn, so a shorter stay below proves nothing.

A trial whose stop rule is disabled (``torque_radius_nm = 0``, the paper's hardware grid) is judged by
the same rule. This is the rule the runner's early stop applies tick by tick (``t_c − below_since ≥
hold_s``), so a trial the stop rule ended converged at the start of its last stay below.

Numpy only, no pandas: the trial path imports it (`analysis.metrics` re-exports it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["DEFAULT_THRESHOLD_NM", "ConvergenceRule", "convergence_rule", "convergence_time", "longest_stay_s"]

DEFAULT_THRESHOLD_NM = 1.3e-3  # Table I's torque-plane threshold


@dataclass(frozen=True, slots=True)
class ConvergenceRule:
    """A threshold and a hold, with where each came from (for the tables' captions)."""

    threshold_nm: float
    hold_s: float
    threshold_source: str  # "given", "protocol" or "default"
    hold_source: str  # "given", "protocol" or "half a revolution"

    def describe(self) -> str:
        """E.g. "‖τ_xy‖ < 0.0013 N·m (default) for ≥ 6.28 s (half a revolution)"."""
        return (
            f"‖τ_xy‖ < {self.threshold_nm:.2g} N·m ({self.threshold_source}) "
            f"for ≥ {self.hold_s:.3g} s ({self.hold_source})"
        )


def _get(obj: Any, key: str) -> Any:
    """A protocol key from the resolved protocol's JSON (a dict) or from a `protocols.Protocol`."""
    if obj is None:
        return None
    return obj.get(key) if isinstance(obj, Mapping) else getattr(obj, key, None)


def _positive(value: Any) -> float | None:
    if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value) and value > 0:
        return float(value)
    return None


def convergence_rule(
    protocol: Mapping[str, Any] | Any | None, *, threshold_nm: float | None = None, hold_s: float | None = None
) -> ConvergenceRule:
    """The rule a trial of ``protocol`` is judged by (see the module docstring); ``threshold_nm`` and
    ``hold_s`` override the protocol's. ``protocol``: the log's resolved protocol (a dict) or a Protocol."""
    if threshold_nm is not None and _positive(threshold_nm) is None:
        raise ValueError(f"threshold must be a finite number > 0 N·m, got {threshold_nm!r}")
    if hold_s is not None and not (isinstance(hold_s, int | float) and math.isfinite(hold_s) and hold_s >= 0):
        raise ValueError(f"hold must be a finite number >= 0 s, got {hold_s!r}")
    ctrl = _get(protocol, "controller")
    stop = _get(ctrl, "stop")
    if threshold_nm is not None:
        threshold, t_src = float(threshold_nm), "given"
    elif (value := _positive(_get(stop, "torque_radius_nm"))) is not None:
        threshold, t_src = value, "protocol"
    else:
        threshold, t_src = DEFAULT_THRESHOLD_NM, "default"
    if hold_s is not None:
        hold, h_src = float(hold_s), "given"
    elif (value := _positive(_get(stop, "hold_s"))) is not None:
        hold, h_src = value, "protocol"
    else:
        spin = _get(ctrl, "spin_rate_rad_s")
        spin = abs(float(spin)) if isinstance(spin, int | float) and math.isfinite(spin) else 0.0
        hold, h_src = (math.pi / spin, "half a revolution") if spin > 0 else (0.0, "no spin rate: none")
    return ConvergenceRule(threshold, hold, t_src, h_src)


def convergence_time(t_s: np.ndarray, radius: np.ndarray, threshold: float, hold_s: float) -> float:
    """The first time after which ``radius`` stays below ``threshold`` for at least ``hold_s``; NaN if never.

    On samples: t_k for the first k such that radius[k..j] < threshold with t_j − t_k ≥ hold_s. NaN radii
    count as "not below". ``t_s`` must increase (the trial's clock).
    """
    t_s = np.asarray(t_s, dtype=float)
    radius = np.asarray(radius, dtype=float)
    if t_s.shape != radius.shape:
        raise ValueError(f"t_s and radius differ in shape: {t_s.shape} vs {radius.shape}")
    starts, ends = _runs_below(radius, threshold)
    ok = np.flatnonzero(t_s[ends] - t_s[starts] >= hold_s)
    return float(t_s[starts[ok[0]]]) if ok.size else math.nan


def longest_stay_s(t_s: np.ndarray, radius: np.ndarray, threshold: float) -> float:
    """The longest stay below ``threshold``, first to last sample of the run, in s (NaN if never below)."""
    t_s = np.asarray(t_s, dtype=float)
    starts, ends = _runs_below(np.asarray(radius, dtype=float), threshold)
    return float(np.max(t_s[ends] - t_s[starts])) if starts.size else math.nan


def _runs_below(radius: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Runs of consecutive samples below the threshold: the index of each run's first and last sample."""
    edges = np.diff(np.concatenate(([0], (radius < threshold).view(np.int8), [0])))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
