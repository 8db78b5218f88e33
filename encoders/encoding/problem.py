"""What the encoder is asked to solve: a planning problem and the encoding options."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from encoders.mtl.syntax import Formula
from encoders.regions import Region
from vehicles.base import VehicleModel

ENCODINGS = ("default", "paper")
#: values of ``EncoderOptions.task_bound``
TASK_BOUND_MODES = ("off", "cut", "prove")


class EncodingError(ValueError):
    """The problem cannot be encoded as asked (the message says why)."""


@dataclass
class EncoderOptions:
    """Choices of the encoding; each is a switch the benchmark can compare.

    ``encoding``: ``default`` (polarity-based: one direction of every equivalence, binaries
    only at disjunctions, shared enabling literals, reachability pruning) or ``paper`` (the
    seed paper's encoding: a binary per halfspace and sample, both directions of every
    operator, kept as the reference).
    ``clearance``: the epsilon of the paper, metres: "outside a region" means at least this far
    beyond one of its faces (the monitor counts the boundary as inside).
    ``inset``: metres; "inside a region" is planned at least this far inside each face of its
    convex piece, so that a vehicle that strays a little from the plan is still inside (a
    robustness margin for closed-loop flight; 0 plans on the boundary as the paper does).
    ``intersample``: for regions the spec always avoids, both ends of each segment lie beyond
    the same face, so the straight segment misses the region too.
    ``reachability``: prune binaries for regions the vehicle cannot reach at a step, and
    tighten every big-M to the reachable box of that step.
    ``task_bound`` (:mod:`encoders.bounds.search`; ``off`` here, the planner's default for the default
    encoding is ``prove``, :data:`mission_server.planning.planner.DEFAULT_TASK_BOUND`): ``cut``
    runs the branch and bound on the dwell starts of the obstacle-free relaxation while
    encoding (at most ``task_bound_time`` seconds) and adds the valid row cost >= bound, so the
    MILP's root bound is that bound instead of ~0; ``prove`` leaves the MILP as it is and asks
    the solve to go through :func:`encoders.bounds.decomposition.solve_with_task_bound` (bound,
    MILP restricted to the relaxation's dwell starts, then the full MILP with the cut).
    ``task_obstacles`` (default on): the bound also branches on the always-avoided regions at
    the samples, so that the relaxation's best trajectory, whose dwell starts and obstacle sides
    restrict the MILP, avoids them at the samples (on ws1-double_integrator-phi1 the restricted
    MILP then proves the optimum in 2.2 s instead of 31 s through the full MILP, whose choice
    of an obstacle-free optimum among equal ones was unlucky); where that branching does not
    converge it stops after as long again as the obstacle-free part took
    (:func:`encoders.bounds.search.task_bound`, ``obstacle_time``).
    """

    encoding: str = "default"
    clearance: float = 1e-3
    inset: float = 0.0
    intersample: bool = True
    reachability: bool = True
    mode_hull: bool = True  # car: convex-hull (disaggregated) selection of the linearization
    task_bound: str = "off"
    task_bound_time: float = 30.0
    task_obstacles: bool = True

    def __post_init__(self) -> None:
        if self.encoding not in ENCODINGS:
            raise EncodingError(
                f"unknown encoding {self.encoding!r}; choose one of {', '.join(ENCODINGS)}"
            )
        if self.task_bound not in TASK_BOUND_MODES:
            raise EncodingError(
                f"unknown task_bound {self.task_bound!r}; choose one of {', '.join(TASK_BOUND_MODES)}"
            )
        if isinstance(self.task_bound_time, bool) or not (
            isinstance(self.task_bound_time, (int, float)) and 0 < self.task_bound_time < float("inf")
        ):
            raise EncodingError(f"task_bound_time must be a positive number of seconds, got {self.task_bound_time!r}")
        if not self.clearance >= 0:
            raise EncodingError("clearance must be >= 0 metres")
        if not self.inset >= 0:
            raise EncodingError("inset must be >= 0 metres")


@dataclass
class PlanningProblem:
    """A finite-horizon MTL planning problem over samples t = 0..horizon.

    Receding-horizon use: samples ``0 .. start-1`` are history (``history`` holds their
    positions, fixed data); the state at ``start`` is ``initial_state``; samples
    ``start .. window_end`` are decision variables. Samples after ``window_end`` are either
    a fixed *reference tail* (``tail_positions``, with ``terminal_state`` the state the window
    must end in, so the window rejoins a plan that is known to complete the mission), or,
    without a tail, not planned at all: an atom there may be true or false (an optimistic
    tail), so obligations beyond the window keep a way to be met but are not forced.
    """

    vehicle: VehicleModel
    horizon: int
    initial_state: np.ndarray
    spec: Formula
    regions: Mapping[str, Region]
    workspace: Region | None = None
    cost_weights: np.ndarray | None = None
    loop: bool = False
    start: int = 0
    history: np.ndarray | None = None
    window_end: int | None = None
    loop_position: np.ndarray | None = None  # where the loop must end (default: start position)
    tail_positions: np.ndarray | None = None  # (horizon - end, 2): positions after the window
    terminal_state: np.ndarray | None = None  # state at window_end when a tail is given (NaN: free)
    #: the exact unicycle: the headings (end - start + 1,) of a plan its arc lattice follows (a
    #: tube of headings about them, :mod:`encoders.encoding.arc_lattice`); None: the fixed lattice
    heading_guide: np.ndarray | None = None

    @property
    def dt(self) -> float:
        return self.vehicle.dt

    @property
    def end(self) -> int:
        """Last planned sample."""
        return self.horizon if self.window_end is None else min(self.window_end, self.horizon)

    def validate(self) -> None:
        n = self.vehicle.n_states
        x0 = np.asarray(self.initial_state, dtype=float)
        if x0.shape != (n,):
            raise EncodingError(f"initial state has shape {x0.shape}, the model has {n} states")
        if self.horizon < 1:
            raise EncodingError("horizon must be at least 1 step")
        if not 0 <= self.start <= self.end:
            raise EncodingError(f"start step {self.start} outside 0..{self.end}")
        if self.start > 0:
            hist = np.asarray(self.history, dtype=float) if self.history is not None else None
            if hist is None or hist.shape != (self.start, 2):
                raise EncodingError(
                    f"history must hold the {self.start} positions before the start step"
                )
        if self.tail_positions is not None:
            tail = np.asarray(self.tail_positions, dtype=float)
            if tail.shape != (self.horizon - self.end, 2) or self.terminal_state is None:
                raise EncodingError(
                    f"a reference tail needs {self.horizon - self.end} positions after the window "
                    "and the terminal state"
                )
        if self.heading_guide is not None:
            guide = np.asarray(self.heading_guide, dtype=float)
            if guide.shape != (self.end - self.start + 1,) or not np.all(np.isfinite(guide)):
                raise EncodingError(f"a heading guide needs {self.end - self.start + 1} finite headings "
                                    f"(samples {self.start}..{self.end}), got shape {guide.shape}")
        w = self.weights
        if w.shape != (self.vehicle.n_inputs,):
            raise EncodingError(
                f"cost weights have shape {w.shape}, the model has {self.vehicle.n_inputs} inputs"
            )

    @property
    def weights(self) -> np.ndarray:
        if self.cost_weights is None:
            return np.ones(self.vehicle.n_inputs)
        return np.broadcast_to(
            np.asarray(self.cost_weights, dtype=float), (self.vehicle.n_inputs,)
        ).copy()
