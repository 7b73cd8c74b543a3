"""`valve bench [--quick] [--json FILE]`: the performance figures of docs/performance.md, measured here."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from runner.bench.suite import LOOP_NAMES, loop_trips
from runner.cli.ui import console

# What the table shows, in order: (key, label, format). Every key is also in --json.
_ROWS: tuple[tuple[str, str, str], ...] = (
    ("control_step_us", "control step (haptic_step), µs", ".1f"),
    ("kinematics_us", "kinematics FK + J (ours, scalars), µs", ".1f"),
    ("pinocchio_kinematics_us", "kinematics FK + J (Pinocchio), µs", ".1f"),
    ("loop_100hz_period_error", "100 Hz loop |period error| / period", ".4f"),
    ("loop_100hz_live_period_error", "100 Hz loop with --live, a client on every channel", ".4f"),
    ("loop_1khz_period_error", "1 kHz loop |period error| / period", ".4f"),
    ("loop_1khz_loaded_period_error", "1 kHz loop, another process busy on a core", ".4f"),
    ("loop_1khz_default_sched_period_error", "1 kHz loop, default scheduler", ".4f"),
    ("loop_1khz_default_sched_loaded_period_error", "1 kHz loop, default scheduler, core busy", ".4f"),
    ("loop_1khz_inline_writer_period_error", "1 kHz loop, log in the loop's thread", ".4f"),
    ("dryrun_speed_factor", "dry run (18 trials), simulated s per wall s", ".0f"),
    ("sweep_speed_factor", "sweep (1000 conditions), simulated correction s per wall s", ".0f"),
    ("replay_speed_factor", "replay of the dry run's logs, simulated s per wall s", ".0f"),
    ("mcap_write_msgs_per_s", "MCAP write (TrialLog), msgs/s", ",.0f"),
    ("json_encode_msgs_per_s", "encode JSON (orjson), msgs/s", ",.0f"),
    ("protobuf_encode_msgs_per_s", "encode protobuf, msgs/s", ",.0f"),
    ("analysis_msgs_per_s", "analysis load, msgs/s", ",.0f"),
)


def _fmt(value: Any, spec: str) -> str:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return "—"
    return format(value, spec)


def _pair(result: dict[str, Any], key: str) -> tuple[Any, Any]:
    """(median, p99) of a figure, whichever naming it has (a latency's _median, a throughput's bare key)."""
    for median_key in (f"{key}_median", f"{key}_median_frac", key):
        if median_key in result:
            break
    p99 = result.get(f"{key}_p99", result.get(f"{key}_p99_frac"))
    return result.get(median_key), p99


def render(result: dict[str, Any]) -> None:
    m = result["machine"]
    console.print(f"[bold]valve bench[/]{' --quick' if result['quick'] else ''}: {m['cpu']}, {m['cores']} cores, "
                  f"Python {m['python']}, load {', '.join(f'{x:.2f}' for x in m.get('load_average', []))}",
                  highlight=False)  # fmt: skip
    if "reference_ms_start" in m:  # the same pure-Python work on every machine and day: the host's speed
        console.print(f"reference workload: {m['reference_ms_start']:.1f} ms at the start, "
                      f"{m.get('reference_ms_end', math.nan):.1f} ms at the end "
                      "(docs/performance.md compares runs by it)", highlight=False)  # fmt: skip
    table = Table(show_lines=False)
    for col, justify in (("figure", "left"), ("median", "right"), ("p99", "right")):
        table.add_column(col, justify=justify)
    for key, label, spec in _ROWS:
        median, p99 = _pair(result, key)
        if median is None and p99 is None:
            continue
        table.add_row(label, _fmt(median, spec), _fmt(p99, spec))
    console.print(table)
    targets = Table(title="Targets", show_lines=False)
    for col in ("figure", "value", "target", ""):
        targets.add_column(col)
    for key, t in result["targets"].items():
        mark = "[green]met[/]" if t["met"] else ("[red]missed[/]" if t["met"] is False else "[yellow]n/a[/]")
        targets.add_row(key, _fmt(t["value"], ".4g"), t["target"], mark)
    console.print(targets)
    if result.get("sweep_kernel"):  # the sweep's figures depend on it: numba (the fast extra) or numpy
        console.print(f"sweep ticks: {result['sweep_kernel']}", highlight=False)
    ratios = [(k, v) for k, v in result.items() if k.endswith("_ratio") or k.endswith("_speedup_vs_library")]
    for key, value in ratios:
        console.print(f"{key}: {_fmt(value, '.2f')}", highlight=False)
    for peer, why in result.get("skipped", {}).items():
        console.print(f"[yellow]skipped {peer}:[/] {why}", highlight=False)
    steals = {name: result.get(f"loop_{name}_steal_s") for name in LOOP_NAMES}
    stolen = {name: v for name, v in steals.items() if isinstance(v, float) and v >= 0.05}
    if stolen:  # the hypervisor took the CPU: no scheduling inside the VM wins that back
        console.print("[yellow]the host stole CPU time during[/] " + ", ".join(
            f"loop_{name} ({v:.2f} s)" for name, v in stolen.items()), highlight=False)
    for name, why in loop_trips(result).items():  # the figures above cover the ticks before the trip
        console.print(f"[yellow]loop_{name} tripped:[/] {why}", highlight=False)


def bench(
    quick: bool = typer.Option(False, "--quick", help="Fewer repetitions and shorter runs: under a minute."),
    json_path: Path | None = typer.Option(None, "--json", metavar="FILE", help="Write every figure to FILE as JSON."),
) -> None:
    """Measure the performance figures (control step, loops, Net F/T, dry run, MCAP, analysis; peers when installed)."""
    from runner.bench.suite import run_bench

    def progress(text: str) -> None:
        console.print(f"[dim]… {text}[/]", highlight=False)

    result = run_bench(quick=quick, progress=progress)
    render(result)
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(result, indent=2, sort_keys=True, default=str) + "\n", encoding="utf-8")
        console.print(f"→ {json_path}", highlight=False)


def register(app: typer.Typer) -> None:
    app.command(name="bench")(bench)
