"""Kinova's `kortex_api`, imported lazily, and what to tell the operator when it does not import.

The wheel is not on PyPI and pins `protobuf==3.5.1`, which breaks on Python >= 3.10. Kinova's advice is
to install `protobuf==3.20.3` and `deprecated==1.2.7` first, then the wheel with `--no-deps`. Three things
go wrong in practice, each told apart here: the wheel is missing (ModuleNotFoundError for kortex_api), a
dependency is missing (ModuleNotFoundError for `deprecated` or `google.protobuf`), or protobuf >= 4 is
installed, whose runtime refuses the wheel's old generated code with a TypeError at import.
"""

from __future__ import annotations

import collections
import collections.abc
import importlib
from dataclasses import dataclass
from importlib import metadata
from typing import Any

from drivers.kortex.errors import KortexApiMissingError

WHEEL = "kortex_api-2.6.0.post3-py3-none-any.whl"
PINS = "protobuf==3.20.3 deprecated==1.2.7"
INSTALL_HINT = (
    f"Kinova's Python API is not on PyPI. Download the wheel {WHEEL} from Kinova "
    "(https://github.com/Kinovarobotics/kortex, 'Download links'), then install the dependency pins Kinova "
    "gives and the wheel without its own protobuf==3.5.1 pin, which breaks on Python >= 3.10:\n"
    f"    pip install {PINS}      # or: pip install -e '.[kortex]'\n"
    f"    pip install --no-deps {WHEEL}"
)


@dataclass(frozen=True)
class Api:
    """The parts of `kortex_api` the driver uses, resolved once."""

    TCPTransport: Any
    UDPTransport: Any
    RouterClient: Any
    RouterClientSendOptions: Any
    SessionManager: Any
    BaseClient: Any
    BaseCyclicClient: Any
    DeviceConfigClient: Any
    Session_pb2: Any
    Base_pb2: Any
    BaseCyclic_pb2: Any
    Common_pb2: Any
    Errors_pb2: Any
    KException: Any
    KServerException: Any
    KClientException: Any


def _restore_collections_aliases() -> None:
    # Kinova's examples do this on Python >= 3.10: older protobuf code still looks these up in `collections`.
    for name in ("MutableMapping", "MutableSequence"):
        if not hasattr(collections, name):
            setattr(collections, name, getattr(collections.abc, name))


def dist_version(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "unknown"


def load_kortex_api() -> Api:
    """Import `kortex_api`, or raise KortexApiMissingError whose first line says what is wrong."""
    _restore_collections_aliases()
    mod = importlib.import_module
    messages, stubs = "kortex_api.autogen.messages.", "kortex_api.autogen.client_stubs."
    exceptions = "kortex_api.Exceptions."
    try:
        router = mod("kortex_api.RouterClient")
        return Api(
            TCPTransport=mod("kortex_api.TCPTransport").TCPTransport,
            UDPTransport=mod("kortex_api.UDPTransport").UDPTransport,
            RouterClient=router.RouterClient,
            RouterClientSendOptions=router.RouterClientSendOptions,
            SessionManager=mod("kortex_api.SessionManager").SessionManager,
            BaseClient=mod(stubs + "BaseClientRpc").BaseClient,
            BaseCyclicClient=mod(stubs + "BaseCyclicClientRpc").BaseCyclicClient,
            DeviceConfigClient=mod(stubs + "DeviceConfigClientRpc").DeviceConfigClient,
            Session_pb2=mod(messages + "Session_pb2"),
            Base_pb2=mod(messages + "Base_pb2"),
            BaseCyclic_pb2=mod(messages + "BaseCyclic_pb2"),
            Common_pb2=mod(messages + "Common_pb2"),
            Errors_pb2=mod(messages + "Errors_pb2"),
            KException=mod(exceptions + "KException").KException,
            KServerException=mod(exceptions + "KServerException").KServerException,
            KClientException=mod(exceptions + "KClientException").KClientException,
        )
    except (ImportError, AttributeError, TypeError) as exc:
        raise KortexApiMissingError(f"{_what_failed(exc)}\n{INSTALL_HINT}") from exc


def _what_failed(exc: BaseException) -> str:
    """One line: why kortex_api did not import."""
    missing = exc.name if isinstance(exc, ModuleNotFoundError) else None
    if missing == "kortex_api":
        return "The Kinova Gen3 driver needs Kinova's `kortex_api` wheel, which is not installed."
    if missing is not None and (missing == "deprecated" or missing.startswith("deprecated.")):
        return "`kortex_api` is installed but its dependency `deprecated` is not (Kinova pins deprecated==1.2.7)."
    if missing is not None and missing.split(".")[0] == "google":
        return "`kortex_api` is installed but its dependency `protobuf` is not (Kinova's pin: protobuf==3.20.3)."
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    protobuf = dist_version("protobuf")
    if isinstance(exc, TypeError) or (protobuf[:1].isdigit() and int(protobuf.split(".")[0]) >= 4):
        return (
            f"`kortex_api` does not import with protobuf {protobuf}: its generated code needs protobuf 3.x "
            f"(Kinova's pin: protobuf==3.20.3) ({type(exc).__name__}: {first})"
        )
    return f"`kortex_api` is installed but does not import ({type(exc).__name__}: {first})."
