/*
 * FMI 3.0 Co-Simulation layer shared by the LS-BUS FMUs of this folder (fmi3_model.h).
 *
 * It keeps the state machine of FMI 3.0 CS with event mode (a call in the wrong state returns
 * fmi3Error with a logger message naming the function and the state), checks pointers and array
 * sizes, and forwards each variable to the model. Functions these FMUs do not provide (Model
 * Exchange, Scheduled Execution, FMU states, derivatives, the types Float32, Int8..UInt32,
 * String) return fmi3Error with a message, except for empty arrays (nothing to do).
 *
 * Only the fmi3 symbols are exported (compiled with -fvisibility=hidden; fmi3Functions.h marks
 * them); FMI3_FUNCTION_PREFIX may be defined by an importer that links the sources statically.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3_model.h"

#define ANY (ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_STEP | ST_TERMINATED | ST_ERROR | ST_CONFIGURATION)
#define GETTABLE (ST_INIT | ST_EVENT | ST_STEP | ST_TERMINATED | ST_ERROR)
#define SETTABLE (ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_STEP)
#define IN ((Instance *)instance)

static const char *state_name(int s) {
    switch (s) {
    case ST_INSTANTIATED: return "Instantiated";
    case ST_INIT: return "Initialization Mode";
    case ST_EVENT: return "Event Mode";
    case ST_STEP: return "Step Mode";
    case ST_TERMINATED: return "Terminated";
    case ST_ERROR: return "Error";
    case ST_CONFIGURATION: return "Configuration Mode";
    default: return "?";
    }
}

void fmu_log(Instance *in, fmi3Status status, const char *category, const char *fmt, ...) {
    char msg[1024];
    va_list ap;
    if (!in || !in->logMessage || (status == fmi3OK && !in->loggingOn)) return;
    va_start(ap, fmt);
    vsnprintf(msg, sizeof msg, fmt, ap);
    va_end(ap);
    in->logMessage(in->env, status, category, msg);
}

int64_t fmu_ns(double t) { return (int64_t)llround(t * 1e9); }

static int allowed(Instance *in, const char *fn, int mask) {
    if (!in) return 0;
    if (in->state & mask) return 1;
    fmu_log(in, fmi3Error, "logStatusError", "%s: illegal call in state %s", fn, state_name(in->state));
    return 0;
}

static fmi3Status done(Instance *in, fmi3Status s) {
    if (s == fmi3Error || s == fmi3Fatal) in->state = ST_ERROR;
    return s;
}

#ifdef LSBUS_TRACE  /* -DLSBUS_TRACE: every call in the log (debugging an importer) */
#define TRACE(fn) fmu_log(IN, fmi3OK, "Calls", "%s t=%.9f", fn, IN ? IN->time : 0.0)
#else
#define TRACE(fn) ((void)0)
#endif
#define CHECK(fn, mask) do { TRACE(fn); if (!allowed(IN, fn, mask)) return fmi3Error; } while (0)
#define NOT_SUPPORTED(fn) do { fmu_log(IN, fmi3Error, "logStatusError", fn ": not supported by this FMU"); \
                               return fmi3Error; } while (0)

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    (void)nCategories; (void)categories;
    CHECK("fmi3SetDebugLogging", ANY);
    IN->loggingOn = loggingOn ? 1 : 0;
    return fmi3OK;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    if (logMessage) logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                               "fmi3InstantiateModelExchange: this FMU supports Co-Simulation only");
    (void)instanceName;
    return NULL;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    if (logMessage) logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                               "fmi3InstantiateScheduledExecution: this FMU supports Co-Simulation only");
    return NULL;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment, fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    Instance *in;
    (void)resourcePath; (void)visible; (void)earlyReturnAllowed; (void)requiredIntermediateVariables;
    (void)nRequiredIntermediateVariables; (void)intermediateUpdate;
    if (!instanceName) instanceName = "";
    if (instantiationToken && strcmp(instantiationToken, MODEL_TOKEN) != 0) {
        if (logMessage) logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                                   "fmi3InstantiateCoSimulation: wrong instantiationToken (not this FMU's)");
        return NULL;
    }
    if (MODEL_NEEDS_EVENT_MODE && !eventModeUsed) {
        if (logMessage) logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                                   "fmi3InstantiateCoSimulation: this FMU exchanges LS-BUS operations through clocks "
                                   "and needs an importer with event mode (eventModeUsed = true)");
        return NULL;
    }
    in = calloc(1, sizeof *in);
    if (!in) return NULL;
    in->name = malloc(strlen(instanceName) + 1);
    if (!in->name) { free(in); return NULL; }
    strcpy(in->name, instanceName);
    in->env = instanceEnvironment;
    in->logMessage = logMessage;
    in->loggingOn = loggingOn ? 1 : 0;
    in->state = ST_INSTANTIATED;
    in->model = model_new(in);
    if (!in->model) {
        if (logMessage) logMessage(instanceEnvironment, fmi3Error, "logStatusError", "out of memory");
        free(in->name);
        free(in);
        return NULL;
    }
    return in;
}

void fmi3FreeInstance(fmi3Instance instance) {
    if (!instance) return;
    model_free(IN->model);
    free(IN->name);
    free(IN);
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    CHECK("fmi3EnterInitializationMode", ST_INSTANTIATED);
    IN->time = startTime;
    IN->state = ST_INIT;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    fmi3Status s;
    CHECK("fmi3ExitInitializationMode", ST_INIT);
    s = model_exit_init(IN);
    if (s > fmi3Warning) return done(IN, s);
    IN->state = ST_EVENT;  /* CS with event mode: the FMU is in Event Mode afterwards */
    return s;
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    CHECK("fmi3EnterEventMode", ST_STEP);
    IN->state = ST_EVENT;
    return done(IN, model_enter_event_mode(IN));
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    CHECK("fmi3Terminate", ST_EVENT | ST_STEP);
    IN->state = ST_TERMINATED;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    void *m;
    CHECK("fmi3Reset", ANY);
    m = model_new(IN);
    if (!m) { fmu_log(IN, fmi3Error, "logStatusError", "fmi3Reset: out of memory"); return fmi3Error; }
    model_free(IN->model);
    IN->model = m;
    IN->time = 0.0;
    IN->state = ST_INSTANTIATED;
    return fmi3OK;
}

/* getters and setters of the types the models use */
#define ARRAYS(fn) do { if (nValueReferences > 0 && (!valueReferences || !values)) { \
        fmu_log(IN, fmi3Error, "logStatusError", fn ": NULL array"); return fmi3Error; } \
    if (nValues != nValueReferences) { \
        fmu_log(IN, fmi3Error, "logStatusError", fn ": nValues %zu != nValueReferences %zu (no arrays here)", \
                nValues, nValueReferences); return fmi3Error; } } while (0)

#define GETTER(T, fnname, hook) \
fmi3Status fnname(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, \
                  T values[], size_t nValues) { \
    size_t i; fmi3Status s = fmi3OK, r; \
    CHECK(#fnname, GETTABLE); ARRAYS(#fnname); \
    for (i = 0; i < nValueReferences; i++) { r = hook(IN, valueReferences[i], &values[i]); if (r > s) s = r; } \
    return s; }

#define SETTER(T, fnname, hook) \
fmi3Status fnname(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, \
                  const T values[], size_t nValues) { \
    size_t i; fmi3Status s = fmi3OK, r; \
    CHECK(#fnname, SETTABLE); ARRAYS(#fnname); \
    for (i = 0; i < nValueReferences; i++) { r = hook(IN, valueReferences[i], values[i]); if (r > s) s = r; } \
    return s; }

GETTER(fmi3Float64, fmi3GetFloat64, model_get_float64)
SETTER(fmi3Float64, fmi3SetFloat64, model_set_float64)
GETTER(fmi3Int64, fmi3GetInt64, model_get_int64)
SETTER(fmi3Int64, fmi3SetInt64, model_set_int64)
GETTER(fmi3UInt64, fmi3GetUInt64, model_get_uint64)
SETTER(fmi3UInt64, fmi3SetUInt64, model_set_uint64)
GETTER(fmi3Boolean, fmi3GetBoolean, model_get_boolean)
SETTER(fmi3Boolean, fmi3SetBoolean, model_set_boolean)

#define UNUSED_GETTER(T, fnname) \
fmi3Status fnname(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, \
                  T values[], size_t nValues) { \
    (void)valueReferences; (void)values; (void)nValues; CHECK(#fnname, GETTABLE); \
    if (nValueReferences == 0) return fmi3OK; \
    fmu_log(IN, fmi3Error, "logStatusError", #fnname ": no variable of this type (vr %u)", valueReferences[0]); \
    return fmi3Error; }
#define UNUSED_SETTER(T, fnname) \
fmi3Status fnname(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, \
                  const T values[], size_t nValues) { \
    (void)valueReferences; (void)values; (void)nValues; CHECK(#fnname, SETTABLE); \
    if (nValueReferences == 0) return fmi3OK; \
    fmu_log(IN, fmi3Error, "logStatusError", #fnname ": no variable of this type (vr %u)", valueReferences[0]); \
    return fmi3Error; }

UNUSED_GETTER(fmi3Float32, fmi3GetFloat32)
UNUSED_GETTER(fmi3Int8, fmi3GetInt8)
UNUSED_GETTER(fmi3UInt8, fmi3GetUInt8)
UNUSED_GETTER(fmi3Int16, fmi3GetInt16)
UNUSED_GETTER(fmi3UInt16, fmi3GetUInt16)
UNUSED_GETTER(fmi3Int32, fmi3GetInt32)
UNUSED_GETTER(fmi3UInt32, fmi3GetUInt32)
UNUSED_GETTER(fmi3String, fmi3GetString)
UNUSED_SETTER(fmi3Float32, fmi3SetFloat32)
UNUSED_SETTER(fmi3Int8, fmi3SetInt8)
UNUSED_SETTER(fmi3UInt8, fmi3SetUInt8)
UNUSED_SETTER(fmi3Int16, fmi3SetInt16)
UNUSED_SETTER(fmi3UInt16, fmi3SetUInt16)
UNUSED_SETTER(fmi3Int32, fmi3SetInt32)
UNUSED_SETTER(fmi3UInt32, fmi3SetUInt32)
UNUSED_SETTER(fmi3String, fmi3SetString)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    size_t i;
    fmi3Status s = fmi3OK, r;
    CHECK("fmi3GetBinary", GETTABLE);
    ARRAYS("fmi3GetBinary");
    if (nValueReferences > 0 && !valueSizes) return fmi3Error;
    for (i = 0; i < nValueReferences; i++) {
        const uint8_t *p = NULL;
        size_t n = 0;
        r = model_get_binary(IN, valueReferences[i], &p, &n);
        values[i] = p;
        valueSizes[i] = n;
        if (r > s) s = r;
    }
    return done(IN, s);
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         const size_t valueSizes[], const fmi3Binary values[], size_t nValues) {
    size_t i;
    fmi3Status s = fmi3OK, r;
    CHECK("fmi3SetBinary", SETTABLE);
    ARRAYS("fmi3SetBinary");
    if (nValueReferences > 0 && !valueSizes) return fmi3Error;
    for (i = 0; i < nValueReferences; i++) {
        if (valueSizes[i] > 0 && !values[i]) {
            fmu_log(IN, fmi3Error, "logStatusError", "fmi3SetBinary: NULL value of %zu bytes", valueSizes[i]);
            return fmi3Error;
        }
        r = model_set_binary(IN, valueReferences[i], values[i], valueSizes[i]);
        if (r > s) s = r;
    }
    return s;
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Clock values[]) {
    size_t i;
    fmi3Status s = fmi3OK, r;
    CHECK("fmi3GetClock", ST_EVENT | ST_INIT);
    if (nValueReferences > 0 && (!valueReferences || !values)) return fmi3Error;
    for (i = 0; i < nValueReferences; i++) {
        r = model_get_clock(IN, valueReferences[i], &values[i]);
        if (r > s) s = r;
    }
    return s;
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        const fmi3Clock values[]) {
    size_t i;
    fmi3Status s = fmi3OK, r;
    CHECK("fmi3SetClock", ST_EVENT);
    if (nValueReferences > 0 && (!valueReferences || !values)) return fmi3Error;
    for (i = 0; i < nValueReferences; i++) {
        r = model_set_clock(IN, valueReferences[i], values[i]);
        if (r > s) s = r;
    }
    return s;
}

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]) {
    size_t i;
    CHECK("fmi3GetIntervalDecimal", ST_INIT | ST_EVENT | ST_STEP);
    if (nValueReferences > 0 && (!valueReferences || !intervals || !qualifiers)) return fmi3Error;
    for (i = 0; i < nValueReferences; i++) {
        int64_t ns = 0;
        if (model_get_interval(IN, valueReferences[i], &ns, &qualifiers[i]) != fmi3OK) return fmi3Error;
        intervals[i] = (double)ns * 1e-9;
    }
    return fmi3OK;
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                   fmi3IntervalQualifier qualifiers[]) {
    size_t i;
    CHECK("fmi3GetIntervalFraction", ST_INIT | ST_EVENT | ST_STEP);
    if (nValueReferences > 0 && (!valueReferences || !counters || !resolutions || !qualifiers)) return fmi3Error;
    for (i = 0; i < nValueReferences; i++) {
        int64_t ns = 0;
        if (model_get_interval(IN, valueReferences[i], &ns, &qualifiers[i]) != fmi3OK) return fmi3Error;
        counters[i] = (fmi3UInt64)(ns > 0 ? ns : 0);
        resolutions[i] = 1000000000u;
    }
    return fmi3OK;
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[]) {
    (void)valueReferences; (void)nValueReferences; (void)shifts;
    NOT_SUPPORTED("fmi3GetShiftDecimal");
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    NOT_SUPPORTED("fmi3GetShiftFraction");
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[]) {
    (void)valueReferences; (void)nValueReferences; (void)intervals;
    NOT_SUPPORTED("fmi3SetIntervalDecimal");
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    NOT_SUPPORTED("fmi3SetIntervalFraction");
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[]) {
    (void)valueReferences; (void)nValueReferences; (void)shifts;
    NOT_SUPPORTED("fmi3SetShiftDecimal");
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    NOT_SUPPORTED("fmi3SetShiftFraction");
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    CHECK("fmi3EvaluateDiscreteStates", ST_EVENT | ST_INIT);
    return fmi3OK;
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation, fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged, fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    fmi3Status s;
    int more = 0;
    int64_t next = -1;
    CHECK("fmi3UpdateDiscreteStates", ST_EVENT);
    s = model_update_discrete(IN, &more, &next);
    if (discreteStatesNeedUpdate) *discreteStatesNeedUpdate = more ? fmi3True : fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (nominalsOfContinuousStatesChanged) *nominalsOfContinuousStatesChanged = fmi3False;
    if (valuesOfContinuousStatesChanged) *valuesOfContinuousStatesChanged = fmi3False;
    /* the time of the next tick of an output clock (countdown clocks carry their own intervals) */
    if (nextEventTimeDefined) *nextEventTimeDefined = next >= 0 ? fmi3True : fmi3False;
    if (nextEventTime) *nextEventTime = next >= 0 ? (double)next * 1e-9 : 0.0;
    return done(IN, s);
}

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    CHECK("fmi3EnterStepMode", ST_EVENT);
    IN->state = ST_STEP;
    return done(IN, model_enter_step_mode(IN));
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint, fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean *eventHandlingNeeded,
                      fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    int event = 0;
    fmi3Status s;
    double t_end;
    (void)noSetFMUStatePriorToCurrentPoint;
    CHECK("fmi3DoStep", ST_STEP);
    if (!(communicationStepSize > 0.0) || !isfinite(currentCommunicationPoint)) {
        fmu_log(IN, fmi3Error, "logStatusError", "fmi3DoStep: communicationStepSize %g must be > 0",
                communicationStepSize);
        return fmi3Error;
    }
    t_end = currentCommunicationPoint + communicationStepSize;
    s = model_do_step(IN, t_end, &event);
    IN->time = t_end;
    if (eventHandlingNeeded) *eventHandlingNeeded = event ? fmi3True : fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (earlyReturn) *earlyReturn = fmi3False;
    if (lastSuccessfulTime) *lastSuccessfulTime = t_end;
    return done(IN, s);
}

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) { NOT_SUPPORTED("fmi3EnterConfigurationMode"); }
fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) { NOT_SUPPORTED("fmi3ExitConfigurationMode"); }

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    (void)valueReference; (void)nDependencies;
    NOT_SUPPORTED("fmi3GetNumberOfVariableDependencies");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[], fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    (void)dependent; (void)elementIndicesOfDependent; (void)independents; (void)elementIndicesOfIndependents;
    (void)dependencyKinds; (void)nDependencies;
    NOT_SUPPORTED("fmi3GetVariableDependencies");
}

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    (void)FMUState; NOT_SUPPORTED("fmi3GetFMUState");
}
fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    (void)FMUState; NOT_SUPPORTED("fmi3SetFMUState");
}
fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    (void)FMUState; NOT_SUPPORTED("fmi3FreeFMUState");
}
fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    (void)FMUState; (void)size; NOT_SUPPORTED("fmi3SerializedFMUStateSize");
}
fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[],
                                 size_t size) {
    (void)FMUState; (void)serializedState; (void)size; NOT_SUPPORTED("fmi3SerializeFMUState");
}
fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                   fmi3FMUState *FMUState) {
    (void)serializedState; (void)size; (void)FMUState; NOT_SUPPORTED("fmi3DeserializeFMUState");
}

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                        const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                        size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity;
    (void)nSensitivity;
    NOT_SUPPORTED("fmi3GetDirectionalDerivative");
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                    const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                    size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity;
    (void)nSensitivity;
    NOT_SUPPORTED("fmi3GetAdjointDerivative");
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[], fmi3Float64 values[],
                                    size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)orders; (void)values; (void)nValues;
    NOT_SUPPORTED("fmi3GetOutputDerivatives");
}

/* Model Exchange and Scheduled Execution */
fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) { NOT_SUPPORTED("fmi3EnterContinuousTimeMode"); }
fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint; (void)enterEventMode; (void)terminateSimulation;
    NOT_SUPPORTED("fmi3CompletedIntegratorStep");
}
fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) { (void)time; NOT_SUPPORTED("fmi3SetTime"); }
fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    (void)continuousStates; (void)nContinuousStates; NOT_SUPPORTED("fmi3SetContinuousStates");
}
fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                             size_t nContinuousStates) {
    (void)derivatives; (void)nContinuousStates; NOT_SUPPORTED("fmi3GetContinuousStateDerivatives");
}
fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[], size_t nEventIndicators) {
    (void)eventIndicators; (void)nEventIndicators; NOT_SUPPORTED("fmi3GetEventIndicators");
}
fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[], size_t nContinuousStates) {
    (void)continuousStates; (void)nContinuousStates; NOT_SUPPORTED("fmi3GetContinuousStates");
}
fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[],
                                             size_t nContinuousStates) {
    (void)nominals; (void)nContinuousStates; NOT_SUPPORTED("fmi3GetNominalsOfContinuousStates");
}
fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators) {
    (void)nEventIndicators; NOT_SUPPORTED("fmi3GetNumberOfEventIndicators");
}
fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates) {
    (void)nContinuousStates; NOT_SUPPORTED("fmi3GetNumberOfContinuousStates");
}
fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    (void)clockReference; (void)activationTime; NOT_SUPPORTED("fmi3ActivateModelPartition");
}
