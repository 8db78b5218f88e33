"""The mirror symmetry of the task relaxation (encoders/bounds/symmetry.py): found where the
relaxation is symmetric, not found where it is not, and the bound with the order it allows is
the bound without it (no region dropped) or below the exact MILP optimum (a moving one
dropped)."""

from __future__ import annotations

import numpy as np
import pytest

from encoders.bounds.relaxation import task_relaxation
from encoders.bounds.search import TaskBoundSearch
from encoders.bounds.symmetry import find_mirror
from encoders.encoding.encoder import encode
from encoders.encoding.problem import EncoderOptions
from encoders.encoding.safety import always_avoided
from encoders.mtl.nnf import to_nnf
from encoders.solvers.backends import SolveSettings, get_backend
from tests.test_bounds import DI_VEHICLE, _scenario

CENTRED = DI_VEHICLE.replace("{x: 0.5, y: 0.5}", "{x: 2.5, y: 0.5}")


def _box(name: str, x0: float, y0: float, x1: float, y1: float, velocity=None) -> str:
    vel = f", velocity: [{velocity[0]}, {velocity[1]}]" if velocity is not None else ""
    return (f"  {name}: {{polygon: [[{x0:.3f}, {y0:.3f}], [{x1:.3f}, {y0:.3f}], [{x1:.3f}, {y1:.3f}], "
            f"[{x0:.3f}, {y1:.3f}]]{vel}}}\n")


def _mirrored(tmp_path, name: str, ax: float, ay: float, oh: float, spec: str, vehicle: str = CENTRED,
              moving=(-0.4, 0.3)):
    """A and its mirror image B about x = 2.5, the symmetric obstacle O between them and the
    start, the moving M (no mirror image)."""
    regs = (_box("A", ax, ay, ax + 1.0, ay + 1.0) + _box("B", 4.0 - ax, ay, 5.0 - ax, ay + 1.0)
            + _box("O", 1.8, 1.6, 3.2, 1.6 + oh) + _box("M", 4.2, 0.0, 4.8, 0.6, moving))
    sc = _scenario(tmp_path, name, regs, spec, 16, vehicle=vehicle)
    return sc.problem()


def _mirror(problem):
    return find_mirror(task_relaxation(problem), always_avoided(to_nnf(problem.spec), problem.dt, problem.horizon))


def test_the_mirror_of_a_symmetric_relaxation_is_found_and_the_asymmetric_is_refused(tmp_path):
    spec = "F G[0,1] A & F G[0,1] B & G !(O | M)"
    m = _mirror(_mirrored(tmp_path, "sym", 0.4, 3.0, 0.5, spec))
    assert m is not None and m.axis == 0 and m.line == pytest.approx(2.5)
    assert m.tasks == (1, 0) and m.order == (0, 1, 3) and m.dropped == ("M",)
    # the start off the line, an obstacle without an image, tasks of other windows, an
    # asymmetric input bound: no mirror
    off = CENTRED.replace("{x: 2.5, y: 0.5}", "{x: 2.4, y: 0.5}")
    assert _mirror(_mirrored(tmp_path, "shifted", 0.4, 3.0, 0.5, spec, vehicle=off)) is None
    assert _mirror(_mirrored(tmp_path, "static", 0.4, 3.0, 0.5, spec, moving=(0, 0))) is None
    assert _mirror(_mirrored(tmp_path, "window", 0.4, 3.0, 0.5, "F[0,5] G[0,1] A & F G[0,1] B & G !O")) is None
    assert _mirror(_mirrored(tmp_path, "lopsided", 0.4, 3.0, 0.5, spec, vehicle=_linear([-2.0, 1.5]))) is None
    assert _mirror(_mirrored(tmp_path, "even", 0.4, 3.0, 0.5, spec, vehicle=_linear([-2.0, 2.0]))) is not None


def _linear(ax_bounds) -> str:
    """The test double integrator as a ``linear`` model, with the given bounds of ax."""
    return ("vehicle:\n  model: linear\n  initial_state: [2.5, 0.5, 0.0, 0.0]\n"
            "  A: [[1, 0, 0.5, 0], [0, 1, 0, 0.5], [0, 0, 1, 0], [0, 0, 0, 1]]\n"
            "  B: [[0.125, 0], [0, 0.125], [0.5, 0], [0, 0.5]]\n  position: [0, 1]\n"
            "  state_bounds: [null, null, [-2, 2], [-2, 2]]\n"
            f"  input_bounds: [[{ax_bounds[0]}, {ax_bounds[1]}], [-2, 2]]\n"
            "cost:\n  input_l1: [1.0, 1.0]\n")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_mirror_order_keeps_the_bound(tmp_path, seed):
    """Symmetric instances: with the static obstacle only, the bound with the mirror order is
    the bound without it, from fewer boxes; with the moving M (dropped for the symmetry), it is
    at most the exact MILP optimum."""
    rng = np.random.default_rng(seed)
    ax, ay, oh = rng.uniform(0.1, 1.2), rng.uniform(2.6, 3.8), rng.uniform(0.3, 0.9)
    static = _mirrored(tmp_path, f"s{seed}", ax, ay, oh, "F G[0,1] A & F G[0,1] B & G !O")
    kw = dict(gap=0.0, obstacles=True, clearance=1e-3)
    sym = TaskBoundSearch(static, **kw)
    plain = TaskBoundSearch(static, symmetry=False, **kw)
    assert sym.mirror is not None and plain.mirror is None
    a, b = sym.run(60, obstacle_time=60), plain.run(60, obstacle_time=60)
    assert a.status == b.status == "optimal"
    assert a.bound == pytest.approx(b.bound, rel=1e-7)
    assert a.nodes <= b.nodes
    moving = _mirrored(tmp_path, f"m{seed}", ax, ay, oh, "F G[0,1] A & F G[0,1] B & G !(O | M)")
    search = TaskBoundSearch(moving, **kw)
    assert search.mirror is not None and search.mirror.dropped == ("M",)
    assert any("M" in d for d in search.run(60, obstacle_time=60).dropped)
    enc = encode(moving, EncoderOptions())
    exact = get_backend("scip").solve(enc.model, SolveSettings(time_limit=60, relative_gap=1e-6, threads=1))
    assert exact.status == "optimal"
    assert search.done.bound <= exact.objective + 1e-6 * max(1.0, exact.objective)
