"""One meaning of "converged" (issue 15): `valve run`'s end table, trials.csv and summary.md agree on the same logs.

Both grids run through the real CLI on the simulated drivers, then `valve analyze` reads their logs back.
The hardware grid's first four trials include two that converge (θy0 = −5°, +5°) and two that do not
(−15°, −10°: their ‖τ_xy‖ dips under 1.3 mN·m between the twice-a-turn peaks, never for half a turn).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from runner.cli import app

ROOT = Path(__file__).resolve().parents[1]


def _run_table(output: str) -> dict[str, str]:
    """trial id -> the "converged (s)" cell of `valve run`'s end table."""
    cells: dict[str, str] = {}
    header: list[str] | None = None
    for line in output.splitlines():
        if "┃" in line and "converged (s)" in line:
            header = [c.strip() for c in line.strip().strip("┃").split("┃")]
        elif header and line.startswith("│"):
            row = [c.strip() for c in line.strip().strip("│").split("│")]
            cells[row[header.index("trial")]] = row[header.index("converged (s)")]
    return cells


@pytest.mark.parametrize(
    ("protocol", "limit", "at_least_not_converged"),
    [("paper-hardware.toml", 4, 2), ("paper-table1.toml", 3, 0)],
    ids=["hardware-grid", "table1"],
)
def test_the_run_table_trials_csv_and_summary_agree_on_which_trials_converged_and_when(
    tmp_path: Path, protocol: str, limit: int, at_least_not_converged: int
) -> None:
    out = tmp_path / "session"
    cli = CliRunner()
    run = cli.invoke(app, ["run", str(ROOT / "protocols" / protocol), "--sim", "--yes", "--out", str(out),
                           "--limit", str(limit), "--jobs", "2"])  # fmt: skip
    assert run.exit_code == 0, run.output
    table = _run_table(run.output)
    assert len(table) == limit, run.output
    assert re.search(r"converged: ‖τ_xy‖ < 0\.0013 N·m \((default|protocol)\) for ≥ [\d.]+ s", run.output)

    report = out / "report"
    analyzed = cli.invoke(app, ["analyze", str(out), "--out", str(report), "--no-figures"])
    assert analyzed.exit_code == 0, analyzed.output
    trials = pd.read_csv(report / "trials.csv").set_index("trial_id")
    assert set(trials.index) == set(table)
    for trial_id, cell in table.items():
        row = trials.loc[trial_id]
        if cell == "no":
            assert not row["converged"] and math.isnan(row["convergence_time_s"]), trial_id
        else:
            assert row["converged"], trial_id
            assert float(cell) == pytest.approx(row["convergence_time_s"], abs=0.05), trial_id  # shown as .1f
    n_converged = sum(cell != "no" for cell in table.values())
    assert limit - n_converged >= at_least_not_converged
    md = (report / "summary.md").read_text(encoding="utf-8")
    assert f"{limit} trial(s) in {limit} case(s); {n_converged} converged." in md
    assert "stays below the threshold for at least the hold" in md
