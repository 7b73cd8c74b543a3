"""Tests for analysis/: the loader, the per-trial metrics, the per-case summary, figures and the CLI.

The logs are written here with mcap's Writer in the record format of protocols/record.py, from a
small closed-loop simulation of the linearised law (ṅ = −β K (w wᵀ) n, w = (cos θ, sin θ),
θ = ω t, K = 2 k r_G r_V), so the tests do not depend on the runner's writer.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import orjson
import pandas as pd
import pytest
import typer
from mcap.writer import CompressionType, Writer
from typer.testing import CliRunner

from analysis import (
    ANALYSIS_TOPICS,
    VARIABLES,
    analyze_paths,
    analyze_trial,
    cases_table,
    causal_lowpass,
    convergence_rule,
    convergence_time,
    find_logs,
    format_range,
    load_log,
    lowpass,
    summarize,
    summary_trials,
    trials_table,
    vdot_zero_crossings,
    write_report,
)
from protocols import record
from protocols.schema import load_protocol
from runner.cli.analysis import register

ROOT = Path(__file__).resolve().parents[1]

# ------------------------------------------------------------------------------------------------
# Fixture generator: synthetic trials in the record format
# ------------------------------------------------------------------------------------------------


@dataclass
class Written:
    """What a synthetic trial wrote: the controller-state rows and per-topic message counts."""

    path: Path
    state: dict[str, np.ndarray]  # controller-state fields, as written
    counts: dict[str, int]
    flushed_ticks: int | None = None  # ticks written before the last explicit flush (truncated logs)


def simulate(
    *,
    n1_0: float,
    n2_0: float,
    duration_s: float = 47.0,
    rate_hz: float = 100.0,
    spin_rate_rad_s: float = 1.0,
    beta: float = 0.18,
    k_eff: float = 1.5,  # K = 2 k r_G r_V, N·m/rad
    noise_nm: float = 0.0,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Euler steps of the linearised law; τ = K (w·n) (−sin θ, cos θ), tilts from n."""
    rng = np.random.default_rng(seed)
    ticks = round(duration_s * rate_hz)
    dt = 1.0 / rate_hz
    n = np.array([n1_0, n2_0], dtype=float)
    out = {k: np.empty(ticks) for k in ("t_s", "theta_rad", "n1", "n2", "tau_x_nm", "tau_y_nm", "V", "V_dot")}
    for i in range(ticks):
        t = i * dt
        th = spin_rate_rad_s * t
        c, s = math.cos(th), math.sin(th)
        wn = c * n[0] + s * n[1]
        tau_x = -k_eff * s * wn + noise_nm * rng.standard_normal()
        tau_y = k_eff * c * wn + noise_nm * rng.standard_normal()
        n_dot = -beta * k_eff * wn * np.array([c, s])
        for key, v in (
            ("t_s", t), ("theta_rad", th), ("n1", n[0]), ("n2", n[1]), ("tau_x_nm", tau_x),
            ("tau_y_nm", tau_y), ("V", 0.5 * float(n @ n)), ("V_dot", float(n @ n_dot)),
        ):  # fmt: skip
            out[key][i] = v
        n = n + dt * n_dot
    out["tilt_x_deg"] = -np.degrees(np.arctan(out["n2"]))
    out["tilt_y_deg"] = np.degrees(np.arctan(out["n1"]))
    return out


def protocol_json(*, rate_hz: float = 100.0, spin: float = 1.0, torque_radius_nm: float | None = None) -> str:
    stop = {} if torque_radius_nm is None else {"torque_radius_nm": torque_radius_nm}
    return orjson.dumps(
        {
            "name": "synthetic",
            "controller": {"rate_hz": rate_hz, "spin_rate_rad_s": spin, "beta": 0.18, "stop": stop},
        }
    ).decode()


def write_trial(
    path: Path,
    *,
    trial_id: str = "p1_y+3",
    valve_position: str = "P1",
    tilt_x0_deg: float = 0.0,
    tilt_y0_deg: float = 3.0,
    case: str = "1",
    duration_s: float = 47.0,
    rate_hz: float = 100.0,
    noise_nm: float = 0.0,
    seed: int = 0,
    torque_radius_nm: float | None = None,
    state: dict[str, np.ndarray] | None = None,
    truncate_at_tick: int | None = None,
    chunk_size: int = 256 * 1024,
    compression: CompressionType = CompressionType.ZSTD,
    extra_topics: bool = True,
    with_trial: bool = True,
    trial_overrides: dict[str, str] | None = None,
) -> Written:
    """Write one trial log. ``truncate_at_tick``: flush there, write on, never finish (a killed writer)."""
    n1_0 = math.tan(math.radians(tilt_y0_deg))
    n2_0 = -math.tan(math.radians(tilt_x0_deg))
    if state is None:
        state = simulate(n1_0=n1_0, n2_0=n2_0, duration_s=duration_s, rate_hz=rate_hz, noise_nm=noise_nm, seed=seed)
    ticks = len(state["t_s"])
    f = path.open("wb")
    w = Writer(f, chunk_size=chunk_size, compression=compression)
    w.start(profile="", library="test_analysis")
    chan = {}
    for name in record.TOPICS if extra_topics else (record.CONTROLLER_STATE, record.EVENTS):
        topic = record.TOPICS[name]
        sid = w.register_schema(topic.schema_name, record.SCHEMA_ENCODING, orjson.dumps(topic.json_schema()))
        chan[name] = w.register_channel(name, record.MESSAGE_ENCODING, sid)
    trial = {
        "trial_id": trial_id, "valve_position": valve_position, "tilt_x0_deg": repr(tilt_x0_deg),
        "tilt_y0_deg": repr(tilt_y0_deg), "n1_0": repr(n1_0), "n2_0": repr(n2_0), "case": case,
        "repetition": "1", "driver": "sim", "seed": str(seed), "rate_hz": repr(rate_hz),
        "software_version": "0.1.0", "log_schema_version": record.LOG_SCHEMA_VERSION,
        "started_utc": "2025-01-01T00:00:00Z",
    }  # fmt: skip
    assert set(trial) == set(record.TRIAL_KEYS)
    trial.update(trial_overrides or {})
    if with_trial:
        w.add_metadata(record.META_TRIAL, trial)
    pj = protocol_json(rate_hz=rate_hz, torque_radius_nm=torque_radius_nm)
    w.add_metadata(record.META_PROTOCOL, {"json": pj, "sha256": hashlib.sha256(pj.encode()).hexdigest()})
    t0_ns = 1_700_000_000_000_000_000
    counts = dict.fromkeys(chan, 0)
    seq = 0

    def put(topic: str, t_s: float, msg: dict) -> None:
        nonlocal seq
        ns = t0_ns + round(t_s * 1e9)
        w.add_message(chan[topic], log_time=ns, data=orjson.dumps(msg), publish_time=ns, sequence=seq)
        seq += 1
        counts[topic] += 1

    put(record.EVENTS, 0.0, {"t_s": 0.0, "kind": record.EVENT_PHASE, "phase": "correct", "text": "start"})
    flushed = None
    for i in range(ticks):
        if truncate_at_tick is not None and i == truncate_at_tick:
            w.flush()
            flushed = dict(counts)
        t = float(state["t_s"][i])
        put(record.CONTROLLER_STATE, t, {
            "t_s": t, "theta_rad": float(state["theta_rad"][i]), "n1": float(state["n1"][i]),
            "n2": float(state["n2"][i]), "tilt_x_deg": float(state["tilt_x_deg"][i]),
            "tilt_y_deg": float(state["tilt_y_deg"][i]), "tau_x_nm": float(state["tau_x_nm"][i]),
            "tau_y_nm": float(state["tau_y_nm"][i]), "V": float(state["V"][i]),
            "V_dot": float(state["V_dot"][i]),
            "beta": 0.18, "omega_base_rad_s": [0.0, 0.0, 1.0],
        })  # fmt: skip
        if extra_topics:
            put(record.FT_WRENCH, t, {
                "t_s": t, "fx_n": 0.1, "fy_n": -0.2, "fz_n": 5.0, "tx_nm": float(state["tau_x_nm"][i]),
                "ty_nm": float(state["tau_y_nm"][i]), "tz_nm": 0.0, "rdt_sequence": i, "ft_sequence": 10 * i,
                "status": 0,
            })  # fmt: skip
            q = [0.1 * j + 1e-4 * i for j in range(7)]
            put(record.JOINT_STATE, t, {"t_s": t, "q_rad": q, "qd_rad_s": [0.01] * 7})
            put(record.JOINT_COMMAND, t, {"t_s": t, "mode": "velocity", "qd_rad_s": [0.01] * 7})
            put(record.LOOP_TIMING, t, {
                "t_s": t, "tick": i, "period_s": 0.01, "compute_s": 0.001, "lateness_s": 0.0,
                "overrun": False,
            })  # fmt: skip
    if truncate_at_tick is not None:
        f.close()  # killed: the open chunk, the outcome and the summary are never written
        return Written(path, state, counts, flushed_ticks=flushed[record.CONTROLLER_STATE])
    t_end = float(state["t_s"][-1]) if ticks else 0.0
    put(record.EVENTS, t_end, {"t_s": t_end, "kind": record.EVENT_PHASE, "phase": "release", "text": ""})
    w.add_metadata(record.META_OUTCOME, {
        "status": "completed", "reason": "duration reached", "ticks": str(ticks), "duration_s": repr(t_end),
        "overruns": "0", "finished_utc": "2025-01-01T00:00:48Z",
    })  # fmt: skip
    w.finish()
    f.close()
    return Written(path, state, counts)


# ------------------------------------------------------------------------------------------------
# Shared fixtures
# ------------------------------------------------------------------------------------------------

STATE_FIELDS = (
    "t_s",
    "theta_rad",
    "n1",
    "n2",
    "tilt_x_deg",
    "tilt_y_deg",
    "tau_x_nm",
    "tau_y_nm",
    "V",
    "V_dot",
)
GRID_POSITIONS = ("A", "B")
GRID_Y0 = (-10.0, 5.0, 15.0)


@pytest.fixture(scope="module")
def full_trial(tmp_path_factory) -> Written:
    """A 47 s, 100 Hz trial with every topic, converging well inside its duration."""
    return write_trial(tmp_path_factory.mktemp("full") / "p1_y+3.mcap", noise_nm=1e-4, seed=3)


@pytest.fixture(scope="module")
def grid(tmp_path_factory) -> tuple[Path, list[Written]]:
    """2 valve positions × 3 θy0, 60 s each (every one converges: 15° stays below 1.3 mN·m from ~42 s), with
    noise: the per-case tables' input."""
    d = tmp_path_factory.mktemp("grid")
    written = []
    for i, pos in enumerate(GRID_POSITIONS):
        for j, y0 in enumerate(GRID_Y0):
            k = 3 * i + j + 1
            written.append(
                write_trial(
                    d / f"{pos}_{y0:+.0f}.mcap", trial_id=f"{pos}/y{y0:+.0f}", valve_position=pos,
                    tilt_y0_deg=y0, case=str(k), duration_s=60.0, noise_nm=3e-4, seed=k, extra_topics=False,
                )
            )  # fmt: skip
    return d, written


def _state_frame(written: Written) -> pd.DataFrame:
    return pd.DataFrame({k: written.state[k] for k in STATE_FIELDS})


# ------------------------------------------------------------------------------------------------
# Loader
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_loader_returns_the_exact_values_written(tmp_path, compression):
    w = write_trial(tmp_path / "t.mcap", duration_s=5.0, noise_nm=1e-3, compression=compression, chunk_size=20_000)
    log = load_log(w.path, topics=None)
    assert not log.truncated and log.truncation_reason == ""
    state = log.topics[record.CONTROLLER_STATE]
    for key in STATE_FIELDS:  # bit-exact: JSON round trip of floats through orjson
        np.testing.assert_array_equal(state[key].to_numpy(dtype=float), w.state[key], err_msg=key)
    assert list(state.columns[:1]) == ["log_time_ns"]
    assert state["log_time_ns"].iloc[1] - state["log_time_ns"].iloc[0] == 10_000_000
    assert list(state.filter(like="omega_base_rad_s").columns) == [f"omega_base_rad_s_{i}" for i in range(3)]
    joints = log.topics[record.JOINT_STATE]
    np.testing.assert_array_equal(joints["q_rad_6"].to_numpy(), [0.1 * 6 + 1e-4 * i for i in range(len(joints))])
    assert log.topics[record.LOOP_TIMING]["tick"].tolist() == list(range(len(joints)))
    assert log.topics[record.LOOP_TIMING]["overrun"].tolist() == [False] * len(joints)
    assert log.topics[record.JOINT_COMMAND]["mode"].tolist() == ["velocity"] * len(joints)
    assert log.topics[record.EVENTS]["phase"].tolist() == ["correct", "release"]
    assert log.message_counts == w.counts
    assert log.trial["trial_id"] == "p1_y+3" and set(log.trial) == set(record.TRIAL_KEYS)
    assert float(log.trial["tilt_y0_deg"]) == 3.0
    assert log.protocol["controller"]["spin_rate_rad_s"] == 1.0
    assert log.protocol_sha256 == hashlib.sha256(protocol_json().encode()).hexdigest()
    assert log.outcome["status"] == "completed"
    assert log.duration_s == pytest.approx(w.state["t_s"][-1], abs=1e-9)
    assert log.rate_hz(record.CONTROLLER_STATE) == pytest.approx(100.0)
    assert math.isnan(log.rate_hz("/no/such/topic"))


def test_loader_decodes_only_the_requested_topics_but_counts_all(full_trial):
    log = load_log(full_trial.path)
    assert set(log.topics) == set(ANALYSIS_TOPICS)
    assert log.message_counts == full_trial.counts  # undecoded topics are still counted
    only = load_log(full_trial.path, topics=[record.JOINT_STATE])
    assert set(only.topics) == {record.JOINT_STATE}
    assert only.frame(record.CONTROLLER_STATE).empty  # not decoded: an empty frame with the schema's columns
    assert "tau_x_nm" in only.frame(record.CONTROLLER_STATE).columns


def test_killed_writer_is_flagged_and_its_complete_chunks_read(tmp_path):
    w = write_trial(tmp_path / "killed.mcap.part", duration_s=20.0, truncate_at_tick=1234, chunk_size=1 << 30)
    log = load_log(w.path)
    assert log.truncated
    assert log.truncation_reason
    assert log.outcome is None and log.trial["trial_id"] == "p1_y+3"  # "trial" is written first
    state = log.topics[record.CONTROLLER_STATE]
    assert len(state) == w.flushed_ticks == 1234  # the flushed chunk, nothing of the open one
    for key in STATE_FIELDS:
        np.testing.assert_array_equal(state[key].to_numpy(dtype=float), w.state[key][:1234])


def test_file_cut_inside_a_chunk_reads_the_chunks_before_it(tmp_path):
    w = write_trial(tmp_path / "cut.mcap", duration_s=20.0, chunk_size=30_000)
    data = w.path.read_bytes()
    cut = tmp_path / "cut2.mcap"
    cut.write_bytes(data[: len(data) // 2])
    log = load_log(cut)
    assert log.truncated and "ends inside" in log.truncation_reason
    state = log.topics[record.CONTROLLER_STATE]
    assert 0 < len(state) < len(w.state["t_s"])
    np.testing.assert_array_equal(state["tau_y_nm"].to_numpy(), w.state["tau_y_nm"][: len(state)])
    # A finished log renamed to .part still says its writer did not finish.
    part = tmp_path / "done.mcap.part"
    part.write_bytes(data)
    assert load_log(part).truncated


def test_find_logs_expands_directories_and_reports_missing_paths(tmp_path):
    (tmp_path / "sub").mkdir()
    for name in ("a.mcap", "sub/b.mcap.part", "notes.txt", "c.mcap.bak"):
        (tmp_path / name).write_bytes(b"x")
    files, skipped = find_logs([tmp_path, tmp_path / "a.mcap", tmp_path / "missing.mcap", tmp_path / "notes.txt"])
    assert [f.name for f in files] == ["a.mcap", "b.mcap.part", "notes.txt"]  # an explicit file is tried
    assert [(s.path.name, s.reason) for s in skipped] == [("missing.mcap", "no such file or directory")]


def test_bad_files_raise_a_log_error_naming_the_file(tmp_path):
    from analysis import LogError

    bad = tmp_path / "bad.mcap"
    bad.write_text("not a log")
    with pytest.raises(LogError, match=r"bad\.mcap: not an MCAP file"):
        load_log(bad)
    no_trial = write_trial(tmp_path / "anon.mcap", duration_s=1.0, with_trial=False).path
    with pytest.raises(LogError, match=r'anon\.mcap: no "trial" metadata'):
        load_log(no_trial)
    assert load_log(no_trial, require_trial=False).trial is None


# ------------------------------------------------------------------------------------------------
# Per-trial metrics
# ------------------------------------------------------------------------------------------------


def test_convergence_time_of_an_exponential_decay_within_one_tick():
    dt, r0, rate, thr = 0.01, 0.05, 0.2, 1.3e-3
    t = np.arange(0, 40, dt)
    r = r0 * np.exp(-rate * t)
    expected = math.log(r0 / thr) / rate  # 18.25 s
    tc = convergence_time(t, r, thr, 0.0)
    assert expected <= tc < expected + dt
    assert convergence_time(t, r, thr, 21.7) == tc  # it then stays below for 40 − 18.25 = 21.75 s
    assert math.isnan(convergence_time(t, r, thr, 21.8))  # the hold would end after the trace
    # A dip shorter than the hold does not count; one at least as long does.
    dipped = r.copy()
    dipped[500:520] = 0.0  # 5.00–5.19 s
    assert convergence_time(t, dipped, thr, 1.0) == tc
    assert convergence_time(t, dipped, thr, 0.19) == pytest.approx(5.0)
    # An excursion above before the hold is complete starts the count again after it.
    spiked = r.copy()
    spiked[2000] = 2 * thr  # at 20 s, 1.75 s after the first crossing
    assert convergence_time(t, spiked, thr, 5.0) == pytest.approx(t[2001])
    assert convergence_time(t, spiked, thr, 1.0) == tc  # the hold was complete before the spike
    assert convergence_time(t, np.zeros_like(t), thr, 0.0) == 0.0  # below from the start
    # Below only in the last ticks: not converged.
    late = np.full_like(t, 2 * thr)
    late[-3:] = 0.0
    assert math.isnan(convergence_time(t, late, thr, 0.5))
    assert convergence_time(t, late, thr, 0.02) == pytest.approx(t[-3])


def test_the_convergence_rule_comes_from_the_protocol_or_half_a_revolution():
    stop = {"controller": {"spin_rate_rad_s": -0.5, "stop": {"torque_radius_nm": 2e-3, "hold_s": 3.9}}}
    rule = convergence_rule(stop)
    assert (rule.threshold_nm, rule.threshold_source, rule.hold_s, rule.hold_source) == (2e-3, "protocol", 3.9,
                                                                                          "protocol")  # fmt: skip
    disabled = {"controller": {"spin_rate_rad_s": -0.5, "stop": {"torque_radius_nm": 0.0, "hold_s": 0.0}}}
    rule = convergence_rule(disabled)
    assert (rule.threshold_nm, rule.threshold_source) == (1.3e-3, "default")
    assert rule.hold_s == pytest.approx(math.pi / 0.5) and rule.hold_source == "half a revolution"
    given = convergence_rule(disabled, threshold_nm=1e-3, hold_s=2.0)
    assert (given.threshold_nm, given.hold_s, given.threshold_source, given.hold_source) == (1e-3, 2.0, "given",
                                                                                             "given")  # fmt: skip
    assert "6.28 s (half a revolution)" in rule.describe() and "0.0013 N·m (default)" in rule.describe()
    with pytest.raises(ValueError, match="threshold"):
        convergence_rule(stop, threshold_nm=-1.0)
    with pytest.raises(ValueError, match="hold"):
        convergence_rule(stop, hold_s=math.nan)
    # A protocol object (the runner's) gives the same rule as its JSON (the log's).
    protocol = load_protocol(ROOT / "protocols" / "paper-table1.toml")
    assert convergence_rule(protocol) == convergence_rule(json.loads(protocol.to_json()))


def test_a_trace_that_never_converges_gives_nan_and_says_so(tmp_path):
    t = np.arange(0, 10, 0.01)
    assert math.isnan(convergence_time(t, np.full_like(t, 2e-3), 1.3e-3, 0.0))
    # A trial too short to converge: NaN, converged False, and a note naming the threshold.
    w = write_trial(tmp_path / "short.mcap", tilt_y0_deg=10.0, duration_s=6.0, extra_topics=False)
    res = analyze_trial(load_log(w.path))
    assert res.row["converged"] is False and math.isnan(res.row["convergence_time_s"])
    assert "below 0.0013 N·m for at most" in res.row["notes"]  # |τ| dips to 0 twice a turn: never for the hold
    summary = summarize([res])
    assert summary.not_converged == ["p1_y+3"] and summary.n_converged == 0
    # Below the threshold only in the last ticks (the "last 0.23 s"): not converged, and said so.
    state = simulate(n1_0=0.05, n2_0=0.0, duration_s=10.0)
    state["tau_x_nm"][:] = 2e-3  # above the threshold throughout ...
    state["tau_y_nm"][:] = 0.0
    state["tau_x_nm"][-3:] = 0.0  # ... but for the last three ticks
    log = load_log(write_trial(tmp_path / "late.mcap", state=state, extra_topics=False).path)
    late = analyze_trial(log, filter_hz=0).row  # the raw radius: the filter would smooth the dip away
    assert not late["converged"] and math.isnan(late["convergence_time_s"])
    assert late["held_s"] == pytest.approx(0.02) and "for at most 0.02 s, less than the hold" in late["notes"]
    assert late["hold_s"] == pytest.approx(math.pi) and late["hold_source"] == "half a revolution"  # spin 1 rad/s
    short_hold = analyze_trial(log, hold_s=0.015, filter_hz=0).row  # a hold that short: converged there
    assert short_hold["converged"] and short_hold["convergence_time_s"] == pytest.approx(state["t_s"][-3])


def test_the_filtered_radius_converges_where_sensor_noise_hides_it(tmp_path):
    """Mini40-like noise (σ 0.6 mN·m per axis) keeps crossing 1.3 mN·m: the raw radius never stays
    below, the 2 Hz low-passed radius does, soon after the noise-free trace would."""
    state = simulate(n1_0=0.05, n2_0=0.0, duration_s=47.0, noise_nm=6e-4, seed=11)
    log = load_log(write_trial(tmp_path / "noisy.mcap", state=state, extra_topics=False).path)
    raw = analyze_trial(log, filter_hz=0).row
    filtered = analyze_trial(log).row
    clean = analyze_trial(load_log(write_trial(tmp_path / "clean.mcap", state=simulate(
        n1_0=0.05, n2_0=0.0, duration_s=47.0, noise_nm=0.0), extra_topics=False).path)).row  # fmt: skip
    assert not raw["converged"] or raw["held_s"] < 3.0
    assert filtered["converged"] and clean["converged"]
    assert filtered["convergence_time_s"] == pytest.approx(clean["convergence_time_s"], abs=3.0)


def test_threshold_comes_from_the_protocol_unless_given(tmp_path):
    w = write_trial(tmp_path / "p.mcap", duration_s=30.0, torque_radius_nm=5e-3, extra_topics=False)
    log = load_log(w.path)
    t = w.state["t_s"]
    # the default radius: the runner's causal 2 Hz low-pass, offline
    radius = np.hypot(causal_lowpass(t, w.state["tau_x_nm"], 2.0), causal_lowpass(t, w.state["tau_y_nm"], 2.0))
    res = analyze_trial(log)
    assert (res.row["threshold_nm"], res.row["threshold_source"]) == (5e-3, "protocol")
    hold = res.row["hold_s"]
    assert hold == pytest.approx(math.pi) and res.row["hold_source"] == "half a revolution"
    assert res.row["convergence_time_s"] == convergence_time(w.state["t_s"], radius, 5e-3, hold)
    given = analyze_trial(log, threshold_nm=2e-3)
    assert (given.row["threshold_nm"], given.row["threshold_source"]) == (2e-3, "given")
    assert given.row["convergence_time_s"] == convergence_time(w.state["t_s"], radius, 2e-3, hold)
    assert given.row["convergence_time_s"] > res.row["convergence_time_s"]
    w0 = write_trial(tmp_path / "p0.mcap", duration_s=2.0, torque_radius_nm=0.0, extra_topics=False)
    assert analyze_trial(load_log(w0.path)).row["threshold_source"] == "default"  # 0 disables the stop


def test_settled_window_statistics_equal_numpys_on_the_same_slice(full_trial):
    log = load_log(full_trial.path)
    s = full_trial.state
    t = s["t_s"]
    settled = t >= t[-1] - (t[-1] - t[0]) / 3
    for window, mask in (("settled", settled), ("whole", np.ones_like(t, dtype=bool))):
        row = analyze_trial(log, window=window).row
        assert row["window_samples"] == int(mask.sum())
        for var in VARIABLES:
            x = s[var][mask]
            q1, q3 = np.percentile(x, [25, 75])
            assert row[f"median_{var}"] == pytest.approx(np.median(x), rel=1e-12, abs=1e-15)
            assert row[f"q1_{var}"] == pytest.approx(q1, rel=1e-12, abs=1e-15)
            assert row[f"q3_{var}"] == pytest.approx(q3, rel=1e-12, abs=1e-15)
            assert (row[f"min_{var}"], row[f"max_{var}"]) == (x.min(), x.max())


def test_end_values_are_medians_over_the_last_half_revolution(full_trial):
    row = analyze_trial(load_log(full_trial.path)).row
    s = full_trial.state
    last = s["theta_rad"] >= s["theta_rad"][-1] - math.pi
    assert 300 < last.sum() < 330  # half a turn: π s at 1 rad/s and 100 Hz
    t = s["t_s"]
    radius = np.hypot(causal_lowpass(t, s["tau_x_nm"], 2.0), causal_lowpass(t, s["tau_y_nm"], 2.0))  # the default
    assert row["end_tau_xy_nm"] == pytest.approx(np.median(radius[last]))
    raw = analyze_trial(load_log(full_trial.path), filter_hz=0).row
    assert raw["end_tau_xy_nm"] == pytest.approx(np.median(np.hypot(s["tau_x_nm"], s["tau_y_nm"])[last]))
    assert row["end_n"] == pytest.approx(np.median(np.hypot(s["n1"], s["n2"])[last]))
    assert row["start_tilt_y_deg"] == pytest.approx(3.0)
    assert row["converged"] and 0 < row["convergence_time_s"] < row["duration_s"]
    assert row["held_s"] == pytest.approx(row["duration_s"] - row["convergence_time_s"])


def test_the_correction_phase_comes_from_the_phase_events(tmp_path):
    """Samples before the "correct" phase event are not part of the trial's statistics or timing."""
    state = simulate(n1_0=0.05, n2_0=0.0, duration_s=20.0)
    state["t_s"] = state["t_s"] + 5.0  # the law starts at t = 5 s; the event below marks it
    w = write_trial(tmp_path / "late.mcap", state=state, extra_topics=False)
    log = load_log(w.path)
    events = log.topics[record.EVENTS].copy()
    events.loc[events["phase"] == "correct", "t_s"] = 10.0  # the correction phase starts at 10 s
    log.topics[record.EVENTS] = events
    res = analyze_trial(log)
    assert res.state["t_s"].iloc[0] == pytest.approx(10.0)
    assert res.row["n_samples"] == int((state["t_s"] >= 10.0 - 1e-9).sum())


def test_vdot_zero_crossings_are_where_tan_theta_is_minus_n1_over_n2_sigma():
    t = np.arange(0, 2 * math.pi, 0.001)
    n1, n2 = np.full_like(t, 0.05), np.full_like(t, 0.02)
    idx = vdot_zero_crossings(n1, n2, t)
    sigma = math.sqrt(0.05**2 + 0.02**2 + 1)
    theta0 = math.atan(-0.05 / (0.02 * sigma)) % math.pi  # the two roots per turn: θ0 and θ0 + π
    np.testing.assert_allclose(t[idx], [theta0, theta0 + math.pi], atol=0.0011)


def test_lowpass_keeps_the_slow_oscillation_and_removes_the_fast():
    t = np.arange(0, 20, 0.01)
    slow = np.sin(2 * math.pi * 0.3 * t)
    out = lowpass(t, slow + 0.5 * np.sin(2 * math.pi * 20 * t), 2.0)
    assert np.max(np.abs(out - slow)[100:-100]) < 0.01
    assert lowpass(t, slow, 80.0) is not None and np.array_equal(lowpass(t, slow, 80.0), slow)  # above Nyquist


# ------------------------------------------------------------------------------------------------
# Cases and the summary
# ------------------------------------------------------------------------------------------------


def _numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(r"-?\d+\.\d+", text)]


def test_case_ranges_are_min_and_max_of_the_trials_medians_and_the_sentence_says_them(grid):
    d, _ = grid
    results = analyze_paths([d]).results
    trials = trials_table(results)
    cases = cases_table(results)
    assert len(cases) == len(GRID_POSITIONS) * len(GRID_Y0) and (cases["n_trials"] == 1).all()
    summary = summarize(results, cases)
    sentence_numbers = _numbers(summary.sentence)
    order = ("tilt_y_deg", "tilt_x_deg", "tau_x_nm", "tau_y_nm")  # the paper's order in the sentence
    for k, var in enumerate(order):
        lo, hi = trials[f"median_{var}"].min(), trials[f"median_{var}"].max()
        assert (cases[f"median_{var}"].min(), cases[f"median_{var}"].max()) == (lo, hi)
        assert summary.ranges[var] == (lo, hi)
        a, b = format_range(lo, hi)
        assert f"[{a}, {b}]" in summary.sentence
        tol = 10.0 ** -(len(a.split(".")[1])) / 2 + 1e-12
        assert sentence_numbers[2 * k] == pytest.approx(lo, abs=tol)
        assert sentence_numbers[2 * k + 1] == pytest.approx(hi, abs=tol)
    assert summary.sentence.startswith("Median of the distribution of θy within [")
    assert lo < 0 < hi  # τy medians have both signs across θy0 = −10 … 15°
    # Table I's mean row.
    assert summary.mean["end_tau_xy_nm"] == pytest.approx(trials["end_tau_xy_nm"].mean())
    assert summary.mean["end_n"] == pytest.approx(trials["end_n"].mean())
    conv = trials.loc[trials["converged"], "convergence_time_s"]
    assert summary.mean["convergence_time_s"] == pytest.approx(conv.mean())


def test_truncated_trials_are_left_out_of_cases_unless_asked(grid, tmp_path):
    d, _ = grid
    part = write_trial(tmp_path / "A_-10.mcap.part", trial_id="A/y-10", valve_position="A", tilt_y0_deg=-10.0,
                       duration_s=20.0, truncate_at_tick=900, extra_topics=False)  # fmt: skip
    results = analyze_paths([d, part.path]).results
    assert sum(r.row["truncated"] for r in results) == 1
    row = cases_table(results).set_index(["valve_position", "tilt_y0_deg"]).loc[("A", -10.0)]
    assert row["n_trials"] == 1
    row = cases_table(results, include_truncated=True).set_index(["valve_position", "tilt_y0_deg"]).loc[("A", -10.0)]
    assert (row["n_trials"], row["n_truncated"]) == (2, 1)
    summary = summarize(results)
    assert summary.excluded == ["A/y-10"]
    shown = summary_trials(trials_table(results), summary)  # the re-run with the same id stays in Table I
    assert len(shown) == 6 and not shown["truncated"].any() and "A/y-10" in shown["trial_id"].tolist()


def test_report_writes_tables_summary_and_figures(grid, tmp_path):
    d, written = grid
    out = tmp_path / "report"
    analysis = analyze_paths([d], figures_dir=out / "figures")
    report = write_report(out, analysis)
    trials = pd.read_csv(report.trials_csv)
    required = [  # the contract
        "trial_id", "valve_position", "tilt_x0_deg", "tilt_y0_deg", "end_tau_xy_nm", "end_n",
        "convergence_time_s", "median_tilt_x_deg", "median_tilt_y_deg", "median_tau_x_nm",
        "median_tau_y_nm", "truncated",
    ]  # fmt: skip
    assert set(required) <= set(trials.columns)
    assert len(trials) == len(written)
    assert trials["trial_id"].tolist() == sorted(trials["trial_id"])  # same start time: by id
    cases = pd.read_csv(report.cases_csv)
    assert len(cases) == len(written)
    md = report.summary_md.read_text(encoding="utf-8")
    assert report.summary.sentence in md
    assert "| mean |" in md and "(6 of 6 converged)" in md
    js = orjson.loads(report.summary_json.read_bytes())
    assert js["ranges_of_case_medians"]["tau_y_nm"] == list(report.summary.ranges["tau_y_nm"])
    pngs = sorted(out.rglob("*.png"))
    assert len(pngs) == 4 * len(written) + 1
    assert (out / "distributions.png") in pngs and (out / "figures" / "A_y-10_torque_plane.png") in pngs
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5_000
        assert p.name in md or p.name.removesuffix(".png") in md


# ------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------


@pytest.fixture
def cli():
    app = typer.Typer()
    register(app)
    runner = CliRunner()

    def run(*args: str):
        return runner.invoke(app, [str(a) for a in args], env={"COLUMNS": "200"})

    return run


def test_cli_analyze_writes_the_report_and_prints_the_tables(cli, grid, tmp_path):
    d, _ = grid
    out = tmp_path / "out"
    res = cli("analyze", d, "--out", out, "--no-figures")
    assert res.exit_code == 0, res.output
    assert "Per trial (Table I)" in res.output and "Median of the distribution of θy within" in res.output
    assert "6 trial(s) analysed, 0 skipped" in res.output
    assert {p.name for p in out.iterdir()} == {"trials.csv", "cases.csv", "summary.md", "summary.json"}


def test_cli_analyze_reports_bad_input_by_file_and_still_analyses_the_rest(cli, tmp_path):
    good = write_trial(tmp_path / "good.mcap", duration_s=8.0, extra_topics=False).path
    (tmp_path / "notmcap.mcap").write_text("hello")
    anon = write_trial(tmp_path / "anon.mcap", duration_s=2.0, with_trial=False, extra_topics=False).path
    missing = tmp_path / "missing.mcap"
    out = tmp_path / "out"
    res = cli("analyze", good, tmp_path / "notmcap.mcap", anon, missing, "--out", out, "--no-figures")
    assert res.exit_code == 0  # non-zero only when nothing could be analysed (the next test)
    assert "Traceback" not in res.output
    assert f"{tmp_path / 'notmcap.mcap'}: not an MCAP file" in res.output
    assert f'{anon}: no "trial" metadata record' in res.output
    assert f"{missing}: no such file or directory" in res.output
    assert "1 trial(s) analysed, 3 skipped" in res.output
    assert "not converged: p1_y+3" in res.output and "less than the hold" in res.output  # 8 s is too short
    assert pd.read_csv(out / "trials.csv")["file"].tolist() == [str(good)]
    assert "notmcap.mcap" in (out / "summary.md").read_text(encoding="utf-8")  # skipped files listed


def test_an_unsupported_log_schema_version_is_refused_by_name(tmp_path):
    from analysis import LogError

    w = write_trial(
        tmp_path / "future.mcap", duration_s=2.0, extra_topics=False, trial_overrides={"log_schema_version": "2.0"}
    )
    with pytest.raises(LogError, match=r"future\.mcap.*log schema version 2\.0 is not supported"):
        load_log(w.path)
    older_minor = write_trial(tmp_path / "minor.mcap", duration_s=2.0, extra_topics=False,
                              trial_overrides={"log_schema_version": "1.0"})  # fmt: skip
    assert load_log(older_minor.path).trial["log_schema_version"] == "1.0"


def test_cli_analyze_with_nothing_to_analyse_fails_clearly(cli, tmp_path):
    res = cli("analyze", tmp_path / "nope", "--out", tmp_path / "out")
    assert res.exit_code == 1
    assert "no such file or directory" in res.output and "no trial log could be analysed" in res.output
    res = cli("analyze", tmp_path, "--out", tmp_path / "out2", "--window", "middle")
    assert res.exit_code == 2 and "settled" in res.output  # a usage error


def test_cli_inspect_prints_topics_counts_duration_and_metadata(cli, full_trial, tmp_path):
    res = cli("inspect", full_trial.path)
    assert res.exit_code == 0, res.output
    for topic, n in full_trial.counts.items():
        assert re.search(rf"{re.escape(topic)}\s.*\s{n:,}\s", res.output), topic
    assert "duration 46.990 s" in res.output
    assert 'metadata "trial"' in res.output and "p1_y+3" in res.output
    assert 'metadata "outcome"' in res.output and "completed" in res.output
    assert "spin_rate_rad_s=1.0" in res.output  # the protocol digest
    part = write_trial(tmp_path / "k.mcap.part", duration_s=5.0, truncate_at_tick=300, extra_topics=False).path
    res = cli("inspect", part)
    assert res.exit_code == 0 and "truncated" in res.output and 'no "outcome" metadata' in res.output


def test_cli_inspect_bad_input(cli, tmp_path):
    (tmp_path / "x.mcap").write_bytes(b"\x00" * 64)
    res = cli("inspect", tmp_path / "x.mcap")
    assert res.exit_code == 1 and f"{tmp_path / 'x.mcap'}: not an MCAP file" in res.output
    res = cli("inspect", tmp_path / "gone.mcap")
    assert res.exit_code == 1 and "gone.mcap: no such file" in res.output
    anon = write_trial(tmp_path / "anon.mcap", duration_s=1.0, with_trial=False, extra_topics=False).path
    res = cli("inspect", anon)
    assert res.exit_code == 1 and 'no "trial" metadata record' in res.output and "/controller/state" in res.output
    assert "Traceback" not in res.output


def test_the_shipped_sample_session_analyses_out_of_the_box(tmp_path):
    """data/sample is a real dry-run session (make sample-data): the analysis reads it as shipped."""
    sample = Path(__file__).resolve().parents[1] / "data" / "sample"
    analysis = analyze_paths([sample])
    assert not analysis.skipped
    rows = {r.row["trial_id"]: r.row for r in analysis.results}
    assert set(rows) == {"A_tx+0_ty-15_r0", "A_tx+0_ty+15_r0"}
    for row in rows.values():
        assert row["driver"] == "sim" and row["status"] == "finished" and not row["truncated"]
        assert abs(row["start_tilt_y_deg"]) == pytest.approx(15.0, abs=0.3)
        assert abs(row["end_tilt_y_deg"]) < 0.25 * abs(row["start_tilt_y_deg"])  # the law worked


def test_aborted_and_failed_attempts_stay_out_of_the_cases(tmp_path):
    """A resumed session holds the aborted first attempt beside the finished re-run: one counts."""
    from analysis import included

    done = analyze_trial(load_log(write_trial(tmp_path / "a.mcap", duration_s=8.0, extra_topics=False).path))
    aborted = analyze_trial(load_log(write_trial(tmp_path / "b.mcap", duration_s=8.0, extra_topics=False).path))
    aborted.row["status"] = "aborted"
    assert included([done, aborted]) == [done]
    assert included([done, aborted], include_truncated=True) == [done, aborted]
