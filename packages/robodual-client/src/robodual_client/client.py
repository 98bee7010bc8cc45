"""A small client for the robodual policy server; needs only numpy, msgpack and websockets.

    from robodual_client import PolicyClient, PolicyFault
    with PolicyClient("ws://127.0.0.1:8000", token="...") as policy:
        print(policy.spec)                     # what the policy expects
        policy.reset("open the drawer")
        while True:
            try:
                action = policy.act({"observation.state": q, "observation.images.top": rgb})
            except PolicyFault:                # e.g. a stale generalist: hold position, keep sending
                action = hold
"""

from __future__ import annotations

import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from .wire import PROTOCOL_VERSION, pack, unpack


class PolicyServerError(RuntimeError):
    """The server rejected a request (bad token, malformed observation, busy, idle timeout)."""


class PolicyConnectionClosed(PolicyServerError):
    """The server closed the session (e.g. after an idle timeout); its last message says why.
    Reconnect (a new PolicyClient) to start another."""


class PolicyBusy(PolicyServerError):
    """The server is serving another robot session."""


class PolicyFault(RuntimeError):
    """The policy cannot act safely this tick (a stale generalist, a non-finite action): hold position."""

    def __init__(self, kind: str, message: str):
        self.kind = kind
        super().__init__(message)


class PolicyClient:
    def __init__(self, url: str = "ws://127.0.0.1:8000", token: str | None = None, timeout_s: float = 30.0):
        self.url, self.timeout_s = url, timeout_s
        self._connection = connect(url, open_timeout=timeout_s, max_size=None, compression=None)
        self._ws = self._connection.__enter__()
        self._closed = False
        try:
            reply = self._call({"type": "hello", "token": token, "protocol": PROTOCOL_VERSION})
        except BaseException:
            self.close()
            raise
        self.spec: dict = reply["spec"]
        self.last: dict = {}

    def _call(self, msg: dict) -> dict:
        try:
            self._ws.send(pack(msg))
            reply = unpack(self._ws.recv(timeout=self.timeout_s))
        except ConnectionClosed as e:
            raise PolicyConnectionClosed(f"the server closed the connection: {self._last_word() or e}") from e
        kind = reply["type"]
        if kind == "busy":
            raise PolicyBusy(reply.get("message", "the server is busy"))
        if kind == "error":
            raise PolicyServerError(reply.get("message", "error"))
        if kind == "fault":
            raise PolicyFault(reply.get("kind", "fault"), reply.get("message", ""))
        return reply

    def _last_word(self) -> str | None:
        """The message the server sent before closing, if one is still queued."""
        try:
            reply = unpack(self._ws.recv(timeout=0))
        except Exception:
            return None
        return reply.get("message") if isinstance(reply.get("message"), str) else None

    def reset(self, instruction: str) -> None:
        """Start an episode with this instruction."""
        self._call({"type": "reset", "instruction": instruction})

    def act(self, obs: dict[str, np.ndarray], instruction: str | None = None) -> np.ndarray:
        """One control tick: observation (dataset feature keys) -> action."""
        msg = {"type": "obs", "obs": {k: np.asarray(v) for k, v in obs.items()}}
        if instruction is not None:
            msg["instruction"] = instruction
        reply = self._call(msg)
        self.last = reply
        return reply["action"]

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._connection.__exit__(None, None, None)

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
