"""The sweep and the reanalysis on a real Dask cluster: a scheduler and two worker processes on 127.0.0.1,
started here. The table equals the local run's; a worker lost in the middle of a batch costs a retry, not a
row; without the cluster extra, --scheduler says how to install it."""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from runner.cli import app
from runner.studies.sweep.executor import BatchTask, run_task
from runner.studies.sweep.run import run_sweep
from runner.studies.sweep.spec import load_spec

ROOT = Path(__file__).resolve().parents[1]
RUNNER = CliRunner()
SPEC = """name = "cluster"
protocol = "short.toml"
batch_size = 2
[axes]
tilt_y0_deg = [-10.0, 5.0, 12.0]
"controller.beta" = [0.18, 0.9]
"""


@pytest.fixture(scope="module")
def spec_path(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("spec")
    text = (ROOT / "protocols" / "paper-hardware.toml").read_text(encoding="utf-8")
    (tmp / "short.toml").write_text(text.replace("duration_s = 47.0", "duration_s = 8.0"), encoding="utf-8")
    (tmp / "cluster.toml").write_text(SPEC, encoding="utf-8")
    return tmp / "cluster.toml"


@pytest.fixture(scope="module")
def local(spec_path, tmp_path_factory) -> pd.DataFrame:
    out = tmp_path_factory.mktemp("local") / "sweep"
    run_sweep(load_spec(spec_path), out, workers=1)
    return pq.read_table(out / "results.parquet").to_pandas()


@pytest.fixture(scope="module")
def scheduler():
    distributed = pytest.importorskip("distributed", reason="the cluster extra: pip install -e '.[cluster]'")
    with distributed.LocalCluster(host="127.0.0.1", n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, scheduler_port=0) as cluster:  # fmt: skip
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        yield cluster.scheduler_address


def test_the_sweep_on_the_cluster_gives_the_local_table(spec_path, local, scheduler, tmp_path) -> None:
    out = tmp_path / "sweep"
    result = RUNNER.invoke(app, ["sweep", str(spec_path), "--out", str(out), "--scheduler", scheduler])
    assert result.exit_code == 0, result.output
    remote = pq.read_table(out / "results.parquet").to_pandas()
    assert remote.equals(local)
    meta = (out / "sweep.json").read_text(encoding="utf-8")
    assert scheduler in meta and '"workers": 2' in meta


def _die_once(task: BatchTask, marker: str):
    """Batch 1's first attempt takes its worker process down with it, half way through."""
    if task.batch == 1 and not os.path.exists(marker):
        Path(marker).write_text(str(os.getpid()), encoding="utf-8")
        os._exit(1)
    return run_task(task)


def test_a_lost_worker_s_batch_is_run_again_and_counted_once(spec_path, local, scheduler, tmp_path) -> None:
    marker = tmp_path / "died"
    out = tmp_path / "sweep"
    die_once = functools.partial(_die_once, marker=str(marker))
    outcome = run_sweep(load_spec(spec_path), out, scheduler=scheduler, fn=die_once)
    assert marker.exists()  # a worker did die in batch 1
    remote = pq.read_table(out / "results.parquet").to_pandas()
    assert remote["condition"].tolist() == list(range(6))  # every condition once
    assert remote.equals(local)
    assert outcome.ran_batches == 3 and sorted(p.name for p in (out / "parts").iterdir()) == [
        "part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]


def test_valve_analyze_on_the_cluster_gives_the_local_tables(scheduler, tmp_path) -> None:
    from protocols.schema import load_protocol
    from runner.lab.session import run_sim_trial

    protocol = load_protocol(ROOT / "protocols" / "paper-hardware.toml", ["controller.duration_s=6"])
    for trial in protocol.trials()[:3]:
        run_sim_trial(protocol, trial, str(tmp_path / "logs"))
    here, there = tmp_path / "here", tmp_path / "there"
    assert RUNNER.invoke(app, ["analyze", str(tmp_path / "logs"), "--out", str(here), "--no-figures"]).exit_code == 0
    result = RUNNER.invoke(app, ["analyze", str(tmp_path / "logs"), "--out", str(there), "--no-figures",
                                 "--scheduler", scheduler])  # fmt: skip
    assert result.exit_code == 0, result.output
    a, b = pd.read_csv(here / "trials.csv"), pd.read_csv(there / "trials.csv")
    assert len(a) == 3 and a.equals(b)


@pytest.mark.parametrize("command", ["sweep", "analyze"])
def test_without_the_cluster_extra_scheduler_says_how_to_install_it(spec_path, tmp_path, monkeypatch, command) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # `import distributed` now fails, as without the extra
    args = [str(spec_path)] if command == "sweep" else [str(tmp_path)]
    result = RUNNER.invoke(app, [command, *args, "--out", str(tmp_path / "out"), "--scheduler", "tcp://127.0.0.1:1"])
    assert result.exit_code != 0
    assert "pip install -e '.[cluster]'" in " ".join(result.output.split())
    assert not (tmp_path / "out").exists()
