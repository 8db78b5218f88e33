"""Test-session set-up shared by every test module.

* Isolation: the ``serve`` command's default state directory (``$XDG_STATE_HOME/mtl-mission-server``)
  points into a fresh temporary directory, so that no test reads or locks the user's real state and
  tests running side by side do not share it.
* The shared data (the case-study scenarios, sample missions) lives in a folder beside the project,
  ``<project root>/../shared``, or where the environment variable ``MTL_SHARED`` says. Every test
  finds it through :func:`shared_dir` (or the ``shared`` fixture); when it is missing, the tests
  that need it fail with a message naming the place looked at, instead of reading another tree.
* Two workers (pytest-xdist, ``-n 2`` in pyproject's addopts): a test marked ``solo`` (its verdict
  depends on how much a solver gets done within a wall-clock budget, with little to spare on two
  cores) runs while no other test runs: the other worker waits before its next test (a
  readers-writer lock on two files of a folder of the run, :func:`pytest_runtest_protocol`). The
  ``solo`` tests form one xdist group, so that one worker runs them one after the other (first:
  xdist schedules the largest group first) and takes the lock once.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import tempfile
from pathlib import Path

import pytest

_XDG = tempfile.mkdtemp(prefix="mtl-test-xdg-")
os.environ["XDG_STATE_HOME"] = _XDG

#: The project root (the folder of pyproject.toml).
ROOT = Path(__file__).resolve().parents[1]
#: Environment variable that overrides where the shared data folder is.
SHARED_ENV = "MTL_SHARED"


def shared_dir(sub: str = "") -> Path:
    """The shared data folder (``$MTL_SHARED``, else the project root's parent / ``shared``),
    or its sub-folder ``sub`` (e.g. ``"scenarios"``). Raises FileNotFoundError naming the
    path looked at (and how to point elsewhere) when it is not a directory."""
    env = os.environ.get(SHARED_ENV)
    base = Path(env).expanduser() if env else ROOT.parent / "shared"
    path = base / sub if sub else base
    if not path.is_dir():
        origin = f"${SHARED_ENV}={env!r}" if env else f"the project root's parent ({ROOT.parent})"
        raise FileNotFoundError(f"shared test data not found: {path} is not a directory (looked in {origin}; "
                                f"set {SHARED_ENV} to the folder holding scenarios/ and missions/)")
    return path


@pytest.fixture(scope="session")
def shared() -> Path:
    """The shared data folder (:func:`shared_dir`)."""
    return shared_dir()


#: Environment variable naming the folder of the ``solo`` lock files, set by the xdist controller
#: for its workers.
LOCKS_ENV = "MTL_TEST_LOCKS"
_own_locks: str | None = None  # the folder this process made (the controller), removed at the end


def pytest_configure(config) -> None:  # noqa: ANN001 - pytest hook
    global _own_locks
    if not hasattr(config, "workerinput") and getattr(config.option, "numprocesses", None):
        _own_locks = tempfile.mkdtemp(prefix="mtl-test-locks-")
        os.environ[LOCKS_ENV] = _own_locks  # the workers, started after this, inherit it


def pytest_collection_modifyitems(items) -> None:  # noqa: ANN001 - pytest hook
    for item in items:
        if item.get_closest_marker("solo") is not None:
            item.add_marker(pytest.mark.xdist_group("solo"))


class _RunLock:
    """A readers-writer lock between the workers of one run: every test holds it shared, a
    ``solo`` test exclusive. A turnstile (taken exclusively on the way in, by both kinds) makes a
    waiting solo test block the next shared ones, so that it gets the lock between two tests of
    the other worker instead of waiting for it to run out of tests."""

    def __init__(self, folder: str) -> None:
        self._turnstile = os.open(os.path.join(folder, "turnstile"), os.O_RDWR | os.O_CREAT, 0o600)
        self._room = os.open(os.path.join(folder, "room"), os.O_RDWR | os.O_CREAT, 0o600)
        self.held: str | None = None  # None, "shared" or "solo"

    def acquire(self, kind: str) -> None:
        fcntl.flock(self._turnstile, fcntl.LOCK_EX)
        try:
            fcntl.flock(self._room, fcntl.LOCK_EX if kind == "solo" else fcntl.LOCK_SH)
        finally:
            fcntl.flock(self._turnstile, fcntl.LOCK_UN)
        self.held = kind

    def release(self) -> None:
        fcntl.flock(self._room, fcntl.LOCK_UN)
        self.held = None


_run_lock: _RunLock | None = None


def _kind(item) -> str:  # noqa: ANN001 - a pytest item
    return "solo" if item.get_closest_marker("solo") is not None else "shared"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):  # noqa: ANN001, ANN201 - pytest hook
    """Under xdist: each test (setup, call, teardown) holds the run's lock, shared, or exclusive
    for a ``solo`` test; the exclusive lock is kept while the worker's next test is solo too."""
    global _run_lock
    folder = os.environ.get(LOCKS_ENV)
    if folder is None or not os.environ.get("PYTEST_XDIST_WORKER"):
        yield
        return
    if _run_lock is None:
        _run_lock = _RunLock(folder)
    kind = _kind(item)
    if _run_lock.held != kind:
        if _run_lock.held is not None:
            _run_lock.release()
        _run_lock.acquire(kind)
    try:
        yield
    finally:
        if kind == "shared" or nextitem is None or _kind(nextitem) != "solo":
            _run_lock.release()


def pytest_unconfigure(config) -> None:  # noqa: ANN001 - pytest hook
    shutil.rmtree(_XDG, ignore_errors=True)
    if _own_locks is not None:
        shutil.rmtree(_own_locks, ignore_errors=True)
