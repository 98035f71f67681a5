"""Declared config tables: every key with its type, unit, default, bounds and meaning.

A scene (or an experiment's settings) declares its TOML tables as ``{key: Key}`` dicts;
:func:`validate` checks a parsed document against them (an unknown table or key, a wrong type,
a non-finite number, a value out of bounds or not among the choices is an InputError naming
the file, the table and the key) and fills in the defaults. The same declarations write the key
tables of the documentation (:func:`markdown_table`), so the docs cannot drift from what the
reader accepts.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import NamedTuple

from diffdem.errors import InputError, plain

NUMBER, INTEGER, STRING = "number", "integer", "string"
#: lists of numbers or strings (each element checked as its scalar kind)
NUMBERS, STRINGS = "numbers", "strings"
_ELEMENT = {NUMBERS: NUMBER, STRINGS: STRING}


class Key(NamedTuple):
    kind: str  # NUMBER, INTEGER, STRING, or a list of them: NUMBERS, STRINGS
    default: object  # None: optional, no default (absent unless given)
    unit: str = "–"
    doc: str = ""
    lo: float | None = None
    hi: float | None = None
    open: tuple = (False, False)  # (lower bound open, upper bound open)
    choices: tuple = ()
    default_text: str | None = None  # for the docs, when the default is computed elsewhere

    def allowed(self) -> str:
        """The allowed values in words (messages and docs)."""
        if self.choices:
            return ", ".join(f'"{c}"' for c in self.choices)
        if self.lo is None and self.hi is None:
            return "any" if self.kind in (STRING, STRINGS) else "finite"
        lo = "" if self.lo is None else f"{'>' if self.open[0] else '>='} {self.lo:g}"
        hi = "" if self.hi is None else f"{'<' if self.open[1] else '<='} {self.hi:g}"
        return " and ".join(s for s in (lo, hi) if s)


Tables = Mapping[str, Mapping[str, Key]]


def check(value, key: Key, where: str):
    """``value`` typed and bounded as ``key`` says; InputError naming ``where`` otherwise."""
    if key.kind in _ELEMENT:
        if not isinstance(value, list):
            raise InputError(f"{where} must be a list, got {plain(value)}")
        element = key._replace(kind=_ELEMENT[key.kind])
        return [check(v, element, f"{where}[{i}]") for i, v in enumerate(value)]
    if key.kind in (NUMBER, INTEGER):
        if isinstance(value, bool) or not isinstance(value, int | float) or (
                key.kind == INTEGER and not isinstance(value, int)):
            need = "an integer" if key.kind == INTEGER else "a number"
            raise InputError(f"{where} must be {need}, got {plain(value)}")
        if not math.isfinite(value):
            raise InputError(f"{where} must be finite, got {plain(value)}")
        below = key.lo is not None and (value <= key.lo if key.open[0] else value < key.lo)
        above = key.hi is not None and (value >= key.hi if key.open[1] else value > key.hi)
        if below or above:
            raise InputError(f"{where} must be {key.allowed()}, got {plain(value)}")
        return float(value) if key.kind == NUMBER else value
    if not isinstance(value, str):
        raise InputError(f"{where} must be a string, got {plain(value)}")
    if key.choices and value not in key.choices:
        raise InputError(f"{where} must be one of {key.allowed()}, got {plain(value)}")
    return value


def validate(doc: Mapping, tables: Tables, source: str, docs: str = "") -> dict[str, dict]:
    """Check a parsed TOML document against ``tables``; every table in the result, with the
    given values and the defaults of the keys not given (optional keys without a default are
    left out). ``docs`` names the page that documents the keys (said with unknown ones)."""
    see = f"; every key: {docs}" if docs else ""
    for table, body in doc.items():
        if table not in tables:
            raise InputError(f"{source}: unknown table [{table}] (known: {', '.join(tables)}"
                             f"{see})")
        if not isinstance(body, dict):
            raise InputError(f"{source}: '{table}' must be a table [{table}]")
        for k in body:
            if k not in tables[table]:
                raise InputError(f"{source}: {table}.{k} is not a known key (known in "
                                 f"[{table}]: {', '.join(tables[table])}{see})")
    out = {}
    for table, keys in tables.items():
        body = doc.get(table, {})
        out[table] = {k: check(body[k], key, f"{source}: {table}.{k}") if k in body
                      else key.default for k, key in keys.items()
                      if k in body or key.default is not None}
    return out


def markdown_table(keys: Mapping[str, Key]) -> str:
    """The docs' table of one config table: key, type, unit, default, allowed, meaning."""
    rows = ["| key | type | unit | default | allowed | meaning |", "|---|---|---|---|---|---|"]
    for k, key in keys.items():
        default = key.default_text or ("none" if key.default is None else
                                       f"`{key.default}`" if key.kind in _ELEMENT else
                                       f'`"{key.default}"`' if key.kind == STRING
                                       else f"`{key.default:g}`" if key.kind == NUMBER
                                       else f"`{key.default}`")
        rows.append(f"| `{k}` | {key.kind} | {key.unit} | {default} | {key.allowed()} | "
                    f"{key.doc} |")
    return "\n".join(rows)


def replace_tables(text: str, tables: Tables) -> str:
    """``text`` (Markdown) with the block between ``<!-- keys: TABLE -->`` and ``<!-- /keys -->``
    replaced by :func:`markdown_table` of that table, for each such block."""
    import re

    def fill(m):
        return f"{m.group(1)}\n{markdown_table(tables[m.group(2)])}\n{m.group(3)}"

    return re.sub(r"(<!-- keys: (\w+) -->)\n(?:.*?\n)??(<!-- /keys -->)", fill, text,
                  flags=re.S)
