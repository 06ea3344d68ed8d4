/* Stick cylinder of a mini excavator: physics only.
 *
 * The shared hydraulic cylinder (../fmi/hc_cylinder.h: pilot lag, spool overlap, four-way
 * orifice flows, compressible chambers, seal friction, end stops) on a piston and load with a
 * one-sided rope environment (Salcudean et al. sections 2, 3, 5.2). Variables and units:
 * plant.toml and README.md in this folder.
 *
 * Copyright (c) 2026 the hilcan developers. BSD-2-Clause.
 */
#include <math.h>

#include "hc_cylinder.h"
#include "hc_plant.h"
#include "hc_vars.h"

/* The piston's states, then the cylinder's five (HC_CYL_* order). */
enum { X_L, X_V, X_CYL, NX = X_CYL + HC_CYL_NX };

typedef struct {
    hc_cylinder cyl;
    double mass_kg; /* piston + load */
} derived;

/* Everything the derivative and the outputs need, computed once. */
typedef struct {
    hc_cylinder_eval cyl;
    double f_env, f_rope;
    double accel;
    int contact;
} forces;

size_t plant_state_count(void) { return NX; }
size_t plant_user_size(void) { return sizeof(derived); }
double plant_max_substep(const hc_model *m) { return m->r[VR_solver_max_step_s]; }

static void cylinder_params(const double *r, hc_cylinder *c) {
    hc_cylinder_setup(c, r[VR_bore_diameter_m], r[VR_rod_diameter_m]);
    c->stroke_m = r[VR_stroke_m];
    c->dead_volume_a_m3 = r[VR_dead_volume_A_m3];
    c->dead_volume_b_m3 = r[VR_dead_volume_B_m3];
    c->bulk_modulus_pa = r[VR_bulk_modulus_Pa];
    c->p_supply_pa = r[VR_p_supply_Pa];
    c->p_tank_pa = r[VR_p_tank_Pa];
    c->valve_rated_flow_m3_s = r[VR_valve_rated_flow_m3_s];
    c->valve_rated_dp_pa = r[VR_valve_rated_dp_Pa];
    c->valve_laminar_dp_pa = r[VR_valve_laminar_dp_Pa];
    c->spool_time_constant_s = r[VR_spool_time_constant_s];
    c->u_sat_v = r[VR_u_sat_V];
    c->deadband_pos_v = r[VR_deadband_pos_V];
    c->deadband_neg_v = r[VR_deadband_neg_V];
    c->friction_coulomb_n = r[VR_friction_coulomb_N];
    c->friction_viscous_ns_m = r[VR_friction_viscous_Ns_m];
    c->friction_v_eps_m_s = r[VR_friction_v_eps_m_s];
    c->stop_stiffness_n_m = r[VR_stop_stiffness_N_m];
    c->stop_damping_ns_m = r[VR_stop_damping_Ns_m];
}

int plant_initialize(hc_model *m) {
    const double *r = m->r;
    derived *d = (derived *)m->user;
    cylinder_params(r, &d->cyl);
    if (hc_cylinder_check(m, &d->cyl, r[VR_bore_diameter_m], r[VR_rod_diameter_m], "")) return 1;
    if (r[VR_l_init_m] > r[VR_stroke_m]) {
        hc_error(m, "l_init_m = %g lies beyond stroke_m = %g", r[VR_l_init_m], r[VR_stroke_m]);
        return 1;
    }
    if (m->i[VR_rope_model] == 1 && r[VR_rope_stiffness_min_N_m] > r[VR_rope_stiffness_N_m]) {
        hc_error(m, "rope_model 1 needs rope_stiffness_min_N_m <= rope_stiffness_N_m");
        return 1;
    }
    d->mass_kg = r[VR_piston_mass_kg] + r[VR_load_mass_kg];

    double *x = m->x;
    x[X_L] = r[VR_l_init_m];
    x[X_V] = 0.0;
    x[X_CYL + HC_CYL_PB] = r[VR_p_B_init_Pa];
    /* force balance at rest */
    x[X_CYL + HC_CYL_PA] = x[X_CYL + HC_CYL_PB] * d->cyl.area_b_m2 / d->cyl.area_a_m2;
    x[X_CYL + HC_CYL_SPOOL] = 0.0;
    x[X_CYL + HC_CYL_VOL_A] = 0.0;
    x[X_CYL + HC_CYL_VOL_B] = 0.0;
    return 0;
}

/* Rope tension for stretch delta >= 0 (model 0 linear, model 1 stiffening). */
static double rope_spring(const hc_model *m, double delta) {
    const double k = m->r[VR_rope_stiffness_N_m];
    if (m->i[VR_rope_model] == 0) return k * delta;
    const double k0 = m->r[VR_rope_stiffness_min_N_m];
    const double full = m->r[VR_rope_stretch_full_m];
    if (delta <= full) return k0 * delta + 0.5 * (k - k0) * delta * delta / full;
    return 0.5 * (k0 + k) * full + k * (delta - full);
}

static void evaluate(const hc_model *m, const double *x, forces *f) {
    const double *r = m->r;
    const derived *d = (const derived *)m->user;
    const double l = x[X_L], v = x[X_V];
    hc_cylinder_evaluate(&d->cyl, l, v, x + X_CYL, &f->cyl);

    /* One-sided rope: it pulls back (never pushes) once taut. */
    f->f_rope = 0.0;
    f->contact = 0;
    const double stretch = l - r[VR_rope_contact_m];
    if (m->b[VR_rope_enabled] && stretch > 0.0) {
        f->contact = 1;
        f->f_rope = fmax(rope_spring(m, stretch) + r[VR_rope_damping_Ns_m] * v, 0.0);
    }
    f->f_env = r[VR_F_ext_N] - f->f_rope; /* eq 2 sign: force of environment on load */

    f->accel = (f->cyl.f_hyd - f->cyl.f_fric + f->f_env + f->cyl.f_stop) / d->mass_kg;
}

void plant_derivatives(hc_model *m, const double *x, double *dx) {
    const derived *d = (const derived *)m->user;
    forces f;
    evaluate(m, x, &f);
    dx[X_L] = x[X_V];
    dx[X_V] = f.accel;
    hc_cylinder_derivatives(&d->cyl, x[X_L], x[X_V], x + X_CYL, m->r[VR_u_V], &f.cyl,
                            dx + X_CYL);
}

void plant_project(hc_model *m, double *x) {
    (void)m;
    hc_cylinder_project(x + X_CYL);
}

void plant_outputs(hc_model *m, const double *x) {
    double *r = m->r;
    forces f;
    evaluate(m, x, &f);
    r[VR_extension_m] = x[X_L];
    r[VR_velocity_m_s] = x[X_V];
    r[VR_p_A_Pa] = x[X_CYL + HC_CYL_PA];
    r[VR_p_B_Pa] = x[X_CYL + HC_CYL_PB];
    r[VR_spool_position] = x[X_CYL + HC_CYL_SPOOL] / r[VR_u_sat_V];
    r[VR_env_force_N] = f.f_env;
    r[VR_friction_force_N] = f.cyl.f_fric;
    r[VR_hydraulic_force_N] = f.cyl.f_hyd;
    r[VR_flow_A_m3_s] = f.cyl.q_a;
    r[VR_flow_B_m3_s] = f.cyl.q_b;
    r[VR_volume_in_A_m3] = x[X_CYL + HC_CYL_VOL_A];
    r[VR_volume_in_B_m3] = x[X_CYL + HC_CYL_VOL_B];
    /* Newton on the load beyond the pin (eq 4): f + f_e = M_R * a. */
    r[VR_load_pin_force_N] = r[VR_load_mass_kg] * f.accel - f.f_env;
    m->b[VR_contact] = f.contact;
}
