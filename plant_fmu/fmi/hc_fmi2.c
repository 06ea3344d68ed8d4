/* hilcan FMI 2.0 Co-Simulation plumbing, shared by every plant.
 *
 * The state machine, argument checks, logging and the fixed-step RK4
 * integrator with sub-steps. The plant supplies physics through hc_plant.h;
 * variable tables come from the generated hc_vars.h.
 *
 * Copyright (c) 2026 the hilcan developers. BSD-2-Clause.
 * The FMI 2.0 headers included here are (c) Modelica Association Project
 * FMI, BSD-2-Clause, as shipped with FMPy.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "hc_plant.h"

#define HC_DEFINE_VAR_TABLE
#include "hc_vars.h"

typedef enum {
    ST_INSTANTIATED = 1 << 0,
    ST_INIT_MODE = 1 << 1,
    ST_STEP_COMPLETE = 1 << 2,
    ST_TERMINATED = 1 << 3,
    ST_ERROR = 1 << 4
} hc_state;

#define ST_ANY_ALIVE (ST_INSTANTIATED | ST_INIT_MODE | ST_STEP_COMPLETE | ST_TERMINATED)

typedef struct {
    hc_model model;
    char *instance_name;
    fmi2CallbackFunctions callbacks;
    int logging_on;
    hc_state state;
    double *k;       /* RK4 stages: 4 * nx */
    double *xtmp;    /* nx */
    size_t nx;
    double start_time;
    long long tick;  /* completed communication steps, for t = t0 + sum(h) */
} hc_instance;

static hc_instance *inst_of(hc_model *m) { return (hc_instance *)m->impl; }

static void vlog(hc_instance *c, fmi2Status status, const char *category, const char *fmt,
                 va_list ap) {
    char buf[1024];
    if (c == NULL || c->callbacks.logger == NULL) return;
    if (status == fmi2OK && !c->logging_on) return;
    vsnprintf(buf, sizeof buf, fmt, ap);
    /* The logger treats the message as a format string: escape '%'. */
    char esc[2048];
    size_t j = 0;
    for (size_t n = 0; buf[n] != '\0' && j + 2 < sizeof esc; n++) {
        esc[j++] = buf[n];
        if (buf[n] == '%') esc[j++] = '%';
    }
    esc[j] = '\0';
    c->callbacks.logger(c->callbacks.componentEnvironment, c->instance_name, status, category,
                        esc);
}

static void log_error(hc_instance *c, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog(c, fmi2Error, "logStatusError", fmt, ap);
    va_end(ap);
}

void hc_error(hc_model *m, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog(inst_of(m), fmi2Error, "logStatusError", fmt, ap);
    va_end(ap);
}

void hc_info(hc_model *m, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog(inst_of(m), fmi2OK, "logEvents", fmt, ap);
    va_end(ap);
}

/* Enter the error state: every later call but get/reset/free is refused. */
static fmi2Status fail(hc_instance *c) {
    c->state = ST_ERROR;
    return fmi2Error;
}

static int allowed(hc_instance *c, const char *fn, int mask) {
    if (c == NULL) return 0;
    if (c->state & mask) return 1;
    if (c->state == ST_ERROR) {
        log_error(c, "%s: the instance failed earlier; only get, reset and free are allowed", fn);
    } else {
        log_error(c, "%s: not allowed in the current state", fn);
    }
    c->state = ST_ERROR;
    return 0;
}

static const hc_var_info *find_var(hc_type type, fmi2ValueReference vr) {
    for (size_t n = 0; n < HC_NVARS; n++) {
        if (hc_var_table[n].type == type && hc_var_table[n].vr == vr) return &hc_var_table[n];
    }
    return NULL;
}

static void set_start_values(hc_instance *c) {
    for (size_t n = 0; n < HC_NVARS; n++) {
        const hc_var_info *v = &hc_var_table[n];
        switch (v->type) {
            case HC_REAL: c->model.r[v->vr] = v->start; break;
            case HC_INTEGER: c->model.i[v->vr] = (int)v->start; break;
            case HC_BOOLEAN: c->model.b[v->vr] = v->start != 0.0; break;
        }
    }
}

/* Parameters may be set before initialization ends; inputs at any live time. */
static int check_settable(hc_instance *c, const char *fn, const hc_var_info *v) {
    if (v->causality == HC_OUTPUT || v->causality == HC_LOCAL) {
        log_error(c, "%s: %s is an output and cannot be set", fn, v->name);
        return 0;
    }
    if (v->causality == HC_PARAMETER && !(c->state & (ST_INSTANTIATED | ST_INIT_MODE))) {
        log_error(c, "%s: parameter %s can only be set before initialization ends", fn, v->name);
        return 0;
    }
    return 1;
}

static int check_range(hc_instance *c, const char *fn, const hc_var_info *v, double value) {
    if (!isfinite(value)) {
        log_error(c, "%s: %s = %g is not finite", fn, v->name, value);
        return 0;
    }
    if (value < v->min || value > v->max) {
        log_error(c, "%s: %s = %g is outside [%g, %g]", fn, v->name, value, v->min, v->max);
        return 0;
    }
    return 1;
}

/* ---- common functions ---------------------------------------------- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn) {
    (void)fmuResourceLocation;
    (void)visible;
    if (functions == NULL || functions->logger == NULL) return NULL;
    const char *name = instanceName != NULL ? instanceName : "";
    if (fmuType != fmi2CoSimulation) {
        functions->logger(functions->componentEnvironment, name, fmi2Error, "logStatusError",
                          "fmi2Instantiate: this FMU supports Co-Simulation only");
        return NULL;
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, HC_GUID) != 0) {
        functions->logger(functions->componentEnvironment, name, fmi2Error, "logStatusError",
                          "fmi2Instantiate: GUID does not match this binary");
        return NULL;
    }
    hc_instance *c = (hc_instance *)calloc(1, sizeof *c);
    if (c == NULL) return NULL;
    c->instance_name = (char *)malloc(strlen(name) + 1);
    c->nx = plant_state_count();
    c->model.r = (double *)calloc(HC_NR + 1, sizeof(double));
    c->model.i = (int *)calloc(HC_NI + 1, sizeof(int));
    c->model.b = (int *)calloc(HC_NB + 1, sizeof(int));
    c->model.x = (double *)calloc(c->nx + 1, sizeof(double));
    c->k = (double *)calloc(4 * c->nx + 1, sizeof(double));
    c->xtmp = (double *)calloc(c->nx + 1, sizeof(double));
    c->model.user = calloc(plant_user_size() + 1, 1);
    if (c->instance_name == NULL || c->model.r == NULL || c->model.i == NULL ||
        c->model.b == NULL || c->model.x == NULL || c->k == NULL || c->xtmp == NULL ||
        c->model.user == NULL) {
        fmi2FreeInstance(c);
        return NULL;
    }
    strcpy(c->instance_name, name);
    c->callbacks = *functions;
    c->logging_on = loggingOn;
    c->model.impl = c;
    c->state = ST_INSTANTIATED;
    set_start_values(c);
    return c;
}

void fmi2FreeInstance(fmi2Component comp) {
    hc_instance *c = (hc_instance *)comp;
    if (c == NULL) return;
    free(c->model.r);
    free(c->model.i);
    free(c->model.b);
    free(c->model.x);
    free(c->model.user);
    free(c->k);
    free(c->xtmp);
    free(c->instance_name);
    free(c);
}

fmi2Status fmi2SetDebugLogging(fmi2Component comp, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    hc_instance *c = (hc_instance *)comp;
    (void)nCategories;
    (void)categories;
    if (!allowed(c, "fmi2SetDebugLogging", ST_ANY_ALIVE)) return fmi2Error;
    c->logging_on = loggingOn;
    return fmi2OK;
}

fmi2Status fmi2SetupExperiment(fmi2Component comp, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    hc_instance *c = (hc_instance *)comp;
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    if (!allowed(c, "fmi2SetupExperiment", ST_INSTANTIATED)) return fmi2Error;
    if (!isfinite(startTime)) {
        log_error(c, "fmi2SetupExperiment: start time %g is not finite", startTime);
        return fail(c);
    }
    c->start_time = startTime;
    c->model.time_s = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component comp) {
    hc_instance *c = (hc_instance *)comp;
    if (!allowed(c, "fmi2EnterInitializationMode", ST_INSTANTIATED)) return fmi2Error;
    c->state = ST_INIT_MODE;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component comp) {
    hc_instance *c = (hc_instance *)comp;
    if (!allowed(c, "fmi2ExitInitializationMode", ST_INIT_MODE)) return fmi2Error;
    if (plant_initialize(&c->model) != 0) return fail(c);
    if (!(plant_max_substep(&c->model) > 0.0)) {
        log_error(c, "fmi2ExitInitializationMode: the maximum sub-step must be positive");
        return fail(c);
    }
    plant_outputs(&c->model, c->model.x);
    c->tick = 0;
    c->state = ST_STEP_COMPLETE;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component comp) {
    hc_instance *c = (hc_instance *)comp;
    if (!allowed(c, "fmi2Terminate", ST_STEP_COMPLETE)) return fmi2Error;
    c->state = ST_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component comp) {
    hc_instance *c = (hc_instance *)comp;
    if (c == NULL) return fmi2Error;
    memset(c->model.x, 0, c->nx * sizeof(double));
    set_start_values(c);
    c->model.time_s = 0.0;
    c->start_time = 0.0;
    c->tick = 0;
    c->state = ST_INSTANTIATED;
    return fmi2OK;
}

/* ---- getters and setters ------------------------------------------- */

#define GETTER(FN, CTYPE, HCTYPE, STORE, NMAX)                                                  \
    fmi2Status FN(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,               \
                  CTYPE value[]) {                                                             \
        hc_instance *c = (hc_instance *)comp;                                                  \
        if (c == NULL) return fmi2Error;                                                       \
        if (nvr > 0 && (vr == NULL || value == NULL)) {                                        \
            log_error(c, #FN ": null argument");                                               \
            return fail(c);                                                                    \
        }                                                                                      \
        for (size_t n = 0; n < nvr; n++) {                                                     \
            if (find_var(HCTYPE, vr[n]) == NULL) { /* also bounds vr[n] below NMAX */          \
                log_error(c, #FN ": unknown value reference %u", vr[n]);                       \
                return fail(c);                                                                \
            }                                                                                  \
            value[n] = (CTYPE)c->model.STORE[vr[n]];                                           \
        }                                                                                      \
        return fmi2OK;                                                                         \
    }

GETTER(fmi2GetReal, fmi2Real, HC_REAL, r, HC_NR)
GETTER(fmi2GetInteger, fmi2Integer, HC_INTEGER, i, HC_NI)
GETTER(fmi2GetBoolean, fmi2Boolean, HC_BOOLEAN, b, HC_NB)

fmi2Status fmi2GetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[]) {
    hc_instance *c = (hc_instance *)comp;
    (void)vr;
    (void)value;
    if (c == NULL) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    log_error(c, "fmi2GetString: this FMU has no String variables");
    return fail(c);
}

#define SETTER(FN, CTYPE, HCTYPE, STORE, NMAX, CONVERT)                                        \
    fmi2Status FN(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,               \
                  const CTYPE value[]) {                                                       \
        hc_instance *c = (hc_instance *)comp;                                                  \
        if (!allowed(c, #FN, ST_INSTANTIATED | ST_INIT_MODE | ST_STEP_COMPLETE))               \
            return fmi2Error;                                                                  \
        if (nvr > 0 && (vr == NULL || value == NULL)) {                                        \
            log_error(c, #FN ": null argument");                                               \
            return fail(c);                                                                    \
        }                                                                                      \
        for (size_t n = 0; n < nvr; n++) {                                                     \
            const hc_var_info *v = find_var(HCTYPE, vr[n]); /* vr[n] < NMAX if found */        \
            if (v == NULL) {                                                                   \
                log_error(c, #FN ": unknown value reference %u", vr[n]);                       \
                return fail(c);                                                                \
            }                                                                                  \
            if (!check_settable(c, #FN, v) || !check_range(c, #FN, v, (double)value[n]))       \
                return fail(c);                                                                \
            c->model.STORE[vr[n]] = CONVERT(value[n]);                                         \
        }                                                                                      \
        return fmi2OK;                                                                         \
    }

#define AS_DOUBLE(v) ((double)(v))
#define AS_INT(v) ((int)(v))
#define AS_BOOL(v) ((v) != fmi2False)

SETTER(fmi2SetReal, fmi2Real, HC_REAL, r, HC_NR, AS_DOUBLE)
SETTER(fmi2SetInteger, fmi2Integer, HC_INTEGER, i, HC_NI, AS_INT)
SETTER(fmi2SetBoolean, fmi2Boolean, HC_BOOLEAN, b, HC_NB, AS_BOOL)

fmi2Status fmi2SetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[]) {
    hc_instance *c = (hc_instance *)comp;
    (void)vr;
    (void)value;
    if (c == NULL) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    log_error(c, "fmi2SetString: this FMU has no String variables");
    return fail(c);
}

/* ---- not supported: FMU state, directional derivatives ------------- */

static fmi2Status unsupported(fmi2Component comp, const char *fn) {
    hc_instance *c = (hc_instance *)comp;
    if (c != NULL) log_error(c, "%s is not supported by this FMU", fn);
    return fmi2Error;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) {
    (void)s;
    return unsupported(c, "fmi2GetFMUstate");
}
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) {
    (void)s;
    return unsupported(c, "fmi2SetFMUstate");
}
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) {
    (void)s;
    return unsupported(c, "fmi2FreeFMUstate");
}
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n) {
    (void)s;
    (void)n;
    return unsupported(c, "fmi2SerializedFMUstateSize");
}
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n) {
    (void)s;
    (void)b;
    (void)n;
    return unsupported(c, "fmi2SerializeFMUstate");
}
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n,
                                   fmi2FMUstate *s) {
    (void)b;
    (void)n;
    (void)s;
    return unsupported(c, "fmi2DeSerializeFMUstate");
}
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[],
                                        size_t nu, const fmi2ValueReference z[], size_t nz,
                                        const fmi2Real du[], fmi2Real dz[]) {
    (void)u;
    (void)nu;
    (void)z;
    (void)nz;
    (void)du;
    (void)dz;
    return unsupported(c, "fmi2GetDirectionalDerivative");
}

/* ---- co-simulation --------------------------------------------------- */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                       size_t nvr, const fmi2Integer order[],
                                       const fmi2Real value[]) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return unsupported(c, "fmi2SetRealInputDerivatives");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                        size_t nvr, const fmi2Integer order[],
                                        fmi2Real value[]) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return unsupported(c, "fmi2GetRealOutputDerivatives");
}

#if !HC_PLANT_INTEGRATOR
/* One RK4 step of size h from m->x, in place. */
static void rk4(hc_instance *c, double h) {
    const size_t nx = c->nx;
    double *x = c->model.x;
    double *k1 = c->k, *k2 = c->k + nx, *k3 = c->k + 2 * nx, *k4 = c->k + 3 * nx;
    double *xt = c->xtmp;
    plant_derivatives(&c->model, x, k1);
    for (size_t n = 0; n < nx; n++) xt[n] = x[n] + 0.5 * h * k1[n];
    plant_derivatives(&c->model, xt, k2);
    for (size_t n = 0; n < nx; n++) xt[n] = x[n] + 0.5 * h * k2[n];
    plant_derivatives(&c->model, xt, k3);
    for (size_t n = 0; n < nx; n++) xt[n] = x[n] + h * k3[n];
    plant_derivatives(&c->model, xt, k4);
    for (size_t n = 0; n < nx; n++) x[n] += h / 6.0 * (k1[n] + 2.0 * k2[n] + 2.0 * k3[n] + k4[n]);
    plant_project(&c->model, x);
}
#endif

fmi2Status fmi2DoStep(fmi2Component comp, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    hc_instance *c = (hc_instance *)comp;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!allowed(c, "fmi2DoStep", ST_STEP_COMPLETE)) return fmi2Error;
    const double h = communicationStepSize;
    if (!isfinite(h) || h <= 0.0 || !isfinite(currentCommunicationPoint)) {
        log_error(c, "fmi2DoStep: step size %g at t = %g is not a positive finite number", h,
                  currentCommunicationPoint);
        return fail(c);
    }
    const double tol = 1e-9 * (1.0 + fabs(c->model.time_s));
    if (fabs(currentCommunicationPoint - c->model.time_s) > tol) {
        log_error(c, "fmi2DoStep: communication point %.12g does not match the FMU time %.12g",
                  currentCommunicationPoint, c->model.time_s);
        return fail(c);
    }
    /* Equal sub-steps no larger than the plant's maximum. */
    const double dt_max = plant_max_substep(&c->model);
    long nsub = (long)ceil(h / dt_max - 1e-9);
    if (nsub < 1) nsub = 1;
    const double dt = h / (double)nsub;
#if HC_PLANT_INTEGRATOR
    for (long n = 0; n < nsub; n++) plant_step(&c->model, c->model.x, dt);
#else
    for (long n = 0; n < nsub; n++) rk4(c, dt);
#endif
    for (size_t n = 0; n < c->nx; n++) {
        if (!isfinite(c->model.x[n])) {
            log_error(c, "fmi2DoStep: state %zu became non-finite at t = %g", n,
                      currentCommunicationPoint + h);
            return fail(c);
        }
    }
    /* The importer drives t = k * dt; we take its communication point as the
     * truth instead of accumulating our own float sum. */
    c->tick++;
    c->model.time_s = currentCommunicationPoint + h;
    plant_outputs(&c->model, c->model.x);
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) { return unsupported(c, "fmi2CancelStep"); }

static fmi2Status status_query(fmi2Component comp, const char *fn) {
    hc_instance *c = (hc_instance *)comp;
    if (c != NULL) log_error(c, "%s: no asynchronous step is ever pending", fn);
    return fmi2Discard;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *v) {
    (void)s;
    (void)v;
    return status_query(c, "fmi2GetStatus");
}
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *v) {
    (void)s;
    (void)v;
    return status_query(c, "fmi2GetRealStatus");
}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *v) {
    (void)s;
    (void)v;
    return status_query(c, "fmi2GetIntegerStatus");
}
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *v) {
    (void)s;
    (void)v;
    return status_query(c, "fmi2GetBooleanStatus");
}
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *v) {
    (void)s;
    (void)v;
    return status_query(c, "fmi2GetStringStatus");
}
