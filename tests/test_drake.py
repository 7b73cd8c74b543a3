"""The Drake contact backend (drivers/sim/drake_contact.py) against the spring model of eqs. 1–13.

Tests that build a Drake scene skip when pydrake is not installed (the `drake` extra); the parameter
handling, the comparison metrics and the missing-extra message run everywhere.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import re
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

import runner.lab.session as session
from drivers.sim import drake_contact as dc
from drivers.sim.drake_contact import (
    DEFAULT_PARAMS_PATH,
    INSTALL_HINT,
    DrakeContact,
    DrakeContactParams,
    compare_loci,
    make_contact_model,
)
from drivers.sim.valve import gripper_torque
from drivers.sim.world import ContactParams, SpringContact
from protocols.schema import load_protocol
from runner.cli import sim as cli_physics

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = ROOT / "protocols" / "paper-table1.toml"
K, R_G, R_V = 625.0, 0.02, 0.02  # paper-table1.toml: k·r_G·r_V = 0.25 N·m/rad
KRR = K * R_G * R_V
ZERO = np.zeros(3)


def _spring(k: float = K, r_g: float = R_G, r_v: float = R_V) -> SpringContact:
    return SpringContact(ContactParams(k, r_g, r_v))


def _app() -> typer.Typer:
    app = typer.Typer()

    @app.callback()
    def _root() -> None:
        """valve"""

    cli_physics.register(app)
    return app


@pytest.fixture
def no_pydrake(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make every `import pydrake…` fail, as on a machine without the extra."""
    for name in [m for m in sys.modules if m == "pydrake" or m.startswith("pydrake.")]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, "pydrake", None)


@pytest.fixture(scope="module")
def drake() -> DrakeContact:
    pytest.importorskip("pydrake")
    return DrakeContact(DrakeContactParams.from_sim(K, R_G, R_V))


# Without Drake ------------------------------------------------------------------------------------


def test_without_pydrake_building_the_backend_says_how_to_install_it(no_pydrake: None) -> None:
    sim = load_protocol(TABLE1).sim
    hint = re.escape("pip install -e '.[drake]'")
    with pytest.raises(ImportError, match=hint):
        DrakeContact(DrakeContactParams.from_sim(K, R_G, R_V))
    with pytest.raises(ImportError, match=hint):
        make_contact_model("drake", sim)
    with pytest.raises(ImportError, match=hint):
        dc.require_pydrake()
    assert isinstance(make_contact_model("spring", sim), SpringContact)  # the default needs nothing


def test_without_pydrake_compare_physics_fails_with_the_install_command(no_pydrake: None, tmp_path: Path) -> None:
    result = CliRunner().invoke(_app(), ["sim", "compare-physics", "--out", str(tmp_path / "c"), "--samples", "8"])
    assert result.exit_code == 2
    assert INSTALL_HINT in result.output
    assert not (tmp_path / "c").exists()


def test_the_default_file_holds_exactly_the_dataclass_defaults() -> None:
    """A wheel install has no data/: the defaults must then be the same scene."""
    file_values = tomllib.loads(DEFAULT_PARAMS_PATH.read_text(encoding="utf-8"))
    defaults = {f.name: f.default for f in dataclasses.fields(DrakeContactParams) if f.name in dc.drake_keys()}
    assert file_values == {k: v for k, v in defaults.items() if v is not None}
    p = DrakeContactParams.from_sim(K, R_G, R_V)
    assert (p.k_n_per_m, p.r_g_m, p.r_v_m) == (K, R_G, R_V)


def test_explicit_keys_win_over_the_file_and_bad_values_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "p.toml"
    path.write_text("knob_radius_m = 0.01\naxial_preload_m = 0.004\n", encoding="utf-8")
    p = DrakeContactParams.from_sim(K, R_G, R_V, path=path, axial_preload_m=0.003)
    assert (p.knob_radius_m, p.axial_preload_m) == (0.01, 0.003)
    path.write_text("knob_radius = 0.01\n", encoding="utf-8")
    with pytest.raises(ValueError, match=r"unknown drake contact key.*knob_radius"):
        DrakeContactParams.from_sim(K, R_G, R_V, path=path)
    with pytest.raises(ValueError, match=r"knob_radius_m .* below r_v_m"):
        DrakeContactParams.from_sim(K, R_G, R_V, knob_radius_m=0.02)  # the two knobs would touch
    with pytest.raises(ValueError, match="axial_preload_m"):
        DrakeContactParams.from_sim(K, R_G, R_V, axial_preload_m=0.011)  # no sphere left to sandwich
    with pytest.raises(ValueError, match="cannot read"):
        DrakeContactParams.from_sim(K, R_G, R_V, path=tmp_path / "missing.toml")


def test_the_smooth_sphere_modulus_gives_the_axial_stiffness_k_rg_over_rv() -> None:
    """4π·E·d·(1 − d/R) = k·r_G/r_V: the slope at δ → 0 of the pad pair's net force F(d + δ) − F(d − δ),
    with F(d) = 2πE·(d²/2 − d³/3R) the force of a sphere (pressure E·(1 − r/R)) on a plane at depth d."""
    p = DrakeContactParams.from_sim(K, 0.025, R_V)
    e, d, r = p.sphere_modulus_pa(), p.axial_preload_m, p.knob_radius_m

    def sphere_force(depth: float) -> float:
        return 2.0 * math.pi * e * (depth**2 / 2 - depth**3 / (3 * r))

    delta = 1e-7
    slope = (sphere_force(d + delta) - sphere_force(d - delta)) / delta
    assert slope == pytest.approx(K * 0.025 / R_V, rel=1e-6)


def test_compare_loci_metrics_on_known_models() -> None:
    """Spring against itself is a perfect fit; against a spring of 0.8 k the fit says 0.8·k·r_G·r_V."""
    (same,) = compare_loci(_spring(), _spring(), [3.0], krr_reference=KRR, samples=24)
    assert same.correlation == pytest.approx(1.0, abs=1e-12)
    assert same.relative_rms == pytest.approx(0.0, abs=1e-12)
    assert same.krr_fitted == pytest.approx(KRR)
    (soft,) = compare_loci(_spring(), _spring(0.8 * K), [5.0], krr_reference=KRR, samples=24, direction_deg=30)
    assert soft.krr_fitted == pytest.approx(0.8 * KRR, rel=1e-9)
    assert soft.relative_rms == pytest.approx(0.2, rel=1e-9)
    assert soft.correlation == pytest.approx(1.0, abs=1e-12)
    assert soft.n == pytest.approx((math.tan(math.radians(5)) * math.cos(math.radians(30)),
                                    math.tan(math.radians(5)) * math.sin(math.radians(30))))  # fmt: skip


def test_make_contact_model_spring_is_eq13_and_unknown_kinds_are_refused() -> None:
    sim = load_protocol(TABLE1).sim
    model = make_contact_model("spring", sim)
    _, tau = model.wrench_on_valve(0.7, 0.03, -0.02, ZERO)
    assert tau == pytest.approx(gripper_torque(0.7, 0.03, -0.02, k=K, r_g=R_G, r_v=R_V))
    with pytest.raises(ValueError, match=r"unknown physics 'mujoco'.*spring, drake"):
        make_contact_model("mujoco", sim)


# With Drake --------------------------------------------------------------------------------------


def test_zero_misalignment_gives_zero_wrench(drake: DrakeContact) -> None:
    for theta in (0.0, 0.3, 1.9, -2.5):
        force, tau = drake.wrench_on_valve(theta, 0.0, 0.0, ZERO)
        assert np.max(np.abs(tau)) < 1e-9 * KRR  # the 3° torque is ~0.1·KRR
        assert np.max(np.abs(force)) < 1e-9


def test_the_valve_is_free_tau_z_vanishes_at_rest_and_restores_off_it(drake: DrakeContact) -> None:
    n1, n2 = 0.06, -0.05
    for theta in np.linspace(0.0, 2 * math.pi, 13):
        eq = drake.equilibrium(float(theta), n1, n2)
        assert eq.converged
        assert abs(eq.torque_nm[2]) <= max(1e-6, 1e-4 * math.hypot(*eq.torque_nm[:2]))
    # Held 0.01 rad ahead of rest, the side pads push the valve back (about −0.29 N·m/rad here).
    tz_ahead = drake.wrench_at_angle(eq.alpha_rad + 0.01, float(theta), n1, n2)[1][2]
    tz_behind = drake.wrench_at_angle(eq.alpha_rad - 0.01, float(theta), n1, n2)[1][2]
    assert tz_ahead < -1e-3 < 1e-3 < tz_behind


@pytest.mark.parametrize("tilt", [3.0, 5.0])
def test_torque_locus_has_the_spring_models_shape_and_size(drake: DrakeContact, tilt: float) -> None:
    (r,) = compare_loci(_spring(), drake, [tilt], krr_reference=KRR, samples=36, direction_deg=20.0)
    assert r.correlation >= 0.99
    assert r.relative_rms < 0.03
    assert r.krr_fitted == pytest.approx(KRR, rel=0.03)


def test_torque_agrees_with_eq13_in_sign_and_direction_over_random_states(drake: DrakeContact) -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        theta, tilt, phi = rng.uniform(-math.pi, math.pi), math.radians(rng.uniform(0.5, 5.0)), rng.uniform(0, 6.3)
        n1, n2 = math.tan(tilt) * math.cos(phi), math.tan(tilt) * math.sin(phi)
        spring = gripper_torque(theta, n1, n2, k=K, r_g=R_G, r_v=R_V)[:2]
        tau = drake.wrench_on_valve(theta, n1, n2, ZERO)[1][:2]
        peak = 2 * KRR * math.hypot(n1, n2)  # the locus' diameter (docs/model.md)
        assert np.linalg.norm(tau - spring) < 0.02 * peak
        if np.linalg.norm(spring) > 0.1 * peak:
            assert np.dot(tau, spring) > 0.95 * np.linalg.norm(tau) * np.linalg.norm(spring)


def test_calibration_sets_the_axial_stiffness_and_forces_scale_with_the_modulus(drake: DrakeContact) -> None:
    assert drake.measure_axial_stiffness() == pytest.approx(K * R_G / R_V, rel=1e-6)
    smooth = DrakeContact(DrakeContactParams.from_sim(K, R_G, R_V, calibrate=False))
    assert smooth.modulus_pa == pytest.approx(smooth.sphere_modulus_pa)
    for theta, n1, n2 in ((0.4, 0.05, -0.02), (2.0, -0.03, 0.06)):
        a = drake.wrench_on_valve(theta, n1, n2, ZERO)[1]
        b = smooth.wrench_on_valve(theta, n1, n2, ZERO)[1]
        assert b[:2] * drake.mesh_factor == pytest.approx(a[:2], rel=1e-3)  # pressure = E × extent
    assert drake.mesh_factor > 1.0  # a meshed sphere is an inscribed polyhedron: softer than the sphere


@pytest.mark.parametrize(("r_g", "r_v"), [(0.025, 0.02), (0.02, 0.025)])
def test_unequal_radii_keep_k_rg_rv(r_g: float, r_v: float) -> None:
    """The pads act at the knob (r_V), not at r_G: k_ax = k·r_G/r_V restores the spring's slope."""
    pytest.importorskip("pydrake")
    model = DrakeContact(DrakeContactParams.from_sim(K, r_g, r_v))
    (r,) = compare_loci(_spring(K, r_g, r_v), model, [3.0], krr_reference=K * r_g * r_v, samples=24)
    assert r.correlation >= 0.99
    assert r.krr_fitted == pytest.approx(K * r_g * r_v, rel=0.02)  # k_ax = k would be 20–25 % off


def test_an_off_centre_grip_pushes_the_valve_but_leaves_the_torque(drake: DrakeContact) -> None:
    theta, n1 = 0.4, 0.0524
    _, tau0 = drake.wrench_on_valve(theta, n1, 0.0, ZERO)
    force, tau = drake.wrench_on_valve(theta, n1, 0.0, np.array([0.0, 0.0, 5e-4]))
    assert force[2] == pytest.approx(2 * K * 5e-4, rel=0.02)  # f⁺ + f⁻ = 2k·p_G along the axis (eqs. 11–12)
    assert np.linalg.norm(tau - tau0) < 0.01 * np.linalg.norm(tau0)  # eq. 13 does not depend on p_G


def test_closed_loop_with_drake_tracks_the_spring_model(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Table I case 1 for 6 s of correction: the Drake world's ‖n‖ follows the spring world's."""
    pytest.importorskip("pydrake")
    protocol = load_protocol(
        TABLE1, ["controller.duration_s=6", "controller.stop.torque_radius_nm=0", "controller.stop.hold_s=1"]
    )
    trial = protocol.trials()[0]
    spring = session.run_sim_trial(protocol, trial, str(tmp_path / "spring"))
    build_sim = session.build_sim
    models: list[DrakeContact] = []

    def with_drake(*args, **kwargs):
        devices = build_sim(*args, **kwargs)
        devices.world.model = make_contact_model("drake", protocol.sim)
        models.append(devices.world.model)
        return devices

    monkeypatch.setattr(session, "build_sim", with_drake)
    result = session.run_sim_trial(protocol, trial, str(tmp_path / "drake"))
    assert result.status == spring.status == "finished", result.reason
    assert len(models) == 1 and models[0].stats.calls > 600 and models[0].stats.unconverged == 0
    n0 = math.hypot(trial.case.n1_0, trial.case.n2_0)
    assert result.final_n < 0.6 * n0  # it corrects …
    assert result.final_n == pytest.approx(spring.final_n, rel=0.02)  # … as fast as the spring model


def test_compare_physics_writes_the_table_and_the_figure(tmp_path: Path) -> None:
    pytest.importorskip("pydrake")
    out = tmp_path / "cmp"
    result = CliRunner().invoke(_app(), ["sim", "compare-physics", "--out", str(out), "--tilts", "3,10",
                                         "--samples", "24"])  # fmt: skip
    assert result.exit_code == 0, result.output
    with open(out / "compare-physics.csv", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert [float(r["tilt_deg"]) for r in rows] == [3.0, 10.0]
    assert float(rows[0]["correlation"]) >= 0.99
    assert float(rows[0]["krr_fitted_nm_per_rad"]) == pytest.approx(KRR, rel=0.03)
    with open(out / "loci.csv", encoding="utf-8") as f:
        assert sum(1 for _ in f) == 1 + 2 * 24
    assert (out / "loci.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "compare-physics.md").read_text(encoding="utf-8").count("\n") == 4
