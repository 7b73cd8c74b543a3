"""What an experiment is (the protocol schema and loader) and what it records (`protocols.record`)."""

from protocols.schema import (
    ArmConfig,
    Case,
    ControllerConfig,
    Protocol,
    ProtocolError,
    SafetyConfig,
    SensorMount,
    SimConfig,
    StopConfig,
    Trial,
    ValvePosition,
    load_protocol,
    loads_protocol,
    n_to_tilt,
    tilt_to_n,
)

__all__ = [
    "ArmConfig",
    "Case",
    "ControllerConfig",
    "Protocol",
    "ProtocolError",
    "SafetyConfig",
    "SensorMount",
    "SimConfig",
    "StopConfig",
    "Trial",
    "ValvePosition",
    "load_protocol",
    "loads_protocol",
    "n_to_tilt",
    "tilt_to_n",
]
