"""A PI speed controller for the DC motor drive (hilcan's worked example, docs/own-machine.md).

``[run] app = "my_law:Program"``: hilcan finds this file next to the scenario.
"""

from __future__ import annotations

from typing import Any

from can_bridge.tomlcheck import REQUIRED, Checker, Key, ge0, gt0
from controller.app import AppOutput, ControlProgram

#: ``[controller]``: type, default (or required) and check of each key.
GAINS = {
    "kp_v_s_per_rad": Key(float, REQUIRED, gt0),
    "ki_v_per_rad": Key(float, REQUIRED, ge0),
    "u_max_v": Key(float, 24.0, gt0),
}


class SpeedPI:
    """The per-cycle app (a :class:`controller.app.ControlApp`): MotorSensors in, DriveCommand out.

    ``u = kp e + ki ∫e dt``, ``e = ω_ref - ω``, clamped to ±``u_max_v``; the integral holds
    while the output is clamped (anti-windup). ``ω_ref`` is the speed of the last of ``steps``
    (``[t_s, speed_rad_s]`` pairs) whose time has come, 0 rad/s before the first.
    """

    sensor_messages = ("MotorSensors",)
    command_message = "DriveCommand"
    status_message = "ControllerStatus"
    actuator_status_message = "DriveStatus"
    mode = "SPEED_PI"  # the ControllerStatus Mode it reports

    def __init__(self, gains: dict[str, float], steps: list[list[float]], dt_s: float) -> None:
        self.kp, self.ki = gains["kp_v_s_per_rad"], gains["ki_v_per_rad"]
        self.u_max, self.steps, self.dt_s = gains["u_max_v"], sorted(steps), dt_s
        self.integral_v = 0.0

    def step(self, tick: int, sensors: dict[str, dict[str, float]]) -> AppOutput:
        speed = sensors["MotorSensors"]["Speed"]
        ref = next((w for t, w in reversed(self.steps) if tick * self.dt_s >= t - 1e-9), 0.0)
        error = ref - speed
        u = self.kp * error + self.integral_v
        u_out = min(max(u, -self.u_max), self.u_max)
        if u_out == u:  # not saturated: integrate
            self.integral_v += self.ki * error * self.dt_s
        internals = {"setpoint_rad_s": ref, "speed_rad_s": speed, "u_V": u_out}
        return AppOutput(command={"VoltageCommand": u_out}, internals=internals)


class Program(ControlProgram):
    """The control program: checks ``[controller]``, makes a :class:`SpeedPI` for each run."""

    SENSOR_MESSAGES = SpeedPI.sensor_messages

    def parse_controller(self, checker: Checker, raw: dict[str, Any], dt_s: float | None) -> Any:
        return checker.keys(raw, "controller", GAINS)  # problems go to the list, with lines

    def parse_trajectory(self, checker: Checker, raw: dict[str, Any], dt_s: float | None) -> Any:
        return checker.keys(raw, "trajectory", {"steps": Key(list, REQUIRED)})

    def make_app(self, scenario: Any) -> SpeedPI:
        return SpeedPI(scenario.controller, scenario.trajectory["steps"], scenario.dt_s)
