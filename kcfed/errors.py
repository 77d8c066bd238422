"""kcfed's one exception tree.

::

    KcfedError
    ├── ProtocolError            a message that cannot be accepted (carries a ``reason`` code)
    │   ├── DecodeError          not msgpack, wrong structure, bad array, too large
    │   ├── VersionError         a protocol version this peer does not speak
    │   └── ValidationError      well-formed, but its fields fail validation
    ├── TransportError           the zenoh link failed (cannot connect, session closed)
    ├── DataError (ValueError)   a factory data folder or recording is invalid
    ├── StrategyError            a strategy was misconfigured or cannot be loaded
    └── StateError               the server's state folder is unreadable or inconsistent

Lower errors (pydantic's, msgpack's, zenoh's) are mapped onto this tree at the boundary where
they happen, with ``raise ... from exc``.
"""

from __future__ import annotations

__all__ = [
    "DataError",
    "DecodeError",
    "KcfedError",
    "ProtocolError",
    "StateError",
    "StrategyError",
    "TransportError",
    "ValidationError",
    "VersionError",
]


class KcfedError(Exception):
    """Base of every error kcfed raises on purpose."""


class ProtocolError(KcfedError):
    """A message was rejected. ``reason`` is a short stable code used to count rejections."""

    reason: str = "protocol"

    def __init__(self, message: str, *, reason: str | None = None) -> None:
        super().__init__(message)
        if reason is not None:
            self.reason = reason


class DecodeError(ProtocolError):
    reason = "decode"


class VersionError(ProtocolError):
    reason = "version"


class ValidationError(ProtocolError):
    reason = "validation"


class TransportError(KcfedError):
    """The network link failed."""


class DataError(KcfedError, ValueError):
    """A factory data folder or a recording is invalid; the message names the file."""


class StrategyError(KcfedError):
    """A strategy cannot be built or loaded."""


class StateError(KcfedError):
    """The server's state folder cannot be used."""
