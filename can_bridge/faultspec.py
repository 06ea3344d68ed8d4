"""A scenario's ``[faults]`` section: which faults the nodes inject, checked.

Both nodes read it (the bridge its ``bridge_rx`` rules, the controller its
``controller_rx`` rules, each the ``silence`` entries that name it; the rogue node
the attacks), so it is checked here, next to neither node: the rule keys are
:class:`~can_bridge.busfaults.RxFaults`'s and the rogue entries'
:class:`~can_bridge.busfaults.RogueSpec`'s. :func:`check_faults` reads the section
of a file into :class:`FaultSpec` fields; :func:`add_fault_lines` adds the
``--fault`` lines of a command line.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from can_bridge.busfaults import COUNTER_POLICIES, ROGUE_KINDS, SILENT_NODES, RogueSpec, RxFaults
from can_bridge.machines import mapping_file
from can_bridge.tomlcheck import (
    REQUIRED,
    TOML_ERROR_RE,
    Checker,
    Key,
    ge0,
    gt0,
    one_of,
    probability,
    toml_type,
    type_problem,
)
from hilcan.errors import ConfigError

__all__ = ["FaultSpec", "add_fault_lines", "check_faults"]


@dataclass(frozen=True)
class FaultSpec:
    """``[faults]``: faults to inject, for tests; none by default.

    Attributes
    ----------
    kill_controller_at_s : float or None
        Stop the controller node at this time, s (within the run), or never.
    bridge_rx : tuple of RxFaults
        Fault rules on the bridge's receive path, applied in order.
    controller_rx : tuple of RxFaults
        Fault rules on the controller's receive path, applied in order.
    rogue : tuple of RogueSpec
        The rogue node's attacks and the nodes' silences.
    """

    kill_controller_at_s: float | None = None
    bridge_rx: tuple[RxFaults, ...] = ()
    controller_rx: tuple[RxFaults, ...] = ()
    rogue: tuple[RogueSpec, ...] = ()


_RX_RULES = ("bridge_rx", "controller_rx")
_FAULT_KEYS: dict[str, Key] = {
    "kill_controller_at_s": Key(float, None, ge0),
    **{name: Key(dict, ()) for name in _RX_RULES},  # checked by _check_rx_rules
    "rogue": Key(list, ()),  # checked by _check_rogue
}
_ROGUE_COMMON = ("kind", "start_s", "stop_s")


def _rate(v: object) -> str | None:
    return type_problem(v, float) or gt0(v)  # type: ignore[arg-type]


def _flood_rate(v: object) -> str | None:
    if v == "max":
        return None
    problem = _rate(v)
    return None if problem is None else f'{problem} (or "max": as fast as the rogue can send)'


#: Keys of a ``[faults] rogue`` entry beyond kind/start_s/stop_s, by kind.
_ROGUE_KIND_KEYS: dict[str, tuple[str, ...]] = {
    "insert": ("rate_hz", "message", "source_address", "signals", "data_id"),
    "masquerade": ("rate_hz", "message", "signals", "counter"),
    "replay": ("rate_hz", "message", "replay_from_s"),
    "flood": ("rate_hz", "id", "dlc"),
    "silence": ("node",),
}
_ROGUE_DEFAULTS = RogueSpec(kind="insert")
_ROGUE_KEYS: dict[str, Key] = {
    "kind": Key(str, REQUIRED, one_of(*ROGUE_KINDS)),
    "start_s": Key(float, _ROGUE_DEFAULTS.start_s, ge0),
    "rate_hz": Key(object, _ROGUE_DEFAULTS.rate_hz, _rate),
    "stop_s": Key(float, _ROGUE_DEFAULTS.stop_s, ge0),
    "message": Key(str, _ROGUE_DEFAULTS.message),
    "source_address": Key(
        int,
        _ROGUE_DEFAULTS.source_address,
        lambda v: None if 0 <= v <= 0xFF else f"must be a J1939 source address 0..255, got {v!r}",
    ),
    "signals": Key(dict, {}),
    "data_id": Key(
        int,
        _ROGUE_DEFAULTS.data_id,
        lambda v: None if 0 <= v <= 0xFFFF else f"must be a 16-bit data ID 0..65535, got {v!r}",
    ),
    "counter": Key(str, _ROGUE_DEFAULTS.counter, one_of(*COUNTER_POLICIES)),
    "replay_from_s": Key(float, _ROGUE_DEFAULTS.replay_from_s, ge0),
    "id": Key(
        int,
        _ROGUE_DEFAULTS.id,
        lambda v: None if 0 <= v <= 0x1FFFFFFF else f"{v:#x} is not a 29-bit identifier",
    ),
    "dlc": Key(
        int,
        _ROGUE_DEFAULTS.dlc,
        lambda v: None if 0 <= v <= 8 else f"must be 0..8 data bytes, got {v!r}",
    ),
    "node": Key(str, _ROGUE_DEFAULTS.node, one_of(*SILENT_NODES)),
}
_RX_DEFAULTS = RxFaults()
_RX_KEYS: dict[str, Key] = {
    "drop_p": Key(float, _RX_DEFAULTS.drop_p, probability),
    "burst_n": Key(int, _RX_DEFAULTS.burst_n, ge0),
    "burst_every": Key(int, _RX_DEFAULTS.burst_every, ge0),
    "delay_s": Key(float, _RX_DEFAULTS.delay_s, ge0),
    "delay_p": Key(float, _RX_DEFAULTS.delay_p, probability),
    "repeat_p": Key(float, _RX_DEFAULTS.repeat_p, probability),
    "duplicate_p": Key(float, _RX_DEFAULTS.duplicate_p, probability),
    "reorder_p": Key(float, _RX_DEFAULTS.reorder_p, probability),
    "bitflip_p": Key(float, _RX_DEFAULTS.bitflip_p, probability),
    "bitflip_bits": Key(int, _RX_DEFAULTS.bitflip_bits, gt0),
    "ids": Key(list, _RX_DEFAULTS.ids),
    "start_s": Key(float, _RX_DEFAULTS.start_s, ge0),
    "stop_s": Key(float, _RX_DEFAULTS.stop_s, ge0),
    "seed": Key(int, _RX_DEFAULTS.seed),
}
_MAX_EXTENDED_ID = 0x1FFFFFFF


def _message_names(plant_name: str | None) -> set[str] | None:
    """Names of the messages of the plant's protocol, or None if it cannot be read."""
    from can_bridge.protocol import load_protocol  # the DBC is read only when ids name messages
    from hilcan.errors import HilcanError

    if plant_name is None:
        return None
    try:
        return {m.name for m in load_protocol(plant_name).messages}
    except HilcanError:
        return None


def _check_window(
    checker: Checker, label: str, values: dict[str, Any], duration_s: float | None
) -> None:
    """A fault's ``start_s``/``stop_s``: stop after start, start before the end of the run."""
    start_s, stop_s = values.get("start_s"), values.get("stop_s")
    if start_s is not None and stop_s is not None and stop_s <= start_s:
        checker.add(
            "faults", f"{label}.stop_s", f"{stop_s!r} s is not after start_s = {start_s!r} s"
        )
    if start_s is not None and duration_s is not None and start_s >= duration_s:
        checker.add(
            "faults",
            f"{label}.start_s",
            f"{start_s!r} s is not before the end of the run ({duration_s!r} s)",
        )


def _check_rx_rules(
    checker: Checker,
    name: str,
    raw: object,
    plant_name: str | None,
    duration_s: float | None,
) -> tuple[RxFaults, ...]:
    """``[faults] bridge_rx`` / ``controller_rx``: a table or an array of tables of rules."""
    if isinstance(raw, dict):
        tables, labels = [raw], [name]
    elif isinstance(raw, list):
        tables, labels = raw, [f"{name}[{n}]" for n in range(len(raw))]
    else:
        checker.add("faults", name, f"must be a table or an array of tables, got {toml_type(raw)}")
        return ()
    rules: list[RxFaults] = []
    for table, label in zip(tables, labels, strict=True):
        if not isinstance(table, dict):
            checker.add("faults", label, f"must be a table, got {toml_type(table)}")
            continue
        before = len(checker.problems)
        values = checker.keys(
            table, "faults", _RX_KEYS, what=f" of a {name} rule", prefix=f"{label}."
        )
        ids = values.get("ids")
        if ids is not None:
            known = _message_names(plant_name) if any(isinstance(i, str) for i in ids) else set()
            for item in ids:
                if isinstance(item, str):
                    if known is not None and item not in known:
                        checker.add(
                            "faults",
                            f"{label}.ids",
                            f"{item!r} is not a message of the {plant_name!r} protocol "
                            f"(it has {', '.join(sorted(known))})",
                        )
                elif isinstance(item, bool) or not isinstance(item, int):
                    checker.add(
                        "faults",
                        f"{label}.ids",
                        f"must hold message names or integer IDs, got {toml_type(item)} {item!r}",
                    )
                elif not 0 <= item <= _MAX_EXTENDED_ID:
                    checker.add("faults", f"{label}.ids", f"{item:#x} is not a 29-bit identifier")
            values["ids"] = tuple(ids)
        burst_n, burst_every = values.get("burst_n", 0), values.get("burst_every", 0)
        if burst_n > 0 and burst_every <= burst_n:
            checker.add(
                "faults",
                f"{label}.burst_every",
                f"must be greater than burst_n = {burst_n} (a burst of {burst_n} frames "
                f"every burst_every frames), got {burst_every!r}",
            )
        _check_window(checker, label, values, duration_s)
        if len(checker.problems) == before:
            rules.append(RxFaults(**values))
    return tuple(rules)


def _protocol_message(plant_name: str | None, name: str | None) -> Any:
    """The spec of message ``name`` (default: the plant's command message), or None."""
    from can_bridge.protocol import load_protocol
    from hilcan.errors import HilcanError

    if plant_name is None:
        return None
    try:
        protocol = load_protocol(plant_name)
        if name is None:
            mapping = tomllib.loads(mapping_file(plant_name).read_text(encoding="utf-8"))
            name = mapping["valve_ecu"]["command"]
            if isinstance(name, list):  # a command set: the rogue's default is its first
                name = name[0]
        return protocol.message(str(name))
    except (HilcanError, OSError, KeyError, IndexError, tomllib.TOMLDecodeError):
        return None


def _check_rogue(
    checker: Checker, raw: object, plant_name: str | None, duration_s: float | None
) -> tuple[RogueSpec, ...]:
    """``[faults] rogue``: an array of tables, each checked for the keys of its kind."""
    if isinstance(raw, dict):
        raw = [raw]
    if not isinstance(raw, list):
        checker.add("faults", "rogue", f"must be an array of tables, got {toml_type(raw)}")
        return ()
    entries: list[RogueSpec] = []
    for n, table in enumerate(raw):
        label = f"rogue[{n}]"
        if not isinstance(table, dict):
            checker.add("faults", label, f"must be a table, got {toml_type(table)}")
            continue
        kind = table.get("kind")
        if kind is None:
            checker.add("faults", f"{label}.kind", f"missing: one of {', '.join(ROGUE_KINDS)}")
            continue
        problem = type_problem(kind, str) or one_of(*ROGUE_KINDS)(kind)
        if problem is not None:
            checker.add("faults", f"{label}.kind", problem)
            continue
        before = len(checker.problems)
        schema = {k: _ROGUE_KEYS[k] for k in (*_ROGUE_COMMON, *_ROGUE_KIND_KEYS[kind])}
        if kind == "flood":
            schema["rate_hz"] = Key(object, None, _flood_rate)
        article = "an" if kind[0] in "aeiou" else "a"
        values = checker.keys(
            table, "faults", schema, what=f" of {article} {kind} entry", prefix=f"{label}."
        )
        if isinstance(values.get("rate_hz"), int | float):
            values["rate_hz"] = float(values["rate_hz"])
        _check_window(checker, label, values, duration_s)
        replay_from, start_s = values.get("replay_from_s"), values.get("start_s")
        if kind == "replay" and None not in (replay_from, start_s) and replay_from >= start_s:
            checker.add(
                "faults",
                f"{label}.replay_from_s",
                f"{replay_from!r} s is not before start_s = {start_s!r} s: the frames "
                "replayed are start_s - replay_from_s old",
            )
        if "message" in schema and plant_name is not None:
            spec = _protocol_message(plant_name, values.get("message"))
            if spec is None and values.get("message") is not None:
                known = _message_names(plant_name) or set()
                checker.add(
                    "faults",
                    f"{label}.message",
                    f"{values['message']!r} is not a message of the {plant_name!r} protocol "
                    f"(it has {', '.join(sorted(known))})",
                )
            for sig, value in dict(values.get("signals", {})).items():
                problem = _signal_problem(spec, sig, value)
                if problem is not None:
                    checker.add("faults", f"{label}.signals", problem)
        values["signals"] = tuple(dict(values.get("signals", {})).items())
        if len(checker.problems) == before:
            entries.append(RogueSpec(**values))
    return tuple(entries)


def _signal_problem(spec: Any, name: str, value: object) -> str | None:
    """Why ``value`` cannot be signal ``name`` of message ``spec``, or None."""
    if spec is None:
        return None
    if name not in spec.payload_signals:
        return (
            f"{name!r} is not a signal {spec.name} lets a sender set "
            f"(it has {', '.join(spec.payload_signals)})"
        )
    if isinstance(value, str):
        choices = spec.choices(name)
        if value not in choices.values():
            return f"{name} = {value!r} is not in its value table ({', '.join(choices.values())})"
        return None
    problem = type_problem(value, float)
    if problem is not None:
        return f"{name} {problem}"
    lo, hi, unit = spec.signal_range(name)
    if not lo <= value <= hi:
        return f"{name} = {value!r} is outside its range {lo:g}..{hi:g} {unit}".rstrip()
    return None


def check_faults(
    checker: Checker, raw_faults: dict[str, Any], plant_name: str | None, duration_s: float | None
) -> dict[str, Any]:
    """A scenario's ``[faults]``: the section's keys, rules and rogue entries, as
    :class:`FaultSpec` fields (problems go to ``checker``; ``plant_name`` is what
    :func:`~can_bridge.protocol.load_protocol` takes, to check message names)."""
    faults = checker.keys(raw_faults, "faults", _FAULT_KEYS, ignore=(*_RX_RULES, "rogue"))
    for name in _RX_RULES:
        faults[name] = _check_rx_rules(
            checker, name, raw_faults.get(name, []), plant_name, duration_s
        )
    faults["rogue"] = _check_rogue(checker, raw_faults.get("rogue", []), plant_name, duration_s)
    kill_s = faults.get("kill_controller_at_s")
    if kill_s is not None and duration_s is not None and kill_s >= duration_s:
        checker.add(
            "faults",
            "kill_controller_at_s",
            f"{kill_s!r} s is not before the end of the run ({duration_s!r} s)",
        )
    return faults


def add_fault_lines(
    faults: FaultSpec,
    lines: list[str] | tuple[str, ...],
    plant_name: str | None,
    duration_s: float | None,
) -> FaultSpec:
    """``faults`` with ``[faults]`` keys added from the command line (``--fault``).

    Each line is one key of a ``[faults]`` section in TOML, checked like a file's own
    keys. Rules and rogue entries are appended; ``kill_controller_at_s`` replaces it.

    Raises
    ------
    ConfigError
        Every problem, as ``--fault N: [faults] key: what is wrong`` (N counts the
        lines from 1).
    """
    merged = faults
    problems: list[str] = []
    for number, line in enumerate(lines, start=1):
        checker = Checker(Path(f"--fault {number}"), f"[faults]\n{line}")
        try:
            raw = tomllib.loads(line)
        except tomllib.TOMLDecodeError as exc:
            message = TOML_ERROR_RE.sub("", str(exc)).strip()
            problems.append(f"--fault {number}: {line!r} is not a TOML key = value: {message}")
            continue
        added = check_faults(checker, raw, plant_name, duration_s)
        # "--fault 1:2: [faults] ..." -> "--fault 1: [faults] ...": the line is the flag
        problems += [re.sub(r"^(--fault \d+):\d+:", r"\1:", t) for _, t in checker.problems]
        kill_s = merged.kill_controller_at_s
        if "kill_controller_at_s" in raw:
            kill_s = added.get("kill_controller_at_s", kill_s)
        merged = FaultSpec(
            kill_controller_at_s=kill_s,
            bridge_rx=merged.bridge_rx + added["bridge_rx"],
            controller_rx=merged.controller_rx + added["controller_rx"],
            rogue=merged.rogue + added["rogue"],
        )
    if problems:
        n = len(problems)
        raise ConfigError(f"--fault: {n} problem{'s' if n > 1 else ''}", problems)
    return merged
