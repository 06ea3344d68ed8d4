"""The binding between a plant FMU's variables and its DBC signals.

One TOML file per machine (``can_bridge/machines/<plant>/mapping.toml``). It is checked
completely against the FMU's model description and the protocol at start-up,
so that a mapping error stops the run before the first frame, with every
problem listed.

``[valve_ecu] command`` names the command message, or a list of messages that together
form one cycle's **command set** (a command too large for one frame, e.g. six joint torques
in classic 8-byte frames): the controller sends every frame of the set each cycle, each
echoing the cycle, and the valve ECU applies a cycle's command only when the whole set for
that cycle has arrived valid (:class:`can_bridge.node.Bridge`). ``[valve_ecu.signals]``
then maps the signals of all of them; each signal belongs to one message of the set.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

from can_bridge.machines import mapping_file
from can_bridge.protocol import Protocol
from hilcan.errors import ConfigError
from plant_fmu.runtime import read_description

#: FMU unit -> DBC unit spellings accepted as the same unit.
_SAME_UNIT = {"m3/s": {"m3/s", "m^3/s"}, "N.s/m": {"N.s/m", "Ns/m"}}


@dataclass(frozen=True)
class SensorBinding:
    """One sensor message: (DBC signal, FMU output) pairs in DBC order."""

    message: str
    signals: tuple[tuple[str, str], ...]


@dataclass(frozen=True)
class Mapping:
    """A checked FMU <-> DBC binding."""

    path: Path
    plant: str
    protocol: str
    sensors: tuple[SensorBinding, ...]
    #: The command set: the message(s) the valve ECU needs, all for the same cycle, to
    #: apply a command (one message for most machines).
    commands: tuple[str, ...]
    status: str
    command_signals: tuple[tuple[str, str], ...]  # (DBC signal, FMU input)
    neutral: dict[str, float]
    applied: tuple[tuple[str, str], ...] = ()  # (status DBC signal, FMU input it reports)
    #: What the user is told but not stopped for: a DBC signal whose range does not cover
    #: the mapped variable's declared range (values outside it cannot be carried).
    warnings: tuple[str, ...] = ()

    @property
    def command(self) -> str:
        """The command message (the first of the command set)."""
        return self.commands[0]

    @property
    def fmu_inputs(self) -> list[str]:
        return [fmu for _, fmu in self.command_signals]

    @property
    def fmu_sensor_outputs(self) -> list[str]:
        return [fmu for s in self.sensors for _, fmu in s.signals]


def mapping_path(name_or_path: str | os.PathLike[str], variant: str | None = None) -> Path:
    """The mapping file: ``name_or_path`` itself, or the mapping of the plant of that name
    (of its protocol ``variant``, when given: ``mapping_<variant>.toml``)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    if variant is None:
        return mapping_file(str(name_or_path))
    return mapping_file(str(name_or_path), variant=variant)


def _line_of(text: str, key: str) -> int:
    lines = [line.strip() for line in text.splitlines()]
    for n, stripped in enumerate(lines, start=1):  # the key itself (``key = ...``) first
        if stripped.startswith(f"{key} ") or stripped.startswith(f"{key}="):
            return n
    for n, stripped in enumerate(lines, start=1):  # else a header or a value naming it
        if key in stripped:
            return n
    return 1


def load_mapping(
    name_or_path: str | os.PathLike[str],
    protocol: Protocol,
    fmu: str | os.PathLike[str],
    variant: str | None = None,
) -> Mapping:
    """Load and check a mapping against ``protocol`` and the FMU's model description.

    ``name_or_path`` is a mapping file or a plant's name; ``variant`` chooses the mapping
    of one of the plant's protocol variants (see :func:`mapping_path`).
    """
    path = mapping_path(name_or_path, variant)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read mapping: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: cannot read mapping: not UTF-8 text ({exc.reason})") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        found = re.search(r"\s*\(at line (\d+), column (\d+)\)", str(exc))
        at = f"{path}:{found.group(1)}" if found else f"{path}"
        reason = str(exc).replace(found.group(0), f" (column {found.group(2)})") if found else exc
        raise ConfigError(f"{path}: invalid TOML", [f"{at}: TOML syntax error: {reason}"]) from exc
    md = read_description(fmu)
    fmu_vars = {v.name: v for v in md.modelVariables}
    problems: list[str] = []

    def where(key: str) -> str:
        return f"{path}:{_line_of(text, key)}"

    warnings: list[str] = []

    def check_fmu(
        var: str, causality: str, signal_unit: str, key: str, span: tuple[float, float]
    ) -> None:
        v = fmu_vars.get(var)
        if v is None:
            problems.append(f"{where(key)}: FMU {Path(fmu).name} has no variable {var!r}")
            return
        if v.causality != causality:
            problems.append(
                f"{where(key)}: FMU variable {var!r} is an {v.causality}, not an {causality}"
            )
        kinds = ("Real", "Boolean") if causality == "output" else ("Real",)
        if v.type not in kinds:
            problems.append(
                f"{where(key)}: FMU variable {var!r} is {v.type}; a mapped {causality} must be "
                f"{' or '.join(kinds)}"
            )
        low, high = _number(v.min), _number(v.max)
        if (low is not None and low < span[0]) or (high is not None and high > span[1]):
            declared = f"[{'-inf' if low is None else f'{low:g}'}, "
            declared += f"{'inf' if high is None else f'{high:g}'}]"
            warnings.append(
                f"{where(key)}: FMU {causality} {var!r} is declared in {declared} but DBC signal "
                f"{key} carries only [{span[0]:g}, {span[1]:g}]: values outside it are lost"
            )
        unit = v.unit or ""
        if signal_unit and unit and signal_unit not in _SAME_UNIT.get(unit, {unit}):
            problems.append(
                f"{where(key)}: unit mismatch: DBC signal in {signal_unit!r}, "
                f"FMU {var!r} in {unit!r}"
            )

    def message(name: object, key: str):
        try:
            return protocol.message(str(name))
        except Exception:
            problems.append(f"{where(key)}: protocol {protocol.name!r} has no message {name!r}")
            return None

    def table(parent: dict, key: str, label: str) -> dict:
        value = parent.get(key, {})
        if isinstance(value, dict):
            return value
        problems.append(f"{where(label)}: {label} must be a table, got {value!r}")
        return {}

    for key in ("plant", "protocol", "sensor_ecu", "valve_ecu"):
        if key not in data:
            problems.append(f"{path}: missing {key!r}")
    for key in sorted(set(data) - {"plant", "protocol", "sensor_ecu", "valve_ecu"}):
        problems.append(
            f"{where(key)}: unknown key {key!r} (known: plant, protocol, sensor_ecu, valve_ecu)"
        )
    if data.get("protocol") and data["protocol"] != protocol.name:
        problems.append(
            f"{where('protocol')}: maps protocol {data['protocol']!r}, not {protocol.name!r}"
        )
    sensors = []
    for msg_name, signals in table(data, "sensor_ecu", "sensor_ecu").items():
        spec = message(msg_name, f"sensor_ecu.{msg_name}")
        if not isinstance(signals, dict):
            problems.append(
                f"{where(msg_name)}: sensor_ecu.{msg_name} must be a table of "
                f"DBC signal = FMU output, got {signals!r}"
            )
        if spec is None or not isinstance(signals, dict):
            continue
        pairs = []
        for sig, var in signals.items():
            if sig not in spec.payload_signals:
                problems.append(f"{where(sig)}: message {msg_name} has no signal {sig!r}")
                continue
            low, high, unit = spec.signal_range(sig)
            check_fmu(str(var), "output", unit, sig, (low, high))
            pairs.append((sig, str(var)))
        sensors.append(SensorBinding(msg_name, tuple(pairs)))
    valve = table(data, "valve_ecu", "valve_ecu")
    valve_keys = ("command", "status", "signals", "neutral", "applied")
    for key in sorted(set(valve) - set(valve_keys)):
        problems.append(
            f"{where(key)}: [valve_ecu] unknown key {key!r} (known: {', '.join(valve_keys)})"
        )
    command, status = valve.get("command", ""), valve.get("status", "")
    commands = _command_set(command, where("command"), problems)
    cmd_specs = [spec for name in commands if (spec := message(name, "command")) is not None]
    for spec in cmd_specs:
        missing = [s for s in ("Mode", "CycleEcho") if s not in spec.payload_signals]
        if missing:
            problems.append(
                f"{where('command')}: command message {spec.name} has no "
                f"{' or '.join(missing)} signal (the valve ECU reads both)"
            )
    message(status, "status")
    cmd_pairs = []
    for sig, var in table(valve, "signals", "valve_ecu.signals").items():
        owners = [spec for spec in cmd_specs if sig in spec.payload_signals]
        if len(cmd_specs) == len(commands) and not owners:
            problems.append(f"{where(sig)}: message {' / '.join(commands)} has no signal {sig!r}")
            continue
        if len(owners) > 1:
            problems.append(
                f"{where(sig)}: signal {sig!r} is in {' and '.join(o.name for o in owners)}: "
                "a command set's signal must be in one of its messages"
            )
            continue
        low, high, unit = owners[0].signal_range(sig) if owners else (-math.inf, math.inf, "")
        check_fmu(str(var), "input", unit, sig, (low, high))
        cmd_pairs.append((sig, str(var)))
    neutral = {}
    for var, value in table(valve, "neutral", "valve_ecu.neutral").items():
        if var not in [v for _, v in cmd_pairs]:
            problems.append(
                f"{where(var)}: neutral value for {var!r}, which no command signal drives"
            )
        elif not isinstance(value, int | float):
            problems.append(f"{where(var)}: neutral value of {var!r} must be a number")
        else:
            neutral[var] = float(value)
    for _, var in cmd_pairs:
        if var not in neutral:
            problems.append(f"{path}: [valve_ecu.neutral] lacks a safe value for {var!r}")
    status_spec = protocol.message(status) if status in _names(protocol) else None
    applied = []
    for sig, var in table(valve, "applied", "valve_ecu.applied").items():
        if status_spec is not None and sig not in status_spec.payload_signals:
            problems.append(f"{where(sig)}: message {status} has no signal {sig!r}")
        elif str(var) not in [v for _, v in cmd_pairs]:
            problems.append(f"{where(sig)}: {sig} reports {var!r}, which no command signal drives")
        else:
            applied.append((sig, str(var)))
    if problems:
        raise ConfigError(f"{path}: {len(problems)} mapping problem(s)", problems)
    return Mapping(
        path=path,
        plant=str(data["plant"]),
        protocol=protocol.name,
        sensors=tuple(sensors),
        commands=commands,
        status=status,
        command_signals=tuple(cmd_pairs),
        neutral=neutral,
        applied=tuple(applied),
        warnings=tuple(warnings),
    )


def _command_set(value: object, at: str, problems: list[str]) -> tuple[str, ...]:
    """``[valve_ecu] command``: one message name, or a list of distinct names (a set)."""
    if not isinstance(value, list):
        return (str(value),)  # one message (an unknown name is the protocol's problem)
    names = value
    if not names or not all(isinstance(n, str) and n for n in names):
        problems.append(
            f"{at}: [valve_ecu] command must be a message name or a non-empty list of them, "
            f"got {value!r}"
        )
        return tuple(str(n) for n in names) or ("",)
    if len(set(names)) != len(names):
        problems.append(f"{at}: [valve_ecu] command names a message twice: {value!r}")
    return tuple(names)


def _number(value: object) -> float | None:
    try:
        return None if value is None else float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None


def _names(protocol: Protocol) -> set[str]:
    return {m.name for m in protocol.messages}
