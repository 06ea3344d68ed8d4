"""Run a plant FMU from Python: the FMU wrapper the bridge, the tests and the
benchmarks share.

FMPy loads the FMU and its binary; the per-step calls (``set_inputs``,
``step``, ``outputs``) go straight to the binary's ``fmi2SetReal``,
``fmi2DoStep`` and ``fmi2GetReal`` through ctypes with value-reference and
value arrays allocated once, because FMPy's convenience methods build new
ctypes arrays on every call. Every FMI status is checked; a failure raises
:class:`hilcan.errors.FmuError` with the function, the status and the reason
the FMU logged.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import operator
import shutil
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from fmpy import calloc, extract, free, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2Boolean,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
    fmi2False,
    fmi2Real,
    fmi2True,
    fmi2ValueReference,
)
from fmpy.model_description import ModelDescription, ValidationError
from lxml import etree

from hilcan.errors import ConfigError, FmuError

log = logging.getLogger(__name__)

_WARNING = 1  # fmi2Warning: anything above it is a failure
_STATUS = {0: "OK", 1: "Warning", 2: "Discard", 3: "Error", 4: "Fatal", 5: "Pending"}


#: The per-step FMI calls keep the GIL (``ctypes.PYFUNCTYPE``): they take microseconds, and a
#: plain ctypes call releases the GIL around each, which hands the loop's thread over to any
#: other thread waiting for it (a trace's writer thread) several times a cycle.
#: ``fmi2DoStep(c, t, h, noSetFMUStatePriorCommunicationPoint)``, its arguments converted:
_DO_STEP = ctypes.PYFUNCTYPE(
    ctypes.c_int, ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int
)
#: ``fmi2SetReal``/``fmi2GetReal``/``fmi2GetBoolean(c, vr[], nvr, value[])``: called with
#: ctypes objects made once (the instance, the arrays, their lengths), so unconverted.
_ARRAY_CALL = ctypes.PYFUNCTYPE(ctypes.c_int)


def _holding_gil(function: Any, prototype: Any) -> Any:
    """``function`` (a symbol of a loaded library) as ``prototype``, which keeps the GIL."""
    return prototype(ctypes.cast(function, ctypes.c_void_p).value)


def read_description(fmu: str | Path) -> ModelDescription:
    """The model description of an FMI 2.0 Co-Simulation FMU, validated by FMPy.

    Raises
    ------
    FmuError
        (``function="load"``) naming the file: missing, not a zip archive, no
        or broken ``modelDescription.xml`` (with its line), not FMI 2.0 CS.
    """
    path = Path(fmu)
    if not path.is_file():
        raise FmuError(f"{path}: FMU file not found", function="load")
    try:
        md = read_model_description(str(path))
    except zipfile.BadZipFile as exc:
        raise FmuError(f"{path}: not an FMU (not a zip archive: {exc})", function="load") from exc
    except KeyError as exc:  # zipfile: no such member
        raise FmuError(f"{path}: not an FMU (no modelDescription.xml)", function="load") from exc
    except etree.XMLSyntaxError as exc:
        raise FmuError(
            f"{path}: modelDescription.xml:{exc.lineno}: XML syntax error: {exc.msg}",
            function="load",
        ) from exc
    except ValidationError as exc:  # schema problems, each "ERROR (line N, column M): ..."
        raise FmuError(
            f"{path}: modelDescription.xml is invalid: {'; '.join(exc.problems)}", function="load"
        ) from exc
    except Exception as exc:  # FMPy raises plain exceptions (e.g. an unsupported FMI version)
        raise FmuError(f"{path}: not a readable FMU: {exc}", function="load") from exc
    if md.fmiVersion != "2.0" or md.coSimulation is None:
        raise FmuError(
            f"{path}: not an FMI 2.0 Co-Simulation FMU (FMI {md.fmiVersion}, "
            f"{'no ' if md.coSimulation is None else ''}CoSimulation element)",
            function="load",
        )
    return md


@dataclass(frozen=True)
class FmuVariable:
    """One scalar variable of an FMU's model description, with numbers as numbers.

    Attributes
    ----------
    name, causality, type, unit : str
        As the model description says (``type``: Real, Integer, Boolean, String...).
    start : float, int, bool or None
        Its start value, if declared.
    min, max : float or None
        Its declared range, if any.
    """

    name: str
    causality: str
    type: str
    unit: str = ""
    start: float | int | bool | None = None
    min: float | None = None
    max: float | None = None


def fmu_variables(fmu: str | Path) -> list[FmuVariable]:
    """The scalar variables of any FMI 2.0 Co-Simulation FMU (see :func:`read_description`)."""

    def number(value: object) -> float | None:
        try:
            return None if value is None else float(value)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            return None

    out = []
    for v in read_description(fmu).modelVariables:
        start: float | int | bool | None = None
        if v.start is not None:
            if v.type == "Boolean":
                start = str(v.start).lower() in ("true", "1")
            elif v.type in ("Integer", "Enumeration"):
                start = int(float(v.start))
            elif v.type == "Real":
                start = float(v.start)
        out.append(
            FmuVariable(
                v.name, v.causality, v.type, v.unit or "", start, number(v.min), number(v.max)
            )
        )
    return out


class PlantInstance:
    """One instance of a Co-Simulation FMU driven at a fixed step.

    Parameters
    ----------
    fmu:
        Path of the ``.fmu`` file.
    step_s:
        Communication step; time is ``t = start_time_s + k * step_s`` for the
        integer tick ``k``, never an accumulated sum.
    inputs, outputs:
        Variable names in the order ``set_inputs`` takes and ``outputs``
        returns them. ``outputs`` may name Real and Boolean variables.
    parameters:
        Start values to set before initialization, by variable name.
    instance_name:
        Name passed to ``fmi2Instantiate`` (appears in FMU log messages).
    """

    def __init__(
        self,
        fmu: str | Path,
        step_s: float,
        inputs: Sequence[str],
        outputs: Sequence[str],
        parameters: Mapping[str, float | int | bool] | None = None,
        instance_name: str = "plant",
        start_time_s: float = 0.0,
        unzip_dir: str | Path | None = None,
    ) -> None:
        self.fmu = Path(fmu)
        if not step_s > 0.0:
            raise ConfigError(f"step_s = {step_s} must be positive")
        self.model_description = read_description(self.fmu)
        self.guid: str = self.model_description.guid
        self.step_s = float(step_s)
        self.start_time_s = float(start_time_s)
        self.tick = 0
        self.messages: list[str] = []
        self._failed = False  # a call failed: the FMU refuses fmi2Terminate (only free)
        self._vars = {v.name: v for v in self.model_description.modelVariables}
        self._check_names([*inputs, *outputs, *(parameters or {})])
        self.input_names = list(inputs)
        self.output_names = list(outputs)
        self._owns_unzip = unzip_dir is None
        self._unzip_dir = str(unzip_dir) if unzip_dir else extract(str(self.fmu))
        cs = self.model_description.coSimulation
        try:
            self._slave = FMU2Slave(
                guid=self.guid,
                unzipDirectory=self._unzip_dir,
                modelIdentifier=cs.modelIdentifier,
                instanceName=instance_name,
            )
        except Exception as exc:  # FMPy: Exception("Cannot find shared library ...")
            if self._owns_unzip:
                shutil.rmtree(self._unzip_dir, ignore_errors=True)
            reason = str(exc).replace(f"{self._unzip_dir}/", "")  # a path inside the archive
            raise FmuError(f"{self.fmu}: cannot load its binary: {reason}", "load") from exc
        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = fmi2CallbackLoggerTYPE(self._on_log)
        self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        # No fmpy.fmi2.addLoggerProxy here: that proxy keeps one process-wide
        # logger, which a later instance would overwrite while an earlier one
        # still calls it. hilcan FMUs pass preformatted text, '%' doubled.
        self._alive = False
        self._call(self._slave.instantiate, "fmi2Instantiate", callbacks=self._callbacks)
        self._alive = True
        try:
            self._initialize(parameters)
        except Exception:
            self.close()
            raise
        self._prepare_fast_path()

    def _check_names(self, names: Sequence[str]) -> None:
        problems = [f"{self.fmu}: no variable named {n!r}" for n in names if n not in self._vars]
        if problems:
            raise ConfigError(f"{self.fmu}: unknown variables", problems)

    def _initialize(self, parameters: Mapping[str, float | int | bool] | None) -> None:
        """Set-up, parameters and initialization, from the instantiated state."""
        self._call(self._slave.setupExperiment, "fmi2SetupExperiment", startTime=self.start_time_s)
        self._call(self._slave.enterInitializationMode, "fmi2EnterInitializationMode")
        for name, value in (parameters or {}).items():
            self.set(name, value)
        self._call(self._slave.exitInitializationMode, "fmi2ExitInitializationMode")

    def reset(
        self,
        step_s: float,
        parameters: Mapping[str, float | int | bool] | None = None,
        start_time_s: float = 0.0,
    ) -> None:
        """Run again from the start on the same instance, with new parameters.

        ``fmi2Reset`` puts the FMU in the state ``fmi2Instantiate`` left it in (every
        variable at its start value), then set-up, the parameters and initialization
        run as in the constructor: the instance behaves as a new one made with the same
        inputs and outputs, without extracting, loading and instantiating the FMU again.

        Parameters
        ----------
        step_s : float
            Communication step of the new run, s.
        parameters : mapping, optional
            Start values to set before initialization, by variable name.
        start_time_s : float
            Start time of the new run, s.

        Raises
        ------
        FmuError
            The instance is closed, or failed earlier (a failed instance is only freed:
            make a new PlantInstance), or a call of the reset or initialization failed.
        ConfigError
            A non-positive step, or a parameter the FMU does not have.
        """
        if not self._alive or self._failed:
            state = "is closed" if not self._alive else "failed earlier"
            raise FmuError(
                f"{self.fmu.name}: cannot reset an instance that {state}: make a new one",
                function="fmi2Reset",
            )
        if not step_s > 0.0:
            raise ConfigError(f"step_s = {step_s} must be positive")
        self._check_names(list(parameters or {}))
        self._call(self._slave.reset, "fmi2Reset")
        self.step_s = float(step_s)
        self.start_time_s = float(start_time_s)
        self.tick = 0
        self.messages.clear()
        self._initialize(parameters)

    # ---- logging and status checks -------------------------------------

    def _on_log(
        self, env: object, instance: bytes, status: int, category: bytes, msg: bytes
    ) -> None:
        text = msg.decode("utf-8", "replace").replace("%%", "%") if msg else ""
        self.messages.append(text)
        # an error's reason is the text of the FmuError raised right after: log it below
        # WARNING so that a command line shows it once, as that error
        level = logging.INFO if status > _WARNING else logging.WARNING if status else logging.DEBUG
        log.log(
            level, "%s [%s] %s", instance.decode() if instance else "", _STATUS.get(status), text
        )

    def _fail(self, function: str, status: int) -> FmuError:
        self._failed = True
        reason = self.messages[-1] if self.messages else "no reason logged"
        return FmuError(
            f"{self.fmu.name}: {function} returned {_STATUS.get(status, status)}: {reason}",
            function=function,
            status=status,
        )

    def _call(self, method, function: str, *args, **kwargs):
        try:
            return method(*args, **kwargs)
        except FMICallException as exc:
            raise self._fail(exc.function, exc.status) from None
        except Exception as exc:  # fmpy raises Exception("Failed to instantiate model")
            if function == "fmi2Instantiate":
                raise self._fail(function, 3) from exc
            raise

    # ---- variable access by name ----------------------------------------

    def set(self, name: str, value: float | int | bool) -> None:
        """Set one variable by name (parameters before initialization ends)."""
        v = self._vars[name]
        if v.type == "Real":
            self._call(self._slave.setReal, "fmi2SetReal", [v.valueReference], [float(value)])
        elif v.type == "Integer":
            self._call(self._slave.setInteger, "fmi2SetInteger", [v.valueReference], [int(value)])
        elif v.type == "Boolean":
            self._call(self._slave.setBoolean, "fmi2SetBoolean", [v.valueReference], [bool(value)])
        else:
            raise ConfigError(f"{self.fmu}: {name} has unsupported type {v.type}")

    def get(self, name: str) -> float:
        """Read one variable by name (Boolean as 0.0/1.0)."""
        v = self._vars[name]
        getter = {
            "Real": self._slave.getReal,
            "Integer": self._slave.getInteger,
            "Boolean": self._slave.getBoolean,
        }[v.type]
        return float(self._call(getter, f"fmi2Get{v.type}", [v.valueReference])[0])

    # ---- the per-step fast path -----------------------------------------

    def _prepare_fast_path(self) -> None:
        lib = self._slave.dll
        self._comp = self._slave.component
        self._c_comp = ctypes.c_void_p(self._comp)
        self._set_real = _holding_gil(lib.fmi2SetReal, _ARRAY_CALL)
        self._do_step = _holding_gil(lib.fmi2DoStep, _DO_STEP)
        self._get_real = _holding_gil(lib.fmi2GetReal, _ARRAY_CALL)
        self._get_bool = _holding_gil(lib.fmi2GetBoolean, _ARRAY_CALL)
        for name in self.input_names:
            if self._vars[name].type != "Real":
                raise ConfigError(f"{self.fmu}: input {name} must be Real")
        n_in = len(self.input_names)
        self._in_vr = (fmi2ValueReference * n_in)(
            *[self._vars[n].valueReference for n in self.input_names]
        )
        self._in_val = (fmi2Real * n_in)()
        self._n_in = ctypes.c_size_t(n_in)
        real_out = [n for n in self.output_names if self._vars[n].type == "Real"]
        bool_out = [n for n in self.output_names if self._vars[n].type == "Boolean"]
        other = set(self.output_names) - set(real_out) - set(bool_out)
        if other:
            raise ConfigError(f"{self.fmu}: outputs {sorted(other)} must be Real or Boolean")
        self._real_pos = [self.output_names.index(n) for n in real_out]
        self._bool_pos = [self.output_names.index(n) for n in bool_out]
        self._out_vr = (fmi2ValueReference * len(real_out))(
            *[self._vars[n].valueReference for n in real_out]
        )
        self._out_val = (fmi2Real * len(real_out))()
        self._n_real = ctypes.c_size_t(len(real_out))
        self._bool_vr = (fmi2ValueReference * len(bool_out))(
            *[self._vars[n].valueReference for n in bool_out]
        )
        self._bool_val = (fmi2Boolean * len(bool_out))()
        self._n_bool = ctypes.c_size_t(len(bool_out))
        # outputs() reads the reals, then the Booleans, and puts them in outputs order
        order = [0] * len(self.output_names)
        for k, pos in enumerate(self._real_pos + self._bool_pos):
            order[pos] = k
        self._gather = operator.itemgetter(*order) if order != list(range(len(order))) else None

    @property
    def time_s(self) -> float:
        """Current time, ``start_time_s + tick * step_s``."""
        return self.start_time_s + self.tick * self.step_s

    def set_inputs(self, values: Sequence[float]) -> None:
        """Set every input (in ``inputs`` order). Non-finite values are the
        FMU's to refuse: it returns fmi2Error and this raises FmuError."""
        buf = self._in_val
        for n, value in enumerate(values):
            buf[n] = value
        status = self._set_real(self._c_comp, self._in_vr, self._n_in, buf)
        if status > _WARNING:
            raise self._fail("fmi2SetReal", status)

    def step(self) -> None:
        """Advance one communication step from ``t_k`` to ``t_{k+1}``."""
        status = self._do_step(self._comp, self.time_s, self.step_s, fmi2True)
        if status > _WARNING:
            raise self._fail("fmi2DoStep", status)
        self.tick += 1

    def step_with_changes(self, changes: Sequence[tuple[float, Sequence[float]]]) -> None:
        """Advance one communication step from ``t_k`` to ``t_{k+1}``, setting the inputs
        at instants inside it (a command arriving mid-step).

        Parameters
        ----------
        changes : sequence of (float, sequence of float)
            ``(offset_s, inputs)`` in time order, ``0 <= offset_s < step_s``: the inputs
            (in ``inputs`` order) take effect ``offset_s`` after ``t_k``. Steps of the FMU
            end at each offset (``fmi2DoStep`` with a shorter step; hilcan FMUs declare
            ``canHandleVariableCommunicationStepSize``); the step ends at ``t_{k+1}``
            exactly, its tick counted once.
        """
        t = 0.0
        for offset_s, values in changes:
            if offset_s > t + 1e-12:
                self._do_step_checked(self.time_s + t, offset_s - t)
                t = offset_s
            self.set_inputs(values)
        if self.step_s - t > 1e-12:
            self._do_step_checked(self.time_s + t, self.step_s - t)
        self.tick += 1

    def _do_step_checked(self, t_s: float, h_s: float) -> None:
        status = self._do_step(self._comp, t_s, h_s, fmi2True)
        if status > _WARNING:
            raise self._fail("fmi2DoStep", status)

    def outputs(self) -> list[float]:
        """Every output (in ``outputs`` order) as floats; Booleans as 0.0/1.0."""
        status = self._get_real(self._c_comp, self._out_vr, self._n_real, self._out_val)
        if status > _WARNING:
            raise self._fail("fmi2GetReal", status)
        values = self._out_val[:]
        if self._bool_pos:
            status = self._get_bool(self._c_comp, self._bool_vr, self._n_bool, self._bool_val)
            if status > _WARNING:
                raise self._fail("fmi2GetBoolean", status)
            for b in self._bool_val:
                values.append(0.0 if b == fmi2False else 1.0)
        return values if self._gather is None else list(self._gather(values))

    # ---- life cycle -------------------------------------------------------

    def close(self) -> None:
        """Terminate and free the instance (the library is unloaded: make a
        new PlantInstance to run again)."""
        if not self._alive:
            return
        self._alive = False
        # terminating a failed instance is refused (and logged as one more error); freeing works
        if not self._failed:
            with contextlib.suppress(FMICallException):
                self._slave.terminate()
        self._slave.freeInstance()
        if self._owns_unzip:
            shutil.rmtree(self._unzip_dir, ignore_errors=True)

    @property
    def alive(self) -> bool:
        return self._alive

    @property
    def failed(self) -> bool:
        """A call failed: the instance can only be closed (not reset)."""
        return self._failed

    def __enter__(self) -> PlantInstance:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
