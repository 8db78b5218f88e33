"""``python -m mission_server serve``: its command-line arguments and the server run with a
:class:`~mission_server.flight.manager.MissionManager` attached."""

from __future__ import annotations

from typing import Any, Callable, Mapping

from mission_server.flight.settings import ManagerSettings, ManagerSettingsError

__all__ = ["add_serve_arguments", "run_serve"]


def add_serve_arguments(parser: Any) -> Any:
    """``serve`` with the mission manager: the server's options plus the manager's."""
    from mission_server.mavlink.server import add_serve_arguments as server_arguments

    server_arguments(parser)
    parser.add_argument("--ordered", action="store_true",
                        help="fly the tasks in upload order (each task not entered before the previous one)")
    parser.add_argument("--time-limit", type=float, default=None, metavar="S",
                        help="seconds for the initial full-horizon plan (default 30)")
    parser.add_argument("--no-manager", action="store_true",
                        help="relay and mission protocol only: MISSION_START is answered UNSUPPORTED")
    parser.add_argument("--resurvey", nargs="?", const=True, default=None, type=_cycles_argument,
                        metavar="CYCLES",
                        help="fly the mission again and again without landing: CYCLES cycles, or until "
                             "stopped or cleared without a number (config: mission_manager.resurvey)")
    return parser


def _cycles_argument(text: str) -> int:
    import argparse

    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number of cycles, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive number of cycles, got {text!r}")
    return n


def run_serve(args: Any) -> int:
    """``python -m mission_server serve``: the server with a mission manager attached."""
    import sys

    from mission_server.flight.manager import MissionManager
    from mission_server.planning.scenario import ScenarioError, read_yaml
    from mission_server.mavlink.server import run_serve as server_run

    if getattr(args, "no_manager", False):
        return server_run(args)
    data: Mapping[str, Any] = {}
    if getattr(args, "config", None):
        try:  # the guarded reader: size, UTF-8, nesting, aliases, duplicate keys
            data = read_yaml(args.config, "config")[0] or {}
        except ScenarioError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    try:
        settings = ManagerSettings.from_config(data, str(getattr(args, "config", None) or "config"),
                                               ordered=bool(getattr(args, "ordered", False)),
                                               time_limit=getattr(args, "time_limit", None),
                                               resurvey=getattr(args, "resurvey", None))
    except ManagerSettingsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    holder: dict[str, MissionManager] = {}

    def attach(server: Any) -> Callable[[], None]:
        holder["m"] = MissionManager(server, settings).attach().start()
        return holder["m"].stop

    from mission_server.commands.cli import filtered_native_stderr

    with filtered_native_stderr():  # gSCIP's harmless callback noise
        return server_run(args, attach=attach)
