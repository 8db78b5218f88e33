"""The task bound's shortcuts (reach table: one LP block, one sign; axis-aligned boxes as column
bounds) and the bench's first plan of a proving run."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp

from encoders.bounds.decomposition import solve_with_task_bound
from encoders.bounds.relaxation import _displacement_lp, reach_table
from encoders.encoding.encoder import encode
from encoders.encoding.problem import EncoderOptions
from encoders.solvers.backends import SolveSettings, get_backend
from encoders.solvers.highs_lp import Lp
from mission_server.planning.planner import PlanSettings, plan_result
from mission_server.planning.scenario import load_scenario
from mission_server.simulation.bench import _first_of_prove
from tests.test_bounds import DI_VEHICLE, _scenario


def _reach_by_full_lp(vehicle, steps: int) -> np.ndarray:
    """The reach table the slow way: the whole trajectory LP, both signs, every k."""
    X, A, lo, hi, lb, ub = _displacement_lp(vehicle, steps)
    n_cols = A.shape[1]
    ix, iy = vehicle.position_index
    lp = Lp(np.zeros(n_cols), sp.csr_matrix(A), lo, hi, lb, ub)
    r = np.zeros((2, steps + 1))
    for axis, a in enumerate((ix, iy)):
        for k in range(1, steps + 1):
            vals = []
            for sign in (1.0, -1.0):
                c = np.zeros(n_cols)
                c[X[k, a]] = -sign
                lp.set_cost(c)
                status, val, _ = lp.solve()
                vals.append(-val if status == "optimal" else math.inf)
            r[axis, k] = max(vals)
    return np.maximum.accumulate(r, axis=1)


LINEAR = """name: lin
dt: 0.5
horizon: 6
workspace:
  polygon: [[0, 0], [5, 0], [5, 5], [0, 5]]
vehicle:
  model: linear
  # x and y double integrators coupled through the input matrix; asymmetric bounds
  A: [[1, 0, 0.5, 0], [0, 1, 0, 0.5], [0, 0, 1, 0], [0, 0, 0, 1]]
  B: [[0.125, 0], [0, 0.125], [0.5, 0.2], [0, 0.5]]
  position: [0, 1]
  initial_state: [0.5, 0.5, 0, 0]
  state_bounds: [null, null, [-0.5, 2.0], [-1.0, 1.0]]
  input_bounds: [[-1.0, 0.5], [-2.0, 2.0]]
cost:
  input_l1: [1.0, 1.0]
regions:
  A: {polygon: [[3.5, 0.5], [4.5, 0.5], [4.5, 1.5], [3.5, 1.5]]}
spec: "F A"
"""


def test_reach_table_shortcuts_agree_with_the_full_lp(tmp_path):
    """Asymmetric bounds (the minus sign is needed) and a coupled input: the block and sign
    shortcuts give the table of the plain LP, for every k."""
    path = tmp_path / "lin.yaml"
    path.write_text(LINEAR)
    vehicle = load_scenario(str(path)).vehicle
    fast = reach_table(vehicle, 6)
    slow = _reach_by_full_lp(vehicle, 6)
    assert fast == pytest.approx(slow, abs=1e-7)
    # asymmetric velocity bounds: the x reach is set by the larger side (2 m/s), not by 0.5
    assert fast[0, 1] > 0.5 * 0.5 + 1e-6
    # the cached copy is a copy: a caller that writes to it does not change the next answer
    fast[:] = -1.0
    assert reach_table(vehicle, 6) == pytest.approx(slow, abs=1e-7)


def test_reach_table_quadrotor_matches_the_full_lp():
    sc = load_scenario("mission_server/scenarios/ws1-quadrotor-phi1.yaml")
    assert reach_table(sc.vehicle, 8) == pytest.approx(_reach_by_full_lp(sc.vehicle, 8), abs=1e-7)


def test_bench_first_plan_of_a_proving_run_is_checked_and_timed():
    """The bench's "first verified plan" with the task bound is the decomposition's own first
    plan: verified by the same check, no later than the proven optimum."""
    sc = load_scenario("mission_server/scenarios/ws1-double_integrator-phi1.yaml")
    settings = PlanSettings(time_limit=60)
    enc = encode(sc.problem(), EncoderOptions(task_bound="prove"))
    res, tb = solve_with_task_bound(enc, get_backend("scip"), SolveSettings(time_limit=60, relative_gap=0.01))
    assert tb is not None and res.status == "optimal"
    full = plan_result(sc, settings, enc, res, sc.horizon)
    first = _first_of_prove(sc, settings, enc, full, res)
    assert first is not None and first.verified
    assert 0 < first.solve_time <= res.solve_time
    assert first.objective == pytest.approx(enc.model.objective_value(res.first_x))
    # a run that kept no first plan (it came from the full MILP) gets a separate solve
    res.first_x = None
    assert _first_of_prove(sc, settings, enc, full, res) is None


ROTATED = """  A: {polygon: [[3.5, 0.5], [4.5, 0.5], [4.5, 1.5], [3.5, 1.5]]}
  B: {polygon: [[3.5, 3.5], [4.5, 3.5], [4.5, 4.5], [3.5, 4.5]]}
  D: {polygon: [[1.0, 3.0], [1.8, 3.8], [1.0, 4.6], [0.2, 3.8]]}
"""


@pytest.mark.parametrize("spec", ["F G[0,1] A & F G[0,1] B", "F G[0,1] A & F D & (!B U A)"])
def test_column_bound_mode_gives_the_row_mode_bound(tmp_path, monkeypatch, spec):
    """Axis-aligned dwell boxes become bounds of the position columns: the same LPs, so the
    same bound and relaxed optimum as the dwell rows (forced by declaring no face
    axis-aligned); with the diamond D the row mode is used by itself."""
    import encoders.bounds.relaxation as relaxation
    import encoders.bounds.search as bounds

    sc = _scenario(tmp_path, "axis", ROTATED, spec, 14)
    problem = sc.problem()
    relax = relaxation.task_relaxation(problem)
    axis = relaxation.BoxLp(relax).axis
    assert axis == ("D" not in spec)
    fast = bounds.task_bound(problem, gap=1e-6)
    monkeypatch.setattr(relaxation, "_axis_faces", lambda H: None)
    assert not relaxation.BoxLp(relax).axis
    rows = bounds.task_bound(problem, gap=1e-6)
    assert fast.status == rows.status == "optimal"
    assert fast.bound == pytest.approx(rows.bound, rel=1e-6, abs=1e-9)
    assert fast.relaxed_objective == pytest.approx(rows.relaxed_objective, rel=1e-6, abs=1e-9)


WALLED = """  A: {polygon: [[3.5, 0.5], [4.5, 0.5], [4.5, 1.5], [3.5, 1.5]]}
  B: {polygon: [[3.5, 3.5], [4.5, 3.5], [4.5, 4.5], [3.5, 4.5]]}
  W: {polygon: [[2.5, 2.2], [5.0, 2.2], [5.0, 2.6], [2.5, 2.6]]}
"""


def _walled(tmp_path):
    """A and B on either side of the thin wall W (16 steps of the test double integrator)."""
    sc = _scenario(tmp_path, "walled", WALLED, "F G[0,1] A & F G[0,1] B & G !W", 16)
    return sc.problem()


def test_obstacle_branching_gives_up_after_its_time_with_the_obstacle_free_trajectory(tmp_path):
    """The wall W is in the way of the obstacle-free best trajectory: with no time left for
    obstacle branching the search stops at once with a valid bound (status limit) and that
    trajectory's starts for the restriction, without claiming a relaxed optimum."""
    import encoders.bounds.search as bounds

    problem = _walled(tmp_path)
    full = bounds.task_bound(problem, gap=1e-6, obstacles=True)
    free = bounds.task_bound(problem, gap=1e-6, obstacles=False)
    cut = bounds.task_bound(problem, gap=1e-6, obstacles=True, obstacle_time=1e-9)
    assert full.status == "optimal" and free.status == "optimal"
    assert full.bound > free.bound * (1 + 1e-4)  # the wall costs something
    assert cut.status == "limit" and cut.relaxed_objective is None
    assert cut.starts is not None and cut.states is not None
    assert free.bound * (1 - 1e-6) <= cut.bound <= full.bound * (1 + 1e-6)
    with pytest.raises(ValueError, match="obstacle_time"):
        bounds.task_bound(problem, obstacles=True, obstacle_time=0)


def test_the_trajectory_at_given_starts_passes_the_obstacles(tmp_path):
    """trajectory_at_starts: at the optimal starts of the relaxation with obstacles, the
    relaxation's optimum at those starts is that optimum (same value and starts, its bound
    no higher); at the obstacle-free trajectory's starts, either no trajectory past the wall
    or one that costs at least the bound of the search that stopped there; and the number of
    starts must match the tasks."""
    import encoders.bounds.search as bounds

    problem = _walled(tmp_path)
    full = bounds.task_bound(problem, gap=0.0, obstacles=True)
    at = bounds.trajectory_at_starts(problem, full.starts)
    assert at.status == "optimal" and at.starts == full.starts
    assert at.relaxed_objective == pytest.approx(full.relaxed_objective, rel=1e-6)
    assert at.bound <= at.relaxed_objective + 1e-9
    cut = bounds.task_bound(problem, gap=1e-6, obstacles=True, obstacle_time=1e-9)
    there = bounds.trajectory_at_starts(problem, cut.starts)
    assert there.relaxed_objective is None or there.relaxed_objective >= cut.bound - 1e-9
    with pytest.raises(ValueError, match="dwell starts"):
        bounds.trajectory_at_starts(problem, full.starts[:1])


@pytest.mark.slow
def test_segment_branching_bound_is_below_the_exact_optimum(tmp_path):
    """Thin walls the vehicle could jump between two samples (0.2 m thick, 1 m per step at
    full speed) and a moving obstacle: the bound with obstacle branching on segments stays
    below the exact MILP optimum (which keeps the segments clear) and above the obstacle-free
    bound, on random instances."""
    import encoders.bounds.search as bounds

    rng = np.random.default_rng(11)
    checked = tighter = 0
    for k in range(8):
        (ax, ay), (bx, by) = rng.uniform(0.3, 3.7, size=(2, 2))
        wy = rng.uniform(1.8, 3.0)
        regs = (f"  A: {{polygon: [[{ax:.3f}, {ay:.3f}], [{ax + 1:.3f}, {ay:.3f}], "
                f"[{ax + 1:.3f}, {ay + 1:.3f}], [{ax:.3f}, {ay + 1:.3f}]]}}\n"
                f"  B: {{polygon: [[{bx:.3f}, {by:.3f}], [{bx + 1:.3f}, {by:.3f}], "
                f"[{bx + 1:.3f}, {by + 1:.3f}], [{bx:.3f}, {by + 1:.3f}]]}}\n"
                f"  W: {{polygon: [[0.0, {wy:.3f}], [3.8, {wy:.3f}], [3.8, {wy + 0.2:.3f}], [0.0, {wy + 0.2:.3f}]]}}\n"
                "  M: {polygon: [[5.0, 0.0], [5.6, 0.0], [5.6, 0.6], [5.0, 0.6]], velocity: [-0.5, 0.3]}\n")
        sc = _scenario(tmp_path, f"seg{k}", regs, "F G[0,1] A & F G[0,1] B & G !(W | M)", 20,
                       vehicle=DI_VEHICLE.replace("{x: 0.5, y: 0.5}", "{x: 4.5, y: 0.5}"))
        if any(sc.regions["W"].polygon.intersects(sc.regions[r].polygon) for r in "AB"):
            continue
        problem = sc.problem()
        enc = encode(problem, EncoderOptions())
        exact = get_backend("scip").solve(enc.model, SolveSettings(time_limit=40, relative_gap=1e-6, threads=1))
        seg = bounds.task_bound(problem, gap=0.0, time_limit=20, obstacles=True, obstacle_time=20)
        free = bounds.task_bound(problem, gap=0.0, time_limit=20)
        # the sides at the encoding's clearance: between the two, and still below the optimum
        clear = bounds.task_bound(problem, gap=0.0, time_limit=20, obstacle_time=20,
                                  **bounds.encoding_options(enc.options))
        if exact.status == "infeasible":
            continue
        assert exact.status == "optimal", (k, exact.status)
        assert clear.bound <= exact.objective + 1e-6 * max(1.0, exact.objective)
        assert clear.bound >= seg.bound - 1e-6 * max(1.0, seg.bound)
        assert seg.bound >= free.bound - 1e-6 * max(1.0, free.bound)
        checked += 1
        tighter += seg.bound > free.bound * (1 + 1e-3)
    assert checked >= 2
    assert tighter >= 1  # the walls cost something on some instance: the branching was used


def test_a_search_resumed_ends_where_one_run_ends(tmp_path):
    """TaskBoundSearch.run in slices: the bound never falls between slices and the search
    ends at the one-run answer (the same tree, the same order)."""
    import encoders.bounds.search as bounds

    problem = _walled(tmp_path)
    once = bounds.task_bound(problem, gap=1e-6, obstacles=True, time_limit=60)
    search = bounds.TaskBoundSearch(problem, gap=1e-6, obstacles=True)
    first = search.run(60, obstacle_time=1e-9)  # stops at the first obstacle-free trajectory
    assert first.status == "limit" and first.relaxed_objective is None
    seen = [first.bound]
    for _ in range(10_000):
        tb = search.run(0.02, obstacle_time=math.inf)
        seen.append(tb.bound)
        if tb.status == "optimal":
            break
    assert tb.status == "optimal"
    assert all(b2 >= b1 - 1e-12 for b1, b2 in zip(seen, seen[1:]))
    assert tb.bound == pytest.approx(once.bound, rel=1e-9)
    assert tb.relaxed_objective == pytest.approx(once.relaxed_objective, rel=1e-9)
    assert search.run(1.0) is tb  # ended: the same answer again
    with pytest.raises(ValueError, match="time_limit"):
        search.run(0)


def test_the_decomposition_reports_progress_on_one_clock(tmp_path, monkeypatch):
    """Progress reports of a proving run: one clock (elapsed never goes back), every bound
    valid (at most the proven optimum), the incumbent the cost of a plan once one exists."""
    problem = _walled(tmp_path)
    enc = encode(problem, EncoderOptions(task_bound="prove"))
    seen = []
    import encoders.bounds.search as bounds

    real = bounds.TaskBoundSearch.__init__

    def eager(self, *a, **k):  # report at every node, so that even this small search reports
        real(self, *a, **k)
        self.progress_every = 0.0

    monkeypatch.setattr(bounds.TaskBoundSearch, "__init__", eager)
    res, tb = solve_with_task_bound(enc, get_backend("scip"),
                                    SolveSettings(time_limit=60, relative_gap=0.01, progress=seen.append))
    assert res.status == "optimal" and len(seen) >= 2
    assert all(b.elapsed >= a.elapsed for a, b in zip(seen, seen[1:]))
    assert all(p.bound is None or p.bound <= res.objective + 1e-9 for p in seen)
    assert seen[-1].incumbent == pytest.approx(res.objective)


def test_the_block_lp_memo_changes_nothing_but_the_time(tmp_path, monkeypatch):
    """Block LPs whose bounds were seen before come from the memo: the search gives the same
    bound and relaxed optimum with the memo as without it (MEMO_BYTES 0 keeps nothing), and the
    memo was used."""
    import encoders.bounds.block_lp as block_lp
    import encoders.bounds.search as bounds

    problem = _walled(tmp_path)
    kw = dict(gap=1e-6, time_limit=60, obstacles=True, clearance=1e-3)
    search = bounds.TaskBoundSearch(problem, **{k: v for k, v in kw.items() if k != "time_limit"})
    with_memo = search.run(60, obstacle_time=60)
    assert search.rel.lp.memo.hits > 0
    monkeypatch.setattr(block_lp, "MEMO_BYTES", 0)
    bare = bounds.TaskBoundSearch(problem, **{k: v for k, v in kw.items() if k != "time_limit"})
    without = bare.run(60, obstacle_time=60)
    assert bare.rel.lp.memo.hits == 0
    assert with_memo.status == without.status == "optimal"
    assert with_memo.bound == pytest.approx(without.bound, rel=1e-9)
    assert with_memo.relaxed_objective == pytest.approx(without.relaxed_objective, rel=1e-9)


def test_a_face_beyond_the_workspace_at_the_clearance_is_no_way_around(tmp_path):
    """The wall W runs from the workspace's edge: with clearance 0 the relaxation may slip
    along the edge (on W's face, which the encoding forbids), with the encoding's clearance it
    may not, and the bound rises to the MILP's optimum (proven by it, within 0.1 %)."""
    import encoders.bounds.search as bounds

    problem = _walled(tmp_path)
    enc = encode(problem, EncoderOptions())
    exact = get_backend("scip").solve(enc.model, SolveSettings(time_limit=60, relative_gap=1e-6, threads=1))
    loose = bounds.task_bound(problem, gap=1e-6, obstacles=True, obstacle_time=60)
    tight = bounds.task_bound(problem, gap=1e-6, obstacle_time=60, **bounds.encoding_options(enc.options))
    assert exact.status == "optimal"
    assert loose.bound < tight.bound <= exact.objective + 1e-6 * max(1.0, exact.objective)
    assert tight.bound >= exact.objective * (1 - 1e-3)
    with pytest.raises(ValueError, match="clearance"):
        bounds.TaskBoundSearch(problem, obstacles=True, clearance=-1.0)


def test_the_open_boxes_are_capped_by_memory(tmp_path, monkeypatch):
    """With room for few open boxes the search stops early with status limit and a bound that
    is still valid (at most the full search's)."""
    import encoders.bounds.search as bounds

    problem = _walled(tmp_path)
    full = bounds.task_bound(problem, gap=1e-6, obstacles=True, clearance=1e-3, obstacle_time=60)
    monkeypatch.setattr(bounds, "OPEN_BYTES", 0)  # the floor: 100 open boxes
    search = bounds.TaskBoundSearch(problem, gap=1e-6, obstacles=True, clearance=1e-3)
    assert search.open_limit == 100
    search.open_limit = 3
    capped = search.run(60)
    assert full.status == "optimal" and capped.status == "limit"
    assert capped.bound <= full.bound * (1 + 1e-9)
