"""``python -m mission_server ...``: see :mod:`mission_server.commands.cli`."""

from __future__ import annotations

import sys

from mission_server.commands.cli import main

if __name__ == "__main__":
    sys.exit(main())
