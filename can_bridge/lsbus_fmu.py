"""Export a shipped machine as an FMI 3.0 Co-Simulation FMU with one FMI-LS-BUS CAN bus
terminal: the plant and its ECUs (sensor broadcast, valve ECU with E2E, timeout and safe
state) behind ``Tx_Data`` / ``Rx_Data`` and their clocks (see ``docs/ls-bus.md``).

The FMU is compiled here, at export time, from what the FMI 2.0 plant FMU and the compiled
codec are made of: the plant's ``model.c`` (and shared components), cantools'
``generate_c_source`` output for the machine's DBC with the tables of
:mod:`can_bridge.protocol.cgen`, E2E Profile 1 from ``can_bridge/protocol/csrc/hc_e2e.c``,
and the FMI 3.0 / FMI-LS-BUS plumbing of ``plant_fmu/lsbus/``. The machine table
(``hc_lsbus_machine.h``) and the model description are generated from the plant's
``plant.toml``, the machine's ``mapping.toml`` and the DBC: nothing is listed twice.

>>> from can_bridge.lsbus_fmu import export_lsbus_fmu
>>> path = export_lsbus_fmu("stick_cylinder", Path("out"))  # doctest: +SKIP
"""

from __future__ import annotations

import hashlib
import shutil
import tempfile
import uuid
import xml.sax.saxutils as xml
import zipfile
from dataclasses import dataclass
from pathlib import Path

from can_bridge.mapping import Mapping, load_mapping
from can_bridge.protocol import Protocol, cgen, load_protocol
from can_bridge.protocol.frames import SENSORS_VALID
from hilcan import __version__
from hilcan.errors import BuildError, ConfigError
from plant_fmu import build as plant_build
from plant_fmu import fmu_path

#: The FMI 3.0 / FMI-LS-BUS sources of every network FMU.
LSBUS_DIR = plant_build.HERE / "lsbus"
#: MIME type of the CAN bus terminal's binaries (FMI-LS-BUS 1.0, CAN).
MIME_TYPE = 'application/org.fmi-standard.fmi-ls-bus.can; version="1.0.0"'
#: The FMI-LS-BUS version the manifest declares.
LS_BUS_VERSION = "1.0.0"

# Value references (FMI 3.0: one space for every type). The plant's variables are 1..N in
# plant.toml order; the ECUs' and the terminal's are fixed here, and the C reads them from
# the generated header.
VR_TIME = 0
ECU_PARAMETERS = (  # (name, vr, macro, description); the starts come from the scenario
    ("cycle_period_s", 901, "CYCLE_PERIOD", "Sensor broadcast period = the control cycle"),
    ("command_timeout_s", 902, "COMMAND_TIMEOUT", "Valve ECU timeout: neutral after it"),
    ("status_period_s", 903, "STATUS_PERIOD", "Valve status broadcast period"),
)
ECU_COUNTS = (  # Int32 outputs: (name, vr, macro, description)
    ("valve_state", 910, "VALVE_STATE", "Valve ECU state, raw value of the status State"),
    ("valve_fault_reason", 911, "FAULT_REASON", "Raw FaultReason of the status message"),
    ("commands_accepted", 912, "COMMANDS_ACCEPTED", "Valid commands answering the newest set"),
    ("commands_stale", 913, "COMMANDS_STALE", "Valid commands answering another sensor set"),
    ("commands_missing", 914, "COMMANDS_MISSING", "Cycles that ended with no command applied"),
    ("frames_dropped", 915, "FRAMES_DROPPED", "Frames rejected (E2E, source, range, ID)"),
    ("frames_confirmed", 916, "CONFIRMED", "Frames sent and confirmed"),
    ("arbitration_lost", 917, "ARBITRATION_LOST", "Arbitration Lost operations received"),
    ("bus_errors", 918, "BUS_ERRORS", "Bus Error operations received"),
    ("format_errors", 919, "FORMAT_ERRORS", "Rx_Data operations that could not be parsed"),
    ("tx_overflow", 920, "TX_OVERFLOW", "Frames lost because the send queue was full"),
    ("safe_state_entries", 921, "SAFE_STATE_ENTRIES", "Entries into FAULT_DISABLED"),
)
VR_RX_DATA, VR_RX_CLOCK, VR_TX_DATA, VR_TX_CLOCK, VR_BUS_NOTIFICATIONS = (
    1001,
    1002,
    1003,
    1004,
    1005,
)
#: The valve ECU's E2E receiver: Profile 1's MaxDeltaCounterInit (Receiver's default).
MAX_DELTA_COUNTER_INIT = 1

_FMI3_TYPE = {"Real": "Float64", "Integer": "Int32", "Boolean": "Boolean"}


@dataclass(frozen=True)
class Terminal:
    """Names of one exported FMU's bus terminal variables."""

    network: str

    def name(self, member: str) -> str:
        return f"{self.network}.{member}"


def _vr(index: int) -> int:
    """Value reference of the plant variable at ``index`` (0-based, plant.toml order)."""
    return index + 1


def machine_header(
    plant: plant_build.Plant,
    protocol: Protocol,
    mapping: Mapping,
    *,
    cycle_period_s: float,
    command_timeout_s: float,
    status_period_s: float,
) -> str:
    """The C machine table (``hc_lsbus_machine.h``) of ``plant`` with its mapping."""
    out = [
        f"/* Generated from {mapping.path.name} and {protocol.path.name} by"
        " can_bridge/lsbus_fmu.py: do not edit. */",
        "#ifndef HC_LSBUS_MACHINE_H",
        "#define HC_LSBUS_MACHINE_H",
        '#include "hc_lsbus.h"',
        '#include "hc_vars.h"',
        f"#define HC_LS_BITRATE {int(protocol.bitrate)}u",
        f"#define HC_LS_SENSORS_VALID {SENSORS_VALID}",
        f"#define HC_LS_MAX_DELTA_INIT {MAX_DELTA_COUNTER_INIT}",
        f"#define HC_LS_CYCLE_PERIOD_START {float(cycle_period_s).hex()}",
        f"#define HC_LS_COMMAND_TIMEOUT_START {float(command_timeout_s).hex()}",
        f"#define HC_LS_STATUS_PERIOD_START {float(status_period_s).hex()}",
    ]
    for _, vr, macro, _ in (*ECU_PARAMETERS, *ECU_COUNTS):
        out.append(f"#define HC_LS_VR_{macro} {vr}u")
    out += [
        f"#define HC_LS_VR_RX_DATA {VR_RX_DATA}u",
        f"#define HC_LS_VR_RX_CLOCK {VR_RX_CLOCK}u",
        f"#define HC_LS_VR_TX_DATA {VR_TX_DATA}u",
        f"#define HC_LS_VR_TX_CLOCK {VR_TX_CLOCK}u",
        f"#define HC_LS_VR_BUS_NOTIFICATIONS {VR_BUS_NOTIFICATIONS}u",
    ]
    # raw values of the DBC's value tables the ECUs send and compare
    status = protocol.message(mapping.status)
    command = protocol.message(mapping.command)
    states = {name: raw for raw, name in status.choices("State").items()}
    reasons = {name: raw for raw, name in status.choices("FaultReason").items()}
    modes = {name: raw for raw, name in command.choices("Mode").items()}
    for name in ("NOT_READY", "DEVICE_ACTIVE", "FAULT_DISABLED"):
        out.append(f"#define HC_LS_STATE_{name} {states[name]}")
    for name in ("NONE", "TIMEOUT", "E2E_CRC", "E2E_COUNTER", "SOURCE_ADDRESS", "INVALID_VALUE"):
        out.append(f"#define HC_LS_REASON_{name} {reasons[name]}")
    out.append(f"#define HC_LS_MODE_ACTIVE {modes.get('ACTIVE', -1)}")
    widest = max([len(s.signals) for s in mapping.sensors] + [1])
    out.append(f"#define HC_LS_MAX_BINDINGS {widest}")
    out.append(f"#define HC_LS_NSENSOR {len(mapping.sensors)}")
    real = {v.name: v.vr for v in plant.variables if v.type == "Real"}
    for n, sensor in enumerate(mapping.sensors):
        rows = ", ".join(f'{{"{sig}", VR_{var}}}' for sig, var in sensor.signals)
        out.append(f"static const hc_ls_binding hc_ls_sensor_{n}[] = {{{rows}}};")
    rows = ", ".join(
        f'{{"{s.message}", hc_ls_sensor_{n}, {len(s.signals)}u}}'
        for n, s in enumerate(mapping.sensors)
    )
    out.append(f"static const hc_ls_sensor hc_ls_sensors[HC_LS_NSENSOR] = {{{rows}}};")
    out.append(f'#define HC_LS_COMMAND "{mapping.command}"')
    out.append(f'#define HC_LS_STATUS "{mapping.status}"')
    out.append(f"#define HC_LS_NCOMMAND {len(mapping.command_signals)}")
    rows = ", ".join(f'{{"{sig}", {real[var]}u}}' for sig, var in mapping.command_signals)
    out.append(f"static const hc_ls_binding hc_ls_command[HC_LS_NCOMMAND] = {{{rows}}};")
    neutral = ", ".join(float(mapping.neutral[var]).hex() for _, var in mapping.command_signals)
    out.append(f"static const double hc_ls_neutral[HC_LS_NCOMMAND] = {{{neutral}}};")
    inputs = [var for _, var in mapping.command_signals]
    out.append(f"#define HC_LS_NAPPLIED {len(mapping.applied)}")
    rows = ", ".join(f'{{"{sig}", {inputs.index(var)}u}}' for sig, var in mapping.applied)
    out.append(f"static const hc_ls_binding hc_ls_applied[HC_LS_NAPPLIED + 1] = {{{rows}}};")
    out += ["#endif", ""]
    return "\n".join(out)


def model_description(
    plant: plant_build.Plant,
    mapping: Mapping,
    terminal: Terminal,
    guid: str,
    model_identifier: str,
    *,
    cycle_period_s: float,
    command_timeout_s: float,
    status_period_s: float,
) -> str:
    """The FMI 3.0 ``modelDescription.xml`` of the network FMU."""
    q = xml.quoteattr
    commanded = set(mapping.fmu_inputs)
    units = sorted({v.unit for v in plant.variables if v.unit} | {"s"})
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        "<fmiModelDescription",
        '  fmiVersion="3.0"',
        f"  modelName={q(model_identifier)}",
        f"  instantiationToken={q(guid)}",
        f"  description={q(plant.description + ', with its ECUs on one FMI-LS-BUS CAN terminal')}",
        f'  generationTool="hilcan {__version__}"',
        '  author="the hilcan developers"',
        '  license="BSD-2-Clause"',
        '  variableNamingConvention="flat">',
        "  <CoSimulation",
        f"    modelIdentifier={q(model_identifier)}",
        '    canHandleVariableCommunicationStepSize="true"',
        '    canBeInstantiatedOnlyOncePerProcess="false"',
        '    canGetAndSetFMUState="false"',
        '    canSerializeFMUState="false"',
        '    providesDirectionalDerivatives="false"',
        '    providesAdjointDerivatives="false"',
        '    hasEventMode="true"',
        '    providesIntermediateUpdate="false"',
        '    canReturnEarlyAfterIntermediateUpdate="false"/>',
        "  <UnitDefinitions>",
    ]
    for u in units:
        exps = " ".join(f'{k}="{e}"' for k, e in plant_build.UNITS[u].items())
        lines.append(f"    <Unit name={q(u)}><BaseUnit {exps}/></Unit>")
    lines += [
        "  </UnitDefinitions>",
        "  <LogCategories>",
        '    <Category name="logEvents" description="Informational messages"/>',
        '    <Category name="logStatusError" description="Errors and their reasons"/>',
        "  </LogCategories>",
        f'  <DefaultExperiment startTime="0.0" stopTime="10.0" stepSize="{cycle_period_s!r}"/>',
        "  <ModelVariables>",
        '    <Float64 name="time" valueReference="0" causality="independent"'
        ' variability="continuous" description="Simulation time"/>',
    ]
    outputs: list[int] = []
    for n, v in enumerate(plant.variables):
        vr = _vr(n)
        ftype = _FMI3_TYPE[v.type]
        attrs = [f"name={q(v.name)}", f'valueReference="{vr}"']
        causality = v.causality
        if v.name in commanded:  # driven by the valve ECU: what it applied, an output
            causality = "output"
        if causality == "parameter":
            attrs += ['causality="parameter"', 'variability="fixed"']
        elif causality == "input":
            attrs += ['causality="input"', 'variability="continuous"']
        else:
            variability = "continuous" if v.type == "Real" else "discrete"
            attrs += ['causality="output"', f'variability="{variability}"']
            outputs.append(vr)
        if v.unit:
            attrs.append(f"unit={q(v.unit)}")
        if v.min is not None and causality != "output":
            attrs.append(f'min="{plant_build._fmt(v.min, v.type)}"')
        if v.max is not None and causality != "output":
            attrs.append(f'max="{plant_build._fmt(v.max, v.type)}"')
        if v.start is not None and causality in ("parameter", "input"):
            attrs.append(f'start="{plant_build._fmt(v.start, v.type)}"')
        description = v.description
        if v.name in commanded:
            description = f"Applied by the valve ECU (from {mapping.command}): {description}"
        lines.append(f"    <{ftype} {' '.join(attrs)} description={q(description)}/>")
    starts = {
        "cycle_period_s": cycle_period_s,
        "command_timeout_s": command_timeout_s,
        "status_period_s": status_period_s,
    }
    for name, vr, _, description in ECU_PARAMETERS:
        lines.append(
            f'    <Float64 name="{name}" valueReference="{vr}" causality="parameter"'
            f' variability="fixed" unit="s" min="1e-06" start="{starts[name]!r}"'
            f" description={q(description)}/>"
        )
    for name, vr, _, description in ECU_COUNTS:
        lines.append(
            f'    <Int32 name="{name}" valueReference="{vr}" causality="output"'
            f' variability="discrete" description={q(description)}/>'
        )
        outputs.append(vr)
    mime = q(MIME_TYPE)
    lines += [
        f'    <Binary name={q(terminal.name("Rx_Data"))} valueReference="{VR_RX_DATA}"'
        f' causality="input" variability="discrete" clocks="{VR_RX_CLOCK}" mimeType={mime}'
        ' description="Bus operations received (CAN Transmit, Confirm, Arbitration Lost,'
        ' Bus Error)">',
        '      <Start value=""/>',
        "    </Binary>",
        f'    <Clock name={q(terminal.name("Rx_Clock"))} valueReference="{VR_RX_CLOCK}"'
        ' causality="input" variability="discrete" intervalVariability="triggered"'
        ' description="Ticks when Rx_Data carries operations"/>',
        f'    <Binary name={q(terminal.name("Tx_Data"))} valueReference="{VR_TX_DATA}"'
        f' causality="output" variability="discrete" clocks="{VR_TX_CLOCK}" mimeType={mime}'
        ' description="Bus operations sent (Configuration, CAN Transmit)"/>',
        f'    <Clock name={q(terminal.name("Tx_Clock"))} valueReference="{VR_TX_CLOCK}"'
        ' causality="output" variability="discrete" intervalVariability="triggered"'
        ' description="Ticks when Tx_Data carries operations (fmi3DoStep: eventHandlingNeeded)"/>',
        f'    <Boolean name="BusNotifications" valueReference="{VR_BUS_NOTIFICATIONS}"'
        ' causality="parameter" variability="fixed" start="false"'
        ' description="The bus simulation sends Confirm, Arbitration Lost and Bus Error'
        ' operations (false: the FMU confirms its frames itself)"/>',
        "  </ModelVariables>",
        "  <ModelStructure>",
    ]
    outputs += [VR_TX_DATA, VR_TX_CLOCK]
    lines += [f'    <Output valueReference="{vr}"/>' for vr in outputs]
    # every output but the clocked Tx_Data (what fmpy validate expects of FMI 3.0)
    initial = [vr for vr in outputs if vr != VR_TX_DATA]
    lines += [f'    <InitialUnknown valueReference="{vr}"/>' for vr in initial]
    lines += ["  </ModelStructure>", "</fmiModelDescription>", ""]
    return "\n".join(lines)


def terminals_and_icons(terminal: Terminal) -> str:
    """``terminalsAndIcons/terminalsAndIcons.xml``: the one CAN bus terminal."""
    q = xml.quoteattr

    def member(name: str, var: str) -> str:
        return (
            f'      <TerminalMemberVariable variableKind="signal" variableName={q(var)}'
            f" memberName={q(name)}/>"
        )

    return "\n".join(
        [
            '<?xml version="1.0" encoding="UTF-8"?>',
            '<fmiTerminalsAndIcons fmiVersion="3.0">',
            "  <Terminals>",
            '    <Terminal terminalKind="org.fmi-ls-bus.network-terminal"'
            f' name={q(terminal.network)} matchingRule="org.fmi-ls-bus.transceiver"'
            ' description="The machine\'s CAN bus">',
            *(member(m, terminal.name(m)) for m in ("Rx_Data", "Rx_Clock", "Tx_Data", "Tx_Clock")),
            '      <Terminal terminalKind="org.fmi-ls-bus.network-terminal.configuration"'
            ' name="Configuration" matchingRule="bus">',
            "  " + member("BusNotifications", "BusNotifications"),
            "      </Terminal>",
            "    </Terminal>",
            "  </Terminals>",
            "</fmiTerminalsAndIcons>",
            "",
        ]
    )


def manifest() -> str:
    """``extra/org.fmi-standard.fmi-ls-bus/fmi-ls-manifest.xml``."""
    return "\n".join(
        [
            '<?xml version="1.0" encoding="UTF-8"?>',
            "<fmiLayeredStandardManifest",
            '    xmlns:fmi-ls="http://fmi-standard.org/fmi-ls-manifest"',
            '    fmi-ls:fmi-ls-name="org.fmi-standard.fmi-ls-bus"',
            f'    fmi-ls:fmi-ls-version="{LS_BUS_VERSION}"',
            '    fmi-ls:fmi-ls-description="FMI-LS-BUS network FMU: one CAN bus terminal'
            ' (Network Abstraction)"',
            '    isBusSimulationFMU="false"/>',
            "",
        ]
    )


def build_description(model_identifier: str, sources: list[str]) -> str:
    """``sources/buildDescription.xml`` (FMI 3.0): what ``fmpy compile`` and other importers
    compile the binary from (one C11 source file set; the ECUs' file needs C11)."""
    q = xml.quoteattr
    return "\n".join(
        [
            '<?xml version="1.0" encoding="UTF-8"?>',
            '<fmiBuildDescription fmiVersion="3.0">',
            f"  <BuildConfiguration modelIdentifier={q(model_identifier)}>",
            '    <SourceFileSet language="C11">',
            *(f"      <SourceFile name={q(name)}/>" for name in sources),
            "    </SourceFileSet>",
            "  </BuildConfiguration>",
            "</fmiBuildDescription>",
            "",
        ]
    )


def _lsbus_paths() -> list[Path]:
    return [
        LSBUS_DIR / "hc_fmi3_lsbus.c",
        LSBUS_DIR / "hc_lsbus.h",
        LSBUS_DIR / "LICENSE.fmi-ls-bus.txt",
        *sorted((LSBUS_DIR / "include").glob("*.h")),
    ]


def _codec_paths() -> list[Path]:
    csrc = cgen.CSRC_DIR
    return [csrc / "hc_e2e.c", csrc / "hc_e2e.h", csrc / "hc_codec.h"]


def export_lsbus_fmu(
    plant_name: str = "stick_cylinder",
    out_dir: Path | None = None,
    *,
    cycle_period_s: float | None = None,
    command_timeout_s: float = 0.05,
    status_period_s: float = 0.1,
) -> Path:
    """Build the FMI-LS-BUS network FMU of a shipped machine.

    Parameters
    ----------
    plant_name : str
        A shipped plant with a machine folder (``can_bridge/machines/<plant>/``).
    out_dir : Path, optional
        Where ``<plant>_lsbus.fmu`` goes (default ``plant_fmu/_build``).
    cycle_period_s : float, optional
        Default of the FMU's ``cycle_period_s`` parameter, s (default: the plant's
        ``default_step_s``).
    command_timeout_s, status_period_s : float
        Defaults of the valve ECU's timeout and status period, s.

    Returns
    -------
    Path
        The FMU.

    Raises
    ------
    BuildError
        No compiler, or a compile that failed.
    ConfigError
        The mapping does not fit the plant or its DBC.
    """
    plant = plant_build.load_plant(plant_name)
    if plant.is_cxx:
        raise BuildError(f"{plant.name}: the network FMU builds C plants only (for now)")
    protocol = load_protocol(plant_name)
    mapping = load_mapping(plant_name, protocol, fmu_path(plant_name, build=True))
    for message in [*(s.message for s in mapping.sensors), mapping.status, mapping.command]:
        spec = protocol.message(message)
        if spec.e2e.number != 1 or spec.dlc > 8:
            raise ConfigError(f"{message}: the network FMU carries classic Profile 1 frames only")
    period = plant.default_step_s if cycle_period_s is None else float(cycle_period_s)
    identifier = f"{plant.name}_lsbus"
    terminal = Terminal(protocol.name)
    out_dir = plant_build.BUILD_DIR if out_dir is None else Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    periods = {
        "cycle_period_s": period,
        "command_timeout_s": command_timeout_s,
        "status_period_s": status_period_s,
    }
    header = machine_header(plant, protocol, mapping, **periods)
    inputs = [
        plant.folder / "plant.toml",
        *plant.input_paths(),
        plant_build.FMI_DIR / "hc_plant.h",
        *_lsbus_paths(),
        *_codec_paths(),
        protocol.path,
        mapping.path,
        Path(__file__),
        Path(cgen.__file__),
    ]
    h = hashlib.sha256(header.encode())
    for path in inputs:
        h.update(path.name.encode())
        h.update(path.read_bytes())
    guid = "{" + str(uuid.UUID(bytes=h.digest()[:16], version=4)) + "}"
    with tempfile.TemporaryDirectory(prefix=f"hilcan-{identifier}-") as tmp:
        work = Path(tmp)
        src = work / "sources"
        src.mkdir()
        for p in [
            *plant.source_paths(),
            *plant.component_paths(),
            plant_build.FMI_DIR / "hc_plant.h",
            *_lsbus_paths(),
            *_codec_paths(),
        ]:
            shutil.copy2(p, src / p.name)
        (src / "hc_vars.h").write_text(plant_build.vars_header(plant, guid))
        (src / "hc_lsbus_machine.h").write_text(header)
        codec_sources = cgen.generate_sources([protocol.path], protocol.path.parent, src)
        project_license = plant_build.HERE.parent / "LICENSE"  # in a checkout, not a wheel
        if project_license.is_file():
            shutil.copy2(project_license, src / "LICENSE.txt")
        cc = plant_build.find_compiler(cxx=False)
        warn = plant_build.warning_flags()
        objects: list[Path] = []
        units: list[tuple[Path, list[str]]] = [
            (src / "hc_fmi3_lsbus.c", ["-std=c11", "-O2", "-fPIC"]),
            *((src / f"{c}.c", ["-std=c99", "-O2", "-fPIC"]) for c in plant.components),
            *((src / s, ["-std=c99", "-O2", "-fPIC"]) for s in plant.sources),
            *((p, list(plant_build.CODEC_CFLAGS)) for p in codec_sources),
            (src / "hc_e2e.c", list(plant_build.CODEC_CFLAGS)),
        ]
        for n, (source, flags) in enumerate(units):
            obj = work / f"{n}_{source.stem}.o"
            cmd = [cc, *flags, "-fvisibility=default", *warn, f"-I{src}", "-c", str(source)]
            plant_build._run([*cmd, "-o", str(obj)], f"compiling {source.name} ({identifier})")
            objects.append(obj)
        (src / "buildDescription.xml").write_text(
            build_description(identifier, [source.name for source, _ in units])
        )
        lib = work / f"{identifier}.so"
        plant_build._run(
            [cc, "-shared", "-o", str(lib), *map(str, objects), "-lm"], f"linking {lib.name}"
        )
        fmu = out_dir / f"{identifier}.fmu"
        tmp_fmu = out_dir / f".{identifier}.fmu.tmp"
        with zipfile.ZipFile(tmp_fmu, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr(
                "modelDescription.xml",
                model_description(plant, mapping, terminal, guid, identifier, **periods),
            )
            z.writestr("terminalsAndIcons/terminalsAndIcons.xml", terminals_and_icons(terminal))
            z.writestr("extra/org.fmi-standard.fmi-ls-bus/fmi-ls-manifest.xml", manifest())
            z.write(lib, f"binaries/x86_64-linux/{identifier}.so")
            for p in sorted(src.iterdir()):
                z.write(p, f"sources/{p.name}")
            readme = plant.folder / "README.md"
            if readme.is_file():
                z.write(readme, "documentation/README.md")
        tmp_fmu.replace(fmu)
    return fmu
