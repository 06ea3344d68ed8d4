/* Stick cylinder of a mini excavator: physics only.
 *
 * Pilot stage (first-order lag) -> main spool with asymmetric overlap ->
 * four-way orifice flows -> chamber pressures (effective bulk modulus,
 * volumes change with extension) -> piston and load with seal friction,
 * end stops and a one-sided rope environment (Salcudean et al. sections 2,
 * 3, 5.2). Variables and units: plant.toml and README.md in this folder.
 *
 * Copyright (c) 2026 the hilcan developers. BSD-2-Clause.
 */
#include <math.h>

#include "hc_plant.h"
#include "hc_vars.h"

enum { X_L, X_V, X_PA, X_PB, X_SPOOL, X_VOL_A, X_VOL_B, NX };

typedef struct {
    double area_a_m2; /* bore side */
    double area_b_m2; /* rod side (annulus) */
    double mass_kg;   /* piston + load */
} derived;

/* Everything the derivative and the outputs need, computed once. */
typedef struct {
    double opening;  /* -1..1 metering opening after the overlap */
    double q_a, q_b; /* valve flow into chambers A and B */
    double f_hyd, f_fric, f_env, f_stop, f_rope;
    double accel;
    int contact;
} forces;

size_t plant_state_count(void) { return NX; }
size_t plant_user_size(void) { return sizeof(derived); }
double plant_max_substep(const hc_model *m) { return m->r[VR_solver_max_step_s]; }

static const double PI = 3.14159265358979323846;

int plant_initialize(hc_model *m) {
    const double *r = m->r;
    derived *d = (derived *)m->user;
    const double bore = r[VR_bore_diameter_m], rod = r[VR_rod_diameter_m];
    if (rod >= bore) {
        hc_error(m, "rod_diameter_m = %g must be smaller than bore_diameter_m = %g", rod, bore);
        return 1;
    }
    if (r[VR_l_init_m] > r[VR_stroke_m]) {
        hc_error(m, "l_init_m = %g lies beyond stroke_m = %g", r[VR_l_init_m], r[VR_stroke_m]);
        return 1;
    }
    if (r[VR_deadband_pos_V] >= r[VR_u_sat_V] || r[VR_deadband_neg_V] >= r[VR_u_sat_V]) {
        hc_error(m, "the spool overlap (deadband_pos_V, deadband_neg_V) must be below u_sat_V");
        return 1;
    }
    if (r[VR_p_tank_Pa] >= r[VR_p_supply_Pa]) {
        hc_error(m, "p_tank_Pa = %g must be below p_supply_Pa = %g", r[VR_p_tank_Pa],
                 r[VR_p_supply_Pa]);
        return 1;
    }
    if (m->i[VR_rope_model] == 1 && r[VR_rope_stiffness_min_N_m] > r[VR_rope_stiffness_N_m]) {
        hc_error(m, "rope_model 1 needs rope_stiffness_min_N_m <= rope_stiffness_N_m");
        return 1;
    }
    d->area_a_m2 = 0.25 * PI * bore * bore;
    d->area_b_m2 = d->area_a_m2 - 0.25 * PI * rod * rod;
    d->mass_kg = r[VR_piston_mass_kg] + r[VR_load_mass_kg];

    double *x = m->x;
    x[X_L] = r[VR_l_init_m];
    x[X_V] = 0.0;
    x[X_PB] = r[VR_p_B_init_Pa];
    x[X_PA] = x[X_PB] * d->area_b_m2 / d->area_a_m2; /* force balance at rest */
    x[X_SPOOL] = 0.0;
    x[X_VOL_A] = 0.0;
    x[X_VOL_B] = 0.0;
    return 0;
}

/* Turbulent orifice flow, linearised below the laminar transition so the
 * flow stays Lipschitz at dp = 0. Returns flow per unit opening. */
static double orifice(const hc_model *m, double dp) {
    const double q_n = m->r[VR_valve_rated_flow_m3_s];
    const double dp_n = m->r[VR_valve_rated_dp_Pa];
    const double dp_lam = m->r[VR_valve_laminar_dp_Pa];
    if (fabs(dp) >= dp_lam) return copysign(q_n * sqrt(fabs(dp) / dp_n), dp);
    return q_n * dp / sqrt(dp_lam * dp_n);
}

/* Main spool overlap: no metering until the spool passes the overlap, then
 * linear to full opening at the saturation voltage. */
static double metering_opening(const hc_model *m, double spool_v) {
    const double sat = m->r[VR_u_sat_V];
    const double db_pos = m->r[VR_deadband_pos_V], db_neg = m->r[VR_deadband_neg_V];
    if (spool_v > db_pos) return fmin((spool_v - db_pos) / (sat - db_pos), 1.0);
    if (spool_v < -db_neg) return fmax((spool_v + db_neg) / (sat - db_neg), -1.0);
    return 0.0;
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
    const double l = x[X_L], v = x[X_V], pa = x[X_PA], pb = x[X_PB];
    const double ps = r[VR_p_supply_Pa], pt = r[VR_p_tank_Pa];

    f->opening = metering_opening(m, x[X_SPOOL]);
    if (f->opening >= 0.0) { /* P -> A, B -> T */
        f->q_a = f->opening * orifice(m, ps - pa);
        f->q_b = -f->opening * orifice(m, pb - pt);
    } else { /* P -> B, A -> T */
        f->q_b = -f->opening * orifice(m, ps - pb);
        f->q_a = f->opening * orifice(m, pa - pt);
    }

    f->f_hyd = pa * d->area_a_m2 - pb * d->area_b_m2;
    f->f_fric = r[VR_friction_coulomb_N] * tanh(v / r[VR_friction_v_eps_m_s]) +
                r[VR_friction_viscous_Ns_m] * v;

    /* One-sided rope: it pulls back (never pushes) once taut. */
    f->f_rope = 0.0;
    f->contact = 0;
    const double stretch = l - r[VR_rope_contact_m];
    if (m->b[VR_rope_enabled] && stretch > 0.0) {
        f->contact = 1;
        f->f_rope = fmax(rope_spring(m, stretch) + r[VR_rope_damping_Ns_m] * v, 0.0);
    }
    f->f_env = r[VR_F_ext_N] - f->f_rope; /* eq 2 sign: force of environment on load */

    /* End stops push back only, inside the cylinder (piston side). */
    f->f_stop = 0.0;
    const double ks = r[VR_stop_stiffness_N_m], bs = r[VR_stop_damping_Ns_m];
    if (l < 0.0) f->f_stop = fmax(-ks * l - bs * v, 0.0);
    if (l > r[VR_stroke_m]) f->f_stop = fmin(-ks * (l - r[VR_stroke_m]) - bs * v, 0.0);

    f->accel = (f->f_hyd - f->f_fric + f->f_env + f->f_stop) / d->mass_kg;
}

void plant_derivatives(hc_model *m, const double *x, double *dx) {
    const double *r = m->r;
    const derived *d = (const derived *)m->user;
    forces f;
    evaluate(m, x, &f);
    const double l = x[X_L], v = x[X_V];
    const double beta = r[VR_bulk_modulus_Pa];
    const double vol_a = r[VR_dead_volume_A_m3] + d->area_a_m2 * l;
    const double vol_b = r[VR_dead_volume_B_m3] + d->area_b_m2 * (r[VR_stroke_m] - l);
    const double u = fmax(fmin(r[VR_u_V], r[VR_u_sat_V]), -r[VR_u_sat_V]);

    dx[X_L] = v;
    dx[X_V] = f.accel;
    dx[X_PA] = beta / vol_a * (f.q_a - d->area_a_m2 * v);  /* continuity, chamber A */
    dx[X_PB] = beta / vol_b * (f.q_b + d->area_b_m2 * v);  /* continuity, chamber B */
    dx[X_SPOOL] = (u - x[X_SPOOL]) / r[VR_spool_time_constant_s];
    dx[X_VOL_A] = f.q_a;
    dx[X_VOL_B] = f.q_b;
}

void plant_project(hc_model *m, double *x) {
    (void)m;
    /* Pressures are gauge. Oil cavitates instead of carrying tension; the
     * floor is taken at zero (vapour pressure, about -0.1 MPa gauge, is
     * negligible against a 20 MPa supply). */
    if (x[X_PA] < 0.0) x[X_PA] = 0.0;
    if (x[X_PB] < 0.0) x[X_PB] = 0.0;
}

void plant_outputs(hc_model *m, const double *x) {
    double *r = m->r;
    forces f;
    evaluate(m, x, &f);
    r[VR_extension_m] = x[X_L];
    r[VR_velocity_m_s] = x[X_V];
    r[VR_p_A_Pa] = x[X_PA];
    r[VR_p_B_Pa] = x[X_PB];
    r[VR_spool_position] = x[X_SPOOL] / r[VR_u_sat_V];
    r[VR_env_force_N] = f.f_env;
    r[VR_friction_force_N] = f.f_fric;
    r[VR_hydraulic_force_N] = f.f_hyd;
    r[VR_flow_A_m3_s] = f.q_a;
    r[VR_flow_B_m3_s] = f.q_b;
    r[VR_volume_in_A_m3] = x[X_VOL_A];
    r[VR_volume_in_B_m3] = x[X_VOL_B];
    /* Newton on the load beyond the pin (eq 4): f + f_e = M_R * a. */
    r[VR_load_pin_force_N] = r[VR_load_mass_kg] * f.accel - f.f_env;
    m->b[VR_contact] = f.contact;
}
