"""``python -m mission_server COMMAND ...``: the dispatcher of the command line.

Each command lives in its own module of :mod:`mission_server.commands` (:data:`COMMANDS`),
which is imported only when it is chosen (``--help`` stays quick): the module adds its
options to the command's parser and runs it. :func:`main` parses the arguments, checks a
``--config`` file before the command starts
(:func:`~mission_server.commands.config_check.check_config_file`), filters gSCIP's harmless
callback lines from stderr for the commands that solve in this process, and turns what the
command raises into its exit code (:func:`~mission_server.commands.common.run_guarded`).

Exit codes: 0 success (a verified plan; ``simulate``: the flown trajectory satisfies the
spec); 1 internal error (a plan failed its independent verification, the solver crashed, a
bug); 2 bad input (a file, an argument, a specification: ``error: FILE: KEY: what is wrong
(line N)`` on stderr, never a traceback); 3 proven infeasible; 4 no plan within the time
limit; 5 ``simulate`` / ``demo``: the flight violated the spec; 130 interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import sys
from collections.abc import Sequence
from dataclasses import dataclass

from encoders.solvers.native_stderr import filtered_native_stderr
from mission_server.commands.common import DEFAULT_SCENARIO, EXIT_BAD_INPUT, eprint, run_guarded
from mission_server.commands.config_check import check_config_file

__all__ = ["COMMANDS", "Command", "build_parser", "main"]


@dataclass(frozen=True)
class Command:
    """A sub-command: its name and help line, and the module that defines
    ``add_arguments(parser)`` and ``run(args) -> int`` under the names given.
    ``native_noise``: the command solves in this process (or its children), so gSCIP's
    callback lines are filtered from stderr while it runs (``serve`` and ``demo`` filter
    them themselves, around the part that solves)."""

    name: str
    help: str
    module: str
    add_arguments: str
    run: str
    native_noise: bool = False


#: The commands, in the order ``--help`` lists them.
COMMANDS: tuple[Command, ...] = (
    Command("plan", "plan one scenario: summary, plan file, plot",
            "mission_server.commands.plan", "add_plan_arguments", "run_plan", native_noise=True),
    Command("bench", "benchmark the shipped scenarios on the backends",
            "mission_server.commands.bench", "add_bench_arguments", "run_bench", native_noise=True),
    Command("serve", "run the MAVLink mission server (relay, mission protocol, mission manager)",
            "mission_server.commands.serve", "add_serve_arguments", "run_serve"),
    Command("demo", "fly the workspace 1 mission: stub vehicle, server, MAVSDK ground station",
            "mission_server.commands.demo", "add_demo_arguments", "run_demo"),
    Command("simulate", "fly a scenario in closed loop (receding horizon, tracking, plant)",
            "mission_server.commands.simulate", "add_simulate_arguments", "run_simulate", native_noise=True),
    Command("plan-mission", "plan a mission file (.plan / QGC WPL) as serve would, without flying it",
            "mission_server.commands.plan_mission", "add_plan_mission_arguments", "run_plan_mission",
            native_noise=True),
)


def _chosen_command(argv: Sequence[str]) -> str | None:
    for tok in argv:
        if not tok.startswith("-"):
            return tok
    return None


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """The parser; the options of the command that ``argv`` chooses are added (its module
    imported), the other commands are listed by name and help line only."""
    parser = argparse.ArgumentParser(
        prog="python -m mission_server",
        description="Plan Metric Temporal Logic missions as MILPs (OR-Tools) and serve them over MAVLink.",
        epilog="exit codes: 0 plan found (verified), 1 internal error, 2 bad input, "
               "3 proven infeasible, 4 no plan within the time limit",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = _chosen_command(argv)
    for cmd in COMMANDS:
        sp = sub.add_parser(cmd.name, help=cmd.help)
        if chosen == cmd.name:
            module = importlib.import_module(cmd.module)
            getattr(module, cmd.add_arguments)(sp)
            sp.set_defaults(run=getattr(module, cmd.run), native_noise=cmd.native_noise)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code (see the module docstring)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or bad arguments (2)
        return int(exc.code or 0) if isinstance(exc.code, int) else EXIT_BAD_INPUT
    if getattr(args, "run", None) is None:
        sys.stderr.write(parser.format_help())
        eprint("error: choose a command, e.g. `python -m mission_server plan` "
               f"(plans {DEFAULT_SCENARIO})")
        return EXIT_BAD_INPUT

    def command() -> int:
        if getattr(args, "config", None):
            check_config_file(args.command, args.config, args)
        with filtered_native_stderr() if args.native_noise else contextlib.nullcontext():
            return args.run(args)

    return run_guarded(command)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
