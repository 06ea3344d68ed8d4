"""The stick cylinder's control program: the impedance law of Salcudean et al.
(:mod:`controller.laws`) on the ``stick_cylinder`` protocol."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from controller.app import AppOutput
from controller.laws import ControlMode, ImpedanceController
from controller.trajectory import Trajectory

if TYPE_CHECKING:
    from can_bridge.scenario import Scenario
    from can_bridge.trace import TraceReader

SENSOR_MESSAGES = ("StickSensors", "StickPressures")


class StickCylinderApp:
    """Extension and load-pin force in, spool command out (eq 33–41)."""

    sensor_messages = SENSOR_MESSAGES
    command_message = "ValveCommand"
    status_message = "ControllerStatus"
    actuator_status_message = "ValveStatus"

    def __init__(self, law: ImpedanceController, trajectory: Trajectory) -> None:
        self.law = law
        self.trajectory = trajectory

    @property
    def mode(self) -> str:
        return "IMPEDANCE" if self.law.mode is ControlMode.IMPEDANCE else "POSITION"

    def step(self, tick: int, sensors: Mapping[str, Mapping[str, float]]) -> AppOutput:
        l_m = float(sensors["StickSensors"]["Extension"])
        f_n = float(sensors["StickSensors"]["LoadPinForce"])
        l0 = self.trajectory.value_m(tick)
        out = self.law.update(l0, l_m, f_n)
        return AppOutput(
            command={"SpoolCommand": out.u_v} if out.ok else None,
            ok=out.ok,
            internals={
                "l0_m": l0,
                "l_m": l_m,
                "force_n": f_n,
                "l_d_m": out.l_d_m,
                "hf_m": out.hf_m,
                "u_v": out.u_v,
                "mode": out.mode.name,
            },
        )


def make_law(scenario: Scenario) -> ImpedanceController:
    """The impedance law with the scenario's gains."""
    spec = scenario.controller
    return ImpedanceController(spec.impedance, spec.position, mode=spec.mode)


def make_app(scenario: Scenario) -> StickCylinderApp:
    """The stick cylinder's control program for ``scenario``."""
    return StickCylinderApp(make_law(scenario), scenario.make_trajectory())


def run_metrics(reader: TraceReader) -> dict[str, object]:
    """Peak contact force, time in contact and tracking errors of a recorded run."""
    import numpy as np

    from can_bridge.trace import INTERNALS_TOPIC, TRUTH_TOPIC

    out: dict[str, object] = {}
    topics = reader.topics()
    t, force = reader.series(TRUTH_TOPIC, "load_pin_force_N")
    _, contact = reader.series(TRUTH_TOPIC, "contact")
    in_contact = contact > 0.5
    dt = float(np.median(np.diff(t))) / 1e9 if len(t) > 1 else float("nan")
    peak = float(np.max(np.abs(force[in_contact]))) if in_contact.any() else 0.0
    out["peak contact force N"] = round(peak, 1)
    out["time in contact s"] = round(float(in_contact.sum()) * dt, 3)
    if topics.get(INTERNALS_TOPIC):
        _, l0 = reader.series(INTERNALS_TOPIC, "l0_m")
        _, ld = reader.series(INTERNALS_TOPIC, "l_d_m")
        _, l = reader.series(INTERNALS_TOPIC, "l_m")
        ok = np.isfinite(l0) & np.isfinite(l) & np.isfinite(ld)
        if ok.any():
            out["tracking RMS l0-l mm"] = round(1e3 * float(np.sqrt(np.mean((l0 - l)[ok] ** 2))), 3)
            out["tracking RMS l_d-l mm"] = round(
                1e3 * float(np.sqrt(np.mean((ld - l)[ok] ** 2))), 3
            )
            out["tracking max |l0-l| mm"] = round(1e3 * float(np.max(np.abs(l0 - l)[ok])), 3)
    return out
