"""Sweeps: many lockstep runs of one base scenario, each a row of one results table.

A sweep spec (TOML) names a base scenario and the values to give its keys::

    base = "pulsed"                 # a shipped scenario, or a file relative to the spec
    metrics = ["peak contact force N"]   # keys of the run summary (default: every numeric one)
    keep_traces = false             # keep each run's MCAP trace (traces/run-NNNN.mcap)
    duration_s = 2.0                # optional: every run's [run] duration_s
    best = "min"                    # which end of the first metric the report calls best

    [axes]                          # a grid: the product of the lists
    "controller.k_d_n_per_m" = [5e4, 1e5, 2e5]

    [sample]                        # or/and samples of ranges (times the grid, if both)
    kind = "latin_hypercube"        # random | latin_hypercube (scipy.stats.qmc)
    n = 64
    seed = 1
    "plant.rope_stiffness_N_m" = [1e5, 4e5]   # [low, high]

A key is written ``"section.key"`` as in the scenario (``[controller] k_d_n_per_m``).
The spec is checked into a list of problems (``FILE:LINE: [axes] key: what is wrong``)
before any run, the keys against the base scenario itself.

Each run's scenario is the base scenario's TOML *text* with the run's values written into
it (:func:`scenario_text`: the key's line replaced, or the key added under its section), then
checked by :func:`can_bridge.scenario.scenario_from_text` exactly as a user's scenario file,
so a value the scenario does not accept (a negative gain) is that run's error row, and the
trace's attached scenario file is the run's own. One run (:func:`run_one`) is what ``hilcan
run`` does with no bus configured: bridge and controller in one process (one thread on the
in-process lockstep bus, or two on python-can's ``virtual`` bus for a run with faults), the
same codec, E2E checks, bridge and controller code, then the summary of its trace.

Engines (:data:`ENGINES`, imported only when chosen): a local process pool (spawn start
method, workers recycled after a number of runs), dask.distributed, Ray. Each worker process
keeps one FMU instance and resets it between runs (:class:`ReusedPlants`). Rows go to a
journal (``rows.jsonl``) as they finish; the table (Parquet with pyarrow, else CSV) is
written from it at the end, also after Ctrl-C; ``--resume`` skips runs whose parameter
values are already in it.
"""

from __future__ import annotations

import atexit
import contextlib
import csv
import itertools
import json
import logging
import math
import multiprocessing
import os
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
import tomllib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from can_bridge.tomlcheck import (
    TOML_ERROR_RE,
    Checker,
    Key,
    Lines,
    gt0,
    one_of,
    toml_type,
    type_problem,
)
from hilcan.errors import ConfigError, HilcanError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from can_bridge.trace import TraceReader
    from hilcan.scenario import Scenario

log = logging.getLogger(__name__)

__all__ = [
    "ENGINES",
    "RECYCLE_AFTER",
    "SWEEP_DIR",
    "WORKER_PLANTS",
    "Axis",
    "ResultsTable",
    "ReusedPlants",
    "RunTask",
    "SweepReport",
    "SweepSpec",
    "classify_oscillation",
    "draw_stability_map",
    "list_sweeps",
    "load_spec",
    "make_engine",
    "read_table",
    "run_one",
    "run_sweep",
    "save_stability_map",
    "scenario_text",
    "stability_boundary",
    "toml_literal",
]

#: Folder of the shipped sweep specs (``hilcan/sweeps/<name>.toml``), e.g. the stability map.
SWEEP_DIR: Path = Path(__file__).parent / "sweeps"

#: The columns every row has, before the parameters' and the metrics'.
FIXED_COLUMNS = ("run", "status", "error", "wall_s", "trace")

# ---------------------------------------------------------------------------- the spec

_SAMPLE_KINDS = ("random", "latin_hypercube")
_TOP_KEYS: dict[str, Key] = {
    "base": Key(str, None),
    "name": Key(str, None),
    "description": Key(str, ""),
    "metrics": Key(list, ()),
    "keep_traces": Key(bool, False),
    "duration_s": Key(float, None, gt0),
    "best": Key(str, "min", one_of("min", "max")),
    "plot": Key(str, None, one_of("stability-map")),
}
_SECTIONS = ("axes", "sample")
_NAME_RE = re.compile(r"^([A-Za-z0-9_-]+)\.([A-Za-z0-9_-]+)$")


@dataclass(frozen=True)
class Axis:
    """One swept key: ``"section.key"`` and the values it takes (a list, or samples)."""

    name: str
    values: tuple[Any, ...]

    @property
    def section(self) -> str:
        return self.name.split(".", 1)[0]

    @property
    def key(self) -> str:
        return self.name.split(".", 1)[1]


@dataclass(frozen=True)
class SweepSpec:
    """A checked sweep spec.

    Attributes
    ----------
    path : Path
        The spec file.
    name : str
        The sweep's name (the file stem unless ``name`` says otherwise).
    base : Path
        The base scenario's file.
    base_text : str
        Its TOML text, into which each run's values are written.
    axes : tuple of Axis
        The grid axes (``[axes]``), in file order.
    samples : tuple of Axis
        The sampled keys (``[sample]``): each holds its ``n`` sampled values, run by run.
    metrics : tuple of str
        Summary keys to collect; empty: every numeric one.
    keep_traces : bool
        Keep each run's trace.
    duration_s : float or None
        Every run's duration, s (``[run] duration_s``), or the base's.
    best : str
        ``"min"`` or ``"max"``: the best value of the first metric.
    plot : str or None
        A figure drawn after the sweep (``"stability-map"``).
    """

    path: Path
    name: str
    base: Path
    base_text: str = field(repr=False)
    axes: tuple[Axis, ...]
    samples: tuple[Axis, ...] = ()
    metrics: tuple[str, ...] = ()
    keep_traces: bool = False
    duration_s: float | None = None
    best: str = "min"
    plot: str | None = None
    description: str = ""

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """The swept keys, grid axes first, as the table's parameter columns."""
        return tuple(a.name for a in (*self.axes, *self.samples))

    def parameters(self) -> list[dict[str, Any]]:
        """The values of every run, in run order: the grid (last axis fastest) times
        the samples.

        Returns
        -------
        list of dict
            One ``{"section.key": value}`` per run.
        """
        grid = list(itertools.product(*(a.values for a in self.axes)))
        n_samples = len(self.samples[0].values) if self.samples else 1
        out = []
        for point in grid:
            for i in range(n_samples):
                row = dict(zip((a.name for a in self.axes), point, strict=True))
                row |= {s.name: s.values[i] for s in self.samples}
                out.append(row)
        return out

    def overrides(self, parameters: Mapping[str, Any]) -> dict[str, Any]:
        """What to write into the base scenario for one run (``duration_s`` included)."""
        extra = {} if self.duration_s is None else {"run.duration_s": self.duration_s}
        return {**extra, **parameters}


def list_sweeps() -> list[str]:
    """Names of the shipped sweep specs (stems of ``hilcan/sweeps/*.toml``)."""
    return sorted(p.stem for p in SWEEP_DIR.glob("*.toml"))


def spec_path(path_or_name: str | Path) -> Path:
    """The file a spec argument designates: a path, or a shipped spec's name."""
    text = str(path_or_name)
    if isinstance(path_or_name, Path) or "/" in text or text.endswith(".toml"):
        return Path(text)
    path = SWEEP_DIR / f"{text}.toml"
    if not path.is_file():
        raise ConfigError(
            f"unknown sweep {text!r}; shipped: {', '.join(list_sweeps())} (or give a .toml file)"
        )
    return path


def load_spec(path_or_name: str | Path) -> SweepSpec:
    """Read and check a sweep spec; every problem is reported at once.

    The keys are checked against the base scenario: the first run's scenario is made and
    checked, and a key it does not know is a problem of the spec (at the key's line). A
    value the scenario refuses is not: that run is an error row of the sweep.

    Parameters
    ----------
    path_or_name : str or Path
        A spec file, or the name of a shipped one (:func:`list_sweeps`).

    Returns
    -------
    SweepSpec
        The checked spec.

    Raises
    ------
    ConfigError
        The problems, each as ``FILE:LINE: [section] key: what is wrong``.
    """
    from hilcan.scenario import SCENARIO_DIR, load_scenario, scenario_path

    path = spec_path(path_or_name)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the sweep spec: {exc}") from exc
    checker = Checker(path, text)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        found = TOML_ERROR_RE.search(str(exc))
        line = int(found.group(1)) if found else checker.lines.last
        message = TOML_ERROR_RE.sub("", str(exc)).strip()
        raise ConfigError(
            f"{path}: invalid TOML", [f"{path}:{line}: TOML syntax error: {message}"]
        ) from exc
    top = checker.keys(
        {k: v for k, v in data.items() if k not in _SECTIONS}, None, _TOP_KEYS, what=" of a sweep"
    )
    base_path: Path | None = None
    base_text = ""
    if top.get("base") is None:
        if "base" not in data:
            checker.add(None, "base", "missing: the base scenario (a shipped name or a file)")
    else:
        try:
            base_path = scenario_path(top["base"])  # a shipped name, or a file:
            if base_path.parent != SCENARIO_DIR and not base_path.is_absolute():
                base_path = path.parent / base_path  # relative to the spec
            load_scenario(base_path)
            base_text = base_path.read_text(encoding="utf-8")
        except ConfigError as exc:
            checker.add(None, "base", "; ".join(exc.problems))
            base_path = None
        except OSError as exc:
            checker.add(None, "base", f"cannot read {base_path}: {exc}")
            base_path = None
    metrics = top.get("metrics", ())
    for i, m in enumerate(metrics):
        if not isinstance(m, str):
            checker.add(None, "metrics", f"entry {i} must be a string, got {toml_type(m)}")
    axes = _check_axes(checker, checker.table(data, "axes"))
    samples = _check_sample(checker, checker.table(data, "sample"), {a.name for a in axes})
    if not axes and not samples and "axes" not in data and "sample" not in data:
        checker.add(None, None, "nothing to sweep: give [axes] (lists) or [sample] (ranges)")
    spec: SweepSpec | None = None
    if not checker.problems and base_path is not None:
        spec = SweepSpec(
            path=path,
            name=top["name"] or path.stem,
            description=top["description"],
            base=base_path,
            base_text=base_text,
            axes=tuple(axes),
            samples=tuple(samples),
            metrics=tuple(metrics),
            keep_traces=top["keep_traces"],
            duration_s=top["duration_s"],
            best=top["best"],
            plot=top["plot"],
        )
        _check_keys_against_base(checker, spec)
    if checker.problems:
        n = len(checker.problems)
        problems = [t for _, t in sorted(checker.problems, key=lambda p: p[0])]
        raise ConfigError(f"{path}: {n} problem{'s' if n > 1 else ''}", problems)
    assert spec is not None
    return spec


def _name_problem(name: str) -> str | None:
    if not _NAME_RE.match(name):
        return "must be a scenario key written 'section.key', e.g. 'controller.k_d_n_per_m'"
    return None


def _check_axes(checker: Checker, raw: dict[str, Any]) -> list[Axis]:
    axes = []
    for name, values in raw.items():
        line = checker.lines.of("axes", name)
        problem = _name_problem(name)
        if problem is None and not isinstance(values, list):
            problem = f"must be an array of the values to run, got {toml_type(values)}"
        if problem is None and not values:
            problem = "must list at least one value"
        if problem is None:
            texts = [toml_literal(v) for v in values]
            twice = sorted({t for t in texts if texts.count(t) > 1})
            if twice:
                problem = f"lists {', '.join(twice)} more than once"
        if problem is not None:
            checker.add("axes", name, problem, line=line)
            continue
        axes.append(Axis(name, tuple(values)))
    return axes


def _check_sample(checker: Checker, raw: dict[str, Any], grid: set[str]) -> list[Axis]:
    if not raw:
        return []
    own = {
        "kind": Key(str, None, one_of(*_SAMPLE_KINDS)),
        "n": Key(int, None, lambda v: None if v > 0 else f"must be > 0, got {v!r}"),
        "seed": Key(int, 0, lambda v: None if v >= 0 else f"must be >= 0, got {v!r}"),
    }
    settings = checker.keys({k: v for k, v in raw.items() if k in own}, "sample", own)
    for key in ("kind", "n"):
        if settings.get(key) is None and key not in _keys_with_problems(checker, "sample"):
            checker.add("sample", key, "missing: this key is required")
    ranges: dict[str, tuple[float, float]] = {}
    for name, bounds in raw.items():
        if name in own:
            continue
        line = checker.lines.of("sample", name)
        problem = _name_problem(name)
        if problem is None and name in grid:
            problem = "is also an axis of [axes]: sweep a key one way"
        if problem is None and (not isinstance(bounds, list) or len(bounds) != 2):
            problem = f"must be a range [low, high], got {bounds!r}"
        if problem is None:
            problem = type_problem(bounds[0], float) or type_problem(bounds[1], float)
            if problem is None and not bounds[0] < bounds[1]:
                problem = f"low must be below high, got [{bounds[0]!r}, {bounds[1]!r}]"
        if problem is not None:
            checker.add("sample", name, problem, line=line)
            continue
        ranges[name] = (float(bounds[0]), float(bounds[1]))
    if not ranges and not _keys_with_problems(checker, "sample"):
        checker.add("sample", None, "no range to sample: add 'section.key' = [low, high]")
    if not ranges or settings.get("kind") is None or settings.get("n") is None:
        return []
    unit = _unit_samples(settings["kind"], settings["n"], len(ranges), settings["seed"])
    return [
        Axis(name, tuple(float(lo + (hi - lo) * u) for u in unit[:, j]))
        for j, (name, (lo, hi)) in enumerate(ranges.items())
    ]


def _unit_samples(kind: str, n: int, dims: int, seed: int) -> np.ndarray:
    """``n`` points in the unit cube of ``dims`` dimensions, reproducible from ``seed``."""
    if kind == "latin_hypercube":
        from scipy.stats import qmc

        return qmc.LatinHypercube(d=dims, rng=np.random.default_rng(seed)).random(n)
    return np.random.default_rng(seed).random((n, dims))


def _check_keys_against_base(checker: Checker, spec: SweepSpec) -> None:
    """A swept key the base scenario does not know is a problem of the spec."""
    from hilcan.scenario import scenario_from_text

    first = spec.parameters()[0]
    try:
        text = scenario_text(spec.base_text, spec.overrides(first))
        scenario_from_text(text, spec.base)
    except ConfigError as exc:
        for problem in exc.problems or [str(exc)]:
            for name in spec.parameter_names:
                section, key = name.split(".", 1)
                unknown = f"[{section}] {key}: unknown key" in problem
                if unknown or f"[{section}]: unknown section" in problem:
                    where = "axes" if name in {a.name for a in spec.axes} else "sample"
                    what = problem.split(": ", 2)[-1]
                    checker.add(
                        where,
                        name,
                        f"not a key of the base scenario {spec.base.name}: {what}",
                        line=checker.lines.of(where, name),
                    )


def _keys_with_problems(checker: Checker, section: str) -> set[str]:
    """The keys of ``section`` that already have a problem (label ``[section] key:``)."""
    found = set()
    for _, text in checker.problems:
        m = re.search(rf"\[{re.escape(section)}\] ([^:]+):", text)
        if m:
            found.add(m.group(1))
    return found


# ---------------------------------------------------------------------------- scenario text


def toml_literal(value: object) -> str:
    """``value`` as a TOML value (scalars, arrays, inline tables).

    Floats are written with :func:`repr`, so that they read back as the same float.
    """
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        text = repr(value)
        return text if any(c in text for c in ".en") else text + ".0"
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    if isinstance(value, dict):
        items = (
            f"{k if re.fullmatch(r'[A-Za-z0-9_-]+', k) else json.dumps(k)} = {toml_literal(v)}"
            for k, v in value.items()
        )
        return "{ " + ", ".join(items) + " }"
    raise ConfigError(f"cannot write {value!r} ({type(value).__name__}) as a TOML value")


def scenario_text(text: str, values: Mapping[str, Any]) -> str:
    """A scenario's TOML text with ``values`` written into it.

    Each ``"section.key"``: the line (or lines, for a value that spans several) where the
    section sets the key is replaced by ``key = value``; a key the section does not set is
    added right after its ``[section]`` line; a section the text does not have is added at
    the end. Comments and everything else stay as they are.

    Parameters
    ----------
    text : str
        The base scenario's TOML.
    values : mapping of str to object
        ``{"section.key": value}``.

    Returns
    -------
    str
        The run's scenario TOML.

    Raises
    ------
    ConfigError
        A value that cannot be written there (the section is set in a way this does not
        edit, e.g. as an inline table), found by reading the result back.
    """
    lines = text.splitlines()
    for name, value in values.items():
        section, key = name.split(".", 1)
        index = Lines("\n".join(lines))
        literal = toml_literal(value)
        at = index.of(section, key) - 1
        header = index.of(section) - 1
        key_re = re.compile(rf"^(\s*)(\"?{re.escape(key)}\"?)\s*=")
        is_header = re.match(
            rf"^\s*\[\s*\"?{re.escape(section)}\"?\s*\]", lines[header] if lines else ""
        )
        found = key_re.match(lines[at]) if at < len(lines) and at != header else None
        if found and is_header:
            end = at + 1  # a value spanning lines: up to where the key = value reads alone
            while end < len(lines):
                with contextlib.suppress(tomllib.TOMLDecodeError):
                    tomllib.loads("\n".join(lines[at:end]))
                    break
                end += 1
            lines[at:end] = [f"{found.group(1)}{found.group(2)} = {literal}"]
        elif is_header:
            lines.insert(header + 1, f"{key} = {literal}")
        else:
            lines += ["", f"[{section}]", f"{key} = {literal}"]
    out = "\n".join(lines) + "\n"
    try:
        data = tomllib.loads(out)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"cannot write {', '.join(values)} into the scenario: {exc}") from exc
    for name, value in values.items():
        section, key = name.split(".", 1)
        got = data.get(section, {}).get(key) if isinstance(data.get(section), dict) else None
        if toml_literal(got) != toml_literal(value):
            raise ConfigError(
                f"cannot write {name} = {toml_literal(value)} into the scenario "
                f"(it reads back as {got!r}): set [{section}] {key} on a line of its own"
            )
    return out


# ---------------------------------------------------------------------------- one run


@dataclass(frozen=True)
class RunTask:
    """One run of a sweep, as sent to a worker (plain data: it pickles for any engine)."""

    index: int
    parameters: tuple[tuple[str, Any], ...]
    base_path: str
    base_text: str
    duration_s: float | None
    metrics: tuple[str, ...]
    trace: str | None = None
    """Where to keep the run's trace, or None: the trace is deleted after the summary."""
    reuse_fmu: bool = True
    """Run on this worker's FMU instance, reset (:data:`WORKER_PLANTS`), not a new one."""


class ReusedPlants:
    """The FMU instances of one worker process, each reset and reused from run to run.

    :meth:`open` takes :class:`~plant_fmu.runtime.PlantInstance`'s arguments (it is the
    bridge's ``open_plant``): the first run of an FMU with given inputs and outputs makes
    an instance, later runs get it back reset (``fmi2Reset``, then set-up, the run's step
    and parameters, initialization: :meth:`PlantInstance.reset`), so the FMU is extracted,
    loaded and instantiated once per worker, not once per run. An instance is taken out
    while a run uses it (two runs at once in one process get one each); one that failed
    (an FMI error) or whose run raised is freed, and the next run makes a new one. Every
    instance is freed, and its extracted folder removed, when the process exits. The FMUs
    are extracted under :data:`FMU_ROOT` in a folder named after the process: a worker
    that is killed (Ray ends its workers so) cannot remove its own, so the folders of
    processes that are gone are removed when an instance is next made.
    """

    def __init__(self) -> None:
        self._idle: dict[tuple[Any, ...], Any] = {}
        self._folders: dict[int, Path] = {}  # id(plant) -> its extracted FMU
        self._root: Path | None = None
        self._lock = threading.Lock()
        self.made = 0
        """Instances made (a new one per FMU and after a failure)."""
        self.reused = 0
        """Runs that got an instance back, reset."""
        atexit.register(self.close)

    @contextlib.contextmanager
    def open(
        self,
        fmu: str | Path,
        step_s: float,
        inputs: Sequence[str],
        outputs: Sequence[str],
        parameters: Mapping[str, float | int | bool] | None = None,
        instance_name: str = "plant",
        start_time_s: float = 0.0,
    ) -> Iterator[Any]:
        """The run's plant: this worker's instance, reset, or a new one; see the class."""
        path = Path(fmu).resolve()
        stat = path.stat()  # a rebuilt FMU is another FMU
        key = (str(path), stat.st_mtime_ns, stat.st_size, tuple(inputs), tuple(outputs))
        key += (instance_name,)
        with self._lock:
            plant = self._idle.pop(key, None)
        if plant is not None:
            try:
                plant.reset(step_s, parameters, start_time_s)
                self.reused += 1
            except Exception:
                self._free(plant)
                raise
        else:
            plant = self._new(
                path, step_s, inputs, outputs, parameters, instance_name, start_time_s
            )
        try:
            yield plant
        except BaseException:
            self._free(plant)
            raise
        if not plant.alive or plant.failed:
            self._free(plant)
            return
        with self._lock:
            old = self._idle.pop(key, None)
            self._idle[key] = plant
        if old is not None:
            self._free(old)

    def _new(
        self,
        path: Path,
        step_s: float,
        inputs: Sequence[str],
        outputs: Sequence[str],
        parameters: Mapping[str, float | int | bool] | None,
        instance_name: str,
        start_time_s: float,
    ) -> Any:
        from fmpy import extract

        from plant_fmu.runtime import PlantInstance

        with self._lock:
            if self._root is None:
                FMU_ROOT.mkdir(parents=True, exist_ok=True)
                _remove_folders_of_gone_processes(FMU_ROOT)
                self._root = Path(tempfile.mkdtemp(prefix=f"pid-{os.getpid()}-", dir=FMU_ROOT))
            folder = Path(tempfile.mkdtemp(prefix="fmu-", dir=self._root))
        try:
            extract(path, unzipdir=folder)
            plant = PlantInstance(
                path, step_s, inputs, outputs, parameters, instance_name, start_time_s, folder
            )
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            raise
        self._folders[id(plant)] = folder
        self.made += 1
        return plant

    def _free(self, plant: Any) -> None:
        plant.close()
        folder = self._folders.pop(id(plant), None)
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)

    def idle(self) -> list[Any]:
        """The instances kept for the next runs (none is in use)."""
        with self._lock:
            return list(self._idle.values())

    def close(self) -> None:
        """Free every idle instance (at the process's exit)."""
        with self._lock:
            plants, self._idle = list(self._idle.values()), {}
        for plant in plants:
            self._free(plant)
        if self._root is not None and not self._folders:
            shutil.rmtree(self._root, ignore_errors=True)
            self._root = None


#: Where sweep workers extract the FMUs they reuse (one folder per user, in it one per
#: process, ``pid-<pid>-*``).
FMU_ROOT: Path = Path(tempfile.gettempdir()) / f"hilcan-sweep-fmus-{getattr(os, 'getuid', str)()}"


def _remove_folders_of_gone_processes(root: Path) -> None:
    """Remove the ``pid-<pid>-*`` folders under ``root`` of processes that are gone."""
    for folder in root.glob("pid-*"):
        try:
            pid = int(folder.name.split("-")[1])
        except (IndexError, ValueError):
            continue
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(folder, ignore_errors=True)
        except PermissionError:  # another user's live process
            continue


#: This process's reused FMU instances (a worker's, or the sweep's own process).
WORKER_PLANTS = ReusedPlants()


def run_task_scenario(task: RunTask) -> Scenario:
    """The scenario of one run: the base text with the run's values, checked.

    Raises
    ------
    ConfigError
        The run's scenario has problems (e.g. a gain it refuses).
    """
    from hilcan.scenario import scenario_from_text

    values = dict(task.parameters)
    if task.duration_s is not None:
        values = {"run.duration_s": task.duration_s, **values}
    return scenario_from_text(scenario_text(task.base_text, values), Path(task.base_path))


def run_one(task: RunTask) -> dict[str, Any]:
    """One lockstep run as ``hilcan run`` makes it, as one row of the results table.

    The run's scenario (:func:`run_task_scenario`) runs in this process as an embedded run
    (:func:`hilcan.launcher.run`), on this process's FMU instance reset
    (:data:`WORKER_PLANTS`, unless the task says otherwise) and with the nodes' traces
    written from a thread (no writer process to start per run), its trace is summarised
    (:func:`hilcan.summary.summarise`, plus :data:`TRACE_METRICS` when asked for), and the
    trace is deleted unless the task keeps it. Any error of the run is the row's.

    Parameters
    ----------
    task : RunTask
        The run.

    Returns
    -------
    dict
        ``run``, the parameters, ``status`` (``"ok"`` or ``"error"``), ``error`` (the
        problem text, ``""`` when ok), ``wall_s`` (the run's own time in the worker, s),
        ``trace`` (its path when kept, else ``""``) and the metrics.
    """
    from can_bridge.bus import BusConfig
    from can_bridge.trace import TraceReader
    from hilcan import launcher
    from hilcan.summary import summarise

    t0 = time.monotonic()
    row: dict[str, Any] = {"run": task.index, **dict(task.parameters)}
    row |= {"status": "ok", "error": "", "wall_s": math.nan, "trace": ""}
    try:
        scenario = run_task_scenario(task)
        with tempfile.TemporaryDirectory(prefix="hilcan-sweep-") as tmp:
            out = Path(task.trace) if task.trace else Path(tmp) / f"run-{task.index:04d}.mcap"
            result = launcher.run(
                scenario,
                BusConfig(interface="virtual"),
                out,
                show_progress=False,
                say=log.debug,
                open_plant=WORKER_PLANTS.open if task.reuse_fmu else None,
                trace_writer="thread",  # no writer process to start for each run
            )
            summary = summarise(result.trace)
            wanted = [m for m in task.metrics if m in TRACE_METRICS]
            if wanted:
                summary |= trace_metrics(TraceReader(result.trace))
        row |= pick_metrics(summary, task.metrics)
        row["trace"] = task.trace or ""
    except ConfigError as exc:  # the run's scenario refused: every problem, one line
        row |= {"status": "error", "error": "; ".join(exc.problems)}
    except HilcanError as exc:
        row |= {"status": "error", "error": " ".join(str(exc).split())}
    except Exception as exc:  # a bug in one run is that run's row, never the sweep's end
        log.debug("run %d failed", task.index, exc_info=True)
        row |= {"status": "error", "error": f"{type(exc).__name__}: {exc}"}
    row["wall_s"] = time.monotonic() - t0
    return row


def pick_metrics(summary: Mapping[str, Any], names: Sequence[str]) -> dict[str, Any]:
    """The metrics of a row: ``names`` (a missing one is None), or every numeric one.

    A non-numeric value asked for by name is kept as JSON text.
    """
    if not names:
        return {k: v for k, v in summary.items() if _is_number(v)}
    out = {}
    for name in names:
        value = summary.get(name)
        if value is None or _is_number(value) or isinstance(value, str):
            out[name] = value
        else:
            out[name] = json.dumps(value, default=str)
    return out


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


# ---------------------------------------------------------------------------- trace metrics

#: Share of the run, at its end, in which the oscillation is measured.
OSCILLATION_TAIL = 0.4
#: The oscillation is at rest below this RMS, m (a micrometre: quantisation-level chatter).
REST_FLOOR_M = 1e-6
#: Growth of the RMS from the first to the second half of the tail above which an
#: oscillation grows, and below whose inverse it decays (a limit cycle's RMS, measured
#: over windows of a few of its periods, wanders by some 10 % either way).
GROWTH_LIMIT = 1.25


def classify_oscillation(t_s: np.ndarray, x: np.ndarray) -> dict[str, Any]:
    """Settling, sustained or growing oscillation, from a signal's last part.

    The last :data:`OSCILLATION_TAIL` of the run's time is split into two halves; in each,
    a straight line is fitted (least squares) and the RMS of what is left is the size of
    the oscillation. The growth is the second half's RMS over the first's. Classes:

    - ``"settling"``: at rest in the second half (RMS below :data:`REST_FLOOR_M`), or
      decaying (growth < 1 / :data:`GROWTH_LIMIT`);
    - ``"growing"``: growth > :data:`GROWTH_LIMIT`;
    - ``"sustained"``: in between: an oscillation that neither decays nor grows (a limit
      cycle, e.g. the valve at its stops).

    Parameters
    ----------
    t_s : ndarray
        Times, s.
    x : ndarray
        The signal (the plant's extension, m).

    Returns
    -------
    dict
        ``"stability"`` (the class), ``"oscillation growth"`` and ``"oscillation rms m"``
        (the second half's RMS).
    """
    ok = np.isfinite(x) & np.isfinite(t_s)
    t_s, x = np.asarray(t_s, dtype=float)[ok], np.asarray(x, dtype=float)[ok]
    if len(t_s) < 16:
        nan = math.nan
        return {"stability": "unknown", "oscillation growth": nan, "oscillation rms m": nan}
    t_end = float(t_s[-1])
    t_start = t_end - OSCILLATION_TAIL * (t_end - float(t_s[0]))
    t_mid = 0.5 * (t_start + t_end)

    def rms(mask: np.ndarray) -> float:
        tt, xx = t_s[mask] - t_s[mask][0], x[mask]
        fit = np.polyval(np.polyfit(tt, xx, 1), tt)
        return float(np.sqrt(np.mean((xx - fit) ** 2)))

    early = rms((t_s >= t_start) & (t_s < t_mid))
    late = rms(t_s >= t_mid)
    growth = late / early if early > 0 else (math.inf if late > 0 else 1.0)
    if late < REST_FLOOR_M or growth < 1.0 / GROWTH_LIMIT:
        kind = "settling"
    elif growth > GROWTH_LIMIT:
        kind = "growing"
    else:
        kind = "sustained"
    return {"stability": kind, "oscillation growth": growth, "oscillation rms m": late}


def trace_metrics(reader: TraceReader) -> dict[str, Any]:
    """The sweep's own metrics of a run, from its trace: :func:`classify_oscillation` of
    the plant's extension (``/plant/truth`` ``extension_m``); empty for a plant without one."""
    from can_bridge.trace import TRUTH_TOPIC

    topics = reader.topics()
    if not topics.get(TRUTH_TOPIC):
        return {}
    try:
        t_s, x = reader.series(TRUTH_TOPIC, "extension_m")
    except (KeyError, HilcanError):
        return {}
    t = np.asarray(t_s, dtype=float)
    return classify_oscillation(t - t[0] if t.size else t, np.asarray(x, dtype=float))


#: The metrics a sweep adds to the run summary (computed from the trace, when named).
TRACE_METRICS = ("stability", "oscillation growth", "oscillation rms m")


# ---------------------------------------------------------------------------- engines


def _worker_init() -> None:
    """In a pool worker: Ctrl-C is the sweep's to handle (it lets running runs finish)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class Engine:
    """Where runs execute: submit a task, wait for any to finish, cancel, close.

    Subclasses import their engine's package only when made.
    """

    name = "?"

    def capacity(self) -> int:
        """How many runs execute at once."""
        raise NotImplementedError

    def describe(self) -> str:
        raise NotImplementedError

    def submit(self, task: RunTask) -> Any:
        raise NotImplementedError

    def wait(self, handles: set[Any], timeout_s: float) -> list[tuple[Any, dict[str, Any]]]:
        """The handles that finished within ``timeout_s``, with their rows."""
        raise NotImplementedError

    def abandon(self) -> None:
        """Stop the running runs too (a second Ctrl-C)."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PoolEngine(Engine):
    """A local :class:`concurrent.futures.ProcessPoolExecutor` (spawn start method).

    Parameters
    ----------
    workers : int
        Worker processes.
    recycle_after : int
        A worker is replaced after this many runs (``max_tasks_per_child``).
    """

    name = "pool"

    def __init__(self, workers: int, recycle_after: int) -> None:
        from concurrent.futures import ProcessPoolExecutor

        self.workers = workers
        self.recycle_after = recycle_after
        self._new = lambda: ProcessPoolExecutor(
            max_workers=workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_worker_init,
            max_tasks_per_child=recycle_after,
        )
        self._executor = self._new()

    def capacity(self) -> int:
        return self.workers

    def describe(self) -> str:
        return (
            f"a local process pool ({self.workers} worker{'s' if self.workers > 1 else ''}, "
            f"recycled after {self.recycle_after} runs)"
        )

    def submit(self, task: RunTask) -> Any:
        from concurrent.futures.process import BrokenProcessPool

        try:
            return self._executor.submit(run_one, task)
        except BrokenProcessPool:  # a worker died (its runs are error rows): a new pool
            self._executor.shutdown(wait=True)
            self._executor = self._new()
            return self._executor.submit(run_one, task)

    def wait(self, handles: set[Any], timeout_s: float) -> list[tuple[Any, dict[str, Any]]]:
        from concurrent.futures import FIRST_COMPLETED
        from concurrent.futures import wait as wait_futures

        done, _ = wait_futures(handles, timeout=timeout_s, return_when=FIRST_COMPLETED)
        return [(f, _row_or_error(f.result)) for f in done]

    def abandon(self) -> None:
        for child in multiprocessing.active_children():  # this pool's workers
            child.terminate()

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)


def _row_or_error(get: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """A finished run's row; a run whose worker died is an error row (``run`` unknown here:
    the scheduler fills in its task)."""
    try:
        return get()
    except Exception as exc:  # the worker died or the engine lost the task: this row's error
        return {"status": "error", "error": f"the run's worker failed: {type(exc).__name__}: {exc}"}


class DaskEngine(Engine):
    """dask.distributed: the cluster at ``address``, else a :class:`LocalCluster` of
    ``workers`` processes with one thread each (a run is GIL-bound)."""

    name = "dask"

    def __init__(self, address: str | None, workers: int) -> None:
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError as exc:
            raise ConfigError(
                "--engine dask needs dask.distributed: pip install 'hilcan[dask]'"
            ) from exc
        self.address = address
        self._cluster = None
        if address:
            self._client = Client(address)
        else:
            # its scheduler runs in this process: it logs at hilcan's level (-v, --debug)
            logging.getLogger("distributed").setLevel(logging.getLogger().getEffectiveLevel())
            self._cluster = LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address=None,
                silence_logs=logging.WARNING,
            )
            self._client = Client(self._cluster)

    def capacity(self) -> int:
        return max(1, sum(self._client.nthreads().values()))

    def describe(self) -> str:
        where = self.address or "a local Dask cluster"
        return f"{where} (dask.distributed, {self.capacity()} threads)"

    def submit(self, task: RunTask) -> Any:
        return self._client.submit(run_one, task, pure=False)

    def wait(self, handles: set[Any], timeout_s: float) -> list[tuple[Any, dict[str, Any]]]:
        from dask.distributed import wait as dask_wait

        try:
            done, _ = dask_wait(list(handles), timeout=timeout_s, return_when="FIRST_COMPLETED")
        except TimeoutError:
            return []
        return [(f, _row_or_error(f.result)) for f in done]

    def abandon(self) -> None:
        self.close()

    def close(self) -> None:
        with contextlib.suppress(Exception):  # closing after an abandon
            self._client.close()
        if self._cluster is not None:
            with contextlib.suppress(Exception):
                self._cluster.close()


class RayEngine(Engine):
    """Ray: the cluster at ``address`` (``ray.init(address=...)``), else a local Ray
    of ``workers`` CPUs on the loopback address."""

    name = "ray"

    def __init__(self, address: str | None, workers: int) -> None:
        try:
            import ray
        except ImportError as exc:
            raise ConfigError("--engine ray needs Ray: pip install 'hilcan[ray]'") from exc
        self._ray = ray
        self.address = address
        if address:
            ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
        else:
            ray.init(
                num_cpus=workers,
                include_dashboard=False,
                log_to_driver=False,
                logging_level=logging.WARNING,
                _node_ip_address="127.0.0.1",
            )
        self._remote = ray.remote(num_cpus=1, max_retries=0)(run_one)

    def capacity(self) -> int:
        return max(1, int(self._ray.cluster_resources().get("CPU", 1)))

    def describe(self) -> str:
        return f"{self.address or 'a local Ray'} (ray, {self.capacity()} CPUs)"

    def submit(self, task: RunTask) -> Any:
        return self._remote.remote(task)

    def wait(self, handles: set[Any], timeout_s: float) -> list[tuple[Any, dict[str, Any]]]:
        ready, _ = self._ray.wait(list(handles), num_returns=1, timeout=timeout_s)
        return [(r, _row_or_error(lambda r=r: self._ray.get(r))) for r in ready]

    def abandon(self) -> None:
        self.close()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._ray.shutdown()


#: The engines ``--engine`` names.
ENGINES = ("pool", "dask", "ray")

#: Runs after which a pool worker (with its FMU instance) is replaced. A worker's start
#: (spawn, imports) took 0.8 s here, so recycling costs 1.6 ms a run at 500, against
#: some 160 ms for a short run; a worker's memory grew by 7 KiB a run (3.5 MiB by then).
RECYCLE_AFTER = 500


def make_engine(
    name: str,
    workers: int | None = None,
    address: str | None = None,
    recycle_after: int = RECYCLE_AFTER,
) -> Engine:
    """The engine ``name`` of :data:`ENGINES`.

    Parameters
    ----------
    name : str
        ``"pool"``, ``"dask"`` or ``"ray"``.
    workers : int, optional
        Local workers (default ``os.cpu_count()``); not used with an ``address``.
    address : str, optional
        An existing Dask scheduler (``tcp://host:8786``) or Ray cluster (``ray://host:10001``,
        ``auto``).
    recycle_after : int
        Pool only: runs per worker process before it is replaced (:data:`RECYCLE_AFTER`).

    Raises
    ------
    ConfigError
        An unknown engine, an address for the pool, or the engine's package missing.
    """
    n = workers or os.cpu_count() or 1
    if name == "pool":
        if address:
            raise ConfigError("--address is for --engine dask or ray; the pool is local")
        return PoolEngine(n, recycle_after)
    if name == "dask":
        return DaskEngine(address, n)
    if name == "ray":
        return RayEngine(address, n)
    raise ConfigError(f"unknown engine {name!r}; known: {', '.join(ENGINES)}")


# ---------------------------------------------------------------------------- the table


def cell_text(value: object) -> str:
    """A parameter value as text, the same from a task, a JSON row, Parquet or CSV."""
    if isinstance(value, str):
        return value
    if isinstance(value, float) and value.is_integer() and abs(value) < 2**53:
        return repr(value)
    return toml_literal(value)


def _parameter_key(row: Mapping[str, Any], names: Sequence[str]) -> tuple[str, ...]:
    return tuple(cell_text(_from_cell(row.get(n))) for n in names)


def _from_cell(value: object) -> object:
    """A CSV cell read back as a number when it is one."""
    if isinstance(value, str):
        for kind in (int, float):
            with contextlib.suppress(ValueError):
                return kind(value)
        if value in ("true", "false"):
            return value == "true"
    return value


class ResultsTable:
    """The results of one sweep: a journal of rows and the table made from it.

    Rows are appended to ``rows.jsonl`` in ``folder`` as runs finish (one JSON object a
    line, flushed); :meth:`write` makes the table, ``results.parquet`` (pyarrow) or
    ``results.csv``, with the columns ``run``, the parameters, ``status``, ``error``,
    ``wall_s``, ``trace`` and the metrics, rows in run order.

    Parameters
    ----------
    folder : Path
        The sweep's folder.
    parameter_names : sequence of str
        The parameter columns.
    fmt : str, optional
        ``"parquet"`` or ``"csv"``; default Parquet when pyarrow imports.
    """

    def __init__(
        self, folder: Path, parameter_names: Sequence[str], fmt: str | None = None
    ) -> None:
        self.folder = Path(folder)
        self.parameter_names = tuple(parameter_names)
        self.fmt = fmt or ("parquet" if _has_pyarrow() else "csv")
        if self.fmt == "parquet" and not _has_pyarrow():
            raise ConfigError("--format parquet needs pyarrow: pip install 'hilcan[parquet]'")
        self.journal = self.folder / "rows.jsonl"
        self.path = self.folder / f"results.{self.fmt}"
        self._stream: TextIO | None = None

    def rows(self) -> list[dict[str, Any]]:
        """The rows so far: the journal's, else the table's; one per parameter values
        (the latest), in run order."""
        found: list[dict[str, Any]] = []
        if self.journal.is_file():
            for line in self.journal.read_text(encoding="utf-8").splitlines():
                with contextlib.suppress(json.JSONDecodeError):  # a line cut by a kill
                    found.append(json.loads(line))
        else:
            for other in (self.folder / "results.parquet", self.folder / "results.csv"):
                if other.is_file():
                    found = read_table(other)
                    break
        latest = {self.key(r): r for r in found}  # a run again (--retry-failed): its last row
        return sorted(latest.values(), key=lambda r: int(r["run"]))

    def exists(self) -> bool:
        return self.journal.is_file() or any(
            (self.folder / f"results.{f}").is_file() for f in ("parquet", "csv")
        )

    def done(self, rows: Iterable[Mapping[str, Any]]) -> set[tuple[str, ...]]:
        """The parameter values of ``rows`` (the key ``--resume`` matches on)."""
        return {_parameter_key(r, self.parameter_names) for r in rows}

    def key(self, parameters: Mapping[str, Any]) -> tuple[str, ...]:
        return _parameter_key(parameters, self.parameter_names)

    def start(self, fresh: bool) -> None:
        """Open the journal for appending (``fresh``: empty it and drop an old table)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        if fresh:
            for old in (self.journal, self.folder / "results.parquet", self.folder / "results.csv"):
                old.unlink(missing_ok=True)
        elif not self.journal.is_file():  # resuming from a table alone: journal it first
            rows = self.rows()
            with self.journal.open("w", encoding="utf-8") as f:
                f.writelines(json.dumps(r, default=str) + "\n" for r in rows)
        self._stream = self.journal.open("a", encoding="utf-8")

    def append(self, row: Mapping[str, Any]) -> None:
        """One finished run, on disk at once."""
        assert self._stream is not None
        self._stream.write(json.dumps(row, default=str) + "\n")
        self._stream.flush()
        os.fsync(self._stream.fileno())

    def write(self) -> Path:
        """The table from the journal (Parquet or CSV), rows in run order."""
        if self._stream is not None:
            self._stream.close()
            self._stream = None
        rows = self.rows()
        columns = self.columns(rows)
        self.folder.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        if self.fmt == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            table = pa.table({c: _arrow_column(pa, [r.get(c) for r in rows]) for c in columns})
            pq.write_table(table, tmp)
        else:
            with tmp.open("w", encoding="utf-8", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
                writer.writeheader()
                for r in rows:
                    writer.writerow({c: _csv_cell(r.get(c)) for c in columns})
        tmp.replace(self.path)
        return self.path

    def columns(self, rows: Sequence[Mapping[str, Any]]) -> list[str]:
        fixed = ["run", *self.parameter_names, "status", "error", "wall_s", "trace"]
        metrics = dict.fromkeys(k for r in rows for k in r if k not in fixed)
        return [*fixed, *metrics]


def _has_pyarrow() -> bool:
    try:
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return True


def _csv_cell(value: object) -> object:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return value


def _arrow_column(pa: Any, values: list[Any]) -> Any:
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present):
        return pa.array(values, type=pa.bool_())
    if present and all(_is_number(v) for v in present):
        if all(isinstance(v, int) for v in present):
            return pa.array(values, type=pa.int64())
        return pa.array([None if v is None else float(v) for v in values], type=pa.float64())
    return pa.array([None if v is None else str(v) for v in values], type=pa.string())


def read_table(path: Path) -> list[dict[str, Any]]:
    """The rows of a results table (Parquet or CSV), values as Python objects.

    CSV cells that read as numbers are numbers; an empty cell is None.
    """
    path = Path(path)
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        return pq.read_table(path).to_pylist()
    with path.open(encoding="utf-8", newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for r in rows:
        out.append(
            {
                k: v if k in ("status", "error", "trace") else None if v == "" else _from_cell(v)
                for k, v in r.items()
            }
        )
    return out


# ---------------------------------------------------------------------------- the sweep


@dataclass
class SweepReport:
    """What a sweep did."""

    spec: SweepSpec
    engine: str
    table: Path
    total: int
    skipped: int
    ok: int = 0
    failed: int = 0
    interrupted: bool = False
    wall_s: float = 0.0
    run_s: float = 0.0
    """Sum of the runs' own times (in the workers), s."""
    rows: list[dict[str, Any]] = field(default_factory=list)

    @property
    def ran(self) -> int:
        return self.ok + self.failed

    def lines(self) -> list[str]:
        """The short report printed after a sweep."""
        spec = self.spec
        state = " (interrupted)" if self.interrupted else ""
        lines = [
            f"sweep {spec.name}{state}: {self.ran} of {self.total} runs on {self.engine}: "
            f"{self.ok} ok, {self.failed} failed"
            + (f" ({self.skipped} already done, skipped)" if self.skipped else "")
        ]
        ok_rows = [r for r in self.rows if r.get("status") == "ok"]
        metric = next(
            (
                m
                for m in (spec.metrics or [k for r in ok_rows for k in r])
                if m not in FIXED_COLUMNS
                and m not in spec.parameter_names
                and any(_is_number(r.get(m)) and math.isfinite(r[m]) for r in ok_rows)
            ),
            None,
        )
        if metric is not None:
            scored = [r for r in ok_rows if _is_number(r.get(metric)) and math.isfinite(r[metric])]
            low = min(scored, key=lambda r: r[metric])
            high = max(scored, key=lambda r: r[metric])
            best, worst = (low, high) if spec.best == "min" else (high, low)
            for label, r in (("best", best), ("worst", worst)):
                values = ", ".join(f"{n} = {cell_text(r.get(n))}" for n in spec.parameter_names)
                lines.append(f"{label} {metric}: {r[metric]:.6g} (run {r['run']}: {values})")
        for r in [r for r in self.rows if r.get("status") == "error"][:3]:
            lines.append(f"failed run {r['run']}: {str(r.get('error'))[:300]}")
        rate = self.ran / self.wall_s if self.wall_s > 0 else math.nan
        lines.append(f"wall time {self.wall_s:.1f} s, {rate:.2f} runs/s")
        lines.append(f"table: {self.table}")
        return lines


class SweepProgress:
    """``progress(done, total, failed)`` on stderr: a live line on a terminal (at most every
    ``interval_s``), else a line per 10 % of the runs; with the ETA from the rate so far."""

    def __init__(self, stream: TextIO | None = None, interval_s: float = 0.5) -> None:
        self.total = 0
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self.interval_s = interval_s
        self._t0 = time.monotonic()
        self._next = 0.0
        self._last_decile = -1

    def __call__(self, done: int, total: int, failed: int) -> None:
        self.total = total
        now = time.monotonic()
        frac = done / self.total if self.total else 1.0
        rate = done / max(now - self._t0, 1e-9)
        left = (self.total - done) / rate if rate > 0 else math.inf
        eta = "?" if not math.isfinite(left) else time.strftime("%H:%M:%S", time.gmtime(left))
        text = (
            f"sweep: {done}/{self.total} runs ({frac:4.0%}), {failed} failed, "
            f"{rate:.2f} runs/s, ETA {eta}"
        )
        if self.tty:
            if now < self._next and done < self.total:
                return
            self._next = now + self.interval_s
            self.stream.write(f"\r{text} " + ("\n" if done >= self.total else ""))
        else:
            decile = int(frac * 10)
            if decile <= self._last_decile:
                return
            self._last_decile = decile
            self.stream.write(text + "\n")
        self.stream.flush()


def tasks_of(spec: SweepSpec, folder: Path, reuse_fmu: bool = True) -> list[RunTask]:
    """The runs of a sweep, in run order (traces under ``folder/traces`` when kept;
    ``reuse_fmu``: each on its worker's FMU instance, reset, see :class:`ReusedPlants`)."""
    out = []
    for index, parameters in enumerate(spec.parameters()):
        trace = str((folder / "traces" / f"run-{index:04d}.mcap").resolve())
        out.append(
            RunTask(
                index=index,
                parameters=tuple(parameters.items()),
                base_path=str(spec.base),
                base_text=spec.base_text,
                duration_s=spec.duration_s,
                metrics=spec.metrics,
                trace=trace if spec.keep_traces else None,
                reuse_fmu=reuse_fmu,
            )
        )
    return out


def run_sweep(
    spec: SweepSpec,
    engine: Engine,
    table: ResultsTable,
    *,
    resume: bool = False,
    retry_failed: bool = False,
    progress: Callable[[int, int, int], object] | None = None,
    say: Callable[[str], object] = log.info,
    reuse_fmu: bool = True,
) -> SweepReport:
    """Run every run of ``spec`` on ``engine``, each row appended to ``table`` as it finishes.

    At most ``engine.capacity()`` runs are out at once (each engine starts them at once),
    so that Ctrl-C has nothing queued to lose: the first Ctrl-C stops submitting and waits
    for the runs in progress (their rows are kept); a second abandons them. The table is
    written in the end either way.

    Parameters
    ----------
    spec : SweepSpec
        The sweep.
    engine : Engine
        Where runs execute (:func:`make_engine`).
    table : ResultsTable
        Where rows go.
    resume : bool
        Skip the runs whose parameter values the table already has.
    retry_failed : bool
        With ``resume``: run again the runs whose rows are errors.
    progress : callable, optional
        ``progress(done, total, failed)`` after each row, of the runs to do
        (:class:`SweepProgress`).
    say : callable
        One-line notices.
    reuse_fmu : bool
        Run on each worker's FMU instance, reset between runs (:class:`ReusedPlants`);
        False: a new instance for every run.

    Returns
    -------
    SweepReport
        Counts, times, and the table's rows.
    """
    tasks = tasks_of(spec, table.folder, reuse_fmu)
    old = table.rows() if resume else []
    done = table.done(r for r in old if not retry_failed or r.get("status") == "ok")
    todo = [t for t in tasks if table.key(dict(t.parameters)) not in done]
    report = SweepReport(spec, engine.describe(), table.path, len(tasks), len(tasks) - len(todo))
    table.start(fresh=not resume)
    t0 = time.monotonic()
    out: dict[Any, RunTask] = {}
    queue = iter(todo)
    stopping = False

    def fill() -> None:
        while not stopping and len(out) < engine.capacity():
            task = next(queue, None)
            if task is None:
                return
            out[engine.submit(task)] = task

    def record(handle: Any, row: dict[str, Any]) -> None:
        task = out.pop(handle)
        if "run" not in row:  # the worker died: the row of its task
            row = {"run": task.index, **dict(task.parameters), **row, "wall_s": math.nan}
            row.setdefault("trace", "")
        table.append(row)
        if row.get("status") == "ok":
            report.ok += 1
        else:
            report.failed += 1
        wall = row.get("wall_s")
        if _is_number(wall) and math.isfinite(wall):
            report.run_s += wall
        if progress is not None:
            progress(report.ran, len(todo), report.failed)

    try:
        fill()
        while out:
            try:
                for handle, row in engine.wait(set(out), 0.5):
                    record(handle, row)
                fill()
            except KeyboardInterrupt:
                if stopping:
                    say("abandoning the runs in progress")
                    engine.abandon()
                    break
                stopping = report.interrupted = True  # nothing is queued: out <= capacity
                say(
                    f"stopping: waiting for the {len(out)} runs in progress "
                    "(Ctrl-C again to abandon them); the rows so far are kept"
                )
    finally:
        report.wall_s = time.monotonic() - t0
        report.table = table.write()
        report.rows = table.rows()
    return report


# ---------------------------------------------------------------------------- the figure

#: Colours of the stability classes in the map.
STABILITY_COLOURS = {
    "settling": "#2ca02c",
    "sustained": "#ff7f0e",
    "growing": "#d62728",
    "error": "#7f7f7f",
    "unknown": "#bbbbbb",
}


def draw_stability_map(
    rows: Sequence[Mapping[str, Any]],
    x: str,
    y: str,
    boundary: np.ndarray | None = None,
    title: str = "",
    boundary_label: str = "stability boundary",
) -> Figure:
    """The stability map of a sweep over two keys: one cell per run, coloured by class
    and labelled with its oscillation growth.

    Parameters
    ----------
    rows : sequence of mapping
        The sweep's rows, with ``x``, ``y`` and ``stability`` (:func:`classify_oscillation`);
        a failed run is drawn as ``"error"``.
    x, y : str
        The keys on the horizontal and vertical axes (log scales when the values span
        more than a decade).
    boundary : ndarray, optional
        Points ``(x, y)`` of a stability boundary in the same units, drawn over the map
        (the Nyquist boundary of ``hilcan analyze stability``: :func:`stability_boundary`).
    title : str
        The figure's title.
    boundary_label : str
        The boundary's entry in the legend.

    Returns
    -------
    matplotlib.figure.Figure
        Made without pyplot (render with :func:`can_bridge.trace.plots.save_png`).
    """
    from matplotlib.patches import Patch

    from can_bridge.trace.plots import new_figure

    fig, (ax,) = new_figure(1)
    fig.set_size_inches(7.0, 5.5)
    xs = sorted({float(r[x]) for r in rows})
    ys = sorted({float(r[y]) for r in rows})
    grid = np.full((len(ys), len(xs)), -1)
    kinds = list(STABILITY_COLOURS)
    for r in rows:
        kind = r.get("stability") if r.get("status") == "ok" else "error"
        kind = kind if kind in STABILITY_COLOURS else "unknown"
        grid[ys.index(float(r[y])), xs.index(float(r[x]))] = kinds.index(kind)
    from matplotlib.colors import ListedColormap

    cmap = ListedColormap(["white", *STABILITY_COLOURS.values()])
    ax.pcolormesh(
        _edges(xs), _edges(ys), grid + 1, cmap=cmap, vmin=0, vmax=len(kinds), shading="flat"
    )
    for axis, values in ((ax.set_xscale, xs), (ax.set_yscale, ys)):
        if len(values) > 1 and values[0] > 0 and values[-1] / values[0] > 10:
            axis("log")
    if boundary is not None and len(boundary):
        b = np.asarray(boundary, dtype=float)
        ax.plot(b[:, 0], b[:, 1], "k-", lw=2)
    for r in rows:  # each cell's growth (see classify_oscillation)
        g = r.get("oscillation growth")
        if r.get("status") == "ok" and _is_number(g) and math.isfinite(g):
            cx = _centre(_edges(xs), xs.index(float(r[x])))
            cy = _centre(_edges(ys), ys.index(float(r[y])))
            ax.text(cx, cy, f"{g:.2f}", ha="center", va="center", fontsize=7)
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.grid(False)
    present = {k for k in kinds if (grid == kinds.index(k)).any()}
    handles: list[Any] = [
        Patch(color=c, label=k) for k, c in STABILITY_COLOURS.items() if k in present
    ]
    if boundary is not None and len(boundary):
        from matplotlib.lines import Line2D

        handles.append(Line2D([], [], color="k", lw=2, label=boundary_label))
    ax.legend(handles=handles, loc="upper left", fontsize=8)
    fig.suptitle(title or "stability map")
    return fig


#: The sweep keys the loop of eq 10 (``hilcan analyze stability``) is drawn over: the
#: environment's stiffness, on the horizontal axis of the boundary.
BOUNDARY_X = "plant.rope_stiffness_N_m"


def stability_boundary(
    spec: SweepSpec,
    y: str,
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    n: int = 25,
) -> np.ndarray:
    """The Nyquist stability boundary of ``hilcan analyze stability`` over K_e and ``y``.

    For each of ``n`` values of ``y`` (log-spaced over a positive ``y_range``), the scenario of the
    sweep's base with that value (and the spec's other settings) gives the loop of eq 10
    (:func:`hilcan.commands.analyze.loop_parameters`, the sampled loop with the paper's
    pole); K_e (``plant.rope_stiffness_N_m``, which the loop takes as it is) is scanned over
    ``x_range`` on a log grid, and the first change from stable to unstable is found by
    bisection on the closed-loop poles to 0.5 %; the Nyquist verdict
    (:func:`controller.stability.analyse`: encirclements of -1, checked against the poles)
    must be stable just below the point and unstable just above it, else the point is
    left out (with a warning).

    Parameters
    ----------
    spec : SweepSpec
        The sweep (its base scenario must be one ``hilcan analyze stability`` takes).
    y : str
        The key on the vertical axis, e.g. ``"controller.k_d_n_per_m"`` or
        ``"controller.m_d_kg"``.
    x_range, y_range : tuple of float
        The K_e range (N/m) to search, and the range of ``y``.
    n : int
        Values of ``y``.

    Returns
    -------
    ndarray
        ``(K_e, y)`` points, shape ``(m, 2)``: one per value of ``y`` where the loop turns
        unstable inside ``x_range`` (``m <= n``).

    Raises
    ------
    ConfigError
        The base scenario is not one the analysis takes (another plant, position mode).
    """
    import dataclasses

    from controller.stability import analyse, discrete_loop
    from hilcan.commands.analyze import loop_parameters
    from hilcan.scenario import scenario_from_text

    def stable_by_poles(q: Any) -> bool:
        loop = discrete_loop(q)
        return loop.unstable(loop.closed_loop_poles) == 0

    first = spec.parameters()[0]
    x_grid = np.geomspace(x_range[0], x_range[1], 33)
    spaced = np.geomspace if y_range[0] > 0 else np.linspace
    points = []
    for value in spaced(y_range[0], y_range[1], n):
        values = {**spec.overrides(first), y: float(value)}
        scenario = scenario_from_text(scenario_text(spec.base_text, values), spec.base)
        p = loop_parameters(scenario)
        at = [stable_by_poles(dataclasses.replace(p, k_e_n_per_m=float(k))) for k in x_grid]
        turn = next((i for i in range(1, len(at)) if at[i - 1] and not at[i]), None)
        if turn is None:
            continue
        lo, hi = float(x_grid[turn - 1]), float(x_grid[turn])
        while hi / lo > 1.005:
            mid = math.sqrt(lo * hi)
            if stable_by_poles(dataclasses.replace(p, k_e_n_per_m=mid)):
                lo = mid
            else:
                hi = mid
        below = analyse(dataclasses.replace(p, k_e_n_per_m=lo))
        above = analyse(dataclasses.replace(p, k_e_n_per_m=hi))
        if not (below.stable and below.consistent and above.consistent) or above.stable:
            log.warning("the Nyquist verdict and the poles disagree at %s = %g", y, value)
            continue
        points.append((math.sqrt(lo * hi), float(value)))
    return np.array(points, dtype=float).reshape(-1, 2)


def save_stability_map(
    spec: SweepSpec,
    rows: Sequence[Mapping[str, Any]],
    folder: Path,
    say: Callable[[str], object] = log.info,
    boundary_points: int = 25,
) -> Path:
    """The stability map of a finished sweep as ``folder/<name>.png``, over its first two
    keys, with the Nyquist boundary of ``hilcan analyze stability`` overlaid when the
    horizontal key is :data:`BOUNDARY_X` and the base scenario is one the analysis takes
    (its points also in ``folder/nyquist-boundary.csv``).

    Parameters
    ----------
    spec : SweepSpec
        The sweep (two keys or more).
    rows : sequence of mapping
        Its rows.
    folder : Path
        Where the figure goes.
    say : callable
        One-line notices (why there is no boundary).
    boundary_points : int
        Points of the boundary (:func:`stability_boundary`).

    Returns
    -------
    Path
        The PNG.
    """
    from can_bridge.trace.plots import save_png

    x, y = spec.parameter_names[:2]
    boundary = None
    if x == BOUNDARY_X:
        xs = sorted({float(r[x]) for r in rows})
        ys = sorted({float(r[y]) for r in rows})
        x_edges, y_edges = _edges(xs), _edges(ys)
        try:
            boundary = stability_boundary(
                spec,
                y,
                (float(x_edges[0]), float(x_edges[-1])),
                (float(y_edges[0]), float(y_edges[-1])),
                boundary_points,
            )
        except ConfigError as exc:
            say(f"no Nyquist boundary on the map: {'; '.join(exc.problems) or exc}")
        else:
            with (folder / "nyquist-boundary.csv").open("w", encoding="utf-8") as f:
                f.write(f"{x},{y}\n")
                f.writelines(f"{float(bx)!r},{float(by)!r}\n" for bx, by in boundary)
            if not len(boundary):
                say("the Nyquist boundary does not cross the map: every point is on one side")
    figure = draw_stability_map(
        rows,
        x,
        y,
        boundary=boundary,
        title=spec.description,
        boundary_label="Nyquist boundary (hilcan analyze stability)",
    )
    return save_png(figure, folder / f"{spec.name}.png")


def _centre(edges: np.ndarray, i: int) -> float:
    a, b = float(edges[i]), float(edges[i + 1])
    return math.sqrt(a * b) if a > 0 and b > 0 else 0.5 * (a + b)


def _edges(values: Sequence[float]) -> np.ndarray:
    """Cell edges around sorted centres (geometric midpoints when all are positive)."""
    v = np.asarray(values, dtype=float)
    if len(v) == 1:
        return (
            np.array([v[0] * 0.9, v[0] * 1.1]) if v[0] > 0 else np.array([v[0] - 0.5, v[0] + 0.5])
        )
    mid = np.sqrt(v[:-1] * v[1:]) if np.all(v > 0) else 0.5 * (v[:-1] + v[1:])
    first = v[0] ** 2 / mid[0] if np.all(v > 0) else 2 * v[0] - mid[0]
    last = v[-1] ** 2 / mid[-1] if np.all(v > 0) else 2 * v[-1] - mid[-1]
    return np.concatenate([[first], mid, [last]])
