/* UR10 arm carrying Aghili's 16 kg payload through a wrist force/torque sensor: physics only.
 *
 * Rigid-body dynamics from pinocchio (ABA) on the model generated from payload_arm.urdf
 * (hc_urdf.h), the payload a fixed body of the last link; six torque-limited joint drives with
 * viscous friction; an external wrench on the payload (f_ext of eq 2, at its centre of mass, in
 * the payload frame C); the wrist sensor between tool flange and payload, measuring the
 * payload's wrench on the wrist,
 *     f_s = f_ext - (I_p (a_C - g_C) + v_C x* I_p v_C)         (eq 2, spatial algebra, in C)
 * moved to the sensor frame S, through a second-order filter per channel, plus white noise
 * from a counter-based generator (seed, channel, time tick), so a run is reproducible.
 * Variables and units: plant.toml and README.md in this folder. Integration: the shared RK4.
 *
 * Copyright (c) 2026 the hilcan developers. BSD-2-Clause.
 */
#include <pinocchio/multibody.hpp>
#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/rnea.hpp>

#include <cmath>
#include <cstdint>
#include <vector>

#include "hc_plant.h"
#include "hc_urdf.h"
#include "hc_vars.h"

namespace {

constexpr int NJ = 6;
static_assert(hc_urdf::nv == NJ, "the payload arm's URDF must have six moving joints");
/* plant.toml declares each group of six (or three) consecutively */
static_assert(VR_tau_6_N_m == VR_tau_1_N_m + 5 && VR_tau_max_6_N_m == VR_tau_max_1_N_m + 5, "");
static_assert(VR_viscous_6_N_m_s_rad == VR_viscous_1_N_m_s_rad + 5, "");
static_assert(VR_q_6_init_rad == VR_q_1_init_rad + 5 && VR_qd_6_init_rad_s == VR_qd_1_init_rad_s + 5,
              "");
static_assert(VR_m_ext_z_N_m == VR_f_ext_x_N + 5, "");
static_assert(VR_q_6_rad == VR_q_1_rad + 5 && VR_qd_6_rad_s == VR_qd_1_rad_s + 5, "");
static_assert(VR_ms_z_N_m == VR_fs_x_N + 5 && VR_ms_true_z_N_m == VR_fs_true_x_N + 5, "");
static_assert(VR_w_z_rad_s == VR_v_x_m_s + 5 && VR_p_z_m == VR_p_x_m + 2, "");
static_assert(VR_tool_axis_z == VR_tool_axis_x + 2 && VR_m_applied_z_N_m == VR_f_applied_x_N + 5, "");
static_assert(VR_tau_motor_6_N_m == VR_tau_motor_1_N_m + 5 && VR_qdd_6_rad_s2 == VR_qdd_1_rad_s2 + 5,
              "");

/* states: q, v, then per sensor channel the filter output and its rate */
enum { X_Q = 0, X_V = NJ, X_S = 2 * NJ, X_SD = 2 * NJ + 6, NX = 2 * NJ + 12 };

constexpr double PI = 3.14159265358979323846;

using Vec6 = Eigen::Matrix<double, 6, 1>;

/* The model is a constant of the binary (it comes from the URDF); pinocchio's Data is scratch
 * space every evaluation recomputes, so one per thread serves every instance. */
struct Workspace {
    pinocchio::Model model;
    pinocchio::Data data;
    pinocchio::JointIndex wrist;   /* the joint the payload is fixed to */
    pinocchio::SE3 jMc;            /* payload frame C in that joint's frame */
    pinocchio::SE3 sMc;            /* C in the sensor frame S */
    pinocchio::Inertia inertia_c;  /* the payload's inertia in C */
    pinocchio::FrameIndex sensor;
    std::vector<pinocchio::Force> fext;
    Workspace() : model(hc_urdf::build_model()), data(model) {
        const pinocchio::FrameIndex c = model.getFrameId("payload");
        const pinocchio::FrameIndex mount = model.getFrameId("payload_mount");
        sensor = model.getFrameId("tool0");
        wrist = model.frames[c].parentJoint;
        jMc = model.frames[c].placement;
        sMc = model.frames[sensor].placement.actInv(jMc);
        inertia_c = model.frames[mount].inertia; /* the link's inertia, in its own frame */
        fext.assign(model.njoints, pinocchio::Force::Zero());
    }
};

Workspace &workspace() {
    thread_local Workspace ws;
    return ws;
}

Vec6 joint_vec(const double *x, int first) { return Eigen::Map<const Vec6>(x + first); }

/* Joint torques: saturated drives minus viscous friction. */
Vec6 motor_torque(const hc_model *m) {
    const double *r = m->r;
    Vec6 t;
    for (int i = 0; i < NJ; i++) {
        const double lim = r[VR_tau_max_1_N_m + i];
        t[i] = std::fmax(std::fmin(r[VR_tau_1_N_m + i], lim), -lim);
    }
    return t;
}

Vec6 friction_torque(const hc_model *m, const Vec6 &v) {
    Vec6 t;
    for (int i = 0; i < NJ; i++) t[i] = m->r[VR_viscous_1_N_m_s_rad + i] * v[i];
    return t;
}

/* The hand's impulses: half-sine pulses, one axis of C at a time, at the communication
 * point's time (held over the step, as any input). */
Vec6 pulses(const hc_model *m) {
    const double *r = m->r;
    Vec6 w = Vec6::Zero();
    const int axes = m->i[VR_pulse_axes];
    const double width = r[VR_pulse_width_s];
    int n = 0;
    for (int k = 0; k < 6; k++) {
        if (!(axes & (1 << k))) continue;
        const double t = m->time_s - (r[VR_pulse_start_s] + n * r[VR_pulse_spacing_s]);
        n++;
        if (t < 0.0 || t >= width) continue;
        const double peak = k < 3 ? r[VR_pulse_force_N] : r[VR_pulse_torque_N_m];
        w[k] += peak * std::sin(PI * t / width);
    }
    return w;
}

pinocchio::Force external_wrench_c(const hc_model *m) {
    const double *r = m->r;
    Vec6 w;
    for (int k = 0; k < 6; k++) w[k] = r[VR_f_ext_x_N + k];
    w += pulses(m);
    return pinocchio::Force(w);
}

/* Everything the dynamics give at one state. */
struct Dynamics {
    Vec6 qdd, motor;
    pinocchio::Motion v_c;        /* payload velocity in C */
    pinocchio::Force sensor_s;    /* payload wrench on the wrist, at S, in S */
    pinocchio::SE3 oMc;           /* payload frame in W */
};

/* The payload's wrench on the wrist (eq 2, spatial form) from Data's velocity and
 * acceleration-minus-gravity of the wrist joint, moved from C to S. */
void sensor_wrench(Workspace &ws, const pinocchio::Force &f_ext, Dynamics &d) {
    d.oMc = ws.data.oMi[ws.wrist] * ws.jMc;
    d.v_c = ws.jMc.actInv(ws.data.v[ws.wrist]);
    const pinocchio::Motion a_gf = ws.jMc.actInv(ws.data.a_gf[ws.wrist]);
    const pinocchio::Inertia &ip = ws.inertia_c;
    /* eq 2: M_p xdd + h_p = -f_s + f_ext */
    const pinocchio::Force on_payload = ip * a_gf + d.v_c.cross(ip * d.v_c);
    d.sensor_s = ws.sMc.act(pinocchio::Force(f_ext - on_payload));
}

Dynamics dynamics(Workspace &ws, const hc_model *m, const Vec6 &q, const Vec6 &v) {
    Dynamics d;
    const pinocchio::Force f_ext = external_wrench_c(m);
    ws.fext[ws.wrist] = ws.jMc.act(f_ext); /* ABA takes each joint's force in its own frame */
    d.motor = motor_torque(m);
    const Vec6 tau = d.motor - friction_torque(m, v);
    /* ABA (local convention) leaves each joint's relative placement, spatial velocity and
     * spatial acceleration minus gravity (a_gf) in its own frame in Data; the placements in
     * the base frame follow from the relative ones */
    d.qdd = pinocchio::aba(ws.model, ws.data, q, v, tau, ws.fext);
    pinocchio::updateGlobalPlacements(ws.model, ws.data);
    sensor_wrench(ws, f_ext, d);
    return d;
}

/* The same at a state held with no joint acceleration (the brakes of a machine at rest):
 * ABA under the torques that hold it, h(q, qd) (no external wrench), fills the same Data
 * with qdd = 0. */
Dynamics held(Workspace &ws, const hc_model *m, const Vec6 &q, const Vec6 &v) {
    Dynamics d;
    d.motor = motor_torque(m);
    const Vec6 hold = pinocchio::nonLinearEffects(ws.model, ws.data, q, v);
    d.qdd = pinocchio::aba(ws.model, ws.data, q, v, hold);
    pinocchio::updateGlobalPlacements(ws.model, ws.data);
    sensor_wrench(ws, external_wrench_c(m), d);
    return d;
}

/* splitmix64 of the seed, channel and tick: one standard normal per (channel, tick). */
uint64_t mix(uint64_t z) {
    z += 0x9E3779B97F4A7C15ull;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

double normal(int seed, int channel, long long tick) {
    const uint64_t h = mix(mix(mix((uint64_t)(uint32_t)seed) ^ (uint64_t)channel) ^ (uint64_t)tick);
    const double u1 = ((double)(h >> 11) + 0.5) * (1.0 / 9007199254740992.0);
    const double u2 = ((double)(mix(h) >> 11) + 0.5) * (1.0 / 9007199254740992.0);
    return std::sqrt(-2.0 * std::log(u1)) * std::cos(2.0 * PI * u2);
}

}  // namespace

extern "C" {

size_t plant_state_count(void) { return NX; }
size_t plant_user_size(void) { return 0; }
double plant_max_substep(const hc_model *m) { return m->r[VR_solver_max_step_s]; }

int plant_initialize(hc_model *m) {
    const double *r = m->r;
    double *x = m->x;
    for (int i = 0; i < NJ; i++) {
        x[X_Q + i] = r[VR_q_1_init_rad + i];
        x[X_V + i] = r[VR_qd_1_init_rad_s + i];
    }
    /* The sensor's filter starts settled at the wrench of the initial state held with no
     * joint acceleration (a machine at rest before its drives take over), whatever the start
     * torques: at rest it reads the payload's weight. */
    Workspace &ws = workspace();
    const Dynamics d = held(ws, m, joint_vec(x, X_Q), joint_vec(x, X_V));
    const Vec6 s = d.sensor_s.toVector();
    for (int k = 0; k < 6; k++) {
        x[X_S + k] = s[k];
        x[X_SD + k] = 0.0;
    }
    return 0;
}

void plant_derivatives(hc_model *m, const double *x, double *dx) {
    Workspace &ws = workspace();
    const Vec6 q = joint_vec(x, X_Q), v = joint_vec(x, X_V);
    const Dynamics d = dynamics(ws, m, q, v);
    const Vec6 s = d.sensor_s.toVector();
    const double w = 2.0 * PI * m->r[VR_sensor_freq_Hz], z = m->r[VR_sensor_damping_ratio];
    for (int i = 0; i < NJ; i++) {
        dx[X_Q + i] = v[i];
        dx[X_V + i] = d.qdd[i];
    }
    for (int k = 0; k < 6; k++) {
        dx[X_S + k] = x[X_SD + k];
        dx[X_SD + k] = w * w * (s[k] - x[X_S + k]) - 2.0 * z * w * x[X_SD + k];
    }
}

void plant_project(hc_model *m, double *x) {
    (void)m;
    (void)x;
}

void plant_outputs(hc_model *m, const double *x) {
    Workspace &ws = workspace();
    double *r = m->r;
    const Vec6 q = joint_vec(x, X_Q), v = joint_vec(x, X_V);
    const Dynamics d = dynamics(ws, m, q, v);
    const Vec6 s = d.sensor_s.toVector();
    const long long tick = std::llround(m->time_s * 1e6); /* microseconds: one draw per instant */
    const int seed = m->i[VR_noise_seed];
    for (int i = 0; i < NJ; i++) {
        r[VR_q_1_rad + i] = q[i];
        r[VR_qd_1_rad_s + i] = v[i];
        r[VR_tau_motor_1_N_m + i] = d.motor[i];
        r[VR_qdd_1_rad_s2 + i] = d.qdd[i];
    }
    for (int k = 0; k < 6; k++) {
        const double sigma = k < 3 ? r[VR_force_noise_N] : r[VR_torque_noise_N_m];
        r[VR_fs_x_N + k] = x[X_S + k] + sigma * normal(seed, k, tick);
        r[VR_fs_true_x_N + k] = s[k];
    }
    const Vec6 w = external_wrench_c(m).toVector();
    for (int k = 0; k < 6; k++) r[VR_f_applied_x_N + k] = w[k];
    const Vec6 vc = d.v_c.toVector();
    for (int k = 0; k < 6; k++) r[VR_v_x_m_s + k] = vc[k];
    for (int k = 0; k < 3; k++) {
        r[VR_p_x_m + k] = d.oMc.translation()[k];
        r[VR_tool_axis_x + k] = d.oMc.rotation()(k, 2);
    }
}

}  // extern "C"
