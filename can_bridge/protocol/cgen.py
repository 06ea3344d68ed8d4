"""Generate the compiled codec's C sources from DBC files (build time).

For every DBC, ``cantools``' own C generator (the code behind ``cantools
generate_c_source``) writes the pack/unpack functions of its messages; this
module adds a table per message (signal names, scaling, ranges, value tables,
the E2E data ID) and a pack/unpack wrapper over cantools' structs. The
hand-written part, E2E Profiles 1 and 4 and the CPython module, lives in ``csrc/``.

A compiled message is found at run time by its *layout key*
(:func:`message_key`), a digest of everything that decides its bytes: an edited
DBC, or a user's own DBC, simply has no compiled twin and stays on cantools.

This module imports only the standard library and cantools: the PEP 517
backend loads it by file path before hilcan's dependencies are installed.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Iterable
from pathlib import Path

import cantools
from cantools.database.can import Database, Message
from cantools.database.can.c_source import CodeGenMessage, generate

#: Bump when the generated code's behaviour changes: old builds then match nothing.
GENERATOR_VERSION = 2
#: Where each E2E profile puts its header signals (codec.py's contract):
#: profile -> name -> (start, length, byte order).
E2E_LAYOUTS = {
    1: {"CRC": (0, 8, "little_endian"), "Counter": (8, 4, "little_endian")},
    4: {
        "Length": (7, 16, "big_endian"),
        "Counter": (23, 16, "big_endian"),
        "DataID": (39, 32, "big_endian"),
        "CRC": (71, 32, "big_endian"),
    },
}
#: Message attribute with the 16-bit E2E data ID.
DATA_ID_ATTRIBUTE = "E2EDataID"
#: Message attribute naming the E2E profile (1 when absent).
PROFILE_ATTRIBUTE = "E2EProfile"
#: Largest raw signal the compiled code handles: its values are exact doubles.
MAX_SIGNAL_BITS = 52
#: The hand-written C next to this module.
CSRC_DIR = Path(__file__).parent / "csrc"
#: Name of the extension module (``can_bridge.protocol._ccodec``).
MODULE_NAME = "_ccodec"


def dbc_files(root: Path) -> list[Path]:
    """Every ``*.dbc`` under ``root``, recursively, in a stable order."""
    return sorted(p for p in root.rglob("*.dbc") if p.is_file())


def load_dbc(path: Path) -> Database:
    """Load a DBC the way :func:`can_bridge.protocol.load_protocol` does (cp1252, not strict)."""
    text = path.read_text(encoding="cp1252")
    database = cantools.database.load_string(text, database_format="dbc", strict=False)
    assert isinstance(database, Database)
    return database


def data_id(message: Message) -> int | None:
    """The message's ``E2EDataID`` attribute, or ``None``."""
    attr = message.dbc.attributes.get(DATA_ID_ATTRIBUTE) if message.dbc else None
    value = None if attr is None else attr.value
    return value if isinstance(value, int) and 0 <= value <= 0xFFFF else None


def profile_of(message: Message) -> object:
    """The message's ``E2EProfile`` attribute (1 when absent)."""
    attr = message.dbc.attributes.get(PROFILE_ATTRIBUTE) if message.dbc else None
    return 1 if attr is None else attr.value


def message_key(message: Message) -> str:
    """A digest of everything that decides a message's bytes and decoded values.

    Identifier, length, E2E data ID, and per signal (in order) name, position,
    byte order, signedness, scaling (and whether it decodes to int or float),
    range and value table. Equal keys mean equal frames for equal values.
    """
    parts: list[object] = [
        GENERATOR_VERSION,
        message.frame_id,
        message.is_extended_frame,
        message.length,
        data_id(message),
        profile_of(message),
    ]
    for sig in message.signals:
        conv = sig.conversion
        parts.append(
            (
                sig.name,
                sig.start,
                sig.length,
                sig.byte_order,
                sig.is_signed,
                conv.is_float,
                type(conv).__name__,
                repr(sig.scale),
                repr(sig.offset),
                repr(sig.minimum),
                repr(sig.maximum),
                sorted((int(k), str(v)) for k, v in (sig.choices or {}).items()),
            )
        )
    return hashlib.sha256(repr(parts).encode()).hexdigest()


def unsupported(message: Message) -> str | None:
    """Why the compiled codec does not take ``message``, or ``None`` if it does."""
    if message.is_multiplexed() or message.is_container:
        return "multiplexed or container message"
    if not 0 < message.length <= 64:
        return f"DLC {message.length} (a CAN or CAN FD frame carries 1..64 bytes)"
    if data_id(message) is None:
        return f"no {DATA_ID_ATTRIBUTE}"
    number = profile_of(message)
    if number not in E2E_LAYOUTS:
        return f"E2E Profile {number} (the compiled code implements Profiles 1 and 4)"
    if number == 4 and message.length < 12:
        return f"DLC {message.length}: shorter than Profile 4's header"
    names = {s.name: s for s in message.signals}
    for name, (start, length, order) in E2E_LAYOUTS[number].items():
        sig = names.get(name)
        if (
            sig is None
            or (sig.start, sig.length, sig.byte_order) != (start, length, order)
            or sig.is_signed
            or sig.scale != 1
            or sig.offset != 0
        ):
            at = f"{start}|{length}@{1 if order == 'little_endian' else 0}+"
            return f"no Profile {number} {name} signal at {at}"
    try:
        message.refresh(strict=True)  # overlapping signals, signals beyond the frame
    except cantools.database.Error as exc:
        return str(exc)
    for sig in message.signals:
        if sig.conversion.is_float:
            return f"signal {sig.name} is an IEEE float"
        if sig.length > MAX_SIGNAL_BITS:
            return f"signal {sig.name} has {sig.length} bits (at most {MAX_SIGNAL_BITS})"
        if sig.minimum is None or sig.maximum is None:
            return f"signal {sig.name} has no range"
        raw_max = 1 << sig.length
        if abs(raw_max * float(sig.scale)) + abs(float(sig.offset)) >= 2.0**53:
            return f"signal {sig.name}'s physical values are not exact doubles"
    return None


def _c_double(value: float) -> str:
    """An exact C literal for a double (hexadecimal floating point)."""
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"non-finite constant {value}")
    return value.hex()


def _c_string(text: str) -> str:
    return '"' + text.encode("utf-8").decode("ascii", "backslashreplace").replace('"', '\\"') + '"'


def _c_identifier(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", text)


def _signal_entry(message: Message, index: int, prefix: str) -> tuple[str, str | None]:
    """The ``hc_signal`` initializer of one signal, and its choice table (if any)."""
    sig = message.signals[index]
    conv = sig.conversion
    int_valued = isinstance(conv.raw_to_scaled(1, False), int)
    identity = sig.scale == 1 and sig.offset == 0
    choices = sig.choices or {}
    table = None
    table_name = "NULL"
    if choices:
        table_name = f"{prefix}_choices_{index}"
        rows = ", ".join(
            f"{{{conv.choice_to_number(str(name))}LL, {_c_string(str(name))}}}"
            for name in dict.fromkeys(str(v) for v in choices.values())
        )
        table = f"static const hc_choice {table_name}[] = {{{rows}}};"
    nchoices = len(dict.fromkeys(str(v) for v in choices.values()))
    half_lsb = abs(sig.scale) / 2
    raw_lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
    raw_hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    fields = [
        f".name = {_c_string(sig.name)}",
        f".payload = {0 if sig.name in E2E_LAYOUTS[profile_of(message)] else 1}",
        f".int_valued = {int(int_valued)}",
        f".identity = {int(identity)}",
        f".iscale = {int(sig.scale) if int_valued else 0}LL",
        f".ioffset = {int(sig.offset) if int_valued else 0}LL",
        f".scale = {_c_double(sig.scale)}",
        f".offset = {_c_double(sig.offset)}",
        f".minimum = {_c_double(sig.minimum)}",
        f".maximum = {_c_double(sig.maximum)}",
        # codec.py's receive range, min - |scale|/2 .. max + |scale|/2, as Python computes it
        f".rx_low = {_c_double(sig.minimum - half_lsb)}",
        f".rx_high = {_c_double(sig.maximum + half_lsb)}",
        f".raw_min = {raw_lo}LL",
        f".raw_max = {raw_hi}LL",
        f".nchoices = {nchoices}",
        f".choices = {table_name}",
    ]
    return "{" + ", ".join(fields) + "}", table


def _message_code(message: Message, database_name: str, key: str) -> tuple[str, str]:
    """C code (wrappers and tables) of one message, and its ``hc_message`` initializer."""
    cg = CodeGenMessage(message)
    base = f"{database_name}_{cg.snake_name}"
    struct = f"struct {base}_t"
    prefix = f"hc_{base}"
    lines = [f"/* {message.name} (frame ID {message.frame_id:#010x}) */"]
    assign = []
    fetch = []
    for i, cs in enumerate(cg.cg_signals):
        assign.append(f"    s.{cs.snake_name} = ({cs.type_name})raw[{i}];")
        fetch.append(f"    raw[{i}] = (int64_t)s.{cs.snake_name};")
    lines += [
        f"static int {prefix}_pack(uint8_t *dst, const int64_t *raw)",
        "{",
        f"    {struct} s;",
        *assign,
        f"    return {base}_pack(dst, &s, {message.length}u);",
        "}",
        f"static int {prefix}_unpack(int64_t *raw, const uint8_t *src)",
        "{",
        f"    {struct} s;",
        f"    int rc = {base}_unpack(&s, src, {message.length}u);",
        *fetch,
        "    return rc;",
        "}",
    ]
    entries = []
    for i in range(len(message.signals)):
        entry, table = _signal_entry(message, i, prefix)
        if table:
            lines.append(table)
        entries.append("    " + entry)
    lines += [f"static const hc_signal {prefix}_signals[] = {{", ",\n".join(entries), "};", ""]
    names = [s.name for s in message.signals]
    did = data_id(message)
    assert did is not None
    profile = profile_of(message)
    extra = (names.index("Length"), names.index("DataID")) if profile == 4 else (0, 0)
    init = (
        f"    {{{_c_string(key)}, {_c_string(message.name)}, {message.frame_id:#x}u, "
        f"{message.length}u, {did}u, {len(names)}u, {names.index('CRC')}u, "
        f"{names.index('Counter')}u, {prefix}_signals, {prefix}_pack, {prefix}_unpack, "
        f"{profile}, {extra[0]}u, {extra[1]}u}}"
    )
    return "\n".join(lines), init


def database_name(path: Path, root: Path) -> str:
    """C prefix of a DBC's generated code: its path under ``root``, as an identifier."""
    rel = path.resolve().relative_to(root.resolve()).with_suffix("")
    return "hc_" + _c_identifier("_".join(rel.parts)).lower()


def generate_sources(
    dbc_paths: Iterable[Path], root: Path, out_dir: Path, *, say: object = None
) -> list[Path]:
    """Write the C sources of the compiled codec for ``dbc_paths`` into ``out_dir``.

    Parameters
    ----------
    dbc_paths : iterable of Path
        DBC files; each gets its cantools-generated ``<name>.c``/``.h``.
    root : Path
        Folder the DBC paths are named relative to (for unique C prefixes).
    out_dir : Path
        Output folder (created).
    say : callable, optional
        Called with one line per skipped file or message.

    Returns
    -------
    list[Path]
        The ``.c`` files to compile (cantools' and the message tables).
    """
    report = say if callable(say) else (lambda _line: None)
    out_dir.mkdir(parents=True, exist_ok=True)
    sources: list[Path] = []
    includes: list[str] = []
    bodies: list[str] = []
    inits: list[str] = []
    seen: set[str] = set()
    for path in dbc_paths:
        try:
            database = load_dbc(path)
        except (OSError, UnicodeDecodeError, ValueError, cantools.database.Error) as exc:
            report(f"{path}: not compiled, cantools cannot load it: {exc}")
            continue
        chosen = []
        for message in database.messages:
            why = unsupported(message)
            key = message_key(message) if why is None else ""
            if why is not None:
                report(f"{path}: {message.name} not compiled: {why}")
            elif key not in seen:
                seen.add(key)
                chosen.append((message, key))
        if not chosen:
            continue
        name = database_name(path, root)
        header, source, _, _ = generate(
            database, name, f"{name}.h", f"{name}.c", f"{name}_fuzzer.c", False
        )
        (out_dir / f"{name}.h").write_text(header)
        (out_dir / f"{name}.c").write_text(source)
        sources.append(out_dir / f"{name}.c")
        includes.append(f'#include "{name}.h"')
        for message, key in chosen:
            body, init = _message_code(message, name, key)
            bodies.append(body)
            inits.append(init)
    table = [
        "/* Generated by can_bridge/protocol/cgen.py from the shipped DBC files: do not edit. */",
        "#include <stddef.h>",
        "#include <stdint.h>",
        '#include "hc_codec.h"',
        *includes,
        "",
        *bodies,
        "const hc_message hc_messages[] = {",
        ",\n".join(inits) if inits else "    {0}",
        "};",
        f"const size_t hc_message_count = {len(inits)}u;",
        "",
    ]
    tables = out_dir / "hc_tables.c"
    tables.write_text("\n".join(table))
    sources.append(tables)
    return sources
