"""`valve admittance compare`: the constant-β law against the state-dependent admittance (docs/admittance.md)."""

from __future__ import annotations

import math
from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from protocols.schema import ProtocolError, load_protocol
from runner.cli.ui import console, error

admittance_app = typer.Typer(help="Admittance policies: compare the paper's constant β with the adaptive one.")

PAIRS = {
    "table1": ("protocols/paper-table1.toml", "protocols/paper-table1-adaptive.toml"),
    "hardware": ("protocols/paper-hardware.toml", "protocols/paper-hardware-adaptive.toml"),
}


@admittance_app.command("compare")
def compare_cmd(
    out: Path = typer.Option(Path("runs/admittance"), "--out", help="Where the logs, tables and figures go."),
    pair: str = typer.Option("table1", "--pair", help="Which protocol pair: table1 or hardware."),
    constant: Path | None = typer.Option(None, "--constant", help="The constant-β protocol (overrides --pair)."),
    adaptive: Path | None = typer.Option(None, "--adaptive", help="Its adaptive twin (overrides --pair)."),
    noise: str = typer.Option("0,0.5,1,2,4", "--noise", help="Noise levels as multiples of the protocol's σ."),
    level: float = typer.Option(0.0025, "--level", help="‖n‖ both policies must reach and stay below."),
    jobs: int = typer.Option(0, "--jobs", min=0, help="Worker processes (0 = one per core, at most 2)."),
) -> None:
    """Dry-run both protocols at several sensor-noise levels; write a table and a figure."""
    from runner.studies import admittance as study

    if pair not in PAIRS and (constant is None or adaptive is None):
        error(f"--pair must be one of {', '.join(PAIRS)}, got {pair!r}")
        raise typer.Exit(2)
    c_path = constant or Path(PAIRS[pair][0])
    a_path = adaptive or Path(PAIRS[pair][1])
    try:
        factors = [float(x) for x in noise.split(",") if x.strip()]
        base, twin = load_protocol(c_path), load_protocol(a_path)
    except ValueError as exc:  # ProtocolError is a ValueError
        error(str(exc) if isinstance(exc, ProtocolError) else f"--noise: {exc}")
        raise typer.Exit(2) from None
    if out.exists() and any(out.iterdir()):
        error(f"{out} is not empty: choose a new or empty --out directory")
        raise typer.Exit(2)
    total = len(factors) * (len(base.trials()) + len(twin.trials()))
    console.print(f"{base.name} vs {twin.name}: {total} dry-run trials at noise × {factors} → {out}")
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console) as progress:  # fmt: skip
        task = progress.add_task("trials", total=total)
        runs = study.compare(c_path, a_path, out, noise_factors=factors, level=level, jobs=jobs,
                             progress=lambda done, _: progress.update(task, completed=done))  # fmt: skip
    sigma = base.sim.torque_noise_nm
    rows = study.case_table(runs, sigma)
    table = Table(title=f"Time until ‖n‖ < {level} at the protocols' noise (σ = {sigma * 1e3:.2f} mN·m)")
    cols = ("case", "constant (s)", "adaptive (s)", "speed-up", "peak °/s const / adapt", "final ‖n‖ const / adapt")
    for col in cols:
        table.add_column(col, justify="left" if col == "case" else "right")
    for r in rows:
        table.add_row(r["case"], f"{r['constant_s']:.1f}", f"{r['adaptive_s']:.1f}", f"{r['speedup']:.2f}×",
                      f"{r['constant_peak_deg_s']:.3f} / {r['adaptive_peak_deg_s']:.3f}",
                      f"{r['constant_final_n']:.5f} / {r['adaptive_final_n']:.5f}")  # fmt: skip
    console.print(table)
    speedups = [r["speedup"] for r in rows if math.isfinite(r["speedup"])]
    if speedups:
        console.print(f"speed-up {min(speedups):.2f}–{max(speedups):.2f}× over {len(rows)} cases")
    md = out / "comparison.md"
    md.write_text(study.markdown(rows, level), encoding="utf-8")
    fig = study.plot(runs, out / "convergence_vs_noise.png", title=f"{base.name} vs {twin.name}")
    lines = [f"{r.policy},{r.noise_nm},{r.case},{r.trial_id},{r.reach_s},{r.peak_rate_deg_s},{r.final_n},{r.duration_s}"
             for r in runs]  # fmt: skip
    header = "policy,noise_nm,case,trial_id,reach_s,peak_rate_deg_s,final_n,duration_s"
    (out / "runs.csv").write_text("\n".join([header, *lines]) + "\n", encoding="utf-8")
    console.print(f"wrote {md}, {fig} and {out / 'runs.csv'}")


def register(app: typer.Typer) -> None:
    app.add_typer(admittance_app, name="admittance")
