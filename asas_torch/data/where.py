"""A small filter language over the columns of a table (the archive index).

The ``where`` language (:func:`parse_where`): clauses joined by ``and``,
each ``FIELD OP VALUE`` (OP one of ``= == != < <= > >=``), ``FIELD between A
and B`` (inclusive) or ``FIELD in (A, B, ...)``. FIELD is an index column;
values are numbers, bare words (``NAV_RIGHT_B``, ``2022-03-24``) or quoted
strings (``'...'`` or ``"..."``); ``readable`` takes ``true`` / ``false``.
Keywords and string comparisons ignore case. A row whose FIELD is null
matches no clause on it (``!=`` included). No Python is evaluated.

It is parsed by hand (a tokenizer and one pass over the clauses) and
applied with ``pyarrow.compute``; errors quote the expression and the
character where it went wrong.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

__all__ = ["Clause", "Where", "parse_where"]


_OPS = ("=", "!=", "<", "<=", ">", ">=")
_TOKEN = re.compile(
    r"""\s*(?:
        (?P<str>"[^"]*"|'[^']*')
      | (?P<op>==|!=|<=|>=|=|<|>)
      | (?P<punct>[(),])
      | (?P<word>[^\s"'(),=!<>]+)
      | (?P<bad>\S)
    )""",
    re.VERBOSE,
)
_INT = re.compile(r"[+-]?\d+\Z")
_FLOAT = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?\Z")
_BOOLS = {"true": True, "yes": True, "1": True, "false": False, "no": False, "0": False}
_INT64 = 2**63


@dataclass(frozen=True)
class _Token:
    kind: str  # "str", "op", "punct", "word", "end"
    text: str  # the value (a quoted string without its quotes)
    pos: int  # 0-based character offset in the expression


@dataclass(frozen=True)
class Clause:
    """One condition: ``op`` is one of ``= != < <= > >= between in``;
    ``values`` are typed for the column (lower-cased text for strings)."""

    field: str
    op: str
    values: tuple


@dataclass(frozen=True)
class Where:
    """A parsed ``where`` expression: all clauses must hold."""

    text: str
    clauses: tuple[Clause, ...]

    def mask(self, table: pa.Table) -> np.ndarray:
        """``(len(table),)`` bool: the rows that match every clause."""
        import pyarrow.compute as pc

        out = np.ones(table.num_rows, dtype=bool)
        for clause in self.clauses:
            if clause.field not in table.column_names:
                raise ValueError(f"where {self.text!r}: the table has no column {clause.field!r}")
            column = table.column(clause.field)
            if pa.types.is_string(column.type) or pa.types.is_large_string(column.type):
                column = pc.utf8_lower(column)
            if clause.op == "in":
                values = list(clause.values)
                if any(isinstance(v, float) for v in values):  # compare an int column as floats
                    column, values = pc.cast(column, pa.float64()), [float(v) for v in values]
                hit = pc.is_in(column, value_set=pa.array(values, type=column.type))
                hit = pc.and_kleene(hit, pc.is_valid(column))
            elif clause.op == "between":
                lo, hi = (pa.scalar(v) for v in clause.values)
                hit = pc.and_kleene(pc.greater_equal(column, lo), pc.less_equal(column, hi))
            else:
                fn = {"=": pc.equal, "!=": pc.not_equal, "<": pc.less, "<=": pc.less_equal,
                      ">": pc.greater, ">=": pc.greater_equal}[clause.op]
                hit = fn(column, pa.scalar(clause.values[0]))
            out &= np.asarray(pc.fill_null(hit, False).to_numpy(zero_copy_only=False), dtype=bool)
        return out


def _tokens(text: str) -> list[_Token]:
    out = []
    pos = 0
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None:  # only trailing whitespace left
            break
        kind = m.lastgroup
        start = m.start(kind)
        value = m.group(kind)
        if kind == "bad":
            if value in "\"'":
                raise _error(text, start, f"unterminated string (the {value} is never closed)")
            raise _error(text, start, f"unexpected character {value!r}")
        if kind == "str":
            value = value[1:-1]
        out.append(_Token(kind, value, start))
        pos = m.end()
    out.append(_Token("end", "", len(text)))
    return out


def _error(text: str, pos: int, what: str) -> ValueError:
    return ValueError(f"bad where expression {text!r}: {what} at character {pos + 1}")


def _found(tok: _Token) -> str:
    return "the end" if tok.kind == "end" else repr(tok.text)


def _is_kw(tok: _Token, word: str) -> bool:
    return tok.kind == "word" and tok.text.lower() == word


def _typed(text: str, tok: _Token, field: pa.Field) -> Any:
    """A value token as the column's type (raises naming field and token)."""
    if tok.kind not in ("word", "str"):
        raise _error(text, tok.pos, f"expected a value for {field.name}, found {_found(tok)}")
    raw = tok.text
    if pa.types.is_string(field.type):
        return raw.lower()
    if pa.types.is_boolean(field.type):
        if raw.lower() not in _BOOLS:
            raise _error(text, tok.pos, f"{field.name} is true or false, not {raw!r}")
        return _BOOLS[raw.lower()]
    number = raw.strip()
    if _INT.match(number) and len(number) <= 40:  # (longer: a float; int() refuses > 4300 digits)
        value = int(number)
        # Past int64 Arrow cannot compare it as an integer; as a float it still orders right.
        return value if pa.types.is_integer(field.type) and -_INT64 <= value < _INT64 else float(value)
    if _FLOAT.match(number):
        return float(number)
    raise _error(text, tok.pos, f"{field.name} holds numbers; {raw!r} is not a number")


def parse_where(text: str, schema: pa.Schema) -> Where:
    """Parse a ``where`` expression over the columns of ``schema`` (the
    language is in the module docstring; values are typed by their column).

    Example:
        >>> from asas_torch.data.index import INDEX_SCHEMA
        >>> w = parse_where("camera=NAVCAM and sol between 100 and 200", INDEX_SCHEMA)
        >>> [(c.field, c.op, c.values) for c in w.clauses]
        [('camera', '=', ('navcam',)), ('sol', 'between', (100, 200))]

    Raises:
        ValueError: the message quotes the expression and says what was
            wrong at which character (an unknown field lists the columns).
    """
    if not isinstance(text, str):
        raise ValueError(f"a where expression is text, got {type(text).__name__}")
    toks = _tokens(text)
    if toks[0].kind == "end":
        raise ValueError(f"bad where expression {text!r}: it is empty")
    fields = {f.name: f for f in schema}
    clauses = []
    i = 0
    while True:
        tok = toks[i]
        if tok.kind != "word":
            raise _error(text, tok.pos, f"expected a field name, found {_found(tok)}")
        field = fields.get(tok.text.lower())
        if field is None:
            raise _error(text, tok.pos, f"unknown field {tok.text!r} (fields: {', '.join(schema.names)})")
        op = toks[i + 1]
        if op.kind == "op":
            value = _typed(text, toks[i + 2], field)
            clauses.append(Clause(field.name, "=" if op.text == "==" else op.text, (value,)))
            i += 3
        elif _is_kw(op, "between"):
            lo = _typed(text, toks[i + 2], field)
            if not _is_kw(toks[i + 3], "and"):
                raise _error(text, toks[i + 3].pos, f"expected 'and' after '{field.name} between {toks[i + 2].text}', "
                             f"found {_found(toks[i + 3])}")
            hi = _typed(text, toks[i + 4], field)
            clauses.append(Clause(field.name, "between", (lo, hi)))
            i += 5
        elif _is_kw(op, "in"):
            if not (toks[i + 2].kind == "punct" and toks[i + 2].text == "("):
                raise _error(text, toks[i + 2].pos,
                             f"expected '(' after '{field.name} in', found {_found(toks[i + 2])}")
            values = []
            j = i + 3
            while True:
                values.append(_typed(text, toks[j], field))
                sep = toks[j + 1]
                if sep.kind == "punct" and sep.text == ")":
                    break
                if not (sep.kind == "punct" and sep.text == ","):
                    raise _error(text, sep.pos, f"expected ',' or ')' in the list of {field.name}, found {_found(sep)}")
                j += 2
            clauses.append(Clause(field.name, "in", tuple(values)))
            i = j + 2
        else:
            raise _error(text, op.pos, f"expected an operator ({', '.join(_OPS)}, ==, between, in) after "
                         f"{field.name!r}, found {_found(op)}")
        tok = toks[i]
        if tok.kind == "end":
            break
        if not _is_kw(tok, "and"):
            raise _error(text, tok.pos, f"expected 'and' or the end, found {_found(tok)}")
        i += 1
    return Where(text, tuple(clauses))
