/* hilcan shared component: a pilot-operated double-acting hydraulic cylinder.
 *
 * Pilot stage (first-order lag) -> main spool with asymmetric overlap -> four-way orifice flows
 * -> chamber pressures (effective bulk modulus, volumes that follow the extension) -> the force
 * on the rod with seal friction and end stops (Salcudean et al. sections 2, 3). Physics only: the
 * plant says where the extension l and its rate v come from (a piston of its own, or a joint
 * through a pin triangle) and what the force drives. One plant may hold several cylinders.
 *
 * States, five per cylinder, in this order (HC_CYL_*): p_A, p_B (gauge, Pa), spool position (in
 * pilot volts), and the valve flow into A and into B integrated (m3).
 *
 * Copyright (c) 2026 the hilcan developers. BSD-2-Clause.
 */
#ifndef HC_CYLINDER_H
#define HC_CYLINDER_H

#include "hc_plant.h"

#ifdef __cplusplus
extern "C" {
#endif

enum { HC_CYL_PA, HC_CYL_PB, HC_CYL_SPOOL, HC_CYL_VOL_A, HC_CYL_VOL_B, HC_CYL_NX };

/* A cylinder's parameters, SI units; fill them with hc_cylinder_setup(). */
typedef struct {
    double area_a_m2;             /* bore side */
    double area_b_m2;             /* rod side (annulus) */
    double stroke_m;
    double dead_volume_a_m3;      /* bore side at zero extension */
    double dead_volume_b_m3;      /* rod side at full extension */
    double bulk_modulus_pa;
    double p_supply_pa, p_tank_pa;
    double valve_rated_flow_m3_s; /* per metering edge, full opening, rated drop */
    double valve_rated_dp_pa;
    double valve_laminar_dp_pa;
    double spool_time_constant_s;
    double u_sat_v;
    double deadband_pos_v, deadband_neg_v;
    double friction_coulomb_n, friction_viscous_ns_m, friction_v_eps_m_s;
    double stop_stiffness_n_m, stop_damping_ns_m;
} hc_cylinder;

/* What the derivatives and the outputs need, evaluated once at a state. */
typedef struct {
    double opening;  /* -1..1 metering opening after the overlap */
    double q_a, q_b; /* valve flow into chambers A and B, m3/s */
    double f_hyd;    /* p_A A_a - p_B A_b, N */
    double f_fric;   /* seal friction, N (opposes v) */
    double f_stop;   /* end stops, N (pushes back only) */
} hc_cylinder_eval;

/* The areas from the bore and rod diameters (m); the other fields are the plant's to set. */
void hc_cylinder_setup(hc_cylinder *c, double bore_diameter_m, double rod_diameter_m);

/* Check the parameters together; on a problem report it with hc_error(), naming the plant's
 * variables with `prefix` (e.g. "boom_", or "" for a plant with one cylinder) and return
 * non-zero. */
int hc_cylinder_check(hc_model *m, const hc_cylinder *c, double bore_diameter_m,
                      double rod_diameter_m, const char *prefix);

/* Flows and forces at extension l (m), rate v (m/s) and the cylinder's states x. */
void hc_cylinder_evaluate(const hc_cylinder *c, double l, double v, const double *x,
                          hc_cylinder_eval *e);

/* Derivatives dx of the cylinder's states at (l, v, x) for pilot command u (V, saturated
 * here), from the evaluation e at the same point. */
void hc_cylinder_derivatives(const hc_cylinder *c, double l, double v, const double *x, double u,
                             const hc_cylinder_eval *e, double *dx);

/* Physical bounds on the states after a sub-step (cavitation floor). */
void hc_cylinder_project(double *x);

/* The force on the rod: hydraulic - friction + end stops. */
double hc_cylinder_force(const hc_cylinder_eval *e);

#ifdef __cplusplus
}
#endif

#endif /* HC_CYLINDER_H */
