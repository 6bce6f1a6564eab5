/*
 * WMRPlant -- thin FMI 3.0 Co-Simulation layer over model.c (the FMI 2.0 layer is fmi2.c; both
 * drive the same model, so both FMUs compute the same doubles).
 *
 * Declared in modelDescription (FMI 3.0): Co-Simulation only, hasEventMode="false" (the model has
 * no event the importer must handle: the friction events inside a step are located by the FMU
 * itself, model.c), no intermediate update, no early return, no clocks, no structural
 * parameters, no directional or adjoint derivatives, canGetAndSetFMUState and
 * canSerializeFMUState.  Every fmi3 function is exported (an importer may bind them all); those
 * of what is not provided return fmi3Error with a message saying so.
 *
 * Error policy (as fmi2.c): a rejected call (wrong state, unknown value reference, non-finite or
 * unphysical value, bad step size, bad FMU state) returns fmi3Error and changes nothing; a step
 * whose result would be non-finite is rolled back and puts the instance into the error state,
 * from which fmi3SetFMUState, fmi3Reset and fmi3FreeInstance continue (fmi3GetFloat64 still reads
 * the last finite values).  Errors and warnings always reach the logger; "logEvents" only with
 * loggingOn.
 *
 * Function names: fmi3Functions.h adds a prefix only if the importer defines
 * FMI3_FUNCTION_PREFIX (static linking of this source-code FMU).
 */
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "model.h"

#define MSG_LEN 512

typedef struct {
    /* environment (not part of the FMU state) */
    char *instanceName;
    fmi3LogMessageCallback logMessage;
    fmi3InstanceEnvironment env;
    int loggingOn;
    /* FMU state */
    ModelState state; /* StepComplete stands for FMI 3.0's Step Mode */
    double time;
    ModelData data;
} Instance;

#define S ((Instance *)instance)

#define ANY_INSTANCE (Instantiated | InitializationMode | StepComplete | Terminated | ModelError)
#define GET_STATES (InitializationMode | StepComplete | Terminated | ModelError)
#define SET_STATES (Instantiated | InitializationMode | StepComplete)

static const char *stateName(ModelState s) {
    switch (s) {
    case Instantiated: return "instantiated";
    case InitializationMode: return "initializationMode";
    case StepComplete: return "stepMode";
    case Terminated: return "terminated";
    case ModelError: return "error";
    default: return "?";
    }
}

/* ---------------------------------------------------------------------------
 * logging
 * ------------------------------------------------------------------------ */
static void vlog(Instance *inst, fmi3Status status, const char *category, const char *fmt, va_list ap) {
    char buf[MSG_LEN];
    if (!inst || !inst->logMessage) return;
    vsnprintf(buf, sizeof(buf), fmt, ap);
    inst->logMessage(inst->env, status, category, buf);
}

static void logEvent(Instance *inst, const char *fmt, ...) {
    va_list ap;
    if (!inst || !inst->loggingOn) return;
    va_start(ap, fmt);
    vlog(inst, fmi3OK, "logEvents", fmt, ap);
    va_end(ap);
}

static void logError(Instance *inst, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog(inst, fmi3Error, "logStatusError", fmt, ap);
    va_end(ap);
}

static int allowed(Instance *inst, int mask, const char *fname) {
    if (!inst) return 0;
    if (!(inst->state & mask)) {
        logError(inst, "%s: illegal call sequence: not allowed in state %s", fname, stateName(inst->state));
        return 0;
    }
    return 1;
}

#define ASSERT_STATE(F, MASK) \
    if (!allowed(S, (MASK), #F)) return fmi3Error;

static int nullPointer(Instance *inst, const char *fname, const char *arg, const void *p) {
    if (p == NULL) {
        logError(inst, "%s: argument %s must not be NULL", fname, arg);
        return 1;
    }
    return 0;
}

/* a function of what this FMU does not provide: fmi3Error, and why */
static fmi3Status notProvided(fmi3Instance instance, const char *fname, const char *why) {
    if (!S) return fmi3Error;
    logError(S, "%s: not provided (%s)", fname, why);
    return fmi3Error;
}

/* ---------------------------------------------------------------------------
 * FMU state blob: a fixed header, then the instance's FMU state.
 * ------------------------------------------------------------------------ */
#define STATE_MAGIC 0x334d5257u /* "WRM3" little endian */

typedef struct {
    uint32_t magic;
    uint32_t version;
    uint32_t size;
    int32_t machineState;
    double time;
    ModelData data;
} StateBlob;

static int checkBlob(Instance *inst, const char *fname, const StateBlob *b) {
    char msg[MSG_LEN];
    const int32_t s = b->machineState;
    if (b->magic != STATE_MAGIC || b->version != WMR_STATE_VERSION || b->size != (uint32_t)sizeof(StateBlob)) {
        logError(inst, "%s: not a WMRPlant FMI 3.0 FMU state of version %u", fname, WMR_STATE_VERSION);
        return 0;
    }
    if (!(s == Instantiated || s == InitializationMode || s == StepComplete || s == Terminated ||
          s == ModelError)) {
        logError(inst, "%s: FMU state has an invalid machine state %d", fname, (int)s);
        return 0;
    }
    if (!isfinite(b->time)) {
        logError(inst, "%s: FMU state has a non-finite time", fname);
        return 0;
    }
    if (validateModelData(&b->data, msg, sizeof(msg)) != OK) {
        logError(inst, "%s: invalid FMU state: %s", fname, msg);
        return 0;
    }
    return 1;
}

/* ---------------------------------------------------------------------------
 * version, logging, creation and destruction
 * ------------------------------------------------------------------------ */
const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    size_t i;
    ASSERT_STATE(fmi3SetDebugLogging, ANY_INSTANCE)
    if (nCategories > 0 && nullPointer(S, "fmi3SetDebugLogging", "categories", categories)) return fmi3Error;
    for (i = 0; i < nCategories; i++) {
        const char *cat = categories[i];
        if (!cat || (strcmp(cat, "logEvents") && strcmp(cat, "logStatusError") &&
                     strcmp(cat, "logStatusWarning") && strcmp(cat, "logStatusDiscard"))) {
            logError(S, "fmi3SetDebugLogging: unknown log category \"%s\"", cat ? cat : "(null)");
            return fmi3Error;
        }
    }
    if (nCategories == 0) {
        S->loggingOn = loggingOn ? 1 : 0;
    } else {
        for (i = 0; i < nCategories; i++)
            if (!strcmp(categories[i], "logEvents")) S->loggingOn = loggingOn ? 1 : 0;
    }
    return fmi3OK;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible,
                                          fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    if (logMessage)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateModelExchange: " MODEL_NAME " supports Co-Simulation only");
    (void)instanceName;
    return NULL;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible,
                                               fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage,
                                               fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    if (logMessage)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateScheduledExecution: " MODEL_NAME " supports Co-Simulation only");
    return NULL;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible,
                                         fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
                                         fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    Instance tmp, *inst;
    (void)resourcePath; (void)visible; (void)earlyReturnAllowed; (void)requiredIntermediateVariables;
    (void)intermediateUpdate;
    memset(&tmp, 0, sizeof(tmp));
    tmp.logMessage = logMessage;
    tmp.env = instanceEnvironment;
    tmp.instanceName = (char *)(instanceName ? instanceName : "?");
    tmp.loggingOn = loggingOn ? 1 : 0;
    if (!instanceName || !instanceName[0]) {
        logError(&tmp, "fmi3InstantiateCoSimulation: missing instance name");
        return NULL;
    }
    if (!instantiationToken || strcmp(instantiationToken, MODEL_GUID)) {
        logError(&tmp, "fmi3InstantiateCoSimulation: wrong instantiationToken %s, expected %s",
                 instantiationToken ? instantiationToken : "(null)", MODEL_GUID);
        return NULL;
    }
    if (eventModeUsed) {
        logError(&tmp, "fmi3InstantiateCoSimulation: eventModeUsed = true, but " MODEL_NAME
                 " has no event mode (hasEventMode=\"false\")");
        return NULL;
    }
    if (nRequiredIntermediateVariables > 0) {
        logError(&tmp, "fmi3InstantiateCoSimulation: " MODEL_NAME " has no intermediate variables "
                 "(providesIntermediateUpdate=\"false\")");
        return NULL;
    }
    inst = (Instance *)calloc(1, sizeof(Instance));
    if (!inst || !(inst->instanceName = (char *)calloc(strlen(instanceName) + 1, 1))) {
        logError(&tmp, "fmi3InstantiateCoSimulation: out of memory");
        free(inst);
        return NULL;
    }
    strcpy(inst->instanceName, instanceName);
    inst->logMessage = logMessage;
    inst->env = instanceEnvironment;
    inst->loggingOn = tmp.loggingOn;
    inst->state = Instantiated;
    inst->time = 0.0;
    setStartValues(&inst->data);
    logEvent(inst, "fmi3InstantiateCoSimulation: instance %s created", inst->instanceName);
    return inst;
}

void fmi3FreeInstance(fmi3Instance instance) {
    if (!S) return;
    if (!(S->state & ANY_INSTANCE)) {
        logError(S, "fmi3FreeInstance: illegal call sequence: not allowed in state %s", stateName(S->state));
        return;
    }
    S->state = StartAndEnd;
    free(S->instanceName);
    free(S);
}

/* ---------------------------------------------------------------------------
 * initialization, termination, reset
 * ------------------------------------------------------------------------ */
fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined,
                                       fmi3Float64 tolerance, fmi3Float64 startTime,
                                       fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    (void)toleranceDefined; (void)tolerance; /* fixed-step model: h_max sets the accuracy */
    (void)stopTimeDefined; (void)stopTime;
    ASSERT_STATE(fmi3EnterInitializationMode, Instantiated)
    if (!isfinite(startTime)) {
        logError(S, "fmi3EnterInitializationMode: startTime must be finite, got %g", startTime);
        return fmi3Error;
    }
    S->time = startTime;
    S->state = InitializationMode;
    calculateValues(&S->data);
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    char msg[MSG_LEN];
    ASSERT_STATE(fmi3ExitInitializationMode, InitializationMode)
    calculateValues(&S->data);
    if (validateModelData(&S->data, msg, sizeof(msg)) != OK) {
        logError(S, "fmi3ExitInitializationMode: %s", msg);
        return fmi3Error;
    }
    S->state = StepComplete; /* no event mode: straight into Step Mode */
    logEvent(S, "fmi3ExitInitializationMode: t=%.17g", S->time);
    return fmi3OK;
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    return notProvided(instance, "fmi3EnterEventMode", "hasEventMode=\"false\"");
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    ASSERT_STATE(fmi3Terminate, StepComplete)
    S->state = Terminated;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    ASSERT_STATE(fmi3Reset, ANY_INSTANCE)
    S->state = Instantiated;
    S->time = 0.0;
    setStartValues(&S->data);
    return fmi3OK;
}

/* ---------------------------------------------------------------------------
 * getters and setters (Float64 only; every other type has no variable)
 * ------------------------------------------------------------------------ */
fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Float64 values[], size_t nValues) {
    char msg[MSG_LEN];
    size_t i;
    ASSERT_STATE(fmi3GetFloat64, GET_STATES)
    if (nValueReferences == 0) return fmi3OK;
    if (nullPointer(S, "fmi3GetFloat64", "valueReferences", valueReferences) ||
        nullPointer(S, "fmi3GetFloat64", "values", values))
        return fmi3Error;
    if (nValues != nValueReferences) {
        logError(S, "fmi3GetFloat64: nValues = %lu, expected %lu (all variables are scalars)",
                 (unsigned long)nValues, (unsigned long)nValueReferences);
        return fmi3Error;
    }
    for (i = 0; i < nValueReferences; i++) {
        if (getReal(&S->data, S->time, valueReferences[i], &values[i], msg, sizeof(msg)) != OK) {
            logError(S, "fmi3GetFloat64: %s", msg);
            return fmi3Error;
        }
    }
    return fmi3OK;
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Float64 values[], size_t nValues) {
    char msg[MSG_LEN];
    size_t i;
    ASSERT_STATE(fmi3SetFloat64, SET_STATES)
    if (nValueReferences == 0) return fmi3OK;
    if (nullPointer(S, "fmi3SetFloat64", "valueReferences", valueReferences) ||
        nullPointer(S, "fmi3SetFloat64", "values", values))
        return fmi3Error;
    if (nValues != nValueReferences) {
        logError(S, "fmi3SetFloat64: nValues = %lu, expected %lu (all variables are scalars)",
                 (unsigned long)nValues, (unsigned long)nValueReferences);
        return fmi3Error;
    }
    for (i = 0; i < nValueReferences; i++) { /* check everything first: a rejected call changes nothing */
        if (checkReal(S->state, valueReferences[i], values[i], msg, sizeof(msg)) != OK) {
            logError(S, "fmi3SetFloat64: %s; nothing was set", msg);
            return fmi3Error;
        }
    }
    for (i = 0; i < nValueReferences; i++) setReal(S->state, &S->data, valueReferences[i], values[i]);
    return fmi3OK;
}

static fmi3Status noSuchVariables(fmi3Instance instance, const char *fname, int mask,
                                  const fmi3ValueReference vr[], size_t nvr) {
    if (!allowed(S, mask, fname)) return fmi3Error;
    if (nvr == 0) return fmi3OK;
    if (nullPointer(S, fname, "valueReferences", vr)) return fmi3Error;
    logError(S, "%s: unknown value reference %u (" MODEL_NAME " has Float64 variables only)", fname,
             (unsigned)vr[0]);
    return fmi3Error;
}

#define NO_SUCH_GET(NAME, T)                                                                  \
    fmi3Status NAME(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, T values[], \
                    size_t nValues) {                                                         \
        (void)values; (void)nValues;                                                          \
        return noSuchVariables(instance, #NAME, GET_STATES, vr, nvr);                         \
    }
#define NO_SUCH_SET(NAME, T)                                                                  \
    fmi3Status NAME(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,         \
                    const T values[], size_t nValues) {                                       \
        (void)values; (void)nValues;                                                          \
        return noSuchVariables(instance, #NAME, SET_STATES, vr, nvr);                         \
    }

NO_SUCH_GET(fmi3GetFloat32, fmi3Float32)
NO_SUCH_GET(fmi3GetInt8, fmi3Int8)
NO_SUCH_GET(fmi3GetUInt8, fmi3UInt8)
NO_SUCH_GET(fmi3GetInt16, fmi3Int16)
NO_SUCH_GET(fmi3GetUInt16, fmi3UInt16)
NO_SUCH_GET(fmi3GetInt32, fmi3Int32)
NO_SUCH_GET(fmi3GetUInt32, fmi3UInt32)
NO_SUCH_GET(fmi3GetInt64, fmi3Int64)
NO_SUCH_GET(fmi3GetUInt64, fmi3UInt64)
NO_SUCH_GET(fmi3GetBoolean, fmi3Boolean)
NO_SUCH_GET(fmi3GetString, fmi3String)
NO_SUCH_SET(fmi3SetFloat32, fmi3Float32)
NO_SUCH_SET(fmi3SetInt8, fmi3Int8)
NO_SUCH_SET(fmi3SetUInt8, fmi3UInt8)
NO_SUCH_SET(fmi3SetInt16, fmi3Int16)
NO_SUCH_SET(fmi3SetUInt16, fmi3UInt16)
NO_SUCH_SET(fmi3SetInt32, fmi3Int32)
NO_SUCH_SET(fmi3SetUInt32, fmi3UInt32)
NO_SUCH_SET(fmi3SetInt64, fmi3Int64)
NO_SUCH_SET(fmi3SetUInt64, fmi3UInt64)
NO_SUCH_SET(fmi3SetBoolean, fmi3Boolean)
NO_SUCH_SET(fmi3SetString, fmi3String)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                         size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    (void)valueSizes; (void)values; (void)nValues;
    return noSuchVariables(instance, "fmi3GetBinary", GET_STATES, vr, nvr);
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                         const size_t valueSizes[], const fmi3Binary values[], size_t nValues) {
    (void)valueSizes; (void)values; (void)nValues;
    return noSuchVariables(instance, "fmi3SetBinary", SET_STATES, vr, nvr);
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, fmi3Clock values[]) {
    (void)values;
    return noSuchVariables(instance, "fmi3GetClock", GET_STATES, vr, nvr);
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                        const fmi3Clock values[]) {
    (void)values;
    return noSuchVariables(instance, "fmi3SetClock", SET_STATES, vr, nvr);
}

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    (void)valueReference; (void)nDependencies;
    return notProvided(instance, "fmi3GetNumberOfVariableDependencies", "providesPerElementDependencies=\"false\"");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[],
                                       fmi3DependencyKind dependencyKinds[], size_t nDependencies) {
    (void)dependent; (void)elementIndicesOfDependent; (void)independents;
    (void)elementIndicesOfIndependents; (void)dependencyKinds; (void)nDependencies;
    return notProvided(instance, "fmi3GetVariableDependencies", "providesPerElementDependencies=\"false\"");
}

/* ---------------------------------------------------------------------------
 * FMU state
 * ------------------------------------------------------------------------ */
fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    ASSERT_STATE(fmi3GetFMUState, ANY_INSTANCE)
    if (nullPointer(S, "fmi3GetFMUState", "FMUState", FMUState)) return fmi3Error;
    StateBlob *b = (StateBlob *)*FMUState;
    if (b && b->magic != STATE_MAGIC) {
        logError(S, "fmi3GetFMUState: *FMUState is not a WMRPlant FMU state");
        return fmi3Error;
    }
    if (!b && !(b = (StateBlob *)calloc(1, sizeof(StateBlob)))) {
        logError(S, "fmi3GetFMUState: out of memory");
        return fmi3Error;
    }
    memset(b, 0, sizeof(*b));
    b->magic = STATE_MAGIC;
    b->version = WMR_STATE_VERSION;
    b->size = (uint32_t)sizeof(StateBlob);
    b->machineState = (int32_t)S->state;
    b->time = S->time;
    b->data = S->data;
    *FMUState = b;
    return fmi3OK;
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    ASSERT_STATE(fmi3SetFMUState, ANY_INSTANCE)
    if (nullPointer(S, "fmi3SetFMUState", "FMUState", FMUState)) return fmi3Error;
    const StateBlob *b = (const StateBlob *)FMUState;
    if (!checkBlob(S, "fmi3SetFMUState", b)) return fmi3Error;
    S->state = (ModelState)b->machineState;
    S->time = b->time;
    S->data = b->data;
    return fmi3OK;
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    ASSERT_STATE(fmi3FreeFMUState, ANY_INSTANCE)
    if (!FMUState || !*FMUState) return fmi3OK;
    StateBlob *b = (StateBlob *)*FMUState;
    if (b->magic != STATE_MAGIC) {
        logError(S, "fmi3FreeFMUState: not a WMRPlant FMU state");
        return fmi3Error;
    }
    b->magic = 0;
    free(b);
    *FMUState = NULL;
    return fmi3OK;
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    ASSERT_STATE(fmi3SerializedFMUStateSize, ANY_INSTANCE)
    if (nullPointer(S, "fmi3SerializedFMUStateSize", "FMUState", FMUState) ||
        nullPointer(S, "fmi3SerializedFMUStateSize", "size", size))
        return fmi3Error;
    *size = sizeof(StateBlob);
    return fmi3OK;
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[],
                                 size_t size) {
    ASSERT_STATE(fmi3SerializeFMUState, ANY_INSTANCE)
    if (nullPointer(S, "fmi3SerializeFMUState", "FMUState", FMUState) ||
        nullPointer(S, "fmi3SerializeFMUState", "serializedState", serializedState))
        return fmi3Error;
    if (size != sizeof(StateBlob)) {
        logError(S, "fmi3SerializeFMUState: size must be %u, got %lu", (unsigned)sizeof(StateBlob),
                 (unsigned long)size);
        return fmi3Error;
    }
    if (((const StateBlob *)FMUState)->magic != STATE_MAGIC) {
        logError(S, "fmi3SerializeFMUState: not a WMRPlant FMU state");
        return fmi3Error;
    }
    memcpy(serializedState, FMUState, sizeof(StateBlob));
    return fmi3OK;
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                   fmi3FMUState *FMUState) {
    StateBlob tmp;
    ASSERT_STATE(fmi3DeserializeFMUState, ANY_INSTANCE)
    if (nullPointer(S, "fmi3DeserializeFMUState", "serializedState", serializedState) ||
        nullPointer(S, "fmi3DeserializeFMUState", "FMUState", FMUState))
        return fmi3Error;
    if (size != sizeof(StateBlob)) {
        logError(S, "fmi3DeserializeFMUState: a WMRPlant FMU state has %u bytes, got %lu",
                 (unsigned)sizeof(StateBlob), (unsigned long)size);
        return fmi3Error;
    }
    memcpy(&tmp, serializedState, sizeof(StateBlob));
    if (!checkBlob(S, "fmi3DeserializeFMUState", &tmp)) return fmi3Error;
    StateBlob *b = (StateBlob *)*FMUState;
    if (b && b->magic != STATE_MAGIC) {
        logError(S, "fmi3DeserializeFMUState: *FMUState is not a WMRPlant FMU state");
        return fmi3Error;
    }
    if (!b && !(b = (StateBlob *)calloc(1, sizeof(StateBlob)))) {
        logError(S, "fmi3DeserializeFMUState: out of memory");
        return fmi3Error;
    }
    *b = tmp;
    *FMUState = b;
    return fmi3OK;
}

/* ---------------------------------------------------------------------------
 * what this FMU does not provide
 * ------------------------------------------------------------------------ */
fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                        size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns,
                                        const fmi3Float64 seed[], size_t nSeed, fmi3Float64 sensitivity[],
                                        size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed;
    (void)sensitivity; (void)nSensitivity;
    return notProvided(instance, "fmi3GetDirectionalDerivative", "providesDirectionalDerivatives=\"false\"");
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                    size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns,
                                    const fmi3Float64 seed[], size_t nSeed, fmi3Float64 sensitivity[],
                                    size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed;
    (void)sensitivity; (void)nSensitivity;
    return notProvided(instance, "fmi3GetAdjointDerivative", "providesAdjointDerivatives=\"false\"");
}

#define NO_STRUCTURAL "no structural parameters"
#define NO_CLOCKS "no clocks"
#define CS_ONLY "Co-Simulation only"

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    return notProvided(instance, "fmi3EnterConfigurationMode", NO_STRUCTURAL);
}
fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) {
    return notProvided(instance, "fmi3ExitConfigurationMode", NO_STRUCTURAL);
}
fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                  fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]) {
    (void)vr; (void)nvr; (void)intervals; (void)qualifiers;
    return notProvided(instance, "fmi3GetIntervalDecimal", NO_CLOCKS);
}
fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                   fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                   fmi3IntervalQualifier qualifiers[]) {
    (void)vr; (void)nvr; (void)counters; (void)resolutions; (void)qualifiers;
    return notProvided(instance, "fmi3GetIntervalFraction", NO_CLOCKS);
}
fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                               fmi3Float64 shifts[]) {
    (void)vr; (void)nvr; (void)shifts;
    return notProvided(instance, "fmi3GetShiftDecimal", NO_CLOCKS);
}
fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)vr; (void)nvr; (void)counters; (void)resolutions;
    return notProvided(instance, "fmi3GetShiftFraction", NO_CLOCKS);
}
fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                  const fmi3Float64 intervals[]) {
    (void)vr; (void)nvr; (void)intervals;
    return notProvided(instance, "fmi3SetIntervalDecimal", NO_CLOCKS);
}
fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                   const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)vr; (void)nvr; (void)counters; (void)resolutions;
    return notProvided(instance, "fmi3SetIntervalFraction", NO_CLOCKS);
}
fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                               const fmi3Float64 shifts[]) {
    (void)vr; (void)nvr; (void)shifts;
    return notProvided(instance, "fmi3SetShiftDecimal", NO_CLOCKS);
}
fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)vr; (void)nvr; (void)counters; (void)resolutions;
    return notProvided(instance, "fmi3SetShiftFraction", NO_CLOCKS);
}
fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    return notProvided(instance, "fmi3EvaluateDiscreteStates", "hasEventMode=\"false\"");
}
fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged,
                                    fmi3Boolean *nextEventTimeDefined, fmi3Float64 *nextEventTime) {
    (void)discreteStatesNeedUpdate; (void)terminateSimulation; (void)nominalsOfContinuousStatesChanged;
    (void)valuesOfContinuousStatesChanged; (void)nextEventTimeDefined; (void)nextEventTime;
    return notProvided(instance, "fmi3UpdateDiscreteStates", "hasEventMode=\"false\"");
}
fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    return notProvided(instance, "fmi3EnterContinuousTimeMode", CS_ONLY);
}
fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint; (void)enterEventMode; (void)terminateSimulation;
    return notProvided(instance, "fmi3CompletedIntegratorStep", CS_ONLY);
}
fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    (void)time;
    return notProvided(instance, "fmi3SetTime", CS_ONLY);
}
fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 x[], size_t nx) {
    (void)x; (void)nx;
    return notProvided(instance, "fmi3SetContinuousStates", CS_ONLY);
}
fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 dx[], size_t nx) {
    (void)dx; (void)nx;
    return notProvided(instance, "fmi3GetContinuousStateDerivatives", CS_ONLY);
}
fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 z[], size_t nz) {
    (void)z; (void)nz;
    return notProvided(instance, "fmi3GetEventIndicators", CS_ONLY);
}
fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 x[], size_t nx) {
    (void)x; (void)nx;
    return notProvided(instance, "fmi3GetContinuousStates", CS_ONLY);
}
fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[], size_t nx) {
    (void)nominals; (void)nx;
    return notProvided(instance, "fmi3GetNominalsOfContinuousStates", CS_ONLY);
}
fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nz) {
    (void)nz;
    return notProvided(instance, "fmi3GetNumberOfEventIndicators", CS_ONLY);
}
fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nx) {
    (void)nx;
    return notProvided(instance, "fmi3GetNumberOfContinuousStates", CS_ONLY);
}
fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    return notProvided(instance, "fmi3EnterStepMode", "hasEventMode=\"false\": Step Mode follows "
                       "fmi3ExitInitializationMode");
}
fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                    const fmi3Int32 orders[], fmi3Float64 values[], size_t nValues) {
    (void)vr; (void)nvr; (void)orders; (void)values; (void)nValues;
    return notProvided(instance, "fmi3GetOutputDerivatives", "maxOutputDerivativeOrder=\"0\"");
}
fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    (void)clockReference; (void)activationTime;
    return notProvided(instance, "fmi3ActivateModelPartition", CS_ONLY);
}

/* ---------------------------------------------------------------------------
 * co-simulation
 * ------------------------------------------------------------------------ */
fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                      fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    char msg[MSG_LEN];
    (void)noSetFMUStatePriorToCurrentPoint;
    ASSERT_STATE(fmi3DoStep, StepComplete)
    const double t = currentCommunicationPoint;
    if (nullPointer(S, "fmi3DoStep", "eventHandlingNeeded", eventHandlingNeeded) ||
        nullPointer(S, "fmi3DoStep", "terminateSimulation", terminateSimulation) ||
        nullPointer(S, "fmi3DoStep", "earlyReturn", earlyReturn) ||
        nullPointer(S, "fmi3DoStep", "lastSuccessfulTime", lastSuccessfulTime))
        return fmi3Error;
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = S->time;
    if (!isfinite(t) || fabs(t - S->time) > 1e-9 * fmax(1.0, fabs(S->time))) {
        logError(S, "fmi3DoStep: currentCommunicationPoint %.17g does not match the FMU time %.17g", t, S->time);
        return fmi3Error;
    }
    if (!(communicationStepSize > 0) || !isfinite(communicationStepSize)) {
        logError(S, "fmi3DoStep: communicationStepSize must be finite and > 0, got %g", communicationStepSize);
        return fmi3Error;
    }
    if (doStep(&S->data, t, communicationStepSize, msg, sizeof(msg)) != OK) {
        logError(S, "fmi3DoStep: %s", msg);
        S->state = ModelError;
        return fmi3Error;
    }
    S->time = t + communicationStepSize; /* the master's clock is the reference */
    *lastSuccessfulTime = S->time;
    return fmi3OK;
}
