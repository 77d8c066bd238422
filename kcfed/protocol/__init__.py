"""Wire format and transport: messages, the msgpack tensor codec, key expressions, zenoh link.

This package imports no torch and, of kcfed, only :mod:`kcfed.errors` and :mod:`kcfed.buffers`;
it is the only one that imports ``zenoh``. Its names are imported on first use: ``from
kcfed.protocol import encode`` loads the codec and messages, not zenoh.
"""

from typing import TYPE_CHECKING

from kcfed._lazy import lazy_exports

if TYPE_CHECKING:
    from kcfed.protocol.codec import DEFAULT_MAX_MESSAGE_BYTES, decode, encode
    from kcfed.protocol.keys import DEFAULT_FEDERATION, Keys
    from kcfed.protocol.link import build_config, open_session
    from kcfed.protocol.messages import (
        ALLOWED_DTYPES,
        KCFED_LAYOUT,
        MESSAGE_TYPES,
        PROTOCOL_VERSION,
        DataLayout,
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
    from kcfed.protocol.transport import ClientTransport, Event, ServerTransport
    from kcfed.protocol.zenoh_transport import ZenohClientTransport, ZenohServerTransport

__all__ = [
    "ALLOWED_DTYPES",
    "DEFAULT_FEDERATION",
    "DEFAULT_MAX_MESSAGE_BYTES",
    "KCFED_LAYOUT",
    "MESSAGE_TYPES",
    "PROTOCOL_VERSION",
    "ClientTransport",
    "DataLayout",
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

__getattr__, __dir__ = lazy_exports(__name__, {
    "kcfed.protocol.codec": ("DEFAULT_MAX_MESSAGE_BYTES", "decode", "encode"),
    "kcfed.protocol.keys": ("DEFAULT_FEDERATION", "Keys"),
    "kcfed.protocol.link": ("build_config", "open_session"),
    "kcfed.protocol.messages": (
        "ALLOWED_DTYPES", "KCFED_LAYOUT", "MESSAGE_TYPES", "PROTOCOL_VERSION", "DataLayout",
        "ErrorMsg", "Hello", "Message",
        "ModelResult", "Reply", "Status", "Task", "Welcome", "check_id",
    ),
    "kcfed.protocol.transport": ("ClientTransport", "Event", "ServerTransport"),
    "kcfed.protocol.zenoh_transport": ("ZenohClientTransport", "ZenohServerTransport"),
})
