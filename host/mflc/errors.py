"""Exception hierarchy of the host: every error the project raises derives from MflcError.

Like python-can's ``CanError`` family: catch :class:`MflcError` for anything this project raises, or a subclass
for one kind. Each message names what is wrong and what to do about it. Errors about bad input values are
also ``ValueError`` (:class:`ConfigError`), so code written against the standard exceptions keeps working.
"""

from __future__ import annotations


class MflcError(Exception):
    """Root of every error raised by mflc and hil_sim."""


class ProtocolError(MflcError):
    """A frame or message could not be decoded or encoded."""


class DecodeError(ProtocolError):
    """Bytes that are not a valid frame or message (bad CRC, bad length, unknown id, bad COBS)."""

    def __init__(self, message: str, code: str = "malformed") -> None:
        super().__init__(message)
        self.code = code


class EncodeError(ProtocolError):
    """A message whose fields do not fit the schema (out of range, too long)."""


class VersionMismatchError(ProtocolError):
    """The peer speaks another protocol version or schema."""


class LinkError(MflcError):
    """A link could not be opened or broke."""


class LinkTimeoutError(LinkError):
    """The peer did not answer in time."""


class SessionLostError(LinkError):
    """The firmware no longer knows this host's session (it restarted, or another host opened one): its tables
    and parameters may be the built-in ones again; handshake and configure it again."""


class TableError(MflcError):
    """A table is malformed or does not match the firmware's expectations."""


class ConfigError(MflcError, ValueError):
    """An experiment file, a configuration or an argument is invalid (the message names the key or value)."""


class TableFullError(TableError):
    """A sparse table would need more records than the firmware's slot holds: the learning stops with this error
    (never a silent loss of an update)."""
