"""Negation normal form, exact under FORMAT.md's finite-trace semantics (samples 0..N).

``to_nnf(f)`` returns a formula equivalent to ``f`` at every sample t = 0..N (Boolean
*and* robustness values are preserved) in which

* ``Not`` appears only directly above an ``Atom``;
* ``Implies`` is gone (``p -> q = !p | q``);
* ``And`` / ``Or`` are flattened and constants are folded by the exact rules
  below (``true & p = p``, ``false | p = p``, ``true | p = true`` ...);
* ``F`` and ``G`` stay their own nodes (``Eventually`` / ``Always``).

Negation rules (the finite horizon is why some need ``HorizonEnds``):

=====================  =======================================================
``!F[a,b] p``           ``G[a,inf] !p`` when b = inf, else ``false R[a,b] !p``
                        (R is the exact dual of U; ``G[a,b]`` with b finite is
                        *not*: it is false when t + b > N)
``!G[a,inf] p``         ``F[a,inf] !p``
``!G[a,b] p`` (b fin.)  ``F[a,b] !p | HorizonEnds(b)``   (t + b/dt > N)
``!X p``                ``X !p | HorizonEnds(0, 1)``     (t = N)
``!(p U[a,b] q)``       ``!p R[a,b] !q``
``!(p R[a,b] q)``       ``!p U[a,b] !q``
``!HorizonEnds(w, s)``  ``X^s G[0,w] true``              (t + w/dt + s <= N)
=====================  =======================================================

Constant folding (all exact on the finite trace): ``F[a,b] false = false``,
``F[0,b] true = true``, ``G[a,inf] true = true``, ``G[a,b] false = false`` unless
``b = inf and a > 0`` (vacuous past N), ``X false = false``, ``op[0,0] p = p`` for
F and G, ``p U[0,0] q = p R[0,0] q = q``, ``p U false = false``,
``p U[0,b] true = true``, ``true U[a,b] q = F[a,b] q``, ``false U[0,b] q = q``,
``false U[a,b] q = false`` (a > 0), ``p R true = true``, ``p R[0,b] false = false``,
``true R[0,b] q = q``, ``true R[a,b] q = true`` (a > 0), ``false R[a,inf] q =
G[a,inf] q``.  ``G[0,b] true`` (b > 0) and ``X true`` are *not* constants (they
fail near the end of the horizon) and are kept.
"""

from __future__ import annotations

from .syntax import (
    FALSE,
    TRUE,
    Always,
    And,
    Atom,
    Const,
    Eventually,
    Formula,
    HorizonEnds,
    Implies,
    Interval,
    MTLError,
    Next,
    Not,
    Or,
    Release,
    Until,
    children,
)

__all__ = ["to_nnf", "is_nnf"]


def to_nnf(formula: Formula) -> Formula:
    """Negation normal form of ``formula`` (see the module docstring for the rules)."""
    return _pos(formula)


def is_nnf(formula: Formula) -> bool:
    """True when there is no Implies and every Not is directly above an Atom."""
    if isinstance(formula, Implies):
        return False
    if isinstance(formula, Not):
        return isinstance(formula.arg, Atom)
    return all(is_nnf(c) for c in children(formula))


# --------------------------------------------------------------------------- smart constructors

_POINT = Interval(0.0, 0.0)


def _and(args: list[Formula]) -> Formula:
    kept: list[Formula] = []
    for a in args:
        if a == FALSE:
            return FALSE
        if a == TRUE:
            continue
        kept.extend(a.args if isinstance(a, And) else (a,))
    if not kept:
        return TRUE
    return kept[0] if len(kept) == 1 else And(tuple(kept))


def _or(args: list[Formula]) -> Formula:
    kept: list[Formula] = []
    for a in args:
        if a == TRUE:
            return TRUE
        if a == FALSE:
            continue
        kept.extend(a.args if isinstance(a, Or) else (a,))
    if not kept:
        return FALSE
    return kept[0] if len(kept) == 1 else Or(tuple(kept))


def _next(p: Formula) -> Formula:
    return FALSE if p == FALSE else Next(p)


def _eventually(p: Formula, i: Interval) -> Formula:
    if i == _POINT:
        return p
    if p == FALSE:
        return FALSE
    if p == TRUE and i.lo == 0:
        return TRUE  # window [t, ...] always contains t <= N
    return Eventually(p, i)


def _always(p: Formula, i: Interval) -> Formula:
    if i == _POINT:
        return p
    if p == TRUE and not i.bounded:
        return TRUE
    if p == FALSE and (i.bounded or i.lo == 0):
        return FALSE
    return Always(p, i)


def _until(p: Formula, q: Formula, i: Interval) -> Formula:
    if i == _POINT:
        return q
    if q == FALSE:
        return FALSE
    if q == TRUE and i.lo == 0:
        return TRUE
    if p == TRUE:
        return _eventually(q, i)
    if p == FALSE:
        return q if i.lo == 0 else FALSE
    return Until(p, q, i)


def _release(p: Formula, q: Formula, i: Interval) -> Formula:
    if i == _POINT:
        return q
    if q == TRUE:
        return TRUE
    if q == FALSE and i.lo == 0:
        return FALSE
    if p == TRUE:
        return q if i.lo == 0 else TRUE
    if p == FALSE and not i.bounded:
        return _always(q, i)
    return Release(p, q, i)


def _horizon_ends(within: float, steps: int) -> Formula:
    return FALSE if within == 0 and steps == 0 else HorizonEnds(within, steps)


# --------------------------------------------------------------------------- the two polarities


def _pos(f: Formula) -> Formula:
    """NNF of f."""
    if isinstance(f, (Const, Atom)):
        return f
    if isinstance(f, HorizonEnds):
        return _horizon_ends(f.within, f.steps)
    if isinstance(f, Not):
        return _neg(f.arg)
    if isinstance(f, And):
        return _and([_pos(a) for a in f.args])
    if isinstance(f, Or):
        return _or([_pos(a) for a in f.args])
    if isinstance(f, Implies):
        return _or([_neg(f.left), _pos(f.right)])
    if isinstance(f, Next):
        return _next(_pos(f.arg))
    if isinstance(f, Eventually):
        return _eventually(_pos(f.arg), f.interval)
    if isinstance(f, Always):
        return _always(_pos(f.arg), f.interval)
    if isinstance(f, Until):
        return _until(_pos(f.left), _pos(f.right), f.interval)
    if isinstance(f, Release):
        return _release(_pos(f.left), _pos(f.right), f.interval)
    raise MTLError(f"not an MTL formula: {f!r}")


def _neg(f: Formula) -> Formula:
    """NNF of !f."""
    if isinstance(f, Const):
        return Const(not f.value)
    if isinstance(f, Atom):
        return Not(f)
    if isinstance(f, HorizonEnds):
        # t + w/dt + s <= N  <=>  X^s (G[0,w] true)
        out: Formula = _always(TRUE, Interval(0.0, f.within))
        for _ in range(f.steps):
            out = _next(out)
        return out
    if isinstance(f, Not):
        return _pos(f.arg)
    if isinstance(f, And):
        return _or([_neg(a) for a in f.args])
    if isinstance(f, Or):
        return _and([_neg(a) for a in f.args])
    if isinstance(f, Implies):
        return _and([_pos(f.left), _neg(f.right)])
    if isinstance(f, Next):
        return _or([_next(_neg(f.arg)), HorizonEnds(0.0, 1)])
    if isinstance(f, Eventually):
        if f.interval.bounded:
            return _release(FALSE, _neg(f.arg), f.interval)
        return _always(_neg(f.arg), f.interval)
    if isinstance(f, Always):
        if f.interval.bounded:
            return _or([_eventually(_neg(f.arg), f.interval), _horizon_ends(f.interval.hi, 0)])
        return _eventually(_neg(f.arg), f.interval)
    if isinstance(f, Until):
        return _release(_neg(f.left), _neg(f.right), f.interval)
    if isinstance(f, Release):
        return _until(_neg(f.left), _neg(f.right), f.interval)
    raise MTLError(f"not an MTL formula: {f!r}")
