/*
 * FMI 2.0 Co-Simulation API of FJRPlant: instance life cycle, the state machine, logging,
 * variable access checks and FMU state (de)serialisation. The equations are in model.c.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "model.h"

/* ---- causality per value reference, from the table in config.h ---- */

enum { Causality_input = 1, Causality_output = 2, Causality_parameter = 3 };
#define FJR_CAUSALITY_ENTRY(id, name, type, causality, variability, start, unit, description) Causality_##causality,
static const unsigned char causalityOf[N_VARIABLES] = {FJR_VARIABLES(FJR_CAUSALITY_ENTRY)};

/* ---- logging ---- */

static void logMessage(const ModelInstance *comp, fmi2Status status, const char *category, const char *format,
                       va_list args) {
    char message[1024];
    char escaped[2 * sizeof(message)];
    size_t i, n = 0;
    if (!comp || !comp->callbacks.logger) return;
    vsnprintf(message, sizeof(message), format, args);
    /* the message itself is passed as the format (no variadic arguments), so loggers that do not
     * expand printf arguments (e.g. plain ctypes callbacks) still receive the full text */
    for (i = 0; message[i] != '\0'; i++) {
        if (message[i] == '%') escaped[n++] = '%';
        escaped[n++] = message[i];
    }
    escaped[n] = '\0';
    comp->callbacks.logger(comp->callbacks.componentEnvironment, comp->instanceName, status, category, escaped);
}

void logError(const ModelInstance *comp, const char *format, ...) {
    va_list args;
    va_start(args, format);
    /* errors are always reported, whatever loggingOn says: they explain an fmi2Error */
    logMessage(comp, fmi2Error, "logStatusError", format, args);
    va_end(args);
}

static void logCall(const ModelInstance *comp, const char *format, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 2, 3)))
#endif
    ;
static void logCall(const ModelInstance *comp, const char *format, ...) {
    va_list args;
    if (!comp || !comp->loggingOn) return;
    va_start(args, format);
    logMessage(comp, fmi2OK, "logFmiCalls", format, args);
    va_end(args);
}

/* ---- state machine ---- */

static const char *stateName(ModelState s) {
    switch (s) {
        case ModelStartAndEnd: return "startAndEnd";
        case ModelInstantiated: return "instantiated";
        case ModelInitializationMode: return "initializationMode";
        case ModelStepComplete: return "stepComplete";
        case ModelStepFailed: return "stepFailed";
        case ModelTerminated: return "terminated";
    }
    return "unknown";
}

#define ANY_STATE_BUT_START (ModelInstantiated | ModelInitializationMode | ModelStepComplete | ModelStepFailed | ModelTerminated)

static int allowed(ModelInstance *comp, const char *function, int mask) {
    if (!comp) return 0;
    if (!(comp->state & mask)) {
        logError(comp, "%s: expected the instance to be in a state that allows this call but it is in state %s.",
                 function, stateName(comp->state));
        return 0;
    }
    return 1;
}

static int notNull(ModelInstance *comp, const char *function, const void *p, const char *argument, size_t n) {
    if (n > 0 && !p) {
        logError(comp, "%s: expected argument '%s' to be a valid pointer but was NULL.", function, argument);
        return 0;
    }
    return 1;
}

static int validVr(ModelInstance *comp, const char *function, fmi2ValueReference vr) {
    if (vr >= (fmi2ValueReference)N_VARIABLES) {
        logError(comp, "%s: expected a value reference < %d but was %u.", function, (int)N_VARIABLES, (unsigned)vr);
        return 0;
    }
    return 1;
}

/* may the environment set variable vr now? */
static int settable(ModelInstance *comp, const char *function, fmi2ValueReference vr) {
    const int c = causalityOf[vr];
    if (c == Causality_input && (comp->state & (ModelInstantiated | ModelInitializationMode | ModelStepComplete)))
        return 1;
    if (c == Causality_parameter && (comp->state & (ModelInstantiated | ModelInitializationMode))) return 1;
    logError(comp, "%s: expected %s to be an input, or a parameter before initialization ends, but it is %s "
             "and the instance is in state %s.",
             function, variableName((ValueReference)vr),
             c == Causality_output ? "an output" : (c == Causality_parameter ? "a fixed parameter" : "an input"),
             stateName(comp->state));
    return 0;
}

/* outputs read before the first step are those of the initial state */
static fmi2Status ensureInitialState(ModelInstance *comp) {
    if ((comp->state & (ModelInstantiated | ModelInitializationMode)) && !comp->stateIsInitial) {
        return initializeState(comp);
    }
    return fmi2OK;
}

/* ---- inquiry, logging ---- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    ModelInstance *comp = (ModelInstance *)c;
    (void)nCategories;
    (void)categories;
    if (!allowed(comp, "fmi2SetDebugLogging", ANY_STATE_BUT_START)) return fmi2Error;
    comp->loggingOn = loggingOn ? 1 : 0;
    return fmi2OK;
}

/* ---- creation and destruction ---- */

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    ModelInstance *comp;
    (void)fmuResourceLocation;
    (void)visible;
    if (!functions || !functions->allocateMemory || !functions->freeMemory) return NULL;
    if (fmuType != fmi2CoSimulation || !fmuGUID || strcmp(fmuGUID, INSTANTIATION_TOKEN) != 0) {
        if (functions->logger) {
            functions->logger(functions->componentEnvironment, instanceName ? instanceName : "", fmi2Error,
                              "logStatusError",
                              "fmi2Instantiate: expected fmuType = fmi2CoSimulation (%d) and GUID %s but was %d and %s.",
                              (int)fmi2CoSimulation, INSTANTIATION_TOKEN, (int)fmuType, fmuGUID ? fmuGUID : "NULL");
        }
        return NULL;
    }
    comp = (ModelInstance *)functions->allocateMemory(1, sizeof(ModelInstance));
    if (!comp) return NULL;
    memset(comp, 0, sizeof(*comp));
    if (instanceName) {
        strncpy(comp->instanceName, instanceName, sizeof(comp->instanceName) - 1);
    }
    comp->callbacks = *functions;
    comp->loggingOn = loggingOn ? 1 : 0;
    comp->state = ModelInstantiated;
    setStartValues(&comp->md);
    logCall(comp, "fmi2Instantiate: %s", comp->instanceName);
    return comp;
}

void fmi2FreeInstance(fmi2Component c) {
    ModelInstance *comp = (ModelInstance *)c;
    if (!comp) return;
    comp->callbacks.freeMemory(comp);
}

/* ---- initialisation, termination, reset ---- */

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    ModelInstance *comp = (ModelInstance *)c;
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    if (!allowed(comp, "fmi2SetupExperiment", ModelInstantiated)) return fmi2Error;
    if (!isfinite(startTime)) {
        logError(comp, "fmi2SetupExperiment: expected a finite startTime but was %g.", startTime);
        return fmi2Error;
    }
    comp->time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    ModelInstance *comp = (ModelInstance *)c;
    if (!allowed(comp, "fmi2EnterInitializationMode", ModelInstantiated)) return fmi2Error;
    comp->state = ModelInitializationMode;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    ModelInstance *comp = (ModelInstance *)c;
    if (!allowed(comp, "fmi2ExitInitializationMode", ModelInitializationMode)) return fmi2Error;
    if (initializeState(comp) != fmi2OK) return fmi2Error; /* stays in initialization mode */
    comp->state = ModelStepComplete;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    ModelInstance *comp = (ModelInstance *)c;
    if (!allowed(comp, "fmi2Terminate", ModelStepComplete | ModelStepFailed)) return fmi2Error;
    comp->state = ModelTerminated;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    ModelInstance *comp = (ModelInstance *)c;
    if (!allowed(comp, "fmi2Reset", ANY_STATE_BUT_START)) return fmi2Error;
    comp->state = ModelInstantiated;
    comp->time = 0.0;
    comp->stateIsInitial = 0;
    setStartValues(&comp->md);
    return fmi2OK;
}

/* ---- getting and setting values ---- */

#define BEGIN_ACCESS(F, MASK)                                              \
    ModelInstance *comp = (ModelInstance *)c;                              \
    size_t i;                                                              \
    if (!allowed(comp, #F, MASK)) return fmi2Error;                        \
    if (!notNull(comp, #F, vr, "vr", nvr) || !notNull(comp, #F, value, "value", nvr)) return fmi2Error;

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    BEGIN_ACCESS(fmi2GetReal, ANY_STATE_BUT_START)
    for (i = 0; i < nvr; i++) {
        if (!validVr(comp, "fmi2GetReal", vr[i])) return fmi2Error;
        if (causalityOf[vr[i]] == Causality_output && ensureInitialState(comp) != fmi2OK) return fmi2Error;
        if (getRealVariable(comp, (ValueReference)vr[i], &value[i]) != fmi2OK) return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    BEGIN_ACCESS(fmi2GetInteger, ANY_STATE_BUT_START)
    for (i = 0; i < nvr; i++) {
        int v;
        if (!validVr(comp, "fmi2GetInteger", vr[i])) return fmi2Error;
        if (getIntegerVariable(comp, (ValueReference)vr[i], &v) != fmi2OK) return fmi2Error;
        value[i] = v;
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    BEGIN_ACCESS(fmi2GetBoolean, ANY_STATE_BUT_START)
    for (i = 0; i < nvr; i++) {
        int v;
        if (!validVr(comp, "fmi2GetBoolean", vr[i])) return fmi2Error;
        if (getBooleanVariable(comp, (ValueReference)vr[i], &v) != fmi2OK) return fmi2Error;
        value[i] = v ? fmi2True : fmi2False;
    }
    return fmi2OK;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    BEGIN_ACCESS(fmi2GetString, ANY_STATE_BUT_START)
    for (i = 0; i < nvr; i++) {
        logError(comp, "fmi2GetString: expected the value reference of a String variable but was %u "
                 "(this FMU has no String variables).", (unsigned)vr[i]);
        return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    BEGIN_ACCESS(fmi2SetReal, ModelInstantiated | ModelInitializationMode | ModelStepComplete)
    for (i = 0; i < nvr; i++) {
        if (!validVr(comp, "fmi2SetReal", vr[i]) || !settable(comp, "fmi2SetReal", vr[i])) return fmi2Error;
        if (setRealVariable(comp, (ValueReference)vr[i], value[i]) != fmi2OK) return fmi2Error;
        /* before the first step every parameter and d_link shape the initial state */
        if (comp->state != ModelStepComplete) comp->stateIsInitial = 0;
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    BEGIN_ACCESS(fmi2SetInteger, ModelInstantiated | ModelInitializationMode | ModelStepComplete)
    for (i = 0; i < nvr; i++) {
        if (!validVr(comp, "fmi2SetInteger", vr[i]) || !settable(comp, "fmi2SetInteger", vr[i])) return fmi2Error;
        if (setIntegerVariable(comp, (ValueReference)vr[i], value[i]) != fmi2OK) return fmi2Error;
        comp->stateIsInitial = 0;
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    BEGIN_ACCESS(fmi2SetBoolean, ModelInstantiated | ModelInitializationMode | ModelStepComplete)
    for (i = 0; i < nvr; i++) {
        if (!validVr(comp, "fmi2SetBoolean", vr[i]) || !settable(comp, "fmi2SetBoolean", vr[i])) return fmi2Error;
        if (setBooleanVariable(comp, (ValueReference)vr[i], value[i] != fmi2False) != fmi2OK) return fmi2Error;
        comp->stateIsInitial = 0;
    }
    return fmi2OK;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    BEGIN_ACCESS(fmi2SetString, ModelInstantiated | ModelInitializationMode | ModelStepComplete)
    for (i = 0; i < nvr; i++) {
        logError(comp, "fmi2SetString: expected the value reference of a String variable but was %u "
                 "(this FMU has no String variables).", (unsigned)vr[i]);
        return fmi2Error;
    }
    return fmi2OK;
}

/* ---- FMU state: a flat snapshot of the instance (no pointers), serialised as its bytes ---- */

#define SNAPSHOT_MAGIC 0x464A5231u /* "FJR1" */

typedef struct {
    unsigned int magic;
    unsigned int size;
    ModelState state;
    int stateIsInitial;
    double time;
    ModelData md;
} Snapshot;

static void takeSnapshot(const ModelInstance *comp, Snapshot *s) {
    memset(s, 0, sizeof(*s));
    s->magic = SNAPSHOT_MAGIC;
    s->size = (unsigned int)sizeof(Snapshot);
    s->state = comp->state;
    s->stateIsInitial = comp->stateIsInitial;
    s->time = comp->time;
    s->md = comp->md;
}

static fmi2Status restoreSnapshot(ModelInstance *comp, const Snapshot *s, const char *function) {
    if (s->magic != SNAPSHOT_MAGIC || s->size != sizeof(Snapshot)) {
        logError(comp, "%s: expected an FJRPlant state (magic 0x%08X, %u bytes) but found magic 0x%08X, %u bytes.",
                 function, SNAPSHOT_MAGIC, (unsigned)sizeof(Snapshot), s->magic, s->size);
        return fmi2Error;
    }
    comp->state = s->state;
    comp->stateIsInitial = s->stateIsInitial;
    comp->time = s->time;
    comp->md = s->md;
    return fmi2OK;
}

#define STATE_MASK (ModelInstantiated | ModelInitializationMode | ModelStepComplete | ModelStepFailed | ModelTerminated)

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    ModelInstance *comp = (ModelInstance *)c;
    Snapshot *s;
    if (!allowed(comp, "fmi2GetFMUstate", STATE_MASK)) return fmi2Error;
    if (!notNull(comp, "fmi2GetFMUstate", FMUstate, "FMUstate", 1)) return fmi2Error;
    s = (Snapshot *)*FMUstate;
    if (!s) {
        s = (Snapshot *)comp->callbacks.allocateMemory(1, sizeof(Snapshot));
        if (!s) {
            logError(comp, "fmi2GetFMUstate: expected to allocate %u bytes but allocateMemory returned NULL.",
                     (unsigned)sizeof(Snapshot));
            return fmi2Error;
        }
        *FMUstate = s;
    }
    takeSnapshot(comp, s);
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    ModelInstance *comp = (ModelInstance *)c;
    if (!allowed(comp, "fmi2SetFMUstate", STATE_MASK)) return fmi2Error;
    if (!notNull(comp, "fmi2SetFMUstate", FMUstate, "FMUstate", 1)) return fmi2Error;
    return restoreSnapshot(comp, (const Snapshot *)FMUstate, "fmi2SetFMUstate");
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    ModelInstance *comp = (ModelInstance *)c;
    if (!comp) return fmi2Error;
    if (FMUstate && *FMUstate) {
        comp->callbacks.freeMemory(*FMUstate);
        *FMUstate = NULL;
    }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    ModelInstance *comp = (ModelInstance *)c;
    (void)FMUstate;
    if (!allowed(comp, "fmi2SerializedFMUstateSize", STATE_MASK)) return fmi2Error;
    if (!notNull(comp, "fmi2SerializedFMUstateSize", size, "size", 1)) return fmi2Error;
    *size = sizeof(Snapshot);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    ModelInstance *comp = (ModelInstance *)c;
    if (!allowed(comp, "fmi2SerializeFMUstate", STATE_MASK)) return fmi2Error;
    if (!notNull(comp, "fmi2SerializeFMUstate", FMUstate, "FMUstate", 1) ||
        !notNull(comp, "fmi2SerializeFMUstate", serializedState, "serializedState", 1))
        return fmi2Error;
    if (size != sizeof(Snapshot)) {
        logError(comp, "fmi2SerializeFMUstate: expected size = %u but was %u.", (unsigned)sizeof(Snapshot),
                 (unsigned)size);
        return fmi2Error;
    }
    memcpy(serializedState, FMUstate, sizeof(Snapshot));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    ModelInstance *comp = (ModelInstance *)c;
    Snapshot probe;
    if (!allowed(comp, "fmi2DeSerializeFMUstate", STATE_MASK)) return fmi2Error;
    if (!notNull(comp, "fmi2DeSerializeFMUstate", serializedState, "serializedState", 1) ||
        !notNull(comp, "fmi2DeSerializeFMUstate", FMUstate, "FMUstate", 1))
        return fmi2Error;
    if (size != sizeof(Snapshot)) {
        logError(comp, "fmi2DeSerializeFMUstate: expected %u bytes but was %u.", (unsigned)sizeof(Snapshot),
                 (unsigned)size);
        return fmi2Error;
    }
    memcpy(&probe, serializedState, sizeof(Snapshot));
    if (probe.magic != SNAPSHOT_MAGIC || probe.size != sizeof(Snapshot)) {
        logError(comp, "fmi2DeSerializeFMUstate: expected an FJRPlant state (magic 0x%08X) but found magic 0x%08X.",
                 SNAPSHOT_MAGIC, probe.magic);
        return fmi2Error;
    }
    if (!*FMUstate) {
        *FMUstate = comp->callbacks.allocateMemory(1, sizeof(Snapshot));
        if (!*FMUstate) {
            logError(comp, "fmi2DeSerializeFMUstate: expected to allocate %u bytes but allocateMemory returned NULL.",
                     (unsigned)sizeof(Snapshot));
            return fmi2Error;
        }
    }
    memcpy(*FMUstate, &probe, sizeof(Snapshot));
    return fmi2OK;
}

/* ---- not provided (capability flags are false in modelDescription.xml) ---- */

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    logError((ModelInstance *)c, "fmi2GetDirectionalDerivative: expected providesDirectionalDerivative = true "
             "but this FMU does not provide directional derivatives.");
    return fmi2Error;
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    logError((ModelInstance *)c, "fmi2SetRealInputDerivatives: expected maxOutputDerivativeOrder > 0 "
             "but this FMU holds inputs constant over a step (canInterpolateInputs = false).");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    logError((ModelInstance *)c, "fmi2GetRealOutputDerivatives: expected maxOutputDerivativeOrder > 0 "
             "but this FMU provides no output derivatives.");
    return fmi2Error;
}

/* ---- stepping ---- */

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    ModelInstance *comp = (ModelInstance *)c;
    /* masters accumulate time in different ways: accept a few ulps of disagreement (1e-9 relative) */
    const double tolerance = 1e-9 * fmax(1.0, fabs(comp ? comp->time : 0.0));
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!allowed(comp, "fmi2DoStep", ModelStepComplete)) return fmi2Error;
    if (!(fabs(currentCommunicationPoint - comp->time) <= tolerance)) {
        logError(comp, "fmi2DoStep: expected currentCommunicationPoint = %.16g but was %.16g.", comp->time,
                 currentCommunicationPoint);
        return fmi2Error;
    }
    if (!(communicationStepSize > 0.0) || !isfinite(communicationStepSize)) {
        logError(comp, "fmi2DoStep: expected a finite communicationStepSize > 0 but was %g.", communicationStepSize);
        return fmi2Error;
    }
    if (advanceState(comp, communicationStepSize) != fmi2OK) {
        comp->state = ModelStepFailed;
        return fmi2Error;
    }
    comp->time = currentCommunicationPoint + communicationStepSize;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    ModelInstance *comp = (ModelInstance *)c;
    logError(comp, "fmi2CancelStep: expected an asynchronous step to cancel but this FMU steps synchronously.");
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    ModelInstance *comp = (ModelInstance *)c;
    if (!allowed(comp, "fmi2GetStatus", ANY_STATE_BUT_START) || !notNull(comp, "fmi2GetStatus", value, "value", 1))
        return fmi2Error;
    if (s != fmi2DoStepStatus) return fmi2Discard;
    *value = comp->state == ModelStepFailed ? fmi2Error : fmi2OK;
    return fmi2OK;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    ModelInstance *comp = (ModelInstance *)c;
    if (!allowed(comp, "fmi2GetRealStatus", ANY_STATE_BUT_START) ||
        !notNull(comp, "fmi2GetRealStatus", value, "value", 1))
        return fmi2Error;
    if (s != fmi2LastSuccessfulTime) return fmi2Discard;
    *value = comp->time;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)c; (void)s; (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    ModelInstance *comp = (ModelInstance *)c;
    if (!comp || !value) return fmi2Error;
    if (s != fmi2Terminated) return fmi2Discard;
    *value = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)c; (void)s; (void)value;
    return fmi2Discard;
}
