"""The authenticated command profile: SecOC-style MACs on the commands that move a valve.

Plain E2E (Profile 1: CRC-8 with a data ID, alive counter) detects corruption,
loss, repetition and a node that copies a source address without the E2E state.
It cannot stop a node that reproduces the whole protocol: data ID, counter,
CRC and source address are all public. This opt-in profile adds what AUTOSAR
SecOC adds: a truncated AES-128-CMAC (RFC 4493) under a 128-bit key that only
the controller and the valve ECU hold, over

    data ID (16 bit, big-endian) ‖ the plain frame without its CRC byte ‖
    full freshness value (64 bit, big-endian)

The layout lives in a DBC overlay, ``can_bridge/machines/<plant>/secoc.dbc`` next to the plant's
protocol: each message listed there replaces the plant's message of that name.
A secured message is its plain frame (same identifier, same signals at the same
bits) followed by the ``Authenticator`` signal, which fills the rest of the 8
bytes of classic CAN and carries the first bytes of the CMAC. The E2E Profile 1
CRC is computed last, over all bytes, MAC included, so corruption on the wire is
still reported as a CRC failure and only a frame that is intact but not
authentic as :attr:`~can_bridge.protocol.RxStatus.AUTH_FAILED`.

A sensor set is signed as a whole: the overlay adds a *set authenticator*
message (its ``SecOCSignedSet`` attribute names the messages it covers), sent
after the set, whose MAC covers every frame of the set as sent. The controller
completes a set only when its authenticator verifies over the frames it
accepted (:class:`SetSender`, :class:`SetReceiver`, :class:`CoveredReceiver`).

Freshness: the full freshness value is a per-message frame counter, 0 for the
first frame of a session. What the frame carries of it is the Profile 1 alive
counter, ``freshness mod 15``: the counter is already there, so all the free bits
go to the MAC. The receiver keeps the last accepted full value ``L`` and
accepts a frame only for a value ``F`` with ``L < F <= L + window`` whose
residue is the frame's counter and for which the MAC verifies; it tries those
candidates in turn (one MAC per 15 frames of window). A frame that is not
authentic never touches the E2E counter state, so a forger cannot push the real
controller's next frame out as a repetition. See docs/secoc.md for what this
protects against and what it costs.

Sessions: with a state folder (:class:`SessionStore`) the full freshness value
is ``session << 32 | n``; a sender takes a new session at every start, a
receiver accepts only sessions newer than the last one it stored, so frames
recorded in an earlier session are refused.

>>> from can_bridge.protocol import load_protocol
>>> key = CommandKey(bytes(range(16)), source="example")
>>> proto = SecuredProtocol(load_protocol("stick_cylinder"), key, freshness_window=300)
>>> arb_id, data = proto.sender("ValveCommand").encode(
...     {"Mode": "ACTIVE", "CycleEcho": 7, "SpoolCommand": 1.25})
>>> len(data), proto.receiver("ValveCommand").check(arb_id, data).signals["SpoolCommand"]
(8, 1.25)
"""

from __future__ import annotations

import dataclasses
import hmac
import logging
import os
import stat
import string
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import e2e.p01

from can_bridge.machines import machines, secoc_file
from can_bridge.protocol import compiled
from can_bridge.protocol.codec import (
    COUNTER_SIGNAL,
    CRC_SIGNAL,
    P01_COUNTER_MODULUS,
    P01_DATA_ID_MODE,
    MessageSpec,
    Protocol,
    Receiver,
    ReceiverSet,
    RxResult,
    RxStatus,
    Sender,
    SignalValue,
    load_protocol,
)
from can_bridge.tomlcheck import Checker, Key
from hilcan.errors import ConfigError, ProtocolError

log = logging.getLogger(__name__)

#: The signal that carries the truncated MAC in a secured message.
AUTHENTICATOR_SIGNAL = "Authenticator"
#: AES-128: the key is 16 bytes.
KEY_BYTES = 16
#: Bytes of the full freshness value in the MAC input (big-endian).
FRESHNESS_BYTES = 8
#: Largest window allowed: a rejected frame costs one MAC per 15 frames of window.
MAX_FRESHNESS_WINDOW = 15 * 256
#: Shortest truncated MAC an overlay may declare, bits.
MIN_MAC_BITS = 24
#: The full freshness value is ``session << SESSION_SHIFT | frames sent in the session``.
SESSION_SHIFT = 32
#: Largest session number (the freshness value is 64 bits).
MAX_SESSION = (1 << (8 * FRESHNESS_BYTES - SESSION_SHIFT)) - 1
#: Sessions beyond the current one a receiver tries on a frame that fails in it (a sender
#: restarted this many times without a frame heard is locked out: fail-safe).
SESSION_LOOKAHEAD = 3
#: Message attribute of a set authenticator: the messages whose frames its MAC covers.
SIGNED_SET_ATTRIBUTE = "SecOCSignedSet"
#: Signal of the sensor cycle, shared by the frames of one set and its authenticator.
CYCLE_SIGNAL = "Cycle"
#: Cycles of covered frames a set receiver keeps.
SET_CYCLES_KEPT = 4


# --------------------------------------------------------------------------- [security]


@dataclass(frozen=True)
class SecuritySpec:
    """``[security]``: the authenticated command profile (this module's profile).

    Off unless the scenario names where the key is. The key itself is never in
    the scenario (whose text goes into the trace), only its file or variable.

    Attributes
    ----------
    command_key_file : str or None
        File holding the 128-bit command key (16 raw bytes or 32 hex digits),
        resolved against the scenario's folder.
    command_key_env : str or None
        Environment variable holding the key as 32 hex digits (instead of a file).
    freshness_window : int
        How many frames a command's freshness value may be ahead of the last
        accepted one: the longest command outage the valve ECU recovers from
        (300: 1 s at 300 Hz). Each 15 frames of window is one more MAC a
        receiver tries on a frame that is not authentic.
    state_dir : str or None
        Folder where each node keeps its session counters (:class:`SessionStore`),
        resolved against the scenario's folder; ``None``: every run is session 0
        (frames of an earlier run are accepted until the freshness passes them).
    """

    command_key_file: str | None = None
    command_key_env: str | None = None
    freshness_window: int = 300
    state_dir: str | None = None

    @property
    def enabled(self) -> bool:
        """``True`` when commands are authenticated."""
        return self.command_key_file is not None or self.command_key_env is not None


def _window(v: int) -> str | None:
    if 1 <= v <= MAX_FRESHNESS_WINDOW:
        return None
    return f"must be 1..{MAX_FRESHNESS_WINDOW} frames, got {v!r}"


_SECURITY_KEYS: dict[str, Key] = {
    "command_key_file": Key(str, None),
    "command_key_env": Key(str, None),
    "freshness_window": Key(int, SecuritySpec.freshness_window, _window),
    "state_dir": Key(str, None),
}


def check_security(
    checker: Checker, raw: dict[str, Any], folder: Path, plant_name: str | None
) -> SecuritySpec:
    """A scenario's ``[security]`` checked into a :class:`SecuritySpec`: one key source
    that yields a 128-bit key, for a plant with an authenticated layout (problems go to
    ``checker``; ``folder`` resolves a relative key file)."""
    values = checker.keys(raw, "security", _SECURITY_KEYS)
    if not raw:
        return SecuritySpec()
    file, env = values.get("command_key_file"), values.get("command_key_env")
    if file is not None and env is not None:
        checker.add(
            "security", "command_key_env", "give command_key_file or command_key_env, not both"
        )
        return SecuritySpec()
    if file is None and env is None:
        if "command_key_file" not in raw and "command_key_env" not in raw:
            checker.add(
                "security",
                None,
                "needs command_key_file (a key file) or command_key_env (a variable holding "
                "the key); the key itself never goes into a scenario",
            )
        return SecuritySpec()
    if file is not None:
        file = str(folder / Path(file).expanduser())
    problem = key_problem(file=file, env=env)
    if problem is not None:
        checker.add(
            "security", "command_key_file" if file is not None else "command_key_env", problem
        )
    if plant_name is not None and not overlay_path(plant_name).is_file():
        checker.add(
            "security",
            None,
            f"plant {plant_name!r} has no authenticated command layout "
            f"({overlay_path(plant_name)}); plants with one: {', '.join(secured_plants())}",
        )
    state_dir = values.get("state_dir")
    if state_dir is not None:
        state_dir = str(folder / Path(state_dir).expanduser())
        if Path(state_dir).exists() and not Path(state_dir).is_dir():
            checker.add("security", "state_dir", f"{state_dir} exists and is not a folder")
    return SecuritySpec(
        file, env, values.get("freshness_window", SecuritySpec.freshness_window), state_dir
    )


# --------------------------------------------------------------------------- the key


class CommandKey:
    """A 128-bit AES key for the command MACs.

    The key bytes are held only inside the ``cryptography`` CMAC context; they
    appear in no ``repr``, no log line and no trace.

    Parameters
    ----------
    key : bytes
        16 bytes.
    source : str
        Where it came from (a file name, an environment variable), for messages.

    Raises
    ------
    ConfigError
        If ``key`` is not 16 bytes.
    """

    def __init__(self, key: bytes, *, source: str) -> None:
        if not isinstance(key, bytes | bytearray) or len(key) != KEY_BYTES:
            size = len(key) if isinstance(key, bytes | bytearray) else type(key).__name__
            raise ConfigError(f"command key from {source}: {size} bytes, an AES-128 key is 16")
        try:  # imported here: only a run with the profile on needs the package
            from cryptography.hazmat.primitives.ciphers import algorithms
            from cryptography.hazmat.primitives.cmac import CMAC
        except ImportError as exc:
            raise ConfigError(
                "the authenticated command profile needs the cryptography package "
                "(pip install cryptography==51.0.1, a hilcan dependency)"
            ) from exc

        self.source = source
        self._cmac = CMAC(algorithms.AES(bytes(key)))  # copied for every MAC, never finalized

    def __repr__(self) -> str:
        return f"CommandKey(<128-bit key from {self.source}>)"

    def mac(self, message: bytes) -> bytes:
        """The full 16-byte AES-128-CMAC of ``message`` (RFC 4493)."""
        cmac = self._cmac.copy()
        cmac.update(message)
        return cmac.finalize()

    def authenticator(self, data_id: int, authentic: bytes, freshness: int, size: int) -> bytes:
        """The first ``size`` bytes of the CMAC over ``data_id ‖ authentic ‖ freshness``.

        Parameters
        ----------
        data_id : int
            16-bit data ID of the secured message.
        authentic : bytes
            The secured part of the frame (the plain frame without its CRC byte).
        freshness : int
            Full freshness value, 0 .. 2**64 - 1.
        size : int
            Bytes of MAC to keep (SecOC keeps the most significant ones).
        """
        message = (
            data_id.to_bytes(2, "big")
            + bytes(authentic)
            + freshness.to_bytes(FRESHNESS_BYTES, "big")
        )
        return self.mac(message)[:size]


def _parse_key(raw: bytes, where: str) -> bytes:
    """16 raw bytes, or 32 hex digits (whitespace around them ignored)."""
    text = raw.strip()
    hexdigits = string.hexdigits.encode()
    if text and all(c in hexdigits for c in text):
        if len(text) != 2 * KEY_BYTES:
            raise ConfigError(
                f"{where}: {len(text)} hex digits; a 128-bit key is 32 hex digits (or 16 raw bytes)"
            )
        return bytes.fromhex(text.decode())
    if len(raw) != KEY_BYTES:
        raise ConfigError(
            f"{where}: {len(raw)} bytes; a 128-bit key is 16 raw bytes or 32 hex digits"
        )
    return raw


def read_key(*, file: str | os.PathLike[str] | None = None, env: str | None = None) -> CommandKey:
    """Read the command key from a file or from an environment variable (exactly one).

    A key file holds 16 raw bytes or 32 hex digits; the variable holds 32 hex
    digits. A key file that group or others may read is used, with a warning.

    Raises
    ------
    ConfigError
        No source, both, a missing file or variable, or a key that is not 128
        bits; the message names the file or the variable, never the key.
    """
    if (file is None) == (env is None):
        raise ConfigError("the command key needs exactly one source: a key file or a variable")
    if file is not None:
        path = Path(file)
        where = f"command key file {path}"
        try:
            raw = path.read_bytes()
            mode = path.stat().st_mode
        except FileNotFoundError:
            raise ConfigError(f"{where}: no such file") from None
        except OSError as exc:
            raise ConfigError(f"{where}: cannot read it: {exc.strerror or exc}") from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            log.warning("%s is accessible to group or others (mode %o)", where, mode & 0o777)
        return CommandKey(_parse_key(raw, where), source=str(path))
    assert env is not None
    where = f"command key variable {env}"
    value = os.environ.get(env)
    if value is None:
        raise ConfigError(f"{where}: not set in the environment")
    if not value.strip():
        raise ConfigError(f"{where}: empty; it must hold 32 hex digits")
    text = value.strip().encode()
    if not all(c in string.hexdigits.encode() for c in text):
        raise ConfigError(f"{where}: not hex digits; it must hold 32 hex digits")
    return CommandKey(_parse_key(text, where), source=f"${env}")


def key_problem(
    *, file: str | os.PathLike[str] | None = None, env: str | None = None
) -> str | None:
    """Why :func:`read_key` would fail for this source, or ``None`` (for config checks)."""
    try:
        read_key(file=file, env=env)
    except ConfigError as exc:
        return str(exc)
    return None


# --------------------------------------------------------------------------- sessions


class SessionStore:
    """Session counters kept in a folder, so that freshness survives a restart.

    The full freshness value of a frame is ``session << 32 | n``, ``n`` counting
    the frames of the session from 0. A **sender** takes the next session when it
    is created (the stored one plus one, written and synced before its first
    frame), so no two of its sessions share a freshness value. A **receiver**
    stores the newest session it has accepted a frame of (written before that
    frame is accepted, once per session) and, created again, accepts only newer
    sessions: frames recorded in any earlier session are refused.

    One file per message and role, ``<plant>.<message>.<tx|rx>``, holding the
    session number in decimal.

    Parameters
    ----------
    folder : path
        The state folder (created if missing).
    plant : str
        The plant's name (the files' prefix).
    """

    def __init__(self, folder: str | os.PathLike[str], plant: str) -> None:
        self.folder = Path(folder)
        self.plant = plant

    def path(self, message: str, role: str) -> Path:
        """The file of ``message``'s ``role`` (``"tx"`` or ``"rx"``) session."""
        return self.folder / f"{self.plant}.{message}.{role}"

    def read(self, message: str, role: str) -> int:
        """The stored session (0 when there is no file yet).

        Raises
        ------
        ConfigError
            The file cannot be read or does not hold a session number.
        """
        path = self.path(message, role)
        try:
            text = path.read_text(encoding="ascii").strip()
        except FileNotFoundError:
            return 0
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"session file {path}: cannot read it: {exc}") from None
        if not text.isdigit() or int(text) > MAX_SESSION:
            raise ConfigError(f"session file {path}: {text[:20]!r} is not a session number")
        return int(text)

    def write(self, message: str, role: str, session: int) -> None:
        """Store ``session`` durably (a synced temporary file renamed over the old one)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.path(message, role)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        with open(tmp, "w", encoding="ascii") as f:
            f.write(f"{session}\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    def next_tx(self, message: str) -> int:
        """A sender's new session: the stored one plus one, stored before it is used."""
        session = self.read(message, "tx") + 1
        if session > MAX_SESSION:
            raise ConfigError(f"session file {self.path(message, 'tx')}: sessions exhausted")
        self.write(message, "tx", session)
        return session


# --------------------------------------------------------------------------- layouts


@dataclass(frozen=True, slots=True)
class AuthLayout:
    """Where a secured message keeps its MAC.

    Attributes
    ----------
    plain : MessageSpec
        The plant's plain message of that name.
    mac_offset : int
        First byte of the MAC (equal to the plain DLC).
    mac_bytes : int
        Truncated MAC length, bytes.
    """

    plain: MessageSpec
    mac_offset: int
    mac_bytes: int


@dataclass(frozen=True, slots=True)
class SetLayout:
    """A set authenticator: one frame whose MAC covers a set of other messages' frames.

    Attributes
    ----------
    covers : tuple[MessageSpec, ...]
        The plain messages of the set, in the order their frames enter the MAC.
    mac_offset : int
        First byte of the MAC (after CRC, Counter and Cycle).
    mac_bytes : int
        Truncated MAC length, bytes.
    """

    covers: tuple[MessageSpec, ...]
    mac_offset: int
    mac_bytes: int
    #: Names of the covered messages, in MAC order.
    names: tuple[str, ...] = dataclasses.field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "names", tuple(m.name for m in self.covers))


def overlay_path(plant: str) -> Path:
    """The overlay DBC of ``plant`` (it need not exist)."""
    return secoc_file(plant)


def secured_plants() -> list[str]:
    """Plants with an authenticated command layout (``secoc.dbc`` in its machine folder)."""
    return [name for name in machines() if secoc_file(name).is_file()]


_SAME_SIGNAL = (
    "start",
    "length",
    "byte_order",
    "is_signed",
    "scale",
    "offset",
    "minimum",
    "maximum",
    "unit",
    "choices",
)


def _auth_problems(db: Any, start: int, dlc: int) -> list[str]:
    auth = db.get_signal_by_name(AUTHENTICATOR_SIGNAL)
    if (
        auth.byte_order != "little_endian"
        or auth.is_signed
        or auth.scale != 1
        or auth.offset != 0
        or auth.start != start
        or auth.start + auth.length != 8 * dlc
        or auth.length % 8
    ):
        return [
            f"{AUTHENTICATOR_SIGNAL} must be {start}|{8 * dlc - start}@1+ "
            "(1,0): whole bytes up to the end of the frame"
        ]
    if auth.length < MIN_MAC_BITS:
        return [f"{AUTHENTICATOR_SIGNAL} of {auth.length} bits; at least {MIN_MAC_BITS}"]
    return []


def _layout_problems(plain: MessageSpec, secured: MessageSpec) -> list[str]:
    problems = []
    if secured.arbitration_id != plain.arbitration_id:
        problems.append(
            f"ID {secured.arbitration_id:#010x}, the plain message has {plain.arbitration_id:#010x}"
        )
    if secured.sender != plain.sender:
        problems.append(f"sender {secured.sender}, the plain message's is {plain.sender}")
    if secured.cycle_time_us != plain.cycle_time_us:
        problems.append(
            f"cycle {secured.cycle_time_us} µs, the plain message's is {plain.cycle_time_us} µs"
        )
    db = secured.db_message
    for sig in plain.db_message.signals:
        if sig.name not in {s.name for s in db.signals}:
            problems.append(f"no signal {sig.name} (the plain message has it)")
            continue
        mine = db.get_signal_by_name(sig.name)
        differ = [a for a in _SAME_SIGNAL if getattr(mine, a) != getattr(sig, a)]
        if differ:
            problems.append(f"signal {sig.name} differs from the plain one in {', '.join(differ)}")
    extra = {s.name for s in db.signals} - {s.name for s in plain.db_message.signals}
    if extra != {AUTHENTICATOR_SIGNAL}:
        problems.append(
            f"must add exactly the signal {AUTHENTICATOR_SIGNAL} to the plain ones, "
            f"adds {', '.join(sorted(extra)) or 'none'}"
        )
        return problems
    return problems + _auth_problems(db, 8 * plain.dlc, secured.dlc)


def _set_problems(spec: MessageSpec, protocol: Protocol) -> tuple[list[str], list[MessageSpec]]:
    """A set authenticator's problems, and the plain messages it covers."""
    attr = spec.db_message.dbc.attributes.get(SIGNED_SET_ATTRIBUTE) if spec.db_message.dbc else None
    names = str(attr.value).replace(",", " ").split() if attr is not None else []
    if not names:
        return [
            f"not a message of {protocol.path}, and no {SIGNED_SET_ATTRIBUTE} attribute "
            "naming the messages whose frames it authenticates"
        ], []
    problems, covers = [], []
    for name in names:
        plain = next((m for m in protocol.messages if m.name == name), None)
        if plain is None:
            problems.append(f"{SIGNED_SET_ATTRIBUTE}: {name} is not a message of {protocol.path}")
            continue
        if plain.sender != spec.sender or plain.cycle_time_us != spec.cycle_time_us:
            problems.append(
                f"{SIGNED_SET_ATTRIBUTE}: {name} is sent by {plain.sender} every "
                f"{plain.cycle_time_us} µs; the set's frame must have the same sender and cycle"
            )
        if CYCLE_SIGNAL not in {s.name for s in plain.db_message.signals}:
            problems.append(f"{SIGNED_SET_ATTRIBUTE}: {name} has no {CYCLE_SIGNAL} signal")
        covers.append(plain)
    if len(set(names)) != len(names):
        problems.append(f"{SIGNED_SET_ATTRIBUTE} names a message twice")
    if spec.pgn in {m.pgn for m in protocol.messages}:
        problems.append(f"PGN {spec.pgn:#06x} already used by the plain protocol")
    db = spec.db_message
    if {s.name for s in db.signals} != {
        CRC_SIGNAL,
        COUNTER_SIGNAL,
        CYCLE_SIGNAL,
        AUTHENTICATOR_SIGNAL,
    }:
        problems.append(
            f"signals must be exactly {CRC_SIGNAL}, {COUNTER_SIGNAL}, {CYCLE_SIGNAL} and "
            f"{AUTHENTICATOR_SIGNAL}"
        )
        return problems, covers
    cycle = db.get_signal_by_name(CYCLE_SIGNAL)
    if (cycle.start, cycle.length, cycle.byte_order) != (16, 8, "little_endian"):
        problems.append(f"{CYCLE_SIGNAL} must be 16|8@1+ (byte 2)")
    return problems + _auth_problems(db, 24, spec.dlc), covers


def load_overlay(
    protocol: Protocol,
) -> tuple[dict[str, tuple[MessageSpec, AuthLayout]], dict[str, tuple[MessageSpec, SetLayout]]]:
    """The secured messages of ``protocol``'s plant, checked against its plain ones.

    Returns
    -------
    tuple[dict, dict]
        Secured messages, name -> (secured spec, MAC layout); and set
        authenticators, name -> (spec, set layout).

    Raises
    ------
    ConfigError
        No overlay for the plant, or every problem of it, each naming the file.
    """
    path = overlay_path(protocol.name)
    if not path.is_file():
        known = ", ".join(secured_plants()) or "none"
        raise ConfigError(
            f"plant {protocol.name!r} has no authenticated command layout ({path} is missing; "
            f"plants with one: {known})"
        )
    overlay = load_protocol(path, compiled=protocol.compiled)
    problems = []
    if overlay.bitrate != protocol.bitrate:
        problems.append(f"{path}: bitrate {overlay.bitrate}, the plant's is {protocol.bitrate}")
    out: dict[str, tuple[MessageSpec, AuthLayout]] = {}
    sets: dict[str, tuple[MessageSpec, SetLayout]] = {}
    plain_ids = {m.data_id: m.name for m in protocol.messages}
    for spec in overlay.messages:
        here = f"{path}: {spec.name}"
        plain = next((m for m in protocol.messages if m.name == spec.name), None)
        if plain is None:
            found, covers = _set_problems(spec, protocol)
        else:
            found = _layout_problems(plain, spec)
        if spec.data_id in plain_ids:
            found.append(
                f"E2EDataID {spec.data_id:#06x} already used by {plain_ids[spec.data_id]} "
                "of the plain protocol; a secured layout needs its own"
            )
        problems += [f"{here}: {p}" for p in found]
        if found:
            continue
        auth = spec.db_message.get_signal_by_name(AUTHENTICATOR_SIGNAL)
        secured = dataclasses.replace(
            spec,
            payload_signals=tuple(s for s in spec.payload_signals if s != AUTHENTICATOR_SIGNAL),
        )
        if plain is None:
            sets[spec.name] = (secured, SetLayout(tuple(covers), auth.start // 8, auth.length // 8))
        else:
            out[spec.name] = (secured, AuthLayout(plain, auth.start // 8, auth.length // 8))
    covered = [n for _, layout in sets.values() for n in layout.names]
    for name in sorted({n for n in covered if covered.count(n) > 1 or n in out}):
        problems.append(f"{path}: {name} is covered twice (secured, or in two sets)")
    if problems:
        raise ConfigError(f"invalid authenticated layout {path}", problems)
    return out, sets


def _with_overlay(
    base: Protocol,
    secured: Mapping[str, tuple[MessageSpec, AuthLayout]],
    sets: Mapping[str, tuple[MessageSpec, SetLayout]],
) -> list[MessageSpec]:
    messages = [secured[m.name][0] if m.name in secured else m for m in base.messages]
    return messages + [spec for spec, _ in sets.values()]


def secured_layout(protocol: Protocol) -> Protocol:
    """``protocol`` with its secured messages' layouts and set authenticators, and no key.

    For what needs only the frame layout: bus load, and stateless decoding of
    traces (E2E checked, the MAC not). Its senders and receivers are the plain
    ones: to send or accept commands use :class:`SecuredProtocol`.
    """
    secured, sets = load_overlay(protocol)
    return Protocol(protocol.database, protocol.path, _with_overlay(protocol, secured, sets))


def signed_sets(protocol: Protocol, messages: Iterable[str]) -> tuple[str, ...]:
    """The set authenticators covering frames of ``messages`` (none for a plain protocol).

    A node that sends or receives the sensor set adds these to it: the set is
    complete only with its authenticator frame.
    """
    if not isinstance(protocol, SecuredProtocol):
        return ()
    chosen = set(messages)
    return tuple(name for name, (_, layout) in protocol._sets.items() if set(layout.names) & chosen)


def set_senders(protocol: Protocol, messages: Iterable[str]) -> list[SetSender]:
    """A :class:`SetSender` for each of :func:`signed_sets` (none for a plain protocol);
    each starts a new session."""
    if not isinstance(protocol, SecuredProtocol):
        return []
    return [protocol.set_sender(name) for name in signed_sets(protocol, messages)]


# --------------------------------------------------------------------------- protocol


class SecuredProtocol(Protocol):
    """A plant protocol with the authenticated profile on.

    :meth:`sender` and :meth:`receiver` of a secured message give a
    :class:`SecuredSender` / :class:`SecuredReceiver`; a set authenticator is
    sent with :meth:`set_sender` and checked by the :class:`SetReceiver` of
    :meth:`receivers`; every other message is the plain protocol's. The nodes
    use it exactly as a :class:`Protocol`.

    Parameters
    ----------
    base : Protocol
        The plant's plain protocol.
    key : CommandKey
        The shared key.
    freshness_window : int
        Frames ahead of the last accepted one a receiver accepts, 1 ..
        :data:`MAX_FRESHNESS_WINDOW` (a scenario's default:
        :attr:`SecuritySpec.freshness_window`).
    state_dir : path, optional
        Where the session counters are kept (:class:`SessionStore`); ``None``:
        every sender and receiver is in session 0.

    Raises
    ------
    ConfigError
        No overlay for the plant, or a bad one; a window out of range.
    """

    def __init__(
        self,
        base: Protocol,
        key: CommandKey,
        *,
        freshness_window: int,
        state_dir: str | os.PathLike[str] | None = None,
    ) -> None:
        if not 1 <= freshness_window <= MAX_FRESHNESS_WINDOW:
            raise ConfigError(
                f"freshness window {freshness_window} frames outside 1..{MAX_FRESHNESS_WINDOW}"
            )
        self._overlay, self._sets = load_overlay(base)
        super().__init__(base.database, base.path, _with_overlay(base, self._overlay, self._sets))
        self.plain = base
        self.key = key
        self.freshness_window = freshness_window
        self.overlay_path = overlay_path(base.name)
        self.sessions = None if state_dir is None else SessionStore(state_dir, base.name)

    def __repr__(self) -> str:
        return (
            f"SecuredProtocol({self.name!r}, secured: {', '.join(self.secured_messages)}, "
            f"{self.bitrate} bit/s)"
        )

    @property
    def secured_messages(self) -> tuple[str, ...]:
        """Names of the messages that carry a MAC (set authenticators included)."""
        return (*self._overlay, *self._sets)

    def _tx_freshness(self, name: str) -> int:
        return 0 if self.sessions is None else self.sessions.next_tx(name) << SESSION_SHIFT

    def _rx_session(self, name: str) -> dict[str, Any]:
        if self.sessions is None:
            return {"session": -1, "on_new_session": None}
        store = self.sessions
        return {
            "session": store.read(name, "rx"),
            "on_new_session": lambda s: store.write(name, "rx", s),
        }

    def sender(self, name: str, *, freshness: int | None = None) -> Sender:
        """A sender for ``name``: a :class:`SecuredSender` if secured, its first frame
        carrying ``freshness`` (default: the start of a new session)."""
        if name not in self._overlay:
            return super().sender(name)
        spec, layout = self._overlay[name]
        if freshness is None:
            freshness = self._tx_freshness(name)
        return SecuredSender(spec, layout, self.key, freshness=freshness)

    def set_sender(self, name: str, *, freshness: int | None = None) -> SetSender:
        """A :class:`SetSender` for the set authenticator ``name`` (default freshness:
        the start of a new session).

        Raises
        ------
        ProtocolError
            If ``name`` is not a set authenticator of this protocol.
        """
        if name not in self._sets:
            raise ProtocolError(f"{name!r} is not a set authenticator of {self.overlay_path}")
        spec, layout = self._sets[name]
        if freshness is None:
            freshness = self._tx_freshness(name)
        return SetSender(spec, layout, self.key, freshness=freshness)

    def receiver(self, name: str, *, max_delta_counter_init: int = 1) -> Receiver:
        """A receiver for ``name``; a :class:`SecuredReceiver` if the message is secured
        (a set authenticator's sees only the frames given to its ``frames``)."""
        if name in self._sets:
            spec, set_layout = self._sets[name]
            return SetReceiver(
                spec,
                set_layout,
                self.key,
                SetFrames(),
                freshness_window=self.freshness_window,
                max_delta_counter_init=max_delta_counter_init,
                **self._rx_session(name),
            )
        if name not in self._overlay:
            return super().receiver(name, max_delta_counter_init=max_delta_counter_init)
        spec, layout = self._overlay[name]
        return SecuredReceiver(
            spec,
            layout,
            self.key,
            freshness_window=self.freshness_window,
            max_delta_counter_init=max_delta_counter_init,
            **self._rx_session(name),
        )

    def receivers(
        self, names: Iterable[str] | None = None, *, max_delta_counter_init: int = 1
    ) -> ReceiverSet:
        """As :meth:`Protocol.receivers`; the frames of a set's messages accepted here
        are what that set's authenticator, if it is among ``names``, verifies."""
        chosen = [m.name for m in self.messages] if names is None else list(names)
        receivers: list[Receiver] = []
        covered: dict[str, SetFrames] = {}
        for name in chosen:
            receiver = self.receiver(name, max_delta_counter_init=max_delta_counter_init)
            if isinstance(receiver, SetReceiver):
                covered.update(dict.fromkeys(receiver.layout.names, receiver.frames))
            receivers.append(receiver)
        for n, name in enumerate(chosen):
            if name in covered:
                receivers[n] = CoveredReceiver(
                    self.message(name), covered[name], max_delta_counter_init=max_delta_counter_init
                )
        return ReceiverSet(self, receivers)


def secure_protocol(protocol: Protocol, security: SecuritySpec) -> Protocol:
    """``protocol`` with the profile on if the scenario's ``[security]`` asks for it.

    Raises
    ------
    ConfigError
        The key cannot be read (naming the file or variable), or the plant has
        no valid authenticated layout.
    """
    if not security.enabled:
        return protocol
    key = read_key(file=security.command_key_file, env=security.command_key_env)
    return SecuredProtocol(
        protocol, key, freshness_window=security.freshness_window, state_dir=security.state_dir
    )


# --------------------------------------------------------------------------- send, receive


def _check_freshness(freshness: int) -> None:
    if not 0 <= freshness < 1 << (8 * FRESHNESS_BYTES):
        raise ProtocolError(f"freshness value {freshness} outside 0..2**64-1")


def _protect(frame: bytearray, spec: MessageSpec) -> None:
    if spec.codec is None or not compiled.p01_protect(frame, spec.data_id):
        e2e.p01.e2e_p01_protect(
            frame,
            spec.data_id,
            data_id_mode=P01_DATA_ID_MODE,
            length=spec.dlc,
            increment_counter=False,
        )


class SecuredSender(Sender):
    """Encodes one secured message: the plain frame, its MAC, then the CRC.

    The plain message's :class:`~can_bridge.protocol.Sender` checks the values
    and keeps the alive counter, which is ``freshness mod 15`` throughout.

    Parameters
    ----------
    spec : MessageSpec
        The secured message.
    layout : AuthLayout
        Its plain message and MAC position.
    key : CommandKey
        The command key.
    freshness : int
        Full freshness value of the first frame (``session << 32``: 0 for session 0).
    """

    def __init__(
        self, spec: MessageSpec, layout: AuthLayout, key: CommandKey, *, freshness: int = 0
    ) -> None:
        _check_freshness(freshness)
        super().__init__(spec, freshness % P01_COUNTER_MODULUS)
        self.layout = layout
        self._key = key
        self._plain = Sender(layout.plain, freshness % P01_COUNTER_MODULUS)
        self._freshness = freshness

    @property
    def counter(self) -> int:
        """Alive counter the next frame will carry."""
        return self._plain.counter

    @property
    def freshness(self) -> int:
        """Full freshness value the next frame will carry."""
        return self._freshness

    def encode(self, signals: Mapping[str, SignalValue]) -> tuple[int, bytes]:
        """Encode and authenticate one frame; advance counter and freshness.

        Takes the same signals as the plain message (the MAC is not the caller's).

        Raises
        ------
        ProtocolError
            As :meth:`Sender.encode`, or if ``signals`` sets the Authenticator.
        """
        spec, layout = self.spec, self.layout
        if AUTHENTICATOR_SIGNAL in signals:
            raise ProtocolError(
                f"cannot encode {spec.name}: {AUTHENTICATOR_SIGNAL} set by the SecOC layer, "
                "not the caller"
            )
        _, plain = self._plain.encode(signals)
        frame = bytearray(spec.dlc)
        frame[: len(plain)] = plain
        frame[layout.mac_offset :] = self._key.authenticator(
            spec.data_id, frame[1 : layout.mac_offset], self._freshness, layout.mac_bytes
        )
        _protect(frame, spec)
        self._freshness += 1
        self._counter = self._plain.counter
        return spec.arbitration_id, bytes(frame)


class SetSender:
    """Encodes the authenticator frame of one sensor set, after the set's frames.

    Its MAC covers ``data ID ‖ every frame of the set, whole, in the layout's
    order ‖ its own Counter and Cycle bytes ‖ full freshness value``; the alive
    counter is ``freshness mod 15``, as for a secured command.

    Parameters
    ----------
    spec : MessageSpec
        The set authenticator.
    layout : SetLayout
        The messages it covers and where its MAC is.
    key : CommandKey
        The key.
    freshness : int
        Full freshness value of the first frame.
    """

    def __init__(
        self, spec: MessageSpec, layout: SetLayout, key: CommandKey, *, freshness: int = 0
    ) -> None:
        _check_freshness(freshness)
        self.spec = spec
        self.layout = layout
        self._key = key
        self._freshness = freshness

    @property
    def counter(self) -> int:
        """Alive counter the next frame will carry."""
        return self._freshness % P01_COUNTER_MODULUS

    @property
    def freshness(self) -> int:
        """Full freshness value the next frame will carry."""
        return self._freshness

    def encode(self, cycle: int, frames: Mapping[str, bytes]) -> tuple[int, bytes]:
        """The authenticator of the set of ``cycle`` whose frames (as sent) are ``frames``.

        Raises
        ------
        ProtocolError
            A covered message missing from ``frames`` or of the wrong length, or a
            cycle outside 0..255.
        """
        spec, layout = self.spec, self.layout
        bad = [m.name for m in layout.covers if len(frames.get(m.name, b"")) != m.dlc]
        if bad or not 0 <= cycle <= 255:
            raise ProtocolError(
                f"cannot encode {spec.name} of cycle {cycle}: "
                + (f"no {'/'.join(bad)} frame of its length" if bad else "cycle outside 0..255")
            )
        values = {CYCLE_SIGNAL: cycle, AUTHENTICATOR_SIGNAL: 0}
        packed = None if spec.codec is None else spec.codec.encode(values, self.counter)
        if packed is None:  # the reference path (no compiled codec of this layout)
            values.update({CRC_SIGNAL: 0, COUNTER_SIGNAL: self.counter})
            packed = spec.db_message.encode(values, strict=True)
        frame = bytearray(packed)
        authentic = b"".join(frames[m.name] for m in layout.covers) + frame[1 : layout.mac_offset]
        frame[layout.mac_offset :] = self._key.authenticator(
            spec.data_id, authentic, self._freshness, layout.mac_bytes
        )
        _protect(frame, spec)
        self._freshness += 1
        return spec.arbitration_id, bytes(frame)


class SecuredReceiver(Receiver):
    """Checks frames of one secured message: E2E, then MAC and freshness, then the counter.

    On top of :class:`~can_bridge.protocol.Receiver`'s checks, a frame is accepted
    only if its MAC verifies for a freshness value ``F`` with ``L < F <= L +
    freshness_window`` and ``F mod 15`` equal to its counter, ``L`` being the
    last accepted value, or, with sessions kept (``on_new_session`` given), for
    the first :data:`P01_COUNTER_MODULUS` frames of one of the next
    :data:`SESSION_LOOKAHEAD` sessions (the sender restarted). Before the first
    frame ``L`` is the last value of session ``session`` (-1 without sessions):
    only newer sessions are accepted. Otherwise the frame is
    :attr:`RxStatus.AUTH_FAILED` (an exact copy of the last accepted frame is
    ``REPEATED``, as in plain E2E), and it changes no state, so it cannot push
    the genuine sender's next frame out. A frame of the plain message's length
    is ``AUTH_FAILED`` too: this receiver accepts authenticated commands only.

    :meth:`reset` clears statistics and the counter reference, never the
    freshness: freshness must not go back within a session.

    Parameters
    ----------
    spec : MessageSpec
        The secured message.
    layout : AuthLayout
        Its plain message and MAC position.
    key : CommandKey
        The command key.
    freshness_window : int
        Acceptance window, frames.
    max_delta_counter_init : int
        Profile 1's ``MaxDeltaCounterInit``, as for the plain receiver.
    session : int
        The newest session a frame was accepted of (-1: sessions are not kept).
    on_new_session : callable, optional
        Called with a newer session before its first frame is accepted (it stores
        it); ``None``: the receiver stays in session 0.
    """

    def __init__(
        self,
        spec: MessageSpec,
        layout: AuthLayout | SetLayout,
        key: CommandKey,
        *,
        freshness_window: int,
        max_delta_counter_init: int = 1,
        session: int = -1,
        on_new_session: Callable[[int], None] | None = None,
    ) -> None:
        super().__init__(spec, max_delta_counter_init=max_delta_counter_init)
        self.layout = layout
        self.freshness_window = freshness_window
        self._key = key
        self._session = session
        self._on_new_session = on_new_session
        self._freshness = ((session + 1) << SESSION_SHIFT) - 1
        self._accepted_any = False
        self._last_frame = b""

    @property
    def freshness(self) -> int | None:
        """Full freshness value of the last accepted frame (``None`` before the first)."""
        return self._freshness if self._accepted_any else None

    @property
    def session(self) -> int:
        """The newest session accepted (or given at the start; -1 without sessions)."""
        return self._session

    def _check(self, arbitration_id: int, data: bytes | bytearray | memoryview) -> RxResult:
        result = super()._check(arbitration_id, data)
        layout = self.layout
        if (
            result.status is RxStatus.SHORT_DLC
            and isinstance(layout, AuthLayout)
            and len(data) == layout.plain.dlc
        ):
            return RxResult(
                RxStatus.AUTH_FAILED,
                self.spec.name,
                detail=f"{len(data)}-byte {self.spec.name}: not authenticated "
                f"(the authenticated command profile sends {self.spec.dlc} bytes)",
            )
        return result

    def _authentic(self, data: bytes, signals: Mapping[str, SignalValue]) -> bytes | str:
        """What the MAC covers besides data ID and freshness (or why there is nothing)."""
        return data[1 : self.layout.mac_offset]

    def _candidates(self, counter: int) -> Iterator[int]:
        last, window = self._freshness, self.freshness_window
        candidate = last + ((counter - last) % P01_COUNTER_MODULUS or P01_COUNTER_MODULUS)
        while candidate <= last + window:
            yield candidate
            candidate += P01_COUNTER_MODULUS
        if self._on_new_session is None:
            return
        current = (last + 1) >> SESSION_SHIFT  # the session the window starts in
        for session in range(current + 1, current + 1 + SESSION_LOOKAHEAD):
            first = session << SESSION_SHIFT
            yield first + (counter - first) % P01_COUNTER_MODULUS

    def _authenticate(self, data: bytes, signals: Mapping[str, SignalValue]) -> RxResult | None:
        spec, layout = self.spec, self.layout
        counter = int(signals[COUNTER_SIGNAL])
        if data == self._last_frame:
            return RxResult(
                RxStatus.REPEATED, spec.name, counter=counter, detail="the last frame again"
            )
        authentic = self._authentic(data, signals)
        if isinstance(authentic, str):
            return RxResult(RxStatus.AUTH_FAILED, spec.name, counter=counter, detail=authentic)
        tag = data[layout.mac_offset :]
        for candidate in self._candidates(counter):
            mac = self._key.authenticator(spec.data_id, authentic, candidate, layout.mac_bytes)
            if hmac.compare_digest(mac, tag):
                session = candidate >> SESSION_SHIFT
                if session > self._session and self._on_new_session is not None:
                    self._on_new_session(session)  # stored before the frame is accepted
                self._session = max(self._session, session)
                self._freshness = candidate
                self._accepted_any = True
                self._last_frame = data
                return None
        first, last = self._freshness + 1, self._freshness + self.freshness_window
        sessions = (
            f" or the first frames of the next {SESSION_LOOKAHEAD} sessions"
            if self._on_new_session is not None
            else ""
        )
        return RxResult(
            RxStatus.AUTH_FAILED,
            spec.name,
            counter=counter,
            detail=f"MAC verifies for no freshness value in {first}..{last}{sessions}"
            f" (forged, replayed, or from a node without the key)",
        )


class SetFrames:
    """The frames of the covered messages accepted lately, by cycle (a set receiver's input).

    Keeps the newest accepted frame of each message for the last :data:`SET_CYCLES_KEPT`
    cycles.
    """

    def __init__(self) -> None:
        self._by_cycle: dict[int, dict[str, bytes]] = {}

    def put(self, message: str, cycle: int, data: bytes) -> None:
        """Record an accepted frame of ``message`` carrying ``Cycle = cycle``."""
        frames = self._by_cycle.pop(cycle, None) or {}
        frames[message] = data
        self._by_cycle[cycle] = frames  # newest cycle last
        while len(self._by_cycle) > SET_CYCLES_KEPT:
            del self._by_cycle[next(iter(self._by_cycle))]

    def get(self, cycle: int) -> Mapping[str, bytes]:
        """The frames recorded for ``cycle`` (message -> data)."""
        return self._by_cycle.get(cycle, {})


class CoveredReceiver(Receiver):
    """A plain receiver whose accepted frames go to a set's :class:`SetFrames`.

    Parameters
    ----------
    spec : MessageSpec
        A message covered by a set authenticator.
    frames : SetFrames
        Where its accepted frames go.
    max_delta_counter_init : int
        As for :class:`~can_bridge.protocol.Receiver`.
    """

    def __init__(
        self, spec: MessageSpec, frames: SetFrames, *, max_delta_counter_init: int = 1
    ) -> None:
        super().__init__(spec, max_delta_counter_init=max_delta_counter_init)
        self.frames = frames

    def check(self, arbitration_id: int, data: bytes | bytearray | memoryview) -> RxResult:
        """As :meth:`Receiver.check`; an accepted frame is also recorded for its set."""
        result = super().check(arbitration_id, data)
        if result.ok:
            self.frames.put(self.spec.name, int(result.signals[CYCLE_SIGNAL]), bytes(data))
        return result


class SetReceiver(SecuredReceiver):
    """Checks a set authenticator against the set's frames accepted before it.

    As :class:`SecuredReceiver`, the MAC input being the covered messages'
    frames of the authenticator's ``Cycle`` (from ``frames``) and its own
    Counter and Cycle bytes. A set with a frame missing, or with a frame other
    than the one signed (forged, replayed, corrupted), fails as
    :attr:`RxStatus.AUTH_FAILED`.

    Parameters
    ----------
    spec, layout, key
        The set authenticator, the messages it covers, the key.
    frames : SetFrames
        The covered frames accepted (filled by :class:`CoveredReceiver`).
    **kwargs
        As for :class:`SecuredReceiver`.
    """

    def __init__(
        self,
        spec: MessageSpec,
        layout: SetLayout,
        key: CommandKey,
        frames: SetFrames,
        **kwargs: Any,
    ) -> None:
        super().__init__(spec, layout, key, **kwargs)
        self.frames = frames

    def _authentic(self, data: bytes, signals: Mapping[str, SignalValue]) -> bytes | str:
        layout = self.layout
        assert isinstance(layout, SetLayout)
        cycle = int(signals[CYCLE_SIGNAL])
        got = self.frames.get(cycle)
        try:
            return b"".join([got[n] for n in layout.names]) + data[1 : layout.mac_offset]
        except KeyError:
            missing = [n for n in layout.names if n not in got]
            return f"set of cycle {cycle} incomplete: no {', '.join(missing)} accepted"
