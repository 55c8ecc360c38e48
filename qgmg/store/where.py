"""A small, safe WHERE-expression language turned into a pyarrow.dataset filter.

Grammar (keywords are case-insensitive; nothing is ever evaluated as Python)::

    expr  := term ("or" term)*
    term  := factor ("and" factor)*
    factor:= "not" factor | "(" expr ")" | test
    test  := column op literal | column ["not"] "in" "(" literal ("," literal)* ")"
           | column "is" ["not"] "null"
    op    := "=" | "==" | "!=" | "<>" | "<" | "<=" | ">" | ">="
    literal := number | 'text' | "text" | true | false

Example: ``split = 'test' and (t_window >= 30 or query_class_label in ('seg6', 'seg3'))``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from typing import Any

import pyarrow.compute as pc
import pyarrow.parquet as pq

from qgmg.store.errors import StoreError

_TOKEN = re.compile(
    r"""\s*(?:
        (?P<num>[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?)
      | (?P<str>'(?:[^'\\]|\\.)*'|"(?:[^"\\]|\\.)*")
      | (?P<op><=|>=|==|!=|<>|=|<|>)
      | (?P<punct>[(),])
      | (?P<word>[A-Za-z_][A-Za-z0-9_]*)
    )""",
    re.VERBOSE,
)
_OPS = {
    "=": pc.equal,
    "==": pc.equal,
    "!=": pc.not_equal,
    "<>": pc.not_equal,
    "<": pc.less,
    "<=": pc.less_equal,
    ">": pc.greater,
    ">=": pc.greater_equal,
}
_KEYWORDS = {"and", "or", "not", "in", "is", "null", "true", "false"}


class WhereError(StoreError):
    """The WHERE expression is malformed or names an unknown column."""


def parse_where(text: str, columns: Iterable[str]) -> pc.Expression:
    """Parse ``text`` into a pyarrow compute Expression over the given column names."""
    tokens = _tokenise(text)
    parser = _Parser(tokens, text, set(columns))
    expr = parser.expr()
    if parser.pos != len(tokens):
        raise WhereError(f"WHERE {text!r}: unexpected {tokens[parser.pos][1]!r}")
    return expr


def _tokenise(text: str) -> list[tuple[str, str]]:
    tokens, pos = [], 0
    text = text.rstrip()
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if not m or m.end() == pos:
            raise WhereError(f"WHERE {text!r}: cannot read {text[pos:].strip()[:20]!r}")
        kind = m.lastgroup
        tokens.append((kind, m.group(kind)))
        pos = m.end()
    return tokens


class _Parser:
    def __init__(self, tokens: list[tuple[str, str]], text: str, columns: set[str]):
        self.tokens, self.text, self.columns, self.pos = tokens, text, columns, 0

    def _peek(self) -> tuple[str, str] | None:
        return self.tokens[self.pos] if self.pos < len(self.tokens) else None

    def _word(self, *words: str) -> bool:
        tok = self._peek()
        if tok and tok[0] == "word" and tok[1].lower() in words:
            self.pos += 1
            return True
        return False

    def _punct(self, ch: str) -> bool:
        tok = self._peek()
        if tok and tok[0] == "punct" and tok[1] == ch:
            self.pos += 1
            return True
        return False

    def _fail(self, what: str) -> WhereError:
        tok = self._peek()
        got = repr(tok[1]) if tok else "the end"
        return WhereError(f"WHERE {self.text!r}: expected {what}, got {got}")

    def expr(self) -> pc.Expression:
        out = self.term()
        while self._word("or"):
            out = out | self.term()
        return out

    def term(self) -> pc.Expression:
        out = self.factor()
        while self._word("and"):
            out = out & self.factor()
        return out

    def factor(self) -> pc.Expression:
        if self._word("not"):
            return ~self.factor()
        if self._punct("("):
            out = self.expr()
            if not self._punct(")"):
                raise self._fail("')'")
            return out
        return self.test()

    def test(self) -> pc.Expression:
        tok = self._peek()
        if not tok or tok[0] != "word" or tok[1].lower() in _KEYWORDS:
            raise self._fail("a column name")
        name = tok[1]
        if name not in self.columns:
            raise WhereError(
                f"WHERE {self.text!r}: unknown column {name!r}; columns are: "
                + ", ".join(sorted(self.columns))
            )
        self.pos += 1
        field = pc.field(name)
        if self._word("is"):
            negate = self._word("not")
            if not self._word("null"):
                raise self._fail("'null'")
            return ~field.is_null() if negate else field.is_null()
        negate = self._word("not")
        if self._word("in"):
            if not self._punct("("):
                raise self._fail("'('")
            values = [self.literal()]
            while self._punct(","):
                values.append(self.literal())
            if not self._punct(")"):
                raise self._fail("')'")
            # A chain of equalities, not isin: a null then stays null under 'not', as in SQL.
            out = field == values[0]
            for v in values[1:]:
                out = out | (field == v)
            return ~out if negate else out
        if negate:
            raise self._fail("'in' after 'not'")
        tok = self._peek()
        if not tok or tok[0] != "op":
            raise self._fail("a comparison (=, !=, <, <=, >, >=), 'in' or 'is'")
        self.pos += 1
        return _OPS[tok[1]](field, self.literal())

    def literal(self) -> Any:
        tok = self._peek()
        if tok is None:
            raise self._fail("a value")
        kind, text = tok
        self.pos += 1
        if kind == "num":
            return float(text) if any(c in text for c in ".eE") else int(text)
        if kind == "str":
            return re.sub(r"\\(.)", r"\1", text[1:-1])
        if kind == "word" and text.lower() in ("true", "false"):
            return text.lower() == "true"
        self.pos -= 1
        raise self._fail("a number, a quoted string, true or false")


def filter_expression(filters: Any, columns: tuple[str, ...]) -> pc.Expression | None:
    """A read's ``filters`` (an Expression, a WHERE string or pyarrow.parquet's list of
    (column, op, value) tuples) as one Expression over ``columns`` (None: no filter)."""
    if filters is None or isinstance(filters, pc.Expression):
        return filters
    if isinstance(filters, str):
        return parse_where(filters, columns)
    if isinstance(filters, list):
        for item in filters:
            for term in item if item and isinstance(item[0], (list, tuple)) else [item]:
                if term[0] not in columns:
                    raise StoreError(f"filter on unknown column {term[0]!r}")
        return pq.filters_to_expression(filters)
    raise StoreError(
        f"filters must be an Expression, a WHERE string or a list of tuples, got {type(filters)}"
    )
