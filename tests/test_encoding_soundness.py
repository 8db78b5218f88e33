"""The MILP encodings decide exactly what the monitor decides, on fixed trajectories.

Method (how an encoding is shown right): build the MILP of a small
problem, fix the position states to a given trajectory with ``MilpModel.fix``, solve, and
compare with the monitor of :mod:`encoders.mtl.monitor`:

    MILP feasible   <=>   holds(spec, labels(regions, positions, dt), dt)

Both encodings only *require* the spec (the default one by polarity, one direction of each
equivalence; the paper one by P_0 = 1), so an infeasible model must mean exactly that the
monitor says false. The negated spec is checked too (feasible iff the spec is false), which
exercises every operator in the other polarity (NNF duals, ``HorizonEnds``).

Vehicles: a plain integrator x(t+1) = x(t) + u(t) (position = the whole state; with large
input bounds every trajectory is dynamically feasible), the same integrator with |u| <= 1 (so
reachability pruning really removes options) and a double integrator with bounded velocity and
acceleration (trajectories simulated from grid accelerations; only the positions are fixed).
Positions are kept at least ``MARGIN`` metres from every face line of every convex piece of
every region at the sample's time, so neither the clearance epsilon nor the boundary tolerance
can decide a label.

Regions: axis-aligned boxes, a non-convex L (two convex pieces, one diagonal inner face) and a
moving box. Formulas: each operator alone and nested (named cases), then random formulas of the
whole grammar with small intervals (hypothesis).

Inter-sample safety (``intersample=True``): for the regions a top-level ``G[a,b] !O`` avoids,
the encoding is stricter than the sampled semantics: both ends of each segment must lie beyond
the same face of each piece. That is checked by hand-made cases (a corner cut, a detour, an
obstacle sweeping over a standing vehicle) and against a direct reference on random cases.

Also: receding windows (history, a free optimistic tail or a fixed reference tail), the
boundary / clearance / inset conventions, free solves verified by the monitor (slow), and the
regression tests of two bugs these tests found (at the end of the file).
"""

from __future__ import annotations

import math
import zlib
from functools import cache

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import vehicles
from encoders.encoding.encoder import Encoding, encode
from encoders.encoding.problem import EncoderOptions, PlanningProblem
from encoders.mtl import (
    FALSE,
    Always,
    And,
    Atom,
    Const,
    Eventually,
    Formula,
    Implies,
    Interval,
    Next,
    Not,
    Or,
    Release,
    Until,
    holds,
    parse,
    to_nnf,
)
from encoders.regions import Region, labels
from encoders.solvers.backends import SolveSettings, get_backend
from vehicles.base import VehicleModel

INF = math.inf
ENCODINGS = ("default", "paper")
MARGIN = 0.05  # metres from every face line: labels and clearance are unambiguous

# --------------------------------------------------------------------------- the world

WORKSPACE = Region.from_coords("workspace", [[0, 0], [10, 0], [10, 10], [0, 10]])


def _box(name: str, x0: float, y0: float, x1: float, y1: float, velocity=None) -> Region:
    return Region.from_coords(name, [[x0, y0], [x1, y0], [x1, y1], [x0, y1]], velocity)


# Vertices at .1 / .6 offsets, so that the 0.25-grid positions of the vehicles are never on a
# face line of a static box; the moving box and the L's inner diagonal are handled by the filter.
REGIONS: dict[str, Region] = {
    "A": _box("A", 1.1, 1.1, 4.1, 4.1),
    "B": _box("B", 5.9, 1.6, 8.9, 4.6),
    "L": Region.from_coords(
        "L", [[1.1, 5.6], [4.6, 5.6], [4.6, 6.6], [2.6, 6.6], [2.6, 9.1], [1.1, 9.1]]
    ),
    "M": _box("M", 6.1, 6.1, 8.6, 8.6, velocity=[-0.5, -0.5]),
}
NAMES = tuple(REGIONS)
OBSTACLE = _box("O", 4.1, 4.1, 5.9, 5.9)


def test_world_is_what_the_tests_assume():
    assert len(REGIONS["L"].pieces) == 2 and not REGIONS["L"].is_convex
    assert REGIONS["M"].is_moving and all(len(r.pieces) == 1 for n, r in REGIONS.items() if n != "L")


def integrator(dt: float, bound: float = 100.0) -> VehicleModel:
    """x(t+1) = x(t) + u(t), |u| <= bound, position = the state."""
    return vehicles.build_model(
        "linear",
        {
            "A": [[1.0, 0.0], [0.0, 1.0]],
            "B": [[1.0, 0.0], [0.0, 1.0]],
            "position": [0, 1],
            "input_bounds": [[-bound, bound], [-bound, bound]],
        },
        dt,
    )


def double_integrator(dt: float) -> VehicleModel:
    return vehicles.build_model(
        "double_integrator", {"bounds": {"velocity": DI_VMAX, "acceleration": _di_amax(dt)}}, dt
    )


DI_VMAX = 2.0


def _di_amax(dt: float) -> float:
    return 1.0 if dt == 1.0 else 4.0  # grid accelerations keep positions on the 0.25 grid


# --------------------------------------------------------------------------- trajectories


def _safe(points: np.ndarray, t: int, dt: float, regions: dict[str, Region]) -> np.ndarray:
    """Mask of the points at least MARGIN from every face line of every region at t * dt."""
    ok = np.ones(len(points), dtype=bool)
    for region in regions.values():
        for piece in region.pieces_at(t * dt):
            ok &= np.all(np.abs(points @ piece.H.T - piece.k) >= MARGIN, axis=1)
    return ok


@cache
def _pools(dt: float, t: int, with_obstacle: bool) -> tuple[np.ndarray, ...]:
    """Safe 0.5-grid points at sample t: all of them, then those inside each region of REGIONS
    (the pools a trajectory sample is drawn from)."""
    regions = _world(with_obstacle)
    g = np.arange(0.0, 10.0 + 1e-9, 0.5)
    pts = np.array([(x, y) for x in g for y in g])
    # the workspace too: the encoder keeps samples SOLVER_MARGIN inside its faces
    pts = pts[_safe(pts, t, dt, {**regions, "workspace": WORKSPACE})]
    inside = [pts[r.contains(pts, t * dt)] for r in REGIONS.values()]
    return (pts, *[p for p in inside if len(p)])


def _world(with_obstacle: bool) -> dict[str, Region]:
    return {**REGIONS, "O": OBSTACLE} if with_obstacle else dict(REGIONS)


def jump_trajectory(rng: np.random.Generator, n: int, dt: float, with_obstacle: bool = False) -> np.ndarray:
    """Free jumps on the grid; a sticky choice of pool (anywhere / inside one region) per sample
    gives stretches inside one region, so that G and U are often true too."""
    out = np.empty((n + 1, 2))
    pool = 0
    for t in range(n + 1):
        pools = _pools(dt, t, with_obstacle)
        if t == 0 or rng.random() > 0.6:
            pool = int(rng.integers(len(pools)))
        p = pools[min(pool, len(pools) - 1)]
        out[t] = p[rng.integers(len(p))]
    return out


def walk_trajectory(
    rng: np.random.Generator, n: int, dt: float, step: float, with_obstacle: bool = False
) -> np.ndarray:
    """A grid walk with |dx|, |dy| <= step per sample (dynamically feasible for |u| <= step)."""
    out = np.empty((n + 1, 2))
    out[0] = jump_trajectory(rng, 0, dt, with_obstacle)[0]
    for t in range(1, n + 1):
        pts = _pools(dt, t, with_obstacle)[0]
        near = pts[np.all(np.abs(pts - out[t - 1]) <= step + 1e-9, axis=1)]
        assert len(near), "no safe grid point within one step"  # the grid is dense enough
        out[t] = near[rng.integers(len(near))]
    return out


def di_trajectory(rng: np.random.Generator, n: int, dt: float) -> np.ndarray:
    """Double-integrator states (n+1, 4) from grid accelerations, all within the bounds and the
    workspace and with every position safe (restart when stuck)."""
    amax = _di_amax(dt)
    accs = np.array([(ax, ay) for ax in np.linspace(-amax, amax, 5) for ay in np.linspace(-amax, amax, 5)])
    Ad, Bd = vehicles.double_integrator.discrete_matrices(dt)
    for _ in range(1000):
        x = np.empty((n + 1, 4))
        pts = _pools(dt, 0, False)[0]
        x[0] = [*pts[rng.integers(len(pts))], 0.0, 0.0]
        for t in range(n):
            nxt = x[t] @ Ad.T + accs @ Bd.T
            ok = np.all((nxt[:, :2] >= 0) & (nxt[:, :2] <= 10), axis=1)
            ok &= np.all(np.abs(nxt[:, 2:]) <= DI_VMAX + 1e-9, axis=1)
            ok &= _safe(nxt[:, :2], t + 1, dt, {**REGIONS, "workspace": WORKSPACE})
            if not np.any(ok):
                break
            x[t + 1] = nxt[rng.choice(np.flatnonzero(ok))]
        else:
            return x
    raise AssertionError("could not simulate a double-integrator trajectory")  # pragma: no cover


# --------------------------------------------------------------------------- the check


def truth(spec: Formula, positions: np.ndarray, dt: float, regions: dict[str, Region] = REGIONS) -> bool:
    return holds(spec, labels(regions, positions, dt), dt)


def loose_labels(positions: np.ndarray, dt: float, tol: float = 1e-5) -> dict[str, np.ndarray]:
    """Labels with a boundary tolerance of ``tol`` metres (for solver-made positions)."""
    return {
        name: np.array([r.polygon_at(t * dt).distance(shapely.Point(p)) <= tol for t, p in enumerate(positions)])
        for name, r in REGIONS.items()
    }


def fixed_feasible(
    spec: Formula,
    vehicle: VehicleModel,
    states: np.ndarray,
    *,
    encoding: str,
    reachability: bool = True,
    intersample: bool = False,
    fix_all: bool = True,
    backend: str = "highs",
    regions: dict[str, Region] = REGIONS,
) -> tuple[bool, Encoding]:
    """Encode, fix the states (all of them, or only the position), solve: is it feasible?"""
    n = len(states) - 1
    problem = PlanningProblem(
        vehicle=vehicle,
        horizon=n,
        initial_state=np.asarray(states[0], dtype=float),
        spec=spec,
        regions=regions,
        workspace=WORKSPACE,
    )
    enc = encode(problem, EncoderOptions(encoding=encoding, intersample=intersample, reachability=reachability))
    cols = enc.states if fix_all else enc.states[:, list(vehicle.position_index)]
    vals = states if fix_all else states[:, list(vehicle.position_index)]
    enc.model.fix(cols.ravel(), np.asarray(vals, dtype=float).ravel())
    res = get_backend(backend).solve(enc.model, SolveSettings(time_limit=30.0))
    assert res.status in ("optimal", "feasible", "infeasible"), (res.status, res.message)
    if res.status == "infeasible":
        return False, enc
    assert enc.model.violation(res.x) <= 1e-6
    ix = list(vehicle.position_index)
    np.testing.assert_allclose(enc.decode(res.x).states[:, ix], states[:, ix], atol=1e-6)
    return True, enc


def assert_agrees(
    spec: Formula,
    vehicle: VehicleModel,
    states: np.ndarray,
    *,
    encodings=ENCODINGS,
    negate: bool = True,
    **kw,
) -> None:
    """Every encoding of spec (and of !spec) is feasible exactly when the monitor says so."""
    pos = states[:, list(vehicle.position_index)]
    expected = truth(spec, pos, vehicle.dt)
    cases = [(spec, expected)] + ([(Not(spec), not expected)] if negate else [])
    for f, want in cases:
        for e in encodings:
            got, _ = fixed_feasible(f, vehicle, states, encoding=e, **kw)
            assert got == want, (
                f"encoding={e} {kw} spec={f} dt={vehicle.dt} N={len(states) - 1}: MILP "
                f"{'feasible' if got else 'infeasible'}, monitor {want}; positions={pos.tolist()}"
            )


# --------------------------------------------------------------------------- named formulas

NAMED = [
    # literals at t = 0 (decided statically) and at later samples (rows)
    "A", "!A", "L", "!M", "true", "false", "X A", "X !A", "X L", "X !L", "X M", "X !M",
    # Boolean connectives
    "X (A & !B)", "X (A | L)", "X (A -> M)", "X !(A & !M)", "A | X X B",
    # F, G, X
    "F A", "F L", "F !A", "F[1,2] L", "F[2,inf] M", "F[0,1] B",
    "G !A", "G !L", "G L", "G[1,3] !L", "G[0,2] A", "G[2,inf] !M", "G[1,2] (A | L | M)",
    "X X A", "X X X !L",
    # U and R, with and without intervals
    "A U L", "!B U A", "!A U[1,3] L", "(A | L) U[0,3] M", "A R B", "A R !L", "L R[0,2] !M",
    "!A R[1,2] M",
    # nesting
    "F G[0,1] A", "G F[0,2] A", "G[0,2] F[1,2] M", "G (A -> F[0,2] L)", "F (A & X L)",
    "F[0,2] (A & X !A)", "!(F A)", "!(G[0,2] A)", "!(X X A)", "!(A U L)", "!(A R !L)",
    # windows running past the horizon: no obligation is met by running out of samples
    # (under a connective; at the top they hit a bug of the paper encoding, see the end)
    "L | G[0,20] !A", "L | F[15,20] A", "X X X X X X X X X A", "L | A U[15,20] L",
    "!(G[0,20] A)", "!(F[15,20] A)", "X G[0,20] !A", "B | false",
]

# the same value on every trajectory of these horizons
CONSTANT = {"true", "false", "X X X X X X X X X A", "X G[0,20] !A", "!(G[0,20] A)", "!(F[15,20] A)"}


def _pick_trajectories(
    spec: Formula, dt: float, n: int, seed: int, per_value: int = 4
) -> tuple[list[np.ndarray], dict[bool, list[np.ndarray]]]:
    """Trajectories for which the spec is true and false (both, when possible)."""
    rng = np.random.default_rng(seed)
    found: dict[bool, list[np.ndarray]] = {True: [], False: []}
    for _ in range(600):
        pos = jump_trajectory(rng, n, dt)
        v = truth(spec, pos, dt)
        if len(found[v]) < per_value:
            found[v].append(pos)
        if all(len(x) >= per_value for x in found.values()):
            break
    return found[True] + found[False], found


# at dt = 0.5 too: the formulas whose meaning depends on dt (intervals, the moving region)
NAMED_HALF_STEP = [t for t in NAMED if "[" in t or "M" in t]


def _check_named(text: str, dt: float, n: int, per_value: int, backend: str) -> None:
    spec = parse(text)
    trajs, found = _pick_trajectories(spec, dt, n, seed=zlib.crc32(text.encode()), per_value=per_value)
    if text not in CONSTANT:  # the case must be decided both ways, or it shows nothing
        assert found[True] and found[False], f"{text}: no {'true' if not found[True] else 'false'} trajectory found"
    vehicle = integrator(dt)
    for pos in trajs:
        assert_agrees(spec, vehicle, pos, backend=backend)


@pytest.mark.parametrize("text", NAMED)
def test_named_formula_matches_monitor(text):
    """N = 6, dt = 1; HiGHS (the faster of the two on these tiny fixed models)."""
    _check_named(text, 1.0, 6, per_value=2, backend="highs")


@pytest.mark.parametrize("text", NAMED_HALF_STEP)
def test_named_formula_matches_monitor_half_step(text):
    """N = 8, dt = 0.5; SCIP."""
    _check_named(text, 0.5, 8, per_value=2, backend="scip")


def test_reachability_off_on_named_formulas():
    """The same check with reachability pruning (and its tight big-Ms) switched off."""
    dt, n = 1.0, 5
    vehicle = integrator(dt)
    for text in ("F[1,2] L", "G[1,3] !L", "!B U A", "A R !L", "F G[0,1] A", "!(G[0,2] A)", "X (A -> M)"):
        spec = parse(text)
        for pos in _pick_trajectories(spec, dt, n, seed=7, per_value=2)[0]:
            assert_agrees(spec, vehicle, pos, reachability=False)


def test_scip_agrees_on_named_formulas_at_dt1():
    dt, n = 1.0, 6
    vehicle = integrator(dt)
    for text in ("F[1,2] L", "!A U[1,3] L", "L R[0,2] !M", "G F[0,2] A", "!(X X A)", "X (A -> M)"):
        spec = parse(text)
        for pos in _pick_trajectories(spec, dt, n, seed=11, per_value=1)[0]:
            assert_agrees(spec, vehicle, pos, backend="scip")


# --------------------------------------------------------------------------- hand cases


def test_hand_cases_of_the_horizon_end():
    """Exact values at the end of the horizon, on one trajectory (N = 4, dt = 1)."""
    vehicle = integrator(1.0)
    # samples: outside, A, A, L, A
    pos = np.array([[5.0, 0.5], [2.0, 2.0], [3.0, 3.0], [2.0, 8.0], [2.5, 2.5]])
    want = {
        "X X X X A": True,   # sample 4
        "X X X X X A": False,  # past N
        "G[3,4] (A | L)": True,
        "G[3,5] (A | L)": False,  # t + b > N (at the top: see the paper bug below)
        "G[1,inf] (A | L)": True,
        "G[5,inf] A": True,  # vacuous past N
        "F[5,9] A": False,
        "!A U[1,1] A": True,
        "A R[4,9] A": True,   # only sample 4 is in the window and A holds there
        "L R[3,4] A": False,  # at 3: not A and no L (release) before
        "F[0,4] G[0,1] A": True,  # G[0,1] A at 1
        "F[3,4] G[0,1] A": False,
    }
    for text, value in want.items():
        spec = parse(text)
        assert truth(spec, pos, 1.0) is value, text
        assert_agrees(spec, vehicle, pos)


# --------------------------------------------------------------------------- random formulas


def intervals(dt: float) -> st.SearchStrategy[Interval]:
    def make(lo: int, width: int | None) -> Interval:
        return Interval(lo * dt, INF if width is None else (lo + width) * dt)

    return st.one_of(
        st.just(Interval(0.0, INF)),
        st.builds(make, st.integers(0, 3), st.one_of(st.none(), st.integers(0, 3))),
    )


def formulas(dt: float, names=NAMES, max_leaves: int = 6) -> st.SearchStrategy[Formula]:
    atom = st.sampled_from(names).map(Atom)
    leaf = st.one_of(atom, atom, st.builds(Const, st.booleans()))  # atoms twice as often
    itv = intervals(dt)

    def extend(sub):
        pair = st.lists(sub, min_size=2, max_size=3).map(tuple)
        return st.one_of(
            st.builds(Not, sub),
            st.builds(And, pair),
            st.builds(Or, pair),
            st.builds(Implies, sub, sub),
            st.builds(Next, sub),
            st.builds(Eventually, sub, itv),
            st.builds(Always, sub, itv),
            st.builds(Until, sub, sub, itv),
            st.builds(Release, sub, sub, itv),
        )

    return st.recursive(leaf, extend, max_leaves=max_leaves)


@st.composite
def cases(draw, names=NAMES):
    dt = draw(st.sampled_from([1.0, 0.5]))
    n = draw(st.integers(4, 7))
    spec = draw(formulas(dt, names))
    seed = draw(st.integers(0, 2**32 - 1))
    return dt, n, spec, seed


SETTINGS = settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)


@SETTINGS
@given(cases(), st.booleans(), st.sampled_from(["scip", "highs"]))
def test_random_formula_free_integrator(case, reachability, backend):
    """Large input bounds: any trajectory of the grid; all states fixed."""
    dt, n, spec, seed = case
    pos = jump_trajectory(np.random.default_rng(seed), n, dt)
    assert_agrees(spec, integrator(dt), pos, reachability=reachability, backend=backend)


@SETTINGS
@given(cases())
def test_random_formula_slow_integrator(case):
    """|u| <= 1: the reachable boxes are small, so the static analysis prunes options and makes
    subformulas certain or impossible; the answers must not change."""
    dt, n, spec, seed = case
    pos = walk_trajectory(np.random.default_rng(seed), n, dt, step=1.0)
    assert_agrees(spec, integrator(dt, bound=1.0), pos, backend="scip")


@SETTINGS
@given(cases())
def test_random_formula_double_integrator(case):
    """Bounded velocity and acceleration; only the positions are fixed."""
    dt, n, spec, seed = case
    states = di_trajectory(np.random.default_rng(seed), n, dt)
    assert_agrees(spec, double_integrator(dt), states, fix_all=False)


# --------------------------------------------------------------------------- inter-sample safety

WORLD_O = _world(True)


def _segment_misses(p0, p1, region: Region, t0: float, t1: float) -> bool:
    """The straight motion p0 -> p1 over [t0, t1] misses the (possibly moving) region: in the
    region's frame it is the segment p0 - v t0 -> p1 - v t1 against the time-0 polygon."""
    v = region.velocity
    seg = shapely.LineString([np.asarray(p0) - v * t0, np.asarray(p1) - v * t1])
    return not seg.intersects(region.polygon)


def _same_face(p0, p1, region: Region, t0: float, t1: float, eps: float) -> bool:
    """Reference of the encoding: for every piece some face has both ends beyond it by eps."""
    for piece0, piece1 in zip(region.pieces_at(t0), region.pieces_at(t1)):
        if not np.any((piece0.H @ p0 >= piece0.k + eps) & (piece1.H @ p1 >= piece1.k + eps)):
            return False
    return True


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_intersample_corner_cut_is_rejected_and_detour_accepted(encoding):
    vehicle = integrator(1.0)
    spec = parse("G !O & F L")
    # (3.5, 5) -> (5, 6.5) cuts O's top-left corner (4.1, 5.9); both samples are outside O
    cut = np.array([[3.5, 3.0], [3.5, 5.0], [5.0, 6.5], [3.0, 7.0], [2.0, 8.0]])
    around = np.array([[3.5, 3.0], [3.5, 5.0], [3.5, 6.5], [3.0, 7.0], [2.0, 8.0]])
    assert not _segment_misses(cut[1], cut[2], OBSTACLE, 1.0, 2.0)
    for pos in (cut, around):
        assert truth(spec, pos, 1.0, WORLD_O)  # the samples satisfy the spec
    assert fixed_feasible(spec, vehicle, cut, encoding=encoding, intersample=False, regions=WORLD_O)[0]
    feasible, enc = fixed_feasible(spec, vehicle, cut, encoding=encoding, intersample=True, regions=WORLD_O)
    assert enc.avoided == {"O": (0, 4)}
    assert not feasible
    assert fixed_feasible(spec, vehicle, around, encoding=encoding, intersample=True, regions=WORLD_O)[0]


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_intersample_moving_obstacle_sweeping_over_the_vehicle(encoding):
    """O moves at 4 m/s: at t = 0 it is left of the vehicle, at t = 1 right of it, so it passed
    through the standing vehicle between the samples."""
    sweep = _box("O", 2.1, 4.1, 3.1, 5.9, velocity=[4.0, 0.0])
    world = {**REGIONS, "O": sweep}
    vehicle = integrator(1.0)
    spec = parse("G !O")
    hit = np.array([[4.5, 5.0]] * 4)
    miss = np.array([[4.5, 7.0]] * 4)  # stands above its path
    assert truth(spec, hit, 1.0, world) and truth(spec, miss, 1.0, world)
    assert not _segment_misses(hit[0], hit[1], sweep, 0.0, 1.0)
    assert all(_segment_misses(miss[s], miss[s + 1], sweep, s, s + 1.0) for s in range(3))
    assert fixed_feasible(spec, vehicle, hit, encoding=encoding, intersample=False, regions=world)[0]
    assert not fixed_feasible(spec, vehicle, hit, encoding=encoding, intersample=True, regions=world)[0]
    assert fixed_feasible(spec, vehicle, miss, encoding=encoding, intersample=True, regions=world)[0]


def test_intersample_only_for_always_avoided_regions():
    """!O under F (not a top-level G) keeps the sampled semantics: the corner cut is allowed."""
    vehicle = integrator(1.0)
    cut = np.array([[3.5, 3.0], [3.5, 5.0], [5.0, 6.5], [3.0, 7.0], [2.0, 8.0]])
    for text in ("F[0,4] !O & F L", "G[0,1] !O & F L"):
        spec = parse(text)
        for e in ENCODINGS:
            feasible, enc = fixed_feasible(spec, vehicle, cut, encoding=e, intersample=True, regions=WORLD_O)
            assert feasible, (text, e, enc.avoided)


def _avoidable_samples(spec: Formula, dt: float, n: int) -> dict[str, set[int]]:
    """Samples where a top-level conjunct G[a,b] (... & !X & ...) of NNF(spec) forbids X."""
    nnf = to_nnf(spec)
    out: dict[str, set[int]] = {}
    for c in nnf.args if isinstance(nnf, And) else (nnf,):
        if isinstance(c, Always):
            a, b = c.interval.steps(dt)
            for lit in c.arg.args if isinstance(c.arg, And) else (c.arg,):
                if isinstance(lit, Not):
                    out.setdefault(lit.arg.name, set()).update(range(a, n + 1 if b is None else b + 1))
    return out


@st.composite
def avoiding_specs(draw):
    """G !O & (some G[a,b] (!X & psi)) & phi."""
    dt, n, phi, seed = draw(cases())
    parts: list[Formula] = [Always(Not(Atom("O")))]
    for _ in range(draw(st.integers(0, 2))):
        lo = draw(st.integers(0, 4))
        width = draw(st.one_of(st.none(), st.integers(0, 4)))
        body: Formula = Not(Atom(draw(st.sampled_from(NAMES))))
        if draw(st.booleans()):
            body = And((body, draw(formulas(dt, max_leaves=2))))
        parts.append(Always(body, Interval(lo * dt, INF if width is None else (lo + width) * dt)))
    return dt, n, And((*parts, phi)), seed


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(avoiding_specs(), st.sampled_from(ENCODINGS))
def test_random_intersample(case, encoding):
    """spec = G !O & ... & phi with intersample on: feasible iff the monitor holds and, for every
    region the encoding reports as always avoided, every segment of its window has both ends
    beyond one face of each piece (the reference); the reported windows are implied by the
    spec; and on a feasible trajectory the segments really miss the regions."""
    dt, n, spec, seed = case
    rng = np.random.default_rng(seed)
    pos = walk_trajectory(rng, n, dt, step=1.5, with_obstacle=True)
    if rng.random() < 0.5:  # push a sample into O now and then
        s = int(rng.integers(n + 1))
        pos[s] = [5.0, 5.0]
    feasible, enc = fixed_feasible(
        spec, integrator(dt), pos, encoding=encoding, intersample=True, regions=WORLD_O, backend="scip"
    )
    if to_nnf(spec) != FALSE:
        assert enc.avoided.get("O") == (0, n)
    forbidden = _avoidable_samples(spec, dt, n)
    for name, (first, last) in enc.avoided.items():
        assert set(range(first, min(last, n) + 1)) <= forbidden.get(name, set()), (name, first, last)
    eps = enc.options.clearance
    ref = truth(spec, pos, dt, WORLD_O)
    for name, (first, last) in enc.avoided.items():
        region = WORLD_O[name]
        for s in range(max(first, 0), min(last, n)):
            ref &= _same_face(pos[s], pos[s + 1], region, s * dt, (s + 1) * dt, eps)
    assert feasible == ref, (str(spec), pos.tolist(), enc.avoided)
    if feasible:
        for name, (first, last) in enc.avoided.items():
            for s in range(max(first, 0), min(last, n)):
                assert _segment_misses(pos[s], pos[s + 1], WORLD_O[name], s * dt, (s + 1) * dt)


# --------------------------------------------------------------------------- receding horizon


def optimistic_truth(spec: Formula, positions: np.ndarray, dt: float, end: int) -> bool:
    """The spec on the trajectory with every literal (A and !A alike) true after sample ``end``:
    what PlanningProblem promises for samples beyond the planned window (an optimistic tail).
    In NNF every operator is monotone in the literals, so this is the best case."""
    lab = labels(REGIONS, positions, dt)
    tail = np.arange(len(positions)) > end
    ext = {}
    for name, inside in lab.items():
        ext["in_" + name] = inside | tail
        ext["out_" + name] = ~inside | tail

    def rename(f: Formula) -> Formula:
        if isinstance(f, Atom):
            return Atom("in_" + f.name)
        if isinstance(f, Not) and isinstance(f.arg, Atom):
            return Atom("out_" + f.arg.name)
        if isinstance(f, (And, Or)):
            return type(f)(tuple(rename(a) for a in f.args))
        if isinstance(f, (Next,)):
            return Next(rename(f.arg))
        if isinstance(f, (Eventually, Always)):
            return type(f)(rename(f.arg), f.interval)
        if isinstance(f, (Until, Release)):
            return type(f)(rename(f.left), rename(f.right), f.interval)
        return f  # Const, HorizonEnds

    return holds(rename(to_nnf(spec)), ext, dt, horizon=len(positions) - 1)


@SETTINGS
@given(cases(), st.integers(0, 3), st.integers(0, 3), st.booleans(), st.booleans(), st.booleans())
def test_random_receding_window(case, start, cut, negate, reachability, reference_tail):
    """Default encoding with history (samples before ``start`` are data) and a window ending
    ``cut`` samples before the horizon, the samples after it either a fixed reference tail
    (then exact: feasible iff the monitor holds on history + window + tail) or free
    (feasible iff the optimistic-tail truth holds)."""
    dt, n, spec, seed = case
    spec = Not(spec) if negate else spec
    end = n - cut
    start = min(start, end)
    pos = walk_trajectory(np.random.default_rng(seed), n, dt, step=1.0)
    tail = reference_tail and cut > 0
    problem = PlanningProblem(
        vehicle=integrator(dt, bound=1.0), horizon=n, initial_state=pos[start], spec=spec,
        regions=REGIONS, workspace=WORKSPACE, start=start,
        history=pos[:start] if start else None, window_end=end if cut else None,
        tail_positions=pos[end + 1 :] if tail else None, terminal_state=pos[end] if tail else None,
    )
    enc = encode(problem, EncoderOptions(intersample=False, reachability=reachability))
    assert enc.states.shape[0] == end - start + 1
    enc.model.fix(enc.states.ravel(), pos[start : end + 1].ravel())
    res = get_backend("highs").solve(enc.model, SolveSettings(time_limit=30.0))
    assert res.status in ("optimal", "feasible", "infeasible")
    want = truth(spec, pos, dt) if tail or not cut else optimistic_truth(spec, pos, dt, end)
    assert (res.status != "infeasible") == want, (str(spec), start, end, tail, pos.tolist())


def test_optimistic_truth_reference():
    """The reference itself: past the window both A and !A count as true."""
    pos = np.array([[5.0, 0.5], [5.0, 0.5], [5.0, 0.5], [5.0, 0.5]])  # never in A
    assert not truth(parse("F A"), pos, 1.0)
    assert optimistic_truth(parse("F A"), pos, 1.0, end=2)
    assert not optimistic_truth(parse("F[0,2] A"), pos, 1.0, end=2)
    assert optimistic_truth(parse("X X X (A & !A)"), pos, 1.0, end=2)


# --------------------------------------------------------------------------- boundary, clearance


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_boundary_counts_as_inside_and_outside_needs_the_clearance(encoding):
    """On A's face (x = 4.1) the monitor says A; both encodings plan "inside" SOLVER_MARGIN
    (1e-5 m) deep, so that a solution within the solvers' tolerance is still inside: 2e-5 m
    inside is A for them, the face itself is not. Just outside, within the clearance (1e-3 m),
    the monitor says !A but the MILP grants neither A nor !A: the clearance is the encoding's
    intended margin. With clearance 0 the sampled semantics is exact again."""
    vehicle = integrator(1.0)
    on = np.array([[7.0, 0.5], [4.1, 2.0], [7.0, 0.5]])
    inner = np.array([[7.0, 0.5], [4.1 - 2e-5, 2.0], [7.0, 0.5]])
    near = np.array([[7.0, 0.5], [4.1 + 4e-4, 2.0], [7.0, 0.5]])
    assert truth(parse("X A"), on, 1.0) and not truth(parse("X A"), near, 1.0)
    assert fixed_feasible(parse("X A"), vehicle, inner, encoding=encoding)[0]
    assert not fixed_feasible(parse("X A"), vehicle, on, encoding=encoding)[0]
    assert not fixed_feasible(parse("X !A"), vehicle, on, encoding=encoding)[0]
    assert not fixed_feasible(parse("X A"), vehicle, near, encoding=encoding)[0]
    assert not fixed_feasible(parse("X !A"), vehicle, near, encoding=encoding)[0]
    problem = PlanningProblem(vehicle=vehicle, horizon=2, initial_state=near[0], spec=parse("X !A"),
                              regions=REGIONS, workspace=WORKSPACE)
    enc = encode(problem, EncoderOptions(encoding=encoding, clearance=0.0, intersample=False))
    enc.model.fix(enc.states.ravel(), near.ravel())
    assert get_backend("scip").solve(enc.model).status != "infeasible"


def test_inset_plans_inside_deeper_and_only_tightens():
    """Default encoding, EncoderOptions(inset=d): "inside A" is planned d deep, so a sample
    0.1 m inside A's face satisfies the monitor but not an inset of 0.2 m; outside is unchanged."""
    vehicle = integrator(1.0)
    shallow = np.array([[7.0, 0.5], [4.0, 2.0], [7.0, 0.5]])  # 0.1 m inside the face x = 4.1
    deep = np.array([[7.0, 0.5], [3.5, 2.0], [7.0, 0.5]])  # 0.6 m inside

    def feasible(text: str, pos: np.ndarray, inset: float) -> bool:
        problem = PlanningProblem(vehicle=vehicle, horizon=2, initial_state=pos[0], spec=parse(text),
                                  regions=REGIONS, workspace=WORKSPACE)
        enc = encode(problem, EncoderOptions(inset=inset, intersample=False))
        enc.model.fix(enc.states.ravel(), pos.ravel())
        return get_backend("highs").solve(enc.model).status != "infeasible"

    assert truth(parse("X A"), shallow, 1.0) and truth(parse("X A"), deep, 1.0)
    assert feasible("X A", shallow, 0.05) and not feasible("X A", shallow, 0.2)
    assert feasible("X A", deep, 0.2)
    assert feasible("X X !A", shallow, 0.2) and not feasible("X !A", shallow, 0.2)


# --------------------------------------------------------------------------- free solves


@pytest.mark.slow
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(cases())
def test_free_solve_is_verified_and_encodings_agree(case):
    """Without fixing anything: a plan of either encoding satisfies the spec, the two encodings
    agree on feasibility, and a spec that some test trajectory satisfies is feasible."""
    dt, n, spec, seed = case
    vehicle = integrator(dt, bound=1.5)
    witness = walk_trajectory(np.random.default_rng(seed), n, dt, 1.5)
    statuses = {}
    for e in ENCODINGS:
        problem = PlanningProblem(vehicle=vehicle, horizon=n, initial_state=witness[0], spec=spec,
                                  regions=REGIONS, workspace=WORKSPACE)
        enc = encode(problem, EncoderOptions(encoding=e, intersample=False))
        res = get_backend("scip").solve(enc.model, SolveSettings(time_limit=60.0))
        assert res.status in ("optimal", "feasible", "infeasible"), res.status
        statuses[e] = res.status != "infeasible"
        if statuses[e]:
            # a plan may sit on a boundary up to the solver's tolerance (outside means 1e-3 m
            # out): label with a tolerance between the two
            plan = enc.decode(res.x).positions
            assert holds(spec, loose_labels(plan, dt), dt), (e, str(spec), plan.tolist())
    assert statuses["default"] == statuses["paper"], (str(spec), statuses)
    if truth(spec, witness, dt):
        assert statuses["default"], (str(spec), witness.tolist())


# --------------------------------------------------------------------------- regressions

TOP_FALSE = ["false", "G[0,20] !A", "F[15,20] A", "A U[15,20] L", "G[3,5] (A | L)"]


@pytest.mark.parametrize("text", TOP_FALSE)
def test_top_level_node_false_by_the_horizon_default(text):
    """Specs false on every trajectory of N = 4 because of the horizon: infeasible."""
    vehicle = integrator(1.0)
    pos = np.array([[5.0, 0.5], [2.0, 2.0], [3.0, 3.0], [2.0, 8.0], [2.5, 2.5]])
    assert not truth(parse(text), pos, 1.0)
    assert not fixed_feasible(parse(text), vehicle, pos, encoding="default")[0]
    assert fixed_feasible(Not(parse(text)), vehicle, pos, encoding="paper")[0]


@pytest.mark.parametrize("text", TOP_FALSE)
def test_paper_top_level_node_fixed_to_false(text):
    """The paper encoding once overwrote a top node's own P_0 = 0 bound with P_0 = 1."""
    vehicle = integrator(1.0)
    pos = np.array([[5.0, 0.5], [2.0, 2.0], [3.0, 3.0], [2.0, 8.0], [2.5, 2.5]])
    assert not fixed_feasible(parse(text), vehicle, pos, encoding="paper")[0]



def test_double_integrator_without_velocity_bound_encodes():
    """reachable_boxes once computed (-inf + inf) / 2 = nan for an unbounded velocity."""
    vehicle = vehicles.build_model("double_integrator", {}, 1.0)
    problem = PlanningProblem(vehicle=vehicle, horizon=4, initial_state=np.array([5.0, 5.0, 0.0, 0.0]),
                              spec=parse("F A"), regions=REGIONS, workspace=WORKSPACE)
    enc = encode(problem, EncoderOptions())
    assert np.all(np.isfinite(enc.model.lower_bounds[enc.states[:, :2]]))
