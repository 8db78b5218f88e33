"""Worker processes for the branch and bound of :class:`encoders.bounds.search.TaskBoundSearch`.

The search is best-first over boxes of dwell starts, and nearly all of its time goes to one
step: branching an open box and solving the LPs of its children (:meth:`Expander.expand
<encoders.bounds.expansion.Expander.expand>`: small LPs, re-solved by HiGHS). With
``workers`` = K > 1 the search starts K - 1 Python processes of their own (``python -m
encoders.bounds.workers``) and keeps each of them :data:`DEPTH` boxes ahead, so that a worker
never waits for the search to take in its last expansion; the search's own process expands
the next boxes meanwhile (K processes on K cores, none of them only dispatching), and takes
the workers' expansions in between its own. Processes rather than threads: the LPs are short
and the Python around them holds the interpreter lock, so threads on one tree gain little.
A child box's LP starts from its parent's basis, which only the process that solved the
parent has: each process is given, among the boxes near the smallest, those it solved
(:func:`encoders.bounds.expansion.pick_own`).

Every box whose bound is below the optimum has to be expanded whatever the order, so the work
divides between the processes; the price is a few boxes expanded while a better leaf was
already on its way (at most :data:`DEPTH` per worker), and a tree whose order, not its bound,
changes from run to run.

The protocol, frames of an 8-byte big-endian length and a pickle:

* search -> worker, on the worker's stdin: the :class:`~encoders.bounds.expansion.Expander` (first
  frame; its LP is rebuilt cold), then ``(node, best)`` per box; end of file stops the worker;
* worker -> search, on the pipe that was the worker's stdout (the worker points its own
  stdout at /dev/null, so that nothing a library prints can corrupt the stream): ``"ready"``
  once its LP is built, then one :class:`~encoders.bounds.expansion.Expansion` per box, in order, or
  ``("error", traceback)`` when an expansion raised (the search then goes on by itself, where
  the same error is raised where it can be read).

A worker that cannot start, dies or errs sets :attr:`ExpansionPool.failed`; the search takes
its outstanding boxes back (:meth:`ExpansionPool.take_back`) and goes on in its own process.
"""

from __future__ import annotations

import collections
import os
import pickle
import select
import struct
import subprocess
import sys
import threading
import time
import traceback
import weakref
from typing import BinaryIO

from encoders.bounds.expansion import pick_own

__all__ = ["ExpansionPool", "main"]

#: seconds a worker may take to start and build its LP before the pool counts as failed
START_TIMEOUT = 60.0
#: seconds one box's expansion may take before the pool counts as failed (one takes ms)
EXPAND_TIMEOUT = 120.0

#: boxes given to one worker at a time: the next one waits in its pipe, so that the worker
#: does not idle while this process takes in its last expansion and picks the next box
DEPTH = 2

_HEADER = struct.Struct(">Q")


def _write(stream: BinaryIO, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(len(data)) + data)
    stream.flush()


def _read_exact(fd: int, n: int) -> bytes | None:
    parts, left = [], n
    while left:
        chunk = os.read(fd, min(left, 1 << 20))
        if not chunk:
            return None
        parts.append(chunk)
        left -= len(chunk)
    return b"".join(parts)


def _read(fd: int):
    """The next frame's object, or None at end of file."""
    head = _read_exact(fd, _HEADER.size)
    if head is None:
        return None
    (n,) = _HEADER.unpack(head)
    body = _read_exact(fd, n)
    return None if body is None else pickle.loads(body)


class _Worker:
    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.fd = proc.stdout.fileno()
        self.nodes: collections.deque = collections.deque()  # the boxes given to it, in order


def _stop(procs: list) -> None:
    """End the worker processes: end of file on their stdin (they exit), and a thread that reaps
    them, killing any still up after a second."""
    procs = list(procs)
    for proc in procs:
        try:
            proc.stdin.close()
        except OSError:
            pass

    def reap() -> None:
        deadline = time.monotonic() + 1.0
        for proc in procs:
            try:
                proc.wait(max(deadline - time.monotonic(), 0.01))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            proc.stdout.close()

    threading.Thread(target=reap, daemon=True, name="bound-workers-reap").start()


class ExpansionPool:
    """``workers`` processes that expand open boxes for the search (``ready``, ``room``,
    ``busy``, ``lowest``, ``pick``, ``submit``, ``collect``, ``take_back``). They are started
    in a background thread, so the search goes on in its own process meanwhile."""

    def __init__(self, expander, workers: int) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be a positive number of processes, got {workers!r}")
        self.failed = False
        self.message = ""  # why it failed
        self._workers: list[_Worker] = []
        self._procs: list[subprocess.Popen] = []
        self._ready = threading.Event()
        self._closed = threading.Event()
        self._finalizer = weakref.finalize(self, _stop, self._procs)
        payload = pickle.dumps(expander, protocol=pickle.HIGHEST_PROTOCOL)
        self._thread = threading.Thread(target=self._start, args=(payload, workers), daemon=True,
                                        name="bound-workers")
        self._thread.start()

    def _fail(self, message: str) -> None:
        if not self.failed:
            self.message = message
        self.failed = True

    def _start(self, payload: bytes, workers: int) -> None:
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([root] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        started: list[_Worker] = []
        try:
            for _ in range(workers):  # all started first: they import numpy and HiGHS side by side
                if self._closed.is_set():
                    return
                proc = subprocess.Popen([sys.executable, "-m", "encoders.bounds.workers"], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env)
                self._procs.append(proc)
                started.append(_Worker(proc))
                if self._closed.is_set():  # close() came while this one started
                    proc.kill()
                    return
            for w in started:  # the payload is larger than a pipe's buffer: each waits for its reader
                w.proc.stdin.write(_HEADER.pack(len(payload)) + payload)
                w.proc.stdin.flush()
            deadline = time.monotonic() + START_TIMEOUT
            for w in started:
                while not select.select([w.fd], [], [], 0.1)[0]:
                    if self._closed.is_set():
                        return
                    if time.monotonic() > deadline:
                        self._fail(f"a worker did not start within {START_TIMEOUT:g} s")
                        return
                if _read(w.fd) != "ready":
                    self._fail("a worker exited while starting")
                    return
        except (OSError, ValueError, pickle.PickleError, EOFError) as exc:
            self._fail(f"the workers could not start: {exc}")
            return
        self._workers = started
        self._ready.set()

    def ready(self) -> bool:
        return self._ready.is_set() and not self.failed

    def room(self) -> bool:
        return any(len(w.nodes) < DEPTH for w in self._workers)

    def busy(self) -> bool:
        return any(w.nodes for w in self._workers)

    def lowest(self) -> float:
        """The smallest bound among the boxes out (inf when none): still open."""
        return min((node[0] for w in self._workers for node in w.nodes), default=float("inf"))

    def _next(self) -> int:
        """The worker to give the next box: the one with the fewest boxes out."""
        return min(range(len(self._workers)), key=lambda i: len(self._workers[i].nodes))

    def pick(self, heap: list, owner: dict) -> int:
        """Which heap entry the next worker (:meth:`_next`) should expand
        (:func:`encoders.bounds.expansion.pick_own`: one it solved, if near the smallest)."""
        return pick_own(heap, owner, self._next())

    def submit(self, node, best: float | None) -> None:
        """Give the box ``node`` (a heap entry of the search) to the worker of :meth:`_next`."""
        w = self._workers[self._next()]
        w.nodes.append(node)
        try:
            _write(w.proc.stdin, (node, best))
        except OSError as exc:
            self._fail(f"a worker stopped: {exc}")

    def collect(self, timeout: float = EXPAND_TIMEOUT) -> list:
        """The expansions that are in, waiting up to ``timeout`` s for a first one (0: only
        those already in); [(node, Expansion), ...]. Waiting :data:`EXPAND_TIMEOUT` in vain
        counts as a failure."""
        busy = [w for w in self._workers if w.nodes]
        if not busy or self.failed:
            return []
        readable = select.select([w.fd for w in busy], [], [], timeout)[0]
        if not readable:
            if timeout >= EXPAND_TIMEOUT:
                self._fail(f"no worker answered within {EXPAND_TIMEOUT:g} s")
            return []
        out = []
        for w in busy:
            if w.fd not in readable:
                continue
            try:
                got = _read(w.fd)
            except (OSError, pickle.PickleError, EOFError) as exc:
                got = ("error", str(exc))
            if got is None or isinstance(got, tuple):
                self._fail("a worker exited" if got is None else f"a worker failed: {got[1]}")
                continue
            got.worker = self._workers.index(w)
            out.append((w.nodes.popleft(), got))
        return out

    def take_back(self) -> list:
        """The boxes still out (their expansions will not be taken in)."""
        nodes = [node for w in self._workers for node in w.nodes]
        for w in self._workers:
            w.nodes.clear()
        return nodes

    def close(self) -> None:
        """Stop the workers (also done when the pool is garbage collected). Workers still
        starting are killed (nothing of theirs is lost), which also ends the start thread."""
        self._closed.set()
        if not self._ready.is_set():
            for proc in list(self._procs):
                proc.kill()
        self._workers = []
        self._finalizer()


def main() -> None:
    """A worker: read the expander, then expand box after box until end of file."""
    out = os.fdopen(os.dup(1), "wb")
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)  # whatever a library prints goes nowhere, not into the stream
    fd = sys.stdin.buffer.fileno()
    expander = _read(fd)
    if expander is None:
        return
    _write(out, "ready")
    lp = expander.rel.lp
    while True:
        msg = _read(fd)
        if msg is None:
            return
        node, best = msg
        val, _, boxes, sides, x = node
        before = lp.solves
        try:
            got = expander.expand(val, boxes, sides, x, best)
        except Exception:  # reported to the search, which redoes the box itself
            _write(out, ("error", traceback.format_exc()))
            return
        got.lps = lp.solves - before
        _write(out, got)


if __name__ == "__main__":
    main()
