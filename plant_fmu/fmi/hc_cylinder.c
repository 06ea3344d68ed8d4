/* hilcan shared component: a pilot-operated double-acting hydraulic cylinder (hc_cylinder.h).
 *
 * Copyright (c) 2026 the hilcan developers. BSD-2-Clause.
 */
#include "hc_cylinder.h"

#include <math.h>

static const double PI = 3.14159265358979323846;

void hc_cylinder_setup(hc_cylinder *c, double bore_diameter_m, double rod_diameter_m) {
    c->area_a_m2 = 0.25 * PI * bore_diameter_m * bore_diameter_m;
    c->area_b_m2 = c->area_a_m2 - 0.25 * PI * rod_diameter_m * rod_diameter_m;
}

int hc_cylinder_check(hc_model *m, const hc_cylinder *c, double bore_diameter_m,
                      double rod_diameter_m, const char *prefix) {
    if (rod_diameter_m >= bore_diameter_m) {
        hc_error(m, "%srod_diameter_m = %g must be smaller than %sbore_diameter_m = %g", prefix,
                 rod_diameter_m, prefix, bore_diameter_m);
        return 1;
    }
    if (c->deadband_pos_v >= c->u_sat_v || c->deadband_neg_v >= c->u_sat_v) {
        hc_error(m, "the spool overlap (%sdeadband_pos_V, %sdeadband_neg_V) must be below u_sat_V",
                 prefix, prefix);
        return 1;
    }
    if (c->p_tank_pa >= c->p_supply_pa) {
        hc_error(m, "p_tank_Pa = %g must be below p_supply_Pa = %g", c->p_tank_pa,
                 c->p_supply_pa);
        return 1;
    }
    return 0;
}

/* Turbulent orifice flow, linearised below the laminar transition so the flow stays Lipschitz
 * at dp = 0. Returns flow per unit opening. */
static double orifice(const hc_cylinder *c, double dp) {
    const double q_n = c->valve_rated_flow_m3_s;
    const double dp_n = c->valve_rated_dp_pa;
    const double dp_lam = c->valve_laminar_dp_pa;
    if (fabs(dp) >= dp_lam) return copysign(q_n * sqrt(fabs(dp) / dp_n), dp);
    return q_n * dp / sqrt(dp_lam * dp_n);
}

/* Main spool overlap: no metering until the spool passes the overlap, then linear to full
 * opening at the saturation voltage. */
static double metering_opening(const hc_cylinder *c, double spool_v) {
    const double sat = c->u_sat_v;
    const double db_pos = c->deadband_pos_v, db_neg = c->deadband_neg_v;
    if (spool_v > db_pos) return fmin((spool_v - db_pos) / (sat - db_pos), 1.0);
    if (spool_v < -db_neg) return fmax((spool_v + db_neg) / (sat - db_neg), -1.0);
    return 0.0;
}

void hc_cylinder_evaluate(const hc_cylinder *c, double l, double v, const double *x,
                          hc_cylinder_eval *e) {
    const double pa = x[HC_CYL_PA], pb = x[HC_CYL_PB];
    const double ps = c->p_supply_pa, pt = c->p_tank_pa;

    e->opening = metering_opening(c, x[HC_CYL_SPOOL]);
    if (e->opening >= 0.0) { /* P -> A, B -> T */
        e->q_a = e->opening * orifice(c, ps - pa);
        e->q_b = -e->opening * orifice(c, pb - pt);
    } else { /* P -> B, A -> T */
        e->q_b = -e->opening * orifice(c, ps - pb);
        e->q_a = e->opening * orifice(c, pa - pt);
    }

    e->f_hyd = pa * c->area_a_m2 - pb * c->area_b_m2;
    e->f_fric = c->friction_coulomb_n * tanh(v / c->friction_v_eps_m_s) +
                c->friction_viscous_ns_m * v;

    /* End stops push back only, inside the cylinder (piston side). */
    e->f_stop = 0.0;
    const double ks = c->stop_stiffness_n_m, bs = c->stop_damping_ns_m;
    if (l < 0.0) e->f_stop = fmax(-ks * l - bs * v, 0.0);
    if (l > c->stroke_m) e->f_stop = fmin(-ks * (l - c->stroke_m) - bs * v, 0.0);
}

void hc_cylinder_derivatives(const hc_cylinder *c, double l, double v, const double *x, double u,
                             const hc_cylinder_eval *e, double *dx) {
    const double beta = c->bulk_modulus_pa;
    const double vol_a = c->dead_volume_a_m3 + c->area_a_m2 * l;
    const double vol_b = c->dead_volume_b_m3 + c->area_b_m2 * (c->stroke_m - l);
    const double u_sat = fmax(fmin(u, c->u_sat_v), -c->u_sat_v);

    dx[HC_CYL_PA] = beta / vol_a * (e->q_a - c->area_a_m2 * v); /* continuity, chamber A */
    dx[HC_CYL_PB] = beta / vol_b * (e->q_b + c->area_b_m2 * v); /* continuity, chamber B */
    dx[HC_CYL_SPOOL] = (u_sat - x[HC_CYL_SPOOL]) / c->spool_time_constant_s;
    dx[HC_CYL_VOL_A] = e->q_a;
    dx[HC_CYL_VOL_B] = e->q_b;
}

void hc_cylinder_project(double *x) {
    /* Pressures are gauge. Oil cavitates instead of carrying tension; the floor is taken at
     * zero (vapour pressure, about -0.1 MPa gauge, is negligible against a 20 MPa supply). */
    if (x[HC_CYL_PA] < 0.0) x[HC_CYL_PA] = 0.0;
    if (x[HC_CYL_PB] < 0.0) x[HC_CYL_PB] = 0.0;
}

double hc_cylinder_force(const hc_cylinder_eval *e) { return e->f_hyd - e->f_fric + e->f_stop; }
