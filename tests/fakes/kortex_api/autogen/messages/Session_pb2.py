"""Session.proto: the login message of a session."""

from typing import ClassVar

from ..._proto import STRING, UINT32, Message


class CreateSessionInfo(Message):
    _FIELDS: ClassVar = {
        "username": STRING,
        "password": STRING,
        "session_inactivity_timeout": UINT32,  # ms
        "connection_inactivity_timeout": UINT32,  # ms
    }
