"""Wire format and transport: messages, the msgpack tensor codec, key expressions, zenoh link.

This package imports neither torch nor any other kcfed package (but :mod:`kcfed.errors`), and it
is the only one that imports ``zenoh``.
"""

from kcfed.protocol.codec import DEFAULT_MAX_MESSAGE_BYTES, decode, encode
from kcfed.protocol.keys import DEFAULT_FEDERATION, Keys
from kcfed.protocol.link import build_config, open_session
from kcfed.protocol.messages import (
    ALLOWED_DTYPES,
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    ErrorMsg,
    Hello,
    Message,
    ModelResult,
    Reply,
    Status,
    Task,
    Welcome,
    check_id,
)
from kcfed.protocol.transport import (
    ClientTransport,
    Event,
    ServerTransport,
    ZenohClientTransport,
    ZenohServerTransport,
)

__all__ = [
    "ALLOWED_DTYPES",
    "DEFAULT_FEDERATION",
    "DEFAULT_MAX_MESSAGE_BYTES",
    "MESSAGE_TYPES",
    "PROTOCOL_VERSION",
    "ClientTransport",
    "ErrorMsg",
    "Event",
    "Hello",
    "Keys",
    "Message",
    "ModelResult",
    "Reply",
    "ServerTransport",
    "Status",
    "Task",
    "Welcome",
    "ZenohClientTransport",
    "ZenohServerTransport",
    "build_config",
    "check_id",
    "decode",
    "encode",
    "open_session",
]
