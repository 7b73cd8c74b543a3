"""The protocol schema and loader: the shipped files, the grid, overrides and the error messages."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from protocols import (
    Case,
    Protocol,
    ProtocolError,
    load_protocol,
    loads_protocol,
    n_to_tilt,
    record,
    tilt_to_n,
)

PROTOCOLS = Path(__file__).resolve().parents[1] / "protocols"
HARDWARE = PROTOCOLS / "paper-hardware.toml"
TABLE1 = PROTOCOLS / "paper-table1.toml"

MINIMAL = """
name = "mini"
[controller]
beta = 0.2
duration_s = 10.0
[sim]
k_n_per_m = 1000.0
r_g_m = 0.02
r_v_m = 0.02
[[valve_positions]]
name = "A"
position_m = [0.5, 0.0, 0.2]
rpy_deg = [180.0, 0.0, 0.0]
"""


CASES = "[[cases]]\nn1_0 = 0.01\nn2_0 = 0.02\n"


def _mini(extra: str = "", cases: str = CASES, **kw: object) -> Protocol:
    return loads_protocol(MINIMAL + extra + "\n" + cases, source="mini.toml", **kw)


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "x.toml"
    path.write_text(text, encoding="utf-8")
    return path


# Shipped protocols ---------------------------------------------------------------------------------


@pytest.mark.parametrize("path", [HARDWARE, TABLE1], ids=lambda p: p.name)
def test_shipped_protocols_load(path: Path) -> None:
    protocol = load_protocol(path)
    assert protocol.source == str(path)
    assert protocol.overrides == ()
    json.loads(protocol.to_json())  # serialisable


def test_a_protocol_argument_is_a_file_or_a_shipped_name(tmp_path: Path, monkeypatch) -> None:
    from protocols.shipped import resolve_protocol, shipped_protocols

    monkeypatch.chdir(tmp_path)  # not the repository: names resolve to the package's own files
    assert resolve_protocol("paper-table1").resolve() == TABLE1.resolve()
    assert resolve_protocol("paper-table1.toml").resolve() == TABLE1.resolve()
    own = tmp_path / "paper-table1.toml"
    own.write_text(MINIMAL, encoding="utf-8")
    assert resolve_protocol("paper-table1.toml") == Path("paper-table1.toml")  # a file here wins over the name
    names = [p.name for p in shipped_protocols()]
    assert {"paper-hardware", "paper-table1"} <= set(names) and names == sorted(names)
    with pytest.raises(ProtocolError, match=r"^nope: no such file, and no shipped protocol of that name \(shipped "
                                            rf"protocols: {', '.join(names)}; `valve protocols` describes them\)$"):
        resolve_protocol("nope")
    with pytest.raises(ProtocolError, match=r"^sub/paper-table1: no such file"):
        resolve_protocol("sub/paper-table1")  # a path that is missing is not looked up by its name
    (tmp_path / "adir").mkdir()
    with pytest.raises(ProtocolError, match=r"^adir: is not a file"):
        resolve_protocol("adir")


def test_paper_hardware_grid() -> None:
    protocol = load_protocol(HARDWARE)
    trials = protocol.trials()
    assert len(trials) == 18
    assert len({t.trial_id for t in trials}) == 18
    assert [t.index for t in trials] == list(range(18))
    assert [t.seed for t in trials] == [protocol.seed + i for i in range(18)]
    by_valve: dict[str, list[float]] = {}
    for t in trials:
        assert t.case.tilt_x0_deg == 0.0
        by_valve.setdefault(t.valve.name, []).append(t.case.tilt_y0_deg)
    assert by_valve == {v: [-15.0, -10.0, -5.0, 5.0, 10.0, 15.0] for v in "ABC"}
    positions = {v.name: v.position_m for v in protocol.valve_positions}
    assert positions == {"A": (0.5, 0.0, 0.2), "B": (0.45, 0.2, 0.2), "C": (0.45, -0.2, 0.2)}
    assert all(v.rpy_deg == (180.0, 0.0, 0.0) for v in protocol.valve_positions)
    c = protocol.controller
    assert (c.beta, c.rate_hz, c.duration_s, c.spin_rate_rad_s) == (0.18, 100, 47.0, 0.5)
    assert not c.stop.enabled
    s = protocol.sim
    assert (s.k_n_per_m, s.r_g_m, s.r_v_m, s.joint_stiffness_nm_per_rad) == (1500.0, 0.02, 0.02, 400.0)
    assert s.k_n_per_m * s.r_g_m * s.r_v_m == pytest.approx(0.6)


def test_paper_table1_cases() -> None:
    protocol = load_protocol(TABLE1)
    trials = protocol.trials()
    expected = [
        (0.0, -0.0524),
        (0.0, 0.0524),
        (0.0524, 0.0),
        (-0.0524, 0.0),
        (0.0349, -0.0524),
        (-0.0349, -0.0524),
        (0.0524, 0.0349),
        (-0.0524, 0.0349),
        (0.0699, -0.0262),
        (-0.0262, 0.0699),
    ]
    assert [(t.case.n1_0, t.case.n2_0) for t in trials] == expected  # exact: n is what the file gives
    assert len({t.trial_id for t in trials}) == 10
    assert [v.name for v in protocol.valve_positions] == ["sim"]
    c = protocol.controller
    assert (c.beta, c.duration_s, c.stop.torque_radius_nm, c.stop.hold_s) == (0.52, 45.0, 1.3e-3, 3.9)
    assert protocol.sim.k_n_per_m * protocol.sim.r_g_m * protocol.sim.r_v_m == pytest.approx(0.25)


def test_trial_meta_uses_record_keys() -> None:
    trial = load_protocol(HARDWARE).trials()[0]
    assert set(trial.meta()) <= set(record.TRIAL_KEYS)
    assert trial.meta()["trial_id"] == trial.trial_id


def test_trial_ids_are_filesystem_safe() -> None:
    for path in (HARDWARE, TABLE1):
        for trial in load_protocol(path).trials():
            assert all(ch.isalnum() or ch in "_.+-" for ch in trial.trial_id), trial.trial_id


def test_grid_order_repetitions_innermost() -> None:
    text = MINIMAL.replace('name = "mini"', 'name = "mini"\nrepetitions = 2')
    text += '[[valve_positions]]\nname = "B"\nposition_m = [0.4, 0.1, 0.2]\nrpy_deg = [180.0, 0.0, 0.0]\n'
    text += "[grid]\ntilt_x0_deg = [-1.0, 1.0]\ntilt_y0_deg = [2.0]\n"
    trials = loads_protocol(text).trials()
    assert [(t.valve.name, t.case.name, t.repetition) for t in trials] == [
        ("A", "tx-1_ty+2", 0),
        ("A", "tx-1_ty+2", 1),
        ("A", "tx+1_ty+2", 0),
        ("A", "tx+1_ty+2", 1),
        ("B", "tx-1_ty+2", 0),
        ("B", "tx-1_ty+2", 1),
        ("B", "tx+1_ty+2", 0),
        ("B", "tx+1_ty+2", 1),
    ]
    assert trials[1].trial_id == "A_tx-1_ty+2_r1"


# Conventions ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("tilt", [(0.0, 0.0), (3.0, -2.0), (-15.0, 15.0), (44.0, -1e-3)])
def test_tilt_n_round_trip(tilt: tuple[float, float]) -> None:
    n1, n2 = tilt_to_n(*tilt)
    assert n_to_tilt(n1, n2) == pytest.approx(tilt, abs=1e-12)
    assert tilt_to_n(*n_to_tilt(n1, n2)) == pytest.approx((n1, n2), abs=1e-15)


def test_tilt_sign_convention() -> None:
    # n1 = tan(tilt_y), n2 = −tan(tilt_x)
    n1, n2 = tilt_to_n(tilt_x_deg=10.0, tilt_y_deg=20.0)
    assert n1 == pytest.approx(math.tan(math.radians(20.0)))
    assert n2 == pytest.approx(-math.tan(math.radians(10.0)))


def test_case_from_tilt_and_from_n_agree() -> None:
    a = Case.from_tilt("a", 2.0, -3.0)
    b = Case.from_n("b", a.n1_0, a.n2_0)
    assert (b.tilt_x0_deg, b.tilt_y0_deg) == pytest.approx((2.0, -3.0), abs=1e-12)


def test_case_given_as_tilt() -> None:
    protocol = _mini(cases="[[cases]]\ntilt_x0_deg = 0.0\ntilt_y0_deg = -15.0\n")
    case = protocol.cases[0]
    assert case.name == "case01"
    assert (case.tilt_x0_deg, case.tilt_y0_deg) == (0.0, -15.0)
    assert case.n1_0 == pytest.approx(-math.tan(math.radians(15.0)))
    assert case.n2_0 == 0.0


# Overrides -----------------------------------------------------------------------------------------


def test_overrides_change_values_and_are_recorded() -> None:
    given = [
        "controller.beta=0.3",
        "controller.stop.torque_radius_nm=2e-3",
        "arm.command_mode=velocity",  # not TOML: falls back to a string
        "valve_positions[1].position_m=[0.4, 0.1, 0.25]",
        "grid.tilt_y0_deg=[-5, 5]",
        "repetitions=2",
    ]
    protocol = load_protocol(HARDWARE, given)
    assert protocol.controller.beta == 0.3
    assert protocol.controller.stop.torque_radius_nm == 2e-3
    assert protocol.arm.command_mode == "velocity"
    assert protocol.valve_positions[1].position_m == (0.4, 0.1, 0.25)
    assert len(protocol.trials()) == 3 * 2 * 2
    assert protocol.overrides == tuple(given)


def test_override_index_with_dots() -> None:
    protocol = load_protocol(TABLE1, ["cases.2.n1_0=0.01"])
    assert protocol.cases[2].n1_0 == 0.01


@pytest.mark.parametrize(
    ("override", "key", "reason"),
    [
        ("controller.rate_hzz=50", "controller.rate_hzz", "did you mean 'controller.rate_hz'"),
        ("controller.beta=fast", "controller.beta", "must be a number"),
        ("controller.rate_hz=100.5", "controller.rate_hz", "must be an integer"),
        ("controller.rate_hz=-5", "controller.rate_hz = -5", "must be in [1, 1000]"),
        ("safety.max_torque_nm=2.5", "safety.max_torque_nm", "must be < 2"),
        ("controller.beta.x=1", "controller.beta", "is not a table"),
        ("valve_positions[7].name=Z", "valve_positions[7]", "no such entry"),
        ("sim.calibration_offsets_deg=[0, 0]", "sim.calibration_offsets_deg", "list of 7 numbers"),
    ],
)
def test_bad_override_names_the_key(override: str, key: str, reason: str) -> None:
    with pytest.raises(ProtocolError) as info:
        load_protocol(HARDWARE, [override])
    message = str(info.value)
    assert message.startswith(f"{HARDWARE}: {key}")
    assert reason in message
    assert repr(override) in message  # the message says which override it was


def test_malformed_override() -> None:
    with pytest.raises(ProtocolError, match=r"dotted\.key=value"):
        load_protocol(HARDWARE, ["controller.beta"])


# Errors in files -----------------------------------------------------------------------------------


def test_error_message_names_file_key_value_and_reason(tmp_path: Path) -> None:
    path = _write(tmp_path, MINIMAL.replace("[controller]", "[controller]\nrate_hz = -5") + CASES)
    with pytest.raises(ProtocolError) as info:
        load_protocol(path)
    assert str(info.value) == f"{path}: controller.rate_hz = -5: must be in [1, 1000]"
    assert info.value.key == "controller.rate_hz"
    assert info.value.source == str(path)


def test_unknown_key_suggests_the_closest(tmp_path: Path) -> None:
    path = _write(tmp_path, MINIMAL.replace("beta = 0.2", "betta = 0.2"))
    with pytest.raises(
        ProtocolError, match=r"controller\.betta: unknown key \(did you mean 'controller\.beta'\?\)"
    ):
        load_protocol(path)


def test_unknown_table_suggests_the_closest() -> None:
    with pytest.raises(ProtocolError, match=r"saftey: unknown key \(did you mean 'safety'\?\)"):
        _mini("[saftey]\nmax_torque_nm = 1.0\n")


def test_unknown_key_in_a_case() -> None:
    with pytest.raises(
        ProtocolError, match=r"cases\[0\]\.n1: unknown key \(did you mean 'cases\[0\]\.n1_0'\?\)"
    ):
        _mini(cases="[[cases]]\nn1 = 0.01\nn2_0 = 0.0\n")


def test_case_with_both_n_and_tilt_is_refused() -> None:
    with pytest.raises(ProtocolError, match=r"cases\[0\]: give either"):
        _mini(cases="[[cases]]\nn1_0 = 0.01\nn2_0 = 0.0\ntilt_x0_deg = 0.0\ntilt_y0_deg = 1.0\n")


def test_case_with_half_a_pair_is_refused() -> None:
    with pytest.raises(ProtocolError, match="needs both n1_0 and n2_0"):
        _mini(cases="[[cases]]\nn1_0 = 0.01\n")


def test_missing_required_key() -> None:
    with pytest.raises(ProtocolError, match=r"mini\.toml: controller\.beta: missing \(required\)"):
        loads_protocol(MINIMAL.replace("beta = 0.2", "") + CASES, source="mini.toml")


def test_no_cases_is_refused() -> None:
    with pytest.raises(ProtocolError, match="no cases"):
        _mini(cases="")


def test_duplicate_case_names_are_refused() -> None:
    with pytest.raises(ProtocolError, match="duplicate name"):
        _mini(
            cases='[[cases]]\nname = "a"\nn1_0 = 0\nn2_0 = 0\n[[cases]]\nname = "a"\nn1_0 = 0.1\nn2_0 = 0\n'
        )


def test_unsafe_names_are_refused() -> None:
    with pytest.raises(ProtocolError, match="filesystem-safe"):
        load_protocol(HARDWARE, ["valve_positions[0].name=../A"])


def test_cross_table_rule() -> None:
    with pytest.raises(ProtocolError, match=r"arm\.max_joint_speed_rad_s = 0\.9: must be <= safety"):
        load_protocol(HARDWARE, ["arm.max_joint_speed_rad_s=0.9"])


def test_bad_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ProtocolError, match="invalid TOML"):
        load_protocol(_write(tmp_path, "name = \n"))
    with pytest.raises(ProtocolError, match="cannot read"):
        load_protocol(tmp_path / "nope.toml")
    latin1 = tmp_path / "latin1.toml"
    latin1.write_bytes('name = "vanne-ré"\n'.encode("latin-1"))  # a file saved by an editor in Latin-1
    with pytest.raises(ProtocolError, match=r"latin1\.toml: not UTF-8 text: 'utf-8' codec can't decode byte 0xe9"):
        load_protocol(latin1)


def test_defaults_are_filled_in_to_dict() -> None:
    d = _mini().to_dict()
    assert d["controller"]["stop"] == {"torque_radius_nm": 0.0, "hold_s": 0.0, "min_duration_s": 0.0}
    assert d["safety"]["max_torque_nm"] == 1.5
    assert d["sim"]["calibration_offsets_deg"] == [0.0] * 7
    assert d["sensor"] == {"rpy_deg": [0.0] * 3, "origin_in_valve_m": [0.0] * 3, "sign": 1}
    assert "grid" not in d and "source" not in d
    assert set(d["cases"][0]) == {"name", "tilt_x0_deg", "tilt_y0_deg", "n1_0", "n2_0"}


# Hashing -------------------------------------------------------------------------------------------


def test_sha256_tracks_values_not_key_order(tmp_path: Path) -> None:
    base = load_protocol(HARDWARE)
    assert load_protocol(HARDWARE, ["controller.beta=0.19"]).sha256() != base.sha256()
    assert load_protocol(HARDWARE, ["controller.beta=0.18"]).sha256() == base.sha256()

    reordered = MINIMAL.replace(
        "[controller]\nbeta = 0.2\nduration_s = 10.0", "[controller]\nduration_s = 10.0\nbeta = 0.2"
    )
    reordered = reordered.replace('name = "mini"', 'seed = 0\nname = "mini"')
    assert reordered != MINIMAL
    assert loads_protocol(reordered + CASES).sha256() == _mini().sha256()
    assert loads_protocol(MINIMAL + CASES, source="elsewhere.toml").sha256() == _mini().sha256()


def test_to_json_is_canonical() -> None:
    protocol = load_protocol(TABLE1)
    text = protocol.to_json()
    assert text == json.dumps(json.loads(text), sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def test_protocols_imports_nothing_of_ours_outside_itself() -> None:
    code = (
        "import sys, protocols, protocols.record, protocols.schema\n"
        "ours = {'runner', 'drivers', 'analysis'}\n"
        "assert not ours & {m.split('.')[0] for m in sys.modules}, sorted(sys.modules)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])
