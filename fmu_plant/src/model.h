/*
 * Interface between the equations (model.c), the integrators (solver.c) and the FMI API
 * (fmi2Functions.c). Nothing here is FMI-version specific except the status type.
 */
#ifndef FJR_MODEL_H
#define FJR_MODEL_H

#include <stddef.h>

#include "fmi2Functions.h"
#include "config.h"

/* Everything that defines the model's behaviour from now on; the FMU state is this struct
 * plus the instance's time and mode, so it is copied as plain bytes (no pointers inside). */
typedef struct {
    /* inputs, held constant over a communication step */
    double tau[N_JOINTS];
    double d_link[N_JOINTS];
    double d_motor[N_JOINTS];
    /* parameters */
    double m[N_JOINTS], l[N_JOINTS], lc[N_JOINTS], I[N_JOINTS];
    double g;
    double K[N_JOINTS], J[N_JOINTS], B[N_JOINTS], r[N_JOINTS];
    double fv[N_JOINTS], fc[N_JOINTS];
    double fc_eps;
    double tau_max;
    int coupling;
    double q0[N_JOINTS], qd0[N_JOINTS], qm0[N_JOINTS], qmd0[N_JOINTS];
    int start_at_equilibrium;
    double h_max;
    int solver;
    double rtol;
    /* continuous state: q1 q2 qd1 qd2 qm1 qm2 qmd1 qmd2 */
    double x[N_STATES];
    /* step size proposed by the adaptive solver at the end of the last step (0: none yet) */
    double h_next;
} ModelData;

typedef enum {
    ModelStartAndEnd = 1 << 0,
    ModelInstantiated = 1 << 1,
    ModelInitializationMode = 1 << 2,
    ModelStepComplete = 1 << 3,
    ModelStepFailed = 1 << 4,
    ModelTerminated = 1 << 5
} ModelState;

typedef struct {
    char instanceName[128];
    fmi2CallbackFunctions callbacks;
    int loggingOn;
    ModelState state;
    double time;       /* current communication point */
    int stateIsInitial; /* x has been computed from the start values and parameters */
    ModelData md;
} ModelInstance;

/* implemented in fmi2Functions.c: always forwarded to the environment's logger */
void logError(const ModelInstance *comp, const char *format, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 2, 3)))
#endif
    ;

/* model.c */
void setStartValues(ModelData *md);
fmi2Status getRealVariable(ModelInstance *comp, ValueReference vr, double *value);
fmi2Status setRealVariable(ModelInstance *comp, ValueReference vr, double value);
fmi2Status getIntegerVariable(ModelInstance *comp, ValueReference vr, int *value);
fmi2Status setIntegerVariable(ModelInstance *comp, ValueReference vr, int value);
fmi2Status getBooleanVariable(ModelInstance *comp, ValueReference vr, int *value);
fmi2Status setBooleanVariable(ModelInstance *comp, ValueReference vr, int value);
fmi2Status validateParameters(ModelInstance *comp);
fmi2Status initializeState(ModelInstance *comp);
fmi2Status advanceState(ModelInstance *comp, double stepSize);
const char *variableName(ValueReference vr);

/* the right-hand side x' = f(x) with inputs frozen; returns 0, or -1 if D(q) is singular */
int derivatives(const ModelData *md, const double tauApplied[N_JOINTS], const double x[N_STATES],
                double dx[N_STATES]);

#endif /* FJR_MODEL_H */
