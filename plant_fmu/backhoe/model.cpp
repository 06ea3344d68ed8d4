/* Backhoe of a 3.5 t mini excavator (boom, stick, bucket): physics only.
 *
 * Rigid-body dynamics from pinocchio on the model generated from backhoe.urdf (hc_urdf.h); three
 * instances of the shared hydraulic cylinder (../fmi/hc_cylinder.h), each driving its joint
 * through its pin triangle: l = L(q) - L0, ldot = dL/dq qdot, tau = f dL/dq, i.e. qdot = J_c ldot
 * and f = J_c^T tau with the diagonal J_c = dq/dl of eq 16 (Salcudean et al. section 4). The
 * bucket cylinder drives the bucket joint directly (no four-bar linkage). A ground environment of
 * eq 26 acts on the bucket tip below a ground line. Variables and units: plant.toml and README.md
 * in this folder. Integration: the shared RK4.
 *
 * Copyright (c) 2026 the hilcan developers. BSD-2-Clause.
 */
#include <pinocchio/multibody.hpp>
#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/rnea.hpp>

#include <Eigen/Cholesky>
#include <cmath>

#include "hc_cylinder.h"
#include "hc_plant.h"
#include "hc_urdf.h"
#include "hc_vars.h"

namespace {

constexpr int NJ = 3; /* boom, stick, bucket: joints and cylinders in this order */
static_assert(hc_urdf::nv == NJ, "the backhoe's URDF must have three moving joints");

/* plant.toml declares each per-cylinder group boom, stick, bucket consecutively */
#define HC_GROUP(v) static_assert(VR_bucket_##v == VR_boom_##v + 2 && VR_stick_##v == VR_boom_##v + 1, #v)
HC_GROUP(u_V);
HC_GROUP(bore_diameter_m);
HC_GROUP(rod_diameter_m);
HC_GROUP(stroke_m);
HC_GROUP(retracted_length_m);
HC_GROUP(base_pin_x_m);
HC_GROUP(base_pin_z_m);
HC_GROUP(rod_pin_x_m);
HC_GROUP(rod_pin_z_m);
HC_GROUP(dead_volume_A_m3);
HC_GROUP(dead_volume_B_m3);
HC_GROUP(valve_rated_flow_m3_s);
HC_GROUP(deadband_pos_V);
HC_GROUP(deadband_neg_V);
HC_GROUP(friction_coulomb_N);
HC_GROUP(friction_viscous_Ns_m);
HC_GROUP(q_init_rad);
HC_GROUP(qd_init_rad_s);
HC_GROUP(extension_m);
HC_GROUP(velocity_m_s);
HC_GROUP(p_A_Pa);
HC_GROUP(p_B_Pa);
HC_GROUP(load_pin_force_N);
HC_GROUP(q_rad);
HC_GROUP(qd_rad_s);
HC_GROUP(qdd_rad_s2);
HC_GROUP(tau_N_m);
HC_GROUP(J_c_rad_m);
HC_GROUP(spool_position);
HC_GROUP(hydraulic_force_N);
HC_GROUP(friction_force_N);
HC_GROUP(flow_A_m3_s);
HC_GROUP(flow_B_m3_s);
HC_GROUP(volume_in_A_m3);
HC_GROUP(volume_in_B_m3);
#undef HC_GROUP

/* states: q, v, the three cylinders' five each, and x_entry (where the tip entered the ground:
 * the tangential part of x_e in eq 26; its derivative is 0, plant_project moves it) */
enum { X_Q = 0, X_V = NJ, X_CYL = 2 * NJ, X_ENTRY = X_CYL + NJ * HC_CYL_NX, NX };

const char *const PREFIX[NJ] = {"boom_", "stick_", "bucket_"};

using Vec3 = Eigen::Vector3d;
using Mat3 = Eigen::Matrix3d;
using Vec2 = Eigen::Vector2d;
using Mat23 = Eigen::Matrix<double, 2, NJ>;

/* The model is a constant of the binary (it comes from the URDF); pinocchio's Data is scratch
 * space every evaluation recomputes, so one per thread serves every instance. */
struct Workspace {
    pinocchio::Model model;
    pinocchio::Data data;
    pinocchio::FrameIndex tip;
    Eigen::Matrix<double, 6, Eigen::Dynamic> J6;
    Workspace()
        : model(hc_urdf::build_model()), data(model), tip(model.getFrameId("bucket_tip")),
          J6(6, model.nv) {}
};

Workspace &workspace() {
    thread_local Workspace ws;
    return ws;
}

/* Plant-private storage (m->user): the cylinders and their pin triangles. */
struct Derived {
    hc_cylinder cyl[NJ];
};

/* A cylinder's pin triangle at joint angle q: the base pin a (parent link, joint frame at zero
 * angle), the rod pin b (the joint's link), L = |a - R(q) b|. */
struct Pin {
    double length_m; /* L */
    double dl_dq;    /* dL/dq, m/rad */
};

Pin pin_triangle(const double *r, int i, double q) {
    const double ax = r[VR_boom_base_pin_x_m + i], az = r[VR_boom_base_pin_z_m + i];
    const double bx = r[VR_boom_rod_pin_x_m + i], bz = r[VR_boom_rod_pin_z_m + i];
    const double c = std::cos(q), s = std::sin(q);
    /* R(q) turns x towards z (rotation about -y, as the URDF's joints) */
    const double dx = ax - (c * bx - s * bz), dz = az - (s * bx + c * bz);
    const double rbx_dq = -s * bx - c * bz, rbz_dq = c * bx - s * bz; /* d(R b)/dq */
    Pin p;
    p.length_m = std::sqrt(dx * dx + dz * dz);
    p.dl_dq = -(dx * rbx_dq + dz * rbz_dq) / p.length_m;
    return p;
}

void cylinder_params(const double *r, int i, hc_cylinder *c) {
    hc_cylinder_setup(c, r[VR_boom_bore_diameter_m + i], r[VR_boom_rod_diameter_m + i]);
    c->stroke_m = r[VR_boom_stroke_m + i];
    c->dead_volume_a_m3 = r[VR_boom_dead_volume_A_m3 + i];
    c->dead_volume_b_m3 = r[VR_boom_dead_volume_B_m3 + i];
    c->bulk_modulus_pa = r[VR_bulk_modulus_Pa];
    c->p_supply_pa = r[VR_p_supply_Pa];
    c->p_tank_pa = r[VR_p_tank_Pa];
    c->valve_rated_flow_m3_s = r[VR_boom_valve_rated_flow_m3_s + i];
    c->valve_rated_dp_pa = r[VR_valve_rated_dp_Pa];
    c->valve_laminar_dp_pa = r[VR_valve_laminar_dp_Pa];
    c->spool_time_constant_s = r[VR_spool_time_constant_s];
    c->u_sat_v = r[VR_u_sat_V];
    c->deadband_pos_v = r[VR_boom_deadband_pos_V + i];
    c->deadband_neg_v = r[VR_boom_deadband_neg_V + i];
    c->friction_coulomb_n = r[VR_boom_friction_coulomb_N + i];
    c->friction_viscous_ns_m = r[VR_boom_friction_viscous_Ns_m + i];
    c->friction_v_eps_m_s = r[VR_friction_v_eps_m_s];
    c->stop_stiffness_n_m = r[VR_stop_stiffness_N_m];
    c->stop_damping_ns_m = r[VR_stop_damping_Ns_m];
}

/* Everything the derivatives and the outputs need at one state. */
struct Eval {
    Vec3 q, v;
    double l[NJ], ldot[NJ], dl_dq[NJ];
    hc_cylinder_eval cyl[NJ];
    Vec3 force; /* cylinder forces f on their pins (load pins) */
    Vec3 tau;   /* their joint torques, f dL/dq */
    Vec2 tip, tip_vel; /* bucket tip (x, z) in the base frame */
    Mat23 J;           /* d(tip)/dq, rows x and z */
    bool contact;
    Vec2 f_ground; /* the ground's force on the tip (x, z), eq 26 */
    Vec3 qdd;
};

/* The tip's Jacobian, rows x and z, at q (leaves the tip's placement in ws.data). */
Mat23 tip_jacobian(Workspace &ws, const Vec3 &q) {
    pinocchio::computeJointJacobians(ws.model, ws.data, q);
    pinocchio::updateFramePlacement(ws.model, ws.data, ws.tip);
    ws.J6.setZero();
    pinocchio::getFrameJacobian(ws.model, ws.data, ws.tip, pinocchio::LOCAL_WORLD_ALIGNED, ws.J6);
    Mat23 J;
    J.row(0) = ws.J6.row(0);
    J.row(1) = ws.J6.row(2);
    return J;
}

/* Tip position, velocity and Jacobian at q, v. */
void tip_kinematics(Workspace &ws, Eval &e) {
    e.J = tip_jacobian(ws, e.q);
    const Eigen::Vector3d p = ws.data.oMf[ws.tip].translation();
    e.tip << p[0], p[2];
    e.tip_vel = e.J * e.v;
}

/* Jdot v, the tip's acceleration at zero joint acceleration, as a central difference of the
 * Jacobian along the motion: (J(q + h v) - J(q - h v)) v / 2h with h |v| = 1e-6 rad (pinocchio's
 * second-order forward kinematics do not compile with these headers, DESIGN's defines). */
Vec2 tip_jdot_v(Workspace &ws, const Vec3 &q, const Vec3 &v) {
    const double speed = v.norm();
    if (speed == 0.0) return Vec2::Zero();
    const double h = 1e-6 / speed;
    const Vec3 ahead = q + h * v, behind = q - h * v;
    const Mat23 diff = tip_jacobian(ws, ahead) - tip_jacobian(ws, behind);
    return diff * v / (2.0 * h);
}

void evaluate(const hc_model *m, const double *x, Eval &e) {
    const double *r = m->r;
    const Derived *d = static_cast<const Derived *>(m->user);
    Workspace &ws = workspace();
    e.q = Vec3(x[X_Q], x[X_Q + 1], x[X_Q + 2]);
    e.v = Vec3(x[X_V], x[X_V + 1], x[X_V + 2]);
    for (int i = 0; i < NJ; i++) {
        const Pin p = pin_triangle(r, i, e.q[i]);
        e.dl_dq[i] = p.dl_dq;
        e.l[i] = p.length_m - r[VR_boom_retracted_length_m + i];
        e.ldot[i] = p.dl_dq * e.v[i];
        hc_cylinder_evaluate(&d->cyl[i], e.l[i], e.ldot[i], x + X_CYL + i * HC_CYL_NX, &e.cyl[i]);
        e.force[i] = hc_cylinder_force(&e.cyl[i]);
        e.tau[i] = e.force[i] * p.dl_dq; /* f = J_c^T tau, eq 16 */
    }
    tip_kinematics(ws, e);

    /* Ground of eq 26 in its normal (z) and tangential (x) axes: spring and damper, no
     * adhesion in the normal direction; the inertia M_e joins the multibody below. */
    const double depth = r[VR_ground_z_m] - e.tip[1];
    e.contact = m->b[VR_ground_enabled] && depth > 0.0;
    Vec2 f_kb = Vec2::Zero();
    if (e.contact) {
        f_kb[0] = -r[VR_ground_K_t_N_m] * (e.tip[0] - x[X_ENTRY]) - r[VR_ground_B_t_Ns_m] * e.tip_vel[0];
        f_kb[1] = std::fmax(r[VR_ground_K_n_N_m] * depth - r[VR_ground_B_n_Ns_m] * e.tip_vel[1], 0.0);
    }
    const Vec3 tau_total = e.tau + e.J.transpose() * f_kb; /* + J_R^T f_xe, eq 16 */
    const double m_t = r[VR_ground_M_t_kg], m_n = r[VR_ground_M_n_kg];
    if (!e.contact || (m_t == 0.0 && m_n == 0.0)) {
        e.qdd = pinocchio::aba(ws.model, ws.data, e.q, e.v, tau_total);
        e.f_ground = f_kb;
        return;
    }
    /* In contact with ground inertia: f = f_kb - M_e (J qdd + Jdot v), so
     * (M + J^T M_e J) qdd = tau - nle + J^T (f_kb - M_e Jdot v). */
    const Eigen::DiagonalMatrix<double, 2> m_e(m_t, m_n);
    const Vec2 jdot_v = tip_jdot_v(ws, e.q, e.v);
    pinocchio::crba(ws.model, ws.data, e.q);
    Mat3 mass = ws.data.M;
    for (int i = 0; i < NJ; i++) { /* crba fills the upper triangle */
        for (int j = 0; j < i; j++) mass(i, j) = mass(j, i);
    }
    const Vec3 nle = pinocchio::nonLinearEffects(ws.model, ws.data, e.q, e.v);
    const Mat3 lhs = mass + e.J.transpose() * m_e * e.J;
    e.qdd = lhs.ldlt().solve(tau_total - nle - e.J.transpose() * (m_e * jdot_v));
    e.f_ground = f_kb - m_e * (e.J * e.qdd + jdot_v);
}

}  // namespace

extern "C" {

size_t plant_state_count(void) { return NX; }
size_t plant_user_size(void) { return sizeof(Derived); }
double plant_max_substep(const hc_model *m) { return m->r[VR_solver_max_step_s]; }

int plant_initialize(hc_model *m) {
    const double *r = m->r;
    Derived *d = static_cast<Derived *>(m->user);
    double *x = m->x;
    for (int i = 0; i < NJ; i++) {
        cylinder_params(r, i, &d->cyl[i]);
        if (hc_cylinder_check(m, &d->cyl[i], r[VR_boom_bore_diameter_m + i],
                              r[VR_boom_rod_diameter_m + i], PREFIX[i]))
            return 1;
        const double q0 = r[VR_boom_q_init_rad + i];
        const Pin p = pin_triangle(r, i, q0);
        const double l0 = p.length_m - r[VR_boom_retracted_length_m + i];
        if (l0 < 0.0 || l0 > d->cyl[i].stroke_m) {
            hc_error(m,
                     "%sq_init_rad = %g puts the %scylinder at extension %g m, outside its stroke "
                     "[0, %g] (pin triangle and %sretracted_length_m)",
                     PREFIX[i], q0, PREFIX[i], l0, d->cyl[i].stroke_m, PREFIX[i]);
            return 1;
        }
        if (std::fabs(p.dl_dq) < 1e-6) {
            hc_error(m, "the %scylinder's pin triangle is at a dead centre at %sq_init_rad = %g",
                     PREFIX[i], PREFIX[i], q0);
            return 1;
        }
        x[X_Q + i] = q0;
        x[X_V + i] = r[VR_boom_qd_init_rad_s + i];
    }
    /* Chambers at the force that holds the initial pose against gravity: tau = g(q), f = J_c^T g
     * (eq 19 at rest); the lower-pressure chamber at p_init_min_Pa. */
    Workspace &ws = workspace();
    const Vec3 q(x[X_Q], x[X_Q + 1], x[X_Q + 2]);
    const Vec3 g = pinocchio::computeGeneralizedGravity(ws.model, ws.data, q);
    const double p_min = r[VR_p_init_min_Pa];
    for (int i = 0; i < NJ; i++) {
        const hc_cylinder &c = d->cyl[i];
        const double f = g[i] / pin_triangle(r, i, q[i]).dl_dq;
        double pb = p_min, pa = (f + pb * c.area_b_m2) / c.area_a_m2;
        if (pa < p_min) {
            pa = p_min;
            pb = (pa * c.area_a_m2 - f) / c.area_b_m2;
        }
        double *xc = x + X_CYL + i * HC_CYL_NX;
        xc[HC_CYL_PA] = pa;
        xc[HC_CYL_PB] = pb;
        xc[HC_CYL_SPOOL] = 0.0;
        xc[HC_CYL_VOL_A] = 0.0;
        xc[HC_CYL_VOL_B] = 0.0;
    }
    pinocchio::framesForwardKinematics(ws.model, ws.data, q);
    x[X_ENTRY] = ws.data.oMf[ws.tip].translation()[0];
    return 0;
}

void plant_derivatives(hc_model *m, const double *x, double *dx) {
    const Derived *d = static_cast<const Derived *>(m->user);
    Eval e;
    evaluate(m, x, e);
    for (int i = 0; i < NJ; i++) {
        dx[X_Q + i] = e.v[i];
        dx[X_V + i] = e.qdd[i];
        const int k = X_CYL + i * HC_CYL_NX;
        hc_cylinder_derivatives(&d->cyl[i], e.l[i], e.ldot[i], x + k, m->r[VR_boom_u_V + i],
                                &e.cyl[i], dx + k);
    }
    dx[X_ENTRY] = 0.0;
}

void plant_project(hc_model *m, double *x) {
    for (int i = 0; i < NJ; i++) hc_cylinder_project(x + X_CYL + i * HC_CYL_NX);
    /* x_entry follows the tip while it is out of the ground and stays where it went in. */
    Workspace &ws = workspace();
    pinocchio::framesForwardKinematics(ws.model, ws.data, Vec3(x[X_Q], x[X_Q + 1], x[X_Q + 2]));
    const Eigen::Vector3d p = ws.data.oMf[ws.tip].translation();
    if (!(m->b[VR_ground_enabled] && p[2] < m->r[VR_ground_z_m])) x[X_ENTRY] = p[0];
}

void plant_outputs(hc_model *m, const double *x) {
    double *r = m->r;
    Eval e;
    evaluate(m, x, e);
    for (int i = 0; i < NJ; i++) {
        const double *xc = x + X_CYL + i * HC_CYL_NX;
        r[VR_boom_extension_m + i] = e.l[i];
        r[VR_boom_velocity_m_s + i] = e.ldot[i];
        r[VR_boom_p_A_Pa + i] = xc[HC_CYL_PA];
        r[VR_boom_p_B_Pa + i] = xc[HC_CYL_PB];
        r[VR_boom_load_pin_force_N + i] = e.force[i];
        r[VR_boom_q_rad + i] = e.q[i];
        r[VR_boom_qd_rad_s + i] = e.v[i];
        r[VR_boom_qdd_rad_s2 + i] = e.qdd[i];
        r[VR_boom_tau_N_m + i] = e.tau[i];
        r[VR_boom_J_c_rad_m + i] = 1.0 / e.dl_dq[i];
        r[VR_boom_spool_position + i] = xc[HC_CYL_SPOOL] / r[VR_u_sat_V];
        r[VR_boom_hydraulic_force_N + i] = e.cyl[i].f_hyd;
        r[VR_boom_friction_force_N + i] = e.cyl[i].f_fric;
        r[VR_boom_flow_A_m3_s + i] = e.cyl[i].q_a;
        r[VR_boom_flow_B_m3_s + i] = e.cyl[i].q_b;
        r[VR_boom_volume_in_A_m3 + i] = xc[HC_CYL_VOL_A];
        r[VR_boom_volume_in_B_m3 + i] = xc[HC_CYL_VOL_B];
    }
    r[VR_tip_x_m] = e.tip[0];
    r[VR_tip_z_m] = e.tip[1];
    r[VR_tip_angle_rad] = e.q[0] + e.q[1] + e.q[2];
    r[VR_tip_xd_m_s] = e.tip_vel[0];
    r[VR_tip_zd_m_s] = e.tip_vel[1];
    r[VR_ground_force_x_N] = e.f_ground[0];
    r[VR_ground_force_z_N] = e.f_ground[1];
    r[VR_ground_penetration_m] = std::fmax(r[VR_ground_z_m] - e.tip[1], 0.0);
    m->b[VR_contact] = e.contact;
}

}  // extern "C"
