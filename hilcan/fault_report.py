"""The per-class fault report (issue 8): each fault class as a short lockstep run.

Every class is one embedded co-simulation (one process, python-can's virtual bus,
lockstep) of the stick cylinder in contact, 2 s of plant time, with its fault
injected from t = 1.0 s to 1.5 s of plant time (the rogue node's attacks, the
receive-path rules, a silent node, a crash), read back from the run's merged
trace. :func:`run_class` runs one class and returns its :class:`Row`;
``hilcan faults report`` runs them all and writes the table.

What is counted, from the trace alone:

- **injected**: the ``fault_injected`` events (frames dropped, delayed, repeated,
  corrupted, forged or replayed; flood frames; frames a silent node did not send), or
  for a crash the cycles after it;
- **detected**: the injected frames the receiver flagged — rejected by an E2E or
  source-address check (``frame_dropped`` naming that frame), or recognised as a late
  answer to an earlier cycle — or, for frames that never arrive, the cycles it reported
  without a valid command (``command_missing``); by reason;
- **applied**: injected frames the valve ECU took as the command of the cycle;
- **reaction**: plant time from the first injected fault to the first detection and
  to the safe state (``safe_state_entered``; the controller's ``controller_fault``
  for faults on its side), and from the end of the window to recovery.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import shutil
import string
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from can_bridge.bus import BusConfig
from can_bridge.protocol import load_protocol
from can_bridge.trace import DECODED_PREFIX, EVENTS_TOPIC, TraceReader
from hilcan.scenario import Scenario, load_scenario, with_faults, with_overrides

__all__ = [
    "CLASSES",
    "FaultClass",
    "Row",
    "base_scenario",
    "markdown_table",
    "message_names",
    "run_class",
    "run_report",
]

#: Window of every injected fault, s of plant time.
START_S, STOP_S = 1.0, 1.5
#: Plant time of each run, s.
DURATION_S = 2.0
#: Wall-clock wait of the lockstep bridge for one command (the report's runs are short).
LOCKSTEP_WAIT_S = 0.2
#: Markers of the generated table in a Markdown file.
BEGIN, END = "<!-- fault-table: begin -->", "<!-- fault-table: end -->"

_W = f"start_s = {START_S}, stop_s = {STOP_S}"
# The machine's message names come from its mapping (:func:`message_names`): a class's
# ``faults`` and ``how`` name them as ``$command`` (the valve command), ``$command_ids``
# and ``$sensor_ids`` (TOML arrays of the command's / the sensor messages' names).
_CMD = "ids = $command_ids"
_SENSORS = "ids = $sensor_ids"


@dataclass(frozen=True)
class FaultClass:
    """One row of the report: a fault class and how it is injected.

    Attributes
    ----------
    key : str
        Short name, used on the command line and in tests.
    title : str
        The class, as the table names it (AUTOSAR E2E / IEC 61784-3 vocabulary).
    how : str
        What is injected, in words.
    faults : tuple of str
        ``[faults]`` lines (the ``--fault`` syntax of ``hilcan run``), naming the
        machine's messages as ``$command_ids`` and ``$sensor_ids`` (see :meth:`fault_lines`).
    side : str
        ``valve``: the valve ECU must react; ``controller``: the controller must.
    stop_s : float
        End of the fault's window, s of plant time.
    """

    key: str
    title: str
    how: str
    faults: tuple[str, ...]
    side: str = "valve"
    stop_s: float = STOP_S

    def fault_lines(self, names: Mapping[str, str]) -> tuple[str, ...]:
        """:attr:`faults` for a machine whose messages :func:`message_names` gave."""
        return tuple(string.Template(line).substitute(names) for line in self.faults)

    def describe(self, names: Mapping[str, str]) -> str:
        """:attr:`how`, naming the machine's messages."""
        return string.Template(self.how).substitute(names)


CLASSES: tuple[FaultClass, ...] = (
    FaultClass(
        "loss",
        "loss",
        "every $command lost on the valve ECU's receive path",
        (f"bridge_rx = {{ drop_p = 1.0, {_CMD}, {_W} }}",),
    ),
    FaultClass(
        "delay",
        "delay past the deadline",
        "every $command delivered 100 ms late (the deadline is the cycle)",
        (f"bridge_rx = {{ delay_s = 0.1, {_CMD}, {_W} }}",),
    ),
    FaultClass(
        "repetition",
        "repetition (stuck sender)",
        "every $command replaced by the last one before the window",
        (f"bridge_rx = {{ repeat_p = 1.0, {_CMD}, {_W} }}",),
    ),
    FaultClass(
        "duplicate",
        "repetition (duplicates)",
        "every $command delivered twice",
        (f"bridge_rx = {{ duplicate_p = 1.0, {_CMD}, {_W} }}",),
    ),
    FaultClass(
        "insertion",
        "insertion",
        "rogue node: a full-stroke $command after each genuine one, right ID, "
        "no valid E2E protection (CRC over another data ID)",
        (f'rogue = [{{ kind = "insert", {_W} }}]',),
    ),
    FaultClass(
        "insertion_sa",
        "insertion (foreign source address)",
        "rogue node: the same frames from its own source address 0x33",
        (f'rogue = [{{ kind = "insert", source_address = 0x33, {_W} }}]',),
    ),
    FaultClass(
        "corruption",
        "corruption",
        "one random bit of every $command inverted",
        (f"bridge_rx = {{ bitflip_p = 1.0, {_CMD}, {_W} }}",),
    ),
    FaultClass(
        "masquerade",
        "masquerade",
        "rogue node: each genuine $command copied with a full-stroke command, the "
        "controller's source address, a valid CRC, the counter of the frame copied",
        (f'rogue = [{{ kind = "masquerade", {_W} }}]',),
    ),
    FaultClass(
        "masquerade_own",
        "masquerade (own counter)",
        "as above, with an alive counter of its own from 0, starting 10 ms in (3 cycles: "
        "out of step with the controller's; at 1.0 s it would happen to be in step)",
        ('rogue = [{ kind = "masquerade", counter = "own", start_s = 1.01, stop_s = 1.5 }]',),
    ),
    FaultClass(
        "masquerade_full",
        "masquerade (full protocol)",
        "as above, predicting the controller's next counter and cycle: a node that "
        "reproduces the whole protocol",
        (f'rogue = [{{ kind = "masquerade", counter = "next", {_W} }}]',),
    ),
    FaultClass(
        "sequence",
        "wrong sequence",
        "one $command in five held 2 cycles, so it arrives after newer ones",
        (f"bridge_rx = {{ delay_s = {2 / 300!r}, delay_p = 0.2, seed = 3, {_CMD}, {_W} }}",),
    ),
    FaultClass(
        "replay",
        "replay (counter in phase)",
        "rogue node: the $command of 1.0 s earlier (300 cycles, a multiple of the "
        "15-value counter) after each genuine one",
        (f'rogue = [{{ kind = "replay", replay_from_s = 0.0, {_W} }}]',),
    ),
    FaultClass(
        "replay_phase",
        "replay (counter out of phase)",
        "rogue node: the $command of 0.98 s earlier (294 cycles) after each genuine one",
        (f'rogue = [{{ kind = "replay", replay_from_s = 0.02, {_W} }}]',),
    ),
    FaultClass(
        "silence",
        "blocked channel (controller silent)",
        "the controller sends nothing",
        (f'rogue = [{{ kind = "silence", node = "controller", {_W} }}]',),
    ),
    FaultClass(
        "silence_sensors",
        "blocked channel (sensor ECU silent)",
        "the bridge's sensor ECU (and valve status) sends nothing",
        (f'rogue = [{{ kind = "silence", node = "bridge", {_W} }}]',),
        side="controller",
    ),
    FaultClass(
        "flood",
        "flood (babbling idiot, bus capacity)",
        "rogue node: ID 0x00000000 (the highest priority), 8 bytes, as many frames as "
        "250 kbit/s carries (1,562 /s of plant time)",
        (f'rogue = [{{ kind = "flood", {_W} }}]',),
    ),
    FaultClass(
        "flood_max",
        "flood (babbling idiot, max rate)",
        "the same frames as fast as the rogue thread can send, for 0.1 s of plant time",
        (f'rogue = [{{ kind = "flood", rate_hz = "max", start_s = {START_S}, stop_s = 1.1 }}]',),
        stop_s=1.1,
    ),
    FaultClass(
        "crash",
        "node crash (controller)",
        "the controller stops at 1.0 s and does not come back",
        (f"kill_controller_at_s = {START_S}",),
    ),
    FaultClass(
        "sensor_loss",
        "loss (sensor frames)",
        "every sensor frame lost on the controller's receive path",
        (f"controller_rx = {{ drop_p = 1.0, {_SENSORS}, {_W} }}",),
        side="controller",
    ),
    FaultClass(
        "sensor_repetition",
        "repetition (stale sensor frames)",
        "every sensor frame replaced by the last one before the window",
        (f"controller_rx = {{ repeat_p = 1.0, {_SENSORS}, {_W} }}",),
        side="controller",
    ),
)

_BY_KEY = {c.key: c for c in CLASSES}


@dataclass
class Row:
    """What one class's run showed. Times are plant time, ms; ``None``: did not happen."""

    key: str
    title: str
    how: str
    faults: tuple[str, ...]
    injected: int = 0
    unit: str = "frames"
    detected: int = 0
    reasons: dict[str, int] = field(default_factory=dict)
    applied: int = 0  # injected frames the valve ECU took as the command of a cycle
    detect_ms: float | None = None
    safe: bool = False  # the safe state was entered
    safe_ms: float | None = None
    safe_reason: str = ""
    needed: bool = True  # the loop lost commands for at least the timeout (safe state due)
    gap_safe_ms: float | None = None  # from the first such run of lost commands to neutral
    recovered: bool | None = None  # None: nothing to recover from / no recovery expected
    recover_ms: float | None = None
    commands_missing: int = 0  # cycles the valve ECU had no valid command for
    genuine_rejected: int = 0  # genuine frames rejected because of the fault
    neutral_commands: int = 0  # controller side
    wall_s: float = 0.0
    timeout_ms: float = 0.0
    period_ms: float = 0.0
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def message_names(scenario: Scenario) -> dict[str, str]:
    """The machine's message names, from its mapping: ``command`` (the valve command
    message), ``command_ids`` and ``sensor_ids`` (TOML arrays of names), for
    :meth:`FaultClass.fault_lines` and :meth:`FaultClass.describe`."""
    from can_bridge.runner import prepare  # the machine's checked DBC and mapping

    _, _, mapping = prepare(scenario)
    sensors = list(dict.fromkeys(s.message for s in mapping.sensors))
    return {
        "command": mapping.command,
        "command_ids": json.dumps([mapping.command]),
        "sensor_ids": json.dumps(sensors),
    }


def base_scenario() -> Scenario:
    """The report's scenario: ``faults_command_loss`` without its faults, 2 s long."""
    scenario = load_scenario("faults_command_loss")
    scenario = dataclasses.replace(scenario, faults=type(scenario.faults)())
    return with_overrides(scenario, duration_s=DURATION_S)


def run_class(key: str, workdir: Path | None = None) -> Row:
    """Run one fault class (see :data:`CLASSES`) and measure it from its trace.

    Parameters
    ----------
    key : str
        The class's key.
    workdir : Path, optional
        Where to keep the run's trace (``<key>.mcap``); a temporary folder by default.

    Returns
    -------
    Row
        The measurements.
    """
    from hilcan import launcher  # the composition root: bridge, controller, rogue

    cls = _BY_KEY[key]
    base = base_scenario()
    names = message_names(base)
    scenario = with_faults(base, cls.fault_lines(names))
    tmp = None if workdir is not None else Path(tempfile.mkdtemp(prefix="hilcan-faults-"))
    folder = workdir if workdir is not None else tmp
    assert folder is not None
    out = folder / f"{key}.mcap"
    t0 = time.monotonic()
    try:
        result = launcher.run(
            scenario,
            BusConfig(interface="virtual"),
            out,
            lockstep_wait_s=LOCKSTEP_WAIT_S,
            show_progress=False,
            say=lambda *_: None,
        )
        row = measure(cls, scenario, TraceReader(out), result.bridge, result.controller, names)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    row.wall_s = time.monotonic() - t0
    return row


def run_report(
    keys: Iterable[str] | None = None,
    workdir: Path | None = None,
    progress: Callable[[Row], object] | None = None,
) -> list[Row]:
    """Run the classes ``keys`` (default: all, in table order)."""
    rows = []
    for key in keys or [c.key for c in CLASSES]:
        rows.append(run_class(key, workdir))
        if progress is not None:
            progress(rows[-1])
    return rows


# --------------------------------------------------------------------------- measuring


def _frame_key(arb_id: int, data_hex: str) -> str:
    return f"{arb_id:08X}#{data_hex.upper()}"


def measure(
    cls: FaultClass,
    scenario: Scenario,
    trace: TraceReader,
    bridge: dict[str, Any],
    controller: dict[str, Any],
    names: Mapping[str, str] | None = None,
) -> Row:
    """The row of one run, from its merged trace and the nodes' summaries (``names``:
    the machine's message names, :func:`message_names` of ``scenario`` by default)."""
    names = message_names(scenario) if names is None else names
    command = names["command"]
    dt = scenario.dt_s
    protocol = load_protocol(scenario.protocol_source)
    command_id = protocol.message(command).arbitration_id
    row = Row(
        cls.key,
        cls.title,
        cls.describe(names),
        cls.fault_lines(names),
        timeout_ms=1e3 * scenario.bridge.command_timeout_s,
        period_ms=1e3 * dt,
    )
    events = [(t / 1e9, m["kind"], m["detail"]) for _, t, m in trace.messages([EVENTS_TOPIC])]
    injected = [(t, d) for t, k, d in events if k == "fault_injected"]
    missing = [t for t, k, _ in events if k == "command_missing"]
    kill_s = scenario.faults.kill_controller_at_s
    if not injected and kill_s is None:
        row.notes.append("nothing was injected")
        return row
    t_first = min(t for t, _ in injected) if injected else kill_s
    assert t_first is not None
    window_end = math.inf if kill_s is not None else cls.stop_s
    detections: list[float] = []
    kinds = {d["fault"] for _, d in injected}

    if kill_s is not None:  # a crash: every cycle after it has no command
        row.unit = "cycles"
        row.injected = scenario.n_ticks - round(kill_s / dt)
        after = [t for t in missing if t >= t_first - 1e-9]
        row.detected, row.reasons = len(after), {"command_missing": len(after)}
        detections += after[:1]
    elif kinds <= {"drop", "burst", "silence"} and cls.side == "valve":  # never arrive
        # one command a cycle: counted by cycle (a silent controller's neutral re-sends
        # are more frames, not more cycles)
        row.unit = "cycles"
        row.injected = len(
            {_cycle(protocol, command, t, d, dt) for t, d in injected if d["id"] == command_id}
        )
        inside = [t for t in missing if t_first - 1e-9 <= t < window_end - 1e-9]
        row.detected, row.reasons = len(inside), {"command_missing": len(inside)}
        detections += inside[:1]
    elif kinds == {"flood"}:
        row.injected = sum(int(d["frames"]) for _, d in injected)
        row.detected = int(bridge.get("frames_dropped", {}).get("unknown_id", 0))
        row.reasons = {"unknown_id": row.detected}
        detections.append(t_first)  # refused as each is read (the bridge counts, no event)
    elif kinds <= {"drop", "burst", "silence"}:  # the controller's sensor frames never arrive
        row.unit = "cycles"
        row.injected = len({round(t / dt) for t, _ in injected})
    else:  # frames that arrive: corrupted, repeated, delayed, forged, replayed
        _match_frames(row, protocol, command, trace, injected, events, dt, detections)

    if cls.side == "valve":
        safe = [(t, d) for t, k, d in events if k == "safe_state_entered" and t >= t_first - dt]
        back = [
            t
            for t, k, d in events
            if k == "valve_state"
            and d.get("state") == "DEVICE_ACTIVE"
            and d.get("previous") == "FAULT_DISABLED"
        ]
        detections += [t for t in missing if t >= t_first - 1e-9][:1]
    else:
        # the controller's fault, at the plant time its first neutral command reached the
        # valve ECU (the controller's own stamps are its tick, which stops with its sensors)
        faults = [d for t, k, d in events if k == "controller_fault" and t >= t_first - dt]
        neutral = _neutral_commands(trace, command, t_first)
        safe = [(neutral[0], faults[0])] if faults and neutral else []
        back = [t for t, k, _ in events if k == "controller_recovered"]
        if not row.detected and faults:
            row.detected = 1  # the one fault it declares, for frames it never got
            row.reasons = {f"controller_fault {faults[0].get('reason')}": 1}
        detections += [t for t, _ in safe]
    # a receiver stamps with its own clock, which may lag the injector's by a cycle
    row.detect_ms = _ms(max(min(detections) - t_first, 0.0)) if detections else None
    row.commands_missing = int(bridge.get("commands_late", 0))
    row.neutral_commands = int(controller.get("neutral_commands", 0))
    timeout_ticks = math.ceil(scenario.bridge.command_timeout_s / dt - 1e-9)
    gap = _first_gap(missing, dt, timeout_ticks)
    row.needed = gap is not None
    if safe:
        row.safe = True
        row.safe_ms = _ms(safe[0][0] - t_first)
        row.safe_reason = str(safe[0][1].get("reason", ""))
        after = [t for t in back if t >= safe[-1][0]]
        if math.isfinite(window_end):
            row.recovered = bool(after)  # back before the window's end counts as +0
            row.recover_ms = _ms(max(after[0] - window_end, 0.0)) if after else None
        if gap is not None and cls.side == "valve":
            entered = [t for t, _ in safe if t >= gap - 1e-9]
            row.gap_safe_ms = _ms(entered[0] - gap) if entered else None
    return row


def _cycle(protocol: Any, command: str, t_s: float, detail: dict[str, Any], dt: float) -> int:
    """The cycle a lost command answered (its CycleEcho), else the tick it was lost in."""
    try:
        data = bytes.fromhex(detail["data"])
        spec = protocol.message(command)
        return int(spec.db_message.decode(data, decode_choices=False)["CycleEcho"])
    except (KeyError, ValueError):
        return round(t_s / dt)


def _match_frames(
    row: Row,
    protocol: Any,
    command: str,
    trace: TraceReader,
    injected: list[tuple[float, dict[str, Any]]],
    events: list[tuple[float, str, dict[str, Any]]],
    dt: float,
    detections: list[float],
) -> None:
    """Detected / applied of injected frames that reach the receiver, matched by content."""
    want = collections.Counter(
        _frame_key(int(d["id"]), d["data"]) for _, d in injected if "data" in d
    )
    row.injected = sum(want.values())
    left = collections.Counter(want)
    reasons: collections.Counter[str] = collections.Counter()
    for t, kind, d in events:
        if kind != "frame_dropped":
            continue
        key = d.get("frame")
        if left.get(key, 0) > 0:
            left[key] -= 1
            reasons[d["reason"]] += 1
            detections.append(t)
        elif d.get("message") == command:
            row.genuine_rejected += 1
    applied, late = _valve_answers(trace, command, dt)
    signals_of = {key: _signals(protocol, key) for key in left}
    by_signals: dict[tuple[tuple[str, float], ...], list[str]] = collections.defaultdict(list)
    for key, sig in signals_of.items():
        if sig is not None:
            by_signals[sig].append(key)
    for sig, t in late:  # arrived valid but late: the answer to an earlier cycle
        for key in by_signals.get(sig, ()):
            if left[key] > 0:
                left[key] -= 1
                reasons["late"] += 1
                detections.append(t)
                break
    for sig in applied:
        for key in by_signals.get(sig, ()):
            if left[key] > 0:
                left[key] -= 1
                row.applied += 1
                break
    row.detected = sum(reasons.values())
    row.reasons = dict(reasons)


def _neutral_commands(trace: TraceReader, command: str, t_first: float) -> list[float]:
    """Plant times at which the valve ECU received a NEUTRAL command, from ``t_first``."""
    return [
        t_ns / 1e9
        for _, t_ns, d in trace.messages([f"{DECODED_PREFIX}{command}"])
        if int(d["Mode"]) == 0 and t_ns / 1e9 >= t_first - 1e-9
    ]


def _signals(protocol: Any, frame_key: str) -> tuple[tuple[str, float], ...] | None:
    """The decoded signals of a frame (as the bridge records them), or None if invalid."""
    arb, data = frame_key.split("#")
    result = protocol.decode(int(arb, 16), bytes.fromhex(data))
    if not result.ok:
        return None
    return tuple(sorted((k, float(v)) for k, v in result.signals.items()))


def _valve_answers(
    trace: TraceReader, command: str, dt: float
) -> tuple[list[tuple[tuple[str, float], ...]], list[tuple[tuple[tuple[str, float], ...], float]]]:
    """Commands the valve ECU accepted (decoded signals): the command of a cycle (the
    first valid frame echoing it) and, apart, late answers to an earlier cycle."""
    applied: list[tuple[tuple[str, float], ...]] = []
    late: list[tuple[tuple[tuple[str, float], ...], float]] = []
    seen: set[int] = set()
    for _, t_ns, d in trace.messages([f"{DECODED_PREFIX}{command}"]):
        sig = tuple(sorted((k, float(v)) for k, v in d.items() if k != "timestamp"))
        tick = round(t_ns / 1e9 / dt)
        if int(d["CycleEcho"]) == tick % 256 and tick not in seen:
            seen.add(tick)
            applied.append(sig)
        else:
            late.append((sig, t_ns / 1e9))
    return applied, late


def _first_gap(missing: Sequence[float], dt: float, length: int) -> float | None:
    """Start (s) of the first run of ``length`` consecutive cycles without a valid command."""
    ticks = sorted({round(t / dt) for t in missing})
    run = 0
    for n, tick in enumerate(ticks):
        run = run + 1 if n and tick == ticks[n - 1] + 1 else 1
        if run >= length:
            return (tick - length + 1) * dt
    return None


def _ms(seconds: float) -> float:
    return round(1e3 * seconds, 1)


# --------------------------------------------------------------------------- output


def markdown_table(rows: Sequence[Row]) -> str:
    """The table: class / injected / detected / reaction / safe state / recovered."""
    lines = [
        "| class | injected | detected (how) | detection | safe state | recovered | "
        "effect on the loop |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        how = ", ".join(f"{k} {v}" for k, v in sorted(r.reasons.items())) or "—"
        detected = f"{r.detected} ({how})"
        detection = "—" if r.detect_ms is None else f"+{r.detect_ms:g} ms"
        if r.safe:
            safe = f"yes, +{r.safe_ms:g} ms ({r.safe_reason})"
        elif r.needed:
            safe = "**no**"
        else:
            gaps = f"{r.commands_missing} cycles without a command, none as long as the timeout"
            safe = (
                "not needed ("
                + ("every cycle had a valid command" if r.commands_missing == 0 else gaps)
                + ")"
            )
        if r.recovered is None:
            recovered = "n/a (no restart)" if r.key == "crash" else "—"
        elif r.recovered:
            recovered = f"yes, +{r.recover_ms:g} ms after the window"
        else:
            recovered = "**no**"
        effects = []
        if r.applied:
            effects.append(f"**the valve applied {_n(r.applied, 'injected command')}**")
        if r.genuine_rejected:
            effects.append(f"{_n(r.genuine_rejected, 'genuine command')} rejected")
        if r.commands_missing:
            effects.append(f"{_n(r.commands_missing, 'cycle')} without a valid command")
        if r.neutral_commands:
            effects.append(f"{_n(r.neutral_commands, 'neutral command')} from the controller")
        lines.append(
            f"| {r.title} | {r.injected} {r.unit} | {detected} | {detection} | {safe} | "
            f"{recovered} | {'; '.join(effects) or 'none'} |"
        )
    return "\n".join(lines)


def _n(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def write_markdown(rows: Sequence[Row], path: Path, command_line: str) -> None:
    """Put the table between the markers of ``path`` (a new file gets a short page)."""
    block = "\n".join([BEGIN, f"Produced by `{command_line}`.", "", markdown_table(rows), "", END])
    text = path.read_text(encoding="utf-8") if path.exists() else ""
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        text = head + block + rest.split(END, 1)[1]
    else:
        text = (text or "# Fault injection: the per-class report\n\n") + block + "\n"
    path.write_text(text, encoding="utf-8")


def write_json(rows: Sequence[Row], path: Path) -> None:
    path.write_text(json.dumps([r.as_dict() for r in rows], indent=2) + "\n", encoding="utf-8")
