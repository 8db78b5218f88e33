"""Test-session set-up shared by every test module.

* Isolation: the ``serve`` command's default state directory (``$XDG_STATE_HOME/mtl-mission-server``)
  points into a fresh temporary directory, so that no test reads or locks the user's real state and
  tests running side by side do not share it.
* The shared data (the case-study scenarios, sample missions) lives in a folder beside the project,
  ``<project root>/../shared``, or where the environment variable ``MTL_SHARED`` says. Every test
  finds it through :func:`shared_dir` (or the ``shared`` fixture); when it is missing, the tests
  that need it fail with a message naming the place looked at, instead of reading another tree.
"""

from __future__ import annotations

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


def pytest_unconfigure(config) -> None:  # noqa: ANN001 - pytest hook
    shutil.rmtree(_XDG, ignore_errors=True)
