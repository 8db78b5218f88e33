"""Text -> MTL syntax tree, for exactly the grammar of FORMAT.md.

::

    phi := 'true' | 'false' | NAME | '!' phi | phi '&' phi | phi '|' phi | phi '->' phi
         | 'F' I? phi | 'G' I? phi | 'X' phi | phi 'U' I? phi | phi 'R' I? phi | '(' phi ')'
    I   := '[' NUMBER ',' (NUMBER | 'inf') ']'

Binding, tightest first: unary ``! F G X``; then ``U`` and ``R``; then ``&``; then
``|``; then ``->``.  ``->``, ``U`` and ``R`` are right associative (``a U b U c`` is
``a U (b U c)``; ``a U b R c`` is ``a U (b R c)``); ``&`` and ``|`` are n-ary.
A unary operator takes the smallest formula that follows it: ``!B U A`` is
``(!B) U A`` and ``F a U b`` is ``(F a) U b``.

Tokens: NAME is ``[A-Za-z_][A-Za-z0-9_]*`` except the keywords
``F G X U R true false inf``; a keyword is recognised only as a whole word, so
``F1``, ``Goal`` and also ``FG`` are region *names* -- write ``F G A`` (or
``F(G A)``) for the operators.  NUMBER is a decimal with optional fraction and
exponent (``2``, ``0.5``, ``.5``, ``1e-3``).  Whitespace separates tokens and is
otherwise ignored.

The parser does not know dt: whether bounds are whole steps is checked by
:meth:`Interval.steps`.  Errors are :class:`MTLSyntaxError` with a 1-based column.

Hostile input: digits are ASCII only (``[0-9]``, so ``F[0,\u0663]`` is refused rather than
read as 3); nesting (unary operators, parentheses and chains of the right-associative
``->``, ``U``, ``R``) is limited to :data:`MAX_DEPTH` levels, so that neither this parser nor
the recursive passes after it (NNF, monitor, encoder) run out of stack: deeper input is an
``MTLSyntaxError`` at the column where the limit is crossed.  Long flat chains of ``&`` and
``|`` (any length) are built in linear time.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from .syntax import (
    FALSE,
    KEYWORDS,
    TRUE,
    UNBOUNDED,
    Always,
    And,
    Atom,
    Eventually,
    Formula,
    Implies,
    Interval,
    MTLSyntaxError,
    Next,
    Not,
    Or,
    Release,
    Until,
)

__all__ = ["parse", "tokenize", "Token", "MAX_DEPTH"]

#: Deepest nesting accepted (see the module docstring); 100 levels keep every recursive pass
#: over the tree (about 3 Python frames per level at most) far below the default limit of 1000.
MAX_DEPTH = 100

_TOKEN_RE = re.compile(
    r"""
    (?P<ws>\s+)
  | (?P<arrow>->)
  | (?P<number>-?(?:[0-9]|\.[0-9])(?:[eE][+-]?|[0-9A-Za-z_.])*)
  | (?P<name>[A-Za-z_][A-Za-z0-9_]*)
  | (?P<punct>[!&|()\[\],])
    """,
    re.VERBOSE,
)
_STRICT_NUMBER = re.compile(r"-?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?\Z")


@dataclass(frozen=True)
class Token:
    """kind: 'name', 'keyword', 'number', 'op' (one of ! & | -> ( ) [ ] ,) or 'end'."""

    kind: str
    text: str
    column: int  # 1-based
    value: float | None = None


def tokenize(text: str) -> list[Token]:
    """Split formula text into tokens, ending with an 'end' token."""
    tokens: list[Token] = []
    pos = 0
    while pos < len(text):
        m = _TOKEN_RE.match(text, pos)
        if m is None:
            ch = text[pos]
            hint = " (did you mean '->'?)" if ch in "-=" else ""
            raise MTLSyntaxError(f"unexpected character {ch!r}{hint}", text, pos + 1)
        kind, lexeme = m.lastgroup, m.group()
        col = pos + 1
        pos = m.end()
        if kind == "ws":
            continue
        if kind == "number":
            if not _STRICT_NUMBER.match(lexeme):
                raise MTLSyntaxError(f"bad number {lexeme!r}", text, col)
            value = float(lexeme)
            if not math.isfinite(value):
                raise MTLSyntaxError(f"number {lexeme!r} is out of range (write 'inf' for no bound)", text, col)
            tokens.append(Token("number", lexeme, col, value))
        elif kind == "name":
            tokens.append(Token("keyword" if lexeme in KEYWORDS else "name", lexeme, col))
        else:
            tokens.append(Token("op", lexeme, col))
    tokens.append(Token("end", "", len(text) + 1))
    return tokens


# Binary operators: token text -> (binding power, right associative).
_BINARY = {"->": (10, True), "|": (20, False), "&": (30, False), "U": (40, True), "R": (40, True)}


def _describe(tok: Token) -> str:
    return "end of input" if tok.kind == "end" else repr(tok.text)


class _Parser:
    def __init__(self, text: str) -> None:
        self.text = text
        self.tokens = tokenize(text)
        self.i = 0
        self.depth = 0

    def enter(self, tok: Token) -> None:
        """One level deeper (a unary operator, a '(' or the right operand of a binary operator)."""
        self.depth += 1
        if self.depth > MAX_DEPTH:
            raise self.error(f"formula nested too deeply: more than {MAX_DEPTH} levels of operators and "
                             "parentheses", tok)

    # -- token helpers
    def peek(self) -> Token:
        return self.tokens[self.i]

    def next(self) -> Token:
        tok = self.tokens[self.i]
        self.i += 1
        return tok

    def error(self, message: str, tok: Token) -> MTLSyntaxError:
        return MTLSyntaxError(message, self.text, tok.column)

    @staticmethod
    def is_op(tok: Token, *texts: str) -> bool:
        return tok.kind in ("op", "keyword") and tok.text in texts

    # -- grammar
    def parse(self) -> Formula:
        if self.peek().kind == "end":
            raise self.error("empty formula", self.peek())
        result = self.expr(0)
        tok = self.peek()
        if tok.kind != "end":
            if self.is_op(tok, ")"):
                raise self.error("unbalanced ')': no matching '('", tok)
            raise self.error(f"expected an operator or end of input, found {_describe(tok)}", tok)
        return result

    def expr(self, min_bp: int) -> Formula:
        left = self.prefix()
        chain_op: str | None = None  # '&' or '|' while collecting the operands of a flat chain
        chain: list[Formula] = []
        while True:
            tok = self.peek()
            if not (tok.kind in ("op", "keyword") and tok.text in _BINARY) or _BINARY[tok.text][0] < min_bp:
                break
            bp, right_assoc = _BINARY[tok.text]
            if chain_op is not None and tok.text != chain_op:
                left, chain_op, chain = self.nary(chain_op, chain), None, []
            self.next()
            interval = self.maybe_interval() if tok.text in ("U", "R") else None
            self.enter(tok)
            right = self.expr(bp if right_assoc else bp + 1)
            self.depth -= 1
            if tok.text in ("&", "|"):
                if chain_op is None:
                    chain_op, chain = tok.text, [left]
                chain.append(right)
            else:
                left = self.combine(tok.text, left, right, interval)
        return self.nary(chain_op, chain) if chain_op is not None else left

    @staticmethod
    def nary(op: str, args: list[Formula]) -> Formula:
        """``a & b & c ...`` built once (And / Or flatten their arguments), not pair by pair."""
        return And(tuple(args)) if op == "&" else Or(tuple(args))

    @staticmethod
    def combine(op: str, left: Formula, right: Formula, interval: Interval | None) -> Formula:
        if op == "&":
            return And((left, right))
        if op == "|":
            return Or((left, right))
        if op == "->":
            return Implies(left, right)
        if op == "U":
            return Until(left, right, interval or UNBOUNDED)
        return Release(left, right, interval or UNBOUNDED)

    def prefix(self) -> Formula:
        tok = self.next()
        if tok.kind == "name":
            return Atom(tok.text)
        if tok.kind == "keyword":
            if tok.text == "true":
                return TRUE
            if tok.text == "false":
                return FALSE
            if tok.text in ("F", "G"):
                interval = self.maybe_interval() or UNBOUNDED
                arg = self.nested(tok)
                return Eventually(arg, interval) if tok.text == "F" else Always(arg, interval)
            if tok.text == "X":
                if self.is_op(self.peek(), "["):
                    raise self.error("'X' takes no interval", self.peek())
                return Next(self.nested(tok))
            if tok.text == "inf":
                raise self.error("'inf' is only allowed as the upper bound of an interval", tok)
            raise self.error(f"expected a formula, found binary operator {tok.text!r}", tok)
        if self.is_op(tok, "!"):
            return Not(self.nested(tok))
        if self.is_op(tok, "("):
            self.enter(tok)
            inner = self.expr(0)
            self.depth -= 1
            close = self.peek()
            if not self.is_op(close, ")"):
                raise self.error(
                    f"expected ')' to close the '(' at column {tok.column}, found {_describe(close)}", close
                )
            self.next()
            return inner
        if tok.kind == "end":
            raise self.error("unexpected end of input: expected a formula", tok)
        raise self.error(f"expected a formula, found {_describe(tok)}", tok)

    def nested(self, tok: Token) -> Formula:
        """The operand of the unary operator ``tok``, one level deeper."""
        self.enter(tok)
        arg = self.prefix()
        self.depth -= 1
        return arg

    def maybe_interval(self) -> Interval | None:
        open_tok = self.peek()
        if not self.is_op(open_tok, "["):
            return None
        self.next()
        lo_tok = self.next()
        if lo_tok.kind != "number":
            raise self.error(f"expected a number for the interval lower bound, found {_describe(lo_tok)}", lo_tok)
        comma = self.next()
        if not self.is_op(comma, ","):
            raise self.error(f"expected ',' in interval, found {_describe(comma)}", comma)
        hi_tok = self.next()
        if hi_tok.kind == "number":
            hi = hi_tok.value
        elif hi_tok.kind == "keyword" and hi_tok.text == "inf":
            hi = math.inf
        else:
            raise self.error(
                f"expected a number or 'inf' for the interval upper bound, found {_describe(hi_tok)}", hi_tok
            )
        close = self.next()
        if not self.is_op(close, "]"):
            raise self.error(f"expected ']' to close the interval, found {_describe(close)}", close)
        lo = float(lo_tok.value)  # type: ignore[arg-type]  # number tokens carry a value
        if lo < 0:
            raise self.error(f"interval lower bound must be >= 0, got {lo_tok.text}", lo_tok)
        if lo > hi:
            raise self.error(f"interval lower bound {lo_tok.text} exceeds upper bound {hi_tok.text}", hi_tok)
        return Interval(lo, hi)


def parse(text: str) -> Formula:
    """Parse MTL text (FORMAT.md grammar) into a syntax tree; raises MTLSyntaxError."""
    if not isinstance(text, str):
        raise MTLSyntaxError(f"formula must be a string, got {type(text).__name__}", str(text), 1)
    return _Parser(text).parse()
