"""A sweep spec: the TOML file `valve sweep` reads, checked before anything runs.

    name = "tilt-map"
    protocol = "../paper-hardware.toml"   # relative to the spec file (or a shipped protocol's name)
    design = "grid"                       # grid | sobol | lhs | random
    samples = 0                           # conditions of sobol / lhs / random
    seed = 0                              # the sampled designs' generator, and the conditions' noise seeds
    batch_size = 512                      # conditions per batch (parts/part-NNNNN.parquet)
    [axes]
    tilt_x0_deg = { start = -20.0, stop = 20.0, num = 41 }   # grid: an inclusive linspace
    "controller.beta" = [0.1, 0.18, 0.3]                     # any design: explicit values
    "sim.k_n_per_m" = { min = 500.0, max = 3000.0, log = true }  # sobol / lhs / random: a range

Axes: tilt_x0_deg and tilt_y0_deg (the initial misalignment; default: the protocol's first case),
valve_position (names of the protocol's positions; default: its first), or any dotted protocol key. Every
problem (an unknown key, a key the protocol does not have, an empty axis, a value the protocol would refuse)
is a `SpecError` naming the spec file, the axis and the value.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocols import schema
from protocols.schema import Protocol, ProtocolError, loads_protocol, read_toml
from protocols.shipped import shipped_path

DESIGNS = ("grid", "sobol", "lhs", "random")
CASE_AXES = ("tilt_x0_deg", "tilt_y0_deg")
VALVE_AXIS = "valve_position"
SPEC_KEYS = ("name", "description", "protocol", "design", "samples", "seed", "batch_size", "axes")
DEFAULT_BATCH_SIZE = 512  # large enough that numpy's per-call cost is spread thin (docs/performance.md)
MAX_TILT_DEG = 45.0  # the protocol's own limit on an initial misalignment
_SWEEPABLE_TABLES = {"controller": schema.ControllerConfig, "arm": schema.ArmConfig, "safety": schema.SafetyConfig,
                     "sensor": schema.SensorMount, "sim": schema.SimConfig}  # fmt: skip


class SpecError(ValueError):
    """A spec that cannot run; the message names the file, the key (axis) and the value."""

    def __init__(self, source: str, key: str, reason: str, value: object = dataclasses.MISSING) -> None:
        where = key if value is dataclasses.MISSING else f"{key} = {_toml(value)}"
        super().__init__(f"{source}: {where}: {reason}" if where else f"{source}: {reason}")


def _toml(value: object) -> str:
    """A value as TOML writes it (what an override takes)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + " }"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e16:
        return repr(value)
    return json.dumps(value, ensure_ascii=False)


def protocol_keys() -> dict[str, str]:
    """Every dotted protocol key an axis may name, with its kind (float, int, str, vec)."""
    out: dict[str, str] = {}

    def walk(cls: type, prefix: str) -> None:
        for f in dataclasses.fields(cls):
            kind = f.metadata.get("kind")
            if kind == "table":
                walk(f.metadata["cls"], f"{prefix}{f.name}.")
            elif kind:
                out[f"{prefix}{f.name}"] = kind

    for table, cls in _SWEEPABLE_TABLES.items():
        walk(cls, f"{table}.")
    return out


@dataclass(frozen=True)
class Axis:
    """One axis: explicit `values` (a list, or a grid's linspace), or a range [lo, hi] for sampled designs."""

    key: str
    values: tuple[Any, ...] = ()
    lo: float = math.nan
    hi: float = math.nan
    log: bool = False
    integer: bool = False  # a sampled value is rounded (an int protocol key)

    @property
    def sampled(self) -> bool:
        return not self.values


@dataclass(frozen=True)
class SweepSpec:
    source: str  # the spec file, as given
    name: str
    description: str
    design: str
    samples: int
    seed: int
    batch_size: int
    axes: tuple[Axis, ...]
    protocol_source: str  # the protocol file it names, resolved
    protocol_text: str  # its text (workers read no files)
    raw: dict[str, Any]  # the spec table as read

    def base_protocol(self) -> Protocol:
        return protocol_for(self, ())

    def sha256(self) -> str:
        """The spec and the resolved protocol it runs on (not where either lies): what `--resume` insists on."""
        spec = {k: v for k, v in self.raw.items() if k != "protocol"}
        text = json.dumps({"spec": spec, "protocol": self.base_protocol().sha256()}, sort_keys=True,
                          separators=(",", ":"), ensure_ascii=False)  # fmt: skip
        return hashlib.sha256(text.encode("utf-8")).hexdigest()

    def to_json(self) -> dict[str, Any]:
        return {"source": self.source, "protocol_source": self.protocol_source, **self.raw}


_PROTOCOL_CACHE: dict[tuple[str, str, tuple[str, ...]], Protocol] = {}


def protocol_for(spec: SweepSpec, overrides: tuple[str, ...]) -> Protocol:
    """The spec's protocol with `overrides` ("dotted.key=value", TOML values) applied; ProtocolError if refused."""
    key = (spec.protocol_source, spec.protocol_text, overrides)
    if key not in _PROTOCOL_CACHE:
        if len(_PROTOCOL_CACHE) > 4096:
            _PROTOCOL_CACHE.clear()
        _PROTOCOL_CACHE[key] = loads_protocol(spec.protocol_text, source=spec.protocol_source, overrides=overrides)
    return _PROTOCOL_CACHE[key]


def override(key: str, value: object) -> str:
    return f"{key}={_toml(value)}"


def _resolve_protocol(spec_path: Path, given: str) -> Path:
    """The protocol a spec names: a path relative to the spec file, else a shipped protocol's name."""
    path = Path(given) if Path(given).is_absolute() else spec_path.parent / given
    if path.is_file():
        return path
    return shipped_path(given) or path  # else reported as unreadable, with the path tried


SHIPPED_SPECS = Path(schema.__file__).resolve().parent / "sweeps"


def resolve_spec(arg: str | Path) -> Path:
    """SPEC as given when it is a file; else the shipped sweep spec of that name (protocols/sweeps/NAME.toml)."""
    path = Path(arg)
    if path.is_file():
        return path
    return shipped_path(str(arg), SHIPPED_SPECS) or path


def load_spec(path: str | Path) -> SweepSpec:
    """Read and check a spec file; SpecError on any problem (nothing runs before this passes)."""
    source = str(path)
    raw = read_toml(path, SpecError)
    for key in raw:
        if key not in SPEC_KEYS:
            close = difflib.get_close_matches(key, SPEC_KEYS, n=1)
            hint = f"did you mean {close[0]!r}?" if close else "valid keys: " + ", ".join(SPEC_KEYS)
            raise SpecError(source, key, f"unknown key ({hint})")
    name = _typed(raw, "name", str, None, source)
    if not name or not schema._SAFE_NAME.fullmatch(name):
        raise SpecError(source, "name", "must be a filesystem-safe name (letters, digits, '_', '.', '+', '-')", name)
    design = _typed(raw, "design", str, "grid", source)
    if design not in DESIGNS:
        raise SpecError(source, "design", "must be one of " + ", ".join(DESIGNS), design)
    samples = _typed(raw, "samples", int, 0, source)
    seed = _typed(raw, "seed", int, 0, source)
    batch_size = _typed(raw, "batch_size", int, DEFAULT_BATCH_SIZE, source)
    if samples < 0:
        raise SpecError(source, "samples", "must be >= 0", samples)
    if design != "grid" and samples < 1:
        raise SpecError(source, "samples", f"design {design!r} needs samples >= 1 (the number of conditions)", samples)
    if seed < 0:
        raise SpecError(source, "seed", "must be >= 0", seed)
    if not 1 <= batch_size <= 100_000:
        raise SpecError(source, "batch_size", "must be in [1, 100000]", batch_size)
    given = _typed(raw, "protocol", str, None, source)
    protocol_path = _resolve_protocol(Path(path), given)
    try:
        protocol_text = protocol_path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        why = getattr(exc, "strerror", None) or exc
        raise SpecError(source, "protocol", f"cannot read {protocol_path}: {why}", given) from None
    axes_raw = raw.get("axes")
    if not isinstance(axes_raw, dict) or not axes_raw:
        raise SpecError(source, "axes", "needs at least one axis ([axes] with key = values)")
    spec = SweepSpec(source=source, name=name, description=_typed(raw, "description", str, "", source),
                     design=design, samples=samples, seed=seed, batch_size=batch_size, axes=(),
                     protocol_source=str(protocol_path), protocol_text=protocol_text, raw=raw)  # fmt: skip
    try:
        base = spec.base_protocol()
    except ProtocolError as exc:
        raise SpecError(source, "protocol", f"the protocol is refused: {exc}", given) from None
    keys = protocol_keys()

    def check(key: str, value: object) -> None:
        protocol_for(spec, (override(key, value),))

    axes = tuple(_axis(source, key, value, design, base, keys, check) for key, value in axes_raw.items())
    return dataclasses.replace(spec, axes=axes)


def _typed(raw: dict, key: str, kind: type, default: Any, source: str) -> Any:
    if key not in raw:
        if default is None:
            raise SpecError(source, key, "missing (required)")
        return default
    value = raw[key]
    if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise SpecError(source, key, "must be an integer", value)
    if kind is str and not isinstance(value, str):
        raise SpecError(source, key, "must be a string", value)
    return value


def _number(source: str, where: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise SpecError(source, where, "must be a finite number", value)
    return float(value)


def _axis(source: str, key: str, spec: object, design: str, base: Protocol, keys: dict[str, str], check) -> Axis:
    where = f"axes.{key}" if "." not in key else f'axes."{key}"'
    if key in CASE_AXES:
        kind = "float"
    elif key == VALVE_AXIS:
        kind = "name"
    elif key in keys:
        kind = keys[key]
    else:
        close = difflib.get_close_matches(key, [*CASE_AXES, VALVE_AXIS, *keys], n=1, cutoff=0.6)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        axes = "tilt_x0_deg, tilt_y0_deg, valve_position or a dotted protocol key"
        reason = f"the protocol has no key {key!r}{hint}" if "." in key else f"unknown axis{hint}: use {axes}"
        raise SpecError(source, where, reason)
    if isinstance(spec, list):
        if not spec:
            raise SpecError(source, where, "is empty: give at least one value", spec)
        values = tuple(spec)
        axis = Axis(key, values=values)
    elif isinstance(spec, dict):
        axis = _range_axis(source, where, key, spec, design, kind)
    else:
        raise SpecError(source, where, "must be a list of values or a table ({ start, stop, num } for a grid, "
                        "{ min, max } for sobol / lhs / random)", spec)  # fmt: skip
    _check_values(source, where, axis, base, check)
    return axis


def _range_axis(source: str, where: str, key: str, spec: dict, design: str, kind: str) -> Axis:
    if kind not in ("float", "int"):
        raise SpecError(source, where, f"a range needs a numeric key ({key} is a {kind}): list its values", spec)
    if set(spec) <= {"start", "stop", "num"}:
        if design != "grid":
            raise SpecError(source, where, f"{{ start, stop, num }} is a grid axis: design {design!r} takes "
                            "{ min, max } (and log = true)", spec)  # fmt: skip
        missing = [k for k in ("start", "stop", "num") if k not in spec]
        if missing:
            raise SpecError(source, where, f"needs {', '.join(missing)}", spec)
        num = spec["num"]
        if isinstance(num, bool) or not isinstance(num, int) or num < 1:
            raise SpecError(source, where, "num must be an integer >= 1 (an empty axis runs nothing)", spec)
        start, stop = _number(source, where, spec["start"]), _number(source, where, spec["stop"])
        values = [start] if num == 1 else [start + (stop - start) * i / (num - 1) for i in range(num)]
        if kind == "int":
            values = [round(v) for v in values]
        return Axis(key, values=tuple(v + 0.0 if kind == "float" else v for v in values))
    if set(spec) <= {"min", "max", "log"}:
        if design == "grid":
            raise SpecError(source, where, "{ min, max } is for sobol / lhs / random: a grid takes "
                            "{ start, stop, num } or a list", spec)  # fmt: skip
        if "min" not in spec or "max" not in spec:
            raise SpecError(source, where, "needs min and max", spec)
        lo, hi = _number(source, where, spec["min"]), _number(source, where, spec["max"])
        log = spec.get("log", False)
        if not isinstance(log, bool):
            raise SpecError(source, where, "log must be true or false", spec)
        if not lo < hi:
            raise SpecError(source, where, "needs min < max", spec)
        if log and lo <= 0:
            raise SpecError(source, where, "a log-uniform axis needs min > 0", spec)
        return Axis(key, lo=lo, hi=hi, log=log, integer=kind == "int")
    unknown = sorted(set(spec) - {"start", "stop", "num", "min", "max", "log"})
    reason = f"unknown key(s) {', '.join(unknown)}" if unknown else "mixes { start, stop, num } with { min, max }"
    raise SpecError(source, where, reason, spec)


def _check_values(source: str, where: str, axis: Axis, base: Protocol, check) -> None:
    """Each value the axis can take, as the protocol would take it (for a range: both ends)."""
    values = axis.values or ((round(axis.lo), round(axis.hi)) if axis.integer else (axis.lo, axis.hi))
    if axis.key == VALVE_AXIS:
        names = [v.name for v in base.valve_positions]
        for v in values:
            if v not in names:
                raise SpecError(source, where, f"not a valve position of the protocol (it has {', '.join(names)})", v)
        return
    if axis.key in CASE_AXES:
        for v in values:
            if not -MAX_TILT_DEG <= _number(source, where, v) <= MAX_TILT_DEG:
                raise SpecError(source, where, f"must be in [-{MAX_TILT_DEG:g}, {MAX_TILT_DEG:g}] (degrees)", v)
        return
    for v in values:
        try:
            check(axis.key, v)
        except ProtocolError as exc:
            raise SpecError(source, where, exc.reason, v) from None
