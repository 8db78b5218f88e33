"""Planning problem -> MILP, and MILP solution -> trajectory (cvxpy-style apply / invert).

``encode(problem, options)`` builds the shared part (dynamics, cost, workspace, loop; see
:mod:`encoders.encoding.context`), the inter-sample safety rows (:mod:`encoders.encoding.safety`) and the
temporal part, either the default polarity encoding (:mod:`encoders.encoding.polarity`) or the seed
paper's reference encoding (:mod:`encoders.encoding.paper`). ``Encoding.decode(x)`` inverts: it reads
the states and inputs of the planned samples back out of a solution vector (for the exact
unicycle, its arc lattice's inputs integrated exactly: :mod:`encoders.encoding.arc_lattice`,
whose arc rows replace the straight segments' rows). The option
``options.task_bound`` is not acted on here: the bounds layer computes the task-structure bound
and adds it as a cut (:func:`encoders.bounds.decomposition.encode_with_task_bound`, which fills
``Encoding.task_bound`` and ``Encoding.notes``), or proves the optimum with it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from encoders.encoding.arc_lattice import ArcLattice, add_arc_clearance
from encoders.encoding.context import ModelContext
from encoders.encoding.paper import PaperEncoder
from encoders.encoding.polarity import PolarityEncoder
from encoders.encoding.problem import EncoderOptions, EncodingError, PlanningProblem
from encoders.encoding.safety import add_intersample_constraints, always_avoided
from encoders.encoding.static_truth import StaticTruth, literal_truth
from encoders.milp.model import MilpModel
from encoders.mtl.nnf import to_nnf
from encoders.mtl.syntax import atoms


@dataclass
class Trajectory:
    """States x(s) and inputs u(s) of samples s = start..end (inputs one fewer)."""

    start: int
    dt: float
    states: np.ndarray  # (W+1, n)
    inputs: np.ndarray  # (W, m)
    position_index: tuple[int, int]

    @property
    def times(self) -> np.ndarray:
        return (self.start + np.arange(self.states.shape[0])) * self.dt

    @property
    def positions(self) -> np.ndarray:
        ix, iy = self.position_index
        return self.states[:, [ix, iy]]


@dataclass
class Encoding:
    problem: PlanningProblem
    options: EncoderOptions
    model: MilpModel
    states: np.ndarray  # variable indices (W+1, n)
    inputs: np.ndarray  # variable indices (W, m)
    build_time: float
    infeasible_reasons: list[str] = field(default_factory=list)
    avoided: dict[str, tuple[int, int]] = field(default_factory=dict)
    task_bound: object | None = None  # encoders.bounds.search.TaskBound, set by the bounds layer
    notes: list[str] = field(default_factory=list)
    lattice: ArcLattice | None = None  # the exact unicycle's arc lattice (its own decoding)
    model_bound: float | None = None  # with a lattice: a lower bound valid for the exact model, when known

    @property
    def bound_is_subset(self) -> bool:
        """True when the MILP searches only a subset of the model's motions (the unicycle's
        lattice): its bound is then valid for that subset only, not for the model."""
        return self.lattice is not None

    def decode(self, x: np.ndarray) -> Trajectory:
        if self.lattice is not None:  # the lattice's inputs, integrated exactly
            states, inputs, _ = self.lattice.decode(x)
            return Trajectory(start=self.problem.start, dt=self.problem.dt, states=states, inputs=inputs,
                              position_index=self.problem.vehicle.position_index)
        return Trajectory(
            start=self.problem.start,
            dt=self.problem.dt,
            states=np.asarray(x)[self.states],
            inputs=np.asarray(x)[self.inputs],
            position_index=self.problem.vehicle.position_index,
        )

    def hint_from(self, trajectory_states: np.ndarray, trajectory_inputs: np.ndarray) -> np.ndarray:
        """A partial solution hint: states and inputs given, everything else free (NaN); with an
        arc lattice also its edges, speeds and copies when every step of the trajectory is one
        of its edges (a plan about which a tube of headings was built, for instance)."""
        hint = np.full(self.model.num_variables, np.nan)
        if (self.lattice is not None and len(trajectory_states) >= self.lattice.steps + 1
                and len(trajectory_inputs) >= self.lattice.steps):
            W = self.lattice.steps
            if self.lattice.hint(hint, np.asarray(trajectory_states)[: W + 1], np.asarray(trajectory_inputs)[:W]):
                return hint
        w = min(len(trajectory_states), self.states.shape[0])
        hint[self.states[:w].ravel()] = np.asarray(trajectory_states)[:w].ravel()
        wu = min(len(trajectory_inputs), self.inputs.shape[0])
        hint[self.inputs[:wu].ravel()] = np.asarray(trajectory_inputs)[:wu].ravel()
        return hint


def encode(problem: PlanningProblem, options: EncoderOptions | None = None) -> Encoding:
    """Build the MILP of ``problem``; see the module docstring."""
    options = options or EncoderOptions()
    t0 = time.perf_counter()
    missing = atoms(problem.spec) - set(problem.regions)
    if missing:
        raise EncodingError(f"the specification names unknown regions: {', '.join(sorted(missing))}")
    ctx = ModelContext(problem, options, name=options.encoding)
    spec = to_nnf(problem.spec)
    avoided = always_avoided(spec, problem.dt, problem.horizon) if options.intersample else {}
    clearance = add_arc_clearance if ctx.lattice is not None else add_intersample_constraints
    covered = clearance(ctx, avoided) if avoided else {}
    if options.encoding == "paper":
        PaperEncoder(ctx).encode(problem.spec)
    else:
        static = static_truth(ctx, spec)
        if not static.possible(spec)[0]:
            ctx.infeasible_reasons.append(
                "the specification cannot hold: some task is out of reach within the horizon "
                "from the initial state (checked on the reachable boxes)"
            )
        PolarityEncoder(ctx, static, skip_literals=covered).encode(spec)
    return Encoding(
        problem=problem,
        options=options,
        model=ctx.model,
        states=ctx.X,
        inputs=ctx.U,
        build_time=time.perf_counter() - t0,
        infeasible_reasons=ctx.infeasible_reasons,
        avoided=avoided,
        lattice=ctx.lattice,
    )


def static_truth(ctx: ModelContext, spec) -> StaticTruth:
    """Possible / certain truth of the spec's literals, from history and reachable boxes."""
    p = ctx.problem
    ix, iy = p.vehicle.position_index
    first = np.asarray(p.initial_state, dtype=float)[[ix, iy]]
    boxes = (ctx.pos_lo, ctx.pos_hi)
    possible, certain = literal_truth(
        p.regions,
        set(atoms(spec)),
        p.horizon,
        p.dt,
        p.start,
        p.end,
        p.history,
        boxes[0],
        boxes[1],
        first,
        clearance=ctx.options.clearance,
        tail=p.tail_positions,
        inset=ctx.options.inset,
    )
    return StaticTruth(possible, certain, p.dt, p.horizon)
