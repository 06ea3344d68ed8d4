"""The build is ready for C++17 plants on pinocchio's headers: a minimal
translation unit (a one-joint pendulum, forward dynamics by ABA) compiles
header-only against the `pin` and `cmeel-eigen` wheels, links into a shared
library that needs only libc/libm/libstdc++, and computes the right answer.
"""

from __future__ import annotations

import ctypes
import math
import subprocess
from pathlib import Path

import pytest

from plant_fmu.build import compile_cxx_check, pinocchio_include_dirs

SOURCE = r"""
#include <pinocchio/multibody.hpp>
#include <pinocchio/algorithm/aba.hpp>

/* Point mass m at distance l on a revolute joint about y, gravity -z:
 * returns ddq for angle q (rad) and torque tau (N.m). */
extern "C" double pendulum_ddq(double mass, double length, double q, double tau) {
    pinocchio::Model model;
    const pinocchio::SE3 placement = pinocchio::SE3::Identity();
    const auto joint = model.addJoint(0, pinocchio::JointModelRY(), placement, "hinge");
    const Eigen::Vector3d com(0.0, 0.0, -length);
    const Eigen::Matrix3d inertia = Eigen::Matrix3d::Zero();
    model.appendBodyToJoint(joint, pinocchio::Inertia(mass, com, inertia), placement);
    pinocchio::Data data(model);
    Eigen::VectorXd qv(1), v(1), t(1);
    qv << q;
    v << 0.0;
    t << tau;
    return pinocchio::aba(model, data, qv, v, t)[0];
}
"""


@pytest.mark.slow
def test_pinocchio_headers_compile_link_and_run(tmp_path: Path) -> None:
    lib_path = compile_cxx_check(SOURCE, pinocchio_include_dirs(), tmp_path)
    needed = subprocess.run(
        ["readelf", "-d", str(lib_path)], capture_output=True, text=True, check=True
    ).stdout
    libs = {line.split("[")[1].split("]")[0] for line in needed.splitlines() if "NEEDED" in line}
    assert libs <= {"libstdc++.so.6", "libm.so.6", "libc.so.6", "libgcc_s.so.1"}, libs
    lib = ctypes.CDLL(str(lib_path))
    lib.pendulum_ddq.restype = ctypes.c_double
    lib.pendulum_ddq.argtypes = [ctypes.c_double] * 4
    m, length, q, tau = 2.0, 0.5, 0.3, 1.5
    # m l^2 ddq = tau - m g l sin(q) for rotation about +y with the mass at -z
    g = 9.81
    expected = (tau - m * g * length * math.sin(q)) / (m * length**2)
    assert lib.pendulum_ddq(m, length, q, tau) == pytest.approx(expected, rel=1e-3)
