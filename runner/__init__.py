"""valve runner: the CLI, sessions, trials, the control loop, the haptic update law and the MCAP writer."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("valve")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"
