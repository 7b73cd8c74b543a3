"""Figures as PNG files, headless: matplotlib Figure objects on the Agg canvas, no pyplot state.

Per trial: the τx–τy torque plane (Fig. 3 / Fig. 6 right), n1 vs n2 with the V̇ = 0 curve and its
crossings (Fig. 4), V(t) with the V̇ = 0 instants (Fig. 5), roll and pitch error over the trial
(Fig. 6 left). Over trials: box plots of θx, θy, τx, τy per θy0 across valve positions (Fig. 7).
Torques are low-pass filtered (Butterworth, zero phase) for display only; no statistic uses the
filtered values.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Patch
from matplotlib.ticker import MaxNLocator

from .metrics import VARIABLES, TrialResult, settled_window, vdot_factor, vdot_zero_crossings
from .signal import DEFAULT_FILTER_HZ, lowpass

__all__ = [
    "DEFAULT_FILTER_HZ",
    "plot_distributions",
    "plot_lyapunov",
    "plot_n_plane",
    "plot_tilt",
    "plot_torque_plane",
    "trial_figures",
]

_DPI = 100
_LABELS = {
    "tilt_x_deg": "θx (°)",
    "tilt_y_deg": "θy (°)",
    "tau_x_nm": "τx (N·m)",
    "tau_y_nm": "τy (N·m)",
}


def _figure(w: float, h: float, layout: str | None = None, **margins: float) -> Figure:
    """A figure on its own Agg canvas. Per-trial figures use fixed margins: a layout engine renders
    the figure once more to measure it, which doubles the cost of an 18-trial report."""
    fig = Figure(figsize=(w, h), dpi=_DPI, layout=layout)
    FigureCanvasAgg(fig)
    if layout is None:
        fig.subplots_adjust(**{"left": 0.12, "right": 0.95, "bottom": 0.1, "top": 0.9, "hspace": 0.3,
                               "wspace": 0.3, **margins})  # fmt: skip
    return fig


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def _time_line(ax, x: np.ndarray, y: np.ndarray, t: np.ndarray, cmap: str = "viridis"):
    pts = np.column_stack([x, y]).reshape(-1, 1, 2)
    segs = np.concatenate([pts[:-1], pts[1:]], axis=1)
    lc = LineCollection(segs, cmap=cmap, linewidths=1.2)
    lc.set_array(t[:-1] if t.size > 1 else t)
    ax.add_collection(lc)
    ax.autoscale_view()
    return lc


def _rel_time(state: pd.DataFrame) -> np.ndarray:
    t = state["t_s"].to_numpy(dtype=float)
    return t - t[0] if t.size else t


def plot_torque_plane(
    state: pd.DataFrame,
    path: Path,
    *,
    title: str = "",
    filter_hz: float | None = DEFAULT_FILTER_HZ,
    threshold_nm: float | None = None,
) -> Path:
    """τx vs τy coloured by time (the shrinking ellipses), filtered for display; the threshold circle."""
    t = _rel_time(state)
    tx = lowpass(t, state["tau_x_nm"].to_numpy(dtype=float), filter_hz)
    ty = lowpass(t, state["tau_y_nm"].to_numpy(dtype=float), filter_hz)
    fig = _figure(6.0, 5.2)
    ax = fig.add_subplot()
    if t.size > 1:
        lc = _time_line(ax, tx, ty, t)
        fig.colorbar(lc, ax=ax, label="time (s)")
        ax.plot(tx[0], ty[0], "o", color="tab:red", ms=5, label="start")
        ax.plot(tx[-1], ty[-1], "s", color="black", ms=5, label="end")
    if threshold_nm:
        ax.add_patch(Circle((0, 0), threshold_nm, fill=False, ls="--", color="tab:red", lw=1, label="threshold"))
    ax.axhline(0, color="0.8", lw=0.6, zorder=0)
    ax.axvline(0, color="0.8", lw=0.6, zorder=0)
    ax.set_aspect("equal", adjustable="datalim")
    ax.xaxis.set_major_locator(MaxNLocator(6))  # N·m tick labels are long: keep them apart
    ax.set_xlabel("τx (N·m)")
    ax.set_ylabel("τy (N·m)")
    filt = f"Butterworth low-pass {filter_hz:g} Hz (display only)" if filter_hz else "unfiltered"
    ax.set_title(f"{title}\ntorque plane, {filt}".strip(), fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    return _save(fig, path)


def _crossing_points(state: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Times, n1, n2 and V at the V̇ = 0 crossings, linearly interpolated between samples."""
    t = _rel_time(state)
    n1 = state["n1"].to_numpy(dtype=float)
    n2 = state["n2"].to_numpy(dtype=float)
    th = state["theta_rad"].to_numpy(dtype=float)
    idx = vdot_zero_crossings(n1, n2, th)
    if idx.size == 0:
        e = np.array([])
        return e, e, e, e
    h = vdot_factor(n1, n2, th)
    frac = h[idx] / (h[idx] - h[idx + 1])  # nonzero: h changes sign (or leaves 0) across each pair

    def at(v: np.ndarray) -> np.ndarray:
        return v[idx] + frac * (v[idx + 1] - v[idx])

    v = _lyapunov(state)
    return at(t), at(n1), at(n2), at(v)


def _lyapunov(state: pd.DataFrame) -> np.ndarray:
    if "V" in state.columns and state["V"].notna().all():
        return state["V"].to_numpy(dtype=float)
    n1 = state["n1"].to_numpy(dtype=float)
    n2 = state["n2"].to_numpy(dtype=float)
    return 0.5 * (n1 * n1 + n2 * n2)  # eq. 24


def plot_n_plane(state: pd.DataFrame, path: Path, *, title: str = "", panels: int = 4) -> Path:
    """n1 vs n2 in ``panels`` snapshots (the paper's Fig. 4 a–d).

    Each panel: the trajectory up to its time, the V̇ = 0 curve tan θ = −n1/(n2 σ) for that
    instant's θ (dashed red) and the crossings so far (yellow).
    """
    t = _rel_time(state)
    n1 = state["n1"].to_numpy(dtype=float)
    n2 = state["n2"].to_numpy(dtype=float)
    th = state["theta_rad"].to_numpy(dtype=float)
    tc, c1, c2, _ = _crossing_points(state)
    cols = 2 if panels > 1 else 1
    rows = math.ceil(panels / cols)
    fig = _figure(5.0 * cols, 4.4 * rows, top=0.92, hspace=0.35)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    # A square view around the trajectory and the origin (the equilibrium).
    x_lo, x_hi = (min(float(np.nanmin(n1)), 0.0), max(float(np.nanmax(n1)), 0.0)) if t.size else (-1.0, 1.0)
    y_lo, y_hi = (min(float(np.nanmin(n2)), 0.0), max(float(np.nanmax(n2)), 0.0)) if t.size else (-1.0, 1.0)
    half = 0.55 * max(x_hi - x_lo, y_hi - y_lo, 1e-6)
    cx, cy = 0.5 * (x_lo + x_hi), 0.5 * (y_lo + y_hi)
    g1, g2 = np.meshgrid(np.linspace(cx - half, cx + half, 161), np.linspace(cy - half, cy + half, 161))
    for k, ax in enumerate(axes):
        if k >= panels:
            ax.set_visible(False)
            continue
        if t.size == 0:
            continue
        i = min(t.size - 1, max(1, round((k + 1) * (t.size - 1) / panels)))
        ax.plot(n1[: i + 1], n2[: i + 1], color="tab:blue", lw=1)
        ax.plot(n1[i], n2[i], "o", color="tab:blue", ms=4)
        ax.contour(g1, g2, vdot_factor(g1, g2, th[i]), levels=[0.0], colors="tab:red", linestyles="--", linewidths=1)
        sel = tc <= t[i]
        ax.scatter(c1[sel], c2[sel], s=22, color="gold", edgecolors="0.3", linewidths=0.5, zorder=3)
        ax.set_xlim(cx - half, cx + half)
        ax.set_ylim(cy - half, cy + half)
        ax.set_aspect("equal")
        ax.set_xlabel("n1")
        ax.set_ylabel("n2")
        ax.set_title(f"({'abcdefgh'[k % 8]}) t = {t[i]:.1f} s, {int(sel.sum())} crossings", fontsize=9)
    fig.suptitle(f"{title}  n1 vs n2, V̇ = 0 curve (dashed) and crossings".strip(), fontsize=10)
    return _save(fig, path)


def plot_lyapunov(state: pd.DataFrame, path: Path, *, title: str = "") -> Path:
    """V(t) (blue) and the instants where V̇ = 0 (red)."""
    t = _rel_time(state)
    v = _lyapunov(state)
    tc, _, _, vc = _crossing_points(state)
    fig = _figure(7.0, 5.6)
    ax, ax_log = fig.subplots(2, 1, sharex=True, height_ratios=(3, 2))
    for a in (ax, ax_log):
        a.plot(t, v, color="tab:blue", lw=1.2, label="V = ½‖n‖²")
        a.plot(tc, vc, "o", color="tab:red", ms=3.5, label="V̇ = 0")
        a.grid(alpha=0.3)
    ax.set_ylabel("V")
    if np.all(v > 0):
        ax_log.set_yscale("log")
    ax_log.set_ylabel("V (log)")
    ax_log.set_xlabel("time (s)")
    ax.set_title(f"{title}  Lyapunov function V(t) and the instants where V̇ = 0".strip(), fontsize=10)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_tilt(
    state: pd.DataFrame,
    path: Path,
    *,
    title: str = "",
    settled_fraction: float | None = None,
) -> Path:
    """Roll (θx) and pitch (θy) error over the trial; the settled window shaded."""
    t = _rel_time(state)
    fig = _figure(7.0, 3.8, bottom=0.14, top=0.88)
    ax = fig.add_subplot()
    ax.plot(t, state["tilt_x_deg"].to_numpy(dtype=float), color="tab:orange", lw=1.2, label="roll θx")
    ax.plot(t, state["tilt_y_deg"].to_numpy(dtype=float), color="tab:blue", lw=1.2, label="pitch θy")
    ax.axhline(0, color="0.6", lw=0.6)
    if settled_fraction and t.size:
        m = settled_window(t, settled_fraction)
        ax.axvspan(t[m][0], t[-1], color="0.9", zorder=0, label="settled window")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("error (°)")
    ax.set_title(f"{title}  roll and pitch error".strip(), fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


_SAFE = re.compile(r"[^A-Za-z0-9._+-]+")


def _safe(name: str) -> str:
    return _SAFE.sub("_", name).strip("_") or "trial"


def trial_figures(
    result: TrialResult,
    out_dir: Path,
    *,
    stem: str | None = None,
    filter_hz: float | None = DEFAULT_FILTER_HZ,
    settled_fraction: float | None = None,
) -> list[Path]:
    """The four per-trial PNGs, ``<stem>_{torque_plane,n_plane,lyapunov,tilt}.png`` in ``out_dir``.

    ``stem`` defaults to the trial id (characters unsafe in file names replaced by "_").
    """
    state = result.state
    if len(state) < 2:
        return []
    stem = _safe(stem or result.trial_id)
    title = result.trial_id
    threshold = float(result.row["threshold_nm"])
    return [
        plot_torque_plane(state, out_dir / f"{stem}_torque_plane.png", title=title, filter_hz=filter_hz,
                          threshold_nm=threshold),
        plot_n_plane(state, out_dir / f"{stem}_n_plane.png", title=title),
        plot_lyapunov(state, out_dir / f"{stem}_lyapunov.png", title=title),
        plot_tilt(state, out_dir / f"{stem}_tilt.png", title=title,
                  settled_fraction=settled_fraction if result.row["window"] == "settled" else None),
    ]  # fmt: skip


def plot_distributions(results: Sequence[TrialResult], path: Path, *, title: str = "") -> Path:
    """Box plots of θx, θy, τx, τy per θy0, one box per valve position (the paper's Fig. 7).

    Each box pools the window samples of the trials with that (θy0, valve position); the box is
    the quartiles, the line the median, the whiskers min and max (as in trials.csv).
    """
    groups: dict[tuple[float, str], list[TrialResult]] = {}
    for r in results:
        if len(r.window):
            groups.setdefault((float(r.row["tilt_y0_deg"]), str(r.row["valve_position"])), []).append(r)
    y0s = sorted({k[0] for k in groups}, key=lambda v: (not math.isfinite(v), v if math.isfinite(v) else 0))
    positions = sorted({k[1] for k in groups})
    colours = [f"C{i % 10}" for i in range(len(positions))]
    fig = _figure(11.0, 7.5, layout="constrained")  # room for the legend outside the axes
    axes = fig.subplots(2, 2, squeeze=False).ravel()
    width = 0.8 / max(1, len(positions))
    for ax, var in zip(axes, VARIABLES, strict=True):
        for j, pos in enumerate(positions):
            data, where = [], []
            for i, y0 in enumerate(y0s):
                members = groups.get((y0, pos))
                if members:
                    data.append(np.concatenate([m.window[var].to_numpy(dtype=float) for m in members]))
                    where.append(i - 0.4 + width * (j + 0.5))
            if data:
                bp = ax.boxplot(
                    data,
                    positions=where,
                    widths=width * 0.85,
                    whis=(0, 100),
                    patch_artist=True,
                    showfliers=False,
                    manage_ticks=False,
                )
                for box in bp["boxes"]:
                    box.set_facecolor(colours[j])
                    box.set_alpha(0.6)
                for med in bp["medians"]:
                    med.set_color("black")
        ax.set_xticks(range(len(y0s)), [f"{v:g}" for v in y0s])
        ax.set_xlim(-0.6, len(y0s) - 0.4)
        ax.axhline(0, color="0.7", lw=0.6, zorder=0)
        ax.set_xlabel("θy0 (°)")
        ax.set_ylabel(_LABELS[var])
        ax.grid(axis="y", alpha=0.3)
    if positions:
        handles = [Patch(facecolor=c, alpha=0.6, label=str(p)) for p, c in zip(positions, colours, strict=True)]
        fig.legend(handles=handles, title="valve position", loc="outside right upper", fontsize=8)
    fig.suptitle(title or "Distributions per θy0 across valve positions", fontsize=11)
    return _save(fig, path)
