"""Typed syntax tree of Metric Temporal Logic formulas (FORMAT.md grammar).

Every node is a frozen (hence hashable) dataclass deriving from :class:`Formula`.
``str(formula)`` prints grammar text that :func:`encoders.mtl.parser.parse` reads
back to an equal tree: parentheses are added only where the binding rules need
them, and an interval is printed only when it is not ``[0, inf]``.

Binding, tightest first: unary ``! F G X``, then ``U R`` (right associative),
then ``&``, then ``|``, then ``->`` (right associative).

``And`` / ``Or`` are n-ary and always flattened: the constructor splices nested
``And`` (resp. ``Or``) arguments into one tuple, so ``And((And((a, b)), c)) ==
And((a, b, c))``.  They need at least two arguments.

``HorizonEnds`` is not part of the grammar; only negation normal form produces it
(see :mod:`encoders.mtl.nnf`).  ``HorizonEnds(within, steps)`` holds at sample t
iff ``t + within/dt + steps > N``: ``HorizonEnds(b)`` (steps = 0) is the case
"``G[a,b]`` cannot fit before the end" and ``HorizonEnds(0.0, 1)`` is "t = N"
(the sample where ``X p`` is false).  Its ``str`` is deliberately not parseable.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from dataclasses import dataclass

__all__ = [
    "MTLError",
    "MTLSyntaxError",
    "Interval",
    "UNBOUNDED",
    "Formula",
    "Const",
    "Atom",
    "Not",
    "And",
    "Or",
    "Implies",
    "Next",
    "Eventually",
    "Always",
    "Until",
    "Release",
    "HorizonEnds",
    "TRUE",
    "FALSE",
    "KEYWORDS",
    "children",
    "atoms",
    "intervals",
    "whole_steps",
    "format_number",
]

#: Words that are operators or literals, never region names.
KEYWORDS = frozenset({"F", "G", "X", "U", "R", "true", "false", "inf"})
NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")

#: Relative tolerance for "a bound is a whole number of steps".
STEP_TOLERANCE = 1e-9


class MTLError(ValueError):
    """Any error in an MTL formula or in evaluating one."""


class MTLSyntaxError(MTLError):
    """A formula text that does not follow the grammar.

    Attributes: ``message`` (what is wrong), ``text`` (the whole formula text) and
    ``column`` (1-based position of the offending character; ``len(text) + 1``
    for "unexpected end of input").  ``str()`` shows all three with a caret.
    """

    def __init__(self, message: str, text: str, column: int) -> None:
        super().__init__(message)
        self.message = message
        self.text = text
        self.column = column

    def __str__(self) -> str:
        line = self.text.replace("\n", " ").replace("\t", " ")
        return f"{self.message} (column {self.column})\n  {line}\n  {' ' * (self.column - 1)}^"


def whole_steps(seconds: float, dt: float, what: str = "bound") -> int:
    """``seconds / dt`` as an int; MTLError unless it is a whole number of steps.

    A value is whole when ``|s/dt - round(s/dt)| <= 1e-9 * max(1, |s/dt|)``.
    """
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise MTLError(f"dt must be a positive finite number of seconds, got {dt!r}")
    ratio = seconds / dt
    k = round(ratio)
    if abs(ratio - k) > STEP_TOLERANCE * max(1.0, abs(ratio)):
        raise MTLError(
            f"{what} {format_number(seconds)} s is not a whole number of steps of dt = {format_number(dt)} s "
            f"({ratio:.6g} steps); use a multiple of {format_number(dt)}"
        )
    return int(k)


def format_number(x: float) -> str:
    """Shortest text of a number that float() reads back exactly."""
    if math.isinf(x):
        return "inf"
    if float(x).is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(float(x))


@dataclass(frozen=True)
class Interval:
    """Time window ``[lo, hi]`` in seconds relative to the current sample; ``hi`` may be inf."""

    lo: float = 0.0
    hi: float = math.inf

    def __post_init__(self) -> None:
        try:
            lo, hi = float(self.lo), float(self.hi)
        except (TypeError, ValueError):
            raise MTLError(f"interval bounds must be numbers, got [{self.lo!r}, {self.hi!r}]") from None
        if math.isnan(lo) or math.isnan(hi):
            raise MTLError("interval bounds must not be NaN")
        if not math.isfinite(lo):
            raise MTLError(f"interval lower bound must be finite, got {lo}")
        if lo < 0:
            raise MTLError(f"interval lower bound must be >= 0, got {format_number(lo)}")
        if lo > hi:
            raise MTLError(f"interval lower bound {format_number(lo)} exceeds upper bound {format_number(hi)}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @property
    def bounded(self) -> bool:
        """True when ``hi`` is finite."""
        return math.isfinite(self.hi)

    @property
    def is_default(self) -> bool:
        """True for ``[0, inf]``, the interval implied when none is written."""
        return self.lo == 0.0 and self.hi == math.inf

    def steps(self, dt: float) -> tuple[int, int | None]:
        """``(a, b)`` in whole steps of ``dt`` (``b`` is None when ``hi`` is inf).

        Raises MTLError when a bound is not a whole number of steps (relative
        tolerance 1e-9), or (defensively) when ``lo < 0`` or ``lo > hi``.
        """
        if self.lo < 0 or self.lo > self.hi:
            raise MTLError(f"invalid interval {self}: need 0 <= lo <= hi")
        a = whole_steps(self.lo, dt, f"interval {self}: lower bound")
        b = None if math.isinf(self.hi) else whole_steps(self.hi, dt, f"interval {self}: upper bound")
        return a, b

    def __str__(self) -> str:
        return f"[{format_number(self.lo)},{format_number(self.hi)}]"


#: ``[0, inf]``, the interval of F, G, U, R written without one.
UNBOUNDED = Interval(0.0, math.inf)


class Formula:
    """Base class of every syntax-tree node; ``str()`` gives parseable grammar text."""

    __slots__ = ()

    def __str__(self) -> str:
        return _render(self)

    # Convenience combinators (build trees in code and in tests).
    def __and__(self, other: Formula) -> And:
        return And((self, other))

    def __or__(self, other: Formula) -> Or:
        return Or((self, other))

    def __invert__(self) -> Not:
        return Not(self)


def _check_formula(value: object, what: str) -> None:
    if not isinstance(value, Formula):
        raise MTLError(f"{what} must be a Formula, got {type(value).__name__}")


def _check_interval(value: object) -> None:
    if not isinstance(value, Interval):
        raise MTLError(f"interval must be an Interval, got {type(value).__name__}")


@dataclass(frozen=True)
class Const(Formula):
    """``true`` or ``false``."""

    value: bool

    def __post_init__(self) -> None:
        if not isinstance(self.value, bool):
            raise MTLError(f"Const value must be a bool, got {self.value!r}")


TRUE = Const(True)
FALSE = Const(False)


@dataclass(frozen=True)
class Atom(Formula):
    """A region name: holds at t when the position at t is in the region (boundary included)."""

    name: str

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not NAME_RE.match(self.name) or self.name in KEYWORDS:
            raise MTLError(
                f"invalid atom name {self.name!r}: need an identifier [A-Za-z_][A-Za-z0-9_]* "
                f"that is not one of {', '.join(sorted(KEYWORDS))}"
            )


@dataclass(frozen=True)
class Not(Formula):
    """``!arg``."""

    arg: Formula

    def __post_init__(self) -> None:
        _check_formula(self.arg, "Not argument")


def _flatten(cls: type, args: object) -> tuple[Formula, ...]:
    if isinstance(args, Formula) or not hasattr(args, "__iter__"):
        raise MTLError(f"{cls.__name__} takes a tuple of formulas, got {args!r}")
    out: list[Formula] = []
    for a in args:  # type: ignore[union-attr]
        _check_formula(a, f"{cls.__name__} argument")
        if type(a) is cls:
            out.extend(a.args)  # type: ignore[attr-defined]
        else:
            out.append(a)
    if len(out) < 2:
        raise MTLError(f"{cls.__name__} needs at least 2 arguments, got {len(out)}")
    return tuple(out)


@dataclass(frozen=True)
class And(Formula):
    """Conjunction of two or more formulas (nested And arguments are spliced in)."""

    args: tuple[Formula, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "args", _flatten(And, self.args))


@dataclass(frozen=True)
class Or(Formula):
    """Disjunction of two or more formulas (nested Or arguments are spliced in)."""

    args: tuple[Formula, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "args", _flatten(Or, self.args))


@dataclass(frozen=True)
class Implies(Formula):
    """``left -> right`` (right associative in text)."""

    left: Formula
    right: Formula

    def __post_init__(self) -> None:
        _check_formula(self.left, "Implies left")
        _check_formula(self.right, "Implies right")


@dataclass(frozen=True)
class Next(Formula):
    """``X arg``: arg at t+1; false at t = N."""

    arg: Formula

    def __post_init__(self) -> None:
        _check_formula(self.arg, "Next argument")


@dataclass(frozen=True)
class Eventually(Formula):
    """``F[a,b] arg``: arg at some sample of [t+a, t+b] that is <= N."""

    arg: Formula
    interval: Interval = UNBOUNDED

    def __post_init__(self) -> None:
        _check_formula(self.arg, "Eventually argument")
        _check_interval(self.interval)


@dataclass(frozen=True)
class Always(Formula):
    """``G[a,b] arg``: b finite: t+b <= N and arg on all of [t+a, t+b]; b = inf: arg on [t+a, N]."""

    arg: Formula
    interval: Interval = UNBOUNDED

    def __post_init__(self) -> None:
        _check_formula(self.arg, "Always argument")
        _check_interval(self.interval)


@dataclass(frozen=True)
class Until(Formula):
    """``left U[a,b] right``: some s in [t+a, t+b], s <= N, has right, and left on [t, s-1]."""

    left: Formula
    right: Formula
    interval: Interval = UNBOUNDED

    def __post_init__(self) -> None:
        _check_formula(self.left, "Until left")
        _check_formula(self.right, "Until right")
        _check_interval(self.interval)


@dataclass(frozen=True)
class Release(Formula):
    """``left R[a,b] right`` = ``!(!left U[a,b] !right)``: every s in [t+a, t+b], s <= N,
    has right unless left held at some sample of [t, s-1]."""

    left: Formula
    right: Formula
    interval: Interval = UNBOUNDED

    def __post_init__(self) -> None:
        _check_formula(self.left, "Release left")
        _check_formula(self.right, "Release right")
        _check_interval(self.interval)


@dataclass(frozen=True)
class HorizonEnds(Formula):
    """Holds at sample t iff ``t + within/dt + steps > N`` (the horizon ends too soon).

    Produced only by negation normal form:
    ``!G[a,b] p = F[a,b] !p | HorizonEnds(b)`` (b finite) and
    ``!X p = X !p | HorizonEnds(0.0, 1)`` (``HorizonEnds(0.0, 1)`` holds exactly at t = N).
    ``within`` is seconds (a whole number of steps once dt is known), ``steps`` an
    extra whole number of steps.  Use :meth:`offset` to get k with "holds iff t + k > N".
    """

    within: float = 0.0
    steps: int = 0

    def __post_init__(self) -> None:
        try:
            w = float(self.within)
        except (TypeError, ValueError):
            raise MTLError(f"HorizonEnds.within must be a number of seconds, got {self.within!r}") from None
        if not math.isfinite(w) or w < 0:
            raise MTLError(f"HorizonEnds.within must be finite and >= 0, got {self.within!r}")
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 0:
            raise MTLError(f"HorizonEnds.steps must be an int >= 0, got {self.steps!r}")
        object.__setattr__(self, "within", w)

    def offset(self, dt: float) -> int:
        """k = within/dt + steps (whole steps): the node holds at t iff t + k > N."""
        return whole_steps(self.within, dt, "HorizonEnds within") + self.steps


# --------------------------------------------------------------------------- helpers


def children(formula: Formula) -> tuple[Formula, ...]:
    """Direct subformulas, left to right."""
    if isinstance(formula, (Const, Atom, HorizonEnds)):
        return ()
    if isinstance(formula, (Not, Next, Eventually, Always)):
        return (formula.arg,)
    if isinstance(formula, (And, Or)):
        return formula.args
    if isinstance(formula, (Implies, Until, Release)):
        return (formula.left, formula.right)
    raise MTLError(f"not an MTL formula: {formula!r}")


def _walk(formula: Formula) -> Iterator[Formula]:
    stack = [formula]
    while stack:
        node = stack.pop()
        yield node
        stack.extend(reversed(children(node)))


def atoms(formula: Formula) -> frozenset[str]:
    """Names of all atoms (regions) in the formula."""
    return frozenset(n.name for n in _walk(formula) if isinstance(n, Atom))


def intervals(formula: Formula) -> Iterator[Interval]:
    """Every interval of an F, G, U or R node (pre-order, duplicates kept)."""
    for node in _walk(formula):
        if isinstance(node, (Eventually, Always, Until, Release)):
            yield node.interval


# --------------------------------------------------------------------------- printing

# Precedence levels (higher binds tighter).
_P_IMPLIES, _P_OR, _P_AND, _P_UR, _P_UNARY, _P_LEAF = 1, 2, 3, 4, 5, 6


def _prec(f: Formula) -> int:
    if isinstance(f, Implies):
        return _P_IMPLIES
    if isinstance(f, Or):
        return _P_OR
    if isinstance(f, And):
        return _P_AND
    if isinstance(f, (Until, Release)):
        return _P_UR
    if isinstance(f, (Not, Next, Eventually, Always)):
        return _P_UNARY
    return _P_LEAF


def _wrap(f: Formula, min_prec: int) -> str:
    text = _render(f)
    return text if _prec(f) >= min_prec else f"({text})"


def _itv(interval: Interval) -> str:
    return "" if interval.is_default else str(interval)


def _render(f: Formula) -> str:
    if isinstance(f, Const):
        return "true" if f.value else "false"
    if isinstance(f, Atom):
        return f.name
    if isinstance(f, HorizonEnds):
        extra = f" + {f.steps} step{'s' if f.steps != 1 else ''}" if f.steps else ""
        return f"<horizon ends within {format_number(f.within)} s{extra}>"
    if isinstance(f, Not):
        return "!" + _wrap(f.arg, _P_UNARY)
    if isinstance(f, Next):
        return "X " + _wrap(f.arg, _P_UNARY)
    if isinstance(f, Eventually):
        return f"F{_itv(f.interval)} " + _wrap(f.arg, _P_UNARY)
    if isinstance(f, Always):
        return f"G{_itv(f.interval)} " + _wrap(f.arg, _P_UNARY)
    if isinstance(f, And):
        return " & ".join(_wrap(a, _P_AND + 1) for a in f.args)
    if isinstance(f, Or):
        return " | ".join(_wrap(a, _P_OR + 1) for a in f.args)
    if isinstance(f, Implies):
        return f"{_wrap(f.left, _P_IMPLIES + 1)} -> {_wrap(f.right, _P_IMPLIES)}"
    if isinstance(f, (Until, Release)):
        op = "U" if isinstance(f, Until) else "R"
        return f"{_wrap(f.left, _P_UR + 1)} {op}{_itv(f.interval)} {_wrap(f.right, _P_UR)}"
    raise MTLError(f"not an MTL formula: {f!r}")
