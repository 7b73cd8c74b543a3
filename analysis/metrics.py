"""Per-trial metrics: end values, convergence time and the distributions over a settled window.

Definitions (docs/analysis.md repeats them for the lab):

- Correction phase: the controller-state samples from the ``/events`` phase event whose phase
  starts with "correct" up to the next phase event (inclusive); all controller-state samples
  when the log has no such event. Times below are measured from its first sample.
- Torque-plane radius: ‖τ_xy‖ = √(τx² + τy²) of the torque the law used (in {V}, eq. 30) after a
  causal 2nd-order Butterworth low-pass at ``filter_hz`` (default 2 Hz; 0 = unfiltered), started at
  steady state: the runner's stop criterion filters exactly so, and a zero-phase filter's end
  transient would flag a converged trial as not converged. The
  Mini40's noise alone (σ ≈ 0.6 mN·m per axis) crosses Table I's 1.3 mN·m threshold every few
  seconds, so an unfiltered radius never "stays below"; the paper's "final displayed torque plane
  distance" is of filtered data too, and the runner's stop criterion filters the same way.
- Convergence time: the time of the first sample from which on every sample's radius is below the
  threshold; NaN when the last sample is not below it ("never converged"), or when it stays below
  for less than ``min_hold_s``. The threshold is, in order: the caller's value, the protocol's
  controller.stop.torque_radius_nm, 1.3e-3 N·m (Table I). ``held_s``: how long it stayed below.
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

from .load import LoadedLog
from .signal import DEFAULT_FILTER_HZ, causal_lowpass

__all__ = [
    "DEFAULT_SETTLED_FRACTION",
    "DEFAULT_THRESHOLD_NM",
    "STATS",
    "VARIABLES",
    "TrialResult",
    "analyze_trial",
    "convergence_time",
    "correction_phase",
    "distribution",
    "last_revolution",
    "resolve_threshold",
    "settled_window",
    "vdot_factor",
    "vdot_zero_crossings",
]

DEFAULT_THRESHOLD_NM = 1.3e-3  # Table I's torque-plane threshold
DEFAULT_SETTLED_FRACTION = 1.0 / 3.0
VARIABLES: tuple[str, ...] = ("tilt_x_deg", "tilt_y_deg", "tau_x_nm", "tau_y_nm")
STATS: tuple[str, ...] = ("median", "q1", "q3", "min", "max")
WINDOWS = ("settled", "whole")


def convergence_time(t_s: np.ndarray, radius: np.ndarray, threshold: float, min_hold_s: float = 0.0) -> float:
    """The first time after which ``radius`` stays below ``threshold``; NaN if it never does.

    On sampled data: the time of the first sample such that it and every later sample are below
    the threshold. A trace that starts below and stays below converges at its first sample; a
    trace whose last sample is at or above the threshold never converged (NaN). NaN radii count
    as "not below". ``min_hold_s``: also NaN when the radius stays below for less than this
    before the trace ends (noise dipping under the threshold in the last ticks is not convergence).
    """
    t_s = np.asarray(t_s, dtype=float)
    radius = np.asarray(radius, dtype=float)
    if t_s.shape != radius.shape:
        raise ValueError(f"t_s and radius differ in shape: {t_s.shape} vs {radius.shape}")
    if t_s.size == 0:
        return math.nan
    above = ~(radius < threshold)
    if not above.any():
        return float(t_s[0]) if t_s[-1] - t_s[0] >= min_hold_s else math.nan
    last_above = int(np.flatnonzero(above)[-1])
    if last_above == t_s.size - 1:
        return math.nan
    tc = float(t_s[last_above + 1])
    return tc if t_s[-1] - tc >= min_hold_s else math.nan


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


def resolve_threshold(protocol: dict | None, threshold_nm: float | None = None) -> tuple[float, str]:
    """The torque-plane threshold and where it came from ("given", "protocol" or "default")."""
    if threshold_nm is not None:
        if not (math.isfinite(threshold_nm) and threshold_nm > 0):
            raise ValueError(f"threshold must be a finite number > 0 N·m, got {threshold_nm!r}")
        return float(threshold_nm), "given"
    stop = ((protocol or {}).get("controller") or {}).get("stop") or {}
    value = stop.get("torque_radius_nm") if isinstance(stop, dict) else None
    if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value) and value > 0:
        return float(value), "protocol"
    return DEFAULT_THRESHOLD_NM, "default"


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
    u = np.unwrap(th)
    span = abs(u[-1] - u[0])
    window = 2 * math.pi * turns
    if span < window:
        return np.ones(th.size, dtype=bool), False
    if u[-1] >= u[0]:
        return u >= u[-1] - window, True
    return u <= u[-1] + window, True


def _revolution_s(t_s: np.ndarray, theta_rad: np.ndarray) -> float:
    """Duration of one revolution of the spin, from the logged θ's mean rate; inf if it does not turn."""
    if t_s.size < 2 or not np.isfinite(theta_rad).all():
        return math.inf
    u = np.unwrap(theta_rad)
    rate = abs(u[-1] - u[0]) / (t_s[-1] - t_s[0]) if t_s[-1] > t_s[0] else 0.0
    return 2 * math.pi / rate if rate > 0 else math.inf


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
    min_hold_s: float = 0.0,
    filter_hz: float | None = DEFAULT_FILTER_HZ,
) -> TrialResult:
    """The per-trial metrics of one log (see the module docstring for the definitions).

    ``min_hold_s``: a trial converged only if its radius then stayed below the threshold for at
    least this long until the end of the correction phase (0: the plain definition).
    """
    if window not in WINDOWS:
        raise ValueError(f"window must be one of {WINDOWS}, got {window!r}")
    notes: list[str] = list(log.notes)
    meta = log.trial or {}
    threshold, source = resolve_threshold(log.protocol, threshold_nm)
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
        "threshold_source": source,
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
    radius = np.hypot(causal_lowpass(t, tau_x, filter_hz), causal_lowpass(t, tau_y, filter_hz))
    n_norm = np.hypot(state["n1"].to_numpy(dtype=float), state["n2"].to_numpy(dtype=float))
    row["duration_s"] = float(t_rel[-1])

    tc0 = convergence_time(t_rel, radius, threshold)
    tc = convergence_time(t_rel, radius, threshold, min_hold_s)
    row["converged"] = bool(math.isfinite(tc))
    row["convergence_time_s"] = tc
    row["held_s"] = float(t_rel[-1] - tc0) if math.isfinite(tc0) else math.nan
    if not math.isfinite(tc0):
        notes.append(f"never stayed below {threshold:.3g} N·m ({source} threshold)")
    elif not math.isfinite(tc):
        notes.append(f"below {threshold:.3g} N·m only for the last {row['held_s']:.2f} s (< {min_hold_s:g} s)")
    else:
        # The radius dips to zero twice a turn: staying below for less than half a turn proves little.
        half_turn_s = 0.5 * _revolution_s(t_rel, state["theta_rad"].to_numpy(dtype=float))
        if row["held_s"] < 0.9 * half_turn_s:  # a trial stopped half a turn after converging is fine
            held = row["held_s"]
            notes.append(f"below {threshold:.3g} N·m only for the last {held:.2f} s "
                         f"(< half a turn, {half_turn_s:.1f} s)")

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
