"""The conditions of a sweep: the design's points (grid, sobol, lhs, random), each a protocol and a trial.

Condition i (0..N−1, a stable order) is a pure function of the spec: a grid is the full factorial with the
first axis varying slowest; the sampled designs take `samples` points of scipy.stats.qmc (Sobol', Latin
hypercube) or numpy's generator, seeded by the spec's seed, each axis mapped from [0, 1) (uniformly, log-
uniformly, or, for a list, to one of its values). Condition i runs with the noise seed `seed + i`.
"""

from __future__ import annotations

import itertools
import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocols.schema import Case, Protocol, ProtocolError, Trial

from .spec import CASE_AXES, VALVE_AXIS, SpecError, SweepSpec, override, protocol_for


@dataclass(frozen=True)
class Condition:
    index: int
    values: dict[str, Any]  # axis key -> value
    protocol: Protocol
    trial: Trial


def _unit_points(spec: SweepSpec, dims: int) -> np.ndarray:
    n = spec.samples
    if spec.design == "sobol":
        from scipy.stats import qmc

        with warnings.catch_warnings():  # n need not be a power of 2 (the balance is then a little worse)
            warnings.simplefilter("ignore", UserWarning)
            return qmc.Sobol(dims, scramble=True, seed=spec.seed).random(n)
    if spec.design == "lhs":
        from scipy.stats import qmc

        return qmc.LatinHypercube(dims, seed=spec.seed).random(n)
    return np.random.default_rng(spec.seed).random((n, dims))


def design_values(spec: SweepSpec) -> list[dict[str, Any]]:
    """Every condition's axis values, in condition order."""
    if spec.design == "grid":
        return [dict(zip([a.key for a in spec.axes], combo, strict=True))
                for combo in itertools.product(*(a.values for a in spec.axes))]  # fmt: skip
    u = _unit_points(spec, len(spec.axes))
    out = []
    for row in u.tolist():
        values: dict[str, Any] = {}
        for axis, x in zip(spec.axes, row, strict=True):
            if not axis.sampled:
                values[axis.key] = axis.values[min(int(x * len(axis.values)), len(axis.values) - 1)]
            elif axis.log:
                values[axis.key] = math.exp(math.log(axis.lo) + x * (math.log(axis.hi) - math.log(axis.lo)))
            else:
                values[axis.key] = axis.lo + x * (axis.hi - axis.lo)
            if axis.integer:
                values[axis.key] = round(values[axis.key])
        out.append(values)
    return out


def count(spec: SweepSpec) -> int:
    if spec.design == "grid":
        return math.prod(len(a.values) for a in spec.axes)
    return spec.samples


def make_condition(spec: SweepSpec, index: int, values: dict[str, Any]) -> Condition:
    """Condition `index` with these axis values; SpecError naming them when the protocol refuses the mix."""
    overrides = tuple(override(k, v) for k, v in values.items() if k not in (*CASE_AXES, VALVE_AXIS))
    try:
        protocol = protocol_for(spec, overrides)
    except ProtocolError as exc:
        shown = ", ".join(f"{k} = {v!r}" for k, v in values.items())
        raise SpecError(spec.source, f"condition {index} ({shown})", f"the protocol refuses it: {exc.reason}",
                        ) from None  # fmt: skip
    valves = {v.name: v for v in protocol.valve_positions}
    valve = valves[values[VALVE_AXIS]] if VALVE_AXIS in values else protocol.valve_positions[0]
    first = protocol.cases[0]
    tx = float(values.get("tilt_x0_deg", first.tilt_x0_deg))
    ty = float(values.get("tilt_y0_deg", first.tilt_y0_deg))
    case = Case.from_tilt(f"c{index:05d}", tx, ty)
    trial = Trial(f"{spec.name}-{index:05d}", index, valve, case, 0, spec.seed + index)
    return Condition(index, values, protocol, trial)


def conditions(spec: SweepSpec, start: int = 0, stop: int | None = None) -> list[Condition]:
    """Conditions start..stop−1 (all by default)."""
    values = design_values(spec)
    stop = len(values) if stop is None else stop
    return [make_condition(spec, i, values[i]) for i in range(start, stop)]


def check_all(spec: SweepSpec) -> int:
    """Build every condition once (each distinct protocol is checked by the loader); the number of conditions."""
    values = design_values(spec)
    for i, v in enumerate(values):
        make_condition(spec, i, v)
    return len(values)
