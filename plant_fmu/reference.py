"""Reference results: each plant folder holds ``reference.csv``, a fixed input
program (its input columns) and the outputs the FMU produced for it. The
regression test replays the inputs and compares the outputs.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from plant_fmu import fmu_path, load_plant
from plant_fmu.runtime import PlantInstance


def reference_path(name: str) -> Path:
    return load_plant(name).folder / "reference.csv"


def read_reference(path: Path) -> tuple[list[str], np.ndarray]:
    """Header and data (first column ``time_s``) of a reference CSV."""
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    header, data = rows[0], np.array([[float(x) for x in r] for r in rows[1:]])
    if header[0] != "time_s":
        raise ValueError(f"{path}:1: first column must be time_s, not {header[0]!r}")
    return header, data


def simulate(name: str, header: list[str], data: np.ndarray, step_s: float) -> np.ndarray:
    """Replay the reference inputs through the FMU; returns rows like ``data``."""
    plant = load_plant(name)
    inputs = [v.name for v in plant.by_causality("input")]
    outputs = [v.name for v in plant.by_causality("output")]
    missing = [n for n in [*inputs, *outputs] if n not in header]
    if missing:
        raise ValueError(f"{reference_path(name)}: lacks columns {missing}")
    col = {n: header.index(n) for n in header}
    result = np.empty_like(data)
    with PlantInstance(fmu_path(name), step_s, inputs, outputs, instance_name="reference") as p:
        for k, row in enumerate(data):
            if k > 0:
                p.step()  # with the inputs of row k-1, held over the step
            result[k, 0] = p.time_s
            for n, value in zip(outputs, p.outputs(), strict=True):
                result[k, col[n]] = value
            p.set_inputs([row[col[n]] for n in inputs])
            for n in inputs:
                result[k, col[n]] = row[col[n]]
    return result


def write_reference(name: str, header: list[str], data: np.ndarray, step_s: float) -> Path:
    """Simulate the input program in ``data`` and write the plant's reference.csv."""
    result = simulate(name, header, data, step_s)
    path = reference_path(name)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row in result:
            w.writerow([f"{x:.10g}" for x in row])
    return path
