"""summary.md and figures/ of a sweep, chosen by the axes present.

- both tilt axes: `convergence-time-map.png`, the convergence time over (θx0, θy0) with the basin's edge
  (where half the conditions of a cell converge), and `outcome-map.png`, the share of each outcome per cell;
- every other axis (and a lone tilt axis): `axis-<key>.png`, the share converged and the median convergence
  time against the axis' values (other axes pooled).
Cells and values pool the conditions of the other axes. Sampled designs (scattered points) are binned.
"""

from __future__ import annotations

import contextlib
import gc
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa

from .engine import OUTCOMES
from .spec import CASE_AXES, SweepSpec

FIGURES_DIR = "figures"
SUMMARY_FILE = "summary.md"
_COLORS = {"converged": "#2a9d8f", "not_converged": "#e9c46a", "tripped": "#e76f51", "error": "#6c757d"}


def _levels(values: pd.Series, bins: int = 25) -> tuple[pd.Series, list[Any]]:
    """A numeric axis' value per condition as a level (its own value on a grid, a bin centre otherwise)."""
    uniq = sorted(values.dropna().unique().tolist())
    if len(uniq) <= 60:
        return values, uniq
    edges = np.linspace(min(uniq), max(uniq), bins + 1)
    centres = 0.5 * (edges[:-1] + edges[1:])
    idx = np.clip(np.digitize(values.to_numpy(dtype=float), edges) - 1, 0, bins - 1)
    return pd.Series(centres[idx], index=values.index), centres.tolist()


def _outcome_shares(df: pd.DataFrame, keys) -> pd.DataFrame:
    """Per group of `keys`, the share of its conditions with each outcome (a column per OUTCOMES)."""
    onehot = pd.DataFrame({o: (df["outcome"] == o).to_numpy(dtype=float) for o in OUTCOMES}, index=df.index)
    return onehot.groupby(keys).mean()


def _is_numeric(s: pd.Series) -> bool:
    return pd.api.types.is_numeric_dtype(s) and not pd.api.types.is_bool_dtype(s)


def _figure(**kwargs):
    """A matplotlib Figure of its own, drawn by Agg: no pyplot (its import, ~0.25 s here, and its global state
    are for interactive work)."""
    from matplotlib.figure import Figure

    return Figure(**kwargs)


def preload_plotting() -> None:
    """Import what the figures draw with, ahead of them (a failed import is the figures' to report)."""
    with contextlib.suppress(Exception):
        import matplotlib.backends.backend_agg  # savefig's canvas for PNG
        import matplotlib.figure  # noqa: F401


def _save(fig, path: Path) -> Path:
    fig.set_layout_engine(None)  # tight_layout's placeholder engine makes savefig lay the figure out again
    fig.savefig(path)
    return path


def _tilt_cells(df: pd.DataFrame) -> tuple[list[np.ndarray], list[Any], list[Any]]:
    """The (θy0, θx0) cell of each condition, and the cells' θx0 and θy0 levels."""
    x, xs = _levels(df["tilt_x0_deg"])
    y, ys = _levels(df["tilt_y0_deg"])
    return [y.to_numpy(), x.to_numpy()], xs, ys


def convergence_time_map(df: pd.DataFrame, path: Path) -> Path:
    keys, xs, ys = _tilt_cells(df)
    conv = _outcome_shares(df, keys)["converged"].unstack().reindex(index=ys, columns=xs)
    time_med = df["convergence_time_s"].groupby(keys).median().unstack().reindex(index=ys, columns=xs)
    fig = _figure(figsize=(6.4, 5.2), dpi=120)
    ax = fig.subplots()
    mesh = ax.pcolormesh(xs, ys, np.ma.masked_invalid(time_med.to_numpy()), shading="nearest", cmap="viridis")
    ax.set_facecolor("#d9d9d9")  # cells where nothing converged
    fig.colorbar(mesh, ax=ax, label="convergence time (s), median per cell")
    if np.nanmin(conv.to_numpy()) < 0.5 < np.nanmax(conv.to_numpy()) and len(xs) > 1 and len(ys) > 1:
        ax.contour(xs, ys, conv.to_numpy(), levels=[0.5], colors="#d62828", linewidths=1.8)
    ax.set_xlabel("θx0 (°)")
    ax.set_ylabel("θy0 (°)")
    ax.set_title("Convergence time; red: the basin's edge (half converge), grey: none converged", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def outcome_map(df: pd.DataFrame, path: Path) -> Path:
    keys, xs, ys = _tilt_cells(df)
    shares = _outcome_shares(df, keys)  # each cell's share of each outcome (one groupby, not one per outcome)
    fig = _figure(figsize=(12, 3.4), dpi=110)
    axes = fig.subplots(1, len(OUTCOMES), sharey=True)
    for ax, outcome in zip(axes, OUTCOMES, strict=True):
        share = shares[outcome].unstack().reindex(index=ys, columns=xs)
        mesh = ax.pcolormesh(xs, ys, share.to_numpy(), shading="nearest", cmap="Greys", vmin=0.0, vmax=1.0)
        ax.set_title(outcome.replace("_", " "), color=_COLORS[outcome])
        ax.set_xlabel("θx0 (°)")
    axes[0].set_ylabel("θy0 (°)")
    fig.colorbar(mesh, ax=axes, label="share of the cell's conditions")
    return _save(fig, path)


def axis_curve(df: pd.DataFrame, key: str, path: Path) -> Path:
    col = df[key]
    numeric = _is_numeric(col)
    level, order = _levels(col) if numeric else (col.astype(str), sorted(col.astype(str).unique()))
    share = _outcome_shares(df, level.to_numpy())["converged"].reindex(order)
    t = df["convergence_time_s"].groupby(level.to_numpy()).median().reindex(order)
    fig = _figure(figsize=(6.4, 4.0), dpi=120)
    ax = fig.subplots()
    pos = order if numeric else list(range(len(order)))
    ax.plot(pos, share.to_numpy(), "o-", color=_COLORS["converged"], label="share converged")
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel("share converged", color=_COLORS["converged"])
    ax2 = ax.twinx()
    ax2.plot(pos, t.to_numpy(), "s--", color="#264653", label="median convergence time")
    ax2.set_ylabel("median convergence time (s)", color="#264653")
    if not numeric:
        ax.set_xticks(pos, order, rotation=30, ha="right")
    ax.set_xlabel(key)
    ax.set_title(f"{key}: other axes pooled", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def _drawings(df: pd.DataFrame, spec: SweepSpec, out: Path) -> list[tuple[Callable[..., Path], tuple[Any, ...]]]:
    """The figures the axes call for, each as (function, its arguments); the function returns its path."""
    keys = [a.key for a in spec.axes]
    made: list[tuple[Callable[..., Path], tuple[Any, ...]]] = []
    both = all(k in keys for k in CASE_AXES)
    if both:
        made += [(convergence_time_map, (df, out / "convergence-time-map.png")),
                 (outcome_map, (df, out / "outcome-map.png"))]  # fmt: skip
    for key in keys:
        if both and key in CASE_AXES:
            continue
        if df[key].map(lambda v: isinstance(v, list | tuple | np.ndarray)).any():
            continue  # a vector axis (e.g. calibration offsets): the table has it, no curve
        made.append((axis_curve, (df, key, out / f"axis-{key.replace('.', '-')}.png")))
    return made


def figures(df: pd.DataFrame, spec: SweepSpec, out: Path, *, jobs: int = 1) -> list[Path]:
    """The figures in `out`; with jobs > 1, drawn side by side in that many processes forked from this one
    (so they start with matplotlib imported), the same files as drawn here one after the other."""
    out.mkdir(parents=True, exist_ok=True)
    drawings = _drawings(df, spec, out)
    if jobs <= 1 or len(drawings) <= 1:
        return [draw(*args) for draw, args in drawings]
    from .executor import local_pool

    preload_plotting()  # here, so that the children start with it
    with local_pool(min(jobs, len(drawings))) as pool:
        gc.freeze()  # the children (forked at the first submit) then collect without walking, so copying, this heap
        try:
            futures = [pool.submit(draw, *args) for draw, args in drawings]
        finally:
            gc.unfreeze()
        return [f.result() for f in futures]


def _fmt(v: float, spec: str = ".3g") -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def summary_markdown(df: pd.DataFrame, spec: SweepSpec, meta: dict[str, Any], made: list[Path],
                     directory: Path) -> str:  # fmt: skip
    from analysis.convergence import convergence_rule

    rule = convergence_rule(spec.base_protocol())
    n = len(df)
    counts = meta.get("counts", {})
    wall, sim = meta.get("wall_s", math.nan), meta.get("simulated_correction_s", math.nan)
    lines = [f"# Sweep {spec.name}", ""]
    if spec.description:
        lines += [spec.description, ""]
    lines += [
        f"{n} conditions ({spec.design}{'' if spec.design == 'grid' else f', {spec.samples} samples'}, seed "
        f"{spec.seed}) of `{Path(spec.protocol_source).name}`, engine `{meta.get('engine')}` on "
        f"{meta.get('executor')}: {_fmt(wall, '.1f')} s of wall time for {_fmt(sim, '.0f')} s of simulated "
        f"correction ({_fmt(sim / wall if wall else math.nan, '.0f')}× real time).",
        "",
        "| outcome | conditions | share |", "|---|---|---|",
        *[f"| {o} | {counts.get(o, 0)} | {counts.get(o, 0) / n:.1%} |" for o in OUTCOMES],
        "",
        f"Converged: {rule.describe()}, the loop's filtered ‖τ_xy‖ (analysis.convergence, as `valve run` and "
        "`valve analyze` judge it); the time is from the correction's first sample.",
        "",
    ]  # fmt: skip
    conv = df[df["outcome"] == "converged"]["convergence_time_s"]
    if len(conv):
        lines += [f"Convergence time of the converged: median {conv.median():.2f} s, "
                  f"range [{conv.min():.2f}, {conv.max():.2f}] s.", ""]  # fmt: skip
    lines += ["## Per axis", ""]
    for axis in spec.axes:
        col = df[axis.key]
        if col.map(lambda v: isinstance(v, list | tuple | np.ndarray)).any():
            continue
        level, order = _levels(col) if _is_numeric(col) else (col.astype(str), sorted(col.astype(str).unique()))
        share = _outcome_shares(df, level.to_numpy())["converged"]
        t = df["convergence_time_s"].groupby(level.to_numpy()).median()
        lines += [f"### {axis.key}", ""]
        if len(order) > 12:  # a long axis: its ends, quartiles and middle (the figures and the table have all)
            lines += [f"{len(order)} values; five of them here (the ends, the quartiles, the middle): "
                      f"results.parquet and the figures have every one.", ""]  # fmt: skip
            order = [order[0], order[len(order) // 4], order[len(order) // 2], order[3 * len(order) // 4], order[-1]]
        lines += ["| value | share converged | median time (s) |", "|---|---|---|"]
        lines += [f"| {v if isinstance(v, str) else format(v, '.4g')} | {share.get(v, math.nan):.0%} | "
                  f"{_fmt(t.get(v, math.nan), '.2f')} |" for v in order]  # fmt: skip
        lines.append("")
    trips = df[df["outcome"].isin(["tripped", "error"])]
    if len(trips):
        lines += ["## Tripped and failed", ""]
        for reason, k in trips["reason"].value_counts().head(10).items():
            lines.append(f"- {k} × {reason}")
        lines.append("")
    if made:
        lines += ["## Figures", ""] + [f"![{p.stem}]({p.relative_to(directory).as_posix()})" for p in made] + [""]
    return "\n".join(lines)


def write_report(directory: Path, spec: SweepSpec, table: pa.Table, meta: dict[str, Any], *,
                 jobs: int = 1) -> list[Path]:  # fmt: skip
    df = table.to_pandas()
    made = figures(df, spec, Path(directory) / FIGURES_DIR, jobs=jobs)
    (Path(directory) / SUMMARY_FILE).write_text(summary_markdown(df, spec, meta, made, Path(directory)),
                                                encoding="utf-8")  # fmt: skip
    return made
