"""The robot side of robodual's policy server (numpy + msgpack + websockets only).

`PolicyClient` talks to `robodual serve`; `wire` is the message format both sides use.
"""

from .client import PolicyBusy, PolicyClient, PolicyConnectionClosed, PolicyFault, PolicyServerError
from .wire import PROTOCOL_VERSION, WireError, pack, unpack

__version__ = "0.1.0"
__all__ = ["PROTOCOL_VERSION", "PolicyBusy", "PolicyClient", "PolicyConnectionClosed", "PolicyFault",
           "PolicyServerError", "WireError", "pack", "unpack"]
