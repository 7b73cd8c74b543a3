"""One condition's row from its correction-phase trace: the same functions `valve analyze` uses.

Both engines end here: the batch engine with the arrays it recorded, the trial engine with the columns of
the condition's log. Convergence is analysis.convergence's one definition (issue 15), as `valve run` and
`valve analyze` judge it: the first sample from which the loop's causal-filtered ‖τ_xy‖
(`tau_radius_filtered_nm`) stays below the threshold for at least the hold of `convergence_rule(protocol)`.
End values are medians over the last half revolution of the spin (`last_revolution`), as `valve analyze`'s
end_n.
"""

from __future__ import annotations

import math

import numpy as np

from analysis.convergence import convergence_rule, convergence_time
from analysis.revolution import last_revolution
from protocols.schema import Protocol

ROW_METRICS = ("convergence_time_s", "end_n", "end_tilt_deg", "peak_torque_xy_nm", "peak_correction_rate_deg_s")


def condition_metrics(
    protocol: Protocol, t_s: np.ndarray, radius_filtered_nm: np.ndarray, n_norm: np.ndarray, theta_rad: np.ndarray,
    peak_torque_xy_nm: float, peak_correction_rate_rad_s: float,
) -> dict[str, float]:  # fmt: skip
    """The metrics of one correction phase from its controller-state samples, in order (t_s, the filtered
    ‖τ_xy‖, ‖n‖, the unwrapped θ) and its peaks (of ‖(τx, τy)‖ = np.hypot, and of β‖τ × z_G‖). Times are from
    the phase's first sample. NaN everywhere for an empty phase."""
    out = dict.fromkeys(ROW_METRICS, math.nan)
    out["correction_s"] = 0.0
    t = np.asarray(t_s, dtype=float)
    if t.size == 0:
        return out
    t_rel = t - t[0]
    rule = convergence_rule(protocol)
    radius = np.asarray(radius_filtered_nm, dtype=float)
    out["convergence_time_s"] = convergence_time(t_rel, radius, rule.threshold_nm, rule.hold_s)
    n_norm = np.asarray(n_norm, dtype=float)
    rev, _ = last_revolution(np.asarray(theta_rad, dtype=float))
    out["end_n"] = float(np.median(n_norm[rev]))
    out["end_tilt_deg"] = float(np.median(np.degrees(np.arctan(n_norm[rev]))))  # ∠(z_G, z_V) = atan ‖n‖
    out["peak_torque_xy_nm"] = float(peak_torque_xy_nm)
    out["peak_correction_rate_deg_s"] = math.degrees(float(peak_correction_rate_rad_s))
    out["correction_s"] = float(t_rel[-1])
    return out
