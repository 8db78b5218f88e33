"""The reach table's shortcuts (one LP block, one sign) and the bench's first plan of a proving run."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp

from encoders.backends import SolveSettings, get_backend
from encoders.bounds import _Lp, _Rows, _trajectory_rows, reach_table
from encoders.encoder import encode
from encoders.problem import EncoderOptions
from encoders.task_decomposition import solve_with_task_bound
from mission_server.bench import _first_of_prove
from mission_server.planner import PlanSettings, _problem, _result
from mission_server.scenario import load_scenario


def _reach_by_full_lp(vehicle, steps: int) -> np.ndarray:
    """The reach table the slow way: the whole trajectory LP, both signs, every k."""
    rows = _Rows()
    X, U, lb, ub, n_cols = _trajectory_rows(vehicle, steps, rows, None)
    ix, iy = vehicle.position_index
    for a in (ix, iy):
        lb[X[:, a]] = -np.inf
        ub[X[:, a]] = np.inf
        lb[X[0, a]] = ub[X[0, a]] = 0.0
    A, lo, hi = rows.matrix(n_cols)
    lp = _Lp(np.zeros(n_cols), sp.csr_matrix(A), lo, hi, lb, ub)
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
    enc = encode(_problem(sc, sc.horizon), EncoderOptions(task_bound="prove"))
    res, tb = solve_with_task_bound(enc, get_backend("scip"), SolveSettings(time_limit=60, relative_gap=0.01))
    assert tb is not None and res.status == "optimal"
    full = _result(sc, settings, enc, res, sc.horizon)
    first = _first_of_prove(sc, settings, enc, full, res)
    assert first is not None and first.verified
    assert 0 < first.solve_time <= res.solve_time
    assert first.objective == pytest.approx(enc.model.objective_value(res.first_x))
    # a run that kept no first plan (it came from the full MILP) gets a separate solve
    res.first_x = None
    assert _first_of_prove(sc, settings, enc, full, res) is None
