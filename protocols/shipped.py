"""The protocols shipped inside the package, found by name: `valve run paper-table1 --sim` works from a wheel, in any
directory. A PROTOCOL argument that is a file is that file; one that is not is looked up here."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from protocols.schema import ProtocolError

__all__ = ["ShippedProtocol", "resolve_protocol", "shipped_path", "shipped_protocols"]

_HOME = Path(__file__).resolve().parent  # the package's own directory: setuptools ships protocols/*.toml in it


@dataclass(frozen=True, slots=True)
class ShippedProtocol:
    name: str  # the file's stem, which is also its `name`
    description: str
    path: Path


def shipped_protocols() -> list[ShippedProtocol]:
    """Every protocol file at the top of the package, by name (a file that does not parse is listed without one)."""
    out = []
    for path in sorted(_HOME.glob("*.toml"), key=lambda p: p.stem):
        try:
            description = str(tomllib.loads(path.read_text(encoding="utf-8")).get("description", ""))
        except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            description = f"(unreadable: {exc})"
        out.append(ShippedProtocol(path.stem, description, path))
    return out


def shipped_path(name: str, folder: Path = _HOME) -> Path | None:
    """The shipped file `name` (``paper-table1`` or ``paper-table1.toml``) in the package's `folder`; None when
    `name` is a path rather than a bare name, or nothing of that name is shipped."""
    if Path(name).name != name:
        return None
    path = folder / f"{name.removesuffix('.toml')}.toml"
    return path if path.is_file() else None


def resolve_protocol(arg: str | Path) -> Path:
    """``arg`` when it is a file; else the shipped protocol of that name (``paper-table1`` or ``paper-table1.toml``).

    Raises ProtocolError naming ``arg`` and the shipped names when it is neither."""
    path = Path(arg)
    if path.is_file():
        return path
    text = str(arg)
    if path.exists():
        reason = "is not a file"
    else:
        shipped = shipped_path(text)  # a bare name, not a path that is missing
        if shipped is not None:
            return shipped
        reason = "no such file, and no shipped protocol of that name"
    names = ", ".join(p.stem for p in sorted(_HOME.glob("*.toml"), key=lambda p: p.stem)) or "none"
    raise ProtocolError(text, "", f"{reason} (shipped protocols: {names}; `valve protocols` describes them)")
