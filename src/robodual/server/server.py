"""The policy server: the dual runtime behind a websocket a robot process talks to.

One robot session at a time per policy (a second connection gets a `busy` reply); an optional
shared token; every request is validated (keys, dtypes, shapes, value ranges: see
`robodual.policies.guard`) and a bad one gets an `error` reply naming the problem while the
session and the server go on. Messages are msgpack (`robodual_client.wire`), never pickle. The
robot drives the clock: each `obs` message is one control tick, answered with its action while
the generalist keeps running in its worker process.

Protocol (each request gets exactly one reply):
    hello {token, protocol}        -> ready {spec} | error | busy
    reset {instruction}            -> ok
    obs {obs: {key: array}, instruction?} -> action {action, tick, age, specialist_ms}
                                            | fault {kind, message}  (hold position)
                                            | error {message}

What a robot can rely on, and what no client can take from it:
* a connection must say a valid `hello` within `hello_timeout_s` of connecting (the websocket
  handshake included), with messages of at most 64 KiB until then; at most `max_pending` such
  unauthenticated connections are held: one more closes the oldest;
* a wrong token is answered after `auth_failure_delay_s`; `max_auth_failures` wrong tokens from
  one address within `lockout_s` lock that address out for `lockout_s`;
* a session with no request for `idle_timeout_s` is closed, freeing the policy for the next robot;
* failing to accept a connection (e.g. out of file descriptors: EMFILE) is logged and survived;
  the server only stops on shutdown() or on a broken listening socket, and then `serve_forever`
  raises ServerError (the CLI exits non-zero);
* the server pings every connection every `keepalive_s` and disconnects one that has not
  answered a ping within `keepalive_s`, with one warning line in the log;
* an action is never NaN or inf: such a step is answered with a `fault` (kind
  `non_finite_action`) and the policy's aggregation buffer is cleared, so it cannot poison the
  next ticks; states outside the policy's normalisation range are refused before the model.
"""

from __future__ import annotations

import errno
import hmac
import logging
import selectors
import socket
import threading
import time
from collections import Counter, OrderedDict, deque
from typing import Any

import numpy as np
from robodual_client.wire import PROTOCOL_VERSION, WireError, pack, unpack
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import serve

from ..policies import guard
from ..runtime.dual_runtime import StaleGeneralistError
from .net import bind_socket, check_exposure
from .ws_log import ws_log

log = logging.getLogger("robodual.server")

MAX_MESSAGE_BYTES = 64 * 2**20
#: the largest message before a valid hello (a hello is a few bytes)
MAX_HELLO_BYTES = 64 * 2**10
#: messages a connection may send before a valid hello
MAX_PRE_AUTH_MESSAGES = 16

DEFAULT_HELLO_TIMEOUT_S = 10.0
DEFAULT_IDLE_TIMEOUT_S = 60.0
DEFAULT_MAX_PENDING = 16

# accept() errors that mean the listening socket itself is gone: stop (with an error)
_FATAL_ACCEPT_ERRNOS = {errno.EBADF, errno.ENOTSOCK, errno.EINVAL, errno.EOPNOTSUPP, errno.EFAULT}


class BadRequest(ValueError):
    pass


class ServerError(RuntimeError):
    """The server stopped serving because of an error (not because shutdown() was called)."""


class Fault(Exception):
    """This tick cannot be acted on safely: a `fault` reply, the robot holds position."""

    def __init__(self, kind: str, message: str):
        self.kind = kind
        super().__init__(message)


class PolicyStepper:
    """What the server runs per tick: a dual runtime, or any policy's select_action, with the
    checks of `robodual.policies.guard` before and after it."""

    def __init__(self, policy, runtime=None, *, state_margin: float = guard.DEFAULT_STATE_MARGIN,
                 max_instruction_chars: int = guard.MAX_INSTRUCTION_CHARS,
                 max_image_side: int = guard.MAX_IMAGE_SIDE):
        if max_instruction_chars < 1:
            raise ValueError(f"max_instruction_chars must be >= 1, got {max_instruction_chars}")
        if not state_margin >= 0:
            raise ValueError(f"state_margin must be >= 0, got {state_margin}")
        self.policy, self.runtime = policy, runtime
        self.state_margin, self.max_instruction_chars = float(state_margin), int(max_instruction_chars)
        self.max_image_side = int(max_image_side)
        self.state_key = guard.state_key(policy) or "observation.state"
        self.image_size = int(policy.image_size)
        bounds = guard.state_bounds(policy, self.state_margin)
        self.spec = {
            "policy_type": policy.kind,
            "action_dim": int(policy.action_dim),
            "state_key": self.state_key,
            "proprio_dim": None if policy.proprio_dim is None else int(policy.proprio_dim),
            "image_keys": list(policy.image_keys),
            "image_size": self.image_size,
            "k_g": getattr(policy, "k_g", None),
            "chunk_size": int(policy.chunk_size),
            # what validation accepts (see robodual.policies.guard)
            "state_range": None if bounds is None else [bounds[0].tolist(), bounds[1].tolist()],
            "max_image_side": self.max_image_side,
            "max_instruction_chars": self.max_instruction_chars,
        }
        self.instruction = ""
        self.non_finite_actions = 0

    def warm_up(self) -> None:
        """One step on a synthetic observation, then a reset: what loads lazily (the text
        encoder, the generalist worker's first output) loads now, not on the robot's first tick."""
        obs = {k: np.zeros((self.image_size, self.image_size, 3), np.uint8) for k in self.spec["image_keys"]}
        if self.spec["proprio_dim"] is not None:
            # the middle of the training data's range (not of the accepted range, which is
            # unbounded with state_margin = inf)
            rng = guard.state_bounds(self.policy, 0.0)
            mid = (rng[0] + rng[1]) / 2 if rng is not None else np.zeros(self.spec["proprio_dim"])
            obs[self.state_key] = mid.astype(np.float32)
        self.reset("warm up")
        try:
            self.step(self.validate(obs), "warm up")
        finally:
            self.reset("")

    def reset(self, instruction: str) -> None:
        self.instruction = instruction
        if self.runtime is not None:
            self.runtime.reset()
        else:
            self.policy.reset()

    def check_instruction(self, instruction: Any) -> str:
        try:
            return guard.check_instruction(instruction, self.max_instruction_chars)
        except ValueError as e:
            raise BadRequest(str(e)) from None

    def validate(self, obs: Any) -> dict[str, np.ndarray]:
        if not isinstance(obs, dict):
            raise BadRequest("'obs' must be a map of feature key -> array")
        for key in self.spec["image_keys"]:  # msgpack gives arrays; anything else is refused
            if key in obs and not isinstance(obs[key], np.ndarray):
                raise BadRequest(f"obs[{key!r}] must be a uint8 array (H, W, 3), got {type(obs[key]).__name__}")
        try:
            guard.check_observation(self.policy, obs, state_margin=self.state_margin,
                                    max_image_side=self.max_image_side)
        except ValueError as e:
            raise BadRequest(str(e)) from None
        out = {key: obs[key].copy() for key in self.spec["image_keys"]}  # wire arrays are read-only views
        if self.spec["proprio_dim"] is not None:
            out[self.state_key] = np.asarray(obs[self.state_key]).astype(np.float32)
        return out

    def step(self, obs: dict[str, np.ndarray], instruction: str) -> dict:
        t0 = time.perf_counter()
        try:
            if self.runtime is not None:
                action = guard.check_action(self.runtime.step(obs, instruction))
                r = self.runtime.records[-1]
                return {"type": "action", "action": action, "tick": r.tick, "age": r.age,
                        "specialist_ms": r.specialist_ms}
            action = guard.check_action(self.policy.select_action(obs, instruction))
            return {"type": "action", "action": action, "specialist_ms": (time.perf_counter() - t0) * 1e3}
        except guard.NonFiniteActionError as e:
            # What the bad chunk left in the aggregation buffer must not reach the next ticks.
            guard.discard_history(self.runtime if self.runtime is not None else self.policy)
            self.non_finite_actions += 1
            raise Fault("non_finite_action", str(e)) from None


def _peer_ip(ws) -> str:
    try:
        return str(ws.remote_address[0])
    except Exception:
        return "?"


def _hangup(sock: socket.socket) -> None:
    """Make a connection's own thread see EOF (it closes the socket itself)."""
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass


def _set_max_message(ws, n: int) -> None:
    proto = ws.protocol
    if hasattr(proto, "max_message_size"):  # websockets >= 14
        proto.max_message_size = n
    else:
        proto.max_size = n


class PolicyServer:
    """`serve_forever()` serves in the calling thread until `shutdown()` (from another thread or a
    signal handler); `start()` serves in a background thread (tests, notebooks). `sock`: an
    already listening socket (see `net.bind_socket`), else host:port is bound on start (port 0:
    a free one, see `.port`). A host other than loopback needs a token unless
    `insecure_no_token`. The timeouts and limits are described in the module docstring."""

    def __init__(self, stepper: PolicyStepper, host: str = "127.0.0.1", port: int = 8000, token: str | None = None,
                 *, sock: socket.socket | None = None, hello_timeout_s: float = DEFAULT_HELLO_TIMEOUT_S,
                 idle_timeout_s: float | None = DEFAULT_IDLE_TIMEOUT_S, max_pending: int = DEFAULT_MAX_PENDING,
                 auth_failure_delay_s: float = 0.5, max_auth_failures: int = 5, lockout_s: float = 60.0,
                 keepalive_s: float = 20.0, insecure_no_token: bool = False):
        self.stepper, self.host, self.port, self.token = stepper, host, port, token or None
        check_exposure(host, self.token, insecure_no_token)
        if not hello_timeout_s > 0:
            raise ValueError(f"hello_timeout_s must be > 0, got {hello_timeout_s}")
        if idle_timeout_s is not None and not idle_timeout_s > 0:
            raise ValueError(f"idle_timeout_s must be > 0 (or None: no idle timeout), got {idle_timeout_s}")
        if not keepalive_s > 0:
            raise ValueError(f"keepalive_s must be > 0, got {keepalive_s}")
        if max_pending < 1 or max_auth_failures < 1:
            raise ValueError("max_pending and max_auth_failures must be >= 1")
        self.hello_timeout_s, self.idle_timeout_s = float(hello_timeout_s), idle_timeout_s
        self.keepalive_s = float(keepalive_s)
        self.max_pending, self.max_auth_failures = int(max_pending), int(max_auth_failures)
        self.auth_failure_delay_s, self.lockout_s = float(auth_failure_delay_s), float(lockout_s)
        self._token = None if self.token is None else self.token.encode("utf-8", "surrogatepass")
        self._sock = sock
        if sock is not None:
            self.port = sock.getsockname()[1]
        self._session = threading.Lock()
        self._lock = threading.Lock()
        self._pending: OrderedDict[socket.socket, float] = OrderedDict()  # unauthenticated -> deadline
        self._failures: dict[str, deque] = {}
        self._locked_until: dict[str, float] = {}
        self._ws_server = None
        self._wake_r = self._wake_w = None
        self._thread: threading.Thread | None = None
        self._loop_thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._done = threading.Event()
        self._done.set()
        self._last_accept_log = 0.0
        self.counts: Counter = Counter()  # accepted, accept_errors, evicted, hello_timeouts, ...
        self.error: BaseException | None = None

    # -- one connection ------------------------------------------------------------------------
    def _reply(self, ws, msg: dict) -> None:
        ws.send(pack(msg))

    def _count(self, what: str, n: int = 1) -> None:
        with self._lock:
            self.counts[what] += n

    def _handle(self, ws) -> None:
        sock = getattr(ws, "socket", None)
        try:
            if not self._authenticate(ws, sock):
                return
            with self._lock:
                self._pending.pop(sock, None)  # authenticated: no longer counts against max_pending
            _set_max_message(ws, MAX_MESSAGE_BYTES)
            # Authenticated clients only compete for the session, so a rejected one never holds it.
            if not self._session.acquire(blocking=False):
                self._reply(ws, {"type": "busy", "message": "this policy is serving another robot session"})
                return
            try:
                self._count("sessions")
                self.stepper.reset(self.stepper.instruction)
                self._reply(ws, {"type": "ready", "spec": self.stepper.spec})
                self._session_loop(ws)
            finally:
                self._session.release()
        except ConnectionClosed:
            pass

    def _error_and_close(self, ws, message: str) -> bool:
        """The last word to a connection: once the handler returns (and the session, if any, is
        released) websockets closes it."""
        self._reply(ws, {"type": "error", "message": message})
        return False

    def _authenticate(self, ws, sock) -> bool:
        """Wait for a valid hello (before the connection's deadline); False: the connection was
        refused and closed."""
        with self._lock:
            deadline = self._pending.get(sock) if sock is not None else time.monotonic() + self.hello_timeout_s
        if deadline is None:  # already evicted to make room for a newer connection
            return False
        ip = _peer_ip(ws)
        for _ in range(MAX_PRE_AUTH_MESSAGES):
            try:
                raw = ws.recv(timeout=max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                self._count("hello_timeouts")
                return self._error_and_close(ws, f"no valid hello within {self.hello_timeout_s:g} s")
            try:
                msg = unpack(raw)
            except WireError as e:
                self._reply(ws, {"type": "error", "message": f"malformed message: {e}"})
                continue
            if msg["type"] != "hello":
                self._reply(ws, {"type": "error", "message": "the first message must be 'hello'"})
                continue
            wait = self._lockout_remaining(ip)
            if wait > 0:
                return self._error_and_close(ws, f"too many wrong tokens from {ip}: locked out, try again in "
                                                 f"{wait:.0f} s")
            tok = msg.get("token")
            if self._token is not None and not (
                    isinstance(tok, str) and hmac.compare_digest(tok.encode("utf-8", "surrogatepass"), self._token)):
                self._auth_failed(ip)
                self._stop.wait(self.auth_failure_delay_s)  # slows guessing; shutdown() cuts it short
                return self._error_and_close(ws, "invalid token")
            proto = msg.get("protocol")
            if type(proto) is not int or proto != PROTOCOL_VERSION:
                self._reply(ws, {"type": "error", "message": f"protocol {proto!r} is not supported; this server "
                                                             f"speaks {PROTOCOL_VERSION} (an integer)"})
                continue
            return True
        return self._error_and_close(ws, f"no valid hello in {MAX_PRE_AUTH_MESSAGES} messages")

    def _lockout_remaining(self, ip: str) -> float:
        with self._lock:
            return max(0.0, self._locked_until.get(ip, 0.0) - time.monotonic())

    def _auth_failed(self, ip: str) -> None:
        now = time.monotonic()
        with self._lock:
            self.counts["auth_failures"] += 1
            q = self._failures.setdefault(ip, deque())
            q.append(now)
            while q and q[0] < now - self.lockout_s:
                q.popleft()
            if len(q) >= self.max_auth_failures:
                q.clear()
                self._locked_until[ip] = now + self.lockout_s
                self.counts["lockouts"] += 1
                log.warning("%d wrong tokens from %s: locked out for %g s", self.max_auth_failures, ip, self.lockout_s)
            if len(self._failures) > 4096 or len(self._locked_until) > 4096:  # bounded bookkeeping
                self._failures = {k: v for k, v in self._failures.items() if v and v[-1] >= now - self.lockout_s}
                self._locked_until = {k: t for k, t in self._locked_until.items() if t > now}

    def _session_loop(self, ws) -> None:
        while True:
            try:
                raw = ws.recv(timeout=self.idle_timeout_s)
            except TimeoutError:
                self._count("idle_timeouts")
                self._error_and_close(ws, f"no request for {self.idle_timeout_s:g} s: the session is closed "
                                          f"(reconnect to start another)")
                return
            try:
                msg = unpack(raw)
            except WireError as e:
                self._reply(ws, {"type": "error", "message": f"malformed message: {e}"})
                continue
            self._count("requests")
            try:
                self._reply(ws, self._dispatch(msg["type"], msg))
            except BadRequest as e:
                self._reply(ws, {"type": "error", "message": str(e)})
            except StaleGeneralistError as e:
                self._reply(ws, {"type": "fault", "kind": "stale_generalist", "message": str(e)})
            except Fault as e:
                self._reply(ws, {"type": "fault", "kind": e.kind, "message": str(e)})
            except ConnectionClosed:
                raise
            except Exception as e:  # a bug or a runtime failure: report it, keep serving
                log.exception("request failed")
                self._reply(ws, {"type": "error", "message": f"{type(e).__name__}: {e}"})

    def _dispatch(self, kind: str, msg: dict) -> dict:
        if kind == "reset":
            if not isinstance(msg.get("instruction"), str) or not msg["instruction"].strip():
                raise BadRequest("'reset' needs a non-empty string 'instruction'")
            self.stepper.reset(self.stepper.check_instruction(msg["instruction"]))
            return {"type": "ok"}
        if kind == "obs":
            instruction = msg.get("instruction", self.stepper.instruction)
            if not isinstance(instruction, str) or not instruction.strip():
                raise BadRequest("no instruction: send 'reset' with one first, or 'instruction' with the obs")
            instruction = self.stepper.check_instruction(instruction)
            obs = self.stepper.validate(msg.get("obs"))
            return self.stepper.step(obs, instruction)
        if kind == "hello":
            raise BadRequest("already said hello")
        raise BadRequest(f"unknown message type {kind!r}; expected reset or obs")

    # -- accepting connections -----------------------------------------------------------------
    def _accept(self, listener: socket.socket):
        """One accept() (a seam for tests)."""
        return listener.accept()

    def _accept_ready(self, listener: socket.socket) -> None:
        for _ in range(64):  # what the backlog holds, a bounded batch at a time
            try:
                conn, addr = self._accept(listener)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:
                if self._stop.is_set():
                    return
                if e.errno in _FATAL_ACCEPT_ERRNOS:
                    raise ServerError(f"the listening socket failed: {e}") from e
                self._accept_failed(e)
                return
            self._admit(conn, addr)

    def _accept_failed(self, e: BaseException) -> None:
        """Out of file descriptors, memory or threads: log it, free the oldest unauthenticated
        connection, wait a moment, go on."""
        self._count("accept_errors")
        now = time.monotonic()
        if now - self._last_accept_log >= 5.0:
            self._last_accept_log = now
            log.warning("accept failed (%s; %d times so far): closing the oldest unauthenticated connection and "
                        "going on", e, self.counts["accept_errors"])
        # An evicted connection frees its descriptors as soon as its thread closes it: retry soon.
        self._stop.wait(0.005 if self._evict_oldest() else 0.05)

    def _evict_oldest(self) -> bool:
        with self._lock:
            if not self._pending:
                return False
            old, _ = self._pending.popitem(last=False)
            self.counts["evicted"] += 1
        _hangup(old)
        return True

    def _admit(self, conn: socket.socket, addr) -> None:
        evicted = []
        with self._lock:
            self.counts["accepted"] += 1
            while len(self._pending) >= self.max_pending:
                evicted.append(self._pending.popitem(last=False)[0])
                self.counts["evicted"] += 1
            self._pending[conn] = time.monotonic() + self.hello_timeout_s
        for old in evicted:
            _hangup(old)
        srv = self._ws_server
        thread = threading.Thread(target=self._connection, args=(srv, conn, addr), daemon=True,
                                  name="robodual-connection")
        threads = getattr(srv, "handler_threads", None)  # websockets' shutdown() waits for these
        if threads is not None:
            with srv.lock:
                threads.add(thread)
        try:
            thread.start()
        except RuntimeError as e:  # can't start a new thread
            if threads is not None:
                with srv.lock:
                    threads.discard(thread)
            with self._lock:
                self._pending.pop(conn, None)
            conn.close()
            self._accept_failed(e)

    def _connection(self, srv, conn: socket.socket, addr) -> None:
        try:
            srv.handler(conn, addr)  # websockets: handshake, then self._handle; closes the socket
        finally:
            with self._lock:
                self._pending.pop(conn, None)

    # -- the server ----------------------------------------------------------------------------
    def _prepare(self) -> None:
        if not self._done.is_set():
            raise RuntimeError("the server is already serving")
        if self._stop.is_set():
            raise RuntimeError("the server was shut down; make a new one")
        if self._sock is None:
            self._sock = bind_socket(self.host, self.port)
        self.port = self._sock.getsockname()[1]
        self._ws_server = serve(self._handle, sock=self._sock, max_size=MAX_HELLO_BYTES, max_queue=4,
                                compression=None, open_timeout=self.hello_timeout_s,
                                close_timeout=min(5.0, self.keepalive_s), ping_interval=self.keepalive_s,
                                ping_timeout=self.keepalive_s, logger=ws_log)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._done.clear()

    def _run(self) -> None:
        self._loop_thread = threading.current_thread()
        srv = self._ws_server
        listener = srv.socket
        sel = selectors.DefaultSelector()
        try:
            listener.setblocking(False)
            sel.register(listener, selectors.EVENT_READ)
            sel.register(self._wake_r, selectors.EVENT_READ)
            log.info("serving on %s", self.url)
            while not self._stop.is_set():
                sel.select(timeout=1.0)
                if self._stop.is_set():
                    break
                self._accept_ready(listener)
        except BaseException as e:
            self.error = e
            raise
        finally:
            sel.close()
            self._close(srv)

    def _close(self, srv) -> None:
        try:
            with self._lock:
                pending, self._pending = list(self._pending), OrderedDict()
            for conn in pending:  # their handshakes would hold shutdown() up to hello_timeout_s
                _hangup(conn)
            if hasattr(srv, "socket_closed"):
                srv.socket_closed.set()  # what websockets' own accept loop would have set
            srv.shutdown()  # closes the listening socket and the connections, waits for their threads
            watcher = getattr(srv, "shutdown_watcher", None)  # websockets' accept loop would close it
            if watcher is not None:
                watcher.close()
        finally:
            for s in (self._wake_r, self._wake_w):
                s.close()
            self._done.set()

    def start(self) -> PolicyServer:
        """Bind and serve in a background thread (port 0 picks a free port; see `.port`)."""
        self._prepare()

        def run():
            try:
                self._run()
            except Exception:
                log.exception("the policy server stopped on an error")

        self._thread = threading.Thread(target=run, daemon=True, name="robodual-server")
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Serve in this thread until `shutdown()`. Raises ServerError if serving fails.

        While it serves, threads that die of resource exhaustion (websockets' own per-connection
        threads fail that way when file descriptors run out) are logged as one rate-limited
        line instead of a traceback each (`threading.excepthook`, restored on return)."""
        self._prepare()
        previous = threading.excepthook
        threading.excepthook = self._thread_died
        try:
            self._run()
        except ServerError:
            raise
        except Exception as e:
            raise ServerError(f"the policy server stopped: {type(e).__name__}: {e}") from e
        finally:
            threading.excepthook = previous

    def _thread_died(self, args) -> None:
        e = args.exc_value
        if isinstance(e, OSError) and e.errno in (errno.EMFILE, errno.ENFILE, errno.ENOMEM, errno.ENOBUFS):
            self._count("connection_thread_resource_errors")
            now = time.monotonic()
            if now - getattr(self, "_last_thread_log", 0.0) >= 5.0:
                self._last_thread_log = now
                log.warning("a connection failed for lack of resources (%s; %d so far); serving goes on", e,
                            self.counts["connection_thread_resource_errors"])
            return
        threading.__excepthook__(args)

    def shutdown(self, timeout: float | None = 30.0) -> None:
        """Stop accepting, close every connection and return once serving has ended (at most
        `timeout` s). Idempotent; safe from any thread. From the serving thread itself (a signal
        handler during `serve_forever`) it only asks the loop to stop."""
        self._stop.set()
        if self._done.is_set():  # never started (or already stopped): just release the socket
            if self._ws_server is None and self._sock is not None:
                self._sock.close()
            return
        try:
            self._wake_w.send(b"x")
        except (OSError, AttributeError):
            pass
        if threading.current_thread() is not self._loop_thread:
            self._done.wait(timeout)

    stop = shutdown
    close = shutdown

    def __enter__(self) -> PolicyServer:
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"
