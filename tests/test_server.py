"""The policy server over loopback: a simulated robot loop, the token, malformed and wrongly
shaped messages, one session at a time; and what no client can take from the robot (handle
exhaustion, idle sessions, huge numbers and NaN, long instructions, empty images, token
guessing, bad addresses)."""

from __future__ import annotations

import errno
import logging
import math
import os
import re
import socket
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
import torch
from helpers import CAM
from robodual_client import (
    PolicyBusy,
    PolicyClient,
    PolicyConnectionClosed,
    PolicyFault,
    PolicyServerError,
    pack,
    unpack,
)
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from robodual.cli.main import main as cli_main
from robodual.policies import guard
from robodual.policies.base import from_pretrained
from robodual.runtime import make_runtime
from robodual.server.server import PolicyServer, PolicyStepper, ServerError


def robot_obs(rng):
    return {CAM: rng.integers(0, 256, (16, 16, 3), dtype=np.uint8),
            "observation.state": rng.normal(size=4).astype(np.float32)}


@pytest.fixture()
def server(dual):
    policy = from_pretrained(dual["dual"])
    runtime = make_runtime(policy, "sync", generalist_every=2)
    srv = PolicyServer(PolicyStepper(policy, runtime), port=0, token="s3cret").start()
    yield srv
    srv.stop()


def test_a_simulated_robot_loop_over_loopback(server):
    rng = np.random.default_rng(0)
    with PolicyClient(server.url, token="s3cret") as client:
        assert client.spec["action_dim"] == 4 and client.spec["image_keys"] == [CAM]
        assert server.host == "127.0.0.1"  # localhost by default
        client.reset("push the block")
        ages = []
        for _ in range(6):  # the robot: observe, ask, act
            action = client.act(robot_obs(rng))
            assert action.shape == (4,) and action.dtype == np.float32 and np.isfinite(action).all()
            ages.append(client.last["age"])
        assert ages == [0, 1, 0, 1, 0, 1]
        client.reset("open the drawer")  # a new episode restarts the ticks
        client.act(robot_obs(rng))
        assert client.last["tick"] == 0


def test_token_is_required(server):
    with pytest.raises(PolicyServerError, match="invalid token"):
        PolicyClient(server.url, token="wrong")
    with pytest.raises(PolicyServerError, match="invalid token"):
        PolicyClient(server.url)
    with PolicyClient(server.url, token="s3cret") as client:  # still serving
        client.reset("push the block")
        client.act(robot_obs(np.random.default_rng(0)))


def test_malformed_and_wrongly_shaped_messages_get_errors_not_crashes(server):
    rng = np.random.default_rng(0)
    with connect(server.url) as ws:
        def call(raw):
            ws.send(raw)
            return unpack(ws.recv(timeout=30))

        assert call(b"\xc1\xff garbage")["type"] == "error"
        assert "text frame" in unpack(ws.send("hello") or ws.recv(timeout=30))["message"]
        r = call(pack({"type": "obs"}))
        assert r["type"] == "error" and "hello" in r["message"]
        assert call(pack({"type": "hello", "token": "s3cret", "protocol": 1}))["type"] == "ready"
        bad_array = msgpack.packb({"type": "obs", "obs": {CAM: {"__ndarray__": True, "dtype": "uint8",
                                                               "shape": [16, 16, 3], "data": b"short"}}})
        assert "malformed array" in call(bad_array)["message"]
        obj = msgpack.packb({"type": "obs", "obs": {CAM: {"__ndarray__": True, "dtype": "object",
                                                       "shape": [1], "data": b"x"}}})
        assert "not allowed" in call(obj)["message"]
        call(pack({"type": "reset", "instruction": "push the block"}))
        o = robot_obs(rng)
        o[CAM] = o[CAM][:, :, :2]
        r = call(pack({"type": "obs", "obs": o}))
        assert r["type"] == "error" and CAM in r["message"] and "(H, W, 3)" in r["message"]
        o = robot_obs(rng)
        o["observation.state"] = np.zeros(7, np.float32)
        r = call(pack({"type": "obs", "obs": o}))
        assert "shape (4,)" in r["message"]
        assert "unknown message type" in call(pack({"type": "dance"}))["message"]
        r = call(pack({"type": "obs", "obs": robot_obs(rng)}))  # the session survived all of it
        assert r["type"] == "action" and r["action"].shape == (4,)


def test_one_session_at_a_time(server):
    with PolicyClient(server.url, token="s3cret") as first:
        with pytest.raises(PolicyBusy, match="another robot session"):
            PolicyClient(server.url, token="s3cret")
        first.reset("push the block")
        first.act(robot_obs(np.random.default_rng(0)))
    deadline = time.monotonic() + 10
    while True:  # the session is free again once the first robot disconnected
        try:
            with PolicyClient(server.url, token="s3cret") as second:
                second.reset("push the block")
                break
        except PolicyBusy:
            assert time.monotonic() < deadline
            time.sleep(0.05)


def test_stale_generalist_is_a_fault_reply(dual):
    policy = from_pretrained(dual["dual"])
    runtime = make_runtime(policy, "simulated", control_hz=20, generalist_latency_s=10.0, staleness_limit=2)
    srv = PolicyServer(PolicyStepper(policy, runtime), port=0).start()
    try:
        rng = np.random.default_rng(0)
        with PolicyClient(srv.url) as client:
            client.reset("push the block")
            for _ in range(3):
                client.act(robot_obs(rng))
            with pytest.raises(PolicyFault, match="hold position") as e:
                client.act(robot_obs(rng))
            assert e.value.kind == "stale_generalist"
    finally:
        srv.stop()


@pytest.mark.slow
def test_robodual_serve_with_the_generalist_in_a_worker_process(dual):
    """The CLI end to end: `robodual serve` as its own process, the dual runtime's generalist in a
    worker process beside it, a robot loop on the other end of the socket."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "robodual.cli.main", "serve", "--policy", str(dual["dual"]), "--port", str(port),
         "--token", "t"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        line = ""
        deadline = time.monotonic() + 120
        while "serving" not in line:
            line = proc.stdout.readline()
            assert line or proc.poll() is None, "server exited"
            assert time.monotonic() < deadline
        rng = np.random.default_rng(0)
        with PolicyClient(f"ws://127.0.0.1:{port}", token="t") as client:
            client.reset("push the block")
            ticks = []
            for _ in range(40):
                client.act(robot_obs(rng))
                ticks.append(client.last["tick"] - client.last["age"])
                time.sleep(0.02)  # a 50 Hz robot
            assert len(set(ticks)) >= 2  # fresh generalist outputs arrived while the robot ran
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_the_client_needs_neither_torch_nor_the_models():
    code = ("import sys; from robodual_client import PolicyClient; "
            "print(sorted(m for m in sys.modules if m in ('torch', 'transformers', 'diffusers')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


# -- hardening: what no client can take from the robot -------------------------------------------
STATE = "observation.state"


def serve_dual(dual, stepper_kw=None, **server_kw):
    policy = from_pretrained(dual["dual"])
    runtime = make_runtime(policy, "sync", generalist_every=2)
    server_kw.setdefault("port", 0)
    return PolicyServer(PolicyStepper(policy, runtime, **(stepper_kw or {})), **server_kw).start()


def raw_session(url, token=None, **connect_kw):
    """A websocket past hello, and a call(msg) -> reply helper."""
    ws = connect(url, **connect_kw)

    def call(msg):
        ws.send(msg if isinstance(msg, (bytes, str)) else pack(msg))
        return unpack(ws.recv(timeout=30))

    return ws, call


def test_serve_forever_runs_in_the_calling_thread_until_shutdown(dual):
    policy = from_pretrained(dual["dual"])
    srv = PolicyServer(PolicyStepper(policy, make_runtime(policy, "sync")), port=0)
    errors = []

    def run():
        try:
            srv.serve_forever()
        except BaseException as e:  # pragma: no cover - reported below
            errors.append(e)

    t = threading.Thread(target=run)
    t.start()
    deadline = time.monotonic() + 10
    while True:
        try:
            with PolicyClient(srv.url) as c:
                c.reset("push the block")
                assert np.isfinite(c.act(robot_obs(np.random.default_rng(0)))).all()
            break
        except OSError:  # not listening yet
            assert time.monotonic() < deadline
            time.sleep(0.05)
    srv.shutdown()
    t.join(10)
    assert not t.is_alive() and errors == []
    srv.shutdown()  # idempotent


def test_accept_errors_are_logged_and_survived(dual, caplog):
    srv = serve_dual(dual)
    real, fails = srv._accept, {"n": 0}

    def flaky(listener):
        if fails["n"] < 5:
            fails["n"] += 1
            raise OSError(errno.EMFILE, "Too many open files")
        return real(listener)

    srv._accept = flaky
    try:
        with caplog.at_level("WARNING", logger="robodual.server"):
            with PolicyClient(srv.url) as c:  # its connection waits in the backlog through the failures
                c.reset("push the block")
                c.act(robot_obs(np.random.default_rng(0)))
        assert srv.counts["accept_errors"] == 5 and "accept failed" in caplog.text
    finally:
        srv.stop()


def test_a_broken_listening_socket_stops_serve_forever_with_an_error(dual):
    policy = from_pretrained(dual["dual"])
    srv = PolicyServer(PolicyStepper(policy, make_runtime(policy, "sync")), port=0)

    def broken(listener):
        raise OSError(errno.EBADF, "Bad file descriptor")

    srv._accept = broken
    t = threading.Timer(0.5, lambda: socket.create_connection(("127.0.0.1", srv.port)).close())
    t.start()
    with pytest.raises(ServerError, match="listening socket failed"):
        srv.serve_forever()
    t.join()


def test_the_cli_exits_non_zero_when_the_server_stops_on_an_error(dual, monkeypatch, capsys):
    def fail(self):
        raise ServerError("the listening socket failed: boom")

    monkeypatch.setattr(PolicyServer, "serve_forever", fail)
    with pytest.raises(SystemExit) as e:
        cli_main(["serve", "--policy", str(dual["dual"]), "--port", "0", "--runtime", "sync"])
    assert e.value.code == 1
    assert capsys.readouterr().err.strip().splitlines() == ["robodual: error: the listening socket failed: boom"]


def _start_cli_server(dual, tmp_path, *args):
    out, err = open(tmp_path / "out.txt", "w+"), open(tmp_path / "err.txt", "w+")
    proc = subprocess.Popen([sys.executable, "-m", "robodual.cli.main", "serve", "--policy", str(dual["dual"]),
                             "--port", "0", "--runtime", "sync", *args], stdout=out, stderr=err, text=True)
    deadline = time.monotonic() + 120
    while True:
        m = re.search(r"serving .* on ws://127\.0\.0\.1:(\d+)", (tmp_path / "out.txt").read_text())
        if m:
            return proc, int(m.group(1)), tmp_path / "err.txt"
        assert proc.poll() is None, (tmp_path / "err.txt").read_text()
        assert time.monotonic() < deadline
        time.sleep(0.1)


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prlimit and /proc are Linux's")
def test_out_of_file_descriptors_the_server_survives_and_serves_a_real_client(dual, tmp_path):
    """EMFILE used to end websockets' accept loop, and with it `robodual serve` (exit code 0)."""
    import resource

    proc, port, err = _start_cli_server(dual, tmp_path, "--token", "t", "--hello-timeout", "30",
                                        "--max-pending", "1000")  # only EMFILE handling can free a slot
    idle = []
    try:
        in_use = len(os.listdir(f"/proc/{proc.pid}/fd"))
        hard = resource.prlimit(proc.pid, resource.RLIMIT_NOFILE)[1]
        resource.prlimit(proc.pid, resource.RLIMIT_NOFILE, (in_use + 8, hard))
        for _ in range(60):  # idle TCP connections that never handshake
            idle.append(socket.create_connection(("127.0.0.1", port), timeout=5))
        deadline = time.monotonic() + 60
        while "accept failed" not in err.read_text():
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
        while True:  # a real robot still gets in while the idle ones are held open
            try:
                with PolicyClient(f"ws://127.0.0.1:{port}", token="t", timeout_s=10) as c:
                    c.reset("push the block")
                    assert np.isfinite(c.act(robot_obs(np.random.default_rng(0)))).all()
                break
            except Exception:
                assert proc.poll() is None and time.monotonic() < deadline, err.read_text()[-2000:]
                time.sleep(0.2)
        assert proc.poll() is None
    finally:
        for s in idle:
            s.close()
        proc.terminate()
        rc = proc.wait(timeout=60)
    assert rc == 0  # SIGTERM: a clean stop


def test_unauthenticated_connections_are_capped_the_oldest_closed(dual):
    srv = serve_dual(dual, max_pending=4, hello_timeout_s=60)
    idle = []
    try:
        for _ in range(10):
            idle.append(socket.create_connection(("127.0.0.1", srv.port), timeout=5))
        deadline = time.monotonic() + 10
        while srv.counts["accepted"] < 10:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert srv.counts["evicted"] == 6 and len(srv._pending) <= 4
        idle[0].settimeout(5)
        assert idle[0].recv(1) == b""  # the oldest was closed
        with PolicyClient(srv.url) as c:  # and a robot gets in at once
            c.reset("push the block")
            c.act(robot_obs(np.random.default_rng(0)))
    finally:
        for s in idle:
            s.close()
        srv.stop()


def test_a_connection_that_never_says_hello_is_closed(dual):
    srv = serve_dual(dual, hello_timeout_s=0.5)
    try:
        with connect(srv.url) as ws:
            t0 = time.monotonic()
            r = unpack(ws.recv(timeout=10))
            assert r["type"] == "error" and "no valid hello within 0.5 s" in r["message"]
            assert time.monotonic() - t0 < 5
            with pytest.raises(ConnectionClosed):
                ws.recv(timeout=5)
        assert srv.counts["hello_timeouts"] == 1
    finally:
        srv.stop()


@pytest.mark.slow
def test_an_idle_session_is_closed_and_the_policy_freed(dual):
    srv = serve_dual(dual, idle_timeout_s=0.5)
    try:
        first = PolicyClient(srv.url)
        first.reset("push the block")
        time.sleep(1.5)  # the robot went quiet
        with PolicyClient(srv.url) as second:  # not busy: the idle session was freed
            second.reset("push the block")
            second.act(robot_obs(np.random.default_rng(0)))
        with pytest.raises(PolicyConnectionClosed, match="no request for 0.5 s"):
            first.act(robot_obs(np.random.default_rng(0)))
        first.close()
        assert srv.counts["idle_timeouts"] >= 1
    finally:
        srv.stop()


def _frozen_client(port: int) -> socket.socket:
    """A websocket client that completes the handshake and then never reads again: it answers no
    ping and no close frame, as a robot process that froze or lost its network."""
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
              b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
    assert s.recv(4096).startswith(b"HTTP/1.1 101")
    return s


def test_a_client_that_stops_answering_pings_is_one_warning_line_not_a_traceback(dual, caplog):
    """websockets logs this ordinary end of a connection as ERROR "keepalive ping failed" with a
    traceback; the server's log has one warning line for it and the server keeps serving."""
    srv = serve_dual(dual, keepalive_s=0.2, hello_timeout_s=30)
    try:
        with caplog.at_level(logging.INFO, logger="robodual.server"):
            frozen = _frozen_client(srv.port)
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and not any("stopped answering pings" in r.getMessage()
                                                          for r in caplog.records):
                time.sleep(0.05)
            frozen.close()
        ours = [r for r in caplog.records if r.name == "robodual.server.websockets"]  # not other tests' threads
        pings = [r for r in ours if "ping" in r.getMessage()]
        assert [r.levelname for r in pings] == ["WARNING"], [(r.levelname, r.getMessage()) for r in ours]
        assert "keepalive ping timeout" in pings[0].getMessage()
        assert not any(r.exc_info for r in ours)
        with PolicyClient(srv.url) as client:  # still serving
            client.reset("push the block")
            assert np.isfinite(client.act(robot_obs(np.random.default_rng(0)))).all()
    finally:
        srv.stop()


def test_keepalive_must_be_positive(dual):
    with pytest.raises(ValueError, match="keepalive_s must be > 0"):
        serve_dual(dual, keepalive_s=0)


HUGE_STATES = {
    "1e20 float32": np.full(4, 1e20, np.float32),
    "3e38 float32": np.full(4, 3e38, np.float32),
    "1e300 float64 (inf as float32)": np.full(4, 1e300, np.float64),
    "-1e300 float64": np.full(4, -1e300, np.float64),
    "2**62 int64": np.full(4, 2**62, np.int64),
    "uint64 max": np.full(4, 2**64 - 1, np.uint64),
}


def test_huge_finite_states_are_refused_and_never_give_nan(server):
    rng = np.random.default_rng(0)
    with PolicyClient(server.url, token="s3cret") as client:
        client.reset("push the block")
        _, hi = client.spec["state_range"]
        for name, state in HUGE_STATES.items():
            o = robot_obs(rng)
            o[STATE] = state
            with pytest.raises(PolicyServerError, match=re.escape(f"obs['{STATE}']")) as e:
                client.act(o)
            assert "range this policy accepts" in str(e.value) or "float32" in str(e.value), name
        for _ in range(10):  # the session and its aggregation are unharmed
            assert np.isfinite(client.act(robot_obs(rng))).all()
        o = robot_obs(rng)
        o[STATE] = np.asarray(hi, np.float64)  # the edge of the range is accepted
        assert np.isfinite(client.act(o)).all()


def test_the_state_rule_uses_the_policys_normalisation_stats(dual):
    policy = from_pretrained(dual["dual"])
    st = policy.specialist.stats[STATE]
    lo, hi = guard.state_bounds(policy, 1.0)
    w = st.max - st.min
    np.testing.assert_allclose(lo, st.min - w)
    np.testing.assert_allclose(hi, st.max + w)
    lo2, hi2 = guard.state_bounds(policy, 0.0)
    np.testing.assert_allclose(lo2, st.min)
    np.testing.assert_allclose(hi2, st.max)
    obs = {CAM: np.zeros((16, 16, 3), np.uint8), STATE: np.asarray(st.max + 1.5 * w, np.float32)}
    with pytest.raises(ValueError, match=r"outside the range this policy accepts, \["):
        guard.check_observation(policy, obs)
    guard.check_observation(policy, obs, state_margin=2.0)  # within max + 2 (max - min)
    obs[STATE] = np.full(4, 1e30, np.float32)
    guard.check_observation(policy, obs, state_margin=math.inf)  # finite only
    obs[STATE] = np.full(4, 1e300)
    with pytest.raises(ValueError, match="does not fit in float32"):
        guard.check_observation(policy, obs, state_margin=math.inf)
    for bad in (np.full(4, np.nan, np.float32), np.zeros(3, np.float32), np.zeros(4, bool), [0.0] * 4):
        obs[STATE] = bad
        with pytest.raises(ValueError, match=re.escape(STATE)):
            guard.check_observation(policy, obs)


def test_check_action():
    a = guard.check_action(np.array([0.5, -1.0], np.float64))
    assert a.dtype == np.float32 and a.tolist() == [0.5, -1.0]
    assert guard.check_action(torch.zeros(3, 2)).shape == (3, 2)  # a chunk, a tensor
    for bad in (np.array([0.0, np.nan]), np.array([np.inf]), np.array([1e300]), np.array([[0.0], [np.nan]])):
        with pytest.raises(guard.NonFiniteActionError, match="non-finite"):
            guard.check_action(bad)
    assert issubclass(guard.NonFiniteActionError, ValueError)


def test_a_non_finite_step_is_a_fault_and_does_not_poison_the_next_ticks(dual):
    """A NaN chunk used to go out as an action and stay in temporal aggregation for k_s - 1 ticks."""
    policy = from_pretrained(dual["dual"])
    spec = policy.specialist
    k, a_dim = spec.config.specialist.chunk_size, policy.action_dim
    real = spec.predict_chunk
    srv = PolicyServer(PolicyStepper(policy, make_runtime(policy, "sync", generalist_every=2)), port=0).start()
    rng = np.random.default_rng(0)
    try:
        with PolicyClient(srv.url) as client:
            client.reset("push the block")
            for _ in range(3):
                client.act(robot_obs(rng))
            spec.predict_chunk = lambda cond, generator=None: torch.full((1, k, a_dim), float("nan"))
            with pytest.raises(PolicyFault, match="non-finite") as e:
                client.act(robot_obs(rng))
            assert e.value.kind == "non_finite_action"
            spec.predict_chunk = real
            for _ in range(k + 2):
                assert np.isfinite(client.act(robot_obs(rng))).all()
        assert srv.stepper.non_finite_actions == 1
    finally:
        spec.predict_chunk = real
        srv.stop()


def test_instruction_length_is_capped(dual):
    srv = serve_dual(dual, stepper_kw={"max_instruction_chars": 50})
    rng = np.random.default_rng(0)
    try:
        with PolicyClient(srv.url) as client:
            assert client.spec["max_instruction_chars"] == 50
            with pytest.raises(PolicyServerError, match="51 characters long; at most 50"):
                client.reset("x" * 51)
            client.reset("x" * 50)
            with pytest.raises(PolicyServerError, match="100000 characters long"):
                client.act(robot_obs(rng), instruction="y" * 100_000)
            assert np.isfinite(client.act(robot_obs(rng))).all()
    finally:
        srv.stop()
    assert PolicyStepper(from_pretrained(dual["dual"])).max_instruction_chars == 1000  # the default


def test_empty_and_oversized_images_are_refused_before_the_model(server):
    rng = np.random.default_rng(0)
    with PolicyClient(server.url, token="s3cret") as client:
        client.reset("push the block")
        for shape in ((0, 16, 3), (16, 0, 3), (0, 0, 3), (1, 5000, 3)):
            o = robot_obs(rng)
            o[CAM] = np.zeros(shape, np.uint8)
            with pytest.raises(PolicyServerError, match=re.escape(f"obs['{CAM}']") + r".*1 <= H, W <= 4096"):
                client.act(o)
        o = robot_obs(rng)
        o[CAM] = o[CAM].astype(np.float32)
        with pytest.raises(PolicyServerError, match="uint8"):
            client.act(o)
        o[CAM] = rng.integers(0, 256, (40, 24, 3), dtype=np.uint8)  # another size: the model resizes it
        assert np.isfinite(client.act(o)).all()


def test_tokens_are_compared_as_bytes_and_wrong_ones_lock_the_address_out(dual):
    srv = serve_dual(dual, token="s3cret", auth_failure_delay_s=0.2, max_auth_failures=4, lockout_s=60)
    try:
        for tok in ("tökén", "s3cre\u00e9", 12345, None):  # non-ASCII used to raise an uncaught TypeError
            with pytest.raises(PolicyServerError, match="invalid token"):
                PolicyClient(srv.url, token=tok)
        with pytest.raises(PolicyServerError, match="locked out"):  # 4 failures: even the right token waits
            PolicyClient(srv.url, token="s3cret")
        # another address (127.0.0.2 is loopback too) is not locked out
        s = socket.create_connection(("127.0.0.1", srv.port), source_address=("127.0.0.2", 0))
        ws, call = raw_session(srv.url, sock=s)
        with ws:
            assert call({"type": "hello", "token": "s3cret", "protocol": 1})["type"] == "ready"
        assert srv.counts["lockouts"] == 1
    finally:
        srv.stop()


def test_the_protocol_version_must_be_the_integer(server):
    ws, call = raw_session(server.url)
    with ws:
        for bad in (True, 1.0, "1", None, 2):
            r = call({"type": "hello", "token": "s3cret", "protocol": bad})
            assert r["type"] == "error" and "is not supported" in r["message"], bad
        assert call({"type": "hello", "token": "s3cret", "protocol": 1})["type"] == "ready"


def test_a_non_loopback_host_needs_a_token(dual, capsys):
    policy = from_pretrained(dual["dual"])
    stepper = PolicyStepper(policy)
    for host in ("0.0.0.0", "", "::", "192.0.2.1"):
        with pytest.raises(ValueError, match="insecure-no-token"):
            PolicyServer(stepper, host=host)
    PolicyServer(stepper, host="0.0.0.0", insecure_no_token=True)  # allowed when asked (not started)
    PolicyServer(stepper, host="0.0.0.0", token="t")
    PolicyServer(stepper, host="localhost")
    assert cli_main(["serve", "--policy", str(dual["dual"]), "--host", "0.0.0.0"]) == 2
    assert "insecure-no-token" in capsys.readouterr().err


def test_serve_refuses_bad_addresses_before_loading_the_policy(capsys):
    held = socket.socket()
    held.bind(("127.0.0.1", 0))
    held.listen()
    try:
        cases = {
            ("--port", "70000"): "port 70000 is out of range",
            ("--port", "-1"): "port -1 is out of range",
            ("--port", str(held.getsockname()[1])): "already in use",
            ("--host", "192.0.2.1", "--token", "t"): "not one of this machine's",  # bind only: nothing is sent
        }
        for args, what in cases.items():
            t0 = time.monotonic()
            # no such policy: its error would come first if the policy were loaded before the address
            assert cli_main(["serve", "--policy", "/nonexistent/policy", *args]) == 2, args
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and err[0].startswith("robodual: error: ") and what in err[0], (args, err)
            assert time.monotonic() - t0 < 5
    finally:
        held.close()


def test_malformed_arrays_cannot_overflow_or_crash(server):
    ws, call = raw_session(server.url)
    with ws:
        assert call({"type": "hello", "token": "s3cret", "protocol": 1})["type"] == "ready"
        for shape in ([2**40, 2**40], [2**63, 2**63], [-1], [1.5], [True], "abc", [1] * 40):
            bad = msgpack.packb({"type": "obs", "obs": {CAM: {"__ndarray__": True, "dtype": "uint8",
                                                           "shape": shape, "data": b""}}})
            r = call(bad)
            assert r["type"] == "error" and "malformed array" in r["message"], shape
        assert call({"type": "reset", "instruction": "push the block"})["type"] == "ok"
        assert call({"type": "obs", "obs": robot_obs(np.random.default_rng(0))})["type"] == "action"


def test_an_unbounded_state_margin_warms_up_and_serves(dual):
    """--state-margin inf (documented: finite states only): the warm-up's state is the middle of
    the training data's range, not of the unbounded accepted one ((-inf + inf) / 2 = NaN)."""
    from robodual.runtime import make_runtime
    from robodual.server.server import PolicyStepper

    policy = from_pretrained(dual["dual"])
    stepper = PolicyStepper(policy, make_runtime(policy, "sync"), state_margin=math.inf)
    stepper.warm_up()
    assert stepper.spec["state_range"][0] == [-math.inf] * 4
    obs = {CAM: np.zeros((16, 16, 3), np.uint8), STATE: np.full(4, 1e30, np.float32)}
    reply = stepper.step(stepper.validate(obs), "push the block")
    assert reply["type"] == "action" and np.isfinite(reply["action"]).all()
