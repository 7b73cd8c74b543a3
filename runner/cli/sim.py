"""`valve sim compare-physics`: the spring model (eqs. 1–13) against the Drake contact backend.

runner/cli/__init__.py wires this in with `sim.register(app)`, which adds the `sim` sub-app. The sweep is
drivers.sim.drake_contact.compare_loci; this module renders it: a table on the terminal, and under --out
compare-physics.csv / .md (one row per tilt), loci.csv (every sample) and loci.png (both torque loci, and
their difference against θ).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from runner.cli.ui import console, error

_DEFAULT_PROTOCOL = Path(__file__).resolve().parents[2] / "protocols" / "paper-table1.toml"
# k·r_G·r_V is in N·m/rad, |τz| in N·m.
_HEADER = ["tilt (°)", "n1", "n2", "correlation", "rel. RMS", "fitted krr", "spring krr", "fit/spring",
           "max |τz|", "ms/solve"]  # fmt: skip


def _parse_tilts(text: str) -> list[float]:
    try:
        tilts = [float(t) for t in text.replace(" ", "").split(",") if t]
    except ValueError:
        raise typer.BadParameter(f"{text!r}: give degrees separated by commas, e.g. 3,5,10") from None
    if not tilts or any(not 0.0 < t < 45.0 for t in tilts):
        raise typer.BadParameter(f"{text!r}: every tilt must be in (0, 45) degrees")
    return tilts


def _rows(results) -> list[list[str]]:
    return [
        [f"{r.tilt_deg:g}", f"{r.n[0]:.4f}", f"{r.n[1]:.4f}", f"{r.correlation:.5f}", f"{r.relative_rms:.4f}",
         f"{r.krr_fitted:.4f}", f"{r.krr_reference:.4f}", f"{r.scale:.3f}", f"{r.max_abs_tau_z:.1e}",
         f"{r.solve_ms:.2f}"]
        for r in results
    ]  # fmt: skip


def _write_tables(results, out: Path) -> list[Path]:
    rows = _rows(results)
    with open(out / "compare-physics.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["tilt_deg", "n1", "n2", "correlation", "relative_rms", "krr_fitted_nm_per_rad",
                    "krr_spring_nm_per_rad", "scale", "max_abs_tau_z_nm", "ms_per_solve"])  # fmt: skip
        for r in results:
            w.writerow([r.tilt_deg, r.n[0], r.n[1], r.correlation, r.relative_rms, r.krr_fitted, r.krr_reference,
                        r.scale, r.max_abs_tau_z, r.solve_ms])  # fmt: skip
    md = ["| " + " | ".join(h.replace("|", "\\|") for h in _HEADER) + " |", "|" + "---|" * len(_HEADER)]
    md += ["| " + " | ".join(row) + " |" for row in rows]
    (out / "compare-physics.md").write_text("\n".join(md) + "\n", encoding="utf-8")
    with open(out / "loci.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["tilt_deg", "theta_rad", "spring_tx_nm", "spring_ty_nm", "spring_tz_nm",
                    "drake_tx_nm", "drake_ty_nm", "drake_tz_nm"])  # fmt: skip
        for r in results:
            for t, a, b in zip(r.theta_rad, r.tau_reference, r.tau_model, strict=True):
                w.writerow([r.tilt_deg, float(t), *map(float, a), *map(float, b)])
    return [out / "compare-physics.csv", out / "compare-physics.md", out / "loci.csv"]


def plot_loci(results, path: Path, *, title: str = "") -> Path:
    """Top row: the (τx, τy) loci of both backends per tilt. Bottom: Drake − spring against θ."""
    cols = len(results)
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # here: every `valve` command imports this module
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    fig = Figure(figsize=(3.6 * cols, 6.4), dpi=100)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.08, top=0.86, hspace=0.35, wspace=0.35)
    for i, r in enumerate(results):
        ax = fig.add_subplot(2, cols, i + 1)
        ref, mod = np.vstack([r.tau_reference, r.tau_reference[:1]]), np.vstack([r.tau_model, r.tau_model[:1]])
        ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1.2, label="spring (eqs. 1–13)")
        ax.plot(mod[:, 0], mod[:, 1], "-", color="tab:blue", lw=1.2, label="Drake hydroelastic")
        ax.plot([0], [0], "k+", ms=6)
        ax.set_aspect("equal", adjustable="datalim")
        ax.xaxis.set_major_locator(MaxNLocator(4))
        ax.set_title(f"{r.tilt_deg:g}°: r = {r.correlation:.4f}, RMS {100 * r.relative_rms:.1f} %", fontsize=9)
        ax.set_xlabel("τx (N·m)")
        if i == 0:
            ax.set_ylabel("τy (N·m)")
            ax.legend(fontsize=7, loc="best")
        bx = fig.add_subplot(2, cols, cols + i + 1)
        deg = np.degrees(r.theta_rad)
        d = r.tau_model - r.tau_reference
        peak = float(np.max(np.hypot(r.tau_reference[:, 0], r.tau_reference[:, 1])))
        bx.plot(deg, 100 * d[:, 0] / peak, label="Δτx")
        bx.plot(deg, 100 * d[:, 1] / peak, label="Δτy")
        bx.plot(deg, 100 * r.tau_model[:, 2] / peak, ":", color="0.4", label="τz (Drake)")
        bx.set_xlabel("θ (°)")
        bx.set_xlim(0, 360)
        bx.set_xticks([0, 90, 180, 270, 360])
        if i == 0:
            bx.set_ylabel("Drake − spring (% of peak |τxy|)")
            bx.legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title, fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def compare_physics(
    out: Path = typer.Option(Path("runs/compare-physics"), "--out", help="Directory for the tables and loci.png."),
    tilts: str = typer.Option("3,5,10", "--tilts", help="Misalignments ‖n‖ = tan(tilt), degrees, comma-separated."),
    samples: int = typer.Option(72, "--samples", min=8, help="θ samples over one turn of the gripper."),
    direction: float = typer.Option(0.0, "--direction", help="Direction of n in the (n1, n2) plane, degrees from n1."),
    protocol_path: Path = typer.Option(
        _DEFAULT_PROTOCOL, "--protocol", help="Protocol whose sim k, r_G, r_V both backends use."
    ),
    params: Path | None = typer.Option(
        None, "--params", help="Drake parameter file (default: drivers/sim/drake-default.toml)."
    ),
) -> None:
    """Sweep θ over a turn at a few tilts with the spring model and Drake; write the table and the loci."""
    from drivers.sim.drake_contact import DrakeContact, DrakeContactParams, compare_loci, make_contact_model
    from protocols.schema import ProtocolError, load_protocol

    tilt_list = _parse_tilts(tilts)
    try:
        sim = load_protocol(protocol_path).sim
    except ProtocolError as exc:
        error(escape(str(exc)))
        raise typer.Exit(2) from None
    try:
        spring = make_contact_model("spring", sim)
        drake = DrakeContact(DrakeContactParams.from_sim_config(sim, path=params))
    except (ImportError, ValueError) as exc:
        error(escape(str(exc)))  # the install hint holds "[drake]", which rich would take for markup
        raise typer.Exit(2) from None
    p = drake.params
    krr = p.krr_nm_per_rad
    results = compare_loci(spring, drake, tilt_list, krr_reference=krr, samples=samples, direction_deg=direction)
    out.mkdir(parents=True, exist_ok=True)
    written = _write_tables(results, out)
    title = (
        f"{protocol_path.name}: k = {p.k_n_per_m:g} N/m, r_G = {p.r_g_m:g} m, r_V = {p.r_v_m:g} m; "
        f"knob R = {p.knob_radius_m:g} m, E = {drake.modulus_pa:.3g} Pa, hint {p.resolution_hint_m:g} m"
    )
    written.append(plot_loci(results, out / "loci.png", title=title))
    table = Table(title="Spring model vs Drake hydroelastic contact (τ on the valve, {V})", title_justify="left")
    for h in _HEADER:
        table.add_column(h, justify="right")
    for row in _rows(results):
        table.add_row(*row)
    console.print(table)
    st = drake.stats
    console.print(
        f"Drake: E = {drake.modulus_pa:.4g} Pa ({drake.mesh_factor:.3f} × the smooth-sphere value"
        f"{', calibrated on the mesh' if p.calibrate and p.hydroelastic_modulus_pa is None else ''}); "
        f"{st.evaluations_per_solve:.2f} contact evaluations and {st.ms_per_solve:.2f} ms per solve"
        + ("" if st.unconverged == 0 else f"; [yellow]{st.unconverged} solve(s) did not converge[/]")
    )
    for path in written:
        console.print(f"wrote {path}")
    if any(not math.isfinite(r.correlation) for r in results):
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add the `sim` sub-app (compare-physics) to the `valve` app."""
    sim_app = typer.Typer(name="sim", help="Simulation tools: compare the contact physics backends.",
                          no_args_is_help=True)  # fmt: skip
    sim_app.command(name="compare-physics")(compare_physics)
    app.add_typer(sim_app, name="sim")
