"""What a sweep writes in DIR: parts/part-NNNNN.parquet per batch, results.parquet, sweep.json.

A part is written whole or not at all (a temporary file, fsync, rename, fsync of the directory), so a crash
or a SIGKILL loses at most the batches in flight. results.parquet is assembled from the parts at the end, one
row per condition in condition order, each condition exactly once.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from runner.durable import write_atomic

from .metrics import ROW_METRICS
from .spec import SweepSpec

PARTS_DIR = "parts"
RESULTS_FILE = "results.parquet"
SWEEP_FILE = "sweep.json"
SWEEP_FORMAT = 1
# The row after the axis columns (the contract), then what this implementation adds.
FIXED_COLUMNS = ("outcome", "reason", *ROW_METRICS)
EXTRA_COLUMNS = ("seed", "correction_s")


class ResultsError(RuntimeError):
    """DIR cannot be used as asked (the message says why and what to do)."""


def part_path(directory: Path, batch: int) -> Path:
    return Path(directory) / PARTS_DIR / f"part-{batch:05d}.parquet"


def batches(n: int, size: int) -> list[tuple[int, int, int]]:
    """(batch index, first condition, one past the last) covering 0..n−1."""
    return [(b, start, min(n, start + size)) for b, start in enumerate(range(0, n, size))]


def _axis_type(values: list[Any]) -> pa.DataType:
    if all(isinstance(v, bool) for v in values):
        return pa.bool_()
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return pa.int64()
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return pa.float64()
    if all(isinstance(v, list | tuple) for v in values):
        return pa.list_(pa.float64())
    return pa.string()


def schema_for(spec: SweepSpec, axis_values: list[dict[str, Any]]) -> pa.Schema:
    """The table's columns: condition, one per axis (named as the axis key), the row, the extras."""
    fields = [pa.field("condition", pa.int64())]
    for axis in spec.axes:
        fields.append(pa.field(axis.key, _axis_type([v[axis.key] for v in axis_values])))
    fields += [pa.field("outcome", pa.string()), pa.field("reason", pa.string())]
    fields += [pa.field(k, pa.float64()) for k in ROW_METRICS]
    fields += [pa.field("seed", pa.int64()), pa.field("correction_s", pa.float64())]
    return pa.schema(fields)


def table(rows: list[dict[str, Any]], schema: pa.Schema) -> pa.Table:
    columns = {f.name: [r.get(f.name) for r in rows] for f in schema}
    if pa.types.is_string(schema.field("reason").type):
        columns["reason"] = [r or "" for r in columns["reason"]]
    return pa.table(columns, schema=schema)


def write_part(directory: Path, batch: int, part: pa.Table) -> Path:
    path = part_path(directory, batch)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, lambda f: pq.write_table(part, f))
    return path


def done_batches(directory: Path, plan: list[tuple[int, int, int]]) -> set[int]:
    """The batches whose part is on disk and holds exactly its conditions (anything else is run again)."""
    done = set()
    for b, start, stop in plan:
        path = part_path(directory, b)
        if not path.exists():
            continue
        try:
            conditions = pq.read_table(path, columns=["condition"]).column("condition").to_pylist()
        except (OSError, pa.ArrowException):
            continue
        if conditions == list(range(start, stop)):
            done.add(b)
    return done


def assemble(directory: Path, plan: list[tuple[int, int, int]], schema: pa.Schema) -> pa.Table:
    """results.parquet from the parts, in condition order; ResultsError if a condition is missing or repeated."""
    parts = [pq.read_table(part_path(directory, b), schema=schema) for b, _, _ in plan]
    result = pa.concat_tables(parts) if parts else schema.empty_table()
    conditions = result.column("condition").to_pylist()
    expected = list(range(plan[-1][2])) if plan else []
    if conditions != expected:
        raise ResultsError(f"{directory}: the parts do not hold each condition exactly once")
    write_atomic(Path(directory) / RESULTS_FILE, lambda f: pq.write_table(result, f))
    return result


def write_sweep_json(directory: Path, data: dict[str, Any]) -> None:
    text = json.dumps(data, indent=2, sort_keys=True, default=_plain, allow_nan=False) + "\n"
    write_atomic(Path(directory) / SWEEP_FILE, lambda f: f.write(text.encode("utf-8")))


def _plain(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, tuple):
        return list(value)
    return str(value)


def read_sweep_json(directory: Path) -> dict[str, Any]:
    path = Path(directory) / SWEEP_FILE
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ResultsError(f"{directory}: no {SWEEP_FILE}: not a sweep directory (run without --resume)") from None
    except (OSError, ValueError) as exc:
        raise ResultsError(f"{path}: unreadable: {exc}") from None
    if data.get("format") != SWEEP_FORMAT:
        raise ResultsError(f"{path}: sweep format {data.get('format')!r}, this version reads {SWEEP_FORMAT}")
    return data
