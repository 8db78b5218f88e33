"""``python -m mission_server ...``

Uses ``mission_server.cli.main`` when that module exists. Until then (temporary) only the
``serve`` sub-command is available, dispatched here.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys


def _fallback_main(argv: list[str] | None = None) -> int:
    from .server import add_serve_arguments, run_serve

    parser = argparse.ArgumentParser(prog="python -m mission_server")
    sub = parser.add_subparsers(dest="command", required=True)
    add_serve_arguments(sub.add_parser("serve", help="run the MAVLink mission server"))
    args = parser.parse_args(argv)
    return run_serve(args)


def main(argv: list[str] | None = None) -> int:
    if importlib.util.find_spec("mission_server.cli") is not None:
        from .cli import main as cli_main

        return int((cli_main() if argv is None else cli_main(argv)) or 0)
    return _fallback_main(argv)


if __name__ == "__main__":
    sys.exit(main())
