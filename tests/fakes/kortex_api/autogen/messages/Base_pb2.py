"""Base.proto: servoing modes, joint speeds, gripper commands, actions and their notifications."""

from typing import ClassVar

from ..._proto import ENUM, FLOAT, STRING, UINT32, EnumTypeWrapper, Message, message, repeated
from .Common_pb2 import NotificationOptions  # Base_pb2.NotificationOptions in Kinova's examples

__all__ = ["NotificationOptions"]

UNSPECIFIED_SERVOING_MODE = 0
SINGLE_LEVEL_SERVOING = 2
LOW_LEVEL_SERVOING = 3
BYPASS_SERVOING = 4
ServoingMode = EnumTypeWrapper(
    "ServoingMode",
    {
        "UNSPECIFIED_SERVOING_MODE": UNSPECIFIED_SERVOING_MODE,
        "SINGLE_LEVEL_SERVOING": SINGLE_LEVEL_SERVOING,
        "LOW_LEVEL_SERVOING": LOW_LEVEL_SERVOING,
        "BYPASS_SERVOING": BYPASS_SERVOING,
    },
)

UNSPECIFIED_GRIPPER_MODE = 0
GRIPPER_FORCE = 1
GRIPPER_SPEED = 2
GRIPPER_POSITION = 3
GripperMode = EnumTypeWrapper(
    "GripperMode",
    {
        "UNSPECIFIED_GRIPPER_MODE": UNSPECIFIED_GRIPPER_MODE,
        "GRIPPER_FORCE": GRIPPER_FORCE,
        "GRIPPER_SPEED": GRIPPER_SPEED,
        "GRIPPER_POSITION": GRIPPER_POSITION,
    },
)

UNSPECIFIED_ACTION_EVENT = 0
ACTION_END = 1
ACTION_ABORT = 2
ACTION_PAUSE = 3
ACTION_START = 4
ACTION_PREPROCESS_START = 5
ACTION_PREPROCESS_ABORT = 6
ACTION_PREPROCESS_END = 7
ACTION_POSTPROCESS_START = 8
ACTION_POSTPROCESS_ABORT = 9
ACTION_POSTPROCESS_END = 10
ACTION_FEEDBACK = 11
ActionEvent = EnumTypeWrapper(
    "ActionEvent",
    {
        "UNSPECIFIED_ACTION_EVENT": UNSPECIFIED_ACTION_EVENT,
        "ACTION_END": ACTION_END,
        "ACTION_ABORT": ACTION_ABORT,
        "ACTION_PAUSE": ACTION_PAUSE,
        "ACTION_START": ACTION_START,
        "ACTION_PREPROCESS_START": ACTION_PREPROCESS_START,
        "ACTION_PREPROCESS_ABORT": ACTION_PREPROCESS_ABORT,
        "ACTION_PREPROCESS_END": ACTION_PREPROCESS_END,
        "ACTION_POSTPROCESS_START": ACTION_POSTPROCESS_START,
        "ACTION_POSTPROCESS_ABORT": ACTION_POSTPROCESS_ABORT,
        "ACTION_POSTPROCESS_END": ACTION_POSTPROCESS_END,
        "ACTION_FEEDBACK": ACTION_FEEDBACK,
    },
)

UNSPECIFIED_ACTION = 0
SEND_TWIST_COMMAND = 1
SEND_WRENCH_COMMAND = 2
SEND_JOINT_SPEEDS = 4
REACH_POSE = 6
REACH_JOINT_ANGLES = 7
ActionType = EnumTypeWrapper(
    "ActionType",
    {
        "UNSPECIFIED_ACTION": UNSPECIFIED_ACTION,
        "SEND_TWIST_COMMAND": SEND_TWIST_COMMAND,
        "SEND_WRENCH_COMMAND": SEND_WRENCH_COMMAND,
        "SEND_JOINT_SPEEDS": SEND_JOINT_SPEEDS,
        "REACH_POSE": REACH_POSE,
        "REACH_JOINT_ANGLES": REACH_JOINT_ANGLES,
    },
)

# Hand guiding (enums/Base/AdmittanceMode.md); SetAdmittance takes an Admittance message.
UNSPECIFIED_ADMITTANCE_MODE = 0
CARTESIAN = 1
JOINT = 2
NULL_SPACE = 3
DISABLED = 4
AdmittanceMode = EnumTypeWrapper(
    "AdmittanceMode",
    {
        "UNSPECIFIED_ADMITTANCE_MODE": UNSPECIFIED_ADMITTANCE_MODE,
        "CARTESIAN": CARTESIAN,
        "JOINT": JOINT,
        "NULL_SPACE": NULL_SPACE,
        "DISABLED": DISABLED,
    },
)

UNSPECIFIED_JOINT_CONSTRAINT = 0
JOINT_CONSTRAINT_DURATION = 1
JOINT_CONSTRAINT_SPEED = 2
JointTrajectoryConstraintType = EnumTypeWrapper(
    "JointTrajectoryConstraintType",
    {
        "UNSPECIFIED_JOINT_CONSTRAINT": UNSPECIFIED_JOINT_CONSTRAINT,
        "JOINT_CONSTRAINT_DURATION": JOINT_CONSTRAINT_DURATION,
        "JOINT_CONSTRAINT_SPEED": JOINT_CONSTRAINT_SPEED,
    },
)


class ServoingModeInformation(Message):
    _FIELDS: ClassVar = {"servoing_mode": ENUM}


class ArmStateInformation(Message):
    _FIELDS: ClassVar = {"active_state": ENUM}  # Common_pb2.ArmState


class ActuatorInformation(Message):
    _FIELDS: ClassVar = {"count": UINT32}


class JointSpeed(Message):
    _FIELDS: ClassVar = {"joint_identifier": UINT32, "value": FLOAT, "duration": UINT32}  # value in deg/s


class JointSpeeds(Message):
    _FIELDS: ClassVar = {"joint_speeds": repeated(JointSpeed), "duration": UINT32}


class Finger(Message):
    _FIELDS: ClassVar = {"finger_identifier": UINT32, "value": FLOAT}


class Gripper(Message):
    _FIELDS: ClassVar = {"finger": repeated(Finger)}


class GripperCommand(Message):
    _FIELDS: ClassVar = {"mode": ENUM, "gripper": message(Gripper), "duration": UINT32}


class RequestedActionType(Message):
    _FIELDS: ClassVar = {"action_type": ENUM}


class ActionHandle(Message):
    _FIELDS: ClassVar = {"identifier": UINT32, "action_type": ENUM, "permission": UINT32}


class JointAngle(Message):
    _FIELDS: ClassVar = {"joint_identifier": UINT32, "value": FLOAT}  # deg


class JointAngles(Message):
    _FIELDS: ClassVar = {"joint_angles": repeated(JointAngle)}


class JointTrajectoryConstraint(Message):
    _FIELDS: ClassVar = {"type": ENUM, "value": FLOAT}


class ConstrainedJointAngles(Message):
    _FIELDS: ClassVar = {"joint_angles": message(JointAngles), "constraint": message(JointTrajectoryConstraint)}


class Action(Message):
    _FIELDS: ClassVar = {
        "handle": message(ActionHandle),
        "name": STRING,
        "application_data": STRING,
        "reach_joint_angles": message(ConstrainedJointAngles),
    }


class ActionList(Message):
    _FIELDS: ClassVar = {"action_list": repeated(Action)}


class ActionNotification(Message):
    # abort_details: an Errors_pb2.SubErrorCodes value, "details if action_event is equal to ACTION_ABORT"
    _FIELDS: ClassVar = {"action_event": ENUM, "handle": message(ActionHandle), "abort_details": UINT32}


class Admittance(Message):
    _FIELDS: ClassVar = {"admittance_mode": ENUM}
