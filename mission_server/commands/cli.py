"""``python -m mission_server COMMAND ...``: the command line.

Commands: ``plan`` (plan one scenario, write the plan file and the plot), ``bench`` (the
benchmark over the shared scenarios) and, when their modules are present, commands found in
:data:`LAZY_COMMANDS` (``serve``: the MAVLink mission server), imported only when chosen.

Exit codes of ``plan``: 0 a verified plan was found; 1 internal error (a plan failed its
independent verification, or the solver crashed); 2 bad input (scenario file, arguments,
specification; a message on stderr, no traceback); 3 proven infeasible; 4 no plan within
the time limit.

Bad input files end every command with exit 2 and ``error: FILE: KEY: what is wrong (line N)``
on stderr, never a traceback. A ``--config`` file is checked before the command starts
(:func:`check_config_file`): read with the limits of
:func:`mission_server.planning.scenario.read_yaml` (size, UTF-8, YAML syntax, nesting, aliases,
duplicate keys), then, for ``serve``, its ``server``, ``mission_manager`` and ``mission_spec``
sections through the validators of those modules, so that a bad setting is reported with the
file, the key and its line before any link opens. Top-level keys that no section uses are
warned about (not refused: other sections may be added).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import json
import math
import os
import re
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_BAD_INPUT = 2
EXIT_INFEASIBLE = 3
EXIT_NO_PLAN = 4

DEFAULT_SCENARIO = "ws1-quadrotor-phi1"
BACKEND_NAMES = ("scip", "highs", "cpsat")
ENCODING_NAMES = ("default", "paper")


class InputError(ValueError):
    """Bad input found by the command line itself (exit 2)."""


# --------------------------------------------------------------------------- config files

#: Sections of a ``serve`` configuration file besides the server's own keys (which may also
#: stand at the top level, see :class:`mission_server.mavlink.server.ServerConfig`).
CONFIG_SECTIONS = ("server", "mission_manager", "mission_spec", "traffic")


def _line_of(key: str, lines: dict[str, int]) -> int | None:
    """The line of ``key`` or of its nearest parent (``a.b[2].c`` -> ``a.b[2]`` -> ``a.b`` -> ``a``)."""
    while key:
        if key in lines:
            return lines[key]
        key = re.sub(r"(\[\d+\]|\.[^.\[]*|^[^.\[]*)$", "", key)
    return None


def _located(path: str, section: str, fields: Sequence[str], message: str, lines: dict[str, int]) -> str:
    """``path: key: message (line N)`` from a validator's message, which may or may not start
    with the path and the section (``mission_manager: ...``, ``mission_spec.moving_obstacles[0]:
    ...``), and may start with the field name (``gap must be ...``, ``setting dt must ...``)."""
    text = message[len(path) + 2:] if message.startswith(f"{path}: ") else message
    key = section
    if section and text.startswith(f"{section}: "):
        text = text[len(section) + 2:]
    elif section and text.startswith(f"{section}.") and ": " in text:
        key, text = text.split(": ", 1)
    m = re.match(r"(?:setting )?([A-Za-z_][A-Za-z0-9_]*)\b", text)
    if key == section and m and m.group(1) in fields:
        key = f"{section}.{m.group(1)}" if section else m.group(1)
    line = _line_of(key, lines)
    return f"{path}: {key or '<document>'}: {text}{f' (line {line})' if line else ''}"


def check_config_file(command: str | None, path: str, args: argparse.Namespace | None = None) -> None:
    """Check a ``--config`` file before ``command`` runs; raises InputError or ScenarioError
    (exit 2) naming the file, the key and the line. Prints a warning for unused top-level keys
    of a ``serve`` configuration. ``args``: the command's options that override settings of the
    file (``serve --ordered / --time-limit / --resurvey``, ``--no-manager``)."""
    from mission_server.planning.scenario import read_yaml

    data, lines = read_yaml(path, "configuration")
    if data is None:
        return
    if not isinstance(data, dict):
        raise InputError(f"{path}: <document>: a configuration must be a mapping of sections "
                         f"({', '.join(CONFIG_SECTIONS)}), got {type(data).__name__}")
    bad = [k for k in data if not isinstance(k, str)]
    if bad:
        raise InputError(f"{path}: {bad[0]!r}: keys must be names (YAML reads unquoted yes/no/null/numbers as "
                         "values; quote the key)")
    for key, value in _walk(data):
        if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 2 ** 63:
            line = _line_of(key, lines)
            raise InputError(f"{path}: {key}: an integer of {value.bit_length()} bits is too large (no setting "
                             f"needs more than 64){f' (line {line})' if line else ''}")
    for name in ("mission_spec", "mission_manager", "server"):
        if name in data and data[name] is not None and not isinstance(data[name], dict):
            line = lines.get(name)
            raise InputError(f"{path}: {name}: must be a mapping of settings, got {type(data[name]).__name__}"
                             f"{f' (line {line})' if line else ''}")
    if command == "plan-mission":
        _check_mission_spec_section(path, data, lines)
    elif command == "serve":
        _check_serve_sections(path, data, lines, args)


def _walk(data: object, prefix: str = ""):
    """(dotted key, value) of every value of a parsed YAML document (iterative)."""
    stack = [(prefix, data)]
    while stack:
        key, value = stack.pop()
        yield key, value
        if isinstance(value, dict):
            stack.extend((f"{key}.{k}" if key else str(k), v) for k, v in value.items())
        elif isinstance(value, list):
            stack.extend((f"{key}[{i}]", v) for i, v in enumerate(value))


def _check_mission_spec_section(path: str, data: dict, lines: dict[str, int]) -> None:
    import dataclasses

    try:
        from mission_server.missions.translation import MissionSpecError, MissionSpecSettings, parse_mission_config
    except ImportError:  # pragma: no cover - the command itself will say
        return
    fields = [f.name for f in dataclasses.fields(MissionSpecSettings)] + ["moving_obstacles"]
    try:
        parse_mission_config(data, path)
    except MissionSpecError as e:
        raise InputError(_located(path, "mission_spec", fields, str(e), lines)) from None


def _check_serve_sections(path: str, data: dict, lines: dict[str, int], args: argparse.Namespace | None) -> None:
    import dataclasses

    try:
        from mission_server.flight.manager import ManagerSettings, ManagerSettingsError
        from mission_server.mavlink.server import ConfigError, ServerConfig
    except ImportError:  # pragma: no cover - the command itself will say
        return
    server_fields = [f.name for f in dataclasses.fields(ServerConfig)]
    unused = [k for k in data if k not in CONFIG_SECTIONS and k not in server_fields]
    if unused:
        eprint(f"warning: {path}: top-level key(s) {', '.join(map(str, unused))} not used by serve "
               f"(sections: {', '.join(CONFIG_SECTIONS)}; server keys may also stand at the top level)")
    section = "server" if "server" in data else ""
    try:
        ServerConfig.from_mapping(data, path)
    except ConfigError as e:
        raise InputError(_located(path, section, server_fields, str(e), lines)) from None
    if getattr(args, "no_manager", False):  # relay and protocol only: the other sections are not read
        return
    _check_mission_spec_section(path, data, lines)
    from mission_server.flight.traffic import TrafficSettings

    manager_fields = [f.name for f in dataclasses.fields(ManagerSettings) if f.name != "traffic"]
    overrides = {k: getattr(args, k) for k in ("time_limit", "resurvey") if getattr(args, k, None) is not None}
    if getattr(args, "ordered", False):
        overrides["ordered"] = True
    try:
        ManagerSettings.from_config(data, path, **overrides)
    except ManagerSettingsError as e:
        if str(e).startswith(f"{path}: traffic"):
            raise InputError(_located(path, "traffic", [f.name for f in dataclasses.fields(TrafficSettings)],
                                      str(e), lines)) from None
        raise InputError(_located(path, "mission_manager", manager_fields, str(e), lines)) from None


@dataclass(frozen=True)
class LazyCommand:
    """A sub-command whose module is imported only when it is chosen.

    ``module`` must define ``add_arguments(parser)`` and ``run(args) -> int`` under the
    given names. Commands whose module does not exist are left out.
    """

    name: str
    help: str
    module: str
    add_arguments: str
    run: str


#: More commands (simulate, demo, plan-mission, ...) are added here.
LAZY_COMMANDS: tuple[LazyCommand, ...] = (
    LazyCommand("serve", "run the MAVLink mission server (relay, mission protocol, mission manager)",
                "mission_server.flight.manager", "add_serve_arguments", "run_serve"),
    LazyCommand("demo", "fly the workspace 1 mission: stub vehicle, server, MAVSDK ground station",
                "mission_server.commands.demo", "add_demo_arguments", "run_demo"),
    LazyCommand("simulate", "fly a scenario in closed loop (receding horizon, tracking, plant)",
                "mission_server.simulation.closed_loop", "add_simulate_arguments", "run_simulate"),
    LazyCommand("plan-mission", "plan a mission file (.plan / QGC WPL) without flying it",
                "mission_server.commands.plan_mission", "add_plan_mission_arguments", "run_plan_mission"),
)


#: Lines that OR-Tools' gSCIP (9.15) prints on the C stderr whenever callbacks are registered;
#: harmless (the solve and its callbacks work), but alarming. Filtered out by
#: :func:`filtered_native_stderr`.
NATIVE_NOISE: tuple[bytes, ...] = (
    b"SCIPcatchEvent does not support variable or row change events",
    b"[gscip_event_handler.cc:124] ERROR: Error <-9> in function call",
)


@contextlib.contextmanager
def filtered_native_stderr(patterns: Sequence[bytes] = NATIVE_NOISE):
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


def eprint(*parts: object) -> None:
    print(*parts, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- parser


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _gap(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 <= v < 1:
        raise argparse.ArgumentTypeError(f"expected a relative gap in [0, 1), e.g. 0.01, got {text!r}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive whole number, got {text!r}")
    return v


def _name_list(allowed: Sequence[str]) -> Callable[[str], list[str]]:
    def parse(text: str) -> list[str]:
        names = [t.strip().lower() for t in text.split(",") if t.strip()]
        bad = [n for n in names if n not in allowed]
        if bad or not names:
            raise argparse.ArgumentTypeError(
                f"expected a comma-separated list of {', '.join(allowed)}, got {text!r}")
        return list(dict.fromkeys(names))
    return parse


def add_plan_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO,
                   help=f"scenario file, or the name of a shipped scenario (default {DEFAULT_SCENARIO})")
    p.add_argument("--backend", default="scip", choices=BACKEND_NAMES, help="MILP solver (default scip)")
    p.add_argument("--encoding", default="default", choices=ENCODING_NAMES,
                   help="MILP encoding: default (polarity) or paper (the seed paper's reference)")
    p.add_argument("--task-bound", default=None, choices=("off", "cut", "prove"),
                   help="task-structure lower bound (encoders.bounds.search): prove (the default encoding's "
                        "default: bound, restricted MILP, then the MILP with the cut), cut, or off")
    p.add_argument("--time-limit", type=_positive_float, default=300.0, metavar="S",
                   help="solver time limit in seconds, per solve (default 300)")
    p.add_argument("--gap", type=_gap, default=0.01, metavar="G",
                   help="relative optimality gap at which to stop (default 0.01)")
    p.add_argument("--threads", type=_positive_int, default=2, metavar="K",
                   help="solver threads where supported (default 2)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--horizon", type=_positive_int, default=None, metavar="N",
                       help="number of steps N (default: the scenario's)")
    group.add_argument("--find-horizon", action="store_true",
                       help="search the smallest horizon with a plan (doubling, then bisection), "
                            "then plan with it")
    p.add_argument("--out", metavar="plan.json", default=None, help="write the plan file here")
    p.add_argument("--plot", metavar="plan.png", default=None, help="write the plot here")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def add_bench_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", metavar="FILE", default=None, help="write all figures as JSON here")
    p.add_argument("--scenarios", nargs="+", metavar="NAME", default=None,
                   help="scenario names or files (default: every shipped scenario)")
    p.add_argument("--backends", type=_name_list(BACKEND_NAMES), default=list(BACKEND_NAMES),
                   metavar="LIST", help="comma-separated backends (default scip,highs,cpsat)")
    p.add_argument("--encodings", type=_name_list(ENCODING_NAMES), default=["default"],
                   metavar="LIST", help="comma-separated encodings (default: default; "
                                        "default,paper adds the comparison)")
    p.add_argument("--time-limit", type=_positive_float, default=300.0, metavar="S",
                   help="time limit per solve, seconds (default 300)")
    p.add_argument("--gap", type=_gap, default=0.01, metavar="G",
                   help="relative gap counted as the proven optimum (default 0.01)")
    p.add_argument("--threads", type=_positive_int, default=2, metavar="K",
                   help="solver threads where supported (default 2)")
    p.add_argument("--quiet", action="store_true", help="no per-run lines on stderr")
    p.add_argument("--options", nargs="+", metavar="K=V[,K=V]", default=[""],
                   help="encoder option variants, one run each; '' is each encoding's default "
                        "(e.g. --options '' task_bound=off task_bound=cut)")
    p.add_argument("--receding", action="store_true",
                   help="run the receding-horizon section instead: closed-loop simulate per scenario "
                        "(quadrotor, double integrator), window 10/20/30, linear and nonlinear plant")


def _chosen_command(argv: Sequence[str]) -> str | None:
    for tok in argv:
        if not tok.startswith("-"):
            return tok
    return None


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """The parser; a lazy command's own options are added only when ``argv`` chooses it."""
    parser = argparse.ArgumentParser(
        prog="python -m mission_server",
        description="Plan Metric Temporal Logic missions as MILPs (OR-Tools) and serve them over MAVLink.",
        epilog="exit codes: 0 plan found (verified), 1 internal error, 2 bad input, "
               "3 proven infeasible, 4 no plan within the time limit",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    p = sub.add_parser("plan", help="plan one scenario: summary, plan file, plot",
                       description="Plan one scenario over its full horizon and check the plan "
                                   "independently.")
    add_plan_arguments(p)
    p.set_defaults(run=run_plan)
    b = sub.add_parser("bench", help="benchmark the shipped scenarios on the backends",
                       description="Benchmark: model sizes, build time, time to the first verified "
                                   "plan and to the proven optimum, beside the seed paper's times.")
    add_bench_arguments(b)
    b.set_defaults(run=run_bench)
    chosen = _chosen_command(argv)
    for cmd in LAZY_COMMANDS:
        try:
            present = importlib.util.find_spec(cmd.module) is not None
        except ModuleNotFoundError:
            present = False
        if not present:
            continue
        sp = sub.add_parser(cmd.name, help=cmd.help)
        if chosen == cmd.name:
            module = importlib.import_module(cmd.module)
            getattr(module, cmd.add_arguments)(sp)
            sp.set_defaults(run=getattr(module, cmd.run))
    return parser


# --------------------------------------------------------------------------- progress


class ProgressPrinter:
    """Solver progress on stderr: a line when the incumbent or the bound changed, at most one
    per second, else a reminder every 10 s (HiGHS sends no reports: elapsed time only)."""

    QUIET_PERIOD = 10.0

    def __init__(self, backend: str, enabled: bool = True, stream=None, reports: bool = True) -> None:
        self.backend = backend
        self.enabled = enabled
        self.reports = reports
        self.stream = stream or sys.stderr
        self._latest = None
        self._printed: tuple | None = None
        self._start = time.monotonic()
        self._last_line = self._start
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._start = self._last_line = time.monotonic()
        if self.enabled:
            self._thread = threading.Thread(target=self._run, name="progress", daemon=True)
            self._thread.start()

    def update(self, p) -> None:
        with self._lock:
            self._latest = p

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while not self._stop.wait(1.0):
            self._emit()

    def _emit(self) -> None:
        with self._lock:
            p = self._latest
        now = time.monotonic()
        key = None if p is None else (_fmt_num(p.incumbent), _fmt_num(p.bound))
        if p is not None and key != self._printed:
            self._printed = key
            line = (f"{p.elapsed:7.1f} s  incumbent {_fmt_num(p.incumbent):>10}  "
                    f"bound {_fmt_num(p.bound):>10}  gap {_fmt_pct(p.gap)}")
        elif now - self._last_line >= self.QUIET_PERIOD:
            if not self.reports:
                what = f"{self.backend} sends no progress reports"
            elif p is None:
                what = "no incumbent or bound yet"
            else:
                what = f"incumbent {_fmt_num(p.incumbent)}, bound {_fmt_num(p.bound)}, no change"
            line = f"{now - self._start:7.1f} s  solving ({what})"
        else:
            return
        self._last_line = now
        try:
            print(f"[{self.backend}] {line}", file=self.stream, flush=True)
        except (OSError, ValueError):
            pass


def _fmt_num(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    return f"{x:.6g}"


def _fmt_pct(g: float | None) -> str:
    return "-" if g is None else f"{100 * g:.2f}%"


def _fmt_s(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f} s"


# --------------------------------------------------------------------------- plan


def _load(name_or_path: str):
    from mission_server.planning.scenario import load_scenario, resolve_scenario

    return load_scenario(resolve_scenario(name_or_path))


def _write_json(path: str, data: dict) -> Path:
    out = Path(path)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{path}: cannot write: {exc.strerror or exc}") from None
    return out


def write_plot(scenario, result, path: str) -> Path:
    """The plot of a plan (obstacles: the regions the spec always avoids; car: headings)."""
    from mission_server.planning.plotting import plot_plan

    headings = None
    if scenario.vehicle.name == "car":
        headings = result.states[:, scenario.vehicle.state_index("theta")]
    title = (f"{scenario.name}: {result.status}, J = {_fmt_num(result.objective)}"
             f"{'' if result.verified else ' (FAILED verification)'}")
    try:
        return plot_plan(scenario.with_horizon(result.horizon), result.positions, result.times, path,
                         title=title, headings=headings, obstacles=result.obstacles or None)
    except OSError as exc:
        raise InputError(f"{path}: cannot write the plot: {exc.strerror or exc}") from None


def run_plan(args: argparse.Namespace) -> int:
    from mission_server.planning.planner import PlanSettings, plan_scenario, search_horizon

    scenario = _load(args.scenario)
    settings = PlanSettings(backend=args.backend, encoding=args.encoding, time_limit=args.time_limit,
                            gap=args.gap, threads=args.threads, horizon=args.horizon, quiet=args.quiet,
                            task_bound=getattr(args, "task_bound", None))
    lines: list[tuple[str, str]] = []
    model = scenario.vehicle
    lines.append(("scenario", f"{scenario.name}  ({scenario.source})"))
    lines.append(("", f"{model.name} ({model.n_states} states, {model.n_inputs} inputs), "
                      f"dt = {scenario.dt:g} s, spec: {scenario.spec_text}"))
    hint = None
    if args.find_horizon:
        if not args.quiet:
            eprint(f"searching the smallest horizon ({settings.backend}, feasibility solves of at most "
                   f"{settings.time_limit:g} s each) ...")
        t0 = time.perf_counter()
        search = search_horizon(scenario, settings,
                                report=None if args.quiet else (lambda p: eprint(f"  probe {p}")))
        took = time.perf_counter() - t0
        marks = {"feasible": "yes", "infeasible": "no"}
        probes = " ".join(f"{p.horizon}:{marks.get(p.outcome, '?')}" for p in search.probes)
        if search.horizon is None:
            lines.append(("horizon", f"no plan found for any N up to {search.max_horizon} "
                                     f"(probes {probes}: yes = plan, no = proven infeasible, "
                                     f"? = unknown; {took:.1f} s)"))
            if args.out or args.plot:
                lines.append(("files", "none written: no horizon with a plan"))
            _print_summary(lines)
            if search.unknown:
                eprint(f"no plan found: the probes at N = {', '.join(map(str, search.unknown))} "
                       f"reached the time limit ({settings.time_limit:g} s) without a plan or a proof")
                return EXIT_NO_PLAN
            eprint(f"no plan: every horizon up to {search.max_horizon} is infeasible")
            return EXIT_INFEASIBLE
        below = [n for n in search.unknown if n < search.horizon]
        claim = ("the smallest" if search.proven
                 else f"smallest found, not proven: no answer at N = {', '.join(map(str, below))}")
        lines.append(("horizon", f"N = {search.horizon} ({search.horizon * scenario.dt:g} s), {claim}; "
                                 f"lower bound {search.lower_bound}, probes {probes} "
                                 f"(yes = plan, no = proven infeasible, ? = unknown); search {took:.1f} s"))
        settings.horizon = search.horizon
        hint = search.plan.x if search.plan is not None else None

    from encoders.solvers.backends import get_backend

    printer = ProgressPrinter(settings.backend, enabled=not args.quiet,
                              reports=get_backend(settings.backend).supports_callbacks)

    def on_built(enc) -> None:
        s = enc.model.summary()
        if not args.quiet:
            eprint(f"MILP ({settings.encoding} encoding, N = {enc.problem.horizon}): {s['binaries']} binaries, "
                   f"{s['continuous']} continuous, {s['constraints']} constraints, built in "
                   f"{enc.build_time:.2f} s; solving with {settings.backend} "
                   f"(time limit {settings.time_limit:g} s, gap {settings.gap:g}) ...")
        printer.start()

    from encoders.solvers.backends import BackendError

    try:
        result = plan_scenario(scenario, settings, progress=printer.update, on_built=on_built, hint=hint)
    except BackendError as exc:  # the solver refused the model or crashed: no plan, exit 1
        lines.append(("status", f"solver error ({settings.backend})"))
        _print_summary(lines)
        eprint(f"error: {exc}")
        return EXIT_INTERNAL
    finally:
        printer.stop()

    N = result.horizon
    m = result.model
    if not args.find_horizon:
        lines.append(("horizon", f"N = {N} steps ({N * scenario.dt:g} s)"))
    lines.append(("MILP", f"{m['binaries']} binaries, {m['continuous']} continuous, {m['constraints']} "
                          f"constraints ({result.encoding} encoding, built in {result.build_time:.2f} s)"))
    status = result.status
    if result.has_plan:
        how = "optimal (gap within the tolerance)" if status == "optimal" else "feasible (time limit reached)"
        lines.append(("status", f"{how}, {result.backend}, solve {result.solve_time:.2f} s, "
                                f"first plan after {_fmt_s(result.time_to_first)}"))
        lines.append(("objective", f"{_fmt_num(result.objective)}  (bound {_fmt_num(result.bound)}, "
                                   f"gap {_fmt_pct(result.gap)})"))
        lines.append(("verified", result.verification.summary()))
    elif status == "infeasible":
        lines.append(("status", f"infeasible: proven by {result.backend} in {result.solve_time:.2f} s"))
        for r in result.infeasible_reasons:
            lines.append(("reason", r))
    else:
        lines.append(("status", f"no plan within the time limit of {settings.time_limit:g} s "
                                f"({result.backend}, status {status})"))
    if args.out:
        path = _write_json(args.out, result.to_json())
        lines.append(("plan file", str(path)))
    if args.plot:
        if result.has_plan:
            lines.append(("plot", str(write_plot(scenario, result, args.plot))))
        else:
            lines.append(("plot", "not written: no plan"))
    _print_summary(lines)

    if result.has_plan and not result.verified:
        eprint("internal error: plan failed verification: " + "; ".join(result.verification.problems))
        eprint("this is a bug; the plan was written with verified = false")
        return EXIT_INTERNAL
    if result.has_plan:
        return EXIT_OK
    if status == "infeasible":
        eprint("no plan: the problem is infeasible" +
               (": " + "; ".join(result.infeasible_reasons) if result.infeasible_reasons else ""))
        return EXIT_INFEASIBLE
    eprint(f"no plan within the time limit ({settings.time_limit:g} s)")
    return EXIT_NO_PLAN


def _print_summary(lines: list[tuple[str, str]]) -> None:
    width = max(len(k) for k, _ in lines) + 2
    for k, v in lines:
        print(f"{k:<{width}}{v}")
    sys.stdout.flush()


# --------------------------------------------------------------------------- bench


def run_bench(args: argparse.Namespace) -> int:
    from mission_server.simulation.bench import BenchSettings, run_benchmark

    settings = BenchSettings(
        scenarios=args.scenarios,
        backends=args.backends,
        encodings=args.encodings,
        time_limit=args.time_limit,
        gap=args.gap,
        threads=args.threads,
        quiet=args.quiet,
        receding=args.receding,
        options=list(args.options),
    )
    return run_benchmark(settings, json_path=args.json)


# --------------------------------------------------------------------------- main


#: (module, name) of the exception types that mean bad input (exit 2, message, no traceback).
INPUT_ERRORS: tuple[tuple[str, str], ...] = (
    ("mission_server.planning.scenario", "ScenarioError"),
    ("encoders.encoding.problem", "EncodingError"),
    ("encoders.mtl", "MTLError"),
    ("mission_server.planning.planner", "PlanSettingsError"),
    ("mission_server.simulation.bench", "BenchError"),
    ("mission_server.missions.files", "MissionFileError"),
    ("mission_server.missions.translation", "MissionSpecError"),
    ("mission_server.mavlink.server", "ConfigError"),
    ("mission_server.flight.manager", "ManagerSettingsError"),
)


def _input_errors() -> tuple[type[BaseException], ...]:
    """The bad-input exception types of :data:`INPUT_ERRORS` whose module imports (a module
    that is missing or broken must not turn an error message into another traceback)."""
    found: list[type[BaseException]] = [InputError]
    for module, name in INPUT_ERRORS:
        try:
            found.append(getattr(importlib.import_module(module), name))
        except Exception:  # noqa: BLE001 - see the docstring
            continue
    return tuple(found)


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
    try:
        if getattr(args, "config", None):
            check_config_file(args.command, args.config, args)
        # plan and bench run solvers in this process or its children: drop gSCIP's noise
        noisy = args.command in ("plan", "bench", "simulate")
        with filtered_native_stderr() if noisy else contextlib.nullcontext():
            return int(args.run(args) or 0)
    except KeyboardInterrupt:
        eprint("interrupted")
        return 130
    except _input_errors() as exc:
        eprint(f"error: {exc}")
        return EXIT_BAD_INPUT
    except Exception as exc:  # noqa: BLE001 - a bug: say so, with the traceback
        from encoders.solvers.backends import BackendError

        if isinstance(exc, BackendError):
            eprint(f"internal error: {exc}")
        else:
            traceback.print_exc()
            eprint(f"internal error: {type(exc).__name__}: {exc}")
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
