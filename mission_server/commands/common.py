"""What the commands of ``python -m mission_server`` share.

* the exit codes (:data:`EXIT_OK` ... :data:`EXIT_INTERRUPTED`) and :class:`InputError`, the
  bad input a command finds itself;
* the argument types of argparse (positive numbers, gaps, seeds, comma-separated names, a
  home position), each refusing a bad value with a message that says what was expected;
* the output helpers: the aligned summary on stdout, JSON and plot files (a file that cannot
  be written is bad input, exit 2), number formatting, the solver progress on stderr;
* :func:`run_guarded`, which turns what a command raises into its exit code: bad input
  (the lower layers' own error types, :data:`INPUT_ERRORS`) is exit 2 with one ``error:``
  line and no traceback, Ctrl-C exit 130, a solver error or a bug exit 1.

Heavy modules (the planner, the plotting) are imported inside the helpers that need them:
this module is imported by every command, ``--help`` included.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_BAD_INPUT = 2
EXIT_INFEASIBLE = 3
EXIT_NO_PLAN = 4
EXIT_VIOLATED = 5
EXIT_INTERRUPTED = 130

DEFAULT_SCENARIO = "ws1-quadrotor-phi1"
BACKEND_NAMES = ("scip", "highs", "cpsat")
ENCODING_NAMES = ("default", "paper")


class InputError(ValueError):
    """Bad input found by the command line itself (exit 2)."""


def eprint(*parts: object) -> None:
    """Print on stderr, flushed (progress and error lines)."""
    print(*parts, file=sys.stderr, flush=True)


def plan_exit_code(result: Any, time_limit: float, what: str = "problem", *, written: bool = False) -> int:
    """The exit code of a planning command for ``result`` (a PlanResult), with the reason on
    stderr: 0 a verified plan, 1 a plan that failed its independent verification (a bug), 3
    proven infeasible, 4 no plan within ``time_limit`` seconds."""
    if result.has_plan and not result.verified:
        eprint("internal error: plan failed verification: " + "; ".join(result.verification.problems))
        if written:
            eprint("this is a bug; the plan was written with verified = false")
        return EXIT_INTERNAL
    if result.has_plan:
        return EXIT_OK
    if result.status == "infeasible":
        eprint(f"no plan: the {what} is infeasible" +
               (": " + "; ".join(result.infeasible_reasons) if result.infeasible_reasons else ""))
        return EXIT_INFEASIBLE
    eprint(f"no plan within the time limit ({time_limit:g} s)")
    return EXIT_NO_PLAN


# --------------------------------------------------------------------------- argument types


def _checked(text: str, convert: Callable[[str], Any], ok: Callable[[Any], bool], kind: str,
             expected: str) -> Any:
    """``convert(text)`` when it parses (else "expected KIND") and passes ``ok`` (else "expected
    EXPECTED"): the shape of every numeric argument type below."""
    try:
        v = convert(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
    if not ok(v):
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
    return v


def positive_float(text: str) -> float:
    """A finite number > 0."""
    return _checked(text, float, lambda v: v > 0 and math.isfinite(v), "a number", "a positive number")


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    return _checked(text, float, lambda v: v >= 0 and math.isfinite(v), "a number", "a number >= 0")


def finite_float(text: str) -> float:
    """Any finite number."""
    return _checked(text, float, math.isfinite, "a number", "a finite number")


def gap(text: str) -> float:
    """A relative optimality gap in [0, 1)."""
    return _checked(text, float, lambda v: 0 <= v < 1, "a number", "a relative gap in [0, 1), e.g. 0.01")


def positive_int(text: str) -> int:
    """A whole number >= 1."""
    return _checked(text, int, lambda v: v >= 1, "a whole number", "a positive whole number")


def non_negative_int(text: str) -> int:
    """A whole number >= 0 (a random seed)."""
    return _checked(text, int, lambda v: v >= 0, "a whole number", "a whole number >= 0")


def name_list(allowed: Sequence[str]) -> Callable[[str], list[str]]:
    """The type of a comma-separated list of names out of ``allowed`` (lower-cased, each once)."""
    def parse(text: str) -> list[str]:
        names = [t.strip().lower() for t in text.split(",") if t.strip()]
        bad = [n for n in names if n not in allowed]
        if bad or not names:
            raise argparse.ArgumentTypeError(
                f"expected a comma-separated list of {', '.join(allowed)}, got {text!r}")
        return list(dict.fromkeys(names))
    return parse


def parse_home(text: str) -> tuple[float, float, float]:
    """``"LAT,LON,ALT"`` (or ``"LAT,LON"``, altitude 0) -> (lat, lon, alt); ValueError if bad."""
    parts = [t.strip() for t in str(text).split(",")]
    if len(parts) not in (2, 3):
        raise ValueError(f"expected LAT,LON,ALT (degrees, degrees, metres), got {text!r}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"expected numbers LAT,LON,ALT, got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"LAT,LON,ALT must be finite, got {text!r}")
    if not -90 <= vals[0] <= 90 or not -180 <= vals[1] <= 180:
        raise ValueError(f"latitude must be in [-90, 90] and longitude in [-180, 180], got {text!r}")
    if len(vals) == 2:
        vals.append(0.0)
    return (vals[0], vals[1], vals[2])


def home_position(text: str) -> tuple[float, float, float]:
    """The argparse type of :func:`parse_home`."""
    try:
        return parse_home(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


# --------------------------------------------------------------------------- input and output


def load_scenario(name_or_path: str) -> Any:
    """The scenario of a file, or of the name of a shipped scenario (ScenarioError: exit 2)."""
    from mission_server.planning import scenario

    return scenario.load_scenario(scenario.resolve_scenario(name_or_path))


def read_config(path: str, what: str = "config") -> Any:
    """The parsed YAML of a ``--config`` file through the guarded reader (size, UTF-8, nesting,
    aliases, duplicate keys; ScenarioError naming the file: exit 2); None for an empty file."""
    from mission_server.planning.scenario import read_yaml

    return read_yaml(path, what)[0]


def write_json(path: str, data: dict) -> Path:
    """Write ``data`` as JSON (strict: no NaN), creating the folder; InputError if it cannot."""
    out = Path(path)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{path}: cannot write: {exc.strerror or exc}") from None
    return out


def write_plot(scenario: Any, result: Any, path: str) -> Path:
    """The plot of a plan (obstacles: the regions the spec always avoids; car and unicycle: headings)."""
    from mission_server.planning.plotting import headings_of, plot_plan

    headings = headings_of(scenario.vehicle, result.states)
    title = (f"{scenario.name}: {result.status}, J = {fmt_num(result.objective)}"
             f"{'' if result.verified else ' (FAILED verification)'}")
    try:
        return plot_plan(scenario.with_horizon(result.horizon), result.positions, result.times, path,
                         title=title, headings=headings, obstacles=result.obstacles or None)
    except OSError as exc:
        raise InputError(f"{path}: cannot write the plot: {exc.strerror or exc}") from None


def print_summary(lines: Sequence[tuple[str, str]]) -> None:
    """``key  value`` lines on stdout, the values aligned one column after the longest key."""
    width = max(len(k) for k, _ in lines) + 2
    for k, v in lines:
        print(f"{k:<{width}}{v}")
    sys.stdout.flush()


def fmt_num(x: float | None) -> str:
    """Six significant digits, ``-`` for None or a non-finite number."""
    if x is None or not math.isfinite(x):
        return "-"
    return f"{x:.6g}"


def fmt_pct(g: float | None) -> str:
    """A relative gap as a percentage, ``-`` for None."""
    return "-" if g is None else f"{100 * g:.2f}%"


def fmt_s(x: float | None) -> str:
    """Seconds with two decimals, ``-`` for None."""
    return "-" if x is None else f"{x:.2f} s"


class ProgressPrinter:
    """Solver progress on stderr: a line when the incumbent or the bound changed, at most one
    per second, else a reminder every 10 s (HiGHS sends no reports: elapsed time only)."""

    QUIET_PERIOD = 10.0

    def __init__(self, backend: str, enabled: bool = True, stream: Any = None, reports: bool = True) -> None:
        self.backend = backend
        self.enabled = enabled
        self.reports = reports
        self.stream = stream or sys.stderr
        self._latest: Any = None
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

    def update(self, p: Any) -> None:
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
        key = None if p is None else (fmt_num(p.incumbent), fmt_num(p.bound))
        if p is not None and key != self._printed:
            self._printed = key
            line = (f"{p.elapsed:7.1f} s  incumbent {fmt_num(p.incumbent):>10}  "
                    f"bound {fmt_num(p.bound):>10}  gap {fmt_pct(p.gap)}")
        elif now - self._last_line >= self.QUIET_PERIOD:
            if not self.reports:
                what = f"{self.backend} sends no progress reports"
            elif p is None:
                what = "no incumbent or bound yet"
            else:
                what = f"incumbent {fmt_num(p.incumbent)}, bound {fmt_num(p.bound)}, no change"
            line = f"{now - self._start:7.1f} s  solving ({what})"
        else:
            return
        self._last_line = now
        try:
            print(f"[{self.backend}] {line}", file=self.stream, flush=True)
        except (OSError, ValueError):
            pass


# --------------------------------------------------------------------------- errors to exit codes


#: (module, name) of the exception types that mean bad input (exit 2, message, no traceback).
INPUT_ERRORS: tuple[tuple[str, str], ...] = (
    ("mission_server.planning.scenario", "ScenarioError"),
    ("encoders.encoding.problem", "EncodingError"),
    ("encoders.mtl", "MTLError"),
    ("mission_server.planning.planner", "PlanSettingsError"),
    ("mission_server.simulation.bench", "BenchError"),
    ("mission_server.missions.mission_file", "MissionFileError"),
    ("mission_server.missions.spec_settings", "MissionSpecError"),
    ("mission_server.mavlink.server", "ConfigError"),
    ("mission_server.flight.settings", "ManagerSettingsError"),
)


def input_errors() -> tuple[type[BaseException], ...]:
    """The bad-input exception types of :data:`INPUT_ERRORS` whose module imports (a module
    that is missing or broken must not turn an error message into another traceback)."""
    found: list[type[BaseException]] = [InputError]
    for module, name in INPUT_ERRORS:
        try:
            found.append(getattr(importlib.import_module(module), name))
        except Exception:  # see the docstring
            continue
    return tuple(found)


def run_guarded(command: Callable[[], int]) -> int:
    """Run ``command`` and return its exit code; what it raises becomes one: Ctrl-C 130, bad
    input (:func:`input_errors`) 2 with ``error: ...`` on stderr, a solver error 1 with
    ``internal error: ...``, anything else 1 with the traceback (a bug)."""
    try:
        return int(command() or 0)
    except KeyboardInterrupt:
        eprint("interrupted")
        return EXIT_INTERRUPTED
    except input_errors() as exc:
        eprint(f"error: {exc}")
        return EXIT_BAD_INPUT
    except Exception as exc:  # a bug: say so, with the traceback
        from encoders.solvers.backends import BackendError

        if isinstance(exc, BackendError):
            eprint(f"internal error: {exc}")
        else:
            traceback.print_exc()
            eprint(f"internal error: {type(exc).__name__}: {exc}")
        return EXIT_INTERNAL
