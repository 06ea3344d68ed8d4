"""Build plant FMUs: generate the model description and C header from the
plant's ``plant.toml``, compile the shared FMI plumbing and the plant's
physics, and zip a standard FMI 2.0 Co-Simulation FMU with its sources.

Standard library only: the install's build backend imports this module
before any dependency is present.
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import tomllib
import uuid
import xml.sax.saxutils as xml
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

from hilcan.errors import BuildError
from plant_fmu import urdf_cxx

_log = logging.getLogger(__name__)

HERE = Path(__file__).parent
FMI_DIR = HERE / "fmi"
BUILD_DIR = HERE / "_build"

#: The plants, by folder name: every folder here that holds a ``plant.toml`` (nothing else
#: lists plants; a new plant is a new folder).
PLANTS: tuple[str, ...] = tuple(
    sorted(p.name for p in HERE.iterdir() if p.is_dir() and (p / "plant.toml").is_file())
)

_CAUSALITIES = ("parameter", "input", "output")
_TYPES = ("Real", "Integer", "Boolean")
#: Who integrates the states: the shared RK4 (default) or the plant's own plant_step().
_INTEGRATORS = ("rk4", "plant")

#: SI base-unit exponents of every unit a plant may declare (FMI UnitDefinitions).
UNITS: dict[str, dict[str, int]] = {
    "1": {},
    "m": {"m": 1},
    "m/s": {"m": 1, "s": -1},
    "m/s2": {"m": 1, "s": -2},
    "m3": {"m": 3},
    "m3/s": {"m": 3, "s": -1},
    "kg": {"kg": 1},
    "kg.m2": {"kg": 1, "m": 2},
    "s": {"s": 1},
    "N": {"kg": 1, "m": 1, "s": -2},
    "N/m": {"kg": 1, "s": -2},
    "N.s/m": {"kg": 1, "s": -1},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "N.m/rad": {"kg": 1, "m": 2, "s": -2, "rad": -1},
    "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
    "Pa": {"kg": 1, "m": -1, "s": -2},
    "V": {"kg": 1, "m": 2, "s": -3, "A": -1},
    "A": {"A": 1},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "rad/s2": {"rad": 1, "s": -2},
    "rad/m": {"rad": 1, "m": -1},
    "Hz": {"s": -1},
}

#: pinocchio headers (``pin`` wheel) compile header-only with these (DESIGN).
PINOCCHIO_DEFINES = (
    "-DBOOST_MPL_CFG_NO_PREPROCESSED_HEADERS",
    "-DBOOST_MPL_LIMIT_LIST_SIZE=30",
    "-DBOOST_MPL_LIMIT_VECTOR_SIZE=30",
)


@dataclass(frozen=True)
class Variable:
    """One FMI variable as ``plant.toml`` declares it."""

    name: str
    causality: str
    type: str
    vr: int
    start: float | None
    unit: str | None
    min: float | None
    max: float | None
    description: str


@dataclass
class Plant:
    """A plant's declaration: model facts and variables in declaration order."""

    name: str
    folder: Path
    description: str
    language: str
    sources: list[str]
    default_step_s: float
    integrator: str = "rk4"
    urdf: str | None = None  # the URDF the build turns into hc_urdf.h (urdf_cxx)
    #: Shared physics components the plant uses, by name: ``fmi/<name>.c`` and ``.h``, compiled
    #: as C99 into the plant's binary and shipped with its sources.
    components: list[str] = field(default_factory=list)
    variables: list[Variable] = field(default_factory=list)

    def index_of(self, name: str) -> int:
        for n, v in enumerate(self.variables, start=1):
            if v.name == name:
                return n
        raise KeyError(name)

    def by_causality(self, causality: str) -> list[Variable]:
        return [v for v in self.variables if v.causality == causality]

    @property
    def is_cxx(self) -> bool:
        return self.language.startswith("C++")

    def guid(self) -> str:
        """Deterministic GUID: a hash of everything that defines the binary."""
        h = hashlib.sha256()
        generators = [HERE / "build.py", HERE / "urdf_cxx.py"]  # they shape the FMU too
        for path in [
            self.folder / "plant.toml",
            *self.input_paths(),
            *plumbing_paths(),
            *generators,
        ]:
            h.update(path.name.encode())
            h.update(path.read_bytes())
        return "{" + str(uuid.UUID(bytes=h.digest()[:16], version=4)) + "}"

    def source_paths(self) -> list[Path]:
        return [self.folder / s for s in self.sources]

    def component_paths(self) -> list[Path]:
        """The shared components' sources and headers (``fmi/<name>.c``, ``fmi/<name>.h``)."""
        return [FMI_DIR / f"{c}{ext}" for c in self.components for ext in (".c", ".h")]

    def input_paths(self) -> list[Path]:
        """The files the binary is made from besides the plumbing: the plant's sources, its
        URDF and the shared components it uses."""
        return [
            *self.source_paths(),
            *([self.folder / self.urdf] if self.urdf else []),
            *self.component_paths(),
        ]


def plumbing_paths() -> list[Path]:
    """The shared FMI plumbing and the FMI headers, shipped in every FMU."""
    return [
        FMI_DIR / "hc_fmi2.c",
        FMI_DIR / "hc_plant.h",
        *sorted((FMI_DIR / "include").glob("*.h")),
    ]


def load_plant(name: str) -> Plant:
    """Read and check a plant's ``plant.toml``; every problem is listed at once."""
    if name not in PLANTS:
        raise BuildError(f"unknown plant {name!r}; known plants: {', '.join(PLANTS)}")
    folder = HERE / name
    path = folder / "plant.toml"
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise BuildError(f"{path}: {exc}") from exc
    problems: list[str] = []
    model = data.get("model", {})
    for key in ("name", "description", "language", "sources"):
        if key not in model:
            problems.append(f"{path}: [model] lacks {key!r}")
    plant = Plant(
        name=model.get("name", name),
        folder=folder,
        description=model.get("description", ""),
        language=model.get("language", "C99"),
        sources=list(model.get("sources", [])),
        default_step_s=float(model.get("default_step_s", 1e-3)),
        integrator=model.get("integrator", "rk4"),
        urdf=model.get("urdf"),
        components=list(model.get("components", [])),
    )
    for comp in plant.components:
        for ext in (".c", ".h"):
            if not (FMI_DIR / f"{comp}{ext}").is_file():
                problems.append(f"{path}: component {comp!r} has no {FMI_DIR / (comp + ext)}")
    if plant.integrator not in _INTEGRATORS:
        problems.append(f"{path}: [model] integrator must be one of {_INTEGRATORS}")
    if plant.urdf is not None and not (folder / plant.urdf).is_file():
        problems.append(f"{path}: urdf {plant.urdf!r} does not exist")
    if plant.urdf is not None and not plant.is_cxx:
        problems.append(f'{path}: a plant with a urdf is C++ (pinocchio): set language = "C++17"')
    if plant.name != name:
        problems.append(f"{path}: [model] name {plant.name!r} differs from the folder {name!r}")
    for src in plant.sources:
        if not (folder / src).is_file():
            problems.append(f"{path}: source {src!r} does not exist")
    next_vr = {t: 0 for t in _TYPES}
    seen: set[str] = set()
    for n, raw in enumerate(data.get("variable", []), start=1):
        where = f"{path}: variable #{n} ({raw.get('name', '?')})"
        vname = raw.get("name")
        causality = raw.get("causality")
        vtype = raw.get("type", "Real")
        unit = raw.get("unit")
        if not vname or not str(vname).isidentifier():
            problems.append(f"{where}: name must be a C identifier")
            continue
        if vname in seen:
            problems.append(f"{where}: duplicate name")
        seen.add(vname)
        if causality not in _CAUSALITIES:
            problems.append(f"{where}: causality must be one of {_CAUSALITIES}")
        if vtype not in _TYPES:
            problems.append(f"{where}: type must be one of {_TYPES}")
            continue
        if vtype == "Real" and unit not in UNITS:
            problems.append(f"{where}: unit {unit!r} is not one of {sorted(UNITS)}")
        if causality in ("parameter", "input") and "start" not in raw:
            problems.append(f"{where}: a {causality} needs a start value")
        if not raw.get("description"):
            problems.append(f"{where}: needs a description")
        start = raw.get("start")
        lo, hi = raw.get("min"), raw.get("max")
        if start is not None and lo is not None and start < lo:
            problems.append(f"{where}: start {start} below min {lo}")
        if start is not None and hi is not None and start > hi:
            problems.append(f"{where}: start {start} above max {hi}")
        plant.variables.append(
            Variable(
                name=vname,
                causality=causality,
                type=vtype,
                vr=next_vr[vtype],
                start=None if start is None else float(start),
                unit=unit if vtype == "Real" else None,
                min=None if lo is None else float(lo),
                max=None if hi is None else float(hi),
                description=raw.get("description", ""),
            )
        )
        next_vr[vtype] += 1
    if not plant.variables:
        problems.append(f"{path}: declares no [[variable]]")
    if problems:
        raise BuildError(f"{path}: {len(problems)} problem(s)\n  " + "\n  ".join(problems))
    return plant


def _fmt(value: float, vtype: str) -> str:
    if vtype == "Boolean":
        return "true" if value else "false"
    if vtype == "Integer":
        return str(int(value))
    return repr(float(value))


def model_description(plant: Plant, guid: str, version: str) -> str:
    """The FMI 2.0 modelDescription.xml text."""
    q = xml.quoteattr
    units = sorted({v.unit for v in plant.variables if v.unit})
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        "<fmiModelDescription",
        '  fmiVersion="2.0"',
        f"  modelName={q(plant.name)}",
        f"  guid={q(guid)}",
        f"  description={q(plant.description)}",
        f'  generationTool="hilcan {version}"',
        '  author="the hilcan developers"',
        '  license="BSD-2-Clause"',
        '  variableNamingConvention="flat"',
        '  numberOfEventIndicators="0">',
        "  <CoSimulation",
        f"    modelIdentifier={q(plant.name)}",
        '    canHandleVariableCommunicationStepSize="true"',
        '    canBeInstantiatedOnlyOncePerProcess="false"',
        '    canNotUseMemoryManagementFunctions="true"',
        '    canGetAndSetFMUstate="false"',
        '    canSerializeFMUstate="false"',
        '    providesDirectionalDerivative="false">',
        "    <SourceFiles>",
        '      <File name="hc_fmi2.c"/>',
        *[f"      <File name={q(c + '.c')}/>" for c in plant.components],
        *[f"      <File name={q(s)}/>" for s in plant.sources],
        "    </SourceFiles>",
        "  </CoSimulation>",
        "  <UnitDefinitions>",
    ]
    for u in units:
        exps = " ".join(f'{k}="{e}"' for k, e in UNITS[u].items())
        lines.append(f"    <Unit name={q(u)}><BaseUnit {exps}/></Unit>")
    lines += [
        "  </UnitDefinitions>",
        "  <LogCategories>",
        '    <Category name="logEvents" description="Informational messages"/>',
        '    <Category name="logStatusError" description="Errors and their reasons"/>',
        "  </LogCategories>",
        '  <DefaultExperiment startTime="0.0" stopTime="10.0"'
        f' stepSize="{plant.default_step_s!r}"/>',
        "  <ModelVariables>",
    ]
    for n, v in enumerate(plant.variables, start=1):
        if v.causality == "parameter":
            variability, initial = "fixed", ' initial="exact"'
        elif v.type == "Real":
            variability, initial = "continuous", ""
        else:
            variability, initial = "discrete", ""
        if v.causality == "output":
            initial = ' initial="calculated"'
        attrs = []
        if v.unit:
            attrs.append(f"unit={q(v.unit)}")
        if v.min is not None:
            attrs.append(f'min="{_fmt(v.min, v.type)}"')
        if v.max is not None:
            attrs.append(f'max="{_fmt(v.max, v.type)}"')
        if v.start is not None and v.causality != "output":
            attrs.append(f'start="{_fmt(v.start, v.type)}"')
        lines += [
            f"    <!-- {n} -->",
            f'    <ScalarVariable name={q(v.name)} valueReference="{v.vr}"'
            f' causality="{v.causality}" variability="{variability}"{initial}'
            f" description={q(v.description)}>",
            f"      <{v.type} {' '.join(attrs)}/>".replace(" />", "/>"),
            "    </ScalarVariable>",
        ]
    outputs = [plant.index_of(v.name) for v in plant.by_causality("output")]
    lines += ["  </ModelVariables>", "  <ModelStructure>", "    <Outputs>"]
    lines += [f'      <Unknown index="{i}"/>' for i in outputs]
    lines += ["    </Outputs>", "    <InitialUnknowns>"]
    lines += [f'      <Unknown index="{i}"/>' for i in outputs]
    lines += ["    </InitialUnknowns>", "  </ModelStructure>", "</fmiModelDescription>", ""]
    return "\n".join(lines)


def vars_header(plant: Plant, guid: str) -> str:
    """The C header with value references and the variable table."""
    counts = {t: sum(1 for v in plant.variables if v.type == t) for t in _TYPES}
    hc_type = {"Real": "HC_REAL", "Integer": "HC_INTEGER", "Boolean": "HC_BOOLEAN"}
    hc_caus = {"parameter": "HC_PARAMETER", "input": "HC_INPUT", "output": "HC_OUTPUT"}
    out = [
        f"/* Generated from {plant.name}/plant.toml by plant_fmu.build: do not edit. */",
        "#ifndef HC_VARS_H",
        "#define HC_VARS_H",
        "#include <math.h>",
        '#include "hc_plant.h"',
        f'#define HC_MODEL_IDENTIFIER "{plant.name}"',
        f'#define HC_GUID "{guid}"',
        f"#define HC_NR {counts['Real']}",
        f"#define HC_NI {counts['Integer']}",
        f"#define HC_NB {counts['Boolean']}",
        f"#define HC_NVARS {len(plant.variables)}",
        f"#define HC_PLANT_INTEGRATOR {int(plant.integrator == 'plant')}",
    ]
    out += [f"#define VR_{v.name} {v.vr}" for v in plant.variables]
    out += ["#ifdef HC_DEFINE_VAR_TABLE", "static const hc_var_info hc_var_table[HC_NVARS] = {"]
    for v in plant.variables:
        start = 0.0 if v.start is None else v.start
        lo = "-HUGE_VAL" if v.min is None else repr(v.min)
        hi = "HUGE_VAL" if v.max is None else repr(v.max)
        out.append(
            f'    {{"{v.name}", {hc_type[v.type]}, {hc_caus[v.causality]}, {v.vr}, '
            f"{start!r}, {lo}, {hi}}},"
        )
    out += ["};", "#endif", "#endif", ""]
    return "\n".join(out)


# ---- compiling ------------------------------------------------------------


def find_compiler(cxx: bool) -> str:
    """The C (or C++) compiler to use: $CC/$CXX, else cc/gcc (c++/g++)."""
    env = os.environ.get("CXX" if cxx else "CC")
    candidates = [env] if env else (["c++", "g++", "clang++"] if cxx else ["cc", "gcc", "clang"])
    for c in candidates:
        path = shutil.which(c) if c else None
        if path:
            return path
    what = "C++" if cxx else "C"
    raise BuildError(
        f"no {what} compiler found (tried {', '.join(c for c in candidates if c)}); "
        f"install one (Debian: apt-get install {'g++' if cxx else 'gcc'}) or set "
        f"${'CXX' if cxx else 'CC'}"
    )


def pinocchio_include_dirs() -> list[Path]:
    """Include folders for pinocchio's C++ headers and Eigen (the pin and cmeel-eigen wheels)."""
    seen = []
    for key in ("purelib", "platlib"):
        prefix = Path(sysconfig.get_paths()[key]) / "cmeel.prefix" / "include"
        if prefix.is_dir() and prefix not in seen:
            seen.append(prefix)
    for p in map(Path, sys.path):
        prefix = p / "cmeel.prefix" / "include"
        if prefix.is_dir() and prefix not in seen:
            seen.append(prefix)
    for prefix in seen:
        if (prefix / "pinocchio").is_dir() and (prefix / "eigen3" / "Eigen").is_dir():
            return [prefix, prefix / "eigen3"]
    raise BuildError(
        "pinocchio C++ headers not found: install the 'pin' and 'cmeel-eigen' wheels "
        "(pip install pin cmeel-eigen) into the Python that runs the build"
    )


#: Set to 1 to turn compiler warnings into errors (CI does; users' builds only warn).
WERROR_ENV = "HILCAN_WERROR"


def warning_flags() -> list[str]:
    """The compilers' warning flags: every warning, as an error only when
    ``$HILCAN_WERROR`` is ``1`` (CI), so that a newer compiler on a user's
    machine warns instead of failing the install."""
    flags = ["-Wall", "-Wextra"]
    if os.environ.get(WERROR_ENV, "").strip() == "1":
        flags.append("-Werror")
    return flags


def _run(cmd: list[str], what: str) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-40:]
        raise BuildError(f"{what} failed (exit {proc.returncode}):\n  " + "\n  ".join(tail))
    if proc.stderr.strip():  # warnings (errors only under $HILCAN_WERROR): shown, not lost
        _log.warning("%s: compiler warnings:\n%s", what, proc.stderr.strip())


def compile_cxx_check(source: str, include_dirs: list[Path], out_dir: Path) -> Path:
    """Compile and link a C++17 translation unit as a shared library (used to
    prove the toolchain for pinocchio plants). Returns the library path."""
    cxx = find_compiler(cxx=True)
    src = out_dir / "check.cpp"
    src.write_text(source)
    lib = out_dir / "check.so"
    cmd = [cxx, "-std=c++17", "-O1", "-fPIC", "-shared", *warning_flags()]
    cmd += [*PINOCCHIO_DEFINES, *[f"-isystem{d}" for d in include_dirs], str(src), "-o", str(lib)]
    _run(cmd, f"compiling {src.name}")
    return lib


def platform_folder() -> str:
    """FMI 2.0 binaries folder for this host."""
    if sys.platform.startswith("linux") and platform.machine() in ("x86_64", "AMD64"):
        return "linux64"
    if sys.platform.startswith("linux"):
        return "linux32" if sys.maxsize < 2**32 else "linux64"
    raise BuildError(f"building FMUs on {sys.platform}/{platform.machine()} is not supported yet")


def fmu_is_current(fmu: Path, guid: str) -> bool:
    """Whether ``fmu`` was built from exactly the present sources (same GUID) and
    holds its binary, so that a rebuild would produce the same FMU."""
    try:
        with zipfile.ZipFile(fmu) as z:
            md = z.read("modelDescription.xml").decode()
            names = set(z.namelist())
    except (OSError, KeyError, zipfile.BadZipFile):
        return False
    return f'guid="{guid}"' in md and any(n.startswith("binaries/") for n in names)


def build_fmu(
    name: str, out_dir: Path | None = None, version: str = "0", force: bool = False
) -> Path:
    """Build one plant's FMU (unless an up-to-date one is there); returns the .fmu path."""
    plant = load_plant(name)
    out_dir = BUILD_DIR if out_dir is None else out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    guid = plant.guid()
    if not force and fmu_is_current(out_dir / f"{plant.name}.fmu", guid):
        return out_dir / f"{plant.name}.fmu"
    with tempfile.TemporaryDirectory(prefix=f"hilcan-{name}-") as tmp:
        work = Path(tmp)
        src = work / "sources"
        src.mkdir()
        for p in [*plumbing_paths(), *plant.source_paths(), *plant.component_paths()]:
            shutil.copy2(p, src / p.name)
        (src / "hc_vars.h").write_text(vars_header(plant, guid))
        if plant.urdf:
            shutil.copy2(plant.folder / plant.urdf, src / plant.urdf)
            urdf_cxx.generate(plant.folder / plant.urdf, src)
        shutil.copy2(HERE.parent / "LICENSE", src / "LICENSE.txt")
        lib = work / f"{plant.name}.so"
        cc = find_compiler(cxx=False)
        warn = warning_flags()
        objs = []
        for c_source in ["hc_fmi2.c", *(f"{c}.c" for c in plant.components)]:
            obj = work / (Path(c_source).stem + ".o")
            cmd = [cc, "-std=c99", "-O2", "-fPIC", *warn, f"-I{src}", "-c", str(src / c_source)]
            _run([*cmd, "-o", str(obj)], f"compiling {c_source} for {name}")
            objs.append(obj)
        cxx_flags: list[str] = []
        if plant.is_cxx:
            cxx_flags = [*PINOCCHIO_DEFINES, *[f"-isystem{d}" for d in pinocchio_include_dirs()]]
        for s in plant.sources:
            obj = work / (Path(s).stem + ".o")
            if plant.is_cxx:
                cmd = [find_compiler(cxx=True), "-std=c++17", "-O2", "-fPIC", *warn, *cxx_flags]
            else:
                cmd = [cc, "-std=c99", "-O2", "-fPIC", *warn]
            _run(
                [*cmd, f"-I{src}", "-c", str(src / s), "-o", str(obj)], f"compiling {s} for {name}"
            )
            objs.append(obj)
        linker = find_compiler(cxx=True) if plant.is_cxx else cc
        _run([linker, "-shared", "-o", str(lib), *map(str, objs), "-lm"], f"linking {lib.name}")

        fmu = out_dir / f"{plant.name}.fmu"
        tmp_fmu = out_dir / f".{plant.name}.fmu.tmp"
        with zipfile.ZipFile(tmp_fmu, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("modelDescription.xml", model_description(plant, guid, version))
            z.write(lib, f"binaries/{platform_folder()}/{plant.name}.so")
            for p in sorted(src.iterdir()):
                z.write(p, f"sources/{p.name}")
            readme = plant.folder / "README.md"
            if readme.is_file():
                z.write(readme, "documentation/README.md")
        os.replace(tmp_fmu, fmu)  # atomic: a half-written FMU is never seen
    return fmu


def build_all(
    out_dir: Path | None = None,
    version: str = "0",
    plants: list[str] | None = None,
    force: bool = False,
) -> list[Path]:
    """Build every plant (or the ones named) that is not up to date; returns the FMU paths."""
    return [build_fmu(p, out_dir, version, force) for p in (plants or list(PLANTS))]


# ---- the compiled codec (can_bridge/protocol/_ccodec) ----------------------------------

#: Where the DBC files the codec is generated from live (every ``*.dbc`` below, recursively).
CODEC_DBC_ROOT = HERE.parent / "can_bridge"
#: The protocol package: its generator (``cgen.py``), hand-written C (``csrc/``), and
#: where the extension module is written.
CODEC_PACKAGE_DIR = CODEC_DBC_ROOT / "protocol"
#: Compiler flags of the codec (warnings: :func:`warning_flags`). No fast-math and no FMA
#: contraction: the scaling must round exactly as cantools' Python arithmetic does (IEEE
#: double, one rounding per operation).
CODEC_CFLAGS = ("-std=c11", "-O2", "-fPIC", "-fno-fast-math", "-ffp-contract=off")


def _codec_generator():  # -> the can_bridge.protocol.cgen module
    """Load ``can_bridge/protocol/cgen.py`` by path: importing the package would import
    hilcan's run-time dependencies, which a build environment need not have."""
    import importlib.util

    path = CODEC_PACKAGE_DIR / "cgen.py"
    spec = importlib.util.spec_from_file_location("_hilcan_codec_cgen", path)
    if spec is None or spec.loader is None:
        raise BuildError(f"cannot load the codec generator {path}")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except ImportError as exc:
        raise BuildError(
            f"the codec generator needs cantools ({exc}); it is in [build-system] requires "
            "of pyproject.toml: install with pip, or pip install cantools==45.1.0 first"
        ) from exc
    return module


def python_include_dir() -> Path:
    """The folder with ``Python.h`` of the Python that runs the build.

    Raises
    ------
    BuildError
        If the headers are not installed.
    """
    include = Path(sysconfig.get_paths()["include"])
    if not (include / "Python.h").is_file():
        raise BuildError(
            f"Python.h not found in {include}: the compiled codec is a CPython extension; "
            f"install the Python {sys.version_info.major}.{sys.version_info.minor} headers "
            "(Debian: apt-get install python3-dev)"
        )
    return include


def build_codec(
    out_dir: Path | None = None,
    dbc_paths: list[Path] | None = None,
    dbc_root: Path | None = None,
    say=None,
) -> Path:
    """Generate the codec from the DBC files and compile it into a CPython extension.

    cantools' C generator writes pack/unpack code for every message of every DBC,
    ``cgen`` the tables over it, and the hand-written ``csrc/`` adds E2E Profile 1
    and the module. There is no fallback: without a C compiler or Python's headers
    this raises, and the install fails.

    Parameters
    ----------
    out_dir : Path, optional
        Where ``_ccodec<EXT_SUFFIX>`` goes (default: the protocol package).
    dbc_paths : list of Path, optional
        DBC files (default: every ``*.dbc`` under ``dbc_root``).
    dbc_root : Path, optional
        Folder the DBCs are named relative to (default: ``can_bridge/``).
    say : callable, optional
        Called with one line for every DBC message left to cantools.

    Returns
    -------
    Path
        The extension module.

    Raises
    ------
    BuildError
        No compiler, no Python headers, no cantools, or a failed compile.
    """
    cgen = _codec_generator()
    root = CODEC_DBC_ROOT if dbc_root is None else dbc_root
    paths = cgen.dbc_files(root) if dbc_paths is None else list(dbc_paths)
    out_dir = CODEC_PACKAGE_DIR if out_dir is None else out_dir
    include = python_include_dir()
    cc = find_compiler(cxx=False)
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    target = out_dir / f"{cgen.MODULE_NAME}{suffix}"
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="hilcan-codec-") as tmp:
        work = Path(tmp)
        generated = work / "generated"
        sources = cgen.generate_sources(paths, root, generated, say=say)
        sources += [cgen.CSRC_DIR / "hc_e2e.c", cgen.CSRC_DIR / "hc_ccodec.c"]
        objects = []
        for n, source in enumerate(sources):
            obj = work / f"{n}_{source.stem}.o"
            cmd = [cc, *CODEC_CFLAGS, *warning_flags(), f"-I{cgen.CSRC_DIR}", f"-I{generated}"]
            cmd.append(f"-I{include}")
            _run([*cmd, "-c", str(source), "-o", str(obj)], f"compiling {source.name} (codec)")
            objects.append(obj)
        lib = work / target.name
        _run([cc, "-shared", "-o", str(lib), *map(str, objects), "-lm"], f"linking {lib.name}")
        tmp_target = out_dir / f".{target.name}.tmp"
        shutil.copyfile(lib, tmp_target)
        os.replace(tmp_target, target)  # atomic: a running process keeps its mapped copy
    return target
