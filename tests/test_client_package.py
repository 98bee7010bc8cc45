"""The robot's client as its own distribution (packages/robodual-client): installed alone in a
fresh virtual environment, without torch or robodual, it drives a running `robodual serve`.

Takes about 30-60 s (a venv, one pip install of numpy, msgpack and websockets from pip's cache,
and a server start)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CLIENT = ROOT / "packages" / "robodual-client"

ROBOT = r"""
import json, sys
import numpy as np
from robodual_client import PolicyClient

url, token = sys.argv[1], sys.argv[2]
with PolicyClient(url, token=token) as policy:
    spec = policy.spec
    policy.reset("push the block")
    rng = np.random.default_rng(0)
    s = spec["image_size"]
    obs = {k: rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for k in spec["image_keys"]}
    obs[spec["state_key"]] = np.zeros(spec["proprio_dim"], np.float32)
    actions = [policy.act(obs) for _ in range(3)]
print(json.dumps({
    "shape": list(actions[0].shape), "dtype": str(actions[0].dtype),
    "finite": bool(all(np.isfinite(a).all() for a in actions)), "action_dim": spec["action_dim"],
    "heavy_modules": sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "robodual", "transformers")),
}))
"""


def _clean_env() -> dict:
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}


@pytest.mark.slow
def test_the_client_package_alone_in_a_fresh_venv_drives_robodual_serve(dual, tmp_path):
    env = _clean_env()
    venv_dir = tmp_path / "robot-venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv_dir)], check=True, env=env)  # a plain venv
    py = venv_dir / "bin" / "python"
    src = tmp_path / "robodual-client"  # a copy: building in place would leave build/ in the work tree
    shutil.copytree(CLIENT, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    pip = subprocess.run([str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check",
                          "-c", str(ROOT / "constraints.txt"), str(src)], capture_output=True, text=True, env=env)
    assert pip.returncode == 0, pip.stdout + pip.stderr

    listed = subprocess.run([str(py), "-m", "pip", "list", "--format", "json", "--disable-pip-version-check"],
                            capture_output=True, text=True, check=True, env=env).stdout
    names = {d["name"].lower().replace("_", "-") for d in json.loads(listed)}
    assert names - {"pip", "setuptools", "wheel"} == {"robodual-client", "numpy", "msgpack", "websockets"}
    for heavy in ("torch", "robodual"):
        r = subprocess.run([str(py), "-c", f"import {heavy}"], capture_output=True, text=True, env=env, cwd=tmp_path)
        assert r.returncode != 0 and "ModuleNotFoundError" in r.stderr, heavy

    out = open(tmp_path / "serve.out", "w+")
    server = subprocess.Popen(
        [sys.executable, "-m", "robodual.cli.main", "serve", "--policy", str(dual["dual"]), "--port", "0",
         "--runtime", "sync", "--token", "robot"], stdout=out, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (m := re.search(r"serving .* on (ws://127\.0\.0\.1:\d+)", (tmp_path / "serve.out").read_text())):
            assert server.poll() is None, (tmp_path / "serve.out").read_text()
            assert time.monotonic() < deadline
            time.sleep(0.1)
        robot = subprocess.run([str(py), "-c", ROBOT, m.group(1), "robot"], capture_output=True, text=True,
                               env=env, cwd=tmp_path, timeout=120)
        assert robot.returncode == 0, robot.stderr
        got = json.loads(robot.stdout.strip().splitlines()[-1])
        assert got == {"shape": [got["action_dim"]], "dtype": "float32", "finite": True,
                       "action_dim": got["action_dim"], "heavy_modules": []}
    finally:
        server.terminate()
        server.wait(timeout=60)
