"""UDP transport of the double (port 10001 only carries BaseCyclic, as on the real arm)."""

import socket

from .TCPTransport import TCPTransport


class UDPTransport(TCPTransport):
    channel = "udp"
    _socket_type = socket.SOCK_DGRAM

    def getMaxTxBufferSize(self) -> int:
        return 65507
