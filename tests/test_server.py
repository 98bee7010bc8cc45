"""The policy server over loopback: a simulated robot loop, the token, malformed and wrongly
shaped messages, and one session at a time."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest
from helpers import CAM
from websockets.sync.client import connect

from robodual.policies.base import from_pretrained
from robodual.runtime import make_runtime
from robodual.server.client import PolicyBusy, PolicyClient, PolicyFault, PolicyServerError
from robodual.server.server import PolicyServer, PolicyStepper
from robodual.server.wire import pack, unpack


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


def test_robodual_serve_with_the_generalist_in_a_worker_process(dual):
    """The CLI end to end: `robodual serve` as its own process, the dual runtime's generalist in a
    worker process beside it, a robot loop on the other end of the socket."""
    import socket
    import subprocess
    import sys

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
    import subprocess
    import sys

    code = ("import sys; from robodual.server.client import PolicyClient; "
            "print(sorted(m for m in sys.modules if m in ('torch', 'transformers', 'diffusers')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
