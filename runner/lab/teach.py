"""Teaching a valve position by hand: from the joint angles the operator left the arm in, the valve frame, and
the valve positions file it goes into (`valve robot teach`, runner/cli/robot.py).

The operator puts the gripper on the valve with its axis along the valve's axis, which is the trial's grasp with
no misalignment. A trial grasps at T_tool = T_valve · Rz(gripper_yaw) (runner/trial/phases.grasp_pose with
n = 0), so the taught valve frame is T_valve = FK(q, tool_offset) · Rz(−gripper_yaw), with valve's own
kinematics and the protocol's tool transform, the same ones the trial plans with.

The file holds `[[valve_positions]]` entries (name, position_m, rpy_deg as a protocol lists them, plus
taught_utc, the arm's serial and the tool transform used); a protocol points at it with
`valve_positions_file = "FILE.toml"`. It is written whole, to a temporary file renamed over the old one, so
an interrupted write leaves the old file.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from drivers import kinematics as kin
from protocols.schema import ArmConfig, load_valve_positions, read_toml
from runner.durable import write_atomic

ENTRY_KEYS = ("name", "position_m", "rpy_deg", "taught_utc", "serial", "tool_offset_m", "gripper_yaw_deg")
HEADER = (
    "# Valve positions taught by hand with `valve robot teach` (docs/kortex.md): each is the valve frame in the\n"
    "# robot base (z along the turning axis, extrinsic X-Y-Z angles). A protocol uses them with\n"
    '#     valve_positions_file = "{name}"\n'
)


_DEFAULT_ARM = ArmConfig()


@dataclass(frozen=True, slots=True)
class ToolTransform:
    """Where valve's tool point sits on the flange: the protocol's arm.tool_offset_m and arm.gripper_yaw_deg."""

    offset_m: float = _DEFAULT_ARM.tool_offset_m
    yaw_deg: float = _DEFAULT_ARM.gripper_yaw_deg

    @classmethod
    def of(cls, arm: ArmConfig) -> ToolTransform:
        return cls(arm.tool_offset_m, arm.gripper_yaw_deg)


def valve_pose(q_rad: np.ndarray, tool: ToolTransform) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(position_m, rpy_deg) of the valve the gripper holds, aligned, at joint angles q."""
    # the valve frame is the gripper's turned back by the mount's yaw: T_V^R = FK(q)·T_G^E(offset, −yaw)
    t_valve = kin.gripper_pose(q_rad, kin.gripper_transform(tool.offset_m, -math.radians(tool.yaw_deg)))
    rpy = kin.rpy_from_rotation(t_valve[:3, :3])
    return tuple(float(v) for v in t_valve[:3, 3]), tuple(math.degrees(a) for a in rpy)


def taught_entry(name: str, q_rad: np.ndarray, tool: ToolTransform, serial: str, when: datetime | None = None) -> dict:
    position_m, rpy_deg = valve_pose(q_rad, tool)
    when = datetime.now(UTC) if when is None else when
    return {
        "name": name,
        "position_m": [_round(v) for v in position_m],  # µm
        "rpy_deg": [_round(v) for v in rpy_deg],
        "taught_utc": when.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "serial": serial,
        "tool_offset_m": tool.offset_m,
        "gripper_yaw_deg": tool.yaw_deg,
    }


def _round(value: float) -> float:
    return round(value, 6) + 0.0  # + 0.0: no -0.0 in the file


def placeholder(name: str, tool: ToolTransform) -> dict[str, Any]:
    """An entry of that name with a pose not taught yet: to check a name and a file before the arm moves."""
    return {"name": name, "position_m": [0.0] * 3, "rpy_deg": [0.0] * 3, "tool_offset_m": tool.offset_m,
            "gripper_yaw_deg": tool.yaw_deg}  # fmt: skip


def read_entries(path: Path) -> list[dict[str, Any]]:
    """The entries of an existing valve positions file (checked as a protocol would load it); [] if none."""
    if not path.exists():
        return []
    raw = read_toml(path)
    load_valve_positions(raw, source=str(path))
    return [dict(entry) for entry in raw["valve_positions"]]


def check_entries(path: Path, entries: list[dict[str, Any]], tool: ToolTransform) -> None:
    """ProtocolError naming the file and key unless a protocol with this tool transform would load them all."""
    arm = ArmConfig(tool_offset_m=tool.offset_m, gripper_yaw_deg=tool.yaw_deg)
    load_valve_positions({"valve_positions": entries}, source=str(path), arm=arm, expected_from="this teaching")


def with_entry(entries: list[dict[str, Any]], entry: dict[str, Any]) -> tuple[list[dict[str, Any]], bool]:
    """The entries with `entry` added, or replacing the one of the same name (True when it replaced one)."""
    out = [dict(e) for e in entries]
    for i, old in enumerate(out):
        if old.get("name") == entry["name"]:
            out[i] = dict(entry)
            return out, True
    return [*out, dict(entry)], False


def render(entries: list[dict[str, Any]], file_name: str) -> str:
    """The file's text: a header, then one [[valve_positions]] table per entry, keys in a fixed order."""
    blocks = [HEADER.format(name=file_name)]
    for entry in entries:
        keys = [k for k in ENTRY_KEYS if k in entry] + sorted(k for k in entry if k not in ENTRY_KEYS)
        blocks.append("[[valve_positions]]\n" + "".join(f"{k} = {_toml(entry[k])}\n" for k in keys))
    return "\n".join(blocks)


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string: JSON's escapes are TOML's
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{value!r} cannot be written to a valve positions file")
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    raise TypeError(f"{value!r} ({type(value).__name__}) cannot be written to a valve positions file")


def write_entries(path: Path, entries: list[dict[str, Any]]) -> None:
    """Write the file whole, checked as a protocol would load it, via a temporary file in the same folder."""
    text = render(entries, path.name)
    load_valve_positions(tomllib.loads(text), source=str(path))  # never write a file a protocol would refuse
    write_atomic(path, lambda f: f.write(text.encode("utf-8")))
