"""The admittance comparison of docs/admittance.md: a constant-β protocol against its adaptive twin.

Every case of both protocols is dry-run at several sensor-noise levels; from each log we take the
time after which ‖n‖ stays below a level (0.0025 by default), the peak correction rate |ż_G| and
the final ‖n‖. The result is a per-case table at the protocols' own noise and a figure of the
convergence time against the noise level.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from analysis.load import load_log
from analysis.metrics import correction_phase
from protocols import record
from protocols.schema import Protocol, load_protocol
from runner.lab.session import run_sim_trial

DEFAULT_LEVEL = 0.0025  # ‖n‖ the issue asks both policies to reach
DEFAULT_NOISE_FACTORS = (0.0, 0.5, 1.0, 2.0, 4.0)  # × the protocol's sim.torque_noise_nm


@dataclass(frozen=True)
class Run:
    policy: str  # "constant" or "rate-limited"
    noise_nm: float
    case: str
    trial_id: str
    reach_s: float  # NaN if ‖n‖ never stayed below the level
    peak_rate_deg_s: float
    final_n: float
    duration_s: float


def _metrics(path: Path, level: float) -> tuple[float, float, float, float]:
    log = load_log(path, topics=(record.CONTROLLER_STATE, record.EVENTS))
    state, _ = correction_phase(log.frame(record.CONTROLLER_STATE), log.frame(record.EVENTS))
    t = state["t_s"].to_numpy(dtype=float)
    t = t - t[0]
    norm = np.hypot(state["n1"].to_numpy(dtype=float), state["n2"].to_numpy(dtype=float))
    above = np.flatnonzero(norm >= level)
    if above.size == 0:
        reach = 0.0
    elif above[-1] == norm.size - 1:
        reach = math.nan
    else:
        reach = float(t[above[-1] + 1])
    rate = state["correction_rate_rad_s"].to_numpy(dtype=float) if "correction_rate_rad_s" in state else np.array([])
    peak = math.degrees(float(rate.max())) if rate.size else math.nan
    return reach, peak, float(norm[-1]), float(t[-1])


def _one(job: tuple[Protocol, int, str, float, float]) -> Run:
    protocol, index, out_dir, noise, level = job
    trial = protocol.trials()[index]
    result = run_sim_trial(protocol, trial, out_dir)
    reach, peak, final, duration = _metrics(Path(result.path), level)
    return Run(protocol.controller.admittance, noise, trial.case.name, trial.trial_id, reach, peak, final, duration)


def compare(
    constant: Path,
    adaptive: Path,
    out_dir: Path,
    *,
    noise_factors: Sequence[float] = DEFAULT_NOISE_FACTORS,
    level: float = DEFAULT_LEVEL,
    jobs: int = 0,
    progress: Callable[[int, int], None] = lambda done, total: None,
) -> list[Run]:
    """Dry-run both protocols at every noise level; one session folder per (policy, noise)."""
    base = load_protocol(constant)
    sigma = base.sim.torque_noise_nm
    jobs_list = []
    for factor in noise_factors:
        noise = factor * sigma
        for path in (constant, adaptive):
            p = load_protocol(path, [f"sim.torque_noise_nm={noise!r}"])
            folder = out_dir / f"{p.name}_noise{noise * 1e3:.2f}mNm"
            jobs_list += [(p, i, str(folder), noise, level) for i in range(len(p.trials()))]
    workers = jobs or max(1, min(2, os.cpu_count() or 1))
    runs: list[Run] = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for run in pool.map(_one, jobs_list):
            runs.append(run)
            progress(len(runs), len(jobs_list))
    return runs


def case_table(runs: Sequence[Run], noise_nm: float) -> list[dict[str, object]]:
    """One row per case at one noise level: both policies side by side and the speed-up."""
    # keyed by trial id: a case repeats at every valve position (the hardware grid)
    by = {(r.policy, r.trial_id): r for r in runs if math.isclose(r.noise_nm, noise_nm, abs_tol=1e-12)}
    rows = []
    for case in sorted({c for _, c in by}):
        c, a = by.get(("constant", case)), by.get(("rate-limited", case))
        if c is None or a is None:
            continue
        rows.append({
            "case": case, "constant_s": c.reach_s, "adaptive_s": a.reach_s,
            "speedup": c.reach_s / a.reach_s if a.reach_s and math.isfinite(a.reach_s) else math.nan,
            "constant_peak_deg_s": c.peak_rate_deg_s, "adaptive_peak_deg_s": a.peak_rate_deg_s,
            "constant_final_n": c.final_n, "adaptive_final_n": a.final_n,
        })  # fmt: skip
    return rows


def markdown(rows: Sequence[dict[str, object]], level: float) -> str:
    head = (f"| case | constant: ‖n‖ < {level} (s) | adaptive (s) | speed-up | peak rate constant / adaptive (°/s) "
            "| final ‖n‖ constant / adaptive |\n|---|---|---|---|---|---|\n")  # fmt: skip
    lines = [
        f"| {r['case']} | {r['constant_s']:.1f} | {r['adaptive_s']:.1f} | {r['speedup']:.2f}× | "
        f"{r['constant_peak_deg_s']:.3f} / {r['adaptive_peak_deg_s']:.3f} | "
        f"{r['constant_final_n']:.5f} / {r['adaptive_final_n']:.5f} |"
        for r in rows
    ]
    return head + "\n".join(lines) + "\n"


def plot(runs: Sequence[Run], path: Path, *, title: str) -> Path:
    """Convergence time against the sensor noise level: median and range over the cases."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.2), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for policy, color in (("constant", "tab:blue"), ("rate-limited", "tab:orange")):
        levels = sorted({r.noise_nm for r in runs if r.policy == policy})
        med, lo, hi = [], [], []
        for lv in levels:
            t = np.array([r.reach_s for r in runs if r.policy == policy and r.noise_nm == lv], dtype=float)
            med.append(np.nanmedian(t))
            lo.append(np.nanmin(t))
            hi.append(np.nanmax(t))
        x = np.array(levels) * 1e3
        ax.plot(x, med, "o-", color=color, label=f"{policy} (median)")
        ax.fill_between(x, lo, hi, color=color, alpha=0.2, label=f"{policy} (range over cases)")
    ax.set_xlabel("sensor torque noise σ (mN·m per axis)")
    ax.set_ylabel(f"time until ‖n‖ stays < {DEFAULT_LEVEL} (s)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.subplots_adjust(left=0.12, right=0.96, bottom=0.13, top=0.9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path
