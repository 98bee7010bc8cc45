"""Fault injection for the generalist worker: test that control survives a generalist that
crashes, hangs or slows down (use it to rehearse a deployment, too).

`faulty_generalist` is a worker factory: it builds the real generalist through `inner` and
wraps it so that call number `at_call` (1-based, counted per worker process) crashes the process,
hangs forever, or raises; `slow_s` adds a delay to every call. A restarted worker counts afresh,
so pass `once_file` to make the fault happen only in the first process that reaches it.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

FAULTS = ("crash", "hang", "raise", "none")


class FaultyGeneralist:
    def __init__(self, inner, fault: str, at_call: int, slow_s: float, once_file: str | None):
        if fault not in FAULTS:
            raise ValueError(f"fault must be one of {FAULTS}, got {fault!r}")
        self.inner, self.fault, self.at_call, self.slow_s = inner, fault, int(at_call), float(slow_s)
        self.once_file = Path(once_file) if once_file else None
        self.calls = 0

    def __getattr__(self, name):  # parameters(), config, ... of the real generalist
        return getattr(self.inner, name)

    def warmup(self):
        if hasattr(self.inner, "warmup"):
            self.inner.warmup()

    def eval(self):
        self.inner.eval()
        return self

    def _armed(self) -> bool:
        if self.calls != self.at_call or self.fault == "none":
            return False
        if self.once_file is None:
            return True
        try:  # exclusive create: only the first process to get here injects the fault
            fd = os.open(self.once_file, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return False
        os.close(fd)
        return True

    def generate(self, images, instructions):
        self.calls += 1
        if self._armed():
            if self.fault == "crash":
                os._exit(3)  # like a segfault: no exception, no cleanup
            if self.fault == "hang":
                while True:
                    time.sleep(3600)
            raise RuntimeError(f"injected generalist failure at call {self.calls}")
        if self.slow_s:
            time.sleep(self.slow_s)
        return self.inner.generate(images, instructions)


def faulty_generalist(inner: str, inner_kwargs: dict[str, Any] | None = None, fault: str = "none",
                      at_call: int = 1, slow_s: float = 0.0, once_file: str | None = None,
                      device: str = "cpu"):
    from .worker import resolve_factory

    kwargs = {"device": device, **(inner_kwargs or {})}
    return FaultyGeneralist(resolve_factory(inner)(**kwargs), fault, at_call, slow_s, once_file)
