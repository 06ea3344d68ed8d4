/* hilcan plant interface: what a plant's physics code sees.
 *
 * The FMI 2.0 state machine, argument checks, logging and the fixed-step
 * integrator live once, in hc_fmi2.c. A plant provides the five functions
 * declared at the bottom of this file and nothing else (plant_step() only if it
 * integrates its own states). Variable storage and
 * value references come from the header generated out of the plant's
 * plant.toml (HC_NR, HC_NI, HC_NB, VR_* macros, hc_var_table).
 *
 * Copyright (c) 2026 the hilcan developers. BSD-2-Clause.
 */
#ifndef HC_PLANT_H
#define HC_PLANT_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef enum { HC_REAL = 0, HC_INTEGER = 1, HC_BOOLEAN = 2 } hc_type;

typedef enum {
    HC_PARAMETER = 0,
    HC_INPUT = 1,
    HC_OUTPUT = 2,
    HC_LOCAL = 3
} hc_causality;

typedef struct {
    const char *name;
    hc_type type;
    hc_causality causality;
    unsigned int vr;
    double start;
    double min;    /* -HUGE_VAL where none is declared */
    double max;    /* +HUGE_VAL where none is declared */
} hc_var_info;

/* The model a plant works on: variable values by value reference, the
 * continuous state vector, and a way to report a reason for an error. */
typedef struct hc_model {
    double *r;          /* Real variables, indexed by VR_* */
    int *i;             /* Integer variables */
    int *b;             /* Boolean variables (0/1) */
    double *x;          /* continuous states, HC_NX of them */
    double time_s;      /* current time, = tick * step as the importer drives it */
    void *impl;         /* plumbing-private; plants never touch it */
    void *user;         /* plant-private storage, see plant_user_size() */
} hc_model;

/* Report the reason for an error; the plumbing logs it with the instance
 * name and turns the call into fmi2Error. printf-style. */
void hc_error(hc_model *m, const char *fmt, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 2, 3)))
#endif
    ;

/* Informational log line, shown only when logging is on. */
void hc_info(hc_model *m, const char *fmt, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 2, 3)))
#endif
    ;

/* ---- implemented by each plant -------------------------------------- */

/* Number of continuous states. */
size_t plant_state_count(void);

/* Bytes of plant-private storage (may be 0). */
size_t plant_user_size(void);

/* Called on leaving initialization mode: check parameters together (the
 * plumbing has already checked declared min/max and finiteness), derive
 * constants into m->user, and set initial states. Return 0 on success, or
 * call hc_error() and return non-zero. */
int plant_initialize(hc_model *m);

/* State derivatives dx at the states x (the inputs and parameters are in
 * m->r/i/b and are held constant over the communication step). */
void plant_derivatives(hc_model *m, const double *x, double *dx);

/* After each internal sub-step: enforce physical bounds on the states
 * (cavitation floor, hard stops). May modify x. */
void plant_project(hc_model *m, double *x);

/* Write every output variable from the states x. */
void plant_outputs(hc_model *m, const double *x);

/* Maximum internal sub-step in seconds (a plant parameter). */
double plant_max_substep(const hc_model *m);

/* Only for a plant whose plant.toml declares integrator = "plant" (hc_vars.h then defines
 * HC_PLANT_INTEGRATOR 1): advance the states x by one sub-step dt in place, instead of the
 * shared RK4 over plant_derivatives() + plant_project(). For plants whose stiff parts need an
 * implicit treatment (a stiff contact) that an explicit RK4 would need tiny steps for. */
void plant_step(hc_model *m, double *x, double dt);

#ifdef __cplusplus
}
#endif

#endif /* HC_PLANT_H */
