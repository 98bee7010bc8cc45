"""The policy server: the dual runtime behind a websocket a robot process talks to.

One robot session at a time per policy (a second connection gets a `busy` reply); an optional
shared token; every request is validated (keys, dtypes, shapes) and a bad one gets an `error`
reply naming the problem while the session and the server go on. Messages are msgpack
(wire.py), never pickle. The robot drives the clock: each `obs` message is one control tick,
answered with its action while the generalist keeps running in its worker process.

Protocol (each request gets exactly one reply):
    hello {token, protocol}        -> ready {spec} | error | busy
    reset {instruction}            -> ok
    obs {obs: {key: array}, instruction?} -> action {action, tick, age, specialist_ms}
                                            | fault {kind, message}  (hold position)
                                            | error {message}
"""

from __future__ import annotations

import hmac
import logging
import threading
import time
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import serve

from ..runtime.dual_runtime import StaleGeneralistError
from .wire import PROTOCOL_VERSION, WireError, pack, unpack

log = logging.getLogger("robodual.server")

MAX_MESSAGE_BYTES = 64 * 2**20


class BadRequest(ValueError):
    pass


class PolicyStepper:
    """What the server runs per tick: a dual runtime, or any policy's select_action."""

    def __init__(self, policy, runtime=None):
        self.policy, self.runtime = policy, runtime
        self.state_key = "observation.state"
        cfg = getattr(getattr(policy, "specialist", policy), "config", None)
        self.image_size = int(policy.image_size)
        self.spec = {
            "policy_type": "dual" if runtime is not None else type(policy).__name__,
            "action_dim": int(policy.action_dim),
            "state_key": self.state_key,
            "proprio_dim": None if policy.proprio_dim is None else int(policy.proprio_dim),
            "image_keys": list(policy.image_keys),
            "image_size": self.image_size,
            "k_g": getattr(policy, "k_g", None),
            "chunk_size": int(cfg.specialist.chunk_size) if hasattr(cfg, "specialist") else None,
        }
        self.instruction = ""

    def reset(self, instruction: str) -> None:
        self.instruction = instruction
        if self.runtime is not None:
            self.runtime.reset()
        else:
            self.policy.reset()

    def validate(self, obs: Any) -> dict[str, np.ndarray]:
        if not isinstance(obs, dict):
            raise BadRequest("'obs' must be a map of feature key -> array")
        out = {}
        for key in self.spec["image_keys"]:
            x = obs.get(key)
            if not isinstance(x, np.ndarray):
                raise BadRequest(f"obs is missing image {key!r} (uint8 array (H, W, 3))")
            if x.dtype != np.uint8 or x.ndim != 3 or x.shape[-1] != 3:
                raise BadRequest(f"obs[{key!r}] must be a uint8 array (H, W, 3), got {x.dtype} {tuple(x.shape)}")
            out[key] = x.copy()  # arrays off the wire are read-only views of the message
        if self.spec["proprio_dim"] is not None:
            x = obs.get(self.state_key)
            p = self.spec["proprio_dim"]
            if not isinstance(x, np.ndarray) or x.shape != (p,) or x.dtype.kind not in "fiu":
                got = "nothing" if x is None else f"{getattr(x, 'dtype', type(x).__name__)} {getattr(x, 'shape', '')}"
                raise BadRequest(f"obs[{self.state_key!r}] must be a numeric array of shape ({p},), got {got}")
            if not np.all(np.isfinite(x)):
                raise BadRequest(f"obs[{self.state_key!r}] holds NaN or inf")
            out[self.state_key] = x.astype(np.float32)
        return out

    def step(self, obs: dict[str, np.ndarray], instruction: str) -> dict:
        t0 = time.perf_counter()
        if self.runtime is not None:
            action = self.runtime.step(obs, instruction)
            r = self.runtime.records[-1]
            return {"type": "action", "action": np.asarray(action, np.float32), "tick": r.tick, "age": r.age,
                    "specialist_ms": r.specialist_ms}
        action = self.policy.select_action(obs, instruction)
        return {"type": "action", "action": np.asarray(action, np.float32),
                "specialist_ms": (time.perf_counter() - t0) * 1e3}


class PolicyServer:
    def __init__(self, stepper: PolicyStepper, host: str = "127.0.0.1", port: int = 8000, token: str | None = None):
        self.stepper, self.host, self.port, self.token = stepper, host, port, token or None
        self._session = threading.Lock()
        self._server = None

    # -- one connection ------------------------------------------------------------------------
    def _reply(self, ws, msg: dict) -> None:
        ws.send(pack(msg))

    def _handle(self, ws) -> None:
        try:
            if not self._authenticate(ws):
                return
            # Authenticated clients only compete for the session, so a rejected one never holds it.
            if not self._session.acquire(blocking=False):
                self._reply(ws, {"type": "busy", "message": "this policy is serving another robot session"})
                ws.close()
                return
            try:
                self.stepper.reset(self.stepper.instruction)
                self._reply(ws, {"type": "ready", "spec": self.stepper.spec})
                self._session_loop(ws)
            finally:
                self._session.release()
        except ConnectionClosed:
            pass

    def _next(self, ws) -> dict | None:
        """The next message, or None after replying to a malformed one."""
        try:
            return unpack(ws.recv())
        except WireError as e:
            self._reply(ws, {"type": "error", "message": f"malformed message: {e}"})
            return None

    def _authenticate(self, ws) -> bool:
        """Wait for a valid hello; False (connection closed) on a wrong token."""
        while True:
            msg = self._next(ws)
            if msg is None:
                continue
            if msg["type"] != "hello":
                self._reply(ws, {"type": "error", "message": "the first message must be 'hello'"})
                continue
            tok = msg.get("token")
            if self.token is not None and not (isinstance(tok, str) and hmac.compare_digest(tok, self.token)):
                self._reply(ws, {"type": "error", "message": "invalid token"})
                ws.close()
                return False
            if msg.get("protocol") != PROTOCOL_VERSION:
                self._reply(ws, {"type": "error", "message": f"protocol {msg.get('protocol')!r} is not "
                                                             f"supported; this server speaks {PROTOCOL_VERSION}"})
                continue
            return True

    def _session_loop(self, ws) -> None:
        while True:
            msg = self._next(ws)
            if msg is None:
                continue
            kind = msg["type"]
            try:
                self._reply(ws, self._dispatch(kind, msg))
            except BadRequest as e:
                self._reply(ws, {"type": "error", "message": str(e)})
            except StaleGeneralistError as e:
                self._reply(ws, {"type": "fault", "kind": "stale_generalist", "message": str(e)})
            except ConnectionClosed:
                raise
            except Exception as e:  # a bug or a runtime failure: report it, keep serving
                log.exception("request failed")
                self._reply(ws, {"type": "error", "message": f"{type(e).__name__}: {e}"})

    def _dispatch(self, kind: str, msg: dict) -> dict:
        if kind == "reset":
            instruction = msg.get("instruction")
            if not isinstance(instruction, str) or not instruction.strip():
                raise BadRequest("'reset' needs a non-empty string 'instruction'")
            self.stepper.reset(instruction)
            return {"type": "ok"}
        if kind == "obs":
            instruction = msg.get("instruction", self.stepper.instruction)
            if not isinstance(instruction, str) or not instruction.strip():
                raise BadRequest("no instruction: send 'reset' with one first, or 'instruction' with the obs")
            obs = self.stepper.validate(msg.get("obs"))
            return self.stepper.step(obs, instruction)
        if kind == "hello":
            raise BadRequest("already said hello")
        raise BadRequest(f"unknown message type {kind!r}; expected reset or obs")

    # -- the server ----------------------------------------------------------------------------
    def start(self) -> "PolicyServer":
        """Bind and serve in a background thread (port 0 picks a free port; see `.port`)."""
        self._server = serve(self._handle, self.host, self.port, max_size=MAX_MESSAGE_BYTES, compression=None)
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True, name="robodual-server")
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self.start()
        try:
            self._thread.join()
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server = None

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"
