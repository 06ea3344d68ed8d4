/*
 * dc_motor.c - a DC motor speed drive as a self-contained FMI 2.0 Co-Simulation slave.
 *
 * hilcan's worked example of "bring your own plant" (docs/own-machine.md): a machine
 * exported the way a user's own tool would export it, with no hilcan code in it.
 *
 * Physics (armature circuit and rotor, SI units):
 *
 *     L di/dt = u - R i - k_t w        (back EMF constant = torque constant, in SI)
 *     J dw/dt = k_t i - b w
 *
 *     u  armature voltage, V (input u_V)
 *     i  armature current, A (output current_A)
 *     w  rotor speed, rad/s (output speed_rad_s)
 *
 * Parameters: R (Ohm), L (H), k_t (N.m/A), J (kg.m2), b (N.m.s/rad). Both states start
 * at zero. fmi2DoStep integrates with classic fourth-order Runge-Kutta on sub-steps
 * no longer than half the fastest time constant the parameters allow.
 *
 * The value references below are those of modelDescription.xml (build.py checks the
 * GUID of the two agrees). The FMI headers are the Modelica Association's (2-clause BSD).
 */

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "fmi2Functions.h"

#define DC_MOTOR_GUID "{6f1f5b2e-9c1d-4a77-b0a4-3d2c8e5f7a10}"

/* value references, as in modelDescription.xml */
enum {
    VR_R_OHM = 0,
    VR_L_H = 1,
    VR_K_T = 2,
    VR_J = 3,
    VR_B = 4,
    VR_U_V = 5,
    VR_SPEED = 6,
    VR_CURRENT = 7,
    N_REALS = 8
};

/* the supply: |u| beyond this is refused (modelDescription.xml declares the same range) */
#define U_MAX_V 24.0

static const fmi2Real START[N_REALS] = {1.0, 1.0e-3, 0.05, 1.0e-4, 1.0e-4, 0.0, 0.0, 0.0};

typedef enum { INSTANTIATED, INITIALIZATION, STEPPING, TERMINATED, FAILED } Phase;

typedef struct {
    fmi2CallbackFunctions cb;
    char name[128];
    fmi2Boolean logging;
    Phase phase;
    fmi2Real time_s;
    fmi2Real r[N_REALS]; /* parameters, input and outputs by value reference */
} Motor;

/* ---------------------------------------------------------------------- logging */

static void say(const Motor *m, fmi2Status status, const char *category, const char *fmt, ...) {
    char text[512], escaped[1024];
    size_t n = 0;
    va_list args;
    if (m == NULL || m->cb.logger == NULL) return;
    if (status == fmi2OK && !m->logging) return;
    va_start(args, fmt);
    vsnprintf(text, sizeof text, fmt, args);
    va_end(args);
    /* the logger takes a format string: a literal '%' is written "%%" */
    for (const char *p = text; *p != '\0' && n + 2 < sizeof escaped; ++p) {
        escaped[n++] = *p;
        if (*p == '%') escaped[n++] = '%';
    }
    escaped[n] = '\0';
    m->cb.logger(m->cb.componentEnvironment, m->name, status, category, escaped);
}

static fmi2Status fail(Motor *m, const char *function, const char *why) {
    say(m, fmi2Error, "logStatusError", "%s: %s", function, why);
    return fmi2Error;
}

static fmi2Status unsupported(fmi2Component c, const char *function) {
    return fail((Motor *)c, function, "not supported by this FMU");
}

/* --------------------------------------------------------------------- physics */

static void derivatives(const fmi2Real *r, fmi2Real i_A, fmi2Real w, fmi2Real *di, fmi2Real *dw) {
    *di = (r[VR_U_V] - r[VR_R_OHM] * i_A - r[VR_K_T] * w) / r[VR_L_H];
    *dw = (r[VR_K_T] * i_A - r[VR_B] * w) / r[VR_J];
}

/* sub-step: half of 1/|lambda|max, |lambda|max bounded by the rows of the system matrix */
static fmi2Real max_substep_s(const fmi2Real *r) {
    fmi2Real electrical = (r[VR_R_OHM] + r[VR_K_T]) / r[VR_L_H];
    fmi2Real mechanical = (r[VR_K_T] + r[VR_B]) / r[VR_J];
    return 0.5 / (electrical > mechanical ? electrical : mechanical);
}

static void integrate(Motor *m, fmi2Real h_s) {
    fmi2Real *r = m->r;
    long n = (long)ceil(h_s / max_substep_s(r));
    fmi2Real dt = h_s / (fmi2Real)(n < 1 ? 1 : n);
    fmi2Real i_A = r[VR_CURRENT], w = r[VR_SPEED];
    for (long k = 0; k < (n < 1 ? 1 : n); ++k) {
        fmi2Real a1, b1, a2, b2, a3, b3, a4, b4;
        derivatives(r, i_A, w, &a1, &b1);
        derivatives(r, i_A + 0.5 * dt * a1, w + 0.5 * dt * b1, &a2, &b2);
        derivatives(r, i_A + 0.5 * dt * a2, w + 0.5 * dt * b2, &a3, &b3);
        derivatives(r, i_A + dt * a3, w + dt * b3, &a4, &b4);
        i_A += dt / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4);
        w += dt / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4);
    }
    r[VR_CURRENT] = i_A;
    r[VR_SPEED] = w;
}

/* ------------------------------------------------------------ the FMI interface */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    (void)nCategories;
    (void)categories;
    if (c == NULL) return fmi2Error;
    ((Motor *)c)->logging = loggingOn;
    return fmi2OK;
}

static void reset_values(Motor *m) {
    memcpy(m->r, START, sizeof START);
    m->time_s = 0.0;
    m->phase = INSTANTIATED;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn) {
    Motor *m;
    (void)fmuResourceLocation;
    (void)visible;
    if (functions == NULL || functions->allocateMemory == NULL || functions->freeMemory == NULL)
        return NULL;
    m = (Motor *)functions->allocateMemory(1, sizeof(Motor));
    if (m == NULL) return NULL;
    m->cb = *functions;
    snprintf(m->name, sizeof m->name, "%s", instanceName ? instanceName : "dc_motor");
    m->logging = loggingOn;
    reset_values(m);
    if (fmuType != fmi2CoSimulation) {
        fail(m, "fmi2Instantiate", "this FMU is Co-Simulation only");
    } else if (fmuGUID == NULL || strcmp(fmuGUID, DC_MOTOR_GUID) != 0) {
        fail(m, "fmi2Instantiate", "GUID does not match this binary's " DC_MOTOR_GUID);
    } else {
        return m;
    }
    functions->freeMemory(m);
    return NULL;
}

void fmi2FreeInstance(fmi2Component c) {
    Motor *m = (Motor *)c;
    if (m != NULL) m->cb.freeMemory(m);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime, fmi2Boolean stopTimeDefined,
                               fmi2Real stopTime) {
    Motor *m = (Motor *)c;
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    if (m == NULL) return fmi2Error;
    if (m->phase != INSTANTIATED) return fail(m, "fmi2SetupExperiment", "only after instantiation");
    m->time_s = startTime;
    return fmi2OK;
}

static fmi2Status check_parameters(Motor *m) {
    const char *names[] = {"R_Ohm", "L_H", "k_t_N_m_per_A", "J_kg_m2"};
    for (int vr = VR_R_OHM; vr <= VR_J; ++vr) {
        if (!(m->r[vr] > 0.0) || !isfinite(m->r[vr])) {
            say(m, fmi2Error, "logStatusError", "%s = %g: must be finite and > 0", names[vr],
                m->r[vr]);
            return fmi2Error;
        }
    }
    if (!(m->r[VR_B] >= 0.0) || !isfinite(m->r[VR_B]))
        return fail(m, "fmi2ExitInitializationMode", "b_N_m_s_per_rad must be finite and >= 0");
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    Motor *m = (Motor *)c;
    if (m == NULL) return fmi2Error;
    if (m->phase != INSTANTIATED) return fail(m, "fmi2EnterInitializationMode", "wrong state");
    m->phase = INITIALIZATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Motor *m = (Motor *)c;
    if (m == NULL) return fmi2Error;
    if (m->phase != INITIALIZATION) return fail(m, "fmi2ExitInitializationMode", "wrong state");
    if (check_parameters(m) != fmi2OK) {
        m->phase = FAILED;
        return fmi2Error;
    }
    m->phase = STEPPING;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    Motor *m = (Motor *)c;
    if (m == NULL) return fmi2Error;
    if (m->phase != STEPPING && m->phase != INITIALIZATION)
        return fail(m, "fmi2Terminate", "wrong state");
    m->phase = TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    Motor *m = (Motor *)c;
    if (m == NULL) return fmi2Error;
    reset_values(m);
    return fmi2OK;
}

static fmi2Status check_refs(Motor *m, const char *function, const fmi2ValueReference vr[],
                             size_t nvr) {
    if (nvr > 0 && vr == NULL) return fail(m, function, "no value references");
    for (size_t k = 0; k < nvr; ++k) {
        if (vr[k] >= N_REALS) {
            say(m, fmi2Error, "logStatusError", "%s: no Real variable with value reference %u",
                function, (unsigned)vr[k]);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[]) {
    Motor *m = (Motor *)c;
    if (m == NULL) return fmi2Error;
    if (check_refs(m, "fmi2GetReal", vr, nvr) != fmi2OK) return fmi2Error;
    for (size_t k = 0; k < nvr; ++k) value[k] = m->r[vr[k]];
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[]) {
    Motor *m = (Motor *)c;
    if (m == NULL) return fmi2Error;
    if (check_refs(m, "fmi2SetReal", vr, nvr) != fmi2OK) return fmi2Error;
    for (size_t k = 0; k < nvr; ++k) {
        const fmi2ValueReference ref = vr[k];
        if (ref >= VR_SPEED) return fail(m, "fmi2SetReal", "outputs cannot be set");
        if (ref <= VR_B && m->phase != INSTANTIATED && m->phase != INITIALIZATION)
            return fail(m, "fmi2SetReal", "parameters are fixed after initialization");
        if (!isfinite(value[k])) {
            say(m, fmi2Error, "logStatusError", "fmi2SetReal: value reference %u: %g is not finite",
                (unsigned)ref, value[k]);
            return fmi2Error;
        }
        if (ref == VR_U_V && fabs(value[k]) > U_MAX_V) {
            say(m, fmi2Error, "logStatusError", "fmi2SetReal: u_V = %g V outside +-%g V",
                value[k], U_MAX_V);
            return fmi2Error;
        }
    }
    for (size_t k = 0; k < nvr; ++k) m->r[vr[k]] = value[k];
    return fmi2OK;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    Motor *m = (Motor *)c;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (m == NULL) return fmi2Error;
    if (m->phase != STEPPING) return fail(m, "fmi2DoStep", "not initialized");
    if (!(communicationStepSize > 0.0)) return fail(m, "fmi2DoStep", "step size must be > 0");
    if (fabs(currentCommunicationPoint - m->time_s) > 1e-9 * (1.0 + fabs(m->time_s))) {
        say(m, fmi2Error, "logStatusError", "fmi2DoStep: at t = %.9g s, expected t = %.9g s",
            currentCommunicationPoint, m->time_s);
        return fmi2Error;
    }
    integrate(m, communicationStepSize);
    /* the next point from the importer's own clock, never an accumulated sum */
    m->time_s = currentCommunicationPoint + communicationStepSize;
    return fmi2OK;
}

/* Integer, Boolean and String variables: this FMU has none */

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[]) {
    (void)vr;
    (void)value;
    return nvr == 0 ? fmi2OK : fail((Motor *)c, "fmi2GetInteger", "no Integer variables");
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[]) {
    (void)vr;
    (void)value;
    return nvr == 0 ? fmi2OK : fail((Motor *)c, "fmi2GetBoolean", "no Boolean variables");
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[]) {
    (void)vr;
    (void)value;
    return nvr == 0 ? fmi2OK : fail((Motor *)c, "fmi2GetString", "no String variables");
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[]) {
    (void)vr;
    (void)value;
    return nvr == 0 ? fmi2OK : fail((Motor *)c, "fmi2SetInteger", "no Integer variables");
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[]) {
    (void)vr;
    (void)value;
    return nvr == 0 ? fmi2OK : fail((Motor *)c, "fmi2SetBoolean", "no Boolean variables");
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[]) {
    (void)vr;
    (void)value;
    return nvr == 0 ? fmi2OK : fail((Motor *)c, "fmi2SetString", "no String variables");
}

/* FMU state, directional derivatives: declared unsupported in modelDescription.xml */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    (void)FMUstate;
    return unsupported(c, "fmi2GetFMUstate");
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    (void)FMUstate;
    return unsupported(c, "fmi2SetFMUstate");
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    (void)FMUstate;
    return unsupported(c, "fmi2FreeFMUstate");
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    (void)FMUstate;
    (void)size;
    return unsupported(c, "fmi2SerializedFMUstateSize");
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate,
                                 fmi2Byte serializedState[], size_t size) {
    (void)FMUstate;
    (void)serializedState;
    (void)size;
    return unsupported(c, "fmi2SerializeFMUstate");
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[],
                                   size_t size, fmi2FMUstate *FMUstate) {
    (void)serializedState;
    (void)size;
    (void)FMUstate;
    return unsupported(c, "fmi2DeSerializeFMUstate");
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[]) {
    (void)vUnknown_ref;
    (void)nUnknown;
    (void)vKnown_ref;
    (void)nKnown;
    (void)dvKnown;
    (void)dvUnknown;
    return unsupported(c, "fmi2GetDirectionalDerivative");
}

/* Model Exchange: this FMU is Co-Simulation only */

fmi2Status fmi2EnterEventMode(fmi2Component c) { return unsupported(c, "fmi2EnterEventMode"); }

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *fmi2eventInfo) {
    (void)fmi2eventInfo;
    return unsupported(c, "fmi2NewDiscreteStates");
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    return unsupported(c, "fmi2EnterContinuousTimeMode");
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode,
                                       fmi2Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    (void)enterEventMode;
    (void)terminateSimulation;
    return unsupported(c, "fmi2CompletedIntegratorStep");
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    (void)time;
    return unsupported(c, "fmi2SetTime");
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    (void)x;
    (void)nx;
    return unsupported(c, "fmi2SetContinuousStates");
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives_[], size_t nx) {
    (void)derivatives_;
    (void)nx;
    return unsupported(c, "fmi2GetDerivatives");
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    (void)eventIndicators;
    (void)ni;
    return unsupported(c, "fmi2GetEventIndicators");
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    (void)x;
    (void)nx;
    return unsupported(c, "fmi2GetContinuousStates");
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    (void)x_nominal;
    (void)nx;
    return unsupported(c, "fmi2GetNominalsOfContinuousStates");
}

/* Co-Simulation extras: no input interpolation, no output derivatives, no asynchronous steps */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return unsupported(c, "fmi2SetRealInputDerivatives");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                        size_t nvr, const fmi2Integer order[], fmi2Real value[]) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return unsupported(c, "fmi2GetRealOutputDerivatives");
}

fmi2Status fmi2CancelStep(fmi2Component c) { return unsupported(c, "fmi2CancelStep"); }

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s;
    (void)value;
    return unsupported(c, "fmi2GetStatus");
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    Motor *m = (Motor *)c;
    if (m == NULL) return fmi2Error;
    if (s != fmi2LastSuccessfulTime || value == NULL) return unsupported(c, "fmi2GetRealStatus");
    *value = m->time_s;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s;
    (void)value;
    return unsupported(c, "fmi2GetIntegerStatus");
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    (void)s;
    (void)value;
    return unsupported(c, "fmi2GetBooleanStatus");
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)s;
    (void)value;
    return unsupported(c, "fmi2GetStringStatus");
}
