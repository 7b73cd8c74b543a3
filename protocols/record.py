"""The record format of a trial log: the one definition shared by the writer and the analysis.

One MCAP file per trial, messages JSON-encoded with a JSON Schema each (Foxglove plots any
numeric field). log_time is integer ns; `t_s` in each message is seconds since the trial's
start on the trial's clock (simulated or monotonic), so a log plots the same either way.

Bump LOG_SCHEMA_VERSION on any change that a reader could notice; adding a field is a minor
change, renaming or removing one is a major change.
"""

from __future__ import annotations

from dataclasses import dataclass

LOG_SCHEMA_VERSION = "1.0"
# Major versions a reader of this release understands (a minor bump only adds fields).
SUPPORTED_LOG_SCHEMA_MAJORS = ("1",)
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"

# Topics -------------------------------------------------------------------------------------------
CONTROLLER_STATE = "/controller/state"  # one message per control tick
FT_WRENCH = "/ft/wrench"  # every sensor sample, sensor frame
JOINT_STATE = "/robot/joint_state"  # measured joint state, one per tick
JOINT_COMMAND = "/robot/joint_command"  # the command sent to the arm, one per tick
LOOP_TIMING = "/loop/timing"  # period, compute time and lateness of every tick
EVENTS = "/events"  # phase changes, operator prompts, safety trips, messages

# Metadata record names and keys -------------------------------------------------------------------
META_TRIAL = "trial"
META_PROTOCOL = "protocol"  # {"json": <resolved protocol as JSON>, "sha256": <hash>}
TRIAL_KEYS = (
    "trial_id",
    "valve_position",
    "tilt_x0_deg",
    "tilt_y0_deg",
    "n1_0",
    "n2_0",
    "case",
    "repetition",
    "driver",  # "sim" or "hardware"
    "seed",
    "rate_hz",
    "software_version",
    "log_schema_version",
    "started_utc",
)
# Written when the trial ends (a second metadata record, so a truncated log still has "trial").
META_OUTCOME = "outcome"
OUTCOME_KEYS = ("status", "reason", "ticks", "duration_s", "overruns", "finished_utc")
# Provenance the session runner adds to the "trial" record, beside TRIAL_KEYS ("" when unknown).
RUN_KEYS = (
    "hostname",  # the computer that ran the trial
    "git_revision",  # of the source tree, "+dirty" when it had local changes; "" outside a git checkout
    "session",  # the session directory's name
    "attempt",  # 1 for the first run of the trial, 2 for its first re-run by `valve resume`, ...
    "sensor",  # "sim", "netft-sim" (the simulated box on loopback) or "netft"
    "arm_device",  # JSON: the arm driver's describe() (never credentials)
    "sensor_device",  # JSON: the sensor's host, ports, calibration
)

# Event kinds on /events.
EVENT_PHASE = "phase"
EVENT_MESSAGE = "message"
EVENT_PROMPT = "prompt"
EVENT_SAFETY = "safety"
EVENT_LOG = "log"  # a Python logging record (level, logger, message) raised during the trial

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}


def _vec(n: int) -> dict:
    return {"type": "array", "items": _NUM, "minItems": n, "maxItems": n}


@dataclass(frozen=True)
class Topic:
    name: str
    schema_name: str
    fields: dict[str, dict]  # field name -> JSON Schema of the field
    description: str

    def json_schema(self) -> dict:
        return {
            "title": self.schema_name,
            "description": self.description,
            "type": "object",
            "properties": self.fields,
            "required": list(self.fields),
        }


TOPICS: dict[str, Topic] = {
    t.name: t
    for t in (
        Topic(
            CONTROLLER_STATE,
            "valve.ControllerState",
            {
                "t_s": _NUM,
                "theta_rad": _NUM,  # gripper spin angle about z_G (the model's θ), from the commanded spin
                "n1": _NUM,  # misalignment (eq. 1), from the FK-measured gripper pose
                "n2": _NUM,
                "tilt_x_deg": _NUM,  # roll of z_G about the valve's x axis (docs/model.md)
                "tilt_y_deg": _NUM,  # pitch of z_G about the valve's y axis
                "tau_x_nm": _NUM,  # the torque the law used, in {V} (eq. 30)
                "tau_y_nm": _NUM,
                "V": _NUM,  # Lyapunov function ½‖n‖² (eq. 24)
                "V_dot": _NUM,  # nᵀṅ (eq. 25) along the law's ṅ
                "beta": _NUM,  # rotational admittance used this tick, rad/(N·m·s)
                "omega_base_rad_s": _vec(3),  # ω^R (eq. 19)
                "tau_radius_filtered_nm": _NUM,  # ‖τ_xy‖ after the loop's causal low-pass (stop criterion)
                "correction_rate_rad_s": _NUM,  # |ż_G| = β‖τ × z_G‖, bounded by safety.max_correction_rate_deg_s
            },
            "Haptic update law state, one per control tick",
        ),
        Topic(
            FT_WRENCH,
            "valve.Wrench",
            {
                "t_s": _NUM,
                "fx_n": _NUM,
                "fy_n": _NUM,
                "fz_n": _NUM,
                "tx_nm": _NUM,
                "ty_nm": _NUM,
                "tz_nm": _NUM,
                "rdt_sequence": _INT,
                "ft_sequence": _INT,
                "status": _INT,
            },
            "One force/torque sample in the sensor frame",
        ),
        Topic(
            JOINT_STATE,
            "valve.JointState",
            {"t_s": _NUM, "q_rad": _vec(7), "qd_rad_s": _vec(7)},
            "Measured joint positions and velocities",
        ),
        Topic(
            JOINT_COMMAND,
            "valve.JointCommand",
            {"t_s": _NUM, "mode": _STR, "qd_rad_s": _vec(7), "q_rad": _vec(7)},
            "Joint command: the velocity, and the position target it integrates to (sent in position mode)",
        ),
        Topic(
            LOOP_TIMING,
            "valve.LoopTiming",
            {
                "t_s": _NUM,
                "tick": _INT,
                "period_s": _NUM,  # time since the previous tick started
                "compute_s": _NUM,  # time spent in this tick's work
                "lateness_s": _NUM,  # how late the tick started against its schedule
                "overrun": {"type": "boolean"},
            },
            "Timing of one control tick",
        ),
        Topic(
            EVENTS,
            "valve.Event",
            {"t_s": _NUM, "kind": _STR, "phase": _STR, "text": _STR},
            "Phase changes, prompts, safety trips and messages",
        ),
    )
}
