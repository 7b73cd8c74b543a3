"""Per-trial metrics: end values, convergence time and the distributions over a settled window.

Definitions (docs/analysis.md repeats them for the lab):

- Correction phase: the controller-state samples from the ``/events`` phase event whose phase
  starts with "correct" up to the next phase event (inclusive); all controller-state samples
  when the log has no such event. Times below are measured from its first sample.
- Torque-plane radius: ‖τ_xy‖ of the torque the law used (in {V}, eq. 30) after the loop's causal
  2nd-order Butterworth low-pass at 2 Hz, started at steady state: the logged
  ``tau_radius_filtered_nm``, exactly what the runner's stop rule and end table saw. With another
  ``filter_hz`` (0 = unfiltered) it is recomputed offline the same way (`signal.causal_lowpass`). The
  Mini40's noise alone (σ ≈ 0.6 mN·m per axis) crosses Table I's 1.3 mN·m threshold every few
  seconds, so an unfiltered radius never "stays below"; the paper's "final displayed torque plane
  distance" is of filtered data too.
- Convergence: `analysis.convergence` (the one definition, shared with the runner and the sweep):
  the first time after which the radius stays below the threshold for at least the hold. Threshold:
  the caller's, the protocol's controller.stop.torque_radius_nm, else 1.3e-3 N·m (Table I); hold:
  the caller's, the protocol's controller.stop.hold_s, else half a revolution of the spin.
  ``held_s``: how long that stay below lasted (to the end of the phase when it never rose again).
- End values: medians over the last half revolution of the spin (the samples whose unwrapped θ is
  within π of the last θ: one whole cycle of the torque loop); the whole phase when it is shorter.
- Settled window: the last third (``settled_fraction``) of the correction phase, by time;
  ``window="whole"``: every controller-state sample of the log.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from protocols import record

from .convergence import DEFAULT_THRESHOLD_NM, ConvergenceRule, convergence_rule, convergence_time, longest_stay_s
from .load import LoadedLog
from .revolution import last_revolution
from .signal import DEFAULT_FILTER_HZ, causal_lowpass

__all__ = [
    "DEFAULT_SETTLED_FRACTION",
    "DEFAULT_THRESHOLD_NM",
    "LOOP_FILTER_HZ",
    "STATS",
    "VARIABLES",
    "ConvergenceRule",
    "TrialResult",
    "analyze_trial",
    "convergence_rule",
    "convergence_time",
    "correction_phase",
    "distribution",
    "last_revolution",
    "settled_window",
    "vdot_factor",
    "vdot_zero_crossings",
]

LOOP_FILTER_HZ = 2.0  # the runner's stop filter (runner/trial/phases.py STOP_FILTER_CUTOFF_HZ)
DEFAULT_SETTLED_FRACTION = 1.0 / 3.0
VARIABLES: tuple[str, ...] = ("tilt_x_deg", "tilt_y_deg", "tau_x_nm", "tau_y_nm")
STATS: tuple[str, ...] = ("median", "q1", "q3", "min", "max")
WINDOWS = ("settled", "whole")


def distribution(values: np.ndarray) -> dict[str, float]:
    """Median, quartiles (numpy's linear percentiles), min and max; NaN for no finite values."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return dict.fromkeys(STATS, math.nan)
    q1, med, q3 = np.percentile(v, [25.0, 50.0, 75.0])
    return {
        "median": float(med),
        "q1": float(q1),
        "q3": float(q3),
        "min": float(v.min()),
        "max": float(v.max()),
    }


def correction_phase(state: pd.DataFrame, events: pd.DataFrame) -> tuple[pd.DataFrame, str]:
    """The controller-state rows of the correction phase, and how they were chosen."""
    if len(events) and {"kind", "phase", "t_s"} <= set(events.columns):
        phases = events[events["kind"] == record.EVENT_PHASE]
        t_ev = phases["t_s"].to_numpy(dtype=float)
        starts = [i for i, name in enumerate(phases["phase"]) if str(name).lower().startswith("correct")]
        if starts:
            i = starts[0]
            t0 = t_ev[i]
            later = t_ev[i + 1 :]
            t1 = float(later.min()) if later.size else math.inf
            t = state["t_s"].to_numpy(dtype=float)
            sel = state[(t >= t0) & (t <= t1)]
            if len(sel):
                return sel, "phase events"
            return state, "no samples inside the correction phase events; all samples used"
        return state, "no correction phase event; all samples used"
    return state, "no phase events; all samples used"


def _radius(state: pd.DataFrame, t: np.ndarray, tau_x: np.ndarray, tau_y: np.ndarray, filter_hz: float | None):
    """‖τ_xy‖ as the loop filtered it (logged), or recomputed for another cutoff (or an older log without it)."""
    if filter_hz == LOOP_FILTER_HZ and "tau_radius_filtered_nm" in state.columns:
        logged = state["tau_radius_filtered_nm"].to_numpy(dtype=float)
        if np.isfinite(logged).all():
            return logged
    return np.hypot(causal_lowpass(t, tau_x, filter_hz), causal_lowpass(t, tau_y, filter_hz))


def settled_window(t_s: np.ndarray, fraction: float = DEFAULT_SETTLED_FRACTION) -> np.ndarray:
    """Mask of the last ``fraction`` of the span of ``t_s`` (by time)."""
    if not 0 < fraction <= 1:
        raise ValueError(f"settled fraction must be in (0, 1], got {fraction!r}")
    t = np.asarray(t_s, dtype=float)
    if t.size == 0:
        return np.zeros(0, dtype=bool)
    start = t[-1] - (t[-1] - t[0]) * fraction
    return t >= start


def vdot_factor(n1: np.ndarray, n2: np.ndarray, theta_rad: np.ndarray) -> np.ndarray:
    """h = n1 cos θ + n2 σ sin θ, σ = √(n1² + n2² + 1): V̇ ∝ −h² (eqs. 25, 43).

    V̇ = 0 where h = 0, i.e. tan θ = −n1 / (n2 σ).
    """
    n1 = np.asarray(n1, dtype=float)
    n2 = np.asarray(n2, dtype=float)
    sigma = np.sqrt(n1 * n1 + n2 * n2 + 1.0)
    return n1 * np.cos(theta_rad) + n2 * sigma * np.sin(theta_rad)


def vdot_zero_crossings(n1: np.ndarray, n2: np.ndarray, theta_rad: np.ndarray) -> np.ndarray:
    """Sample indices i where V̇ = 0 lies between samples i and i+1: the sign changes of ``vdot_factor``."""
    s = np.sign(vdot_factor(n1, n2, np.asarray(theta_rad, dtype=float)))
    return np.flatnonzero((s[:-1] * s[1:] < 0) | ((s[:-1] == 0) & (s[1:] != 0)))


@dataclass(eq=False)  # compared by identity: it holds DataFrames
class TrialResult:
    """One trial's row of trials.csv, plus what the figures need."""

    row: dict[str, object]
    state: pd.DataFrame  # the correction phase's controller-state rows
    window: pd.DataFrame  # the settled (or whole) window's t_s and VARIABLES
    notes: list[str] = field(default_factory=list)

    @property
    def trial_id(self) -> str:
        return str(self.row["trial_id"])


def _num(meta: dict[str, str], key: str, notes: list[str]) -> float:
    raw = meta.get(key)
    if raw is None or raw == "":
        return math.nan
    try:
        return float(raw)
    except ValueError:
        notes.append(f"trial metadata {key}={raw!r} is not a number")
        return math.nan


def analyze_trial(
    log: LoadedLog,
    *,
    threshold_nm: float | None = None,
    window: str = "settled",
    settled_fraction: float = DEFAULT_SETTLED_FRACTION,
    hold_s: float | None = None,
    filter_hz: float | None = DEFAULT_FILTER_HZ,
) -> TrialResult:
    """The per-trial metrics of one log (see the module docstring for the definitions).

    ``threshold_nm``, ``hold_s``: override the protocol's convergence rule (`analysis.convergence`).
    """
    if window not in WINDOWS:
        raise ValueError(f"window must be one of {WINDOWS}, got {window!r}")
    notes: list[str] = list(log.notes)
    meta = log.trial or {}
    rule = convergence_rule(log.protocol, threshold_nm=threshold_nm, hold_s=hold_s)
    threshold = rule.threshold_nm
    full = log.frame(record.CONTROLLER_STATE)
    state, how = correction_phase(full, log.frame(record.EVENTS))
    if how != "phase events":
        notes.append(f"correction phase: {how}")
    status = (log.outcome or {}).get("status", "")
    if log.truncated:
        notes.append(f"truncated: {log.truncation_reason}")
    row: dict[str, object] = {
        "trial_id": log.trial_id,
        "file": str(log.path),
        "case": meta.get("case", ""),
        "valve_position": meta.get("valve_position", ""),
        "tilt_x0_deg": _num(meta, "tilt_x0_deg", notes),
        "tilt_y0_deg": _num(meta, "tilt_y0_deg", notes),
        "n1_0": _num(meta, "n1_0", notes),
        "n2_0": _num(meta, "n2_0", notes),
        "repetition": meta.get("repetition", ""),
        "driver": meta.get("driver", ""),
        "started_utc": meta.get("started_utc", ""),
        "status": status or ("truncated" if log.truncated else "no outcome"),
        "truncated": bool(log.truncated),
        "n_samples": len(state),
        "duration_s": math.nan,
        "threshold_nm": threshold,
        "threshold_source": rule.threshold_source,
        "hold_s": rule.hold_s,
        "hold_source": rule.hold_source,
        "filter_hz": filter_hz or 0.0,
        "converged": False,
        "convergence_time_s": math.nan,
        "held_s": math.nan,
        "end_tau_xy_nm": math.nan,
        "end_tau_xy_max_nm": math.nan,
        "end_n": math.nan,
        "start_tilt_x_deg": math.nan,
        "start_tilt_y_deg": math.nan,
        "end_tilt_x_deg": math.nan,
        "end_tilt_y_deg": math.nan,
        "window": window,
        "window_start_s": math.nan,
        "window_end_s": math.nan,
        "window_samples": 0,
    }
    for var in VARIABLES:
        for stat in STATS:
            row[f"{stat}_{var}"] = math.nan

    missing = [c for c in ("t_s", "n1", "n2", "theta_rad", *VARIABLES) if c not in state.columns]
    if len(state) == 0 or missing:
        notes.append("no controller-state samples" if len(state) == 0 else f"controller state lacks {missing}")
        row["notes"] = "; ".join(notes)
        return TrialResult(row, state, pd.DataFrame(columns=["t_s", *VARIABLES]), notes)

    t = state["t_s"].to_numpy(dtype=float)
    t_rel = t - t[0]
    tau_x = state["tau_x_nm"].to_numpy(dtype=float)
    tau_y = state["tau_y_nm"].to_numpy(dtype=float)
    radius = _radius(state, t, tau_x, tau_y, filter_hz)
    n_norm = np.hypot(state["n1"].to_numpy(dtype=float), state["n2"].to_numpy(dtype=float))
    row["duration_s"] = float(t_rel[-1])

    tc = convergence_time(t_rel, radius, threshold, rule.hold_s)
    row["converged"] = bool(math.isfinite(tc))
    row["convergence_time_s"] = tc
    below = radius < threshold
    if math.isfinite(tc):
        k = int(np.searchsorted(t_rel, tc))
        rose = np.flatnonzero(~below[k:])
        row["held_s"] = float((t_rel[k + rose[0] - 1] if rose.size else t_rel[-1]) - tc)
        if rose.size:
            notes.append(f"rose above {threshold:.3g} N·m again at {t_rel[k + rose[0]]:.1f} s")
    elif not below.any():
        notes.append(f"never stayed below {threshold:.3g} N·m ({rule.threshold_source} threshold)")
    else:
        longest = longest_stay_s(t_rel, radius, threshold)
        row["held_s"] = longest
        notes.append(f"below {threshold:.3g} N·m for at most {longest:.2f} s, less than the hold of "
                     f"{rule.hold_s:.3g} s ({rule.hold_source}): not converged")  # fmt: skip

    rev, complete = last_revolution(state["theta_rad"].to_numpy(dtype=float))
    if not complete:
        notes.append("end values over the whole phase: θ spans less than one revolution")
    row["end_tau_xy_nm"] = float(np.median(radius[rev]))
    row["end_tau_xy_max_nm"] = float(np.max(radius[rev]))
    row["end_n"] = float(np.median(n_norm[rev]))
    row["start_tilt_x_deg"] = float(state["tilt_x_deg"].iloc[0])
    row["start_tilt_y_deg"] = float(state["tilt_y_deg"].iloc[0])
    row["end_tilt_x_deg"] = float(np.median(state["tilt_x_deg"].to_numpy(dtype=float)[rev]))
    row["end_tilt_y_deg"] = float(np.median(state["tilt_y_deg"].to_numpy(dtype=float)[rev]))

    win = state[settled_window(t, settled_fraction)] if window == "settled" else full
    win_t = win["t_s"].to_numpy(dtype=float)
    row["window_start_s"] = float(win_t[0] - t[0])  # from the correction phase's first sample
    row["window_end_s"] = float(win_t[-1] - t[0])
    row["window_samples"] = len(win)
    for var in VARIABLES:
        for stat, value in distribution(win[var].to_numpy(dtype=float)).items():
            row[f"{stat}_{var}"] = value
    row["notes"] = "; ".join(notes)
    return TrialResult(row, state, win[["t_s", *VARIABLES]].reset_index(drop=True), notes)
