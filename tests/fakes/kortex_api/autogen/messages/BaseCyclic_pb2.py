"""BaseCyclic.proto: the 1 kHz command and feedback frames (degrees, deg/s, N·m)."""

from typing import ClassVar

from ..._proto import ENUM, FLOAT, UINT32, Message, message, repeated


class ActuatorCommand(Message):
    _FIELDS: ClassVar = {
        "command_id": UINT32,
        "flags": UINT32,  # 1 = servo enable
        "position": FLOAT,  # deg
        "velocity": FLOAT,  # deg/s
        "torque_joint": FLOAT,  # N·m
        "current_motor": FLOAT,  # A
    }


class Command(Message):
    _FIELDS: ClassVar = {"frame_id": UINT32, "actuators": repeated(ActuatorCommand)}


class ActuatorFeedback(Message):
    _FIELDS: ClassVar = {
        "command_id": UINT32,
        "status_flags": UINT32,
        "jitter_comm": UINT32,
        "position": FLOAT,  # deg, [0, 360)
        "velocity": FLOAT,  # deg/s
        "torque": FLOAT,  # N·m
        "current_motor": FLOAT,
        "voltage": FLOAT,
        "temperature_motor": FLOAT,
        "temperature_core": FLOAT,
        "fault_bank_a": UINT32,
        "fault_bank_b": UINT32,
        "warning_bank_a": UINT32,
        "warning_bank_b": UINT32,
    }


class BaseFeedback(Message):
    _FIELDS: ClassVar = {
        "active_state_connection_identifier": UINT32,
        "active_state": ENUM,  # Common_pb2.ArmState
        "arm_voltage": FLOAT,
        "arm_current": FLOAT,
        "temperature_cpu": FLOAT,
        "temperature_ambient": FLOAT,
        "tool_pose_x": FLOAT,  # m
        "tool_pose_y": FLOAT,
        "tool_pose_z": FLOAT,
        "tool_pose_theta_x": FLOAT,  # deg
        "tool_pose_theta_y": FLOAT,
        "tool_pose_theta_z": FLOAT,
        "fault_bank_a": UINT32,
        "fault_bank_b": UINT32,
        "warning_bank_a": UINT32,
        "warning_bank_b": UINT32,
    }


class Feedback(Message):
    _FIELDS: ClassVar = {
        "frame_id": UINT32,
        "base": message(BaseFeedback),
        "actuators": repeated(ActuatorFeedback),
    }
