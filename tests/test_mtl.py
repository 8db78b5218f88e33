"""Tests of the MTL package: parser, printing, NNF and the monitor (FORMAT.md semantics)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from encoders.mtl import (
    FALSE,
    TRUE,
    Always,
    And,
    Atom,
    Const,
    Eventually,
    HorizonEnds,
    Implies,
    Interval,
    MTLError,
    MTLSyntaxError,
    Next,
    Not,
    Or,
    Release,
    Until,
    atoms,
    holds,
    intervals,
    is_nnf,
    parse,
    robustness,
    satisfaction,
    to_nnf,
)
from tests.conftest import shared_dir

INF = math.inf
A, B, C = Atom("A"), Atom("B"), Atom("C")


def I(lo: float, hi: float = INF) -> Interval:  # noqa: E743 - short name for readability
    return Interval(lo, hi)


def lab(**traces: str) -> dict[str, np.ndarray]:
    """lab(A="TTF") -> {"A": array([True, True, False])}."""
    return {k: np.array([c == "T" for c in v]) for k, v in traces.items()}


def sat(f, dt: float = 1.0, **traces: str) -> str:
    return "".join("T" if x else "F" for x in satisfaction(f, lab(**traces), dt))


# --------------------------------------------------------------------------- strategies

NAMES = ("a", "b", "c")


def interval_strategy(dt: float) -> st.SearchStrategy[Interval]:
    def make(lo: int, width: int | None) -> Interval:
        return Interval(lo * dt, INF if width is None else (lo + width) * dt)

    return st.builds(make, st.integers(0, 3), st.one_of(st.none(), st.integers(0, 3)))


def float_interval_strategy() -> st.SearchStrategy[Interval]:
    num = st.floats(0, 1e6, allow_nan=False, allow_infinity=False)
    return st.builds(lambda lo, w: Interval(lo, INF if w is None else lo + w), num, st.one_of(st.none(), num))


def formula_strategy(itv: st.SearchStrategy[Interval], horizon_ends: bool = False, dt: float = 0.5):
    leaves = [st.builds(Const, st.booleans()), st.sampled_from(NAMES).map(Atom)]
    if horizon_ends:
        leaves.append(st.builds(HorizonEnds, st.integers(0, 3).map(lambda k: k * dt), st.integers(0, 2)))
    leaf = st.one_of(*leaves)

    def extend(sub):
        nary = st.lists(sub, min_size=2, max_size=3).map(tuple)
        return st.one_of(
            st.builds(Not, sub),
            st.builds(And, nary),
            st.builds(Or, nary),
            st.builds(Implies, sub, sub),
            st.builds(Next, sub),
            st.builds(Eventually, sub, itv),
            st.builds(Always, sub, itv),
            st.builds(Until, sub, sub, itv),
            st.builds(Release, sub, sub, itv),
        )

    return st.recursive(leaf, extend, max_leaves=8)


@st.composite
def label_traces(draw, n_max: int = 8):
    n = draw(st.integers(1, n_max))
    return {name: np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n))) for name in NAMES}


@st.composite
def margin_traces(draw, n_max: int = 8):
    n = draw(st.integers(1, n_max))
    vals = st.sampled_from([-2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 3.0])
    return {name: np.array(draw(st.lists(vals, min_size=n, max_size=n))) for name in NAMES}


DT = 0.5
FORMULAS = formula_strategy(interval_strategy(DT))
FORMULAS_HE = formula_strategy(interval_strategy(DT), horizon_ends=True, dt=DT)


# --------------------------------------------------------------------------- parser: round trips


@settings(max_examples=300, deadline=None)
@given(formula_strategy(st.one_of(interval_strategy(0.5), float_interval_strategy())))
def test_print_parse_round_trip(f):
    text = str(f)
    assert parse(text) == f, text
    assert str(parse(text)) == text


@pytest.mark.parametrize(
    "text",
    [
        "F G[0,2] A & F G[0,2] B & G !(O1 | O2 | O3 | M1) & (!B U A)",
        "a -> b -> c",
        "(a -> b) -> c",
        "a U (b U c)",
        "(a U b) U c",
        "!(a & b) | X X c",
        "F[0.5,1e1] a R[1,inf] b",
        "true & false | !true",
    ],
)
def test_text_round_trip(text):
    f = parse(text)
    assert parse(str(f)) == f


# --------------------------------------------------------------------------- parser: precedence


@pytest.mark.parametrize(
    "text, expected",
    [
        ("!B U A", Until(Not(B), A)),
        ("a & b | c", Or((And((Atom("a"), Atom("b"))), Atom("c")))),
        ("a | b & c", Or((Atom("a"), And((Atom("b"), Atom("c")))))),
        ("a -> b -> c", Implies(Atom("a"), Implies(Atom("b"), Atom("c")))),
        ("a | b -> c", Implies(Or((Atom("a"), Atom("b"))), Atom("c"))),
        ("F G[0,2] A", Eventually(Always(A, I(0, 2)))),
        ("a U b U c", Until(Atom("a"), Until(Atom("b"), Atom("c")))),
        ("a U b R c", Until(Atom("a"), Release(Atom("b"), Atom("c")))),
        ("a R[1,2] b U c", Release(Atom("a"), Until(Atom("b"), Atom("c")), I(1, 2))),
        ("a U b & c", And((Until(Atom("a"), Atom("b")), Atom("c")))),
        ("a & b U c", And((Atom("a"), Until(Atom("b"), Atom("c"))))),
        ("F a U b", Until(Eventually(Atom("a")), Atom("b"))),
        ("F (a U b)", Eventually(Until(Atom("a"), Atom("b")))),
        ("!X F[1,2] G A", Not(Next(Eventually(Always(A), I(1, 2))))),
        ("!!A", Not(Not(A))),
        ("a & b & c", And((Atom("a"), Atom("b"), Atom("c")))),
        ("(a & b) & c", And((Atom("a"), Atom("b"), Atom("c")))),
        ("a & (b & c)", And((Atom("a"), Atom("b"), Atom("c")))),
        ("a | (b | c) | d", Or((Atom("a"), Atom("b"), Atom("c"), Atom("d")))),
        ("F[0,inf] A", Eventually(A)),
        ("G [ 1.5 , 3 ] A", Always(A, I(1.5, 3))),
        ("F[.5,1e1] A", Eventually(A, I(0.5, 10))),
        ("F[2,2] A", Eventually(A, I(2, 2))),
        ("(((A)))", A),
        ("true -> false", Implies(TRUE, FALSE)),
        # keywords only as whole words: F1, FG, Goal, inf2, X_1 are region names
        ("F F1", Eventually(Atom("F1"))),
        ("FG & Goal", And((Atom("FG"), Atom("Goal")))),
        ("G inf2 | X_1", Or((Always(Atom("inf2")), Atom("X_1")))),
        ("F(A)", Eventually(A)),
        ("F[0,2]A", Eventually(A, I(0, 2))),
        ("A->B", Implies(A, B)),
        ("!B U[0,4] A", Until(Not(B), A, I(0, 4))),
    ],
)
def test_precedence_and_associativity(text, expected):
    assert parse(text) == expected


def test_printing_is_minimal_and_intervals_only_when_needed():
    assert str(parse("F[0,inf] A")) == "F A"
    assert str(parse("(!B) U (A)")) == "!B U A"
    assert str(parse("F G[0,2] A")) == "F G[0,2] A"
    assert str(parse("(a U b) U c")) == "(a U b) U c"
    assert str(parse("a U (b U c)")) == "a U b U c"
    assert str(parse("(a -> b) -> c")) == "(a -> b) -> c"
    assert str(parse("!(a | b)")) == "!(a | b)"
    assert str(Eventually(A, I(0.5, 1.25))) == "F[0.5,1.25] A"


# --------------------------------------------------------------------------- parser: errors


@pytest.mark.parametrize(
    "text, column, fragment",
    [
        ("A & & B", 5, "expected a formula"),
        ("(A", 3, "expected ')'"),
        ("((A)", 5, "expected ')'"),
        ("A)", 2, "unbalanced ')'"),
        ("()", 2, "expected a formula"),
        ("F[2,1] A", 5, "exceeds upper bound"),
        ("F[0,x] A", 5, "upper bound"),
        ("F[inf,2] A", 3, "lower bound"),
        ("F[-1,2] A", 3, ">= 0"),
        ("F[0,2x] A", 5, "bad number"),
        ("F[0,1.2.3] A", 5, "bad number"),
        ("F[0 2] A", 5, "expected ','"),
        ("F[0,2 A", 7, "expected ']'"),
        ("F[0,1e999] A", 5, "out of range"),
        ("A $ B", 3, "unexpected character '$'"),
        ("A - B", 3, "unexpected character '-'"),
        ("", 1, "empty formula"),
        ("   ", 4, "empty formula"),
        ("A B", 3, "expected an operator"),
        ("A ->", 5, "end of input"),
        ("U A", 1, "binary operator 'U'"),
        ("F inf", 3, "'inf'"),
        ("X[0,1] A", 2, "'X' takes no interval"),
        ("A & !", 6, "end of input"),
    ],
)
def test_syntax_errors_carry_the_column(text, column, fragment):
    with pytest.raises(MTLSyntaxError) as info:
        parse(text)
    err = info.value
    assert err.column == column
    assert err.text == text
    assert fragment in err.message
    assert isinstance(err, MTLError) and isinstance(err, ValueError)
    lines = str(err).split("\n")
    assert lines[0].startswith(err.message) and f"column {column}" in lines[0]
    assert lines[1] == "  " + text
    assert lines[2] == "  " + " " * (column - 1) + "^"


# --------------------------------------------------------------------------- syntax tree


def test_nodes_are_frozen_hashable_and_validated():
    f = parse("F G[0,2] A & G !(O1 | O2)")
    assert hash(f) == hash(parse(str(f)))
    assert len({f, parse(str(f))}) == 1
    with pytest.raises(AttributeError):
        A.name = "B"  # type: ignore[misc]
    with pytest.raises(MTLError):
        And((A,))
    with pytest.raises(MTLError):
        Atom("F")
    with pytest.raises(MTLError):
        Atom("1x")
    with pytest.raises(MTLError):
        Const(1)  # type: ignore[arg-type]
    with pytest.raises(MTLError):
        Interval(2, 1)
    with pytest.raises(MTLError):
        Interval(-0.5, 1)
    with pytest.raises(MTLError):
        Interval(INF, INF)
    assert And((And((A, B)), C)) == And((A, B, C))
    assert Or((A, Or((B, C)))).args == (A, B, C)


def test_atoms_and_intervals():
    f = parse("F G[0,2] A & (B U[1,3] C) | X D R[0.5,inf] A")
    assert atoms(f) == frozenset({"A", "B", "C", "D"})
    assert sorted((i.lo, i.hi) for i in intervals(f)) == [(0, 2), (0, INF), (0.5, INF), (1, 3)]


def test_interval_steps():
    assert Interval(0, 2).steps(0.5) == (0, 4)
    assert Interval(1.5, INF).steps(0.5) == (3, None)
    assert Interval(0.3, 0.9).steps(0.1) == (3, 9)  # 0.3 / 0.1 = 2.9999999999999996
    with pytest.raises(MTLError, match=r"upper bound 0\.3 s is not a whole number of steps of dt = 0\.5"):
        Interval(0, 0.3).steps(0.5)
    with pytest.raises(MTLError, match="lower bound"):
        Interval(0.3, 1).steps(0.5)
    with pytest.raises(MTLError, match="dt must be a positive"):
        Interval(0, 1).steps(0.0)


# --------------------------------------------------------------------------- monitor: hand-checked


def test_atoms_and_boolean_connectives():
    assert sat(A, A="TFT") == "TFT"
    assert sat(Not(A), A="TFT") == "FTF"
    assert sat(parse("A & B"), A="TTFF", B="TFTF") == "TFFF"
    assert sat(parse("A | B"), A="TTFF", B="TFTF") == "TTTF"
    assert sat(parse("A -> B"), A="TTFF", B="TFTF") == "TFTT"
    assert sat(TRUE, A="FF") == "TT" and sat(FALSE, A="TT") == "FF"


def test_next_is_false_at_the_last_sample():
    assert sat(parse("X A"), A="FTT") == "TTF"
    assert sat(parse("X true"), A="FFF") == "TTF"
    assert sat(parse("X X A"), A="TTTT") == "TTFF"
    assert sat(parse("!X A"), A="TTT") == "FFT"


def test_eventually_window_is_clipped_at_N():
    # dt = 1: F[0,2] A holds when A at some s in [t, min(t+2, N)]
    assert sat(parse("F[0,2] A"), A="FFFFT") == "FFTTT"
    assert sat(parse("F[1,2] A"), A="TTTTT") == "TTTTF"  # window [5, 6] does not exist at t = 4
    assert sat(parse("F A"), A="FFTFF") == "TTTFF"
    assert sat(parse("F[2,inf] A"), A="FFTFF") == "TFFFF"
    # dt = 0.5: [0,1] s is 2 steps
    assert sat(parse("F[0,1] A"), dt=0.5, A="FFFFT") == "FFTTT"


def test_bounded_always_is_false_near_the_end():
    assert sat(parse("G[0,2] A"), A="TTTTTT") == "TTTTFF"  # needs t + 2 <= N = 5
    assert sat(parse("G[1,2] A"), A="FTTTT") == "TTTFF"
    assert sat(parse("G[0,2] A"), A="TTFTTT") == "FFFTFF"
    assert sat(parse("G[0,0] A"), A="TF") == "TF"
    assert sat(parse("G[0,1] A"), dt=0.5, A="TTTTT") == "TTTFF"
    # the paper's "reach and stay 2 s": F G[0,2] A at dt = 0.5 needs 5 samples in A
    assert holds(parse("F G[0,2] A"), lab(A="FFTTTTT"), 0.5)
    assert not holds(parse("F G[0,2] A"), lab(A="FFFTTTT"), 0.5)


def test_unbounded_always_is_vacuous_past_N():
    assert sat(parse("G A"), A="TTFTT") == "FFFTT"
    assert sat(parse("G[2,inf] A"), A="TTTTF") == "FFFTT"  # t + 2 > N = 4 at t = 3, 4
    assert sat(parse("G[2,inf] false"), A="TTTT") == "FFTT"


def test_until():
    # q at some s in [t+a, min(t+b, N)], p on [t, s-1]
    assert sat(parse("p U q"), p="TTTT", q="FFFF") == "FFFF"
    assert sat(parse("p U q"), p="TTTF", q="FFFT") == "TTTT"  # q at N counts; p need not hold at s
    assert sat(parse("p U q"), p="TFTF", q="FFFT") == "FFTT"
    assert sat(parse("p U[0,1] q"), p="TTF", q="FFT") == "FTT"
    assert sat(parse("p U[1,2] q"), p="FFFF", q="TTTT") == "FFFF"  # s >= t+1 needs p at t
    assert sat(parse("p U[1,2] q"), p="TTTT", q="FTFF") == "TFFF"
    assert sat(parse("p U[1,1] q"), p="TTTT", q="TTTT") == "TTTF"  # s = t + 1 must exist
    assert sat(parse("!B U A"), A="FFTF", B="FFFT") == "TTTF"
    assert sat(parse("!B U A"), A="FFTF", B="FTFF") == "FFTF"


def test_release_is_the_exact_dual_of_until():
    # false R q: q at every existing sample of the window; no failure at the horizon end
    assert sat(parse("false R[0,2] q"), p="TTTTT", q="TTTTT") == "TTTTT"
    assert sat(parse("G[0,2] q"), q="TTTTT") == "TTTFF"
    assert sat(parse("false R[0,2] q"), q="TTFTT") == "FFFTT"
    # q may fail at s only if p held somewhere in [t, s-1]
    assert sat(parse("p R q"), p="FTFF", q="TTFT") == "TTFT"  # p at 1 excuses q at 2 for t <= 1
    assert sat(parse("p R q"), p="FFTF", q="TTFT") == "FFFT"  # p at 2 is too late for s = 2
    f, g = parse("p R[1,3] q"), parse("!(!p U[1,3] !q)")
    for p, q in [("TFTFT", "FTTFT"), ("FFFFF", "TTTTF"), ("TTTTT", "FFFFF")]:
        assert sat(f, p=p, q=q) == sat(g, p=p, q=q)


def test_horizon_ends():
    assert sat(HorizonEnds(1.0), dt=0.5, A="FFFFF") == "FFFTT"  # t + 2 > 4
    assert sat(HorizonEnds(0.0, 1), dt=0.5, A="FFFFF") == "FFFFT"  # t = N
    assert sat(HorizonEnds(0.5, 1), dt=0.5, A="FFFFF") == "FFFTT"
    assert HorizonEnds(1.0, 1).offset(0.5) == 3
    with pytest.raises(MTLError):
        satisfaction(HorizonEnds(0.3), lab(A="FF"), 0.5)


def test_robustness_hand_cases():
    m = {"A": np.array([-1.0, 2.0, -3.0, 0.5, 4.0])}
    np.testing.assert_array_equal(robustness(A, m, 1.0), m["A"])
    np.testing.assert_array_equal(robustness(Not(A), m, 1.0), -m["A"])
    np.testing.assert_array_equal(robustness(parse("X A"), m, 1.0), [2.0, -3.0, 0.5, 4.0, -INF])
    np.testing.assert_array_equal(robustness(parse("F[0,1] A"), m, 1.0), [2.0, 2.0, 0.5, 4.0, 4.0])
    np.testing.assert_array_equal(robustness(parse("F[1,1] A"), m, 1.0), [2.0, -3.0, 0.5, 4.0, -INF])
    np.testing.assert_array_equal(robustness(parse("G[0,1] A"), m, 1.0), [-1.0, -3.0, -3.0, 0.5, -INF])
    np.testing.assert_array_equal(robustness(parse("G[2,inf] A"), m, 1.0), [-3.0, 0.5, 4.0, INF, INF])
    np.testing.assert_array_equal(robustness(parse("A & true | false"), m, 1.0), m["A"])
    q = {"p": np.array([1.0, 2.0, -1.0]), "q": np.array([-5.0, -2.0, 3.0])}
    # p U q at 0: max(min(q0), min(q1, p0), min(q2, p0, p1)) = max(-5, -2, 1) = 1
    np.testing.assert_array_equal(robustness(parse("p U q"), q, 1.0), [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(robustness(parse("p R q"), q, 1.0), [-5.0, -2.0, 3.0])
    np.testing.assert_array_equal(robustness(HorizonEnds(0.0, 1), q, 1.0), [-INF, -INF, INF])


def test_monitor_input_errors():
    f = parse("A & B")
    with pytest.raises(MTLError, match="B"):
        satisfaction(f, lab(A="TT"), 1.0)
    with pytest.raises(MTLError, match="same length"):
        satisfaction(f, lab(A="TT", B="TTT"), 1.0)
    with pytest.raises(MTLError, match="whole number of steps"):
        satisfaction(parse("F[0,0.3] A"), lab(A="TT"), 0.5)
    with pytest.raises(MTLError, match="dt"):
        satisfaction(A, lab(A="TT"), -1.0)
    with pytest.raises(MTLError, match="horizon"):
        satisfaction(TRUE, {}, 1.0)
    assert satisfaction(parse("G[0,2] true"), {}, 1.0, horizon=3).tolist() == [True, True, False, False]
    with pytest.raises(MTLError, match="booleans"):
        satisfaction(A, {"A": np.array([0.5, 1.0])}, 1.0)
    with pytest.raises(MTLError, match="NaN"):
        robustness(A, {"A": np.array([0.5, np.nan])}, 1.0)
    with pytest.raises(MTLError, match="1-D"):
        satisfaction(A, {"A": np.ones((2, 2), dtype=bool)}, 1.0)
    assert satisfaction(A, {"A": [1, 0]}, 1.0).tolist() == [True, False]


# --------------------------------------------------------------------------- NNF


def test_nnf_rules():
    assert to_nnf(parse("!F[0,2] A")) == Release(FALSE, Not(A), I(0, 2))
    assert to_nnf(parse("!F[1,inf] A")) == Always(Not(A), I(1))
    assert to_nnf(parse("!G A")) == Eventually(Not(A))
    assert to_nnf(parse("!G[0,2] A")) == Or((Eventually(Not(A), I(0, 2)), HorizonEnds(2.0)))
    assert to_nnf(parse("!X A")) == Or((Next(Not(A)), HorizonEnds(0.0, 1)))
    assert to_nnf(parse("!(A U B)")) == Release(Not(A), Not(B))
    assert to_nnf(parse("!(A R[1,2] B)")) == Until(Not(A), Not(B), I(1, 2))
    assert to_nnf(parse("A -> B")) == Or((Not(A), B))
    assert to_nnf(parse("!(A -> B)")) == And((A, Not(B)))
    assert to_nnf(parse("true & A")) == A
    assert to_nnf(parse("false | A")) == A
    assert to_nnf(parse("true | A")) == TRUE
    assert to_nnf(parse("!!A & (B & C)")) == And((A, B, C))
    assert to_nnf(parse("G !(O1 | O2)")) == Always(And((Not(Atom("O1")), Not(Atom("O2")))))
    assert to_nnf(parse("F G[0,2] A")) == parse("F G[0,2] A")  # F and G stay their own nodes
    assert to_nnf(Not(HorizonEnds(1.0, 1))) == Next(Always(TRUE, I(0, 1)))


@settings(max_examples=400, deadline=None)
@given(FORMULAS_HE, label_traces())
def test_nnf_is_equivalent_at_every_sample(f, labels):
    g = to_nnf(f)
    assert is_nnf(g)
    assert not any(isinstance(n, Not) and not isinstance(n.arg, Atom) for n in _nodes(g))
    np.testing.assert_array_equal(satisfaction(f, labels, DT), satisfaction(g, labels, DT))
    neg = to_nnf(Not(f))
    assert is_nnf(neg)
    np.testing.assert_array_equal(satisfaction(neg, labels, DT), ~satisfaction(f, labels, DT))
    assert to_nnf(g) == g  # idempotent


@settings(max_examples=300, deadline=None)
@given(FORMULAS_HE, margin_traces())
def test_robustness_sign_is_consistent_and_nnf_preserves_it(f, margins):
    labels = {k: v >= 0 for k, v in margins.items()}
    rho = robustness(f, margins, DT)
    truth = satisfaction(f, labels, DT)
    assert not np.isnan(rho).any()
    assert truth[rho > 0].all()
    assert not truth[rho < 0].any()
    np.testing.assert_array_equal(robustness(to_nnf(f), margins, DT), rho)
    np.testing.assert_array_equal(robustness(Not(f), margins, DT), -rho)


def _nodes(f):
    from encoders.mtl import children

    yield f
    for c in children(f):
        yield from _nodes(c)


# --------------------------------------------------------------------------- shared scenarios


def test_all_shared_specs_parse():
    files = sorted(shared_dir("scenarios").glob("*.yaml"))
    assert len(files) == 9
    for path in files:
        data = yaml.safe_load(path.read_text())
        f = parse(data["spec"])
        assert parse(str(f)) == f
        assert atoms(f) <= set(data["regions"]), path.name
        for itv in intervals(f):
            itv.steps(data["dt"])  # whole steps at the scenario's dt
        assert is_nnf(to_nnf(f))
        assert isinstance(f, And)
