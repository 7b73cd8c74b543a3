"""Protocol files: the schema, the loader and the trial grid.

A protocol is a TOML file (see paper-hardware.toml) turned into frozen dataclasses at load time. Every
value is checked there, unknown keys included, so a typo or an out-of-range number stops a session
before any device is touched, with the file, the dotted key and the reason in the message.

Each config field carries its own type and rules in its dataclass metadata (`_param`); one generic
builder (`_build`) reads a TOML table into any of the config classes.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import itertools
import json
import math
import re
import tomllib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

_MISSING = dataclasses.MISSING
_NO_VALUE = object()
_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")
_MAX_TILT_DEG = 45.0  # |n| <= 1: beyond this the gripper could not have grasped the valve at all
_MAX_DURATION_S = 3600.0  # a trial's correction budget: the paper's take 47 s; more is a typo (1e9 s is 32 years)
_GEN3_MAX_JOINT_SPEED_RAD_S = 1.22  # joints 5–7: 70 °/s, the slowest of the arm's limits


class ProtocolError(ValueError):
    """A protocol file (or an override) is invalid. The message names the file, the key and the reason."""

    def __init__(self, source: str, key: str, reason: str, value: object = _NO_VALUE) -> None:
        self.source = source
        self.key = key
        self.reason = reason
        where = key if value is _NO_VALUE else f"{key} = {_show(value)}"
        super().__init__(f"{source}: {where}: {reason}" if where else f"{source}: {reason}")


def _show(value: object) -> str:
    """A value as it would be written in TOML."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_show(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k} = {_show(v)}" for k, v in value.items()) + "}"
    return str(value)


# Conventions ---------------------------------------------------------------------------------------


def tilt_to_n(tilt_x_deg: float, tilt_y_deg: float) -> tuple[float, float]:
    """Misalignment (n1, n2) of eq. 1 from the projection angles of z_G on the valve's yz and xz planes."""
    # + 0.0 turns -0.0 into 0.0, so a zero tilt serialises (and hashes) as 0.0
    return math.tan(math.radians(tilt_y_deg)) + 0.0, -math.tan(math.radians(tilt_x_deg)) + 0.0


def n_to_tilt(n1: float, n2: float) -> tuple[float, float]:
    """(tilt_x_deg, tilt_y_deg) from (n1, n2): the exact inverse of `tilt_to_n`."""
    return -math.degrees(math.atan(n2)) + 0.0, math.degrees(math.atan(n1)) + 0.0


# Field rules ---------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Rule:
    test: Callable[[Any], bool]
    reason: str


def _why(reason: str, note: str) -> str:
    return f"{reason} ({note})" if note else reason


def _gt(lo: float, note: str = "") -> _Rule:
    return _Rule(lambda v: v > lo, _why(f"must be > {lo:g}", note))


def _ge(lo: float, note: str = "") -> _Rule:
    return _Rule(lambda v: v >= lo, _why(f"must be >= {lo:g}", note))


def _lt(hi: float, note: str = "") -> _Rule:
    return _Rule(lambda v: v < hi, _why(f"must be < {hi:g}", note))


def _le(hi: float, note: str = "") -> _Rule:
    return _Rule(lambda v: v <= hi, _why(f"must be <= {hi:g}", note))


def _within(lo: float, hi: float, note: str = "") -> _Rule:
    return _Rule(lambda v: lo <= v <= hi, _why(f"must be in [{lo:g}, {hi:g}]", note))


def _one_of(*choices: object) -> _Rule:
    return _Rule(lambda v: v in choices, "must be one of " + ", ".join(_show(c) for c in choices))


_NONZERO = _Rule(lambda v: v != 0, "must not be 0")
_NONEMPTY = _Rule(lambda v: v != "", "must not be empty")
_SAFE = _Rule(
    lambda v: _SAFE_NAME.fullmatch(v) is not None,
    "must be a filesystem-safe name: letters, digits, '_', '.', '+', '-', not starting with '.', '+' or '-'",
)
_SAFE_STEM = _Rule(_SAFE.test, f"{_SAFE.reason} (it names the session directory, runs/<name>-<utc>)")
_TILT = _within(-_MAX_TILT_DEG, _MAX_TILT_DEG, "degrees")
_N = _within(-1.0, 1.0, "|n| <= 1 is a tilt of at most 45°")


def _param(kind: str, default: Any = _MISSING, *rules: _Rule, n: int = 0) -> Any:
    """A config field: kind is "float", "int", "str" or "vec" (n floats); rules apply to each value."""
    return field(default=default, metadata={"kind": kind, "rules": rules, "n": n})


def _zeros(n: int) -> tuple[float, ...]:
    return (0.0,) * n


# Configuration -------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class StopConfig:
    """Stop early once the torque-plane radius ‖(τx, τy)‖ has stayed below torque_radius_nm for hold_s."""

    torque_radius_nm: float = _param("float", 0.0, _ge(0.0, "0 disables the early stop"))
    hold_s: float = _param("float", 0.0, _ge(0.0))
    min_duration_s: float = _param("float", 0.0, _ge(0.0))  # never stop before this

    @property
    def enabled(self) -> bool:
        return self.torque_radius_nm > 0.0


@dataclass(frozen=True, slots=True, kw_only=True)
class ControllerConfig:
    """The haptic update law (eq. 14) and its loop."""

    beta: float = _param("float", _MISSING, _gt(0.0, "rad/(N·m·s)"))  # rotational admittance
    duration_s: float = _param("float", _MISSING, _gt(0.0), _le(_MAX_DURATION_S, "an hour of correction per trial"))
    spin_rate_rad_s: float = _param("float", 1.0, _NONZERO)  # ω^G of the last joint
    rate_hz: int = _param("int", 100, _within(1, 1000))
    # Rotational admittance policy (docs/admittance.md): "constant" is the paper's β; "rate-limited"
    # keeps the correction rate at the start's level as the torque shrinks, up to beta_max.
    admittance: str = _param("str", "constant", _one_of("constant", "rate-limited"))
    beta_max: float = _param("float", 0.0, _ge(0.0, "rad/(N·m·s); the rate-limited policy's ceiling"))
    stop: StopConfig = field(default_factory=StopConfig, metadata={"kind": "table", "cls": StopConfig})


@dataclass(frozen=True, slots=True, kw_only=True)
class ArmConfig:
    tool_offset_m: float = _param("float", 0.12, _ge(0.0))  # Robotiq 2F-85: middle of the closed fingers
    gripper_yaw_deg: float = _param("float", 0.0, _within(-360.0, 360.0))
    max_joint_speed_rad_s: float = _param(
        "float", 0.35, _gt(0.0), _le(_GEN3_MAX_JOINT_SPEED_RAD_S, "the Gen3's 70 °/s limit")
    )
    command_mode: str = _param("str", "position", _one_of("velocity", "position"))
    approach_offset_m: float = _param("float", 0.05, _ge(0.0))  # pre-grasp stand-off along the valve axis


@dataclass(frozen=True, slots=True, kw_only=True)
class SafetyConfig:
    max_torque_nm: float = _param("float", 1.5, _gt(0.0), _lt(2.0, "the Mini40's torque range is ±2 N·m"))
    max_correction_deg: float = _param("float", 25.0, _gt(0.0), _le(90.0))
    # The admittance policy never turns z_G faster than this (any policy; β is clamped to respect it).
    max_correction_rate_deg_s: float = _param("float", 5.0, _gt(0.0), _le(30.0))
    max_joint_speed_rad_s: float = _param(
        "float", 0.5, _gt(0.0), _le(_GEN3_MAX_JOINT_SPEED_RAD_S, "the Gen3's 70 °/s limit")
    )
    sensor_stale_s: float = _param("float", 0.05, _gt(0.0))
    max_overrun_streak: int = _param("int", 10, _ge(1))
    on_trip: str = _param("str", "pause", _one_of("pause", "continue"))


@dataclass(frozen=True, slots=True, kw_only=True)
class SensorMount:
    """How the F/T sensor sits under the valve."""

    rpy_deg: tuple[float, float, float] = _param("vec", _zeros(3), n=3)  # sensor frame in the valve frame
    origin_in_valve_m: tuple[float, float, float] = _param("vec", _zeros(3), n=3)
    sign: int = _param("int", 1, _one_of(1, -1))  # +1: the reading is the torque applied by the valve


@dataclass(frozen=True, slots=True, kw_only=True)
class SimConfig:
    """The simulated valve contact, sensor and arm used by the dry run."""

    k_n_per_m: float = _param("float", _MISSING, _gt(0.0))  # contact stiffness k
    r_g_m: float = _param("float", _MISSING, _gt(0.0))  # gripper contact radius r_G
    r_v_m: float = _param("float", _MISSING, _gt(0.0))  # valve contact radius r_V
    torque_noise_nm: float = _param("float", 0.0006, _ge(0.0))  # Mini40 measured σ 0.0004–0.0009 N·m
    force_noise_n: float = _param("float", 0.015, _ge(0.0))
    torque_bias_nm: tuple[float, float, float] = _param("vec", _zeros(3), n=3)
    force_bias_n: tuple[float, float, float] = _param("vec", _zeros(3), n=3)
    saturation_torque_nm: float = _param("float", 2.0, _gt(0.0))
    saturation_force_n: float = _param("float", 40.0, _gt(0.0))
    sensor_rate_hz: float = _param("float", 0.0, _within(0.0, 7000.0, "0 = one sample per control tick"))
    joint_stiffness_nm_per_rad: float = _param("float", 0.0, _ge(0.0, "0 = rigid"))
    calibration_offsets_deg: tuple[float, ...] = _param("vec", _zeros(7), n=7)  # true minus nominal joints


@dataclass(frozen=True, slots=True, kw_only=True)
class ValvePosition:
    """A valve frame in the robot base.

    Its z axis is the turning axis, pointing along the tool's approach direction: at perfect alignment the
    tool z equals the valve z, and a valve on a table turned from above has rpy_deg [180, 0, 0]."""

    name: str = _param("str", _MISSING, _SAFE)
    position_m: tuple[float, float, float] = _param("vec", _MISSING, n=3)
    rpy_deg: tuple[float, float, float] = _param("vec", _MISSING, n=3)  # extrinsic X-Y-Z: R = Rz·Ry·Rx


@dataclass(frozen=True, slots=True)
class Case:
    """An initial misalignment, held both as tilt angles and as (n1, n2); one is given, one derived."""

    name: str
    tilt_x0_deg: float
    tilt_y0_deg: float
    n1_0: float
    n2_0: float

    @classmethod
    def from_n(cls, name: str, n1_0: float, n2_0: float) -> Case:
        tilt_x0_deg, tilt_y0_deg = n_to_tilt(n1_0, n2_0)
        return cls(name, tilt_x0_deg, tilt_y0_deg, n1_0, n2_0)

    @classmethod
    def from_tilt(cls, name: str, tilt_x0_deg: float, tilt_y0_deg: float) -> Case:
        n1_0, n2_0 = tilt_to_n(tilt_x0_deg, tilt_y0_deg)
        return cls(name, tilt_x0_deg, tilt_y0_deg, n1_0, n2_0)


@dataclass(frozen=True, slots=True)
class Trial:
    """One run of one case at one valve position."""

    trial_id: str  # unique in the protocol and filesystem-safe
    index: int  # 0-based position in Protocol.trials()
    valve: ValvePosition
    case: Case
    repetition: int  # 0-based
    seed: int  # protocol seed + index

    def meta(self) -> dict[str, object]:
        """This trial's share of the log's "trial" metadata (record.TRIAL_KEYS)."""
        return {
            "trial_id": self.trial_id,
            "valve_position": self.valve.name,
            "tilt_x0_deg": self.case.tilt_x0_deg,
            "tilt_y0_deg": self.case.tilt_y0_deg,
            "n1_0": self.case.n1_0,
            "n2_0": self.case.n2_0,
            "case": self.case.name,
            "repetition": self.repetition,
            "seed": self.seed,
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class Protocol:
    name: str
    description: str
    seed: int
    repetitions: int
    controller: ControllerConfig
    arm: ArmConfig
    safety: SafetyConfig
    sensor: SensorMount
    sim: SimConfig
    valve_positions: tuple[ValvePosition, ...]
    cases: tuple[Case, ...]
    source: str  # the path it was loaded from
    overrides: tuple[str, ...] = ()  # "dotted.key=value" as given, already applied

    def to_dict(self) -> dict[str, Any]:
        """The resolved experiment, every default filled in, [grid] expanded into cases.

        `source` and `overrides` are left out on purpose: they say where the values came from, not what
        they are, so the same experiment hashes the same from any path or route."""
        skip = {"source", "overrides"}
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self) if f.name not in skip}

    def to_json(self) -> str:
        """Canonical JSON: sorted keys, no whitespace."""
        return json.dumps(
            self.to_dict(), sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
        )

    def sha256(self) -> str:
        return hashlib.sha256(self.to_json().encode("utf-8")).hexdigest()

    def trials(self) -> list[Trial]:
        """valve_positions × cases × repetitions, in that nesting order (repetitions innermost)."""
        grid = itertools.product(self.valve_positions, self.cases, range(self.repetitions))
        return [
            Trial(f"{valve.name}_{case.name}_r{rep}", i, valve, case, rep, self.seed + i)
            for i, (valve, case, rep) in enumerate(grid)
        ]


def _plain(value: object) -> object:
    """Dataclasses and tuples to dicts and lists, for JSON."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


# Loading -------------------------------------------------------------------------------------------

_TOP_TABLES = {"controller", "arm", "safety", "sensor", "sim", "valve_positions", "cases", "grid",
               "valve_positions_file"}  # fmt: skip
_CASE_KEYS = ("name", "n1_0", "n2_0", "tilt_x0_deg", "tilt_y0_deg")
_GRID_KEYS = ("tilt_x0_deg", "tilt_y0_deg")


@dataclass(frozen=True, slots=True, kw_only=True)
class _Header:
    name: str = _param("str", _MISSING, _SAFE_STEM)
    description: str = _param("str", "")
    seed: int = _param("int", 0, _ge(0))
    repetitions: int = _param("int", 1, _ge(1))


def read_text(path: str | Path, error: Callable[[str, str, str], Exception] = ProtocolError) -> str:
    """A TOML file's text; `error(source, "", reason)` (ProtocolError, or the caller's, e.g. a sweep's SpecError)
    when it cannot be read or is not UTF-8."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise error(str(path), "", f"not UTF-8 text: {exc}") from exc
    except OSError as exc:
        raise error(str(path), "", f"cannot read: {exc.strerror or exc}") from exc


def read_toml(path: str | Path, error: Callable[[str, str, str], Exception] = ProtocolError) -> dict[str, Any]:
    """A TOML file's table, with `read_text`'s errors and `error(source, "", "invalid TOML: …")`."""
    text = read_text(path, error)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(str(path), "", f"invalid TOML: {exc}") from exc


def load_arm_config(path: str | Path) -> ArmConfig:
    """Only the [arm] table of a protocol file (the tool transform `valve robot teach` needs), checked as usual."""
    raw = read_toml(path)
    return _build(ArmConfig, raw.get("arm", {}), "arm", _Context(str(path), {}))


def load_protocol(path: str | Path, overrides: Iterable[str] = ()) -> Protocol:
    """Read, override and validate a protocol file. Raises ProtocolError on any problem."""
    return loads_protocol(read_text(path), source=str(path), overrides=overrides)


def loads_protocol(text: str, *, source: str = "<string>", overrides: Iterable[str] = ()) -> Protocol:
    """`load_protocol` from TOML text; `source` names it in error messages."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProtocolError(source, "", f"invalid TOML: {exc}") from exc
    overrides = tuple(overrides)
    ctx = _Context(source, {})
    for given in overrides:
        _apply_override(raw, given, ctx)
    return _build_protocol(raw, ctx, overrides)


@dataclass(frozen=True, slots=True)
class _Context:
    source: str
    overrides: dict[str, str]  # normalised dotted key -> the override as given

    def fail(self, key: str, reason: str, value: object = _NO_VALUE) -> ProtocolError:
        given = self._override_of(key)
        if given is not None:
            reason = f"{reason} (from override {given!r})"
        return ProtocolError(self.source, key, reason, value)

    def _override_of(self, key: str) -> str | None:
        key = _normal_key(key)
        for okey, given in self.overrides.items():
            if key == okey or key.startswith(okey + ".") or okey.startswith(key + "."):
                return given
        return None


def _normal_key(key: str) -> str:
    """'cases[2].n1_0' and 'cases.2.n1_0' name the same value."""
    return re.sub(r"\[(\d+)\]", r".\1", key)


def _display_key(parts: list[str]) -> str:
    """['cases', '2', 'n1_0'] -> 'cases[2].n1_0', the way the other messages name array entries."""
    return re.sub(r"\.(\d+)(?=\.|$)", r"[\1]", ".".join(parts))


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


# Overrides -----------------------------------------------------------------------------------------


def _parse_override_value(text: str) -> object:
    """A TOML literal (number, bool, string, array, inline table); anything else is a plain string."""
    try:
        parsed = tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError:
        return text
    return parsed["v"] if set(parsed) == {"v"} else text


def _apply_override(raw: dict[str, Any], given: str, ctx: _Context) -> None:
    key, sep, value_text = given.partition("=")
    key = key.strip()
    parts = _normal_key(key).split(".")
    if not sep or not key or any(not p.strip() for p in parts):
        raise ProtocolError(ctx.source, key, f"override {given!r} must look like dotted.key=value")
    parts = [p.strip() for p in parts]
    ctx.overrides[".".join(parts)] = given
    node: Any = raw
    for depth, part in enumerate(parts):
        here = _display_key(parts[: depth + 1])
        last = depth == len(parts) - 1
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise ctx.fail(here, f"no such entry: the array has {len(node)} (index from 0)")
            index: int | str = int(part)
        elif isinstance(node, dict):
            index = part
            if not last:
                node.setdefault(part, {})  # an unknown table: reported with its key by the validation
        else:
            raise ctx.fail(_display_key(parts[:depth]), "is not a table: cannot set a key inside it")
        if last:
            node[index] = _parse_override_value(value_text.strip())
        else:
            node = node[index]


# Building ------------------------------------------------------------------------------------------


def _check_keys(table: Mapping[str, Any], valid: Iterable[str], prefix: str, ctx: _Context) -> None:
    valid = list(valid)
    for key in table:
        if key in valid:
            continue
        close = difflib.get_close_matches(key, valid, n=1, cutoff=0.6)
        hint = f"did you mean {_join(prefix, close[0])!r}?" if close else "valid keys: " + ", ".join(valid)
        raise ctx.fail(_join(prefix, key), f"unknown key ({hint})")


def _as_table(value: object, key: str, ctx: _Context) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ctx.fail(key, "must be a table", value)
    return value


def _number(value: object, key: str, ctx: _Context) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ctx.fail(key, "must be a number", value)
    if not math.isfinite(value):
        raise ctx.fail(key, "must be finite", value)
    return float(value)


def _coerce(value: object, kind: str, n: int, key: str, ctx: _Context) -> Any:
    if kind == "float":
        return _number(value, key, ctx)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ctx.fail(key, "must be an integer", value)
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise ctx.fail(key, "must be a string", value)
        return value
    if not isinstance(value, list | tuple) or len(value) != n:
        raise ctx.fail(key, f"must be a list of {n} numbers", value)
    return tuple(_number(v, f"{key}[{i}]", ctx) for i, v in enumerate(value))


def _check_rules(value: Any, rules: Iterable[_Rule], key: str, ctx: _Context) -> None:
    items = enumerate(value) if isinstance(value, tuple) else [(None, value)]
    for i, item in items:
        for rule in rules:
            if not rule.test(item):
                raise ctx.fail(key if i is None else f"{key}[{i}]", rule.reason, item)


def _build(cls: type, raw: object, prefix: str, ctx: _Context, extra_keys: Iterable[str] = ()) -> Any:
    """One config dataclass from its TOML table, checking keys, types and rules."""
    table = _as_table(raw, prefix, ctx)
    fields = dataclasses.fields(cls)
    _check_keys(table, [*(f.name for f in fields), *extra_keys], prefix, ctx)
    values: dict[str, Any] = {}
    for f in fields:
        key = _join(prefix, f.name)
        meta = f.metadata
        if meta["kind"] == "table":
            values[f.name] = _build(meta["cls"], table.get(f.name, {}), key, ctx)
            continue
        if f.name not in table:
            if f.default is _MISSING:
                raise ctx.fail(key, "missing (required)")
            values[f.name] = f.default
            continue
        value = _coerce(table[f.name], meta["kind"], meta["n"], key, ctx)
        _check_rules(value, meta["rules"], key, ctx)
        values[f.name] = value
    return cls(**values)


def _array_of_tables(raw: Mapping[str, Any], key: str, ctx: _Context) -> list[Mapping[str, Any]]:
    items = raw.get(key, [])
    if not isinstance(items, list):
        raise ctx.fail(key, f"must be an array of tables ([[{key}]])", items)
    return [_as_table(item, f"{key}[{i}]", ctx) for i, item in enumerate(items)]


def _build_valves(raw: Mapping[str, Any], ctx: _Context, arm: ArmConfig) -> tuple[ValvePosition, ...]:
    if "valve_positions_file" in raw:
        return _valves_from_file(raw, ctx, arm)
    tables = _array_of_tables(raw, "valve_positions", ctx)
    if not tables:
        raise ctx.fail("valve_positions", "at least one [[valve_positions]] is required")
    valves = tuple(_build(ValvePosition, t, f"valve_positions[{i}]", ctx) for i, t in enumerate(tables))
    _check_unique([v.name for v in valves], "valve_positions", ctx)
    return valves


# What `valve robot teach` records beside each pose (runner/lab/teach.py); a protocol checks the tool transform.
_TAUGHT_KEYS = {"taught_utc": "str", "serial": "str", "tool_offset_m": "float", "gripper_yaw_deg": "float"}


def _valves_from_file(raw: Mapping[str, Any], ctx: _Context, arm: ArmConfig) -> tuple[ValvePosition, ...]:
    """`valve_positions_file = "FILE.toml"`, relative to the protocol, instead of [[valve_positions]]."""
    given = raw["valve_positions_file"]
    if "valve_positions" in raw:
        raise ctx.fail("valve_positions_file", "give either valve_positions_file or [[valve_positions]], not both")
    name = _coerce(given, "str", 0, "valve_positions_file", ctx)
    _check_rules(name, [_NONEMPTY], "valve_positions_file", ctx)
    path = Path(ctx.source).parent / name
    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        why = getattr(exc, "strerror", None) or exc
        raise ctx.fail("valve_positions_file", f"cannot read {path}: {why}", name) from exc
    except tomllib.TOMLDecodeError as exc:
        raise ctx.fail("valve_positions_file", f"{path}: invalid TOML: {exc}", name) from exc
    return load_valve_positions(table, source=str(path), arm=arm, expected_from=ctx.source)


def load_valve_positions(
    table: Mapping[str, Any], *, source: str, arm: ArmConfig | None = None, expected_from: str = "the protocol"
) -> tuple[ValvePosition, ...]:
    """The [[valve_positions]] of a valve positions file; errors name the file (`source`) and the key.

    With `arm`, a pose taught with another tool transform than arm's (from `expected_from`) is refused: the
    valve frame was computed from it."""
    fctx = _Context(source, {})
    _check_keys(table, ["valve_positions"], "", fctx)
    tables = _array_of_tables(table, "valve_positions", fctx)
    if not tables:
        raise fctx.fail("valve_positions", "no [[valve_positions]] in the file")
    valves = []
    for i, entry in enumerate(tables):
        key = f"valve_positions[{i}]"
        valves.append(_build(ValvePosition, entry, key, fctx, extra_keys=_TAUGHT_KEYS))
        for k, kind in _TAUGHT_KEYS.items():
            if k not in entry:
                continue
            value = _coerce(entry[k], kind, 0, f"{key}.{k}", fctx)
            want = None if arm is None or kind != "float" else getattr(arm, k)
            if want is not None and abs(value - want) > 1e-9:
                raise fctx.fail(
                    f"{key}.{k}", f"taught with another tool than arm.{k} = {want:g} of {expected_from}: teach the "
                    f"pose again, or correct arm.{k}", value
                )  # fmt: skip
    _check_unique([v.name for v in valves], "valve_positions", fctx)
    return tuple(valves)


def _build_case(table: Mapping[str, Any], index: int, ctx: _Context, *, resolved: bool = False) -> Case:
    """One [[cases]] table. `resolved` (a protocol's `to_dict`, e.g. a log's): a case that gives both its tilts
    and its (n1, n2), as to_dict writes it, keeps all four values as they are (checked as each is)."""
    prefix = f"cases[{index}]"
    _check_keys(table, _CASE_KEYS, prefix, ctx)
    name = table.get("name", f"case{index + 1:02d}")
    name = _coerce(name, "str", 0, f"{prefix}.name", ctx)
    _check_rules(name, [_SAFE], f"{prefix}.name", ctx)
    if resolved and all(k in table for k in _CASE_KEYS):
        values = {k: _coerce(table[k], "float", 0, f"{prefix}.{k}", ctx) for k in _CASE_KEYS[1:]}
        for k, v in values.items():
            _check_rules(v, [_N if k.startswith("n") else _TILT], f"{prefix}.{k}", ctx)
        return Case(name, values["tilt_x0_deg"], values["tilt_y0_deg"], values["n1_0"], values["n2_0"])
    has_n = [k for k in ("n1_0", "n2_0") if k in table]
    has_tilt = [k for k in ("tilt_x0_deg", "tilt_y0_deg") if k in table]
    if has_n and has_tilt:
        raise ctx.fail(prefix, "give either (n1_0, n2_0) or (tilt_x0_deg, tilt_y0_deg), not both")
    given = has_n or has_tilt
    if len(given) != 2:
        pair = "n1_0 and n2_0" if has_n else "tilt_x0_deg and tilt_y0_deg"
        reason = f"needs both {pair}" if given else "needs (n1_0, n2_0) or (tilt_x0_deg, tilt_y0_deg)"
        raise ctx.fail(prefix, reason)
    a, b = (_coerce(table[k], "float", 0, f"{prefix}.{k}", ctx) for k in given)
    for k, v in zip(given, (a, b), strict=True):
        _check_rules(v, [_N if has_n else _TILT], f"{prefix}.{k}", ctx)
    return Case.from_n(name, a, b) if has_n else Case.from_tilt(name, a, b)


def _signed(value: float) -> str:
    return f"{value + 0.0:+g}"  # + 0.0 turns -0.0 into 0.0


def _grid_axis(grid: Mapping[str, Any], key: str, ctx: _Context) -> list[float]:
    values = grid.get(key, [0.0])
    if not isinstance(values, list) or not values:
        raise ctx.fail(f"grid.{key}", "must be a non-empty list of numbers (degrees)", values)
    numbers = [_number(v, f"grid.{key}[{i}]", ctx) for i, v in enumerate(values)]
    for i, v in enumerate(numbers):
        _check_rules(v, [_TILT], f"grid.{key}[{i}]", ctx)
    return numbers


def _build_grid(raw: object, ctx: _Context) -> list[Case]:
    grid = _as_table(raw, "grid", ctx)
    _check_keys(grid, _GRID_KEYS, "grid", ctx)
    if not grid:
        raise ctx.fail("grid", "needs tilt_x0_deg and/or tilt_y0_deg (lists of degrees)")
    xs, ys = (_grid_axis(grid, k, ctx) for k in _GRID_KEYS)
    return [Case.from_tilt(f"tx{_signed(tx)}_ty{_signed(ty)}", tx, ty) for tx in xs for ty in ys]


def _build_cases(raw: Mapping[str, Any], ctx: _Context, *, resolved: bool = False) -> tuple[Case, ...]:
    cases = [_build_case(t, i, ctx, resolved=resolved) for i, t in enumerate(_array_of_tables(raw, "cases", ctx))]
    if "grid" in raw:
        cases += _build_grid(raw["grid"], ctx)
    if not cases:
        raise ctx.fail("cases", "no cases: give [[cases]] and/or a [grid]")
    _check_unique([c.name for c in cases], "cases", ctx)
    return tuple(cases)


def _check_unique(names: list[str], key: str, ctx: _Context) -> None:
    seen: set[str] = set()
    for i, name in enumerate(names):
        if name in seen:
            raise ctx.fail(f"{key}[{i}].name", "duplicate name", name)
        seen.add(name)


def _check_consistency(p: Protocol, ctx: _Context) -> None:
    """Rules that span tables."""
    ids = [t.trial_id for t in p.trials()]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise ctx.fail("cases", f"two trials would share the id {dup!r}: rename a valve position or case")
    if p.arm.max_joint_speed_rad_s > p.safety.max_joint_speed_rad_s:
        raise ctx.fail(
            "arm.max_joint_speed_rad_s",
            f"must be <= safety.max_joint_speed_rad_s ({p.safety.max_joint_speed_rad_s:g}), "
            "or every fast command would trip the safety layer",
            p.arm.max_joint_speed_rad_s,
        )
    c = p.controller
    if c.admittance == "rate-limited" and not c.beta_max > c.beta:
        raise ctx.fail(
            "controller.beta_max",
            f"the rate-limited policy needs beta_max > controller.beta ({c.beta:g})",
            c.beta_max,
        )
    for key in ("min_duration_s", "hold_s"):
        value = getattr(p.controller.stop, key)
        if value > p.controller.duration_s:
            raise ctx.fail(
                f"controller.stop.{key}",
                f"must be <= controller.duration_s ({p.controller.duration_s:g})",
                value,
            )


def _build_protocol(
    raw: Mapping[str, Any], ctx: _Context, overrides: tuple[str, ...], *, resolved: bool = False
) -> Protocol:
    header = _build(_Header, raw, "", ctx, extra_keys=sorted(_TOP_TABLES))
    arm = _build(ArmConfig, raw.get("arm", {}), "arm", ctx)  # before the valve positions, which may check it
    protocol = Protocol(
        name=header.name,
        description=header.description,
        seed=header.seed,
        repetitions=header.repetitions,
        controller=_build(ControllerConfig, raw.get("controller", {}), "controller", ctx),
        arm=arm,
        safety=_build(SafetyConfig, raw.get("safety", {}), "safety", ctx),
        sensor=_build(SensorMount, raw.get("sensor", {}), "sensor", ctx),
        sim=_build(SimConfig, raw.get("sim", {}), "sim", ctx),
        valve_positions=_build_valves(raw, ctx, arm),
        cases=_build_cases(raw, ctx, resolved=resolved),
        source=ctx.source,
        overrides=overrides,
    )
    _check_consistency(protocol, ctx)
    return protocol


# A resolved protocol back from its JSON -------------------------------------------------------------


def protocol_from_dict(data: Mapping[str, Any], *, source: str, overrides: Iterable[str] = ()) -> Protocol:
    """The Protocol that `Protocol.to_dict()` (e.g. a log's "protocol" record) describes, with `overrides`.

    Validated as a protocol file is; a case given with both its tilts and its (n1, n2), as to_dict writes
    it, keeps all four values as they are, so the result hashes the same as the protocol that wrote them.
    Raises ProtocolError naming `source`, the key and the reason."""
    ctx = _Context(source, {})
    raw = json.loads(json.dumps(data))  # a deep copy of plain JSON values
    if not isinstance(raw, dict):
        raise ctx.fail("", "must be a JSON object (a resolved protocol)")
    overrides = tuple(overrides)
    for given in overrides:
        _apply_override(raw, given, ctx)
    return _build_protocol(raw, ctx, overrides, resolved=True)
