"""UDP transport of the double (port 10001 only carries BaseCyclic, as on the real arm); no socket."""

from .TCPTransport import TCPTransport


class UDPTransport(TCPTransport):
    channel = "udp"
