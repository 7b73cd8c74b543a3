"""The record format of a trial log: the one definition shared by the writer and the analysis.

One MCAP file per trial, messages JSON-encoded with a JSON Schema each (Foxglove plots any
numeric field). log_time is integer ns; `t_s` in each message is seconds since the trial's
start on the trial's clock (simulated or monotonic), so a log plots the same either way.

Bump LOG_SCHEMA_VERSION on any change that a reader could notice; adding a field is a minor
change, renaming or removing one is a major change.

A log holds every input the trial's controller read, so that `valve replay` can feed today's code the
same inputs and compare its commands with the logged ones (docs/replay.md):
- the protocol (the "protocol" record) and the trial in it ("trial": trial_id, seed);
- the clock: each tick starts at its /robot/joint_state's log time, and its /loop/timing holds the
  tick's t_s, lateness and compute time (which decide an overrun);
- the arm: the trial reads it in ticks only (/robot/joint_state), and once before the first tick, with
  the valve pose, the sensor mount and the clock's kind (/trial/setup);
- the sensor: the torque a tick uses is the newest /ft/wrench sample written by then (a tick's own
  samples follow its /robot/joint_state, in file order); its health and the operator's stop are
  recorded where they ended the trial (the outcome's reason and "interrupted").
The controller's own state (the stop filter, the admittance policy's references, the integrated
position command, the unwrapped spin angle) starts from fixed values at a known tick and is a function
of these inputs, so it is derived, not logged.

Versions:
- 1.0: the first format.
- 1.1: adds the /trial/setup topic (one message before the first tick: the clock's kind, T_V^R, the sensor
  mount, the arm's joint state the trial planned from) and the outcome key "interrupted"; from 1.1 the
  trial reads its torque from the newest sample it logged (not a newer one that arrived meanwhile) and
  reads the arm only in ticks and once at the start, so every input is in the log. 1.0 logs are read as
  before; replay derives their setup from the protocol and the first tick (exact on the simulated clock).
"""

from __future__ import annotations

from dataclasses import dataclass

LOG_SCHEMA_VERSION = "1.1"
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
TRIAL_SETUP = "/trial/setup"  # one message before the first tick: what the trial runs with beyond the protocol (1.1)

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
# Also in the outcome (1.1): "interrupted", True when an operator's or the session's stop request ended the trial
# (an input from outside the trial, which replay serves at the tick it came), False otherwise.
OUTCOME_INTERRUPTED = "interrupted"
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

# What `valve replay --out DIR` writes beside a log's own topics: the recomputed messages under this prefix
# (e.g. /replay/robot/joint_command, same schema), and a metadata record saying how they were made.
REPLAY_PREFIX = "/replay"
META_REPLAY = "replay"  # mode ("regression" or "what-if"), overrides, tolerance_rad_s, source, software_version
# Clock kinds on /trial/setup.
CLOCK_SIMULATED = "simulated"
CLOCK_WALL = "wall"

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
        Topic(
            TRIAL_SETUP,
            "valve.TrialSetup",
            {
                "t_s": _NUM,
                "clock": _STR,  # CLOCK_SIMULATED or CLOCK_WALL
                "t_valve_in_base": _vec(16),  # T_V^R the law used (eq. 19, 29), row-major 4×4
                "sensor_rotation_in_valve": _vec(9),  # R_S^V of the sensor mount, row-major 3×3
                "sensor_origin_in_valve_m": _vec(3),
                "sensor_sign": _NUM,
                "q_start_rad": _vec(7),  # the arm's joints when the trial planned its moves (before the first tick)
                "qd_start_rad_s": _vec(7),
                "start_t_s": _NUM,  # when that joint state was measured
            },
            "What the trial runs with beyond the protocol, once, before its first tick",
        ),
    )
}
