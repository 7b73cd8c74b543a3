"""A sweep from spec to DIR: check everything, run the batches that are missing, assemble the results.

    DIR/sweep.json        the spec, its hash, the package version, engine, scheduler, workers, counts, wall time
    DIR/parts/part-NNNNN.parquet   one per batch, written when the batch finishes (atomic)
    DIR/results.parquet   one row per condition (assembled at the end)
    DIR/summary.md, DIR/figures/*.png
    DIR/logs/             --engine trial --keep-logs: each condition's trial log

`--resume` runs only the batches without a part, and refuses a changed spec (its hash, which covers the
resolved protocol) or another engine; the final table is then the uninterrupted run's, row for row.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runner import __version__

from . import design, engine, results
from .executor import BatchTask, LocalExecutor, make_executor, run_task
from .spec import SpecError, SweepSpec

ENGINES = ("batch", "trial")


@dataclass
class SweepObserver:
    """What the CLI shows as the sweep runs (library code does not print)."""

    planned: Callable[[int, int, int], None] = lambda conditions, batches, todo: None
    batch_done: Callable[[int, int, int], None] = lambda batch, done, total: None


@dataclass
class SweepOutcome:
    directory: Path
    counts: dict[str, int]
    conditions: int
    batches: int
    ran_batches: int
    wall_s: float
    sim_s: float
    figures: list[Path] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)


class _Preload:
    """matplotlib imported in a thread of this process while the local pool's workers run the batches, so that
    the report's figures, drawn in processes forked from this one, start with it (1 s, about a tenth of a
    1000-condition sweep on 2 cores, was spent on it after the batches). The thread is joined before any fork."""

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=_import_plotting, name="valve-sweep-preload", daemon=True)
        self._thread.start()

    def join(self) -> None:
        if self._thread is not None:
            self._thread.join()


def _import_plotting() -> None:
    from .figures import preload_plotting  # pandas, in this thread too

    preload_plotting()


def check(spec: SweepSpec, engine_name: str) -> int:
    """Everything that can be refused before a batch runs: every condition's protocol, and what the batch
    engine does not model. Returns the number of conditions."""
    n = design.check_all(spec)
    if engine_name == "batch":
        values = design.design_values(spec)
        seen: set[int] = set()
        for i, v in enumerate(values):
            p = design.make_condition(spec, i, v).protocol
            if id(p) not in seen:
                seen.add(id(p))
                try:
                    engine.check_batchable(p)
                except engine.EngineError as exc:
                    shown = ", ".join(f"{k} = {x!r}" for k, x in v.items())
                    raise SpecError(spec.source, f"condition {i} ({shown})", str(exc)) from None
    return n


def prepare(directory: Path, spec: SweepSpec, engine_name: str, *, resume: bool) -> dict[str, Any]:
    """A new DIR (empty or absent), or, with resume, the DIR of the same spec and engine."""
    directory = Path(directory)
    if resume:
        meta = results.read_sweep_json(directory)
        if meta.get("spec_sha256") != spec.sha256():
            theirs = str(meta.get("spec_sha256"))[:12]
            raise results.ResultsError(f"{directory} holds a sweep of another spec (hash {theirs}, this spec "
                                       f"{spec.sha256()[:12]}): use a new --out, or the same spec")  # fmt: skip
        if meta.get("engine") != engine_name:
            raise results.ResultsError(f"{directory} was run with --engine {meta.get('engine')}: resume it with that")
        return meta
    if directory.exists() and (not directory.is_dir() or any(directory.iterdir())):
        raise results.ResultsError(f"{directory} exists and is not empty: choose a new --out, or --resume it")
    directory.mkdir(parents=True, exist_ok=True)
    return {}


def run_sweep(
    spec: SweepSpec, directory: Path, *, engine_name: str = "batch", workers: int | None = None,
    scheduler: str | None = None, resume: bool = False, keep_logs: bool = False,
    observer: SweepObserver | None = None, fn: Callable[[BatchTask], Any] = run_task,
) -> SweepOutcome:  # fmt: skip
    """Run (or resume) a sweep into `directory`. Raises SpecError, EngineError, ResultsError, ClusterError."""
    obs = observer or SweepObserver()
    directory = Path(directory)
    n = check(spec, engine_name)
    earlier = prepare(directory, spec, engine_name, resume=resume)
    plan = results.batches(n, spec.batch_size)
    done = results.done_batches(directory, plan) if resume else set()
    todo = [b for b in plan if b[0] not in done]
    values = design.design_values(spec)
    schema = results.schema_for(spec, values)
    log_dir = ""
    if engine_name == "trial" and keep_logs:
        (directory / "logs").mkdir(exist_ok=True)
        log_dir = str((directory / "logs").resolve())
    executor = make_executor(workers=workers, scheduler=scheduler, fn=fn)
    plotting = _Preload()
    if isinstance(executor, LocalExecutor):  # only once its workers are forked: a fork must not copy a half import
        executor.started = plotting.start
    meta: dict[str, Any] = {
        "format": results.SWEEP_FORMAT, "name": spec.name, "spec": spec.to_json(), "spec_sha256": spec.sha256(),
        "protocol_sha256": spec.base_protocol().sha256(), "software_version": __version__, "engine": engine_name,
        "kernel": engine.kernel_name() if engine_name == "batch" else "",
        "scheduler": scheduler or "", "executor": executor.description, "workers": executor.workers,
        "hostname": socket.gethostname(), "conditions": n, "batches": len(plan), "batch_size": spec.batch_size,
        "status": "running", "started_unix": time.time(), "runs": [*earlier.get("runs", []), {
            "started_unix": time.time(), "batches": len(todo), "executor": executor.description}],
    }  # fmt: skip
    results.write_sweep_json(directory, meta)
    obs.planned(n, len(plan), len(todo))
    t0 = time.perf_counter()
    finished = len(done)
    try:
        tasks = [BatchTask(spec, b, start, stop, engine_name, log_dir) for b, start, stop in todo]
        for task, rows in executor.run(tasks):
            if results.part_path(directory, task.batch).exists():  # a batch is written once, whatever comes back
                continue
            results.write_part(directory, task.batch, results.table(rows, schema))
            finished += 1
            obs.batch_done(task.batch, finished, len(plan))
    except BaseException:
        executor.close(kill=True)
        meta.update(status="interrupted", wall_s=earlier.get("wall_s", 0.0) + time.perf_counter() - t0)
        results.write_sweep_json(directory, meta)
        raise
    executor.close()
    wall = time.perf_counter() - t0
    table = results.assemble(directory, plan, schema)
    outcomes = table.column("outcome").to_pylist()
    counts = {o: outcomes.count(o) for o in engine.OUTCOMES}
    sim_s = float(sum(v for v in table.column("correction_s").to_pylist() if v is not None))
    total_wall = earlier.get("wall_s", 0.0) + wall
    meta.update(status="finished", wall_s=total_wall, this_run_wall_s=wall, counts=counts, simulated_correction_s=sim_s,
                finished_unix=time.time())  # fmt: skip
    results.write_sweep_json(directory, meta)
    plotting.join()
    from .figures import write_report

    figures = write_report(directory, spec, table, meta, jobs=executor.local_jobs)
    return SweepOutcome(directory, counts, n, len(plan), len(todo), total_wall, sim_s, figures, meta)
