"""valve analysis: trial logs (MCAP) → pandas → per-trial and per-case statistics, tables, figures.

Reads logs, never devices; depends on protocols.record (the record format) only. The public names below
are imported on first use (PEP 562), so `import analysis.convergence` — which the trial path does — costs
numpy only, not pandas and matplotlib.
"""

from __future__ import annotations

import importlib
from typing import Any

# Public name -> the module that defines it.
_HOME = {
    "convergence_rule": "convergence",
    "convergence_time": "convergence",
    "ConvergenceRule": "convergence",
    "DEFAULT_THRESHOLD_NM": "convergence",
    "longest_stay_s": "convergence",
    "plot_distributions": "figures",
    "plot_lyapunov": "figures",
    "plot_n_plane": "figures",
    "plot_tilt": "figures",
    "plot_torque_plane": "figures",
    "trial_figures": "figures",
    "ANALYSIS_TOPICS": "load",
    "find_logs": "load",
    "load_log": "load",
    "load_logs": "load",
    "LoadedLog": "load",
    "LogError": "load",
    "Skipped": "load",
    "analyze_trial": "metrics",
    "correction_phase": "metrics",
    "DEFAULT_SETTLED_FRACTION": "metrics",
    "distribution": "metrics",
    "last_revolution": "revolution",
    "settled_window": "metrics",
    "STATS": "metrics",
    "TrialResult": "metrics",
    "VARIABLES": "metrics",
    "vdot_factor": "metrics",
    "vdot_zero_crossings": "metrics",
    "Analysis": "report",
    "analyze_paths": "report",
    "Report": "report",
    "window_text": "report",
    "write_report": "report",
    "causal_lowpass": "signal",
    "DEFAULT_FILTER_HZ": "signal",
    "lowpass": "signal",
    "CASE_KEYS": "summary",
    "case_rows": "summary",
    "cases_table": "summary",
    "format_range": "summary",
    "included": "summary",
    "markdown_table": "summary",
    "summarize": "summary",
    "Summary": "summary",
    "summary_markdown": "summary",
    "summary_trials": "summary",
    "table_one_rows": "summary",
    "trials_table": "summary",
}

__all__ = sorted(_HOME)


def __getattr__(name: str) -> Any:
    if name in _HOME:
        value = getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)
        globals()[name] = value  # once
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_HOME])
