"""valve sweep: the spec's checks, the designs, the batch engine against the per-trial dry run, the files,
resume after a kill, and the rows against `valve analyze` of the same condition's log."""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from runner.cli import app
from runner.studies.sweep import design, engine, figures, results
from runner.studies.sweep.run import run_sweep
from runner.studies.sweep.spec import SpecError, load_spec

ROOT = Path(__file__).resolve().parents[1]
HARDWARE = ROOT / "protocols" / "paper-hardware.toml"
RUNNER = CliRunner()


def _protocol(tmp_path: Path, extra: str = "") -> Path:
    """The hardware protocol with a short correction, a rate-limited ceiling and (optionally) more."""
    text = HARDWARE.read_text(encoding="utf-8").replace("duration_s = 47.0", "duration_s = 6.0")
    text = text.replace('admittance = "constant"', 'admittance = "constant"\nbeta_max = 2.5')
    path = tmp_path / "short.toml"
    path.write_text(text + extra, encoding="utf-8")
    return path


def _spec(tmp_path: Path, body: str, *, name: str = "t", protocol: Path | None = None) -> Path:
    proto = protocol or _protocol(tmp_path)
    path = tmp_path / f"{name}.toml"
    path.write_text(f'name = "{name}"\nprotocol = "{proto.name}"\n{body}', encoding="utf-8")
    return path


# The spec's checks ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        ('design = "grid"\ncolour = 1\n[axes]\ntilt_x0_deg = [0.0]', "colour: unknown key"),
        ('[axes]\ntilt_z0_deg = [1.0]', "axes.tilt_z0_deg: unknown axis (did you mean 'tilt_y0_deg'?)"),
        ('[axes]\n"controller.betta" = [0.1]', "has no key 'controller.betta' (did you mean 'controller.beta'?)"),
        ('[axes]\n"controller.beta" = []', 'axes."controller.beta" = []: is empty'),
        ('[axes]\ntilt_x0_deg = { start = 0.0, stop = 1.0, num = 0 }', "num must be an integer >= 1"),
        ('[axes]\n"controller.beta" = [0.1, -0.5]', 'axes."controller.beta" = -0.5: must be > 0'),
        ('[axes]\n"controller.rate_hz" = [100, 2000]', 'axes."controller.rate_hz" = 2000: must be in [1, 1000]'),
        ('[axes]\nvalve_position = ["A", "Z"]', 'axes.valve_position = "Z": not a valve position of the protocol'),
        ('[axes]\ntilt_y0_deg = [10.0, 50.0]', "axes.tilt_y0_deg = 50.0: must be in [-45, 45] (degrees)"),
        ('[axes]\n"controller.beta" = { min = 0.1, max = 0.3 }', "{ min, max } is for sobol / lhs / random"),
        ('design = "sobol"\nsamples = 8\n[axes]\ntilt_x0_deg = { start = 0.0, stop = 1.0, num = 3 }', "a grid axis"),
        ('design = "lhs"\n[axes]\ntilt_x0_deg = { min = 0.0, max = 1.0 }', "samples = 0: design 'lhs' needs samples"),
        ('design = "random"\nsamples = 4\n[axes]\n"sim.k_n_per_m" = { min = 0.0, max = 10.0, log = true }',
         "a log-uniform axis needs min > 0"),
        ('[axes]\n"controller.admittance" = ["constant", "adaptive"]', '= "adaptive": must be one of'),
        ('[axes]\n"controller.beta" = [0.1, 3.0]\n"controller.admittance" = ["rate-limited"]',
         "condition 1 (controller.beta = 3.0, controller.admittance = 'rate-limited'): the protocol refuses it"),
        ('[axes]\n"sim.sensor_rate_hz" = [0.0, 500.0]',
         "condition 1 (sim.sensor_rate_hz = 500.0): sim.sensor_rate_hz = 500: the batch engine draws one"),
    ],
)
def test_bad_specs_are_refused_naming_the_file_the_axis_and_the_value(tmp_path, body, expected) -> None:
    path = _spec(tmp_path, body)
    out = tmp_path / "out"
    result = RUNNER.invoke(app, ["sweep", str(path), "--out", str(out)])
    assert result.exit_code == 2, result.output
    text = " ".join(result.output.split())
    assert str(path) in text and expected in text, text
    assert "Traceback" not in result.output
    assert not out.exists()  # nothing written


def test_a_spec_or_its_protocol_not_in_utf8_is_refused_by_name(tmp_path) -> None:
    spec = tmp_path / "s.toml"
    spec.write_bytes('name = "s"\ndescription = "carte ré"\n'.encode("latin-1"))
    result = RUNNER.invoke(app, ["sweep", str(spec), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    assert f"{spec}: not UTF-8 text" in " ".join(result.output.split())
    (tmp_path / "p.toml").write_bytes('name = "ré"\n'.encode("latin-1"))
    spec.write_text('name = "s"\nprotocol = "p.toml"\n[axes]\ntilt_x0_deg = [0.0]\n', encoding="utf-8")
    with pytest.raises(SpecError, match=r's\.toml: protocol = "p.toml": cannot read .*p\.toml: .utf-8. codec'):
        load_spec(spec)
    assert not (tmp_path / "out").exists()


def test_a_spec_names_its_protocol_beside_it_or_shipped_never_from_the_working_directory(tmp_path, monkeypatch) -> None:
    (tmp_path / "specs").mkdir()
    spec = tmp_path / "specs" / "s.toml"
    spec.write_text('name = "s"\nprotocol = "paper-table1.toml"\n[axes]\n"controller.beta" = [0.3]\n', encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper-table1.toml").write_text("not = [a protocol", encoding="utf-8")  # a decoy where valve runs
    assert Path(load_spec(spec).protocol_source).resolve() == (ROOT / "protocols" / "paper-table1.toml").resolve()
    beside = tmp_path / "specs" / "paper-table1.toml"
    beside.write_text((ROOT / "protocols" / "paper-table1.toml").read_text(encoding="utf-8"), encoding="utf-8")
    assert Path(load_spec(spec).protocol_source) == beside  # a file beside the spec comes first


def test_a_spec_whose_protocol_is_missing_is_refused(tmp_path) -> None:
    path = tmp_path / "s.toml"
    path.write_text('name = "s"\nprotocol = "nowhere.toml"\n[axes]\ntilt_x0_deg = [0.0]\n', encoding="utf-8")
    with pytest.raises(SpecError, match=r"s\.toml: protocol = \"nowhere.toml\": cannot read"):
        load_spec(path)


def test_the_example_spec_is_the_41_by_41_tilt_map() -> None:
    spec = load_spec(ROOT / "protocols" / "sweeps" / "tilt-map.toml")
    values = design.design_values(spec)
    assert len(values) == 1681 == design.count(spec)
    assert values[0] == {"tilt_x0_deg": -20.0, "tilt_y0_deg": -20.0}
    assert values[1] == {"tilt_x0_deg": -20.0, "tilt_y0_deg": -19.0}  # the first axis varies slowest
    assert values[-1] == {"tilt_x0_deg": 20.0, "tilt_y0_deg": 20.0}
    c = design.make_condition(spec, 42, values[42])
    assert c.trial.valve.name == "A" and c.trial.seed == 42
    assert (c.trial.case.tilt_x0_deg, c.trial.case.tilt_y0_deg) == (-19.0, -19.0)


@pytest.mark.parametrize("kind", ["sobol", "lhs", "random"])
def test_sampled_designs_fill_their_ranges_reproducibly(tmp_path, kind) -> None:
    body = (f'design = "{kind}"\nsamples = 64\nseed = 3\n[axes]\n"sim.k_n_per_m" = {{ min = 500.0, max = 4000.0, '
            'log = true }\n"controller.rate_hz" = { min = 50, max = 200 }\nvalve_position = ["A", "C"]\n')
    spec = load_spec(_spec(tmp_path, body))
    a, b = design.design_values(spec), design.design_values(spec)
    assert a == b and len(a) == 64
    k = np.array([v["sim.k_n_per_m"] for v in a])
    assert k.min() >= 500.0 and k.max() <= 4000.0
    assert np.mean(k < math.sqrt(500.0 * 4000.0)) == pytest.approx(0.5, abs=0.15)  # log-uniform: the median
    assert all(isinstance(v["controller.rate_hz"], int) and 50 <= v["controller.rate_hz"] <= 200 for v in a)
    assert {v["valve_position"] for v in a} == {"A", "C"}
    assert design.check_all(spec) == 64


# The batch engine against the per-trial dry run ------------------------------------------------------

AGREEMENT_SPEC = """design = "random"
samples = 24
seed = 11
[axes]
tilt_x0_deg = { min = -20.0, max = 20.0 }
tilt_y0_deg = { min = -20.0, max = 20.0 }
valve_position = ["A", "B", "C"]
"controller.beta" = { min = 0.1, max = 1.5 }
"controller.spin_rate_rad_s" = { min = 0.3, max = 1.0 }
"controller.admittance" = ["constant", "rate-limited"]
"controller.stop.torque_radius_nm" = [0.0, 0.004]
"controller.rate_hz" = [100, 100, 200]
"sim.k_n_per_m" = { min = 600.0, max = 3000.0, log = true }
"sim.torque_noise_nm" = { min = 0.0003, max = 0.003 }
"sim.joint_stiffness_nm_per_rad" = [0.0, 400.0]
"sim.calibration_offsets_deg" = [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.5, 0.0, -0.8, 0.0, 0.6, 0.0]]
"arm.command_mode" = ["position", "velocity"]
"safety.max_correction_deg" = [25.0, 25.0, 6.0]
"""


@pytest.fixture(scope="module")
def agreement(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("agree")
    proto = _protocol(tmp, "")
    text = proto.read_text(encoding="utf-8").replace("[controller.stop]", "[controller.stop]\nhold_s = 1.0")
    proto.write_text(text, encoding="utf-8")
    spec = load_spec(_spec(tmp, AGREEMENT_SPEC, protocol=proto))
    conds = design.conditions(spec)
    items = [(c.protocol, c.trial) for c in conds]
    return conds, engine.run_batch(items, record=True), engine.run_trials(items)


def test_the_batch_engine_reproduces_the_dry_run_condition_by_condition(agreement) -> None:
    """24 random conditions, noise on: the same ticks, the same trajectories to 1e-9 (measured: ~1e-14), the same
    ends. The engines differ only in rounding (numpy's atan2 and hypot, the 6×6 solve's order), and the
    closed loop is stable, so the differences stay at the rounding level instead of growing."""
    conds, batch, trial = agreement
    outcomes = set()
    for c, rb, rt, tb, tt in zip(conds, batch.rows, trial.rows, batch.traces, trial.traces, strict=True):
        assert (rb["outcome"], rb["reason"]) == (rt["outcome"], rt["reason"]), c.values
        outcomes.add(rb["outcome"])
        assert np.array_equal(tb["t_s"], tt["t_s"]), c.values  # the same ticks, from the same start
        for f in engine.TRACE_FIELDS:
            scale = max(1.0, float(np.max(np.abs(tt[f])))) if len(tt[f]) else 1.0
            assert np.max(np.abs(tb[f] - tt[f]), initial=0.0) <= 1e-9 * scale, (f, c.values)
        for k in ("end_n", "end_tilt_deg", "peak_torque_xy_nm", "peak_correction_rate_deg_s"):
            assert rb[k] == pytest.approx(rt[k], rel=1e-9, abs=1e-12, nan_ok=True), (k, c.values)
        ct_b, ct_t = rb["convergence_time_s"], rt["convergence_time_s"]
        assert (math.isnan(ct_b) and math.isnan(ct_t)) or ct_b == ct_t, c.values
    assert {"converged", "not_converged", "tripped"} <= outcomes  # the conditions reach every kind of end


def test_the_compiled_ticks_agree_with_the_numpy_ticks(agreement) -> None:
    """The same 24 conditions through the numpy twins (kernel="numpy"): the same ends and trajectories to
    rounding. (The fixture's batch run took the compiled ticks where numba is installed, as a sweep does.)"""
    pytest.importorskip("numba", reason="the fast extra (numba) is not installed")
    conds, compiled, _ = agreement
    numpy_ticks = engine.run_batch([(c.protocol, c.trial) for c in conds], record=True, kernel="numpy")
    worst = 0.0
    for c, ra, rb, ta, tb in zip(conds, compiled.rows, numpy_ticks.rows, compiled.traces, numpy_ticks.traces,
                                 strict=True):  # fmt: skip
        assert (ra["outcome"], ra["reason"], ra["convergence_time_s"]) == pytest.approx(
            (rb["outcome"], rb["reason"], rb["convergence_time_s"]), nan_ok=True), c.values
        assert np.array_equal(ta["t_s"], tb["t_s"]), c.values
        for f in engine.TRACE_FIELDS:
            scale = max(1.0, float(np.max(np.abs(tb[f])))) if len(tb[f]) else 1.0
            worst = max(worst, np.max(np.abs(ta[f] - tb[f]), initial=0.0) / scale)
        for k in ("end_n", "end_tilt_deg", "peak_torque_xy_nm", "peak_correction_rate_deg_s"):
            assert ra[k] == pytest.approx(rb[k], rel=1e-9, abs=1e-12, nan_ok=True), (k, c.values)
    assert worst <= 1e-9


@pytest.mark.parametrize("sigma_min", [0.005, 0.039, 0.04, 0.0401, 0.2])
def test_the_compiled_solve_is_dls_solve_near_and_far_from_a_singularity(sigma_min) -> None:
    """The kernel's fallback for the lanes that fail the σ₀ test, the damped SVD route, against `kin.dls_solve`
    on matrices whose smallest singular value is below, at and above σ₀ = 0.04 (damped, the boundary, and the
    plain solve it equals where λ = 0)."""
    pytest.importorskip("numba", reason="the fast extra (numba) is not installed")
    from drivers import kinematics as kin
    from runner.studies.sweep.kernel import _dls_svd

    rng = np.random.default_rng(int(sigma_min * 1e4))
    for _ in range(20):
        u, _r = np.linalg.qr(rng.normal(size=(6, 6)))
        v, _r = np.linalg.qr(rng.normal(size=(6, 6)))
        a = np.ascontiguousarray(u @ np.diag([1.5, 1.0, 0.7, 0.4, 0.2, sigma_min]) @ v.T)
        b = rng.normal(size=6)
        x = np.empty(6)
        _dls_svd(a, b, x)
        expected = kin.dls_solve(np.asfortranarray(a), b.copy())
        assert np.allclose(x, expected, rtol=1e-9, atol=1e-12), (sigma_min, x, expected)


def test_a_condition_s_numbers_do_not_depend_on_its_lanes(agreement) -> None:
    """The compiled tick walks the conditions in blocks of 8 lanes (padded to whole blocks): the same 24
    conditions run as 13 and 11 (other blocks, other neighbours, pads) give the same rows and traces, bit for bit."""
    pytest.importorskip("numba", reason="the fast extra (numba) is not installed")
    conds, whole, _ = agreement
    items = [(c.protocol, c.trial) for c in conds]
    parts = [engine.run_batch(items[:13], record=True, kernel="numba"),
             engine.run_batch(items[13:], record=True, kernel="numba")]  # fmt: skip
    rows = [r for p in parts for r in p.rows]
    traces = [t for p in parts for t in p.traces]
    for c, ra, rb, ta, tb in zip(conds, whole.rows, rows, whole.traces, traces, strict=True):
        assert ra == pytest.approx(rb, nan_ok=True), c.values
        for f in engine.TRACE_FIELDS:
            assert np.array_equal(ta[f], tb[f], equal_nan=True), (f, c.values)


def test_the_compiled_moves_are_the_numpy_moves_bit_for_bit(agreement) -> None:
    """kernel.move_loop (each condition's approach and descend on its own) against engine._move_loop (all in
    lockstep): the same joints, commands, last ticks, trip ticks and words, on the 24 conditions and on copies
    made to trip: an arm too slow for its move (a timeout, in the approach and in the descend), a goal past the
    joint limits, and a plan that failed."""
    pytest.importorskip("numba", reason="the fast extra (numba) is not installed")
    import copy

    from drivers import kinematics as kin
    from runner.studies.sweep.kernel import move_loop

    conds, _, _ = agreement
    prm = engine._Params([(c.protocol, c.trial) for c in conds])
    q_pre, q_grasp = engine._plan(prm, engine._Ends(prm.n))
    slow = copy.copy(prm)
    slow.arm_cap = prm.arm_cap.copy()
    q_pre2, q_grasp2 = q_pre.copy(), q_grasp.copy()
    held = [k for k in range(prm.n) if prm.position_mode[k] and k not in (5, 7)]  # the arm goes at its cap
    for i, goal in ((held[0], q_pre2), (held[1], q_grasp2)):  # the approach's, then the descend's timeout
        q_pre2[:, i] = q_grasp2[:, i] = kin.HOME_Q_RAD
        goal[0, i] += 0.01  # a short move, which the slow arm takes 10 s for
        slow.arm_cap[:, i] = 0.001
    q_pre2[1, 5] = 3.0  # joint 2's limit is ±128.9°: the moves' commands head past it
    seen = set()
    for p, qp, qg, failed in ((prm, q_pre, q_grasp, ()), (slow, q_pre2, q_grasp2, (7,))):
        out = []
        for loop in (engine._move_loop, move_loop):
            ends = engine._Ends(p.n)
            for i in failed:
                ends.end(i, "aborted", "planning: unreachable")
            out.append((loop(p, ends, qp.copy(), qg.copy()), ends.status, ends.reason))
        (a, status_a, reason_a), (b, status_b, reason_b) = out
        for x, y in zip(a, b, strict=True):
            assert np.array_equal(x, y)
        assert (status_a, reason_a) == (status_b, reason_b)
        seen |= {r.split(":")[0].split(" at ")[0] for r in reason_b if r}
    assert {"approach", "descend", "commanded joint 2", "planning"} <= seen, seen


def test_the_sensor_s_trips_during_the_moves_are_the_dry_run_s(tmp_path) -> None:
    """The moves' samples are checked for the whole batch at once (`engine._move_samples`): a torque bias past
    the protocol's limit trips on the first sample, a loud sensor at some sample of the approach or descent,
    a quiet one never; the ends and their words are the per-trial dry run's."""
    body = ('[axes]\n"sim.torque_noise_nm" = [0.0006, 0.45]\n'
            '"sim.torque_bias_nm" = [[0.0, 0.0, 0.0], [0.0, 0.0, 1.7]]\ntilt_y0_deg = [-10.0, 5.0]\n')  # fmt: skip
    conds = design.conditions(load_spec(_spec(tmp_path, body)))
    items = [(c.protocol, c.trial) for c in conds]
    batch, trial = engine.run_batch(items), engine.run_trials(items)
    for c, rb, rt in zip(conds, batch.rows, trial.rows, strict=True):
        assert (rb["outcome"], rb["reason"]) == (rt["outcome"], rt["reason"]), c.values
    tripped = [(c.values, rb["reason"]) for c, rb in zip(conds, batch.rows, strict=True) if rb["outcome"] == "tripped"]
    # all but the two quiet, unbiased ones, each before its correction began, the loud ones at different samples
    assert [v for v, _ in tripped] == [c.values for c in conds if c.values["sim.torque_noise_nm"] > 0.1
                                       or c.values["sim.torque_bias_nm"][2] > 0.0]  # fmt: skip
    assert all(rb["correction_s"] == 0.0 for rb in batch.rows if rb["outcome"] == "tripped")
    assert all("saturation" in r or "exceeds max_torque_nm" in r for _, r in tripped), tripped
    assert len({r for v, r in tripped if v["sim.torque_noise_nm"] > 0.1}) == 4, tripped


def test_the_lanes_sin_and_cos_are_libm_s_to_an_ulp() -> None:
    """The lanes' sin and cos (fdlibm's kernels after a Cody–Waite reduction by π/2) against numpy's, over the
    angles a joint reaches in a sweep and far beyond (|x| ≤ 1000 rad, 160 turns): within 1 ulp of the larger
    result, or within 1e-26 where the result is a zero's rounding (near kπ/2: the reduction keeps π/2 to 99 bits,
    without fdlibm's last tail); NaN for NaN and ±inf."""
    pytest.importorskip("numba", reason="the fast extra (numba) is not installed")
    from numba import njit

    from runner.studies.sweep import kernel

    @njit(error_model="numpy")
    def sincos(x, s, c):
        for i in range(x.shape[0]):
            s[i], c[i] = kernel._sincos(x[i])

    rng = np.random.default_rng(7)
    edges = [0.0, -0.0, 1e-300, np.nextafter(np.pi / 4, 0.0)]
    x = np.concatenate([rng.uniform(-8.0, 8.0, 100_000), rng.uniform(-1e3, 1e3, 50_000),
                        np.arange(-64, 65) * (np.pi / 4), edges])  # fmt: skip
    s, c = np.empty_like(x), np.empty_like(x)
    sincos(x, s, c)
    for got, want in ((s, np.sin(x)), (c, np.cos(x))):
        ulp = np.spacing(np.maximum(np.abs(got), np.abs(want)))
        assert np.all(np.abs(got - want) <= np.maximum(ulp, 1e-26)), float(np.max(np.abs(got - want) / ulp))
    bad = np.array([np.nan, np.inf, -np.inf])
    s, c = np.empty(3), np.empty(3)
    sincos(bad, s, c)
    assert np.isnan(s).all() and np.isnan(c).all()


def test_the_lanes_solve_is_dls_solve_where_it_takes_the_plain_route() -> None:
    """eq. 20's solve for 8 lanes at once (aᵀa by Cholesky) against `kin.dls_solve`: its test of σ_min(a) > σ₀
    as `kin._well_conditioned_batch` decides it, and the same x where it holds, on matrices with σ_min from
    0.005 to 0.5 (the lanes that fail go to `_dls_svd`, tested above)."""
    pytest.importorskip("numba", reason="the fast extra (numba) is not installed")
    from numba import njit

    from drivers import kinematics as kin
    from runner.studies.sweep import kernel

    @njit(error_model="numpy")
    def solve(buf):
        kernel._solve_lanes(buf)

    rng = np.random.default_rng(11)
    w = kernel.W
    lanes = ([0.005, 0.02, 0.039, 0.0399, 0.0401, 0.041, 0.2, 0.5], [0.3, 0.045, 0.03, 0.1, 0.04, 0.06, 0.01, 1.0])
    for sigmas in lanes:
        buf = np.full(kernel.ROWS * w, np.nan)
        mats, rhs = [], []
        for lane, sigma_min in enumerate(sigmas):
            u, _r = np.linalg.qr(rng.normal(size=(6, 6)))
            v, _r = np.linalg.qr(rng.normal(size=(6, 6)))
            a = u @ np.diag([1.5, 1.0, 0.7, 0.4, 0.2, sigma_min]) @ v.T
            b = rng.normal(size=6)
            buf[(kernel.A + np.arange(36)) * w + lane] = a.ravel()
            buf[(kernel.B + np.arange(6)) * w + lane] = b
            mats.append(a)
            rhs.append(b)
        solve(buf)
        for lane, (a, b, sigma_min) in enumerate(zip(mats, rhs, sigmas, strict=True)):
            ok = buf[kernel.OK * w + lane] == 1.0
            expected_ok = bool(kin._well_conditioned_batch(a[:, :, None].copy())[0])
            assert ok == expected_ok == (sigma_min > kin._DLS_SIGMA_MIN), (sigma_min, ok, expected_ok)
            if ok:
                x = buf[(kernel.X + np.arange(6)) * w + lane]
                expected = kin.dls_solve(np.asfortranarray(a), b.copy())
                assert np.allclose(x, expected, rtol=1e-9, atol=1e-12), (sigma_min, x, expected)


def test_a_command_the_scalar_checks_let_through_finishes_its_tick_as_in_the_kernel(tmp_path, monkeypatch) -> None:
    """The compiled tick sends a command its cheap tests flag to the scalar checks; when those let it through,
    the tick finishes from Python. Flag every command (a 0.001° correction limit) and let all through: the
    trajectories are those of a run whose commands are never flagged, bit for bit."""
    pytest.importorskip("numba", reason="the fast extra (numba) is not installed")
    body = '[axes]\ntilt_y0_deg = [-6.0, 3.0]\n"controller.admittance" = ["constant", "rate-limited"]\n'
    spec = load_spec(_spec(tmp_path, body))
    items = [(c.protocol, c.trial) for c in design.conditions(spec)]
    plain = engine.run_batch(items, record=True, kernel="numba")
    calls = []
    monkeypatch.setattr(engine, "_command_checks", lambda *a: calls.append(a[0]) or ("", ""))
    flagged = [(dataclasses.replace(p, safety=dataclasses.replace(p.safety, max_correction_deg=0.001)), t)
               for p, t in items]  # fmt: skip
    cleared = engine.run_batch(flagged, record=True, kernel="numba")
    assert len(calls) > 100 * len(items)  # every correction tick but each first went through Python
    for ra, rb, ta, tb in zip(plain.rows, cleared.rows, plain.traces, cleared.traces, strict=True):
        assert ra["outcome"] == rb["outcome"] != "tripped"
        for f in engine.TRACE_FIELDS:
            assert np.array_equal(ta[f], tb[f]), f


def test_the_sweep_row_is_what_valve_analyze_says_of_the_condition_s_log(tmp_path) -> None:
    from analysis import load_log
    from analysis.metrics import analyze_trial
    from runner.lab.session import run_sim_trial

    proto = _protocol(tmp_path)
    text = proto.read_text(encoding="utf-8").replace("duration_s = 6.0", "duration_s = 30.0").replace(
        "beta = 0.18", "beta = 0.9")
    proto.write_text(text, encoding="utf-8")
    body = '[axes]\ntilt_y0_deg = [-12.0, 4.0]\n"controller.beta" = [0.3, 0.9]\n'
    spec = load_spec(_spec(tmp_path, body, protocol=proto))
    conds = design.conditions(spec)
    rows = engine.run_batch([(c.protocol, c.trial) for c in conds]).rows
    converged = 0
    for c, row in zip(conds, rows, strict=True):
        result = run_sim_trial(c.protocol, c.trial, str(tmp_path / "logs"))
        analysed = analyze_trial(load_log(Path(result.path))).row
        assert analysed["converged"] == (row["outcome"] == "converged"), c.values
        converged += analysed["converged"]
        assert row["convergence_time_s"] == pytest.approx(analysed["convergence_time_s"], abs=1e-9, nan_ok=True)
        assert row["end_n"] == pytest.approx(analysed["end_n"], rel=1e-9)
    assert 0 < converged < len(conds)


# Files, resume, interruption ---------------------------------------------------------------------------

SMALL_SPEC = '''batch_size = 2
[axes]
tilt_x0_deg = [-8.0, 8.0]
tilt_y0_deg = [-12.0, 0.0, 12.0]
"controller.beta" = [0.18, 0.9]
'''


def _table(directory: Path):
    return pq.read_table(directory / results.RESULTS_FILE).to_pandas()


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("small")
    spec_path = _spec(tmp, SMALL_SPEC, name="small")
    out = tmp / "whole"
    outcome = run_sweep(load_spec(spec_path), out, workers=1)
    return spec_path, out, outcome


def test_a_sweep_writes_its_results_parts_summary_and_figures(small) -> None:
    _, out, outcome = small
    df = _table(out)
    assert list(df.columns[:4]) == ["condition", "tilt_x0_deg", "tilt_y0_deg", "controller.beta"]
    assert list(df.columns[4:11]) == ["outcome", "reason", "convergence_time_s", "end_n", "end_tilt_deg",
                                      "peak_torque_xy_nm", "peak_correction_rate_deg_s"]  # fmt: skip
    assert df["condition"].tolist() == list(range(12))
    assert set(df["outcome"]) <= set(engine.OUTCOMES)
    assert (df.loc[df["outcome"] == "converged", "reason"] == "").all()
    assert df.loc[df["outcome"] != "converged", "convergence_time_s"].isna().all()
    assert sorted(p.name for p in (out / "parts").iterdir()) == [f"part-{i:05d}.parquet" for i in range(6)]
    meta = results.read_sweep_json(out)
    assert meta["status"] == "finished" and meta["conditions"] == 12 and meta["engine"] == "batch"
    assert sum(meta["counts"].values()) == 12 and meta["spec_sha256"] == load_spec(small[0]).sha256()
    assert {p.name for p in outcome.figures} >= {"convergence-time-map.png", "outcome-map.png",
                                                 "axis-controller-beta.png"}  # fmt: skip
    assert "## Figures" in (out / "summary.md").read_text(encoding="utf-8")


def test_figures_drawn_side_by_side_are_the_ones_drawn_one_after_the_other(small, tmp_path) -> None:
    from matplotlib.image import imread

    spec_path, out, outcome = small  # its figures were drawn in this process (workers=1)
    made = figures.figures(_table(out), load_spec(spec_path), tmp_path / "figures", jobs=2)
    assert [p.name for p in made] == [p.name for p in outcome.figures]
    for here, there in zip(outcome.figures, made, strict=True):
        assert np.array_equal(imread(here), imread(there)), here.name  # pixel for pixel


def test_a_killed_sweep_resumes_to_the_uninterrupted_table(small, tmp_path) -> None:
    spec_path, whole, _ = small
    out = tmp_path / "killed"
    cmd = [sys.executable, "-c", "from runner.cli import main; main()", "sweep", str(spec_path), "--out", str(out),
           "--workers", "1"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 300
        while not (out / "parts").exists() or len(list((out / "parts").glob("part-*.parquet"))) < 2:
            assert proc.poll() is None and time.monotonic() < deadline, "the sweep ended before it could be killed"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    written = len(list((out / "parts").glob("part-*.parquet")))
    assert 2 <= written < 6 and not (out / "results.parquet").exists()
    result = RUNNER.invoke(app, ["sweep", str(spec_path), "--out", str(out), "--resume", "--workers", "1"])
    assert result.exit_code == 0, result.output
    assert f"{6 - written} to run" in result.output
    a, b = _table(whole), _table(out)
    assert b["condition"].tolist() == list(range(12))  # every condition exactly once
    assert a.equals(b)  # row for row


def test_resume_refuses_another_spec_and_a_fresh_run_refuses_a_used_directory(small, tmp_path) -> None:
    spec_path, whole, _ = small
    changed = tmp_path / "changed.toml"
    changed.write_text(spec_path.read_text(encoding="utf-8").replace("0.9]", "1.2]"), encoding="utf-8")
    (tmp_path / spec_path.name).write_text("")  # the protocol beside it
    changed.write_text(changed.read_text(encoding="utf-8").replace('protocol = "short.toml"',
                                                                   f'protocol = "{spec_path.parent / "short.toml"}"'))
    result = RUNNER.invoke(app, ["sweep", str(changed), "--out", str(whole), "--resume"])
    assert result.exit_code == 2 and "holds a sweep of another spec" in result.output
    result = RUNNER.invoke(app, ["sweep", str(spec_path), "--out", str(whole)])
    assert result.exit_code == 2 and "exists and is not empty" in result.output
    result = RUNNER.invoke(app, ["sweep", str(spec_path), "--out", str(whole), "--resume", "--engine", "trial"])
    assert result.exit_code == 2 and "--engine batch" in result.output


def test_the_trial_engine_through_the_cli_agrees_with_the_batch_rows(small, tmp_path) -> None:
    spec_path, whole, _ = small
    out = tmp_path / "trial"
    result = RUNNER.invoke(app, ["sweep", str(spec_path), "--out", str(out), "--engine", "trial", "--keep-logs",
                                 "--workers", "2"])  # fmt: skip
    assert result.exit_code == 0, result.output
    a, b = _table(whole), _table(out)
    assert (a["outcome"] == b["outcome"]).all() and (a["reason"] == b["reason"]).all()
    assert np.allclose(a["end_n"], b["end_n"], rtol=1e-9) and np.allclose(
        a["convergence_time_s"], b["convergence_time_s"], equal_nan=True)
    assert len(list((out / "logs").glob("*.mcap"))) == 12


def test_ctrl_c_keeps_the_finished_batches_and_says_how_to_resume(small, tmp_path) -> None:
    spec_path, whole, _ = small
    out = tmp_path / "interrupted"
    cmd = [sys.executable, "-c", "from runner.cli import main; main()", "sweep", str(spec_path), "--out", str(out),
           "--workers", "2"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 300
    while not (out / "parts").exists() or not list((out / "parts").glob("part-*.parquet")):
        assert proc.poll() is None and time.monotonic() < deadline, "the sweep ended before it could be interrupted"
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    output, _ = proc.communicate(timeout=120)
    assert proc.returncode == 1, output
    assert "--resume" in output and "Traceback" not in output
    assert results.read_sweep_json(out)["status"] == "interrupted"
    result = RUNNER.invoke(app, ["sweep", str(spec_path), "--out", str(out), "--resume", "--workers", "2"])
    assert result.exit_code == 0, result.output
    assert _table(whole).equals(_table(out))


def test_without_the_fast_extra_a_sweep_runs_numpy_ticks_and_says_how_to_install_it(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(engine, "kernel_available", lambda: False)
    spec = _spec(tmp_path, '[axes]\ntilt_y0_deg = [-6.0, 3.0]\n', name="plain")
    result = RUNNER.invoke(app, ["sweep", str(spec), "--out", str(tmp_path / "out"), "--workers", "1"])
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "(engine batch, numpy ticks)" in text and "pip install -e '.[fast]' (numba)" in text, text
    assert results.read_sweep_json(tmp_path / "out")["kernel"] == "numpy"


def test_the_summary_says_when_a_long_axis_shows_only_some_of_its_values(tmp_path) -> None:
    """A 41-value axis is shown by five of its values: the summary says so, and what it shows is those values'
    own share converged (the ends and the middle of a synthetic table where only the middle converges)."""
    body = '[axes]\ntilt_x0_deg = { start = -20.0, stop = 20.0, num = 41 }\ntilt_y0_deg = [0.0, 1.0]\n'
    spec = load_spec(_spec(tmp_path, body))
    xs = np.repeat(np.linspace(-20.0, 20.0, 41), 2)
    conv = np.abs(xs) < 0.5
    df = pd.DataFrame({"tilt_x0_deg": xs, "tilt_y0_deg": np.tile([0.0, 1.0], 41),
                       "outcome": np.where(conv, "converged", "not_converged"),
                       "convergence_time_s": np.where(conv, 12.5, np.nan)})  # fmt: skip
    text = figures.summary_markdown(df, spec, {"counts": {}}, [], tmp_path)
    section = text.split("### tilt_x0_deg")[1].split("###")[0]
    assert "41 values; five of them here" in section
    rows = [ln for ln in section.splitlines() if ln.startswith("| ") and not ln.startswith("| value")]
    assert [r.split("|")[1].strip() for r in rows] == ["-20", "-10", "0", "10", "20"]
    assert [r.split("|")[2].strip() for r in rows] == ["0%", "0%", "100%", "0%", "0%"]
    assert "five of them" not in text.split("### tilt_y0_deg")[1]


def test_a_sweep_worker_runs_a_batch_without_pandas_scipy_signal_or_matplotlib() -> None:
    """A batch's worker needs the engine, the design and the row metrics only: the libraries of the offline
    analysis and the report (pandas, scipy.signal, matplotlib; seconds of import on a slow host) stay out."""
    code = ("import sys\nfrom runner.studies.sweep import design, engine, executor, metrics\n"
            "if engine.kernel_available(): from runner.studies.sweep import kernel\n"
            "heavy = {'matplotlib', 'scipy.signal', 'pandas'} & set(sys.modules)\nassert not heavy, sorted(heavy)")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])
