"""valve runner, the top floor: the CLI (cli/), the lab session (lab/), one trial (trial/: phases, loop, law, safety),
the trial logs (log/), the benchmarks (bench/) and the studies (studies/)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("valve")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"
