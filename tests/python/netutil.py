"""Loopback ports for tests that start peers (MAVLink vehicles, ground stations, QEMU, a Ray head)."""

from __future__ import annotations

import socket


def free_port(kind: str = "udp") -> int:
    """A loopback port nothing was bound to a moment ago (``kind``: "udp" or "tcp").

    The port is released before it is returned, so a peer can bind it; another process could take it in
    between, which on a test machine is rare enough that the tests accept it.
    """
    types = {"udp": socket.SOCK_DGRAM, "tcp": socket.SOCK_STREAM}
    if kind not in types:
        raise ValueError(f"kind must be 'udp' or 'tcp', not {kind!r}")
    with socket.socket(socket.AF_INET, types[kind]) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
