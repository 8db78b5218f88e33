"""Test-session isolation: the ``serve`` command's default state directory
(``$XDG_STATE_HOME/mtl-mission-server``) points into a fresh temporary directory, so that no
test reads or locks the user's real state and tests running side by side do not share it."""

from __future__ import annotations

import os
import shutil
import tempfile

_XDG = tempfile.mkdtemp(prefix="mtl-test-xdg-")
os.environ["XDG_STATE_HOME"] = _XDG


def pytest_unconfigure(config) -> None:  # noqa: ANN001 - pytest hook
    shutil.rmtree(_XDG, ignore_errors=True)
