"""Tables over trials and cases, and the paper's summary (the ranges of the medians, Table I's mean).

A case is one cell of the grid: (valve_position, tilt_x0_deg, tilt_y0_deg). Its distribution pools
the window samples of its trials (one trial per case in the paper, so the case's median is the
trial's). Truncated trials are listed in trials.csv but left out of the cases and the summary
unless ``include_truncated``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .metrics import STATS, VARIABLES, TrialResult, distribution

__all__ = [
    "CASE_KEYS",
    "Summary",
    "case_rows",
    "cases_table",
    "format_range",
    "included",
    "markdown_table",
    "summarize",
    "summary_markdown",
    "summary_trials",
    "table_one_rows",
    "trials_table",
]

CASE_KEYS: tuple[str, ...] = ("valve_position", "tilt_x0_deg", "tilt_y0_deg")
SYMBOLS = {"tilt_x_deg": "θx", "tilt_y_deg": "θy", "tau_x_nm": "τx", "tau_y_nm": "τy"}
UNITS = {"tilt_x_deg": "°", "tilt_y_deg": "°", "tau_x_nm": " N·m", "tau_y_nm": " N·m"}
MEAN_COLUMNS = ("end_tau_xy_nm", "end_n", "convergence_time_s")


def trials_table(results: Sequence[TrialResult]) -> pd.DataFrame:
    """One row per trial (the trials.csv columns), in the order the trials were run."""
    rows = sorted((r.row for r in results), key=lambda row: (str(row["started_utc"]), str(row["trial_id"])))
    return pd.DataFrame(rows)


_INCOMPLETE = ("aborted", "failed")  # log outcomes of trials that did not run to their end


def included(results: Sequence[TrialResult], *, include_truncated: bool = False) -> list[TrialResult]:
    """The trials that count in the cases and the summary: all but the truncated, aborted and failed
    ones (a resumed session holds its earlier attempts too), unless asked."""
    return [
        r for r in results
        if include_truncated or not (r.row["truncated"] or r.row.get("status") in _INCOMPLETE)
    ]  # fmt: skip


def _case_key(row: dict) -> tuple:
    return tuple(row[k] for k in CASE_KEYS)


def _nan_last(v: float) -> tuple[int, float]:
    return (0, v) if math.isfinite(v) else (1, 0.0)


def _sort_key(key: tuple) -> tuple:
    pos, x0, y0 = key
    return (str(pos), _nan_last(y0), _nan_last(x0))


def cases_table(results: Sequence[TrialResult], *, include_truncated: bool = False) -> pd.DataFrame:
    """One row per case: its trials' counts and mean end values, and the pooled window statistics."""
    groups: dict[tuple, list[TrialResult]] = {}
    for r in included(results, include_truncated=include_truncated):
        groups.setdefault(_case_key(r.row), []).append(r)
    rows = []
    for key in sorted(groups, key=_sort_key):
        members = groups[key]
        trials = pd.DataFrame([m.row for m in members])
        converged = trials[trials["converged"]]
        labels = sorted({str(c) for c in trials["case"] if str(c)})
        row: dict[str, object] = dict(zip(CASE_KEYS, key, strict=True))
        row["case"] = ",".join(labels)
        row["n_trials"] = len(members)
        row["n_truncated"] = int(trials["truncated"].sum())
        row["n_converged"] = len(converged)
        row["end_tau_xy_nm"] = float(trials["end_tau_xy_nm"].mean())
        row["end_n"] = float(trials["end_n"].mean())
        row["convergence_time_s"] = float(converged["convergence_time_s"].mean()) if len(converged) else math.nan
        for var in VARIABLES:
            pooled = np.concatenate([m.window[var].to_numpy(dtype=float) for m in members])
            for stat, value in distribution(pooled).items():
                row[f"{stat}_{var}"] = value
        rows.append(row)
    columns = [*CASE_KEYS, "case", "n_trials", "n_truncated", "n_converged", *MEAN_COLUMNS]
    columns += [f"{s}_{v}" for v in VARIABLES for s in STATS]
    return pd.DataFrame(rows, columns=columns)


def format_range(lo: float, hi: float) -> tuple[str, str]:
    """The two ends of a range with enough decimals to tell them apart from zero (2 at least)."""
    m = max(abs(lo), abs(hi))
    decimals = 2 if not math.isfinite(m) or m == 0 else max(2, 1 - math.floor(math.log10(m)))
    return f"{lo:.{decimals}f}", f"{hi:.{decimals}f}"


@dataclass
class Summary:
    """The paper's summary of a set of cases."""

    n_trials: int  # trials in the summary
    n_cases: int
    n_converged: int
    ranges: dict[str, tuple[float, float]]  # variable -> (min, max) of the cases' medians
    mean: dict[str, float]  # Table I's mean row: end_tau_xy_nm, end_n, convergence_time_s
    window: str
    sentence: str
    include_truncated: bool = False
    excluded: list[str] = field(default_factory=list)  # truncated trials left out
    not_converged: list[str] = field(default_factory=list)


def summarize(
    results: Sequence[TrialResult],
    cases: pd.DataFrame | None = None,
    *,
    include_truncated: bool = False,
    window_text: str = "",
) -> Summary:
    """Ranges of the per-case medians and the mean end values over the included trials."""
    kept = included(results, include_truncated=include_truncated)
    if cases is None:
        cases = cases_table(results, include_truncated=include_truncated)
    trials = trials_table(kept)
    ranges: dict[str, tuple[float, float]] = {}
    for var in VARIABLES:
        col = cases[f"median_{var}"].to_numpy(dtype=float) if len(cases) else np.array([])
        col = col[np.isfinite(col)]
        ranges[var] = (float(col.min()), float(col.max())) if col.size else (math.nan, math.nan)
    mean: dict[str, float] = {}
    for c in MEAN_COLUMNS:
        src = trials[trials["converged"]] if c == "convergence_time_s" and len(trials) else trials
        mean[c] = float(src[c].mean()) if len(src) else math.nan
    n_conv = int(trials["converged"].sum()) if len(trials) else 0
    windows = sorted({str(r.row["window"]) for r in kept})
    parts = []
    for v in ("tilt_y_deg", "tilt_x_deg", "tau_x_nm", "tau_y_nm"):  # the paper's order
        lo, hi = format_range(*ranges[v])
        parts.append(f"{SYMBOLS[v]} within [{lo}, {hi}]{UNITS[v]}")
    listing = parts[0] + ", " + ", ".join(parts[1:-1]) + ", and " + parts[-1]
    where = f" ({window_text})" if window_text else ""
    sentence = (
        f"Median of the distribution of {listing}, across {len(cases)} case{'s' if len(cases) != 1 else ''}{where}."
    )
    return Summary(
        n_trials=len(trials),
        n_cases=len(cases),
        n_converged=n_conv,
        ranges=ranges,
        mean=mean,
        window=",".join(windows),
        sentence=sentence,
        include_truncated=include_truncated,
        excluded=[r.trial_id for r in results if r not in kept],
        not_converged=[r.trial_id for r in kept if not r.row["converged"]],
    )


def summary_trials(trials: pd.DataFrame, summary: Summary) -> pd.DataFrame:
    """The rows of a trials table that the summary counts (Table I's rows)."""
    if summary.include_truncated or not len(trials):
        return trials
    return trials[~trials["truncated"].astype(bool)]


def _cell(v: object, fmt: str = "") -> str:
    if isinstance(v, float):
        if not math.isfinite(v):
            return "—"
        return format(v, fmt) if fmt else f"{v:.4g}"
    return str(v).replace("|", "\\|")


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub-flavoured Markdown table from already formatted cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def table_one_rows(trials: pd.DataFrame, summary: Summary) -> tuple[list[str], list[list[str]]]:
    """Table I: one row per trial, and the mean row."""
    header = ["case", "trial", "n1,0", "n2,0", "end ‖τ_xy‖ (N·m)", "end ‖n‖", "time (s)"]
    rows = [
        [
            _cell(r["case"]), _cell(r["trial_id"]), _cell(r["n1_0"], ".4f"), _cell(r["n2_0"], ".4f"),
            _cell(r["end_tau_xy_nm"], ".3g"), _cell(r["end_n"], ".3g"),
            _cell(r["convergence_time_s"], ".1f") if r["converged"] else "not converged",
        ]
        for _, r in trials.iterrows()
    ]  # fmt: skip
    m = summary.mean
    conv = f"{_cell(m['convergence_time_s'], '.1f')} ({summary.n_converged} of {summary.n_trials} converged)"
    rows.append(["mean", "", "", "", _cell(m["end_tau_xy_nm"], ".3g"), _cell(m["end_n"], ".3g"), conv])
    return header, rows


def case_rows(cases: pd.DataFrame, *, quartiles: bool = True) -> tuple[list[str], list[list[str]]]:
    """The per-case table: medians (and quartiles) of the window distributions."""
    header = ["valve position", "θx0 (°)", "θy0 (°)", "trials"]
    q = " [q1, q3]" if quartiles else ""
    header += [f"{SYMBOLS[v]} median{q} ({UNITS[v].strip()})" for v in VARIABLES]
    rows = []
    for _, c in cases.iterrows():
        cells = [_cell(c["valve_position"]), _cell(c["tilt_x0_deg"], "g"), _cell(c["tilt_y0_deg"], "g")]
        cells.append(str(c["n_trials"]))
        for v in VARIABLES:
            fmt = ".2f" if v.endswith("_deg") else ".3g"
            cell = _cell(c[f"median_{v}"], fmt)
            if quartiles:
                cell += f" [{_cell(c[f'q1_{v}'], fmt)}, {_cell(c[f'q3_{v}'], fmt)}]"
            cells.append(cell)
        rows.append(cells)
    return header, rows


def summary_markdown(
    trials_all: pd.DataFrame,
    cases: pd.DataFrame,
    summary: Summary,
    *,
    skipped: Sequence[tuple[str, str]] = (),
    definitions: Sequence[str] = (),
    figures: Sequence[tuple[str, Sequence[str]]] = (),
) -> str:
    """summary.md: the summary sentence, Table I with its mean row, the case table, what was left out.

    ``figures``: (label, relative paths) per line of the figure list.
    """
    shown = summary_trials(trials_all, summary)
    out = ["# Valve-turning trials: analysis", ""]
    out += [f"{summary.n_trials} trial(s) in {summary.n_cases} case(s); {summary.n_converged} converged.", ""]
    if definitions:
        out += [f"- {d}" for d in definitions] + [""]
    out += ["## Summary", "", summary.sentence, ""]
    out += ["## Per trial (Table I)", ""]
    if len(shown):
        out += [markdown_table(*table_one_rows(shown, summary)), ""]
    else:
        out += ["No trials.", ""]
    out += ["## Per case (window distributions)", ""]
    out += [markdown_table(*case_rows(cases)) if len(cases) else "No cases.", ""]
    if summary.not_converged:
        out += ["## Not converged", "", *[f"- {t}" for t in summary.not_converged], ""]
    if summary.excluded:
        out += ["## Truncated, left out of the cases and the summary", ""]
        out += [f"- {t}" for t in summary.excluded] + [""]
    if skipped:
        out += ["## Skipped files", "", *[f"- `{p}`: {why}" for p, why in skipped], ""]
    if figures:
        out += ["## Figures", ""]
        for label, files in figures:
            out.append(f"- {label}: " + ", ".join(f"[{Path(f).stem}]({f})" for f in files))
        out.append("")
    return "\n".join(out)
