"""Just enough of protobuf's Python message API for the double.

Typed scalar fields (float fields are rounded to float32, as on the wire), nested and repeated message
fields, enums with Name/Value. An unknown field name raises AttributeError and a wrong type raises
TypeError, as protobuf does, so a typo or a numpy scalar in the driver fails in tests, not on the arm.
`SerializeToString` / `ParseFromString` exist so the double can carry an error in a frame's payload, as the
real router does; their encoding is the double's own (JSON), not protobuf's wire format: nothing outside
the double reads it.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterable
from typing import Any, ClassVar

_F32 = struct.Struct("<f")
_RANGES = {"uint32": (0, 2**32 - 1), "int32": (-(2**31), 2**31 - 1), "enum": (-(2**31), 2**31 - 1)}

# Field specs: (kind, message class or None).
FLOAT = ("float", None)
DOUBLE = ("double", None)
UINT32 = ("uint32", None)
INT32 = ("int32", None)
ENUM = ("enum", None)
BOOL = ("bool", None)
STRING = ("string", None)
BYTES = ("bytes", None)


def message(cls: type[Message]) -> tuple[str, type[Message]]:
    return ("message", cls)


def repeated(cls: type[Message]) -> tuple[str, type[Message]]:
    return ("repeated", cls)


def _float32(value: float) -> float:
    return _F32.unpack(_F32.pack(value))[0]


def _check(kind: str, value: Any, where: str) -> Any:
    if kind in ("float", "double"):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TypeError(f"{value!r} has type {type(value).__name__}, but expected one of: int, float ({where})")
        return _float32(float(value)) if kind == "float" else float(value)
    if kind in _RANGES:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{value!r} has type {type(value).__name__}, but expected one of: int ({where})")
        lo, hi = _RANGES[kind]
        if not lo <= value <= hi:
            raise ValueError(f"Value out of range: {value} ({where})")
        return int(value)
    if kind == "bool":
        if not isinstance(value, bool):
            raise TypeError(f"{value!r} has type {type(value).__name__}, but expected one of: bool ({where})")
        return value
    if kind == "string":
        if not isinstance(value, str):
            raise TypeError(f"{value!r} has type {type(value).__name__}, but expected one of: str ({where})")
        return value
    if kind == "bytes":
        if not isinstance(value, bytes):
            raise TypeError(f"{value!r} has type {type(value).__name__}, but expected one of: bytes ({where})")
        return value
    raise AssertionError(kind)


def _default(kind: str, cls: type[Message] | None) -> Any:
    if kind == "message":
        assert cls is not None
        return cls()
    if kind == "repeated":
        assert cls is not None
        return Repeated(cls)
    return {"float": 0.0, "double": 0.0, "bool": False, "string": "", "bytes": b""}.get(kind, 0)


class Message:
    """A protobuf-like message: fields declared in `_FIELDS`, created on first access."""

    __slots__ = ("_values",)
    _FIELDS: ClassVar[dict[str, tuple[str, Any]]] = {}

    def __init__(self, **fields: Any) -> None:
        object.__setattr__(self, "_values", {})
        for name, value in fields.items():
            kind, _ = self._field(name)
            if kind == "message":
                getattr(self, name).CopyFrom(value)
            elif kind == "repeated":
                getattr(self, name).extend(value)
            else:
                setattr(self, name, value)

    @classmethod
    def _field(cls, name: str) -> tuple[str, Any]:
        try:
            return cls._FIELDS[name]
        except KeyError:
            raise AttributeError(f'Protocol message {cls.__name__} has no "{name}" field.') from None

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__"):
            raise AttributeError(name)
        kind, cls = self._field(name)
        values = object.__getattribute__(self, "_values")
        if name not in values:
            values[name] = _default(kind, cls)
        return values[name]

    def __setattr__(self, name: str, value: Any) -> None:
        kind, _ = self._field(name)
        if kind in ("message", "repeated"):
            raise AttributeError(f'Assignment not allowed to field "{name}" in protocol message object.')
        self._values[name] = _check(kind, value, f"{type(self).__name__}.{name}")

    def CopyFrom(self, other: Message) -> None:
        if type(other) is not type(self):
            raise TypeError(f"Parameter to CopyFrom() must be instance of same class: expected {type(self).__name__}")
        object.__setattr__(self, "_values", other._clone()._values)

    def _clone(self) -> Message:
        new = type(self)()
        for name, value in self._values.items():
            if isinstance(value, Message | Repeated):
                value = value._clone()
            new._values[name] = value
        return new

    def __deepcopy__(self, memo: dict) -> Message:
        return self._clone()

    def _as_dict(self) -> dict[str, Any]:
        out = {}
        for name, (kind, _cls) in self._FIELDS.items():
            value = getattr(self, name)
            if kind == "message":
                value = value._as_dict()
            elif kind == "repeated":
                value = [m._as_dict() for m in value]
            out[name] = value
        return out

    def SerializeToString(self) -> bytes:
        def plain(value: Any) -> Any:
            return value.decode("latin-1") if isinstance(value, bytes) else value

        return json.dumps({k: plain(v) for k, v in self._as_dict().items()}).encode()

    def ParseFromString(self, data: bytes) -> None:
        """Only for flat messages of scalars (the double's Error payload)."""
        values = json.loads(data.decode())
        for name, value in values.items():
            if self._field(name)[0] == "bytes":
                value = value.encode("latin-1")
            setattr(self, name, value)

    def __eq__(self, other: object) -> bool:
        return type(other) is type(self) and self._as_dict() == other._as_dict()  # type: ignore[attr-defined]

    __hash__ = None  # type: ignore[assignment]  # mutable, like protobuf messages

    def __repr__(self) -> str:
        inner = ", ".join(f"{k}={v!r}" for k, v in self._values.items())
        return f"{type(self).__name__}({inner})"


class Repeated(list):
    """A repeated message field: `add(**fields)`, `append(msg)` (copies), `extend`, `del field[:]`."""

    __slots__ = ("_type",)

    def __init__(self, message_type: type[Message]) -> None:
        super().__init__()
        self._type = message_type

    def add(self, **fields: Any) -> Any:
        item = self._type(**fields)
        super().append(item)
        return item

    def append(self, item: Any) -> None:
        if not isinstance(item, self._type):
            raise TypeError(f"expected {self._type.__name__}, got {type(item).__name__}")
        super().append(item._clone())

    def extend(self, items: Iterable[Any]) -> None:
        for item in items:
            self.append(item)

    def __setitem__(self, index: Any, value: Any) -> None:
        raise TypeError("does not support assignment")

    def _clone(self) -> Repeated:
        new = Repeated(self._type)
        for item in self:
            list.append(new, item._clone())
        return new


class EnumTypeWrapper:
    """`Base_pb2.ActionEvent.Name(1) == "ACTION_END"`, `.Value("ACTION_END") == 1`."""

    def __init__(self, name: str, values: dict[str, int]) -> None:
        self._name = name
        self._values = dict(values)

    def Name(self, number: int) -> str:
        for key, value in self._values.items():
            if value == number:
                return key
        raise ValueError(f"Enum {self._name} has no name defined for value {number!r}")

    def Value(self, name: str) -> int:
        try:
            return self._values[name]
        except KeyError:
            raise ValueError(f"Enum {self._name} has no value defined for name {name!r}") from None

    def keys(self) -> list[str]:
        return list(self._values)

    def values(self) -> list[int]:
        return list(self._values.values())

    def items(self) -> list[tuple[str, int]]:
        return list(self._values.items())

    def __getattr__(self, name: str) -> int:
        if name.startswith("_"):
            raise AttributeError(name)
        return self.Value(name)
