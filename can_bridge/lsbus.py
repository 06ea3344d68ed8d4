"""Host an FMI-LS-BUS CAN network FMU on a python-can bus (``hilcan bridge --ls-bus-fmu``).

The FMU (an FMI 3.0 Co-Simulation FMU with one CAN bus terminal, such as the one
:mod:`can_bridge.lsbus_fmu` exports) holds the machine's ECUs itself; this node is the
importer and the bus simulation between its terminal and a real python-can bus:

- each CAN Transmit operation the FMU puts in ``Tx_Data`` goes on the bus as a frame, and
  is answered by a Confirm operation (the FMU's ``BusNotifications`` is set);
- each frame read from the bus goes into ``Rx_Data`` as a CAN Transmit operation.

Lockstep only (t_k = k * dt): in Event Mode at t_k the FMU's frames go out, the node waits
(as :class:`can_bridge.node.Bridge` does) for the command that answers cycle k and hands
over every frame read meanwhile, then ``fmi3DoStep`` to t_{k+1}. On the ideal bus that is
one event per cycle, and the run is the one ``hilcan run`` makes with the Python ECUs: the
same frames, in the same order, at the same plant times. With the bus's timing (a
:class:`~can_bridge.timedbus.TimedBus`, the wire model in plant time) the received frames
are handed over at the command's arrival on the modelled wire: ``fmi3DoStep`` to it, an
event there, ``fmi3DoStep`` on to t_{k+1} (a variable communication step, which the network
FMU declares), as the bridge splits its step; the Confirms come with them.

The operations' layout is FMI-LS-BUS's (``fmi3LsBusCan.h``): little-endian, packed, an
8-byte header of op code and total length.
"""

from __future__ import annotations

import contextlib
import logging
import math
import struct
import time
import xml.etree.ElementTree as ET
import zipfile
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import can

from can_bridge.node import BridgeStats
from can_bridge.protocol import Protocol
from can_bridge.rt import tick_ns
from can_bridge.timedbus import TimedBus
from can_bridge.trace import TraceWriter
from hilcan.errors import ConfigError, FmuError

log = logging.getLogger(__name__)

#: The CAN terminal's MIME type, without its version parameter.
CAN_MIME = "application/org.fmi-standard.fmi-ls-bus.can"

# FMI-LS-BUS CAN operation codes (fmi3LsBusCan.h) and the header (fmi3LsBus.h)
OP_FORMAT_ERROR = 0x0001
OP_CAN_TRANSMIT = 0x0010
OP_CANFD_TRANSMIT = 0x0011
OP_CONFIRM = 0x0020
OP_ARBITRATION_LOST = 0x0030
OP_BUS_ERROR = 0x0031
OP_CONFIGURATION = 0x0040
_HEADER = struct.Struct("<II")
_TRANSMIT = struct.Struct("<IIIBBH")  # header, id, ide, rtr, dataLength
_WITH_ID = struct.Struct("<III")  # Confirm, Arbitration Lost: header, id
_BUS_ERROR = struct.Struct("<IIIBBB")  # header, id, errorCode, errorFlag, isSender


@dataclass(frozen=True)
class Operation:
    """One FMI-LS-BUS operation: its code and, where it has them, frame fields."""

    op_code: int
    arbitration_id: int = 0
    data: bytes = b""
    extended: bool = True
    remote: bool = False
    raw: bytes = b""


def can_transmit(arbitration_id: int, data: bytes, *, extended: bool = True) -> bytes:
    """A CAN Transmit operation carrying one classic data frame."""
    length = _TRANSMIT.size + len(data)
    return _TRANSMIT.pack(OP_CAN_TRANSMIT, length, arbitration_id, int(extended), 0, len(data)) + (
        bytes(data)
    )


def confirm(arbitration_id: int) -> bytes:
    """A Confirm operation: the frame with that identifier was sent."""
    return _WITH_ID.pack(OP_CONFIRM, _WITH_ID.size, arbitration_id)


def arbitration_lost(arbitration_id: int) -> bytes:
    """An Arbitration Lost operation: the frame was not sent (the FMU sends it again)."""
    return _WITH_ID.pack(OP_ARBITRATION_LOST, _WITH_ID.size, arbitration_id)


def bus_error(arbitration_id: int, error_code: int = 0x4, *, is_sender: bool = True) -> bytes:
    """A Bus Error operation (default a CRC error, in the FMU's own frame)."""
    return _BUS_ERROR.pack(
        OP_BUS_ERROR, _BUS_ERROR.size, arbitration_id, error_code, 0x1, int(is_sender)
    )


def operations(buffer: bytes) -> Iterator[Operation]:
    """The operations of a ``Tx_Data``/``Rx_Data`` value, in order.

    Raises
    ------
    FmuError
        On an operation whose length does not fit the buffer (a corrupt buffer).
    """
    pos = 0
    while pos < len(buffer):
        if len(buffer) - pos < _HEADER.size:
            raise FmuError(f"LS-BUS buffer: {len(buffer) - pos} bytes left, not a header")
        op_code, length = _HEADER.unpack_from(buffer, pos)
        if length < _HEADER.size or pos + length > len(buffer):
            raise FmuError(f"LS-BUS buffer: operation {op_code:#x} of length {length} at {pos}")
        raw = bytes(buffer[pos : pos + length])
        if op_code == OP_CAN_TRANSMIT and length >= _TRANSMIT.size:
            _, _, arb_id, ide, rtr, n = _TRANSMIT.unpack_from(raw)
            data = raw[_TRANSMIT.size : _TRANSMIT.size + n]
            yield Operation(op_code, arb_id, data, bool(ide), bool(rtr), raw)
        elif op_code in (OP_CONFIRM, OP_ARBITRATION_LOST) and length >= _WITH_ID.size:
            yield Operation(op_code, _WITH_ID.unpack_from(raw)[2], raw=raw)
        else:
            yield Operation(op_code, raw=raw)
        pos += length


def _log_message(_env: object, status: int, category: bytes, message: bytes) -> None:
    """The FMU's log messages into this module's logger (FMPy's default prints them)."""
    text = message.decode(errors="replace") if isinstance(message, bytes) else str(message)
    cat = category.decode(errors="replace") if isinstance(category, bytes) else str(category)
    log.log(logging.ERROR if status >= 3 else logging.INFO, "FMU [%s] %s", cat, text)


@dataclass(frozen=True)
class Terminal:
    """Value references of a network FMU's CAN bus terminal (from its model description)."""

    network: str
    tx_data: int
    tx_clock: int
    rx_data: int
    rx_clock: int
    bus_notifications: int | None


def find_terminal(fmu: Path) -> Terminal:
    """The CAN bus terminal of an FMI 3.0 network FMU: its ``Tx_Data``/``Rx_Data`` binaries
    (by MIME type and causality) and their clocks.

    Raises
    ------
    ConfigError
        Not an FMI 3.0 FMU, or not exactly one CAN terminal.
    """
    try:
        with zipfile.ZipFile(fmu) as z:
            root = ET.fromstring(z.read("modelDescription.xml"))
    except (OSError, KeyError, zipfile.BadZipFile, ET.ParseError) as exc:
        raise ConfigError(f"{fmu}: not a readable FMU ({exc})") from exc
    if root.get("fmiVersion", "").split(".")[0] != "3":
        raise ConfigError(f"{fmu}: an FMI-LS-BUS network FMU is FMI 3.0")
    variables = root.find("ModelVariables")
    found: dict[str, list[ET.Element]] = {"input": [], "output": []}
    for v in variables if variables is not None else []:
        if v.tag == "Binary" and (v.get("mimeType") or "").startswith(CAN_MIME):
            found.setdefault(v.get("causality", "local"), []).append(v)
    if len(found["input"]) != 1 or len(found["output"]) != 1:
        raise ConfigError(
            f"{fmu}: needs one CAN bus terminal (one input and one output Binary of MIME type "
            f"{CAN_MIME}); found {len(found['input'])} and {len(found['output'])}"
        )
    rx, tx = found["input"][0], found["output"][0]
    if not rx.get("clocks") or not tx.get("clocks"):
        raise ConfigError(f"{fmu}: Rx_Data and Tx_Data must be clocked")
    notify = None
    for v in variables if variables is not None else []:
        if v.get("name") == "BusNotifications" and v.tag == "Boolean":
            notify = int(v.get("valueReference", "0"))
    network = (tx.get("name") or "").rsplit(".", 1)[0]
    return Terminal(
        network,
        int(tx.get("valueReference", "0")),
        int((tx.get("clocks") or "").split()[0]),
        int(rx.get("valueReference", "0")),
        int((rx.get("clocks") or "").split()[0]),
        notify,
    )


class LsBusNode:
    """A network FMU's terminal on a python-can bus, in lockstep (see the module).

    Parameters
    ----------
    fmu : Path
        The FMI-LS-BUS CAN network FMU.
    bus : can.BusABC
        An open bus (not owned).
    protocol : Protocol
        The machine's protocol: the node reads a command's ``CycleEcho`` (no state, no
        E2E verdict: the FMU's valve ECU judges) to know when cycle k is answered.
    command, status : str
        The command message, and the valve status message (its State and FaultReason
        value tables name the FMU's ``valve_state`` and ``valve_fault_reason``).
    dt_s : float
        The cycle, s.
    parameters : Mapping[str, float]
        Start values to set before initialisation (plant and ECU parameters by name).
    trace : TraceWriter, optional
        Frames, plant ground truth (the FMU's Float64 and Boolean outputs) and valve events.
    lockstep_wait_s, lockstep_retry_s : float
        As :class:`can_bridge.node.Bridge`'s.
    node_name : str
        The node's name in the trace.
    timed : TimedBus, optional
        ``bus`` is (or wraps) this wire model: hand the frames over at their modelled arrival.
    """

    def __init__(
        self,
        fmu: Path,
        bus: can.BusABC,
        protocol: Protocol,
        command: str,
        status: str,
        *,
        dt_s: float,
        parameters: Mapping[str, float] | None = None,
        trace: TraceWriter | None = None,
        lockstep_wait_s: float = 1.0,
        lockstep_retry_s: float = 0.02,
        node_name: str = "bridge",
        timed: TimedBus | None = None,
    ) -> None:
        from fmpy import extract, read_model_description
        from fmpy.fmi1 import FMICallException
        from fmpy.fmi3 import FMU3Slave

        self._call_error = FMICallException

        self.fmu = Path(fmu)
        self.terminal = find_terminal(self.fmu)
        self.bus = bus
        self.protocol = protocol
        self.command = protocol.message(command)
        status_spec = protocol.message(status)
        self._states = status_spec.choices("State")
        self._reasons = status_spec.choices("FaultReason")
        self.dt_s = dt_s
        self.trace = trace
        self.node = node_name
        self.lockstep_wait_s = lockstep_wait_s
        self.lockstep_retry_s = lockstep_retry_s
        self.stats = BridgeStats()
        self.timed = timed
        self._carry: list[bytes] = []  # timed: frames that reach the FMU after t_{k+1}
        self.tick = 0
        self._missed_last = False
        self._stopped = False
        md = read_model_description(str(self.fmu))
        self.guid = md.guid
        self._vars = {v.name: v for v in md.modelVariables}
        outputs = [v for v in md.modelVariables if v.causality == "output"]
        self.output_names = [v.name for v in outputs if v.type in ("Float64", "Boolean")]
        self._float_out = [v.valueReference for v in outputs if v.type == "Float64"]
        self._bool_out = [v.valueReference for v in outputs if v.type == "Boolean"]
        self._order = [v.name for v in outputs if v.type == "Float64"] + [
            v.name for v in outputs if v.type == "Boolean"
        ]
        self._unzipped = extract(str(self.fmu))
        self._slave = FMU3Slave(
            guid=md.guid,
            unzipDirectory=self._unzipped,
            modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName=node_name,
        )
        try:
            self._slave.instantiate(eventModeUsed=True, logMessage=_log_message)
        except Exception as exc:  # FMPy raises a bare Exception when instantiation fails
            raise FmuError(f"{self.fmu.name}: fmi3InstantiateCoSimulation failed ({exc})") from exc
        self._free = True
        try:
            self._set_parameters(dict(parameters or {}))
            self._slave.enterInitializationMode(startTime=0.0)
            self._slave.exitInitializationMode()  # -> Event Mode: the sensor set of cycle 0
        except FMICallException as exc:
            self.close()
            raise self._fmu_error(exc) from exc
        except BaseException:
            self.close()
            raise

    def _fmu_error(self, exc: Exception) -> FmuError:
        function = str(getattr(exc, "function", ""))
        status = getattr(exc, "status", None)
        return FmuError(f"{self.fmu.name}: {function} failed (status {status})", function, status)

    def _set_parameters(self, parameters: dict[str, float]) -> None:
        if self.terminal.bus_notifications is not None:
            self._slave.setBoolean([self.terminal.bus_notifications], [True])
        for name, value in parameters.items():
            v = self._vars.get(name)
            if v is None:
                raise ConfigError(f"{self.fmu.name}: no variable {name!r}")
            setter = {
                "Float64": self._slave.setFloat64,
                "Int32": self._slave.setInt32,
                "Boolean": self._slave.setBoolean,
            }.get(v.type)
            if setter is None:
                raise ConfigError(f"{self.fmu.name}: {name} is a {v.type}, not settable here")
            cast = {"Float64": float, "Int32": int, "Boolean": bool}[v.type]
            setter([v.valueReference], [cast(value)])

    def get(self, name: str) -> float:
        """The value of one Float64, Int32 or Boolean variable."""
        v = self._vars[name]
        getter = {
            "Float64": self._slave.getFloat64,
            "Int32": self._slave.getInt32,
            "Boolean": self._slave.getBoolean,
        }[v.type]
        return float(getter([v.valueReference])[0])

    def outputs(self) -> dict[str, float]:
        """The FMU's Float64 and Boolean outputs, by name."""
        values = list(self._slave.getFloat64(self._float_out)) if self._float_out else []
        if self._bool_out:
            values += [float(b) for b in self._slave.getBoolean(self._bool_out)]
        return dict(zip(self._order, values, strict=True))

    def close(self) -> None:
        """Free the FMU instance (idempotent)."""
        if self._free:
            self._free = False
            try:  # an instance that failed, or never initialised, refuses to terminate
                with contextlib.suppress(self._call_error):
                    self._slave.terminate()
            finally:
                self._slave.freeInstance()

    def stop(self) -> None:
        """Ask the run to end after the current cycle."""
        self._stopped = True

    def now_ns(self) -> int:
        """Trace time of the current cycle."""
        return tick_ns(self.tick, self.dt_s)

    # ---- one cycle --------------------------------------------------------------------

    def _transmit(self, t_ns: int) -> list[bytes]:
        """Event Mode: the FMU's frames onto the bus; the Confirms to hand back."""
        answers: list[bytes] = []
        (ticked,) = self._slave.getClock([self.terminal.tx_clock])
        if not ticked:
            return answers
        (buffer,) = self._slave.getBinary([self.terminal.tx_data])
        for op in operations(buffer or b""):
            if op.op_code != OP_CAN_TRANSMIT:
                continue  # Configuration: this bus has the bitrate it has
            self.bus.send(
                can.Message(
                    arbitration_id=op.arbitration_id,
                    data=op.data,
                    is_extended_id=op.extended,
                    is_remote_frame=op.remote,
                )
            )
            if self.trace is not None:
                self.trace.frame(t_ns, op.arbitration_id, op.data, "tx", self.node)
            answers.append(confirm(op.arbitration_id))
        return answers

    def _wait_command(self, t_ns: int, received: list[bytes]) -> tuple[int, bytes] | None:
        """Frames from the bus until the command answering this cycle (each one handed to
        the FMU); that command, or None when the wait ran out."""
        cycle = self.tick % 256
        wait = self.lockstep_retry_s if self._missed_last else self.lockstep_wait_s
        end = time.monotonic() + wait
        while True:
            remaining = end - time.monotonic()
            msg = self.bus.recv(timeout=max(remaining, 0.0))
            if msg is None:
                if remaining <= 0.0:
                    self.stats.commands_late += 1
                    self._missed_last = True
                    if self.trace is not None:
                        detail = {"cycle": self.tick, "waited_s": wait}
                        self.trace.event(t_ns, "command_missing", detail)
                    return None
                continue
            if msg.is_error_frame:
                continue
            data = bytes(msg.data)
            received.append(
                can_transmit(msg.arbitration_id, data, extended=msg.is_extended_id)
                if not msg.is_remote_frame
                else _TRANSMIT.pack(OP_CAN_TRANSMIT, _TRANSMIT.size, msg.arbitration_id, 1, 1, 0)
            )
            if self.trace is not None:
                self.trace.frame(t_ns, msg.arbitration_id, data, "rx", self.node)
            if self.protocol.lookup(msg.arbitration_id).spec is not self.command:
                continue
            decoded = self.protocol.decode(msg.arbitration_id, data)
            if decoded.ok and int(decoded.signals["CycleEcho"]) == cycle:
                self._missed_last = False
                return msg.arbitration_id, data

    def _cycle(self) -> None:
        t_ns = tick_ns(self.tick, self.dt_s)
        rx = [*self._carry, *self._transmit(t_ns)]
        self._carry = []
        if self.trace is not None:
            self.trace.record(t_ns, "/plant/truth", self.outputs())
        accepted = self.get("commands_accepted") if "commands_accepted" in self._vars else 0.0
        state = self.get("valve_state") if "valve_state" in self._vars else math.nan
        got = self._wait_command(t_ns, rx)
        offset_s = 0.0  # when, after t_k, the frames read reach the FMU
        if self.timed is not None:
            offset_s = self._arrival_offset(got, t_ns)
            if offset_s >= self.dt_s:  # not by t_{k+1}: handed over at the next event
                self._carry, rx = rx, []
            elif offset_s > 0.0:
                self._leave_event()
                self._do_step(self.tick * self.dt_s, offset_s)
                self._slave.enterEventMode()
                rx += self._transmit(t_ns)  # a frame sent again (lost arbitration), if any
        if rx:
            self._slave.setClock([self.terminal.rx_clock], [True])
            self._slave.setBinary([self.terminal.rx_data], [b"".join(rx)])
        self._leave_event()
        if got is not None and self.trace is not None and self._accepted_since(accepted):
            decoded = self.protocol.decode(*got)  # the valve ECU took it: its signals
            signals = {k: float(getattr(v, "value", v)) for k, v in decoded.signals.items()}
            self.trace.signals(t_ns, self.command.name, signals)
        rest = self.dt_s - offset_s if 0.0 < offset_s < self.dt_s else self.dt_s
        self._do_step(self.tick * self.dt_s + (self.dt_s - rest), rest)
        self._slave.enterEventMode()
        self._account(state)

    def _leave_event(self) -> None:
        self._slave.updateDiscreteStates()
        self._slave.enterStepMode()

    def _do_step(self, t_s: float, h_s: float) -> None:
        self._slave.doStep(currentCommunicationPoint=t_s, communicationStepSize=h_s)

    def _arrival_offset(self, got: tuple[int, bytes] | None, t_ns: int) -> float:
        """Timed: the command's arrival after t_k on the modelled wire, s (0 without one;
        ``dt_s`` or more when it has not arrived by t_{k+1})."""
        assert self.timed is not None
        t1_ns = tick_ns(self.tick + 1, self.dt_s)
        self.timed.wire.play_until(t1_ns)  # every frame that starts before the next sample
        if got is None:
            return 0.0
        frame = self.timed.arrival(can.Message(arbitration_id=got[0], data=got[1]))
        if frame is None:
            return 0.0
        if not frame.done or frame.end_ns >= t1_ns:
            return self.dt_s
        self.stats.latency_s.append((frame.end_ns - t_ns) / 1e9)
        return max(frame.end_ns - t_ns, 0) / 1e9

    def _accepted_since(self, accepted: float) -> bool:
        """Whether the FMU's valve ECU accepted a command since it counted ``accepted``."""
        return "commands_accepted" in self._vars and self.get("commands_accepted") > accepted

    def _account(self, state_before: float) -> None:
        """The FMU's counts into the run's statistics; a valve state change as an event."""
        if "valve_state" not in self._vars:
            return
        state = int(self.get("valve_state"))
        fault = next((raw for raw, name in self._states.items() if name == "FAULT_DISABLED"), None)
        if state == fault:
            self.stats.time_in_safe_state_s += self.dt_s
        if not math.isnan(state_before) and state != int(state_before) and self.trace is not None:
            kind = "safe_state_entered" if state == fault else "valve_state"
            self.trace.event(
                tick_ns(self.tick, self.dt_s),
                kind,
                {
                    "state": self._states.get(state, str(state)),
                    "previous": self._states.get(int(state_before), str(state_before)),
                    "reason": self._reasons.get(int(self.get("valve_fault_reason")), "?"),
                    "t_s": self.tick * self.dt_s,
                },
            )

    def run(self, n_cycles: int, progress: Callable[[int, int], None] | None = None) -> BridgeStats:
        """Run ``n_cycles`` cycles (or until :meth:`stop`); returns the statistics."""
        t0 = time.monotonic()
        try:
            while self.tick < n_cycles and not self._stopped:
                try:
                    self._cycle()
                except self._call_error as exc:
                    raise self._fmu_error(exc) from exc
                self.tick += 1
                self.stats.cycles = self.tick
                if progress is not None:
                    progress(self.tick, n_cycles)
        finally:
            self.stats.wall_s = time.monotonic() - t0
        for name, attr in (
            ("commands_accepted", "commands_accepted"),
            ("commands_stale", "stale_commands"),
            ("safe_state_entries", "safe_state_entries"),
        ):
            if name in self._vars:
                setattr(self.stats, attr, int(self.get(name)))
        if "frames_dropped" in self._vars and self.get("frames_dropped") > 0:
            self.stats.drops["fmu_valve_ecu"] = int(self.get("frames_dropped"))
        return self.stats
