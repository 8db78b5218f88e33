"""``python -m mission_server serve``: the MAVLink mission server, with its mission manager.

::

    python -m mission_server serve --vehicle udpout:127.0.0.1:14560 \\
                                   --gcs udpout:127.0.0.1:14550 [--config server.yaml]

The default ground-station link speaks first to QGroundControl's default port on this machine
(``udpout:127.0.0.1:14550``); QGroundControl on another machine: ``--gcs udpout:HOST:14550``.

The server's options (:func:`add_server_arguments`: links, configuration file, state
directory, telemetry log, signing key, duration, log level) make its
:class:`~mission_server.mavlink.server.ServerConfig` (:func:`config_from_args`: the file's
settings, overridden by the options). :func:`run_server` runs the server until SIGINT /
SIGTERM or ``--duration``; :func:`run_serve` attaches a
:class:`~mission_server.flight.manager.MissionManager` first (its settings: the config's
``mission_manager``, ``mission_spec`` and ``traffic`` sections with ``--ordered``,
``--time-limit`` and ``--resurvey`` over them), unless ``--no-manager``. gSCIP's harmless
callback lines are filtered from stderr while it runs.

Exit status: 0 stopped by a signal or after ``--duration``; 2 a configuration, link, state
directory or key that cannot be used (one ``error:`` line, before anything opens); 1 the
server thread stopped by itself.

Stopping (SIGINT, SIGTERM, ``--duration``) is clean at any moment: the mission manager is
stopped (a flight is cut as :meth:`~mission_server.flight.manager.MissionManager.stop` does,
its progress kept for a restart), waited for at most :data:`STOP_WAIT` s, the server stopped
(the state store closed; every file in it is written atomically, so what is on disk is a
whole version), and the solver threads given :data:`SOLVER_WAIT` s more to return. A solver
still running then (a planning within its time limit) cannot be interrupted from Python, and
letting the interpreter finalize under it can abort natively (a solver thread that comes
back into Python while the interpreter finalizes is ended inside C++ frames: "terminate
called"); so the process then ends at once with its exit status (``os._exit``), after
flushing its output.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from encoders.solvers.native_stderr import filtered_native_stderr
from mission_server.commands.common import EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_OK, read_config
from mission_server.flight.manager import MissionManager
from mission_server.flight.settings import ManagerSettings, ManagerSettingsError
from mission_server.mavlink.links import LinkError
from mission_server.mavlink.server import (
    MissionServer,
)
from mission_server.mavlink.server_config import (
    DEFAULT_GCS_URL,
    DEFAULT_VEHICLE_URL,
    ConfigError,
    ServerConfig,
)
from mission_server.mavlink.signing import SigningError, load_signing_key
from mission_server.mavlink.state_store import StateStoreError, default_state_dir
from mission_server.mavlink.tlog import TlogError
from mission_server.planning.scenario import ScenarioError

__all__ = ["add_server_arguments", "config_from_args", "run_server", "add_serve_arguments", "run_serve"]

log = logging.getLogger(__name__)

#: wall seconds ``serve`` waits for the mission manager's worker to stop
STOP_WAIT = 3.0
#: wall seconds ``serve`` then waits for the threads that may be inside a solver
SOLVER_WAIT = 1.0
#: the names of the mission manager's threads that may be inside a native solver
SOLVER_THREADS = frozenset({"mission-manager", "mission-flight", "replan", "traffic-replan", "window-milp"})


# --------------------------------------------------------------------------- the server alone


def add_server_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the server's own options to ``parser`` (a sub-command parser)."""
    parser.add_argument("--vehicle", metavar="URL", default=None,
                        help=f"MAVLink connection to the vehicle (default {DEFAULT_VEHICLE_URL})")
    parser.add_argument("--gcs", metavar="URL", default=None,
                        help=f"MAVLink connection for ground stations (default {DEFAULT_GCS_URL}: QGroundControl "
                             "on this machine; on another one udpout:HOST:14550; udpin:0.0.0.0:PORT to be "
                             "connected to)")
    parser.add_argument("--config", metavar="YAML", default=None,
                        help="server settings (see mission_server.mavlink.server.ServerConfig)")
    parser.add_argument("--state-dir", metavar="DIR", default=None,
                        help="keep accepted plans, records and flight logs in DIR (default "
                             "$XDG_STATE_HOME/mtl-mission-server, else ~/.local/state/"
                             "mtl-mission-server; 'none': keep nothing)")
    parser.add_argument("--tlog", metavar="FILE", default=None,
                        help="telemetry log of both links, pymavlink/QGC format (default "
                             "DIR/logs/<UTC time>.tlog with a state directory; 'none': off)")
    parser.add_argument("--signing-key", metavar="FILE", default=None,
                        help="MAVLink 2 signing on the ground-station link with the key in FILE "
                             "(64 hex digits, or a passphrase as in MAVProxy's `signing setup`)")
    parser.add_argument("--duration", metavar="S", type=float, default=None,
                        help="stop after S seconds (default: run until interrupted)")
    parser.add_argument("--log-level", default="INFO",
                        choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="logging level")
    return parser


def config_from_args(args: argparse.Namespace) -> ServerConfig:
    """Config file (if any) overridden by --vehicle / --gcs / --state-dir / --tlog; ``serve``
    keeps its state in :func:`~mission_server.mavlink.state_store.default_state_dir` unless the file
    or ``--state-dir`` says otherwise."""
    cfg_path = getattr(args, "config", None)
    cfg = ServerConfig.from_yaml(cfg_path) if cfg_path else ServerConfig()
    if getattr(args, "vehicle", None):
        cfg.vehicle = args.vehicle
    if getattr(args, "gcs", None):
        cfg.gcs = args.gcs
    if getattr(args, "state_dir", None) is not None:
        cfg.state_dir = args.state_dir
    elif "state_dir" not in getattr(cfg, "_given", ()):
        cfg.state_dir = str(default_state_dir())
    if getattr(args, "tlog", None) is not None:
        cfg.tlog = args.tlog
    cfg.check_storage()
    _check_signing_key(cfg, getattr(args, "signing_key", None))
    return cfg


def _check_signing_key(cfg: ServerConfig, option: str | None) -> None:
    """``--signing-key`` wins over the file's ``signing_key``; the key file must be usable
    (ConfigError naming it, so that ``serve`` exits with status 2 before opening anything)."""
    if option is not None:
        cfg.signing_key = option
        cfg.check_signing()
    if cfg.signing_key is not None:
        try:
            load_signing_key(cfg.signing_key)
        except SigningError as exc:
            raise ConfigError(str(exc)) from None


def run_server(args: argparse.Namespace,
               attach: Callable[[MissionServer], Callable[[], None] | None] | None = None) -> int:
    """Run the server until SIGINT/SIGTERM (or --duration). Returns the exit status.

    ``attach(server)`` (e.g. the mission manager) is called once the server runs; the callable
    it returns, if any, is called before the server stops."""
    level = getattr(logging, str(getattr(args, "log_level", "INFO")), logging.INFO)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    try:
        config = config_from_args(args)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        server = MissionServer(config)
        server.start()
    except (LinkError, StateStoreError, TlogError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        detach = attach(server) if attach is not None else None
    except BaseException:
        server.stop()
        raise
    done = threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: done.set())
    duration = getattr(args, "duration", None)
    deadline = None if duration is None else time.monotonic() + max(0.0, float(duration))
    try:
        while not done.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            if not server.running:
                print("error: the server thread stopped", file=sys.stderr)
                return EXIT_INTERNAL
            done.wait(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        if detach is not None:
            detach()
        server.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return EXIT_OK


# --------------------------------------------------------------------------- with the mission manager


def add_serve_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``serve`` with the mission manager: the server's options plus the manager's."""
    add_server_arguments(parser)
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
    """``--resurvey CYCLES``: a whole number >= 1."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number of cycles, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive number of cycles, got {text!r}")
    return n


def run_serve(args: argparse.Namespace) -> int:
    """``python -m mission_server serve``: the server with a mission manager attached."""
    if getattr(args, "no_manager", False):
        return run_server(args)
    data: Mapping[str, Any] = {}
    if getattr(args, "config", None):
        try:  # the guarded reader: size, UTF-8, nesting, aliases, duplicate keys
            data = read_config(args.config) or {}
        except ScenarioError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
    try:
        settings = ManagerSettings.from_config(data, str(getattr(args, "config", None) or "config"),
                                               ordered=bool(getattr(args, "ordered", False)),
                                               time_limit=getattr(args, "time_limit", None),
                                               resurvey=getattr(args, "resurvey", None))
    except ManagerSettingsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT

    def attach(server: MissionServer) -> Callable[[], None]:
        manager = MissionManager(server, settings).attach().start()
        return lambda: manager.stop(STOP_WAIT)

    with filtered_native_stderr():  # gSCIP's harmless callback noise
        code = run_server(args, attach=attach)
        solving = _wait_for_solvers(SOLVER_WAIT)
    if solving and threading.current_thread() is threading.main_thread():
        log.warning("stopped while %s still solved: the process ends without waiting for the solver",
                    ", ".join(sorted({t.name for t in solving})))
        _end_process(code)
    return code


def _wait_for_solvers(timeout: float) -> list[threading.Thread]:
    """Wait at most ``timeout`` s for the threads of :data:`SOLVER_THREADS` to end; the ones
    still alive then."""
    deadline = time.monotonic() + timeout
    while True:
        alive = [t for t in threading.enumerate() if t.name in SOLVER_THREADS and t.is_alive()]
        if not alive or time.monotonic() >= deadline:
            return alive
        alive[0].join(min(0.05, max(deadline - time.monotonic(), 0.0)))


def _end_process(code: int) -> None:
    """End the process now with ``code``, skipping the interpreter's finalization (a native
    solver thread still running would abort it); the output is flushed first."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)
