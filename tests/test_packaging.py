"""valve as a user installs it: a wheel in a fresh venv, run from a directory that is not the repository."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PIP = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]


def test_a_wheel_in_a_fresh_venv_runs_a_shipped_protocol_by_name_from_any_directory(tmp_path: Path) -> None:
    dist, venv, elsewhere = tmp_path / "dist", tmp_path / "venv", tmp_path / "elsewhere"
    # The wheel, built from the source tree with this venv's setuptools (no download).
    subprocess.run([*PIP, "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q", "-w", str(dist), str(ROOT)],
                   check=True, timeout=300)  # fmt: skip
    (wheel,) = dist.glob("valve-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"protocols/paper-table1.toml", "drivers/sim/drake-default.toml"} <= names  # data the code opens
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    subprocess.run([*PIP, "--python", str(python), "install", "--no-deps", "--no-index", "-q", str(wheel)],
                   check=True, timeout=300)  # fmt: skip
    # Its dependencies from this venv (numpy, mcap, typer, ...), appended after the new venv's own site-packages.
    # Only site directories have their .pth files read, so this venv's editable valve stays out of sight.
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                               capture_output=True, text=True, check=True).stdout.strip())  # fmt: skip
    (site / "deps-of-the-test.pth").write_text(sysconfig.get_path("purelib") + "\n")
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}

    def valve(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([str(venv / "bin" / "valve"), *args], cwd=elsewhere, env=env, capture_output=True,
                              text=True, timeout=600)  # fmt: skip

    where = subprocess.run([str(python), "-c", "import runner, protocols; print(runner.__file__, protocols.__file__)"],
                           cwd=elsewhere, env=env, capture_output=True, text=True, check=True).stdout  # fmt: skip
    assert str(ROOT) not in where and str(site) in where, where  # the wheel's code, not the source tree's

    listed = valve("protocols")
    assert listed.returncode == 0, listed.stdout + listed.stderr
    for name in ("paper-table1", "paper-table1-adaptive", "paper-hardware", "paper-hardware-adaptive"):
        assert name in listed.stdout
    ran = valve("run", "paper-table1", "--sim", "--yes", "--limit", "1", "--out", "session",
                "--set", "controller.duration_s=5")  # fmt: skip
    assert ran.returncode == 0, ran.stdout + ran.stderr
    assert [p.name for p in (elsewhere / "session").glob("*.mcap")] == ["sim_case01_r0.mcap"]
    unknown = valve("run", "paper-table2", "--sim", "--yes")
    assert unknown.returncode == 2 and "Traceback" not in unknown.stdout + unknown.stderr
    assert "paper-table2: no such file, and no shipped protocol of that name" in unknown.stdout
    assert "paper-table1-adaptive" in unknown.stdout  # the known names are listed
