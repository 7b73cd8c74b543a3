"""The connection and the sessions: a TCP router and session (port 10000) for Base, a UDP router and session
(port 10001) for BaseCyclic, as in Kinova's examples.

Connecting is bounded: kortex_api's transports connect a plain socket with no timeout (minutes, on an arm
that is switched off), so the driver sets `connect_timeout_s` on the transport's socket for the connect and
puts it back to blocking after, as the transport's receive thread expects. The one-line error the wheel
prints to stderr on a failed connect is kept out of the terminal (logged at DEBUG); the driver raises
`KortexConnectionError` saying which address and port failed and how.
"""

from __future__ import annotations

import contextlib
import functools
import io
import logging
import socket
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from drivers.kortex.api import Api
from drivers.kortex.config import KortexConfig, KortexCredentials
from drivers.kortex.errors import INVALID_PASSWORD, USER_NOT_FOUND, KortexConnectionError, describe, kortex_codes

log = logging.getLogger("drivers.kortex")


def split_address(address: str, default_port: int) -> tuple[str, int]:
    """'192.168.1.10' or '192.168.1.10:10000' (a forwarded TCP port) -> (host, TCP port)."""
    host, sep, port = address.rpartition(":")
    if not sep:
        return address, default_port
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"KortexArm: {address!r} is not HOST or HOST:PORT (an IPv4 address or a name)")
    return host, int(port)


def unreachable(label: str, what: str, exc: OSError, timeout_s: float) -> str:
    """Why a connect to `label` (host:port) failed, in words an operator can act on."""
    if isinstance(exc, ConnectionRefusedError):
        why = f"connection refused on the {what} port (is this the arm's address, and has the arm finished booting?)"
    elif isinstance(exc, TimeoutError):
        why = f"no answer within {timeout_s:g} s (is the arm switched on and cabled to this computer?)"
    elif isinstance(exc, socket.gaierror):
        why = f"the address does not resolve ({exc.strerror or exc})"
    else:
        why = f"{exc.strerror or exc}" + (f" (errno {exc.errno})" if exc.errno else "")
    return f"cannot reach the Gen3 at {label}: {why}"


@dataclass
class _Channel:
    transport: Any
    router: Any
    session: Any = None


class Link:
    """The TCP and UDP routers and sessions. Credentials live only in the CreateSessionInfo it sends."""

    def __init__(
        self,
        api: Api,
        host: str,
        tcp_port: int,
        credentials: KortexCredentials,
        config: KortexConfig,
        on_connection_timeout: Callable[[], None],
    ) -> None:
        self._api = api
        self._host = host
        self.tcp_port = tcp_port
        self.udp_port = config.udp_port
        self._credentials = credentials
        self._config = config
        self._on_connection_timeout = on_connection_timeout
        self._channels: list[_Channel] = []
        self.base: Any = None
        self.base_cyclic: Any = None
        self.device_config: Any = None

    def open(self) -> None:
        tcp = self._open_channel(self._api.TCPTransport, self.tcp_port, "TCP")
        udp = self._open_channel(self._api.UDPTransport, self.udp_port, "UDP")
        self.base = self._api.BaseClient(tcp.router)
        self.base_cyclic = self._api.BaseCyclicClient(udp.router)
        self.device_config = self._api.DeviceConfigClient(tcp.router)

    def _open_channel(self, transport_cls: Any, port: int, what: str) -> _Channel:
        transport = transport_cls()
        router = self._api.RouterClient(transport, self._on_router_error)
        self._connect(transport, port, what)
        channel = _Channel(transport, router)
        self._channels.append(channel)  # from here on close() undoes it
        try:
            session = self._api.SessionManager(router, connectionTimeoutCallback=self._on_connection_timeout)
        except TypeError:  # older wheels have no callback argument
            session = self._api.SessionManager(router)
        timeout_ms = self._config.rpc_timeout_ms
        label = f"{self._host}:{port}"
        try:
            session.CreateSession(self._session_info(), self._options(timeout_ms))
        except TimeoutError:
            raise KortexConnectionError(
                f"the Gen3 at {label}: the {what} connection opened but CreateSession got no answer within "
                f"{timeout_ms / 1000:g} s (is {self._host} a Kinova arm, and {port} its {what} port?)"
            ) from None
        except Exception as exc:
            codes = kortex_codes(exc)
            if codes is not None and codes[1] in (INVALID_PASSWORD, USER_NOT_FOUND):
                raise KortexConnectionError(
                    f"the Gen3 at {label} refused the login ({describe(exc, self._api.Errors_pb2)}): check the "
                    "credentials (VALVE_KORTEX_USER / VALVE_KORTEX_PASSWORD or the config file)"
                ) from None
            raise KortexConnectionError(
                f"could not open a Kortex session on {label}: {describe(exc, self._api.Errors_pb2)}"
            ) from None
        channel.session = session
        return channel

    def _connect(self, transport: Any, port: int, what: str) -> None:
        """transport.connect, bounded by connect_timeout_s; the wheel's own stderr line goes to the log."""
        sock = getattr(transport, "sock", None)  # both of the wheel's transports make it at construction
        timeout_s = self._config.connect_timeout_s
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.settimeout(timeout_s)
        printed = io.StringIO()
        try:
            with contextlib.redirect_stderr(printed):
                transport.connect(self._host, port)
        except OSError as exc:
            raise KortexConnectionError(unreachable(f"{self._host}:{port}", what, exc, timeout_s)) from exc
        finally:
            if printed.getvalue().strip():
                log.debug("kortex_api, connecting to %s:%d: %s", self._host, port, printed.getvalue().strip())
            if sock is not None:
                with contextlib.suppress(OSError):  # closed by the transport when the connect failed
                    sock.settimeout(None)

    def _session_info(self) -> Any:
        info = self._api.Session_pb2.CreateSessionInfo()
        info.username = self._credentials.username
        info.password = self._credentials.password
        info.session_inactivity_timeout = int(self._config.session_inactivity_timeout_ms)
        info.connection_inactivity_timeout = int(self._config.connection_inactivity_timeout_ms)
        return info

    def _options(self, timeout_ms: float) -> Any:
        options = self._api.RouterClientSendOptions()
        options.timeout_ms = int(timeout_ms)
        return options

    @staticmethod
    def _on_router_error(exc: Exception) -> None:
        log.warning("kortex router error: %s", exc)

    def close(self) -> list[Exception]:
        """Close the sessions and disconnect, UDP first (the reverse of opening); every step is attempted."""
        errors: list[Exception] = []
        for channel in reversed(self._channels):
            steps: list[Callable[[], Any]] = []
            if channel.session is not None:
                steps.append(functools.partial(channel.session.CloseSession, self._options(1000)))
            steps += [functools.partial(channel.router.SetActivationStatus, False), channel.transport.disconnect]
            for step in steps:
                try:
                    step()
                except Exception as exc:
                    errors.append(exc)
        self._channels.clear()
        return errors
