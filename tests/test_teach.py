"""Taught valve positions: the pose math against the trial's own grasp, the file `valve robot teach` writes, and
a protocol's `valve_positions_file` (the CLI itself is in test_kortex_cli.py)."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import pytest

from drivers import kinematics as kin
from protocols.schema import Case, Protocol, ProtocolError, Trial, load_protocol
from runner.lab import teach
from runner.trial.phases import grasp_pose, plan_joint_targets, valve_transform

REPO = Path(__file__).resolve().parents[1]
HARDWARE = REPO / "protocols" / "paper-hardware.toml"
Q = np.radians([5.0, 30.0, 170.0, 250.0, 10.0, 70.0, 80.0])


def aligned_trial(protocol: Protocol) -> Trial:
    """The protocol's first trial with no misalignment: the grasp the operator teaches."""
    return dataclasses.replace(protocol.trials()[0], case=Case.from_n("aligned", 0.0, 0.0))


def test_rpy_from_rotation_inverts_rotation_from_rpy_including_gimbal_lock():
    rng = np.random.default_rng(7)
    for _ in range(2000):
        rpy = rng.uniform(-math.pi, math.pi, 3)
        rpy[1] = rng.uniform(-math.pi / 2, math.pi / 2)
        r = kin.rotation_from_rpy(*rpy)
        assert kin.rotation_from_rpy(*kin.rpy_from_rotation(r)) == pytest.approx(r, abs=1e-9)
    for pitch in (math.pi / 2, -math.pi / 2):  # only roll ∓ yaw is defined there
        r = kin.rotation_from_rpy(0.4, pitch, -1.2)
        roll, _, _ = kin.rpy_from_rotation(r)
        assert roll == 0.0 and kin.rotation_from_rpy(*kin.rpy_from_rotation(r)) == pytest.approx(r, abs=1e-9)


@pytest.mark.parametrize(("offset_m", "yaw_deg"), [(0.12, 0.0), (0.10, 30.0), (0.0, -135.0)])
def test_the_taught_valve_is_where_the_trial_grasps_with_no_misalignment(offset_m, yaw_deg):
    """First principles: the trial's grasp of the taught valve, with n = 0, is the tool pose the operator held."""
    protocol = load_protocol(HARDWARE, [f"arm.tool_offset_m={offset_m}", f"arm.gripper_yaw_deg={yaw_deg}"])
    trial = aligned_trial(protocol)
    position_m, rpy_deg = teach.valve_pose(Q, teach.ToolTransform.of(protocol.arm))
    held = kin.forward_kinematics(Q, offset_m)
    assert grasp_pose(protocol, trial, valve_transform(position_m, rpy_deg)) == pytest.approx(held, abs=1e-9)
    # and the valve's z (the turning axis) is the tool's z, whatever the gripper's yaw
    assert valve_transform(position_m, rpy_deg)[:3, 2] == pytest.approx(held[:3, 2], abs=1e-12)


def test_the_planner_reaches_the_taught_pose(tmp_path):
    """The taught file, loaded by a protocol: the planned grasp's joints put the tool where it was taught."""
    out = tmp_path / "valves.toml"
    teach.write_entries(out, [teach.taught_entry("A", Q, teach.ToolTransform(), "S1")])
    protocol_path = _protocol_with_file(tmp_path, "valves.toml")
    protocol = load_protocol(protocol_path)
    trial = aligned_trial(protocol)
    _, q_grasp = plan_joint_targets(protocol, trial, Q + 0.05)
    held = kin.forward_kinematics(Q, protocol.arm.tool_offset_m)
    reached = kin.forward_kinematics(q_grasp, protocol.arm.tool_offset_m)
    assert reached[:3, 3] == pytest.approx(held[:3, 3], abs=2e-5)
    assert reached[:3, :3] == pytest.approx(held[:3, :3], abs=1e-4)


def _protocol_with_file(folder: Path, file_ref: str, extra: str = "") -> Path:
    text = re.sub(r"(?ms)^\[\[valve_positions\]\].*?(?=^\[(?!\[valve))", "", HARDWARE.read_text())
    path = folder / "protocol.toml"
    path.write_text(f'valve_positions_file = "{file_ref}"\n{extra}' + text)
    return path


def test_the_file_is_relative_to_the_protocol(tmp_path):
    sub = tmp_path / "lab"
    sub.mkdir()
    tool = teach.ToolTransform()
    teach.write_entries(sub / "valves.toml", [teach.taught_entry("A", Q, tool, "S1"),
                                              teach.taught_entry("B", Q * 0.9, tool, "S1")])  # fmt: skip
    protocol = load_protocol(_protocol_with_file(sub, "valves.toml"))
    assert [v.name for v in protocol.valve_positions] == ["A", "B"]
    assert len(protocol.trials()) == 2 * len(protocol.cases) * protocol.repetitions
    inline = load_protocol(HARDWARE)
    assert set(protocol.to_dict()) == set(inline.to_dict())  # the record holds the resolved positions, as inline


VALID = '[[valve_positions]]\nname = "A"\nposition_m = [0.5, 0.0, 0.2]\nrpy_deg = [180.0, 0.0, 0.0]\n'


@pytest.mark.parametrize(
    ("file_text", "extra", "where", "expected"),
    [
        (None, "", "protocol", 'valve_positions_file = "valves.toml": cannot read '),
        ("[[valve_positions]\n", "", "protocol", 'valve_positions_file = "valves.toml": '),
        (VALID.replace("[0.5, 0.0, 0.2]", "[0.5, 0.0]"), "", "valves",
         "valve_positions[0].position_m = [0.5, 0.0]: must be a list of 3 numbers"),
        (VALID + "colour = 'red'\n", "", "valves", "valve_positions[0].colour: unknown key"),
        (VALID + VALID, "", "valves", 'valve_positions[1].name = "A": duplicate name'),
        ("", "", "valves", "valve_positions: no [[valve_positions]] in the file"),
        (VALID + "tool_offset_m = 0.15\n", "", "valves",
         "valve_positions[0].tool_offset_m = 0.15: taught with another tool than arm.tool_offset_m = 0.12 of "),
        (VALID, VALID, "protocol", "valve_positions_file: give either valve_positions_file or [[valve_positions]]"),
    ],
)  # fmt: skip
def test_bad_valve_files_name_the_file_and_the_key(tmp_path, file_text, extra, where, expected):
    if file_text is not None:
        (tmp_path / "valves.toml").write_text(file_text)
    protocol_path = _protocol_with_file(tmp_path, "valves.toml")
    if extra:  # an inline [[valve_positions]] as well: appended after the tables is still an array of tables
        protocol_path.write_text(protocol_path.read_text() + "\n" + extra)
    with pytest.raises(ProtocolError) as info:
        load_protocol(protocol_path)
    source = protocol_path if where == "protocol" else tmp_path / "valves.toml"
    assert str(info.value).startswith(f"{source}: ") and expected in str(info.value), str(info.value)


def test_the_file_round_trips_and_is_written_whole(tmp_path):
    out = tmp_path / "valves.toml"
    entries, replaced = teach.with_entry([], teach.taught_entry("A", Q, teach.ToolTransform(0.1, 15.0), "S/1 \"x\""))
    assert not replaced
    teach.write_entries(out, entries)
    again = teach.read_entries(out)
    assert again == entries  # every key, the quoted serial included
    entries, replaced = teach.with_entry(again, {**again[0], "serial": "S2"})
    assert replaced and len(entries) == 1
    with pytest.raises(ValueError, match="cannot be written"):
        teach.write_entries(out, [{**entries[0], "position_m": [math.nan, 0.0, 0.0]}])
    assert teach.read_entries(out) == again  # the failed write left the old file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["valves.toml"]  # and no temporary file
