"""websockets' own connection log (open, closed, keepalive) for the policy server, one line per
event: `ws_log` is the logger the server hands to websockets."""

from __future__ import annotations

import logging

from websockets.exceptions import ConnectionClosed

ws_log = logging.getLogger("robodual.server.websockets")


class _OneLine(logging.Filter):
    """websockets logs a keepalive ping timeout, an ordinary way for a connection to end (the
    client froze, or its network went), as an ERROR "keepalive ping failed" with the traceback of
    the ConnectionClosedError it raised while closing: this makes it one warning line with the
    exception's message. Other records pass unchanged."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if record.getMessage() == "keepalive ping failed" and isinstance(exc, ConnectionClosed):
            record.msg, record.args = "a client stopped answering pings and was disconnected (%s)", (exc,)
            record.levelno, record.levelname = logging.WARNING, "WARNING"
            record.exc_info = record.exc_text = None
        return True


ws_log.addFilter(_OneLine())
