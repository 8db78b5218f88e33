"""Run a function in a thread of lower scheduling priority and wait for it (:func:`run_niced`)."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable

__all__ = ["run_niced"]


def run_niced(fn: Callable[[], None], nice: int, timeout: float | None = None) -> bool:
    """Run ``fn`` in a thread whose scheduling priority is ``nice`` steps lower (Linux threads
    are tasks: os.setpriority on the native thread id; threads it starts inherit it), wait
    for it (at most ``timeout`` wall seconds), and re-raise its exception here. False when it
    is still running after ``timeout`` (it is left to finish on its own: a Python thread
    cannot be killed)."""
    box: dict[str, BaseException] = {}

    def body() -> None:
        if nice > 0 and hasattr(os, "setpriority"):
            try:
                tid = threading.get_native_id()
                os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + int(nice))
            except OSError:
                pass
        try:
            fn()
        except BaseException as exc:  # re-raised in the caller
            box["error"] = exc

    t = threading.Thread(target=body, name="mission-flight", daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive():
        return False
    if "error" in box:
        raise box["error"]
    return True
