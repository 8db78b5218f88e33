"""The task-structure bound (encoders.bounds: relaxation, search) and the decomposition that proves the optimum
with it (encoders.bounds.decomposition): every bound is checked against the exact optimum of
small instances solved by SCIP to a 1e-6 gap."""

from __future__ import annotations

import math

import numpy as np
import pytest

from encoders.bounds.decomposition import encode_with_task_bound, solve_with_task_bound
from encoders.bounds.relaxation import NotApplicable, reach_table, task_relaxation
from encoders.bounds.search import task_bound
from encoders.encoding.encoder import encode
from encoders.encoding.problem import EncoderOptions, EncodingError, PlanningProblem
from encoders.regions import labels
from encoders.solvers.backends import SolveSettings, get_backend
from mission_server.planning.scenario import load_scenario
from mission_server.planning.verification import check_plan
from mission_server.simulation.bench import BenchError, parse_options, variant_label

TOL = 1e-6

DI_VEHICLE = """vehicle:
  model: double_integrator
  initial_state: {x: 0.5, y: 0.5}
  bounds: {velocity: 2.0, acceleration: 2.0}
cost:
  input_l1: [1.0, 1.0]
"""


def _scenario(tmp_path, name: str, regions: str, spec: str, horizon: int = 14,
              vehicle: str = DI_VEHICLE, extra: str = ""):
    text = (f"name: {name}\ndt: 0.5\nhorizon: {horizon}\n"
            "workspace:\n  polygon: [[0, 0], [5, 0], [5, 5], [0, 5]]\n"
            f"{vehicle}regions:\n{regions}spec: \"{spec}\"\n{extra}")
    path = tmp_path / f"{name}.yaml"
    path.write_text(text)
    return load_scenario(str(path))


TWO_TASKS = """  A: {polygon: [[3.5, 0.5], [4.5, 0.5], [4.5, 1.5], [3.5, 1.5]]}
  B: {polygon: [[3.5, 3.5], [4.5, 3.5], [4.5, 4.5], [3.5, 4.5]]}
  C: {polygon: [[0.5, 3.5], [1.5, 3.5], [1.5, 4.5], [0.5, 4.5]]}
  O: {polygon: [[2.0, 2.0], [3.0, 2.0], [3.0, 3.0], [2.0, 3.0]]}
  W: {polygon: [[3.0, 2.2], [5.0, 2.2], [5.0, 2.6], [3.0, 2.6]]}
  M: {polygon: [[5.0, 0.0], [5.5, 0.0], [5.5, 0.5], [5.0, 0.5]], velocity: [-0.4, 0.2]}
"""


def _exact(problem: PlanningProblem, options: EncoderOptions | None = None, limit: float = 40.0):
    enc = encode_with_task_bound(problem, options or EncoderOptions())
    res = get_backend("scip").solve(enc.model, SolveSettings(time_limit=limit, relative_gap=1e-6, threads=1))
    return enc, res


CASES = [
    # the wall W makes the relaxation's trajectory infeasible: the decomposition's last step
    pytest.param("two", "F G[0,1] A & F G[0,1] B & G !(O | W)", 20, marks=pytest.mark.slow),
    ("three", "F G[0,1] A & F G[0,1] B & F C & G !(O | W | M)", 18),
    pytest.param("until", "F G[0,1] A & F G[0,1] B & G !(O | M) & (!A U B)", 16, marks=pytest.mark.slow),
    ("window", "F[0,4] G[0,1] A & F[3,7] B & G !O", 12),
    # the end in C ("F G C": the last sample in C, a one-sample task at N)
    ("end", "F G[0,1] A & F G C & G !O", 14),
]


def test_an_end_in_a_region_is_a_task_at_the_last_sample(tmp_path):
    """F G R (and F[a,b] G[c,inf] R when even the latest start reaches N) holds only with
    the last sample in R: a one-sample task at N; where G may hold vacuously, no task."""
    from encoders.bounds.relaxation import task_relaxation

    for spec, expect in (("F G[0,1] A & F G C", (1, 14, 14)), ("F G[0,1] A & F[0,5] G[2,inf] C", (1, 14, 14)),
                         ("F G[0,1] A & F G[2,inf] C", None), ("F G[0,1] A & F[0,7] G[1,inf] C", None)):
        sc = _scenario(tmp_path, "ends", TWO_TASKS, spec, 14)
        tasks = [t for t in task_relaxation(sc.problem()).tasks if t.region == "C"]
        got = (tasks[0].length, tasks[0].first, tasks[0].last) if tasks else None
        assert got == expect, spec


@pytest.mark.parametrize("name,spec,horizon", CASES)
def test_bound_below_the_exact_optimum_and_decomposition_finds_it(tmp_path, name, spec, horizon):
    sc = _scenario(tmp_path, name, TWO_TASKS, spec, horizon)
    problem = sc.problem()
    enc, exact = _exact(problem)
    assert exact.status == "optimal", exact.message
    opt = exact.objective
    for obstacles in (False, True):
        tb = task_bound(problem, gap=0.0, time_limit=30, obstacles=obstacles, obstacle_time=30)
        assert tb.status == "optimal"
        # valid: never above the exact optimum (the MILP plans with margins inside the regions)
        assert tb.bound <= opt + TOL * max(1.0, abs(opt)), (obstacles, tb.bound, opt)
        # the relaxation's best trajectory does every task at the starts it reports
        pos = tb.states[:, list(sc.vehicle.position_index)]
        for task, s in zip(tb.tasks, tb.starts):
            assert task.piece.contains(pos[s : s + task.length], tol=1e-5).all()
    # the decomposition proves the same optimum, and its plan passes the independent check
    settings = SolveSettings(time_limit=60, relative_gap=0.01, threads=1)
    res, tb = solve_with_task_bound(enc, get_backend("scip"), settings)
    assert tb is not None
    assert res.status == "optimal", res.message
    assert res.bound <= opt + TOL * max(1.0, abs(opt))
    assert res.objective <= opt * 1.01 + 1e-9 and res.objective >= opt - 1e-6 * max(1.0, opt)
    traj = enc.decode(res.x)
    report = check_plan(sc, traj.states, traj.inputs)
    assert report.ok, report.problems


@pytest.mark.slow
def test_the_cut_keeps_the_optimum(tmp_path):
    sc = _scenario(tmp_path, "cut", TWO_TASKS, "F G[0,1] A & F G[0,1] B & G !(O | W)", 20)
    problem = sc.problem()
    _, plain = _exact(problem)
    enc, cut = _exact(problem, EncoderOptions(task_bound="cut", task_bound_time=20))
    assert enc.task_bound is not None and enc.task_bound.status == "optimal"
    assert any("task bound cut" in n for n in enc.notes)
    assert plain.status == cut.status == "optimal"
    assert cut.objective == pytest.approx(plain.objective, rel=1e-5, abs=1e-7)
    # the cut lifts the root: the LP relaxation is at least the bound
    from encoders.solvers.backends import solve_lp_relaxation

    assert solve_lp_relaxation(enc.model) >= enc.task_bound.bound - 1e-6
    assert solve_lp_relaxation(encode(problem, EncoderOptions()).model) < enc.task_bound.bound


def test_obstacle_branching_never_lowers_the_bound(tmp_path):
    sc = _scenario(tmp_path, "obs", TWO_TASKS, "F G[0,1] A & F G[0,1] B & G !(O | W)", 20)
    problem = sc.problem()
    free = task_bound(problem, gap=0.0, time_limit=30)
    obs = task_bound(problem, gap=0.0, time_limit=30, obstacles=True, obstacle_time=30)
    assert obs.bound >= free.bound - 1e-6 * max(1.0, free.bound)
    # W is a wall between A and B: the obstacle-free relaxation goes through it, the other not
    pos = obs.states[:, list(sc.vehicle.position_index)]
    w = sc.regions["W"].pieces[0]
    assert not np.any(np.all(pos @ w.H.T < w.k - 1e-6, axis=1))
    assert obs.bound > free.bound + 1e-3


def test_random_instances_bound_is_valid(tmp_path):
    rng = np.random.default_rng(7)
    checked = 0
    for k in range(6):
        corners = rng.uniform(0.5, 3.5, size=(2, 2))
        regs = ""
        for name, (x, y) in zip("AB", corners):
            regs += (f"  {name}: {{polygon: [[{x:.3f}, {y:.3f}], [{x + 1:.3f}, {y:.3f}], "
                     f"[{x + 1:.3f}, {y + 1:.3f}], [{x:.3f}, {y + 1:.3f}]]}}\n")
        ox, oy = rng.uniform(1.0, 3.0, size=2)
        regs += (f"  O: {{polygon: [[{ox:.3f}, {oy:.3f}], [{ox + 0.8:.3f}, {oy:.3f}], "
                 f"[{ox + 0.8:.3f}, {oy + 0.8:.3f}], [{ox:.3f}, {oy + 0.8:.3f}]]}}\n")
        sc = _scenario(tmp_path, f"rand{k}", regs, "F G[0,1] A & F G[0,2] B & G !O", 16)
        if sc.regions["O"].polygon.intersects(sc.regions["A"].polygon) or \
                sc.regions["O"].polygon.intersects(sc.regions["B"].polygon):
            continue
        problem = sc.problem()
        _, exact = _exact(problem)
        tb = task_bound(problem, gap=0.0, time_limit=20)
        if exact.status == "infeasible":
            continue  # (the bound may still be finite: the relaxation has no obstacle)
        assert exact.status == "optimal"
        assert tb.bound <= exact.objective + TOL * max(1.0, exact.objective)
        checked += 1
    assert checked >= 2  # the seed gives feasible instances


def test_infeasible_relaxation_means_an_infeasible_problem(tmp_path):
    # C is out of reach in 3 steps from (0.5, 0.5) at 2 m/s
    sc = _scenario(tmp_path, "far", TWO_TASKS, "F G[0,1] C & G !O", 3)
    problem = sc.problem()
    tb = task_bound(problem, time_limit=10)
    assert tb.status == "infeasible" and math.isinf(tb.bound)
    enc, exact = _exact(problem)
    assert exact.status == "infeasible"
    res, _ = solve_with_task_bound(enc, get_backend("scip"), SolveSettings(time_limit=20, threads=1))
    assert res.status == "infeasible"
    assert "no solution" in res.message


def test_reach_table_double_integrator(tmp_path):
    sc = _scenario(tmp_path, "reach", TWO_TASKS, "F A", 6)
    r = reach_table(sc.vehicle, 6)
    # |v| <= 2 m/s at the samples: at most dt * 2 = 1 m per step, reached at full speed
    assert r[:, 0] == pytest.approx([0.0, 0.0])
    assert r[0, 1:] == pytest.approx(np.arange(1, 7) * 1.0, abs=1e-7)
    assert np.all(np.diff(r, axis=1) >= -1e-12)


def test_not_applicable_says_why(tmp_path):
    car = """vehicle:
  model: car
  headings: 8
  nominal_speed: 1.0
  initial_state: {x: 0.5, y: 0.5, theta: 0.0}
  bounds: {speed: [0.0, 3.0], turn_rate: 1.5}
cost:
  input_l1: [1.0, 1.0]
"""
    sc = _scenario(tmp_path, "car", TWO_TASKS, "F G[0,1] A", 8, vehicle=car)
    with pytest.raises(NotApplicable, match="piecewise affine"):
        task_relaxation(sc.problem())
    di = _scenario(tmp_path, "notask", TWO_TASKS, "G !O", 8)
    with pytest.raises(NotApplicable, match="no top-level dwell task"):
        task_relaxation(di.problem())
    p = di.problem()
    p.start, p.history = 2, np.zeros((2, 2))
    with pytest.raises(NotApplicable, match="full-horizon"):
        task_relaxation(p)
    # with the option on, encoding a problem it does not cover keeps the MILP and says why
    enc = encode_with_task_bound(sc.problem(), EncoderOptions(task_bound="cut", task_bound_time=5))
    assert enc.task_bound is None and "not applicable" in enc.notes[0]


def test_until_becomes_an_order_of_the_dwell_starts(tmp_path):
    sc = _scenario(tmp_path, "order", TWO_TASKS, "F G[0,1] A & F G[0,1] B & (!B U A)", 14)
    relax = task_relaxation(sc.problem())
    assert [t.region for t in relax.tasks] == ["A", "B", "A"] and relax.tasks[2].virtual
    assert relax.orders == [(2, 1, 1)]  # B's dwell starts after the touch of A
    tb = task_bound(sc.problem(), gap=0.0, time_limit=20)
    a_touch, b_start = tb.starts[2], tb.starts[1]
    assert b_start >= a_touch + 1
    # the relaxed trajectory keeps the order: B is not entered before the touch of A
    pos = tb.states[:, list(sc.vehicle.position_index)]
    inside_b = labels({"B": sc.regions["B"]}, pos, sc.dt)["B"]
    assert not inside_b[:a_touch].any()


def test_options_are_validated():
    with pytest.raises(EncodingError, match="task_bound"):
        EncoderOptions(task_bound="maybe")
    with pytest.raises(EncodingError, match="task_bound_time"):
        EncoderOptions(task_bound="cut", task_bound_time=0)
    with pytest.raises(ValueError, match="gap"):
        task_bound(None, gap=2.0)  # checked before anything else
    assert parse_options("task_bound=prove, task_obstacles=1") == {"task_bound": "prove", "task_obstacles": True}
    assert parse_options("") == {}
    assert variant_label("default", " task_bound=cut ") == "default+task_bound=cut"
    with pytest.raises(BenchError, match="unknown encoder option 'bogus'"):
        parse_options("bogus=1")
    with pytest.raises(BenchError, match="not a bool"):
        parse_options("task_obstacles=perhaps")
    with pytest.raises(BenchError, match="key=value"):
        parse_options("task_bound")
    with pytest.raises(BenchError, match="task_bound"):
        parse_options("task_bound=sometimes")


def test_a_warm_lp_over_its_time_is_solved_again_from_scratch(monkeypatch):
    """A block LP whose first run exceeds WARM_LP_TIME is re-solved cold, without a time
    limit: with a limit no run can meet, the solve still ends optimal at the value of an
    unhurried solve, and the cold retry did happen (HiGHS's time limit counts the instance's
    whole run time: the limit is offset by it, and lifted for the retry)."""
    import scipy.sparse as sp

    import encoders.solvers.highs_lp as highs_lp

    n = 300  # big enough that HiGHS checks its clock before the optimum
    A = sp.random(n, n, density=0.05, random_state=1, format="csr") + sp.eye(n, format="csr")
    args = (np.random.default_rng(1).random(n), A, np.ones(n), np.full(n, np.inf), np.zeros(n), np.full(n, 10.0))
    status, ref, _ = highs_lp.Lp(*args).solve()
    assert status == "optimal"

    class Counting:
        """The HiGHS instance, counting the cold restarts."""

        def __init__(self, h):
            self.h, self.clears = h, 0

        def clearSolver(self):
            self.clears += 1
            return self.h.clearSolver()

        def __getattr__(self, name):
            return getattr(self.h, name)

    monkeypatch.setattr(highs_lp, "WARM_LP_TIME", 1e-9)
    lp = highs_lp.Lp(*args)
    lp.h = Counting(lp.h)
    status, val, x = lp.solve()
    assert status == "optimal" and x is not None and val == pytest.approx(ref, rel=1e-9)
    assert lp.h.clears == 1
