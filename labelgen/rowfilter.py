"""Row filters of :meth:`labelgen.reader.LabelSet.rows`: a small, safe expression language over column
names, its evaluation on Arrow tables, and row-group pruning from column statistics.

Public: :func:`parse`, :class:`Node` (:class:`Compare`, :class:`IsIn`, :class:`IsNull`,
:class:`Contains`, :class:`And`, :class:`Or`, :class:`Not`), :class:`ColumnStats`,
:func:`may_match`, :func:`mask`, :func:`columns_of`, :class:`WhereError`.

The string form (``rows(where="abs_rel < 0.1 and camera == 'CAM_FRONT'")``) is parsed by a
hand-written recursive-descent parser, never ``eval``: the only names are column names, the only
values literals. Grammar (keywords are case-insensitive)::

    expr       := term ('or' term)*
    term       := factor ('and' factor)*
    factor     := 'not' factor | '(' expr ')' | comparison
    comparison := operand (op operand)+          # a chain: 0.05 < abs_rel <= 0.1
                | NAME ['not'] 'in' list         # camera in ('CAM_FRONT', 'CAM_BACK')
                | literal ['not'] 'in' NAME      # 'sky' in patterns (a list column)
                | NAME 'is' ['not'] null         # error is null
                | NAME                           # a bool column: accepted, degenerate
    op         := '==' | '=' | '!=' | '<>' | '<' | '<=' | '>' | '>='
    operand    := NAME | literal
    list       := '(' literal (',' literal)* [','] ')' | '[' ... ']'
    literal    := number | 'string' | "string" | true | false | null | None

Every comparison names exactly one column and one literal. Semantics are Arrow's (and SQL's):
a comparison with a null value is null, ``not null`` is null, ``and``/``or`` are Kleene, and a row
is kept only where the whole filter is true; NaN compares false except ``!=``.

Pruning (:func:`may_match`) answers, for a row group, "can any row make the filter true?" from
each column's min, max and null count, with three-valued logic (it tracks whether a node can be
true and whether it can be false, so ``not`` and ``or`` prune soundly). Float columns are assumed
to possibly hold NaN (statistics do not count NaN), list columns have no usable statistics.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from labelgen.errors import LabelgenError

__all__ = [
    "WhereError",
    "Node",
    "Compare",
    "IsIn",
    "IsNull",
    "Contains",
    "And",
    "Or",
    "Not",
    "ColumnStats",
    "parse",
    "columns_of",
    "may_match",
    "mask",
    "check_types",
]

OPS = ("==", "!=", "<", "<=", ">", ">=")
_FLIP = {"==": "==", "!=": "!=", "<": ">", "<=": ">=", ">": "<", ">=": "<="}
_PC = {"==": pc.equal, "!=": pc.not_equal, "<": pc.less, "<=": pc.less_equal, ">": pc.greater, ">=": pc.greater_equal}


# What Arrow raises when a filter does not apply to a table's columns (a type it cannot compare, a
# kernel it lacks, a name it cannot find): turned into a WhereError/ReaderError naming the filter.
ARROW_FILTER_ERRORS: tuple[type[Exception], ...] = (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError)


class WhereError(LabelgenError, ValueError):
    """A filter that does not parse, names no column, or compares a column with a value of another kind."""


# --- the tree ------------------------------------------------------------------------------------


class Node:
    """A filter node; see the subclasses."""


@dataclass(frozen=True)
class Compare(Node):
    column: str
    op: str
    value: Any


@dataclass(frozen=True)
class IsIn(Node):
    column: str
    values: tuple[Any, ...]


@dataclass(frozen=True)
class IsNull(Node):
    column: str


@dataclass(frozen=True)
class Contains(Node):
    """``value in column`` for a list column (``'sky' in patterns``)."""

    column: str
    value: Any


@dataclass(frozen=True)
class And(Node):
    parts: tuple[Node, ...]


@dataclass(frozen=True)
class Or(Node):
    parts: tuple[Node, ...]


@dataclass(frozen=True)
class Not(Node):
    part: Node


def columns_of(node: Node) -> set[str]:
    """The column names a filter reads."""
    if isinstance(node, (And, Or)):
        return set().union(*(columns_of(p) for p in node.parts))
    if isinstance(node, Not):
        return columns_of(node.part)
    return {node.column}  # type: ignore[attr-defined]


# --- parsing -------------------------------------------------------------------------------------

_TOKEN = re.compile(
    r"""\s*(?:
      (?P<num>[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?)
    | (?P<str>'(?:[^'\\]|\\.)*'|"(?:[^"\\]|\\.)*")
    | (?P<op>==|!=|<>|<=|>=|<|>|=)
    | (?P<punct>[(),\[\]])
    | (?P<name>[A-Za-z_][A-Za-z0-9_]*)
    )""",
    re.X,
)
_KEYWORDS = {"and", "or", "not", "in", "is"}
_LITERAL_NAMES = {"true": True, "false": False, "null": None, "none": None}


@dataclass(frozen=True)
class _Tok:
    kind: str  # num, str, op, punct, name, kw, lit, end
    value: Any
    pos: int


class _Literal:
    """A literal operand during parsing (distinguishes the value None from 'no value')."""

    __slots__ = ("value",)

    def __init__(self, value: Any) -> None:
        self.value = value


def _tokens(text: str) -> list[_Tok]:
    out: list[_Tok] = []
    pos = 0
    while True:
        while pos < len(text) and text[pos].isspace():
            pos += 1
        if pos >= len(text):
            out.append(_Tok("end", None, pos))
            return out
        m = _TOKEN.match(text, pos)
        if m is None or m.end() == pos:
            raise WhereError(f"where={text!r}: unexpected character {text[pos]!r} at position {pos}")
        start = m.start(m.lastgroup)
        kind, raw = m.lastgroup, m.group(m.lastgroup)
        if kind == "num":
            value: Any = float(raw) if any(c in raw for c in ".eE") else int(raw)
            out.append(_Tok("lit", value, start))
        elif kind == "str":
            out.append(_Tok("lit", re.sub(r"\\(.)", r"\1", raw[1:-1]), start))
        elif kind == "op":
            out.append(_Tok("op", {"=": "==", "<>": "!="}.get(raw, raw), start))
        elif kind == "name" and raw.lower() in _KEYWORDS:
            out.append(_Tok("kw", raw.lower(), start))
        elif kind == "name" and raw.lower() in _LITERAL_NAMES:
            out.append(_Tok("lit", _LITERAL_NAMES[raw.lower()], start))
        else:
            out.append(_Tok(kind, raw, start))
        pos = m.end()


class _Parser:
    def __init__(self, text: str, columns: Mapping[str, pa.DataType]) -> None:
        self.text = text
        self.columns = columns
        self.toks = _tokens(text)
        self.i = 0

    # helpers
    def peek(self) -> _Tok:
        return self.toks[self.i]

    def take(self) -> _Tok:
        tok = self.toks[self.i]
        self.i += 1
        return tok

    def at(self, kind: str, value: Any = None) -> bool:
        tok = self.peek()
        return tok.kind == kind and (value is None or tok.value == value)

    def fail(self, what: str, tok: _Tok | None = None) -> WhereError:
        tok = tok or self.peek()
        got = "the end" if tok.kind == "end" else repr(self.text[tok.pos :].split()[0] if tok.kind != "end" else "")
        return WhereError(f"where={self.text!r}: expected {what} at position {tok.pos}, found {got}")

    def column(self, tok: _Tok) -> str:
        name = tok.value
        if name not in self.columns:
            raise WhereError(
                f"where={self.text!r}: {name!r} is not a column; filterable columns: {', '.join(sorted(self.columns))}"
            )
        return name

    # grammar
    def parse(self) -> Node:
        node = self.expr()
        if not self.at("end"):
            raise self.fail("'and', 'or' or the end")
        return node

    def expr(self) -> Node:
        parts = [self.term()]
        while self.at("kw", "or"):
            self.take()
            parts.append(self.term())
        return parts[0] if len(parts) == 1 else Or(tuple(parts))

    def term(self) -> Node:
        parts = [self.factor()]
        while self.at("kw", "and"):
            self.take()
            parts.append(self.factor())
        return parts[0] if len(parts) == 1 else And(tuple(parts))

    def factor(self) -> Node:
        if self.at("kw", "not"):
            self.take()
            return Not(self.factor())
        if self.at("punct", "("):
            self.take()
            node = self.expr()
            if not self.at("punct", ")"):
                raise self.fail("')'")
            self.take()
            return node
        return self.comparison()

    def operand(self) -> str | _Literal:
        tok = self.peek()
        if tok.kind == "name":
            self.take()
            return self.column(tok)
        if tok.kind == "lit":
            self.take()
            return _Literal(tok.value)
        raise self.fail("a column name or a value")

    def literal_list(self) -> tuple[Any, ...]:
        if not (self.at("punct", "(") or self.at("punct", "[")):
            raise self.fail("a list of values in ( ) or [ ]")
        close = ")" if self.take().value == "(" else "]"
        values: list[Any] = []
        while not self.at("punct", close):
            tok = self.take()
            if tok.kind != "lit":
                raise self.fail("a value", tok)
            values.append(tok.value)
            if self.at("punct", ","):
                self.take()
            elif not self.at("punct", close):
                raise self.fail(f"',' or '{close}'")
        self.take()
        if not values:
            raise WhereError(f"where={self.text!r}: an empty list matches nothing; remove the condition")
        return tuple(values)

    def comparison(self) -> Node:
        start = self.peek()
        left = self.operand()
        negate = False
        if self.at("kw", "not"):
            self.take()
            if not self.at("kw", "in"):
                raise self.fail("'in' after 'not'")
            negate = True
        if self.at("kw", "in"):
            self.take()
            if isinstance(left, str):
                node: Node = _is_in(left, self.literal_list())
            else:
                tok = self.peek()
                if tok.kind != "name":
                    raise self.fail("a list column after 'in'")
                self.take()
                node = Contains(self.column(tok), left.value)
            return Not(node) if negate else node
        if self.at("kw", "is"):
            self.take()
            if not isinstance(left, str):
                raise self.fail("a column name before 'is'", start)
            if self.at("kw", "not"):
                self.take()
                negate = True
            tok = self.take()
            if tok.kind != "lit" or tok.value is not None:
                raise self.fail("null after 'is'", tok)
            node = IsNull(left)
            return Not(node) if negate else node
        if not self.at("op"):
            if isinstance(left, str) and pa.types.is_boolean(self.columns[left]):
                return Compare(left, "==", True)
            raise self.fail("a comparison (==, !=, <, <=, >, >=, in, is)")
        parts: list[Node] = []
        while self.at("op"):
            op_tok = self.take()
            right = self.operand()
            parts.append(self.compare(left, op_tok.value, right, op_tok))
            left = right
        return parts[0] if len(parts) == 1 else And(tuple(parts))

    def compare(self, left: str | _Literal, op: str, right: str | _Literal, tok: _Tok) -> Node:
        if isinstance(left, str) and isinstance(right, _Literal):
            column, value = left, right.value
        elif isinstance(left, _Literal) and isinstance(right, str):
            column, value, op = right, left.value, _FLIP[op]
        else:
            both = "two columns" if isinstance(left, str) else "two values"
            raise WhereError(
                f"where={self.text!r}: {op!r} at position {tok.pos} compares {both}; each comparison needs one "
                "column and one value"
            )
        if value is None:
            if op not in ("==", "!="):
                raise WhereError(f"where={self.text!r}: {column} {op} null is never true; use 'is null'")
            return IsNull(column) if op == "==" else Not(IsNull(column))
        return Compare(column, op, value)


def _is_in(column: str, values: Iterable[Any]) -> Node:
    """``column in values``; a None among the values also selects null rows."""
    values = tuple(values)
    plain = tuple(v for v in values if v is not None)
    if len(plain) == len(values):
        return IsIn(column, plain)
    if not plain:
        return IsNull(column)
    return Or((IsIn(column, plain), IsNull(column)))


def is_in(column: str, values: Iterable[Any]) -> Node:
    """The node of ``column in values`` (a None among them selects null rows too)."""
    return _is_in(column, values)


def parse(text: str, columns: Mapping[str, pa.DataType]) -> Node:
    """Parse a where string over ``columns`` (name -> Arrow type); raises :class:`WhereError`."""
    if not isinstance(text, str) or not text.strip():
        raise WhereError(f'where={text!r}: an empty filter; pass a condition such as "abs_rel < 0.1"')
    node = _Parser(text, columns).parse()
    check_types(node, columns, f"where={text!r}")
    return node


# --- type checks ---------------------------------------------------------------------------------


def _kind(t: pa.DataType) -> str:
    if pa.types.is_boolean(t):
        return "bool"
    if pa.types.is_integer(t) or pa.types.is_floating(t):
        return "number"
    if pa.types.is_string(t) or pa.types.is_large_string(t):
        return "string"
    if pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
        return "list"
    return str(t)


def _value_kind(v: Any) -> str:
    if isinstance(v, bool):
        return "bool"
    if isinstance(v, (int, float)):
        return "number"
    if isinstance(v, str):
        return "string"
    return type(v).__name__


def check_types(node: Node, columns: Mapping[str, pa.DataType], where: str) -> None:
    """Raise :class:`WhereError` where a node compares a column with a value of another kind."""
    if isinstance(node, (And, Or)):
        for p in node.parts:
            check_types(p, columns, where)
        return
    if isinstance(node, Not):
        check_types(node.part, columns, where)
        return
    if isinstance(node, IsNull):
        return
    t = columns[node.column]  # type: ignore[attr-defined]
    kind = _kind(t)
    if isinstance(node, Contains):
        if kind != "list":
            raise WhereError(f"{where}: {node.column} is {t}, not a list column; '... in {node.column}' needs a list")
        inner = _kind(t.value_type)
        if _value_kind(node.value) != inner:
            raise WhereError(f"{where}: {node.column} holds {t.value_type} values, {node.value!r} is not one")
        return
    values = node.values if isinstance(node, IsIn) else (node.value,)  # type: ignore[attr-defined]
    if kind == "list":
        raise WhereError(f"{where}: {node.column} is a list column; test membership with \"'x' in {node.column}\"")
    for v in values:
        if _value_kind(v) != kind:
            raise WhereError(f"{where}: {node.column} is {t} but {v!r} is a {_value_kind(v)}")
        if kind == "number" and pa.types.is_integer(t) and isinstance(node, IsIn) and float(v) != int(v):
            raise WhereError(f"{where}: {node.column} is {t}; {v!r} is not an integer")
    if isinstance(node, Compare) and kind == "bool" and node.op not in ("==", "!="):
        raise WhereError(f"{where}: {node.column} is a bool column; compare it with == or !=")


# --- pruning from statistics ---------------------------------------------------------------------


@dataclass(frozen=True)
class ColumnStats:
    """What a row group's statistics say about one column (None: unknown)."""

    num_rows: int
    null_count: int | None = None
    min: Any = None
    max: Any = None
    has_min_max: bool = False
    floating: bool = False  # may hold NaN, which min/max do not reflect

    @classmethod
    def of_values(cls, values: list[Any], floating: bool = False) -> ColumnStats:
        """Exact statistics of an in-memory column (e.g. a scene's verdicts in one row group)."""
        present = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
        nulls = sum(v is None for v in values)
        if not present or isinstance(present[0], (list, tuple)):
            return cls(len(values), nulls, floating=floating)
        return cls(len(values), nulls, min(present), max(present), True, floating)


def _cmp_may(op: str, v: Any, lo: Any, hi: Any) -> tuple[bool, bool]:
    """(may be true, may be false) of ``x op v`` over non-null, non-NaN x in [lo, hi]."""
    if op == "==":
        return lo <= v <= hi, not (lo == hi == v)
    if op == "!=":
        return not (lo == hi == v), lo <= v <= hi
    if op == "<":
        return lo < v, hi >= v
    if op == "<=":
        return lo <= v, hi > v
    if op == ">":
        return hi > v, lo <= v
    return hi >= v, lo < v  # >=


def _may(node: Node, stats: Callable[[str], ColumnStats | None]) -> tuple[bool, bool]:
    if isinstance(node, And):
        results = [_may(p, stats) for p in node.parts]
        return all(t for t, _ in results), any(f for _, f in results)
    if isinstance(node, Or):
        results = [_may(p, stats) for p in node.parts]
        return any(t for t, _ in results), all(f for _, f in results)
    if isinstance(node, Not):
        t, f = _may(node.part, stats)
        return f, t
    s = stats(node.column)  # type: ignore[attr-defined]
    if s is None:
        return True, True
    nulls_known = s.null_count is not None
    if isinstance(node, IsNull):
        return (not nulls_known or s.null_count > 0), (not nulls_known or s.null_count < s.num_rows)
    if nulls_known and s.null_count >= s.num_rows:
        return False, False  # every value is null: the comparison is null on every row
    if isinstance(node, Contains) or not s.has_min_max:
        return True, True
    lo, hi = s.min, s.max
    try:
        if isinstance(node, IsIn):
            t = any(lo <= v <= hi for v in node.values if not (isinstance(v, float) and math.isnan(v)))
            f = not (lo == hi and lo in node.values)
        else:
            v = node.value  # type: ignore[attr-defined]
            if isinstance(v, float) and math.isnan(v):
                return True, True
            t, f = _cmp_may(node.op, v, lo, hi)  # type: ignore[attr-defined]
            if s.floating and node.op == "!=":  # type: ignore[attr-defined]
                t = True  # NaN != v is true
    except TypeError:  # statistics of another type than the value (e.g. bytes): keep the group
        return True, True
    if s.floating:
        f = True  # NaN compares false
    return bool(t), bool(f)


def may_match(node: Node | None, stats: Callable[[str], ColumnStats | None]) -> bool:
    """False only when the statistics prove that no row of the group makes ``node`` true."""
    return node is None or _may(node, stats)[0]


# --- exact evaluation ----------------------------------------------------------------------------


def _column(table: pa.Table, name: str, types: Mapping[str, pa.DataType]) -> pa.ChunkedArray | pa.Array:
    if name in table.column_names:
        return table.column(name)
    return pa.nulls(table.num_rows, type=types.get(name, pa.null()))  # a column this file lacks reads as null


def _eval(node: Node, table: pa.Table, types: Mapping[str, pa.DataType]) -> Any:
    if isinstance(node, And):
        out = _eval(node.parts[0], table, types)
        for p in node.parts[1:]:
            out = pc.and_kleene(out, _eval(p, table, types))
        return out
    if isinstance(node, Or):
        out = _eval(node.parts[0], table, types)
        for p in node.parts[1:]:
            out = pc.or_kleene(out, _eval(p, table, types))
        return out
    if isinstance(node, Not):
        return pc.invert(_eval(node.part, table, types))
    col = _column(table, node.column, types)  # type: ignore[attr-defined]
    if isinstance(node, IsNull):
        return pc.is_null(col)
    if isinstance(node, Contains):
        arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
        hit = np.zeros(len(arr), dtype=bool)
        flat = pc.list_flatten(arr)
        if len(flat):
            parents = pc.list_parent_indices(arr).to_numpy()
            eq = pc.fill_null(pc.equal(flat, pa.scalar(node.value, type=flat.type)), False).to_numpy(
                zero_copy_only=False
            )
            hit[parents[eq]] = True
        return pa.array(hit, mask=pc.is_null(arr).to_numpy(zero_copy_only=False))
    if isinstance(node, IsIn):
        values = pa.array(node.values, type=col.type) if not pa.types.is_null(col.type) else pa.array(node.values)
        return pc.if_else(pc.is_valid(col), pc.is_in(col, value_set=values), pa.scalar(None, pa.bool_()))
    value = pa.scalar(node.value)  # type: ignore[attr-defined]
    return _PC[node.op](col, value)  # type: ignore[attr-defined]


def mask(node: Node | None, table: pa.Table, types: Mapping[str, pa.DataType] | None = None) -> np.ndarray:
    """Boolean numpy mask of the rows of ``table`` where ``node`` is true (null counts as false).

    ``types``: the Arrow types of columns a table may lack (they read as null)."""
    if node is None:
        return np.ones(table.num_rows, dtype=bool)
    try:
        result = _eval(node, table, types or {})
    except ARROW_FILTER_ERRORS as exc:
        raise WhereError(f"filter {node!r} does not apply to the columns' types ({exc})") from None
    if isinstance(result, pa.Scalar):  # a filter over columns all absent from the table
        return np.full(table.num_rows, bool(result.as_py()), dtype=bool)
    return np.asarray(pc.fill_null(result, False).to_numpy(zero_copy_only=False), dtype=bool)
