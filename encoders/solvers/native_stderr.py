"""Dropping known harmless lines that a solver's native code writes to the C stderr.

OR-Tools' gSCIP prints two lines on file descriptor 2 whenever callbacks are registered on a
SCIP model; the solve and its callbacks work, but the lines read like a failure.
:func:`filtered_native_stderr` routes file descriptor 2 through a pipe for the duration of a
``with`` block and copies every line that contains none of the patterns back to the real
stderr, so Python's own messages and the solvers' other output pass unchanged.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from collections.abc import Iterator, Sequence

__all__ = ["NATIVE_NOISE", "filtered_native_stderr"]

#: Lines that OR-Tools' gSCIP (9.15) prints on the C stderr whenever callbacks are registered.
NATIVE_NOISE: tuple[bytes, ...] = (
    b"SCIPcatchEvent does not support variable or row change events",
    b"[gscip_event_handler.cc:124] ERROR: Error <-9> in function call",
)


@contextlib.contextmanager
def filtered_native_stderr(patterns: Sequence[bytes] = NATIVE_NOISE) -> Iterator[None]:
    """Route file descriptor 2 through a pipe and drop the lines containing ``patterns``
    (everything else, Python's and the solvers' output, passes unchanged, line by line).
    Does nothing when stderr has no file descriptor (e.g. captured by a test runner)."""
    try:
        fd = sys.stderr.fileno()
        sys.stderr.flush()
        saved = os.dup(fd)
    except (AttributeError, OSError, ValueError):
        yield
        return
    r, w = os.pipe()
    os.dup2(w, fd)
    os.close(w)

    def pump() -> None:
        with os.fdopen(r, "rb", buffering=0) as src:
            pending = b""
            while True:
                chunk = src.read(65536)
                if not chunk:
                    break
                pending += chunk
                *lines, pending = pending.split(b"\n")
                for line in lines:
                    if not any(p in line for p in patterns):
                        _write_all(saved, line + b"\n")
            if pending and not any(p in pending for p in patterns):
                _write_all(saved, pending)

    thread = threading.Thread(target=pump, name="stderr-filter", daemon=True)
    thread.start()
    try:
        yield
    finally:
        try:
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        os.dup2(saved, fd)  # closes the pipe's last write end: the pump sees EOF
        thread.join(timeout=5.0)
        os.close(saved)


def _write_all(fd: int, data: bytes) -> None:
    """Write to fd; a closed or broken stderr drops the data (the pump must keep draining)."""
    try:
        while data:
            data = data[os.write(fd, data):]
    except OSError:
        pass
