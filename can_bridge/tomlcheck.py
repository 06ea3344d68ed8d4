"""Checking TOML configuration files into a list of problems, each with its line.

tomllib gives no positions, so :class:`Lines` finds the line of each table and
key; :class:`Checker` collects every problem of one file as ``FILE:LINE:
[section] key: what is wrong`` (FMPy's ``validate_fmu`` style: report all, then
stop). A section's keys are declared as a schema of :class:`Key` (type, default
or :data:`REQUIRED`, range check), or taken from a dataclass with
:func:`schema_of`. Scenarios (:mod:`can_bridge.scenario`) and each plant's
control app (``controller/plants/<plant>.py``) check their sections with it.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "REQUIRED",
    "TOML_ERROR_RE",
    "Check",
    "Checker",
    "Key",
    "Lines",
    "check_kind_table",
    "ge0",
    "gt0",
    "le0",
    "one_of",
    "probability",
    "resolve_file",
    "schema_of",
    "toml_type",
    "type_problem",
]

# --------------------------------------------------------------------------- line numbers

_BARE_OR_QUOTED = r"""(?:[A-Za-z0-9_-]+|"[^"]*"|'[^']*')"""
_DOTTED = rf"{_BARE_OR_QUOTED}(?:\s*\.\s*{_BARE_OR_QUOTED})*"
_HEADER_RE = re.compile(rf"^\s*\[\[?\s*({_DOTTED})\s*\]")
_KEY_RE = re.compile(rf"^\s*({_DOTTED})\s*=")
_PART_RE = re.compile(_BARE_OR_QUOTED)
TOML_ERROR_RE = re.compile(r"\(at line (\d+), column (\d+)\)")


def key_parts(dotted: str) -> tuple[str, ...]:
    return tuple(p.strip("\"'") for p in _PART_RE.findall(dotted))


class Lines:
    """Line of each table header and key in a TOML text (tomllib gives no positions)."""

    def __init__(self, text: str) -> None:
        self._lines: dict[tuple[str, ...], int] = {}
        table: tuple[str, ...] = ()
        indexed: tuple[str, ...] | None = None  # an [[array]] table: (*table, "[n]")
        arrays: dict[tuple[str, ...], int] = {}
        in_multiline: str | None = None
        for number, line in enumerate(text.splitlines(), start=1):
            if in_multiline is None:
                header = _HEADER_RE.match(line)
                key = None if header else _KEY_RE.match(line)
                if header:
                    table = key_parts(header.group(1))
                    self._lines.setdefault(table, number)
                    indexed = None
                    if line.lstrip().startswith("[["):
                        arrays[table] = arrays.get(table, -1) + 1
                        indexed = (*table, f"[{arrays[table]}]")
                        self._lines.setdefault(indexed, number)
                elif key:
                    self._lines.setdefault((*table, *key_parts(key.group(1))), number)
                    if indexed is not None:
                        self._lines.setdefault((*indexed, *key_parts(key.group(1))), number)
            for quote in ('"""', "'''"):
                if in_multiline in (None, quote) and line.count(quote) % 2 == 1:
                    in_multiline = quote if in_multiline is None else None
        self.last: int = max(1, len(text.splitlines()))

    def of(self, *path: str) -> int:
        """Line of ``path`` (section, key), else of its section, else 1."""
        for n in range(len(path), 0, -1):
            if path[:n] in self._lines:
                return self._lines[path[:n]]
        return 1


# --------------------------------------------------------------------------- checking


_TOML_TYPE = {
    str: "a string",
    int: "an integer",
    float: "a float",
    bool: "a boolean",
    list: "an array",
    dict: "a table",
}


def toml_type(value: object) -> str:
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "an array"
    return _TOML_TYPE.get(type(value), type(value).__name__)


def type_problem(value: object, want: type) -> str | None:
    """Why ``value`` (from tomllib) is not a ``want`` (float accepts integers), or None."""
    if want is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return f"must be a number, got {toml_type(value)} {value!r}"
        if not math.isfinite(value):
            return f"must be finite, got {value!r}"
        return None
    if want is int and isinstance(value, bool):
        return f"must be an integer, got a boolean {value!r}"
    if not isinstance(value, want):
        return f"must be {_TOML_TYPE[want]}, got {toml_type(value)} {value!r}"
    return None


Check = Callable[[Any], str | None]


def gt0(v: float) -> str | None:
    return None if v > 0.0 else f"must be > 0, got {v!r}"


def ge0(v: float) -> str | None:
    return None if v >= 0.0 else f"must be >= 0, got {v!r}"


def le0(v: float) -> str | None:
    return None if v <= 0.0 else f"must be <= 0, got {v!r}"


def probability(v: float) -> str | None:
    return None if 0.0 <= v <= 1.0 else f"must be a probability in 0..1, got {v!r}"


def one_of(*choices: str) -> Check:
    def check(v: str) -> str | None:
        return None if v in choices else f"must be one of {', '.join(choices)}; got {v!r}"

    return check


@dataclass(frozen=True)
class Key:
    """One key of a section: its type, default (``REQUIRED`` if none) and range check."""

    type: type
    default: Any
    check: Check | None = None


REQUIRED = object()


class Checker:
    """Collects the problems of one scenario file, each with its line."""

    def __init__(self, path: Path, text: str) -> None:
        self.path = path
        self.lines = Lines(text)
        self.problems: list[tuple[int, str]] = []  # (line, problem)

    def add(self, section: str | None, key: str | None, what: str, line: int | None = None) -> None:
        # a key may be a dotted path into a sub-table, e.g. "bridge_rx[1].drop_p": the
        # line of that key of the second [[faults.bridge_rx]] table, else of its table
        parts = () if key is None else tuple(re.sub(r"\[(\d+)\]", r".[\1]", key).split("."))
        where = self.lines.of(*(p for p in (section, *parts) if p is not None))
        if section is None:
            label = key or ""
        else:
            label = f"[{section}]" if key is None else f"[{section}] {key}"
        self.problems.append((line or where, f"{self.path}:{line or where}: {label}: {what}"))

    def table(self, data: dict[str, Any], section: str | None) -> dict[str, Any]:
        """``data[section]`` if it is a table (or absent: empty); a problem otherwise."""
        if section is None:
            return data
        raw = data.get(section, {})
        if not isinstance(raw, dict):
            self.add(None, section, f"must be a table [{section}], got {toml_type(raw)}")
            return {}
        return raw

    def keys(
        self,
        raw: dict[str, Any],
        section: str | None,
        schema: Mapping[str, Key],
        ignore: tuple[str, ...] = (),
        what: str = "",
        prefix: str = "",
    ) -> dict[str, Any]:
        """Check ``raw`` against ``schema``; return the valid values, defaults filled in.

        A key with a problem is left out of the result, so that cross-checks
        that need it can see that it is not available.
        """
        out: dict[str, Any] = {}
        for key, value in raw.items():
            if key in ignore:
                continue
            spec = schema.get(key)
            if spec is None:
                close = difflib.get_close_matches(key, list(schema), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                known = ", ".join(schema) or "none"
                self.add(section, prefix + key, f"unknown key{what} (known: {known}){hint}")
                continue
            problem = type_problem(value, spec.type)
            if problem is None and spec.check is not None:
                problem = spec.check(value)
            if problem is not None:
                self.add(section, prefix + key, problem)
                continue
            out[key] = float(value) if spec.type is float else value
        for key, spec in schema.items():
            if key in out or key in raw:
                continue
            if spec.default is REQUIRED:
                self.add(section, prefix + key, f"missing{what}: this key is required")
            else:
                out[key] = spec.default
        return out


def schema_of(cls: type, exclude: tuple[str, ...] = ()) -> dict[str, Key]:
    """A section schema from a dataclass's fields (types and defaults)."""
    return {
        f.name: Key(
            {"float": float, "int": int, "str": str, "bool": bool}[str(f.type)],
            REQUIRED if f.default is dataclasses.MISSING else f.default,
        )
        for f in dataclasses.fields(cls)
        if f.name not in exclude
    }


def check_kind_table(
    checker: Checker, section: str, raw: dict[str, Any], kinds: Mapping[str, type]
) -> Any:
    """A section whose ``kind`` key selects a dataclass, whose fields are the other keys.

    Returns
    -------
    object or None
        An instance of ``kinds[raw["kind"]]``, or None when a problem was added.
    """
    kind = raw.get("kind")
    if kind is None:
        checker.add(section, "kind", f"missing: must be one of {', '.join(kinds)}")
        return None
    problem = type_problem(kind, str) or one_of(*kinds)(kind)
    if problem is not None:
        checker.add(section, "kind", problem)
        return None
    cls = kinds[kind]
    schema = schema_of(cls)
    values = checker.keys(raw, section, schema, ignore=("kind",), what=f" for kind {kind!r}")
    if set(values) != set(schema):
        return None
    return cls(**values)


_PACKAGE_REF = re.compile(r"^([A-Za-z_][A-Za-z0-9_.]*):(?!//)(.+)$")


def resolve_file(value: str, folder: Path) -> Path:
    """A file a configuration names: ``package:path/inside`` (a data file shipped in an
    installed package, wherever it is installed), else a path relative to ``folder`` (the
    configuration file's own). The file need not exist."""
    import importlib.util

    found = _PACKAGE_REF.match(value)
    if found and len(found.group(1)) > 1:  # not a Windows drive letter
        spec = importlib.util.find_spec(found.group(1))
        if spec is not None and spec.submodule_search_locations:
            return Path(next(iter(spec.submodule_search_locations))) / found.group(2)
    return folder / Path(value).expanduser()
