"""From log paths to a report directory: trials.csv, cases.csv, summary.md, summary.json, PNGs."""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import orjson
import pandas as pd

from .convergence import ConvergenceRule
from .figures import DEFAULT_FILTER_HZ, plot_distributions, trial_figures
from .load import LogError, Skipped, find_logs, load_log
from .metrics import DEFAULT_SETTLED_FRACTION, TrialResult, analyze_trial
from .summary import Summary, cases_table, included, summarize, summary_markdown, trials_table

__all__ = ["Analysis", "Report", "analyze_paths", "rule_text", "window_text", "write_report"]


@dataclass
class Analysis:
    """What analysing a set of paths gave: one result per readable log, and what was skipped."""

    results: list[TrialResult]
    skipped: list[Skipped]
    messages: int = 0  # messages in the files read (every topic)
    figures: list[tuple[str, list[Path]]] = field(default_factory=list)  # (trial id, its figures)
    settled_fraction: float = DEFAULT_SETTLED_FRACTION
    window: str = "settled"


@dataclass
class Report:
    """The files a report wrote, and its summary."""

    trials_csv: Path
    cases_csv: Path
    summary_md: Path
    summary_json: Path
    figures: list[Path]
    summary: Summary
    trials: pd.DataFrame
    cases: pd.DataFrame


def window_text(window: str, settled_fraction: float) -> str:
    """A short description of the statistics window, for the summary sentence."""
    if window == "whole":
        return "window: the whole trial"
    if math.isclose(settled_fraction, 1 / 3):
        frac = "third"
    elif math.isclose(settled_fraction, 1 / 2):
        frac = "half"
    else:
        frac = f"{settled_fraction:.0%}"
    return f"settled window: the last {frac} of the correction phase"


def rule_text(row: dict) -> str:
    """The convergence rule a trials.csv row was judged by, e.g. "‖τ_xy‖ < 0.0013 N·m (default) for ≥ 6.28 s"."""
    rule = ConvergenceRule(float(row["threshold_nm"]), float(row["hold_s"]), str(row["threshold_source"]),
                           str(row["hold_source"]))  # fmt: skip
    return rule.describe()


def _analyze_one(f: Path, params: dict) -> tuple[Path, TrialResult | None, Skipped | None, int]:
    try:
        log = load_log(f)
        return f, analyze_trial(log, **params), None, log.n_messages
    except LogError as e:
        return f, None, Skipped(e.path, e.reason), 0
    except (ValueError, TypeError, KeyError) as e:  # data the record format does not allow
        return f, None, Skipped(f, f"cannot analyse: {type(e).__name__}: {e}"), 0


def _figures_one(result: TrialResult, figures_dir: Path, stem: str, filter_hz, settled_fraction) -> list[Path]:
    return trial_figures(result, figures_dir, stem=stem, filter_hz=filter_hz, settled_fraction=settled_fraction)


def _default_jobs() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def analyze_paths(
    paths: Iterable[str | Path],
    *,
    threshold_nm: float | None = None,
    window: str = "settled",
    settled_fraction: float = DEFAULT_SETTLED_FRACTION,
    hold_s: float | None = None,
    figures_dir: Path | None = None,
    filter_hz: float | None = DEFAULT_FILTER_HZ,
    progress: Callable[[int, int, Path], None] | None = None,
    jobs: int | None = None,
    executor: Executor | None = None,
) -> Analysis:
    """Load and analyse every log under ``paths`` (each file read once, then let go).

    Files that fail (not MCAP, no "trial" metadata, undecodable) are skipped with their reason.
    ``figures_dir``: write each trial's figures there. ``progress(done, total, file)`` is called
    after each file. ``jobs``: worker processes (default: one per core, at most 2); files are
    independent, and the figures (about 1 s a trial) dominate the time. ``executor``: run the per-log
    work there instead (e.g. a Dask cluster's, `valve analyze --scheduler`); the caller owns it.
    """
    files, skipped = find_logs(paths)
    analysis = Analysis([], list(skipped), settled_fraction=settled_fraction, window=window)
    params = dict(threshold_nm=threshold_nm, window=window, settled_fraction=settled_fraction,
                  hold_s=hold_s, filter_hz=filter_hz)  # fmt: skip
    jobs = _default_jobs() if jobs is None else max(1, jobs)
    if executor is not None:
        pool = executor
    else:
        pool = ProcessPoolExecutor(max_workers=jobs) if jobs > 1 and len(files) > 1 else None
    try:
        outcomes = pool.map(_analyze_one, files, [params] * len(files)) if pool else (
            _analyze_one(f, params) for f in files
        )
        for done, (f, result, skip, n_messages) in enumerate(outcomes, start=1):  # in file order
            if skip is not None:
                analysis.skipped.append(skip)
            else:
                analysis.messages += n_messages
                analysis.results.append(result)
            if progress is not None and figures_dir is None:
                progress(done, len(files), f)
        if figures_dir is not None:
            stems = _unique_stems([r.trial_id for r in analysis.results])
            args = (analysis.results, [figures_dir] * len(stems), stems, [filter_hz] * len(stems),
                    [settled_fraction] * len(stems))  # fmt: skip
            made = pool.map(_figures_one, *args) if pool else map(_figures_one, *args)
            for i, (stem, figs) in enumerate(zip(stems, made, strict=True), start=1):
                analysis.figures.append((stem, figs))
                if progress is not None:
                    progress(i, len(stems), Path(analysis.results[i - 1].row["file"]))
    finally:
        if pool is not None and pool is not executor:
            pool.shutdown()
    return analysis


def _unique_stems(trial_ids: list[str]) -> list[str]:
    """Figure name stems: the trial id, numbered when it repeats (a crashed .part beside its re-run)."""
    seen: set[str] = set()
    out = []
    for tid in trial_ids:
        stem, k = tid, 1
        while stem in seen:
            k += 1
            stem = f"{tid}-{k}"
        seen.add(stem)
        out.append(stem)
    return out


def _json_safe(v: object) -> object:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_safe(x) for x in v]
    return v


def write_report(
    out_dir: str | Path,
    analysis: Analysis,
    *,
    include_truncated: bool = False,
    figures: bool = True,
) -> Report:
    """Write the tables, the summary and the distributions figure into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results = analysis.results
    trials = trials_table(results)
    cases = cases_table(results, include_truncated=include_truncated)
    wtext = window_text(analysis.window, analysis.settled_fraction)
    summary = summarize(results, cases, include_truncated=include_truncated, window_text=wtext)

    fig_lines: list[tuple[str, list[Path]]] = []
    kept = included(results, include_truncated=include_truncated)
    if figures and any(len(r.window) for r in kept):
        fig_lines.append(
            (
                "distributions per θy0 across valve positions",
                [plot_distributions(kept, out / "distributions.png")],
            )
        )
    fig_lines += [(stem, paths) for stem, paths in analysis.figures if paths]

    trials_csv = out / "trials.csv"
    cases_csv = out / "cases.csv"
    trials.to_csv(trials_csv, index=False)
    cases.to_csv(cases_csv, index=False)

    rules = sorted({rule_text(r.row) for r in results})
    definitions = [
        wtext[0].upper() + wtext[1:] + ".",
        "End values: medians over the last revolution of the spin.",
        "Convergence: the first time after which ‖τ_xy‖ (the loop's causal 2 Hz low-pass) stays below the "
        "threshold for at least the hold (" + "; ".join(rules) + ").",
    ]

    def rel(p: Path) -> str:
        return p.relative_to(out).as_posix() if p.is_relative_to(out) else str(p)

    md = summary_markdown(
        trials,
        cases,
        summary,
        skipped=[(str(s.path), s.reason) for s in analysis.skipped],
        definitions=definitions,
        figures=[(label, [rel(p) for p in paths]) for label, paths in fig_lines],
    )
    summary_md = out / "summary.md"
    summary_md.write_text(md, encoding="utf-8")
    summary_json = out / "summary.json"
    payload = {
        "sentence": summary.sentence,
        "ranges_of_case_medians": {k: list(v) for k, v in summary.ranges.items()},
        "mean": summary.mean,
        "n_trials": summary.n_trials,
        "n_cases": summary.n_cases,
        "n_converged": summary.n_converged,
        "not_converged": summary.not_converged,
        "excluded_truncated": summary.excluded,
        "skipped": [{"path": str(s.path), "reason": s.reason} for s in analysis.skipped],
        "window": wtext,
    }
    summary_json.write_bytes(orjson.dumps(_json_safe(payload), option=orjson.OPT_INDENT_2))
    all_figs = [p for _, paths in fig_lines for p in paths]
    return Report(trials_csv, cases_csv, summary_md, summary_json, all_figs, summary, trials, cases)
