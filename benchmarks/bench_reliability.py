"""Reliability benchmark of the policy server: what hostile or broken clients do to it.

Loopback only (127.0.0.1, 127.0.0.2), every loop bounded in count and time. Prints one JSON
object:

* fuzz: N malformed, mistyped or out-of-range requests (seeded), each expecting exactly one reply
  within 5 s, with a valid observation every 10th request: replies by type, hangs (no reply),
  server crashes, reconnects, NaN actions sent;
* exhaustion: `robodual serve` in a subprocess whose file-descriptor limit is lowered to what it
  uses + 8, flooded with idle TCP connections: whether a real robot still gets actions during
  the flood, the server's accept errors survived, connections it still holds after the hello
  timeout;
* idle_session: a robot that goes quiet: whether (and how fast) the session is freed;
* huge_numbers: states of 1e20, 3e38, 1e300, 2**62 ...: replies, NaN actions sent; and a
  forced NaN chunk: the fault reply, NaN actions in the next k_s ticks;
* token_guessing: wrong tokens until the address is locked out.

    python benchmarks/bench_reliability.py                   # builds a tiny dual policy (~15 s)
    python benchmarks/bench_reliability.py --policy runs/dual --fuzz 5000
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import torch
from robodual_client import (
    PolicyClient,
    PolicyConnectionClosed,
    PolicyFault,
    PolicyServerError,
    pack,
    unpack,
)
from websockets.sync.client import connect

from robodual.policies.base import from_pretrained
from robodual.runtime import make_runtime
from robodual.server.server import PolicyServer, PolicyStepper

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "bench"
REPLY_TIMEOUT_S = 5.0


def tiny_policy(workdir: Path) -> Path:
    sys.path.insert(0, str(ROOT / "tests"))
    from dual_fixtures import build_dual

    torch.manual_seed(0)
    return build_dual(workdir)["dual"]


def start_server(policy_path, **kw) -> PolicyServer:
    policy = from_pretrained(policy_path)
    runtime = make_runtime(policy, "sync", generalist_every=2)
    stepper_kw = {k: kw.pop(k) for k in ("state_margin", "max_instruction_chars") if k in kw}
    stepper = PolicyStepper(policy, runtime, **stepper_kw)
    stepper.warm_up()  # as `robodual serve` does: the first request must not load the model
    return PolicyServer(stepper, port=0, **kw).start()


def valid_obs(spec, rng) -> dict:
    s = spec["image_size"]
    obs = {k: rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for k in spec["image_keys"]}
    if spec["proprio_dim"]:
        lo, hi = (np.asarray(b) for b in spec["state_range"])
        mid, half = (lo + hi) / 2, (hi - lo) / 4
        obs[spec["state_key"]] = (mid + rng.uniform(-1, 1, len(lo)) * half).astype(np.float32)
    return obs


# -- the fuzz --------------------------------------------------------------------------------------
def pick(rng, options: list):
    return options[int(rng.integers(len(options)))]


def bad_array(rng) -> dict:
    choice = rng.integers(6)
    if choice == 0:
        return {"__ndarray__": True, "dtype": "object", "shape": [1], "data": b"x"}
    if choice == 1:
        return {"__ndarray__": True, "dtype": "uint8", "shape": [2**40, 2**40], "data": b""}
    if choice == 2:
        return {"__ndarray__": True, "dtype": "float32", "shape": [4], "data": b"short"}
    if choice == 3:
        return {"__ndarray__": True, "dtype": "uint8", "shape": "abc", "data": b""}
    if choice == 4:
        return {"__ndarray__": True, "dtype": "int64", "shape": [1] * 40, "data": b"\0" * 8}
    return {"__ndarray__": True, "dtype": ["uint8"], "shape": [1], "data": 5}


def fuzz_message(spec, rng) -> bytes | str:
    """One malformed, mistyped or out-of-range request."""
    cam, key = spec["image_keys"][0], spec["state_key"]
    obs = valid_obs(spec, rng)
    kind = int(rng.integers(22))
    if kind == 0:
        return rng.bytes(int(rng.integers(0, 256)))
    if kind == 1:
        return "".join(chr(int(c)) for c in rng.integers(32, 0x2FFF, int(rng.integers(0, 64))))
    if kind == 2:
        m = pack({"type": "obs", "obs": obs})
        return m[: int(rng.integers(1, len(m)))]
    if kind == 3:
        tops = [0, [], [1, {"type": "obs"}], "obs", None, 3.5, True, {"obs": {}}, {b"type": b"obs"}]
        return msgpack.packb(tops[int(rng.integers(len(tops)))], use_bin_type=True)
    if kind == 4:
        return msgpack.packb({"type": int(rng.integers(100)), "obs": {}})
    if kind == 5:
        return pack({"type": pick(rng, ["dance", "HELLO", "", "obs\0", "reset "])})
    if kind == 6:
        return pack({"type": "hello", "token": TOKEN, "protocol": 1})
    if kind == 7:
        return pack({"type": "obs", "obs": pick(rng, [None, 1, "x"])})
    if kind == 8:
        obs.pop(cam)
        return pack({"type": "obs", "obs": obs})
    if kind == 9:
        obs[cam] = obs[cam].astype(np.float32)
        return pack({"type": "obs", "obs": obs})
    if kind == 10:
        obs[cam] = np.zeros(pick(rng, [(0, 16, 3), (16, 0, 3), (1, 5000, 3), (16, 16, 4), (16, 16)]), np.uint8)
        return pack({"type": "obs", "obs": obs})
    if kind == 11:
        obs[key] = np.full(len(obs[key]), pick(rng, [np.nan, np.inf, -np.inf]), np.float32)
        return pack({"type": "obs", "obs": obs})
    if kind == 12:
        v = pick(rng, [1e20, 3e38, -3e38, 1e300, -1e300])
        obs[key] = np.full(len(obs[key]), v, np.float64 if abs(v) > 3.4e38 else np.float32)
        return pack({"type": "obs", "obs": obs})
    if kind == 13:
        obs[key] = np.full(len(obs[key]), 2**62, np.int64)
        return pack({"type": "obs", "obs": obs})
    if kind == 14:
        obs[key] = np.zeros(int(rng.integers(0, 12)) + 7, np.float32)
        return pack({"type": "obs", "obs": obs})
    if kind == 15:
        obs[key] = obs[key].tolist()
        return pack({"type": "obs", "obs": obs})
    if kind == 16:
        obs[cam] = bad_array(rng)
        return msgpack.packb({"type": "obs", "obs": {k: (v if isinstance(v, dict) else v.tolist())
                                                     for k, v in obs.items()}})
    if kind == 17:
        return pack({"type": "obs", "obs": obs, "instruction": "x" * int(rng.integers(1001, 20_000))})
    if kind == 18:
        return pack({"type": "obs", "obs": obs, "instruction": pick(rng, [None, 5, "", "   "])})
    if kind == 19:
        return pack({"type": "reset", "instruction": pick(rng, [None, 1, "", "y" * 5000])})
    if kind == 20:
        return pack({"type": "obs", "obs": {**obs, **{f"k{i}": np.zeros(2) for i in range(50)}}})
    deep = {"type": "obs"}
    for _ in range(int(rng.integers(1, 200))):
        deep = {"type": "obs", "obs": deep}
    return msgpack.packb(deep)


def bench_fuzz(policy_path, n: int, seed: int = 0) -> dict:
    srv = start_server(policy_path, token=TOKEN)
    rng = np.random.default_rng(seed)
    replies, hangs, reconnects, nan_sent, valid_ok, valid_bad = Counter(), 0, 0, 0, 0, 0
    refused_sessions = Counter()  # a new session's hello answered without a spec (e.g. "busy"), by reply type
    t0 = time.monotonic()

    def session(attempts: int = 50):
        """A new session; a hello answered without a spec (the server is still busy with the old
        connection) is counted and retried, never a crash."""
        for _ in range(attempts):
            ws = connect(srv.url, open_timeout=10, max_size=None).__enter__()  # closed with ws.close()
            try:
                ws.send(pack({"type": "hello", "token": TOKEN, "protocol": 1}))
                r = unpack(ws.recv(timeout=REPLY_TIMEOUT_S))
                if isinstance(r, dict) and "spec" in r:
                    ws.send(pack({"type": "reset", "instruction": "push the block"}))
                    unpack(ws.recv(timeout=REPLY_TIMEOUT_S))
                    return ws, r["spec"]
                refused_sessions[r.get("type", "?") if isinstance(r, dict) else "?"] += 1
            except TimeoutError:
                refused_sessions["timeout"] += 1
            except Exception:
                refused_sessions["closed"] += 1
            ws.close()
            time.sleep(0.2)
        raise RuntimeError(f"no session in {attempts} attempts: {dict(refused_sessions)}")

    ws, spec = session()
    try:
        for i in range(n):
            valid = i % 10 == 9
            msg = pack({"type": "obs", "obs": valid_obs(spec, rng)}) if valid else fuzz_message(spec, rng)
            try:
                ws.send(msg)
                r = unpack(ws.recv(timeout=REPLY_TIMEOUT_S))
            except TimeoutError:
                hangs += 1
                ws.close()
                ws, spec = session()
                reconnects += 1
                continue
            except Exception:  # the server closed this connection: a new session
                ws.close()
                ws, spec = session()
                reconnects += 1
                continue
            kind = r.get("type", "?") if isinstance(r, dict) else "?"
            replies[kind] += 1
            if kind == "action":
                finite = bool(np.isfinite(r["action"]).all())
                nan_sent += not finite
                if valid:
                    valid_ok += finite
            elif valid:
                valid_bad += 1
    finally:
        ws.close()
    alive = srv._thread.is_alive() and srv.error is None
    with PolicyClient(srv.url, token=TOKEN) as c:  # still serving a real robot afterwards
        c.reset("push the block")
        survived = alive and bool(np.isfinite(c.act(valid_obs(c.spec, rng))).all())
    srv.stop()
    return {"requests": n, "replies": dict(replies), "hangs": hangs, "reconnects": reconnects,
            "valid_requests_answered_with_actions": valid_ok, "valid_requests_refused": valid_bad,
            "sessions_refused": dict(refused_sessions),
            "server_crashes": int(not alive), "survived": survived, "nan_actions_sent": nan_sent,
            "seconds": round(time.monotonic() - t0, 1)}


# -- connection exhaustion -------------------------------------------------------------------------
def server_sockets(pid: int) -> int:
    n = 0
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            n += os.readlink(f"/proc/{pid}/fd/{fd}").startswith("socket:")
        except OSError:
            pass
    return n


def bench_exhaustion(policy_path, flood: int, hello_timeout_s: float = 3.0) -> dict:
    import resource

    tmp = Path(tempfile.mkdtemp(prefix="robodual-bench-"))
    out, err = open(tmp / "out", "w+"), open(tmp / "err", "w+")
    proc = subprocess.Popen([sys.executable, "-m", "robodual.cli.main", "serve", "--policy", str(policy_path),
                             "--port", "0", "--runtime", "sync", "--token", TOKEN,
                             "--hello-timeout", str(hello_timeout_s), "--max-pending", "1000"],
                            stdout=out, stderr=err, text=True)
    idle, result = [], {}
    try:
        deadline = time.monotonic() + 120
        while not (m := re.search(r"on ws://127\.0\.0\.1:(\d+)", (tmp / "out").read_text())):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the server did not start: " + (tmp / "err").read_text()[-2000:])
            time.sleep(0.1)
        port = int(m.group(1))
        in_use = len(os.listdir(f"/proc/{proc.pid}/fd"))
        base_sockets = server_sockets(proc.pid)
        hard = resource.prlimit(proc.pid, resource.RLIMIT_NOFILE)[1]
        resource.prlimit(proc.pid, resource.RLIMIT_NOFILE, (in_use + 8, hard))
        t0 = time.monotonic()
        for _ in range(flood):
            idle.append(socket.create_connection(("127.0.0.1", port), timeout=5))
        ok, tries, t_first = False, 0, None
        while not ok and time.monotonic() - t0 < 30 and tries < 100:
            tries += 1
            try:
                with PolicyClient(f"ws://127.0.0.1:{port}", token=TOKEN, timeout_s=10) as c:
                    c.reset("push the block")
                    ok = bool(np.isfinite(c.act(valid_obs(c.spec, np.random.default_rng(0)))).all())
                    t_first = time.monotonic() - t0
            except Exception:
                time.sleep(0.1)
        time.sleep(hello_timeout_s + 1.5)  # the flood's connections are past their hello timeout
        closed_by_server = 0
        for s in idle:
            s.settimeout(0.01)
            try:
                closed_by_server += s.recv(1) == b""
            except (TimeoutError, OSError):
                pass
        accept_errors = len(re.findall(r"accept failed", (tmp / "err").read_text()))
        result = {
            "fd_limit": in_use + 8, "idle_connections_opened": flood,
            "real_client_served_during_flood": ok, "real_client_tries": tries,
            "seconds_to_first_action": None if t_first is None else round(t_first, 2),
            "accept_failure_warnings_logged": accept_errors, "server_alive": proc.poll() is None,
            "flood_connections_closed_by_server_after_hello_timeout": closed_by_server,
            "connections_held_after_hello_timeout": server_sockets(proc.pid) - base_sockets,
        }
    finally:
        for s in idle:
            s.close()
        proc.terminate()
        try:
            result["exit_code_on_sigterm"] = proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            result["exit_code_on_sigterm"] = "hung"
        out.close()
        err.close()
        shutil.rmtree(tmp, ignore_errors=True)
    return result


# -- an idle session ---------------------------------------------------------------------------------
def bench_idle(policy_path, idle_timeout_s: float = 1.0) -> dict:
    srv = start_server(policy_path, idle_timeout_s=idle_timeout_s)
    try:
        first = PolicyClient(srv.url)
        first.reset("push the block")
        t0 = time.monotonic()
        freed_after = None
        while time.monotonic() - t0 < idle_timeout_s + 10:
            try:
                with PolicyClient(srv.url) as second:
                    second.reset("push the block")
                    freed_after = time.monotonic() - t0
                    break
            except PolicyServerError:  # busy
                time.sleep(0.1)
        try:
            first.act(valid_obs(first.spec, np.random.default_rng(0)))
            told = None
        except PolicyConnectionClosed as e:
            told = str(e)
        first.close()
        return {"idle_timeout_s": idle_timeout_s, "session_freed": freed_after is not None,
                "freed_after_s": None if freed_after is None else round(freed_after, 2),
                "idle_client_told": told}
    finally:
        srv.stop()


# -- huge numbers and NaN ----------------------------------------------------------------------------
def bench_huge_numbers(policy_path) -> dict:
    srv = start_server(policy_path)
    rng = np.random.default_rng(0)
    states = {"1e20": np.float32(1e20), "3e38": np.float32(3e38), "-3e38": np.float32(-3e38),
              "1e300 (float64)": np.float64(1e300), "2**62 (int64)": np.int64(2**62),
              "uint64 max": np.uint64(2**64 - 1)}
    replies, nan_sent = {}, 0
    try:
        with PolicyClient(srv.url) as c:
            c.reset("push the block")
            key = c.spec["state_key"]
            for name, v in states.items():
                o = valid_obs(c.spec, rng)
                o[key] = np.full(len(o[key]), v)
                try:
                    a = c.act(o)
                    replies[name] = "action"
                    nan_sent += not np.isfinite(a).all()
                except PolicyServerError:
                    replies[name] = "error"
                except PolicyFault as e:
                    replies[name] = f"fault:{e.kind}"
            # a NaN chunk out of the model itself: a fault, then nothing of it in the next ticks
            spec = srv.stepper.policy.specialist
            k, a_dim = spec.config.specialist.chunk_size, srv.stepper.policy.action_dim
            real = spec.predict_chunk
            spec.predict_chunk = lambda cond, generator=None: torch.full((1, k, a_dim), float("nan"))
            try:
                c.act(valid_obs(c.spec, rng))
                forced = "action (NaN sent)"
                nan_sent += 1
            except PolicyFault as e:
                forced = f"fault:{e.kind}"
            finally:
                spec.predict_chunk = real
            after = [c.act(valid_obs(c.spec, rng)) for _ in range(k)]
            poisoned = int(sum(not np.isfinite(a).all() for a in after))
            nan_sent += poisoned
        return {"huge_state_replies": replies, "forced_nan_chunk_reply": forced,
                "nan_actions_in_next_k_s_ticks": poisoned, "k_s": k, "nan_actions_sent": nan_sent}
    finally:
        srv.stop()


def bench_token_guessing(policy_path, guesses: int = 20) -> dict:
    srv = start_server(policy_path, token=TOKEN, auth_failure_delay_s=0.1)
    outcome = Counter()
    try:
        for i in range(guesses):
            try:
                PolicyClient(srv.url, token=f"guess-{i}").close()
                outcome["accepted"] += 1
            except PolicyServerError as e:
                outcome["locked_out" if "locked out" in str(e) else "invalid_token"] += 1
        s = socket.create_connection(("127.0.0.1", srv.port), source_address=("127.0.0.2", 0))
        with connect(srv.url, sock=s) as ws:  # another address still gets in with the token
            ws.send(pack({"type": "hello", "token": TOKEN, "protocol": 1}))
            other = unpack(ws.recv(timeout=REPLY_TIMEOUT_S))["type"]
        return {"wrong_guesses": guesses, "answers": dict(outcome), "other_address_with_token": other}
    finally:
        srv.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", default=None, help="a dual policy (default: build a tiny one)")
    ap.add_argument("--fuzz", type=int, default=3000, help="fuzz requests (bounded: at most 10000)")
    ap.add_argument("--flood", type=int, default=200, help="idle connections of the exhaustion test (<= 1000)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="robodual-reliability-") as tmp:
        policy = a.policy or tiny_policy(Path(tmp))
        t0 = time.monotonic()
        report = {
            "fuzz": bench_fuzz(policy, min(a.fuzz, 10_000)),
            "exhaustion": bench_exhaustion(policy, min(a.flood, 1000)),
            "idle_session": bench_idle(policy),
            "huge_numbers": bench_huge_numbers(policy),
            "token_guessing": bench_token_guessing(policy),
        }
        report["nan_actions_sent"] = report["fuzz"]["nan_actions_sent"] + report["huge_numbers"]["nan_actions_sent"]
        report["seconds"] = round(time.monotonic() - t0, 1)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
