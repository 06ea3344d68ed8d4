/* Planar two-link arm of Lanzon & Richards: physics only.
 *
 * Rigid-body dynamics from pinocchio (ABA) on the model generated from two_link_arm.urdf
 * (hc_urdf.h); two DC motors with torque saturation; smooth Coulomb + viscous joint friction;
 * joint-limit stops; a stiff environment in the compliance frame, F_i = -k x_i for x_i >= 0
 * (sections 2 and 4.1), entering the dynamics as J^T F (eq 3); strain gauges behind the surface
 * (section 6.1) as a second-order response to the contact force. Variables and units: plant.toml
 * and README.md in this folder.
 *
 * Integration (plant_step, one sub-step dt): semi-implicit Euler for the arm, with the contact
 * springs treated implicitly along the surface normals in Cartesian space -- the contact force
 * at the end of the sub-step is solved from the end effector's operational-space response
 * Lambda^-1 = J M^-1 J^T, so the contact mode (up to ~9e3 rad/s at 1e7 N/m) never limits dt.
 *
 * Copyright (c) 2026 the hilcan developers. BSD-2-Clause.
 */
#include <pinocchio/multibody.hpp>
#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/kinematics.hpp>

#include <cmath>

#include "hc_plant.h"
#include "hc_urdf.h"
#include "hc_vars.h"

namespace {

static_assert(hc_urdf::nv == 2, "the two-link arm's URDF must have two moving joints");

enum { X_Q1, X_Q2, X_V1, X_V2, X_G1, X_GD1, X_G2, X_GD2, NX };

constexpr double G0 = 9.81; /* pinocchio's default gravity, m/s2 */
constexpr double PI = 3.14159265358979323846;

using Vec2 = Eigen::Vector2d;
using Mat2 = Eigen::Matrix2d;

/* The model is a constant of the binary (it comes from the URDF); pinocchio's Data is scratch
 * space every evaluation recomputes, so one per thread serves every instance. Gravity depends on
 * an instance's tilt and is set before each use. */
struct Workspace {
    pinocchio::Model model;
    pinocchio::Data data;
    pinocchio::FrameIndex ee;
    Eigen::Matrix<double, 6, Eigen::Dynamic> J6;
    Workspace()
        : model(hc_urdf::build_model()), data(model), ee(model.getFrameId("end_effector")),
          J6(6, model.nv) {}
};

Workspace &workspace() {
    thread_local Workspace ws;
    return ws;
}

/* Kinematics of the end effector in the compliance frame. */
struct Kinematics {
    Vec2 p;  /* base frame, m */
    Vec2 x;  /* compliance frame, m */
    Vec2 xd; /* compliance frame, m/s */
    Mat2 J;  /* dx/dq in the compliance frame: cR_o J_o (section 2) */
};

struct Params {
    Vec2 origin;
    Mat2 cRo; /* base -> compliance */
    double k, b;
    bool surface[2];
};

Params params(const hc_model *m) {
    const double *r = m->r;
    Params p;
    p.origin << r[VR_surface_x_m], r[VR_surface_y_m];
    const double c = std::cos(r[VR_surface_angle_rad]), s = std::sin(r[VR_surface_angle_rad]);
    p.cRo << c, s, -s, c;
    p.k = r[VR_k_env_N_m];
    p.b = r[VR_b_env_N_s_m];
    p.surface[0] = true;
    p.surface[1] = m->b[VR_surface_2_enabled] != 0;
    return p;
}

Kinematics kinematics(Workspace &ws, const Params &p, const Eigen::Vector2d &q, const Vec2 &v) {
    pinocchio::computeJointJacobians(ws.model, ws.data, q);
    pinocchio::updateFramePlacement(ws.model, ws.data, ws.ee);
    ws.J6.setZero();
    pinocchio::getFrameJacobian(ws.model, ws.data, ws.ee, pinocchio::LOCAL_WORLD_ALIGNED, ws.J6);
    Kinematics k;
    k.p = ws.data.oMf[ws.ee].translation().head<2>();
    k.x = p.cRo * (k.p - p.origin);
    k.J = p.cRo * ws.J6.topRows<2>();
    k.xd = k.J * v;
    return k;
}

double friction(const hc_model *m, int i, double v) {
    const double *r = m->r;
    const double coulomb = i == 0 ? r[VR_coulomb_1_N_m] : r[VR_coulomb_2_N_m];
    const double viscous = i == 0 ? r[VR_viscous_1_N_m_s_rad] : r[VR_viscous_2_N_m_s_rad];
    return coulomb * std::tanh(v / r[VR_friction_v_eps_rad_s]) + viscous * v;
}

/* Joint torques but the contact: saturated motors - friction + joint-limit stops. */
struct Torques {
    Vec2 motor, friction, total;
};

Torques torques(const hc_model *m, const Vec2 &q, const Vec2 &v) {
    const double *r = m->r;
    Torques t;
    const double cmd[2] = {r[VR_tau_1_N_m], r[VR_tau_2_N_m]};
    const double lim[2] = {r[VR_tau_max_1_N_m], r[VR_tau_max_2_N_m]};
    const double ks = r[VR_stop_stiffness_N_m_rad], bs = r[VR_stop_damping_N_m_s_rad];
    for (int i = 0; i < 2; i++) {
        t.motor[i] = std::fmax(std::fmin(cmd[i], lim[i]), -lim[i]);
        t.friction[i] = friction(m, i, v[i]);
        double stop = 0.0; /* pushes back only */
        if (q[i] < hc_urdf::lower_limit[i])
            stop = std::fmax(ks * (hc_urdf::lower_limit[i] - q[i]) - bs * v[i], 0.0);
        if (q[i] > hc_urdf::upper_limit[i])
            stop = std::fmin(ks * (hc_urdf::upper_limit[i] - q[i]) - bs * v[i], 0.0);
        t.total[i] = t.motor[i] - t.friction[i] + stop;
    }
    return t;
}

/* The section 4.1 contact law at a state, with damping and no adhesion. */
Vec2 contact_force(const Params &p, const Kinematics &k) {
    Vec2 f = Vec2::Zero();
    for (int i = 0; i < 2; i++) {
        if (p.surface[i] && k.x[i] >= 0.0) f[i] = std::fmin(-p.k * k.x[i] - p.b * k.xd[i], 0.0);
    }
    return f;
}

void set_gravity(Workspace &ws, const hc_model *m) {
    const double tilt = m->r[VR_tilt_rad];
    ws.model.gravity.linear() << 0.0, -G0 * std::sin(tilt), -G0 * std::cos(tilt);
}

Vec2 joint_vec(const double *x, int first) { return Vec2(x[first], x[first + 1]); }

/* Strain-gauged surface: w^2 (F - F_g) = F_g'' + 2 zeta w F_g', one linearly implicit (backward
 * Euler) sub-step, stable for any dt. */
void gauge_step(const hc_model *m, double *g, double *gd, double force, double dt) {
    const double w = 2.0 * PI * m->r[VR_gauge_freq_Hz];
    const double z = m->r[VR_gauge_damping_ratio];
    *gd = (*gd + dt * w * w * (force - *g)) / (1.0 + 2.0 * z * w * dt + w * w * dt * dt);
    *g += dt * *gd;
}

}  // namespace

extern "C" {

size_t plant_state_count(void) { return NX; }
size_t plant_user_size(void) { return 0; }
double plant_max_substep(const hc_model *m) { return m->r[VR_solver_max_step_s]; }

int plant_initialize(hc_model *m) {
    const double *r = m->r;
    if (!(r[VR_tau_max_1_N_m] >= 0.0 && r[VR_tau_max_2_N_m] >= 0.0)) {
        hc_error(m, "the torque limits must not be negative");
        return 1;
    }
    for (int i = 0; i < 2; i++) {
        const double q0 = r[i == 0 ? VR_q_1_init_rad : VR_q_2_init_rad];
        if (q0 < hc_urdf::lower_limit[i] || q0 > hc_urdf::upper_limit[i]) {
            hc_error(m, "q_%d_init_rad = %g lies outside the %s joint limits [%g, %g] of the URDF",
                     i + 1, q0, hc_urdf::joint_names[i], hc_urdf::lower_limit[i],
                     hc_urdf::upper_limit[i]);
            return 1;
        }
    }
    double *x = m->x;
    x[X_Q1] = r[VR_q_1_init_rad];
    x[X_Q2] = r[VR_q_2_init_rad];
    x[X_V1] = r[VR_qd_1_init_rad_s];
    x[X_V2] = r[VR_qd_2_init_rad_s];
    /* The gauges start at rest at the force of the initial state. */
    Workspace &ws = workspace();
    const Params p = params(m);
    const Vec2 f = contact_force(p, kinematics(ws, p, joint_vec(x, X_Q1), joint_vec(x, X_V1)));
    x[X_G1] = f[0];
    x[X_GD1] = 0.0;
    x[X_G2] = f[1];
    x[X_GD2] = 0.0;
    return 0;
}

/* The model as an ODE (contact force explicit at the state); plant_step integrates it. */
void plant_derivatives(hc_model *m, const double *x, double *dx) {
    Workspace &ws = workspace();
    set_gravity(ws, m);
    const Params p = params(m);
    const Vec2 q = joint_vec(x, X_Q1), v = joint_vec(x, X_V1);
    const Kinematics k = kinematics(ws, p, q, v);
    const Vec2 f = contact_force(p, k);
    const Vec2 tau = torques(m, q, v).total + k.J.transpose() * f; /* eq 3 */
    const Vec2 a = pinocchio::aba(ws.model, ws.data, q, v, tau);
    const double w = 2.0 * PI * m->r[VR_gauge_freq_Hz], z = m->r[VR_gauge_damping_ratio];
    dx[X_Q1] = v[0];
    dx[X_Q2] = v[1];
    dx[X_V1] = a[0];
    dx[X_V2] = a[1];
    dx[X_G1] = x[X_GD1];
    dx[X_GD1] = w * w * (f[0] - x[X_G1]) - 2.0 * z * w * x[X_GD1];
    dx[X_G2] = x[X_GD2];
    dx[X_GD2] = w * w * (f[1] - x[X_G2]) - 2.0 * z * w * x[X_GD2];
}

void plant_project(hc_model *m, double *x) {
    (void)m;
    (void)x;
}

/* One sub-step: v+ = v + dt M^-1 (tau + J^T F+), q+ = q + dt v+, with the contact force of each
 * surface at the end of the sub-step, F+ = -k x+ - b xd+ (x+ = x + dt xd+, xd+ = J v+), solved
 * in the space of the surface normals (Lambda^-1 = J M^-1 J^T) for the surfaces the free motion
 * would penetrate; a surface whose solved force would pull is dropped and the rest re-solved. */
void plant_step(hc_model *m, double *x, double dt) {
    Workspace &ws = workspace();
    set_gravity(ws, m);
    const Params p = params(m);
    const Vec2 q = joint_vec(x, X_Q1), v = joint_vec(x, X_V1);
    const Kinematics k = kinematics(ws, p, q, v);
    const Vec2 a_free = pinocchio::aba(ws.model, ws.data, q, v, torques(m, q, v).total);
    pinocchio::computeMinverse(ws.model, ws.data, q);
    Mat2 minv = ws.data.Minv.topLeftCorner<2, 2>();
    minv(1, 0) = minv(0, 1); /* pinocchio fills the upper triangle */
    const Mat2 lambda_inv = k.J * minv * k.J.transpose();
    const Vec2 xd_free = k.J * (v + dt * a_free);
    const double c = p.k * dt + p.b;

    bool active[2];
    for (int i = 0; i < 2; i++) active[i] = p.surface[i] && k.x[i] + dt * xd_free[i] >= 0.0;
    Vec2 f = Vec2::Zero();
    for (int pass = 0; pass < 3 && (active[0] || active[1]); pass++) {
        /* (I + c dt Lambda^-1) F = -k x - c xd_free on the active rows, F = 0 on the others */
        Mat2 a = Mat2::Identity();
        Vec2 rhs = Vec2::Zero();
        for (int i = 0; i < 2; i++) {
            if (!active[i]) continue;
            for (int j = 0; j < 2; j++) {
                if (active[j]) a(i, j) += c * dt * lambda_inv(i, j);
            }
            rhs[i] = -p.k * k.x[i] - c * xd_free[i];
        }
        f = a.partialPivLu().solve(rhs);
        int pulling = -1;
        for (int i = 0; i < 2; i++) {
            if (active[i] && f[i] > 0.0 && (pulling < 0 || f[i] > f[pulling])) pulling = i;
        }
        if (pulling < 0) break;
        active[pulling] = false;
        f[pulling] = 0.0;
        if (!(active[0] || active[1])) f.setZero();
    }
    const Vec2 v_new = v + dt * (a_free + minv * k.J.transpose() * f);
    x[X_V1] = v_new[0];
    x[X_V2] = v_new[1];
    x[X_Q1] = q[0] + dt * v_new[0];
    x[X_Q2] = q[1] + dt * v_new[1];
    gauge_step(m, &x[X_G1], &x[X_GD1], f[0], dt);
    gauge_step(m, &x[X_G2], &x[X_GD2], f[1], dt);
}

void plant_outputs(hc_model *m, const double *x) {
    Workspace &ws = workspace();
    set_gravity(ws, m);
    double *r = m->r;
    const Params p = params(m);
    const Vec2 q = joint_vec(x, X_Q1), v = joint_vec(x, X_V1);
    const Kinematics k = kinematics(ws, p, q, v);
    const Vec2 f = contact_force(p, k);
    const Torques t = torques(m, q, v);
    const Vec2 a = pinocchio::aba(ws.model, ws.data, q, v, Vec2(t.total + k.J.transpose() * f));
    r[VR_q_1_rad] = q[0];
    r[VR_q_2_rad] = q[1];
    r[VR_qd_1_rad_s] = v[0];
    r[VR_qd_2_rad_s] = v[1];
    r[VR_F_1_gauge_N] = x[X_G1];
    r[VR_F_2_gauge_N] = x[X_G2];
    r[VR_F_1_N] = f[0];
    r[VR_F_2_N] = f[1];
    r[VR_x_1_m] = k.x[0];
    r[VR_x_2_m] = k.x[1];
    r[VR_xd_1_m_s] = k.xd[0];
    r[VR_xd_2_m_s] = k.xd[1];
    r[VR_ee_x_m] = k.p[0];
    r[VR_ee_y_m] = k.p[1];
    r[VR_penetration_1_m] = std::fmax(k.x[0], 0.0);
    r[VR_penetration_2_m] = p.surface[1] ? std::fmax(k.x[1], 0.0) : 0.0;
    r[VR_tau_motor_1_N_m] = t.motor[0];
    r[VR_tau_motor_2_N_m] = t.motor[1];
    r[VR_tau_friction_1_N_m] = t.friction[0];
    r[VR_tau_friction_2_N_m] = t.friction[1];
    r[VR_qdd_1_rad_s2] = a[0];
    r[VR_qdd_2_rad_s2] = a[1];
    m->b[VR_contact_1] = k.x[0] >= 0.0;
    m->b[VR_contact_2] = p.surface[1] && k.x[1] >= 0.0;
}

}  // extern "C"
