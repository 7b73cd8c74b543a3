"""One condition's row from its correction-phase trace: the same functions `valve analyze` uses.

Both engines end here: the batch engine with the arrays it recorded, the trial engine with the columns of
the condition's log. Convergence is analysis.metrics' one definition (issue 15): the first sample from which
the loop's causal-filtered ‖τ_xy‖ (`tau_radius_filtered_nm`) stays below the threshold for at least the hold,
with `convergence_rule(protocol)`'s threshold and hold. End values are medians over the last half revolution
of the spin (`last_revolution`), as `valve analyze`'s end_n.
"""

from __future__ import annotations

import math

import numpy as np

from analysis.metrics import last_revolution
from protocols.schema import Protocol

try:  # the one definition of convergence (analysis/metrics.py, issue 15)
    from analysis.metrics import convergence_rule, convergence_time
except ImportError:  # pragma: no cover - until issue 15's change is merged: its contract, written out
    from analysis.metrics import DEFAULT_THRESHOLD_NM

    def convergence_rule(protocol) -> tuple[float, float]:
        """(threshold_nm, hold_s): the stop rule's radius when > 0, else Table I's 1.3e-3 N·m; its hold when
        > 0, else half a revolution of the spin (π / spin rate)."""
        c = protocol.controller if isinstance(protocol, Protocol) else protocol["controller"]
        stop = c.stop if isinstance(protocol, Protocol) else c["stop"]
        radius = stop.torque_radius_nm if isinstance(protocol, Protocol) else stop["torque_radius_nm"]
        hold = stop.hold_s if isinstance(protocol, Protocol) else stop["hold_s"]
        spin = c.spin_rate_rad_s if isinstance(protocol, Protocol) else c["spin_rate_rad_s"]
        return (radius if radius > 0 else DEFAULT_THRESHOLD_NM), (hold if hold > 0 else math.pi / abs(spin))

    def convergence_time(t_s, radius_nm, threshold_nm: float, hold_s: float) -> float:
        """The time of the first sample k such that samples k..j are all below the threshold with
        t_j − t_k ≥ hold_s; NaN if there is none."""
        t = np.asarray(t_s, dtype=float)
        below = np.asarray(radius_nm, dtype=float) < threshold_nm
        edges = np.diff(np.concatenate([[False], below, [False]]).astype(np.int8))
        starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1  # runs of samples below
        held = np.flatnonzero(t[stops] - t[starts] >= hold_s) if starts.size else starts
        return float(t[starts[held[0]]]) if held.size else math.nan


ROW_METRICS = ("convergence_time_s", "end_n", "end_tilt_deg", "peak_torque_xy_nm", "peak_correction_rate_deg_s")


def condition_metrics(
    protocol: Protocol, t_s: np.ndarray, radius_filtered_nm: np.ndarray, n1: np.ndarray, n2: np.ndarray,
    theta_rad: np.ndarray, tau_x_nm: np.ndarray, tau_y_nm: np.ndarray, correction_rate_rad_s: np.ndarray,
) -> dict[str, float]:  # fmt: skip
    """The metrics of one correction phase (its controller-state samples, in order). Times are from the
    phase's first sample. NaN everywhere for an empty phase."""
    out = dict.fromkeys(ROW_METRICS, math.nan)
    out["correction_s"] = 0.0
    t = np.asarray(t_s, dtype=float)
    if t.size == 0:
        return out
    t_rel = t - t[0]
    threshold, hold = convergence_rule(protocol)
    out["convergence_time_s"] = convergence_time(t_rel, radius_filtered_nm, threshold, hold)
    n_norm = np.hypot(n1, n2)
    rev, _ = last_revolution(np.asarray(theta_rad, dtype=float))
    out["end_n"] = float(np.median(n_norm[rev]))
    out["end_tilt_deg"] = float(np.median(np.degrees(np.arctan(n_norm[rev]))))  # ∠(z_G, z_V) = atan ‖n‖
    out["peak_torque_xy_nm"] = float(np.max(np.hypot(tau_x_nm, tau_y_nm)))
    out["peak_correction_rate_deg_s"] = math.degrees(float(np.max(correction_rate_rad_s)))
    out["correction_s"] = float(t_rel[-1])
    return out
