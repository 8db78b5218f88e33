"""Solver backends behind one small interface: SCIP, HiGHS and CP-SAT through OR-Tools MathOpt.

A backend takes a :class:`~encoders.milp.model.MilpModel` (sparse arrays) and returns a
:class:`SolveResult`. The model is handed to MathOpt as a ``ModelProto`` filled from numpy
arrays, so building it costs a few array copies, never a Python loop per coefficient.

Capabilities are class attributes (cvxpy style): ``supports_hints``, ``supports_callbacks``,
``exact_continuous`` (False for CP-SAT, which scales continuous variables to integers; its
binaries are then fixed and the continuous part re-solved exactly as an LP, see
:class:`CpSatBackend`).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from encoders.milp.model import MilpModel

STATUSES = ("optimal", "feasible", "infeasible", "unknown")


class BackendError(RuntimeError):
    """The solver failed (crashed, rejected the model); the message says how."""


@dataclass(frozen=True)
class Progress:
    """One progress report while a solve runs."""

    elapsed: float
    incumbent: float | None
    bound: float | None

    @property
    def gap(self) -> float | None:
        return relative_gap(self.incumbent, self.bound)


@dataclass
class SolveSettings:
    """What the caller asks of a solve.

    ``relative_gap``: stop once (incumbent - bound) / |incumbent| <= relative_gap; the result
    is then reported ``optimal``. ``threads``: solver threads (ignored where unsupported).
    ``hint``: a full or partial point (NaN = no hint for that variable).
    """

    time_limit: float | None = None
    relative_gap: float = 0.01
    threads: int = 2
    hint: np.ndarray | None = None
    progress: Callable[[Progress], None] | None = None
    log: Callable[[str], None] | None = None
    stop_at_first: bool = False  # feasibility only: stop at the first incumbent
    seed: int = 0
    heuristics: str | None = None  # None (solver default), "off", "low", "medium", "high", "very_high"
    #: cutting-plane effort, same names as ``heuristics``; ignored by backends without the
    #: setting (``Backend.supports_cuts``). With a good incumbent given as the hint, "off" lets
    #: SCIP prove a small window's gap by branching several times sooner than its root cuts do
    cuts: str | None = None
    presolve: str | None = None  # presolve effort, same names as ``heuristics``
    objective_limit: float | None = None  # stop at the first solution at least this good
    #: register the solver's callbacks for the progress history and the time to the first
    #: solution (without them that time is the solve time); internal solves that read
    #: neither turn this off (OR-Tools' gSCIP event handler prints "SCIPcatchEvent does not
    #: support variable or row change events" and "Error <-9>" on stderr for some models
    #: when a callback is registered). A ``progress`` callback, or an objective limit the
    #: solver lacks, registers them anyway.
    callbacks: bool = True
    #: an ``ortools.util.python.pybind_solve_interrupter.PySolveInterrupter``: its ``interrupt()``
    #: (from another thread) ends the solve soon, with the best solution found so far
    interrupter: Any = None


@dataclass
class SolveResult:
    status: str
    x: np.ndarray | None
    objective: float | None
    bound: float | None
    solve_time: float
    backend: str
    message: str = ""
    time_to_first: float | None = None
    history: list[Progress] = field(default_factory=list)
    #: the first plan found (at ``time_to_first``), when the solver kept it: the task-bound
    #: decomposition's restricted plan, which may be ``x`` itself or one the full MILP improved
    first_x: np.ndarray | None = field(default=None, repr=False)

    @property
    def gap(self) -> float | None:
        return relative_gap(self.objective, self.bound)

    @property
    def has_solution(self) -> bool:
        return self.x is not None and self.status in ("optimal", "feasible")


def relative_gap(incumbent: float | None, bound: float | None) -> float | None:
    """(incumbent - bound) / |incumbent|, 0 when both are 0, None when either is unknown."""
    if incumbent is None or bound is None or not math.isfinite(incumbent) or not math.isfinite(bound):
        return None
    diff = max(incumbent - bound, 0.0)
    if diff <= 1e-9:
        return 0.0
    return diff / max(abs(incumbent), 1e-9)


# --------------------------------------------------------------------------- MathOpt glue
def _mathopt():
    from ortools.math_opt import (  # noqa: PLC0415 - heavy import, only when solving
        callback_pb2,
        model_parameters_pb2,
        model_pb2,
        parameters_pb2,
        result_pb2,
    )
    from ortools.math_opt.core.python import solver as core_solver  # noqa: PLC0415 - as above

    return callback_pb2, model_parameters_pb2, model_pb2, parameters_pb2, result_pb2, core_solver


def to_model_proto(model: MilpModel, integer: bool = True):
    """The MathOpt ``ModelProto`` of ``model`` (integrality dropped when ``integer`` is False)."""
    _, _, model_pb2, _, _, _ = _mathopt()
    proto = model_pb2.ModelProto(name=model.name)
    n = model.num_variables
    v = proto.variables
    v.ids.extend(range(n))
    v.lower_bounds.extend(model.lower_bounds.tolist())
    v.upper_bounds.extend(model.upper_bounds.tolist())
    ints = model.integrality if integer else np.zeros(n, dtype=bool)
    v.integers.extend(ints.tolist())
    c = model.objective
    nz = np.flatnonzero(c)
    proto.objective.linear_coefficients.ids.extend(nz.tolist())
    proto.objective.linear_coefficients.values.extend(c[nz].tolist())
    proto.objective.offset = model.objective_offset
    m = model.num_constraints
    lc = proto.linear_constraints
    lc.ids.extend(range(m))
    lc.lower_bounds.extend(model.row_lower.tolist())
    lc.upper_bounds.extend(model.row_upper.tolist())
    a = model.matrix.tocoo()
    # MathOpt wants entries sorted by (row, column): CSR order already is.
    order = np.lexsort((a.col, a.row))
    mat = proto.linear_constraint_matrix
    mat.row_ids.extend(a.row[order].tolist())
    mat.column_ids.extend(a.col[order].tolist())
    mat.coefficients.extend(a.data[order].tolist())
    return proto


class Backend:
    """A MILP solver. Subclasses set the class attributes and ``solver_type``."""

    name: str = ""
    supports_hints: bool = True
    supports_callbacks: bool = True
    supports_threads: bool = True
    exact_continuous: bool = True
    callback_events: tuple[str, ...] = ("MIP_SOLUTION",)
    supports_objective_limit: bool = True
    supports_cuts: bool = True  # SolveSettings.cuts is honoured
    description: str = ""

    def _solver_type(self):
        raise NotImplementedError

    def _specific_parameters(self, params, settings: SolveSettings) -> None:
        """Solver-specific parameters (overridden)."""

    def solve(self, model: MilpModel, settings: SolveSettings | None = None) -> SolveResult:
        settings = settings or SolveSettings()
        return self._solve_proto(model, to_model_proto(model), settings)

    def _solve_proto(self, model: MilpModel, proto, settings: SolveSettings) -> SolveResult:
        callback_pb2, model_parameters_pb2, _, parameters_pb2, result_pb2, core_solver = _mathopt()
        params = parameters_pb2.SolveParametersProto()
        if settings.time_limit is not None:
            secs = max(float(settings.time_limit), 0.01)
            params.time_limit.seconds = int(secs)
            params.time_limit.nanos = int((secs - int(secs)) * 1e9)
        params.relative_gap_tolerance = settings.relative_gap
        params.absolute_gap_tolerance = 1e-6
        params.random_seed = settings.seed
        if self.supports_threads:
            params.threads = max(1, int(settings.threads))
        if settings.stop_at_first:
            params.solution_limit = 1
        params.enable_output = settings.log is not None
        if settings.objective_limit is not None and self.supports_objective_limit:
            params.objective_limit = settings.objective_limit
        if settings.heuristics is not None:
            params.heuristics = getattr(parameters_pb2, "EMPHASIS_" + settings.heuristics.upper())
        if settings.cuts is not None and self.supports_cuts:
            params.cuts = getattr(parameters_pb2, "EMPHASIS_" + settings.cuts.upper())
        if settings.presolve is not None:
            params.presolve = getattr(parameters_pb2, "EMPHASIS_" + settings.presolve.upper())
        self._specific_parameters(params, settings)

        model_params = model_parameters_pb2.ModelSolveParametersProto()
        if settings.hint is not None and self.supports_hints:
            hint = np.asarray(settings.hint, dtype=float)
            ids = np.flatnonzero(np.isfinite(hint))
            h = model_params.solution_hints.add()
            h.variable_values.ids.extend(ids.tolist())
            h.variable_values.values.extend(hint[ids].tolist())

        start = time.perf_counter()
        history: list[Progress] = []
        first: list[float] = []
        lock = threading.Lock()

        def on_event(data):
            stats = data.mip_stats
            inc = stats.primal_bound if math.isfinite(stats.primal_bound) else None
            bnd = stats.dual_bound if math.isfinite(stats.dual_bound) else None
            if not (stats.primal_bound or stats.dual_bound or stats.explored_nodes or stats.simplex_iterations
                    or stats.number_of_solutions_found):
                # statistics not filled in (gSCIP's event for a solution from the hint, before its
                # search: all zeros), not an incumbent 0 with a bound 0
                inc = bnd = None
            if data.event == callback_pb2.CALLBACK_EVENT_MIP_SOLUTION and not first:
                first.append(time.perf_counter() - start)
            p = Progress(time.perf_counter() - start, inc, bnd)
            with lock:
                history.append(p)
            if settings.progress is not None:
                settings.progress(p)
            stop = (
                settings.objective_limit is not None
                and not self.supports_objective_limit
                and inc is not None
                and inc <= settings.objective_limit
            )
            return callback_pb2.CallbackResultProto(terminate=stop)

        reg = callback_pb2.CallbackRegistrationProto()
        user_cb = None
        emulated_limit = settings.objective_limit is not None and not self.supports_objective_limit
        if self.supports_callbacks and (settings.callbacks or settings.progress is not None or emulated_limit):
            reg.request_registration.extend(
                [getattr(callback_pb2, 'CALLBACK_EVENT_' + e) for e in self.callback_events]
            )
            user_cb = on_event

        def on_message(lines: list[str]) -> None:
            if settings.log is not None:
                for line in lines:
                    settings.log(line)

        try:
            res = core_solver.solve(
                proto,
                self._solver_type(),
                parameters_pb2.SolverInitializerProto(),
                params,
                model_params,
                on_message,
                reg,
                user_cb,
                settings.interrupter,
            )
        except Exception as exc:  # the C++ layer raises StatusNotOk subclasses
            raise BackendError(f"{self.name}: solver failed: {exc}") from exc
        elapsed = time.perf_counter() - start
        return self._parse(model, res, elapsed, history, first[0] if first else None)

    def _parse(self, model, res, elapsed, history, first) -> SolveResult:
        _, _, _, _, result_pb2, _ = _mathopt()
        reason = res.termination.reason
        x = None
        for sol in res.solutions:
            ps = sol.primal_solution
            if ps.feasibility_status == 2:  # SOLUTION_STATUS_FEASIBLE
                vals = np.zeros(model.num_variables)
                vals[np.asarray(ps.variable_values.ids, dtype=np.int64)] = np.asarray(
                    ps.variable_values.values
                )
                x = vals
                break
        bounds = res.termination.objective_bounds
        primal = bounds.primal_bound if x is not None else None
        dual = bounds.dual_bound if math.isfinite(bounds.dual_bound) else None
        if x is not None:
            primal = model.objective_value(x)
        if reason == result_pb2.TERMINATION_REASON_OPTIMAL:
            status = "optimal"
        elif reason in (result_pb2.TERMINATION_REASON_INFEASIBLE,):
            status = "infeasible"
        elif reason == result_pb2.TERMINATION_REASON_INFEASIBLE_OR_UNBOUNDED:
            status = "infeasible"
        elif x is not None:
            status = "feasible"
        else:
            status = "unknown"
        if status == "optimal" and x is None:
            status = "unknown"
        if first is None and x is not None:
            first = elapsed
        return SolveResult(
            status=status,
            x=x,
            objective=primal,
            bound=dual,
            solve_time=elapsed,
            backend=self.name,
            message=res.termination.detail,
            time_to_first=first,
            history=history,
        )


class ScipBackend(Backend):
    name = "scip"
    # more than one thread puts SCIP in its concurrent mode, which runs two copies of the
    # search and drops the callbacks; one thread is faster here
    supports_threads = False
    # MathOpt's gSCIP rejects objective_limit (and SCIP's limits/primal status aborts gSCIP):
    # the solution callback stops the search instead
    supports_objective_limit = False
    callback_events = ("MIP_SOLUTION", "MIP_NODE")
    description = "SCIP through OR-Tools MathOpt (gSCIP): the default"

    def _solver_type(self):
        return _mathopt()[3].SOLVER_TYPE_GSCIP


class HighsBackend(Backend):
    name = "highs"
    supports_threads = False  # HiGHS takes threads only as a global setting
    supports_callbacks = False
    supports_objective_limit = False  # MathOpt: "objective_limit not supported for HiGHS ... integer problems"
    supports_cuts = False  # MathOpt: "cuts solve parameter unsupported for HiGHS"
    description = "HiGHS through OR-Tools MathOpt"

    def _solver_type(self):
        return _mathopt()[3].SOLVER_TYPE_HIGHS


class CpSatBackend(Backend):
    """CP-SAT, OR-Tools' own solver (through MathOpt); it solves integer programs.

    *Exact path.* When every variable has a quantum (``MilpModel.quanta``: the double
    integrator and integer ``linear`` models, see :mod:`vehicles.quanta`), the model is
    rewritten by :func:`encoders.milp.integerize.integerize` as a pure integer program on the grid
    x = q X, CP-SAT solves that (``workers`` = ``settings.threads``) and the solution is mapped
    back: the reported x is a grid point, exactly feasible for the model (checked with
    ``model.violation(x) <= 1e-6``, the message says otherwise). Objective and bound are in
    the original units; optimality, the bound and infeasibility refer to the model restricted
    to the grid (the message says "on the quantum grid").

    *Approximate path.* Otherwise (a variable without a quantum: quadrotor, car) CP-SAT's own
    MIP front end scales the continuous variables to integers, so its continuous values are
    approximate: every integer variable is then fixed to CP-SAT's value and the continuous rest
    re-solved as an LP by HiGHS, so a reported plan is still exact for the true model. The
    message starts with ``approximate:``; "infeasible" from the scaled model proves nothing
    and is reported as ``unknown``. When CP-SAT rejects the scaled model (MODEL_INVALID) a
    :class:`BackendError` says to use another backend. ``settings.heuristics`` is ignored and
    ``objective_limit`` is applied by the callback (MathOpt's CP-SAT supports neither).
    """

    name = "cpsat"
    exact_continuous = False
    supports_objective_limit = False  # MathOpt's CP-SAT rejects it: the callback stops instead
    description = "CP-SAT (exact on quantised models: double integrator, integer linear; else approximate)"

    #: largest violation of the original model tolerated on the exact path
    feasibility_tolerance = 1e-6

    def _solver_type(self):
        return _mathopt()[3].SOLVER_TYPE_CP_SAT

    def solve(self, model: MilpModel, settings: SolveSettings | None = None) -> SolveResult:
        import dataclasses  # noqa: PLC0415

        from encoders.milp.integerize import IntegerizeError, integerize  # noqa: PLC0415

        settings = settings or SolveSettings()
        if settings.heuristics is not None:  # MathOpt's CP-SAT rejects the emphasis: ignored
            settings = dataclasses.replace(settings, heuristics=None)
        try:
            im = integerize(model)
        except IntegerizeError as exc:
            return self._solve_approximate(model, settings, str(exc))
        return self._solve_integer(model, im, settings)

    # ------------------------------------------------------------------ exact path
    def _solve_integer(self, model: MilpModel, im, settings: SolveSettings) -> SolveResult:
        import dataclasses  # noqa: PLC0415

        conv = im.objective_to_original
        user = settings.progress

        def progress(p: Progress) -> None:
            user(Progress(p.elapsed, conv(p.incumbent), conv(p.bound)))

        int_settings = dataclasses.replace(
            settings,
            progress=progress if user is not None else None,
            hint=None if settings.hint is None else im.to_integer(settings.hint),
            objective_limit=im.objective_to_integer(settings.objective_limit),
        )
        solver = _CpSatIntegerProgram()
        result = solver._solve_proto(im.model, to_model_proto(im.model), int_settings)
        result.backend = self.name
        result.bound = conv(result.bound)
        result.history = [Progress(p.elapsed, conv(p.incumbent), conv(p.bound)) for p in result.history]
        notes = [result.message] if result.message else []
        approx = im.approximate_rows.size
        notes.append(
            "exact: solved as an integer program on the variables' quanta"
            + (f" ({approx} inequality rows approximated from inside)" if approx else "")
        )
        if result.status in ("optimal", "infeasible"):
            notes.append(f"{result.status} on the quantum grid")
        if result.x is not None:
            x = im.invert(result.x)
            result.x = x
            result.objective = model.objective_value(x)
            viol = model.violation(x)
            if viol > self.feasibility_tolerance:
                notes.append(f"warning: the plan violates the model by {viol:.3g}")
        else:
            result.objective = None
        result.message = "; ".join(notes)
        return result

    # ------------------------------------------------------------ approximate path
    def _solve_approximate(self, model: MilpModel, settings: SolveSettings, reason: str) -> SolveResult:
        advice = "use --backend scip or highs for this model"
        try:
            result = self._solve_proto(model, to_model_proto(model), settings)
        except BackendError as exc:
            if "MODEL_INVALID" in str(exc):
                raise BackendError(
                    f"cpsat: CP-SAT rejected this model (MODEL_INVALID) after scaling its "
                    f"continuous variables to integers, which it must do because {reason}; "
                    f"{advice}"
                ) from exc
            raise
        if "MODEL_INVALID" in result.message:
            raise BackendError(f"cpsat: CP-SAT rejected this model (MODEL_INVALID): {result.message}; {advice}")
        notes = [f"approximate: {reason}; CP-SAT scaled the continuous variables itself"]
        if result.message:
            notes.append(result.message)
        ints = model.integrality
        if result.status == "infeasible" and not np.all(ints):
            result.status = "unknown"
            notes.append("CP-SAT found its scaled model infeasible, which does not prove this model infeasible; "
                         f"{advice}")
        elif result.x is not None and not np.all(ints):
            polished = polish_continuous(model, result.x)
            if polished is None:
                notes.append("LP polish of CP-SAT's assignment failed")
                result.status = "unknown"
                result.x = None
                result.objective = None
            else:
                notes.append("continuous part re-solved exactly by an LP (HiGHS) with the integers fixed")
                result.x = polished
                result.objective = model.objective_value(polished)
        result.message = "; ".join(notes)
        return result


class _CpSatIntegerProgram(CpSatBackend):
    """CP-SAT on a pure integer program from :func:`encoders.milp.integerize.integerize`."""

    def _specific_parameters(self, params, settings: SolveSettings) -> None:
        from encoders.milp.integerize import MAX_BOUND  # noqa: PLC0415

        # integer variables may be as large as integerize's cap (CP-SAT's default is 1e7)
        params.cp_sat.mip_max_bound = float(MAX_BOUND)


class GlopBackend(Backend):
    """GLOP, OR-Tools' own simplex, for LPs only (not a MILP backend: not in :data:`BACKENDS`)."""

    name = "glop"
    supports_threads = False
    supports_callbacks = False
    supports_objective_limit = False
    supports_cuts = False
    description = "GLOP through OR-Tools MathOpt (LP only)"

    def _solver_type(self):
        return _mathopt()[3].SOLVER_TYPE_GLOP


#: seconds at most for each LP of :func:`polish_continuous` (its LPs take milliseconds)
POLISH_TIME_LIMIT = 1.0


def polish_continuous(model: MilpModel, x: np.ndarray, time_limit: float = POLISH_TIME_LIMIT) -> np.ndarray | None:
    """Fix the integer variables of ``x`` and re-solve the continuous rest as an LP: HiGHS
    without presolve, then GLOP if HiGHS has no optimum within ``time_limit`` s.

    HiGHS's presolve (as OR-Tools 9.x ships it) can loop without end on such an LP: a 429-column
    window LP of a survey ran past 300 s with it, 0.01 s without it (GLOP 0.015 s)."""
    ints = model.integrality
    lb = model.lower_bounds.copy()
    ub = model.upper_bounds.copy()
    vals = np.round(x[ints])
    model.set_bounds(np.flatnonzero(ints), vals, vals)
    try:
        proto = to_model_proto(model, integer=False)
        for backend, settings in ((HighsBackend(), SolveSettings(time_limit=time_limit, presolve="off")),
                                  (GlopBackend(), SolveSettings(time_limit=time_limit))):
            res = backend._solve_proto(model, proto, settings)
            if res.x is not None and res.status == "optimal":
                break
    finally:
        model.set_bounds(np.arange(model.num_variables), lb, ub)
    if res.x is None or res.status not in ("optimal", "feasible"):
        return None
    out = res.x
    out[ints] = vals
    return out


BACKENDS: dict[str, type[Backend]] = {
    "scip": ScipBackend,
    "highs": HighsBackend,
    "cpsat": CpSatBackend,
}


def get_backend(name: str) -> Backend:
    """The backend called ``name`` (scip, highs, cpsat)."""
    try:
        return BACKENDS[name.lower()]()
    except KeyError:
        raise ValueError(
            f"unknown backend {name!r}; choose one of {', '.join(sorted(BACKENDS))}"
        ) from None


def solve_lp_relaxation(model: MilpModel) -> float | None:
    """The optimum of the LP relaxation (integrality dropped), or None when it has none."""
    res = HighsBackend()._solve_proto(model, to_model_proto(model, integer=False), SolveSettings())
    return res.objective if res.status == "optimal" else None
