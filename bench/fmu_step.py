"""FMU step cost: setReal + doStep + getReal on the same binary, three ways, in one run.

- direct ctypes: the binary's fmi2* functions with preallocated arrays (the baseline);
- FMPy's API: ``FMU2Slave.setReal / doStep / getReal``;
- hilcan's wrapper: ``plant_fmu.runtime.PlantInstance`` (what the bridge uses).
"""

from __future__ import annotations

import argparse
import ctypes
import shutil

from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from bench.common import per_call_us, write
from plant_fmu import PLANTS, fmu_path, load_plant
from plant_fmu.runtime import PlantInstance

DT = 1.0 / 300.0


def _slave(name: str) -> tuple[FMU2Slave, str]:
    path = fmu_path(name)
    md = read_model_description(str(path))
    unzip = extract(str(path))
    s = FMU2Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=name, instanceName="bench")
    s.instantiate()
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    s.exitInitializationMode()
    return s, unzip


def bench_plant(name: str, calls: int, repeats: int) -> dict[str, dict[str, float]]:
    plant = load_plant(name)
    inputs = [v.name for v in plant.by_causality("input") if v.type == "Real"]
    outputs = [v.name for v in plant.by_causality("output") if v.type == "Real"]
    md = read_model_description(str(fmu_path(name)))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    in_vr, out_vr = [vr[n] for n in inputs], [vr[n] for n in outputs]
    results: dict[str, dict[str, float]] = {}

    # direct ctypes
    s, unzip = _slave(name)
    lib, comp = s.dll, s.component
    ivr = (ctypes.c_uint * len(in_vr))(*in_vr)
    ival = (ctypes.c_double * len(in_vr))()
    ovr = (ctypes.c_uint * len(out_vr))(*out_vr)
    oval = (ctypes.c_double * len(out_vr))()
    lib.fmi2DoStep.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int]
    tick = [0]

    def direct() -> None:
        lib.fmi2SetReal(comp, ivr, len(in_vr), ival)
        lib.fmi2DoStep(comp, tick[0] * DT, DT, 1)
        lib.fmi2GetReal(comp, ovr, len(out_vr), oval)
        tick[0] += 1

    results["direct_ctypes"] = per_call_us(direct, calls, repeats)
    s.freeInstance()
    shutil.rmtree(unzip, ignore_errors=True)

    # FMPy API
    s, unzip = _slave(name)
    zeros = [0.0] * len(in_vr)
    tick[0] = 0

    def fmpy_api() -> None:
        s.setReal(in_vr, zeros)
        s.doStep(tick[0] * DT, DT)
        s.getReal(out_vr)
        tick[0] += 1

    results["fmpy_api"] = per_call_us(fmpy_api, calls, repeats)
    s.freeInstance()
    shutil.rmtree(unzip, ignore_errors=True)

    # hilcan wrapper
    with PlantInstance(fmu_path(name), DT, inputs, outputs, instance_name="bench") as p:

        def wrapper() -> None:
            p.set_inputs(zeros)
            p.step()
            p.outputs()

        results["hilcan_wrapper"] = per_call_us(wrapper, calls, repeats)
    base = results["direct_ctypes"]["median_us"]
    for r in results.values():
        r["ratio_to_direct"] = r["median_us"] / base
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.fmu_step", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    args = parser.parse_args(argv)
    calls, repeats = (300, 5) if args.quick else (3000, 15)
    table = {name: bench_plant(name, calls, repeats) for name in PLANTS}
    print(f"{'plant':16} {'way':16} {'median µs':>10} {'p99 µs':>9} {'× direct':>9}")
    for name, rows in table.items():
        for way, r in rows.items():
            print(
                f"{name:16} {way:16} {r['median_us']:10.2f} {r['p99_us']:9.2f} "
                f"{r['ratio_to_direct']:9.2f}"
            )
    print(f"wrote {write('fmu_step', {'step_s': DT, 'plants': table})}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
