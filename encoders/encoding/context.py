"""The parts of the MILP that every temporal encoding shares.

Given a :class:`~encoders.encoding.problem.PlanningProblem` over the planned samples s = start..end
(W = end - start steps), :class:`ModelContext` creates

* states X[s] (s = start..end) and inputs U[s] (s = start..end-1), with the model's bounds,
  X[start] fixed to the initial state, positions also kept in the workspace's bounding box and
  in the reachable box of their step;
* the dynamics X[s+1] = A X[s] + B U[s] + c (for the exact unicycle instead its arc lattice,
  :mod:`encoders.encoding.arc_lattice`, which also writes its cost). For a piecewise-affine model (the car) a binary
  mu[s, k] per reachable mode, sum_k mu[s, k] = 1, selects the mode: the selector state lies in
  the mode's interval, lo_k mu_k summed <= theta <= hi_k mu_k summed, and the dynamics of mode
  k hold when mu[s, k] = 1 (big-M on each state row, M from the reachable boxes);
* the cost sum_s w . |U[s]| with |U| >= U, |U| >= -U (an input whose lower bound is >= 0 is its
  own absolute value and needs no extra variable);
* the workspace, H p(s) <= k at every planned sample, and the optional loop p(end) = p(0);

and offers the building blocks of the temporal encodings: the enabled halfspace
"e = 1 implies a . p(t) <= b" as a big-M row with M = max over the reachable box of
a . p - b (rows that the box makes redundant are not emitted), and forbidding "e <= 0".
"""

from __future__ import annotations

import numpy as np

from encoders.encoding.arc_lattice import ArcLattice, is_arc_model, unicycle_boxes
from encoders.encoding.problem import EncoderOptions, EncodingError, PlanningProblem
from encoders.encoding.reachability import reachable_boxes
from encoders.milp.linarray import LinArray
from encoders.milp.model import MilpModel
from vehicles.quanta import integer_quanta

#: metres: rows that keep the vehicle *inside* a polygon are tightened by this much, so that a
#: solution within the solvers' feasibility tolerance (about 1e-6) is still inside by the
#: monitor's boundary tolerance (1e-7)
SOLVER_MARGIN = 1e-5


class ModelContext:
    """Variables, dynamics, cost and workspace of a planning problem, plus row helpers."""

    def __init__(self, problem: PlanningProblem, options: EncoderOptions, name: str = "plan"):
        problem.validate()
        self.problem = problem
        self.options = options
        self.model = MilpModel(name=name)
        self.vehicle = problem.vehicle
        self.dt = problem.dt
        self.start = problem.start
        self.end = problem.end
        self.horizon = problem.horizon
        self.infeasible_reasons: list[str] = []
        self.lattice: ArcLattice | None = None  # the exact unicycle's motions, when it is the vehicle
        self._setup_boxes()
        self._add_states()
        self._add_dynamics()
        self._add_cost()
        self._add_workspace()
        self._add_loop()
        self._add_terminal()

    # ------------------------------------------------------------------ boxes
    def _setup_boxes(self) -> None:
        v = self.vehicle
        ws = self.problem.workspace
        pos_box = None
        if ws is not None:
            x0, y0, x1, y1 = ws.polygon.bounds
            pos_box = (np.array([x0, y0]), np.array([x1, y1]))
        steps = self.end - self.start
        x_init = np.asarray(self.problem.initial_state, dtype=float)
        if is_arc_model(v):
            lo, hi = unicycle_boxes(v, x_init, steps, pos_box)
        elif self.options.reachability:
            lo, hi = reachable_boxes(v, x_init, steps, pos_box)
        else:
            lo = np.tile(v.state_lower, (steps + 1, 1))
            hi = np.tile(v.state_upper, (steps + 1, 1))
            lo[0] = hi[0] = x_init
            if pos_box is not None:
                for j, axis in enumerate(v.position_index):
                    lo[1:, axis] = np.maximum(lo[1:, axis], pos_box[0][j])
                    hi[1:, axis] = np.minimum(hi[1:, axis], pos_box[1][j])
        self.state_lo, self.state_hi = lo, hi
        ix, iy = v.position_index
        self.pos_lo = lo[:, [ix, iy]]
        self.pos_hi = hi[:, [ix, iy]]
        if not np.all(np.isfinite(self.pos_lo[1:])) or not np.all(np.isfinite(self.pos_hi[1:])):
            raise EncodingError(
                "the position is unbounded: give the scenario a workspace polygon (or state "
                "bounds) so that big-M constants exist"
            )

    # ------------------------------------------------------------- variables
    def _add_states(self) -> None:
        v = self.vehicle
        W = self.end - self.start
        self.X = self.model.add_variables((W + 1, v.n_states), self.state_lo, self.state_hi, name="x")
        ul = np.tile(v.input_lower, (W, 1))
        uu = np.tile(v.input_upper, (W, 1))
        self.U = self.model.add_variables((W, v.n_inputs), ul, uu, name="u")
        quanta = integer_quanta(v)
        self.input_quanta = None
        if quanta is not None:
            q_x, q_u = quanta
            self.model.set_quanta(self.X, np.tile(q_x, (W + 1, 1)))
            self.model.set_quanta(self.U, np.tile(q_u, (W, 1)))
            self.input_quanta = q_u

    def position_cols(self, times: np.ndarray) -> np.ndarray:
        """Variable indices (T, 2) of the position at the planned samples ``times``."""
        ix, iy = self.vehicle.position_index
        rel = np.asarray(times, dtype=np.int64) - self.start
        return self.X[rel][:, [ix, iy]]

    def position_box(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rel = np.asarray(times, dtype=np.int64) - self.start
        return self.pos_lo[rel], self.pos_hi[rel]

    # -------------------------------------------------------------- dynamics
    def _add_dynamics(self) -> None:
        v = self.vehicle
        W = self.end - self.start
        if W == 0:
            self.mode_vars = None
            return
        if is_arc_model(v):
            self.mode_vars = None
            self.lattice = ArcLattice(self, SOLVER_MARGIN)
            return
        if v.is_lti:
            self._affine_rows(np.arange(W), v.modes[0], None)
            self.mode_vars = None
            return
        s = v.mode_state
        lo_t = self.state_lo[:-1, s]
        hi_t = self.state_hi[:-1, s]
        reachable = (v.mode_upper[None, :] >= lo_t[:, None]) & (v.mode_lower[None, :] <= hi_t[:, None])
        self.mode_vars = np.full((W, v.n_modes), -1, dtype=np.int64)
        single = reachable.sum(axis=1) == 1
        for k, mode in enumerate(v.modes):
            steps = np.flatnonzero(reachable[:, k] & single)
            if steps.size:
                self._affine_rows(steps, mode, None)
        multi_steps = np.flatnonzero(~single)
        if multi_steps.size == 0:
            return
        for k in range(v.n_modes):
            steps = multi_steps[reachable[multi_steps, k]]
            if steps.size:
                self.mode_vars[steps, k] = self.model.add_binaries(steps.size, name=f"mode{k}")
        mv = self.mode_vars[multi_steps]
        has = mv >= 0
        cols = np.where(has, mv, 0)
        # exactly one mode per step
        self.model.add_rows(cols, has.astype(float), 1.0, 1.0, name="mode_one")
        lower = np.where(has, np.maximum(v.mode_lower[None, :], lo_t[multi_steps, None]), 0.0)
        upper = np.where(has, np.minimum(v.mode_upper[None, :], hi_t[multi_steps, None]), 0.0)
        if self.options.mode_hull and self.options.encoding != "paper":
            self._hull_dynamics(multi_steps, has, cols, lower, upper)
            return
        # big-M: the selector state inside the chosen interval, the chosen mode's dynamics
        theta = self.X[multi_steps, s][:, None]
        ones = np.ones_like(theta, dtype=float)
        self.model.add_rows(np.hstack([theta, cols]), np.hstack([ones, -lower]), lo=0.0, name="mode_lower")
        self.model.add_rows(np.hstack([theta, cols]), np.hstack([ones, -upper]), hi=0.0, name="mode_upper")
        for k, mode in enumerate(v.modes):
            steps = multi_steps[has[:, k]]
            if steps.size:
                self._affine_rows(steps, mode, self.mode_vars[steps, k])

    def _hull_dynamics(self, steps, has, mode_cols, lower, upper) -> None:
        """Convex-hull (disaggregated) form of the piecewise-affine step at ``steps``.

        Only the variables whose coefficients differ between modes (for the car: theta and the
        speed) are split into one copy per mode, v = sum_k v^k, with v^k in mu_k [lo_k, hi_k]
        (for the selector state, [lo_k, hi_k] is mode k's interval): then
        x(s+1) = A0 x_rest + sum_k (A_k x^k + B_k u^k + c_k mu_k) describes exactly the convex
        hull of the union of the modes' graphs, with no big-M at all.
        """
        v = self.vehicle
        n, m = v.n_states, v.n_inputs
        A = np.stack([md.A for md in v.modes])
        B = np.stack([md.B for md in v.modes])
        C = np.stack([md.c for md in v.modes])
        var_x = np.flatnonzero(np.any(np.abs(A - A[:1]) > 1e-12, axis=(0, 1)))
        var_u = np.flatnonzero(np.any(np.abs(B - B[:1]) > 1e-12, axis=(0, 1)))
        if v.mode_state not in var_x:
            var_x = np.union1d(var_x, [v.mode_state])
        T, K = has.shape
        cols_list = [self.X[steps + 1][:, :, None]]  # (T, n, 1)
        coef_list = [np.ones((T, n, 1))]
        fixed_x = np.setdiff1d(np.arange(n), var_x)
        fixed_u = np.setdiff1d(np.arange(m), var_u)
        cols_list.append(np.broadcast_to(self.X[steps][:, fixed_x][:, None, :], (T, n, fixed_x.size)))
        coef_list.append(np.broadcast_to(-A[0][:, fixed_x][None], (T, n, fixed_x.size)))
        cols_list.append(np.broadcast_to(self.U[steps][:, fixed_u][:, None, :], (T, n, fixed_u.size)))
        coef_list.append(np.broadcast_to(-B[0][:, fixed_u][None], (T, n, fixed_u.size)))
        hasf = has.astype(float)
        for which, idx, base, Mat, lo_all, hi_all in (
            ("x", var_x, self.X[steps], A, self.state_lo[steps], self.state_hi[steps]),
            ("u", var_u, self.U[steps], B,
             np.broadcast_to(v.input_lower, (T, m)), np.broadcast_to(v.input_upper, (T, m))),
        ):
            for j in idx:
                lo = np.broadcast_to(lo_all[:, j][:, None], (T, K)).copy()
                hi = np.broadcast_to(hi_all[:, j][:, None], (T, K)).copy()
                if which == "x" and j == v.mode_state:
                    lo, hi = lower, upper
                lo, hi = np.where(has, lo, 0.0), np.where(has, hi, 0.0)
                copies = self.model.add_variables(
                    (T, K), np.minimum(lo, 0.0), np.maximum(hi, 0.0), name=f"hull_{which}{j}"
                )
                # v = sum_k v^k
                self.model.add_rows(np.hstack([base[:, [j]], copies]), np.hstack([np.ones((T, 1)), -hasf]), 0.0, 0.0,
                                    name="hull_sum")
                # lo_k mu_k <= v^k <= hi_k mu_k
                self.model.add_rows(np.stack([copies.ravel(), mode_cols.ravel()], 1),
                                    np.stack([np.ones(T * K), -lo.ravel()], 1), lo=0.0, name="hull_lo")
                self.model.add_rows(np.stack([copies.ravel(), mode_cols.ravel()], 1),
                                    np.stack([np.ones(T * K), -hi.ravel()], 1), hi=0.0, name="hull_hi")
                cols_list.append(np.broadcast_to(copies[:, None, :], (T, n, K)))
                coef_list.append(-(Mat[:, :, j].T[None] * hasf[:, None, :]))
        cols_list.append(np.broadcast_to(mode_cols[:, None, :], (T, n, K)))
        coef_list.append(-(C.T[None] * hasf[:, None, :]))
        cols = np.concatenate(cols_list, axis=2).reshape(T * n, -1)
        coefs = np.concatenate(coef_list, axis=2).reshape(T * n, -1)
        self.model.add_rows(cols, coefs, 0.0, 0.0, name="hull_dynamics")

    def _affine_rows(self, steps: np.ndarray, mode, mu: np.ndarray | None) -> None:
        """X[s+1] = A X[s] + B U[s] + c at the given relative steps, enabled by mu if given.

        With mu, the rows are |X[s+1] - A X[s] - B U[s] - c| <= M (1 - mu), M per row from the
        interval bound of the residual over the reachable boxes.
        """
        v = self.vehicle
        n, m = v.n_states, v.n_inputs
        T = steps.size
        # row (s, r): X[s+1, r] - A[r] X[s] - B[r] U[s]
        cols = np.concatenate(
            [
                self.X[steps + 1][:, :, None],  # (T, n, 1)
                np.broadcast_to(self.X[steps][:, None, :], (T, n, n)),
                np.broadcast_to(self.U[steps][:, None, :], (T, n, m)),
            ],
            axis=2,
        ).reshape(T * n, 1 + n + m)
        coefs = np.concatenate(
            [np.ones((n, 1)), -mode.A, -mode.B], axis=1
        )
        coefs = np.broadcast_to(coefs, (T, n, 1 + n + m)).reshape(T * n, 1 + n + m)
        rhs = np.tile(mode.c, T)
        if mu is None:
            self.model.add_rows(cols, coefs, rhs, rhs, name="dynamics")
            return
        # residual bound: |X[s+1]| box minus the image box of (X[s], U[s])
        big = self._residual_bound(steps, mode)  # (T, n)
        big = np.minimum(big.reshape(-1), 1e6)
        mu_col = np.repeat(mu, n)[:, None]
        cols_m = np.hstack([cols, mu_col])
        self.model.add_rows(cols_m, np.hstack([coefs, big[:, None]]), hi=rhs + big, name="pwa_dyn_hi")
        self.model.add_rows(cols_m, np.hstack([coefs, -big[:, None]]), lo=rhs - big, name="pwa_dyn_lo")

    def _residual_bound(self, steps: np.ndarray, mode) -> np.ndarray:
        v = self.vehicle
        lo_x, hi_x = self.state_lo[steps], self.state_hi[steps]
        lo_n, hi_n = self.state_lo[steps + 1], self.state_hi[steps + 1]
        ul, uu = v.input_lower, v.input_upper
        mx, rx = (lo_x + hi_x) / 2, (hi_x - lo_x) / 2
        mu_, ru = (ul + uu) / 2, (uu - ul) / 2
        centre = mx @ mode.A.T + mu_ @ mode.B.T + mode.c
        radius = rx @ np.abs(mode.A).T + ru @ np.abs(mode.B).T
        img_lo, img_hi = centre - radius, centre + radius
        return np.maximum(hi_n - img_lo, img_hi - lo_n)

    # ------------------------------------------------------------------ cost
    def _add_cost(self) -> None:
        v = self.vehicle
        W = self.end - self.start
        w = self.problem.weights
        self.abs_U = None
        if W == 0:
            return
        if self.lattice is not None:
            self.lattice.add_cost(w)
            return
        nonneg = v.input_lower >= 0
        for j in np.flatnonzero(nonneg & (w != 0)):
            self.model.add_objective(self.U[:, j], w[j])
        need = np.flatnonzero(~nonneg & (w != 0))
        if need.size:
            bound = np.maximum(np.abs(v.input_lower[need]), np.abs(v.input_upper[need]))
            q = np.nan if self.input_quanta is None else self.input_quanta[need]
            S = self.model.add_variables(
                (W, need.size), 0.0, np.tile(bound, (W, 1)), name="abs_u", quantum=np.tile(q, (W, 1))
            )
            u = self.U[:, need]
            self.model.add_rows(np.stack([S.ravel(), u.ravel()], 1), np.array([[1.0, -1.0]]), lo=0.0, name="abs_pos")
            self.model.add_rows(np.stack([S.ravel(), u.ravel()], 1), np.array([[1.0, 1.0]]), lo=0.0, name="abs_neg")
            self.model.add_objective(S.ravel(), np.tile(w[need], W))
            self.abs_U = (need, S)

    # -------------------------------------------------------------- workspace
    def _add_workspace(self) -> None:
        ws = self.problem.workspace
        if ws is None or self.end == self.start:
            return
        (piece,) = ws.pieces  # the scenario loader guarantees a convex workspace
        times = np.arange(self.start + 1, self.end + 1)
        P = self.position_cols(times)
        F = piece.H.shape[0]
        cols = np.repeat(P, F, axis=0)
        coefs = np.tile(piece.H, (times.size, 1))
        self.model.add_rows(cols, coefs, hi=np.tile(piece.k - SOLVER_MARGIN, times.size), name="workspace")

    def _add_loop(self) -> None:
        p = self.problem
        if not p.loop or self.end < self.horizon:
            return
        if p.loop_position is not None:
            target = np.asarray(p.loop_position, dtype=float)
        elif p.start > 0:
            target = np.asarray(p.history, dtype=float)[0]
        else:
            ix, iy = self.vehicle.position_index
            target = np.asarray(p.initial_state, dtype=float)[[ix, iy]]
        P = self.position_cols(np.array([self.end]))[0]
        self.model.add_rows(P, np.ones(2), target, target, name="loop")

    def _add_terminal(self) -> None:
        p = self.problem
        if p.terminal_state is None or self.end == self.start:
            return
        target = np.asarray(p.terminal_state, dtype=float)
        fixed = np.flatnonzero(np.isfinite(target))  # NaN entries are free (e.g. "at rest, anywhere")
        if fixed.size:
            self.model.add_rows(self.X[-1][fixed], np.ones(fixed.size), target[fixed], target[fixed], name="terminal")

    # ---------------------------------------------------------- row helpers
    def enabled_halfspaces(
        self,
        times: np.ndarray,
        a: np.ndarray,
        b: np.ndarray,
        enable: LinArray,
        name: str,
    ) -> None:
        """Rows "enable[i] = 1 implies a[i] . p(times[i]) <= b[i]" (big-M, tightest M).

        M_i = max over the reachable box of a_i . p - b_i. Where M_i <= 0 the row always holds
        and is dropped; where the enable is the constant 1 the row is hard.
        """
        times = np.asarray(times, dtype=np.int64)
        if times.size == 0:
            return
        lo, hi = self.position_box(times)
        top = np.where(a > 0, a * hi, a * lo).sum(axis=1)
        big = top - b
        keep = big > 1e-9
        if not np.any(keep):
            return
        times, a, b, big = times[keep], a[keep], b[keep], big[keep]
        en = enable.take(keep)
        P = self.position_cols(times)
        # a . p + M * (sum coef * var) <= b + M (1 - const)
        hard = en.is_constant & (en.const >= 1.0)
        cols = np.hstack([P, en.cols])
        coefs = np.hstack([a, big[:, None] * en.coefs])
        rhs = b + big * (1.0 - en.const)
        rhs = np.where(hard, b, rhs)
        self.model.add_rows(cols, coefs, hi=rhs, name=name)

    def forbid(self, enable: LinArray, reason: str) -> None:
        """Rows enable[i] <= 0 (the subformula cannot hold there)."""
        if len(enable) == 0:
            return
        const_one = enable.is_constant & (enable.const > 0.5)
        if np.any(const_one):
            self.infeasible_reasons.append(reason)
        cols = enable.cols if enable.width else np.zeros((len(enable), 1), dtype=np.int64)
        coefs = enable.coefs if enable.width else np.zeros((len(enable), 1))
        self.model.add_rows(cols, coefs, hi=-enable.const, name="forbid")

    def selector(self, count: int, enable: LinArray, index: np.ndarray, name: str) -> np.ndarray:
        """Binaries d[j] (j < count) choosing among the options of entry index[j]:

        for each entry i: sum over its options of d >= enable[i] and <= 1.
        """
        d = self.model.add_binaries(count, name=name)
        order = np.argsort(index, kind="stable")
        idx_sorted = index[order]
        entries, starts = np.unique(idx_sorted, return_index=True)
        width = np.diff(np.append(starts, count)).max()
        grid = np.full((entries.size, width), -1, dtype=np.int64)
        pos = np.arange(count) - np.repeat(starts, np.diff(np.append(starts, count)))
        grid[np.searchsorted(entries, idx_sorted), pos] = d[order]
        has = grid >= 0
        cols = np.where(has, grid, 0)
        coefs = has.astype(float)
        self.model.add_rows(cols, coefs, hi=1.0, name=name + "_atmost1")
        en = enable.take(entries)
        self.model.add_rows(np.hstack([cols, en.cols]), np.hstack([coefs, -en.coefs]), lo=en.const,
                            name=name + "_cover")
        return d

