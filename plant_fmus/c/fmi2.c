/*
 * WMRPlant -- thin FMI 2.0 Co-Simulation layer over model.c.
 *
 * It checks the FMI 2.0 state machine (a call in the wrong state returns
 * fmi2Error with a logger message "fmi2X: illegal call sequence ..."),
 * pointers and sizes, and forwards to the model.
 *
 * Error policy:
 *   - A rejected call (wrong state, unknown value reference, non-finite input,
 *     parameter without physical sense, bad step size, bad FMU state) returns
 *     fmi2Error and changes NOTHING: fmi2SetReal checks every value before it
 *     writes any, so the instance stays usable.
 *   - A doStep whose result would be non-finite is rolled back to the start
 *     of the step, returns fmi2Error and puts the instance into the error
 *     state; from there fmi2SetFMUstate / fmi2DeSerializeFMUstate+SetFMUstate,
 *     fmi2Reset or fmi2FreeInstance continue, and fmi2GetReal still reads the
 *     last finite values.
 *   - Errors and warnings always reach the logger; "logEvents" messages only
 *     with loggingOn.
 * Parameters are checked when they are set (fmi2SetReal, in every state) and
 * the whole set again at fmi2ExitInitializationMode and whenever an FMU state
 * is deserialized (a state blob from outside may carry any bytes).
 *
 * Function names: fmi2Functions.h adds a prefix only if the importer defines
 * FMI2_FUNCTION_PREFIX (static linking of this source-code FMU).
 */
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "model.h"

#define MSG_LEN 512

/* ---------------------------------------------------------------------------
 * allowed states per function (FMI 2.0 spec, co-simulation state machine)
 * ------------------------------------------------------------------------ */
#define ANY_INSTANCE (Instantiated | InitializationMode | StepComplete | StepFailed | \
                      StepCanceled | Terminated | ModelError)
#define MASK_fmi2SetDebugLogging          ANY_INSTANCE
#define MASK_fmi2SetupExperiment          Instantiated
#define MASK_fmi2EnterInitializationMode  Instantiated
#define MASK_fmi2ExitInitializationMode   InitializationMode
#define MASK_fmi2Terminate                (StepComplete | StepFailed)
#define MASK_fmi2Reset                    ANY_INSTANCE
#define MASK_fmi2GetReal                  (InitializationMode | StepComplete | StepFailed | \
                                           StepCanceled | Terminated | ModelError)
#define MASK_fmi2GetInteger               MASK_fmi2GetReal
#define MASK_fmi2GetBoolean               MASK_fmi2GetReal
#define MASK_fmi2GetString                MASK_fmi2GetReal
#define MASK_fmi2SetReal                  (Instantiated | InitializationMode | StepComplete)
#define MASK_fmi2SetInteger               MASK_fmi2SetReal
#define MASK_fmi2SetBoolean               MASK_fmi2SetReal
#define MASK_fmi2SetString                MASK_fmi2SetReal
#define MASK_fmi2GetFMUstate              ANY_INSTANCE
#define MASK_fmi2SetFMUstate              ANY_INSTANCE
#define MASK_fmi2FreeFMUstate             ANY_INSTANCE
#define MASK_fmi2SerializedFMUstateSize   ANY_INSTANCE
#define MASK_fmi2SerializeFMUstate        ANY_INSTANCE
#define MASK_fmi2DeSerializeFMUstate      ANY_INSTANCE
#define MASK_fmi2GetDirectionalDerivative (InitializationMode | StepComplete | StepFailed | \
                                           StepCanceled | Terminated | ModelError)
#define MASK_fmi2SetRealInputDerivatives  (Instantiated | InitializationMode | StepComplete)
#define MASK_fmi2GetRealOutputDerivatives (StepComplete | StepFailed | StepCanceled | \
                                           Terminated | ModelError)
#define MASK_fmi2DoStep                   StepComplete
#define MASK_fmi2CancelStep               StepInProgress
#define MASK_fmi2GetStatus                (StepComplete | StepInProgress | StepFailed | Terminated)
#define MASK_fmi2GetRealStatus            MASK_fmi2GetStatus
#define MASK_fmi2GetIntegerStatus         MASK_fmi2GetStatus
#define MASK_fmi2GetBooleanStatus         MASK_fmi2GetStatus
#define MASK_fmi2GetStringStatus          MASK_fmi2GetStatus

#define S ((ModelInstance *)c)

static const char *stateName(ModelState s) {
    switch (s) {
    case StartAndEnd: return "startAndEnd";
    case Instantiated: return "instantiated";
    case InitializationMode: return "initializationMode";
    case StepComplete: return "stepComplete";
    case StepInProgress: return "stepInProgress";
    case StepFailed: return "stepFailed";
    case StepCanceled: return "stepCanceled";
    case Terminated: return "terminated";
    case ModelError: return "error";
    case ModelFatal: return "fatal";
    }
    return "?";
}

/* ---------------------------------------------------------------------------
 * logging
 * ------------------------------------------------------------------------ */
static void vlog(ModelInstance *comp, int status, const char *category, const char *fmt,
                 va_list ap) {
    char buf[MSG_LEN], escaped[2 * MSG_LEN];
    size_t i, j = 0;
    if (!comp || !comp->logger) return;
    vsnprintf(buf, sizeof(buf), fmt, ap);
    /* The logger's message is a printf format.  Pass the finished text as a
     * format without arguments ('%' doubled): printf-style C loggers print it
     * as is, and so do hosts that cannot read varargs (Python ctypes callbacks). */
    for (i = 0; buf[i] && j + 2 < sizeof(escaped); i++) {
        if (buf[i] == '%') escaped[j++] = '%';
        escaped[j++] = buf[i];
    }
    escaped[j] = '\0';
    comp->logger(comp->componentEnvironment, comp->instanceName, status, category, escaped);
}

static void logEvent(ModelInstance *comp, const char *fmt, ...) {
    va_list ap;
    if (!comp || !comp->loggingOn) return;
    va_start(ap, fmt);
    vlog(comp, fmi2OK, "logEvents", fmt, ap);
    va_end(ap);
}

static void logAt(ModelInstance *comp, int status, const char *category, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog(comp, status, category, fmt, ap);
    va_end(ap);
}

static void logError(ModelInstance *comp, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog(comp, fmi2Error, "logStatusError", fmt, ap);
    va_end(ap);
}

static int allowedState(ModelInstance *comp, int mask, const char *fname) {
    if (!comp) return 0;
    if (!(comp->state & mask)) {
        logError(comp, "%s: illegal call sequence: not allowed in state %s", fname,
                 stateName(comp->state));
        return 0;
    }
    return 1;
}

#define ASSERT_STATE(F) \
    if (!allowedState(S, MASK_##F, #F)) return fmi2Error;

static int nullPointer(ModelInstance *comp, const char *fname, const char *arg,
                       const void *p) {
    if (p == NULL) {
        logError(comp, "%s: argument %s must not be NULL", fname, arg);
        return 1;
    }
    return 0;
}

/* ---------------------------------------------------------------------------
 * FMU state blob: a fixed header, then the instance's FMU state.
 * ------------------------------------------------------------------------ */
#define STATE_MAGIC 0x504d5257u /* "WRMP" little endian */

typedef struct {
    uint32_t magic;
    uint32_t version;
    uint32_t size;
    int32_t machineState;
    double time;
    ModelData data;
} StateBlob;

static int validMachineState(int32_t s) {
    return s == Instantiated || s == InitializationMode || s == StepComplete ||
           s == StepFailed || s == StepCanceled || s == Terminated || s == ModelError;
}

static void fillBlob(const ModelInstance *comp, StateBlob *b) {
    memset(b, 0, sizeof(*b));
    b->magic = STATE_MAGIC;
    b->version = WMR_STATE_VERSION;
    b->size = (uint32_t)sizeof(StateBlob);
    b->machineState = (int32_t)comp->state;
    b->time = comp->time;
    b->data = comp->data;
}

static int checkBlob(ModelInstance *comp, const char *fname, const StateBlob *b) {
    char msg[MSG_LEN];
    if (b->magic != STATE_MAGIC || b->version != WMR_STATE_VERSION ||
        b->size != (uint32_t)sizeof(StateBlob)) {
        logError(comp, "%s: not a WMRPlant FMU state of version %u", fname,
                 WMR_STATE_VERSION);
        return 0;
    }
    if (!validMachineState(b->machineState)) {
        logError(comp, "%s: FMU state has an invalid machine state %d", fname,
                 (int)b->machineState);
        return 0;
    }
    if (!isfinite(b->time)) {
        logError(comp, "%s: FMU state has a non-finite time", fname);
        return 0;
    }
    if (validateModelData(&b->data, msg, sizeof(msg)) != OK) {
        logError(comp, "%s: invalid FMU state: %s", fname, msg);
        return 0;
    }
    return 1;
}

static void *allocate(ModelInstance *comp, size_t size) {
    return comp->allocateMemory ? comp->allocateMemory(1, size) : calloc(1, size);
}

static void release(ModelInstance *comp, void *p) {
    if (!p) return;
    if (comp->freeMemory) comp->freeMemory(p);
    else free(p);
}

/* ---------------------------------------------------------------------------
 * inquire version numbers, logging
 * ------------------------------------------------------------------------ */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    size_t i;
    ASSERT_STATE(fmi2SetDebugLogging)
    if (nCategories > 0 && nullPointer(S, "fmi2SetDebugLogging", "categories", categories))
        return fmi2Error;
    for (i = 0; i < nCategories; i++) {
        const char *cat = categories[i];
        if (!cat || (strcmp(cat, "logEvents") && strcmp(cat, "logStatusError") &&
                     strcmp(cat, "logStatusWarning") && strcmp(cat, "logStatusDiscard"))) {
            logError(S, "fmi2SetDebugLogging: unknown log category \"%s\"", cat ? cat : "(null)");
            return fmi2Error;
        }
    }
    /* errors and warnings are always reported; loggingOn switches logEvents and logStatusDiscard */
    if (nCategories == 0) {
        S->loggingOn = loggingOn ? 1 : 0;
    } else {
        for (i = 0; i < nCategories; i++)
            if (!strcmp(categories[i], "logEvents") || !strcmp(categories[i], "logStatusDiscard"))
                S->loggingOn = loggingOn ? 1 : 0;
    }
    return fmi2OK;
}

/* ---------------------------------------------------------------------------
 * creation and destruction
 * ------------------------------------------------------------------------ */
fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn) {
    ModelInstance tmp, *comp;
    (void)fmuResourceLocation;
    (void)visible;

    if (!functions) return NULL;
    memset(&tmp, 0, sizeof(tmp));
    tmp.logger = (LoggerFn)functions->logger;
    tmp.componentEnvironment = functions->componentEnvironment;
    tmp.allocateMemory = (AllocFn)functions->allocateMemory;
    tmp.freeMemory = (FreeFn)functions->freeMemory;
    tmp.instanceName = (char *)(instanceName ? instanceName : "?");
    tmp.loggingOn = loggingOn ? 1 : 0;

    if (!instanceName || !instanceName[0]) {
        logError(&tmp, "fmi2Instantiate: missing instance name");
        return NULL;
    }
    if (fmuType != fmi2CoSimulation) {
        logError(&tmp, "fmi2Instantiate: " MODEL_NAME " supports Co-Simulation only "
                 "(fmuType=%d)", (int)fmuType);
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, MODEL_GUID)) {
        logError(&tmp, "fmi2Instantiate: wrong GUID %s, expected %s", fmuGUID ? fmuGUID : "(null)",
                 MODEL_GUID);
        return NULL;
    }

    comp = (ModelInstance *)allocate(&tmp, sizeof(ModelInstance));
    if (!comp) {
        logError(&tmp, "fmi2Instantiate: out of memory");
        return NULL;
    }
    *comp = tmp;
    comp->instanceName = (char *)allocate(&tmp, strlen(instanceName) + 1);
    if (!comp->instanceName) {
        logError(&tmp, "fmi2Instantiate: out of memory");
        release(&tmp, comp);
        return NULL;
    }
    strcpy(comp->instanceName, instanceName);
    comp->state = Instantiated;
    comp->time = 0.0;
    setStartValues(&comp->data);
    logEvent(comp, "fmi2Instantiate: instance %s created", comp->instanceName);
    return comp;
}

void fmi2FreeInstance(fmi2Component c) {
    if (!S) return;
    if (!(S->state & ANY_INSTANCE)) {
        logError(S, "fmi2FreeInstance: illegal call sequence: not allowed in state %s",
                 stateName(S->state));
        return;
    }
    ModelInstance copy = *S;
    S->state = StartAndEnd;
    release(&copy, copy.instanceName);
    release(&copy, c);
}

/* ---------------------------------------------------------------------------
 * initialization, termination, reset
 * ------------------------------------------------------------------------ */
fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    (void)toleranceDefined;
    (void)tolerance; /* fixed-step model: h_max sets the accuracy */
    (void)stopTimeDefined;
    (void)stopTime;
    ASSERT_STATE(fmi2SetupExperiment)
    if (!isfinite(startTime)) {
        logError(S, "fmi2SetupExperiment: startTime must be finite, got %g", startTime);
        return fmi2Error;
    }
    S->time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    ASSERT_STATE(fmi2EnterInitializationMode)
    S->state = InitializationMode;
    calculateValues(&S->data);
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    char msg[MSG_LEN];
    ASSERT_STATE(fmi2ExitInitializationMode)
    calculateValues(&S->data);
    if (validateModelData(&S->data, msg, sizeof(msg)) != OK) {
        logError(S, "fmi2ExitInitializationMode: %s", msg);
        return fmi2Error;
    }
    S->state = StepComplete;
    logEvent(S, "fmi2ExitInitializationMode: t=%.17g", S->time);
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    ASSERT_STATE(fmi2Terminate)
    S->state = Terminated;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    ASSERT_STATE(fmi2Reset)
    S->state = Instantiated;
    S->time = 0.0;
    setStartValues(&S->data);
    return fmi2OK;
}

/* ---------------------------------------------------------------------------
 * getters and setters
 * ------------------------------------------------------------------------ */
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[]) {
    char msg[MSG_LEN];
    size_t i;
    ASSERT_STATE(fmi2GetReal)
    if (nvr == 0) return fmi2OK;
    if (nullPointer(S, "fmi2GetReal", "vr[]", vr) ||
        nullPointer(S, "fmi2GetReal", "value[]", value))
        return fmi2Error;
    for (i = 0; i < nvr; i++) {
        if (getReal(&S->data, S->time, vr[i], &value[i], msg, sizeof(msg)) != OK) {
            logError(S, "fmi2GetReal: %s", msg);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[]) {
    char msg[MSG_LEN];
    size_t i;
    ASSERT_STATE(fmi2SetReal)
    if (nvr == 0) return fmi2OK;
    if (nullPointer(S, "fmi2SetReal", "vr[]", vr) ||
        nullPointer(S, "fmi2SetReal", "value[]", value))
        return fmi2Error;
    /* check everything first: a rejected call changes nothing */
    for (i = 0; i < nvr; i++) {
        if (checkReal(S->state, vr[i], value[i], msg, sizeof(msg)) != OK) {
            logError(S, "fmi2SetReal: %s; nothing was set", msg);
            return fmi2Error;
        }
    }
    for (i = 0; i < nvr; i++) setReal(S->state, &S->data, vr[i], value[i]);
    return fmi2OK;
}

static fmi2Status noSuchVariables(ModelInstance *comp, const char *fname, size_t nvr,
                                  const fmi2ValueReference vr[]) {
    if (nvr == 0) return fmi2OK;
    if (nullPointer(comp, fname, "vr[]", vr)) return fmi2Error;
    logError(comp, "%s: unknown value reference %u (" MODEL_NAME " has Real variables only)",
             fname, vr[0]);
    return fmi2Error;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[]) {
    (void)value;
    ASSERT_STATE(fmi2GetInteger)
    return noSuchVariables(S, "fmi2GetInteger", nvr, vr);
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[]) {
    (void)value;
    ASSERT_STATE(fmi2GetBoolean)
    return noSuchVariables(S, "fmi2GetBoolean", nvr, vr);
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[]) {
    (void)value;
    ASSERT_STATE(fmi2GetString)
    return noSuchVariables(S, "fmi2GetString", nvr, vr);
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[]) {
    (void)value;
    ASSERT_STATE(fmi2SetInteger)
    return noSuchVariables(S, "fmi2SetInteger", nvr, vr);
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[]) {
    (void)value;
    ASSERT_STATE(fmi2SetBoolean)
    return noSuchVariables(S, "fmi2SetBoolean", nvr, vr);
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[]) {
    (void)value;
    ASSERT_STATE(fmi2SetString)
    return noSuchVariables(S, "fmi2SetString", nvr, vr);
}

/* ---------------------------------------------------------------------------
 * FMU state
 * ------------------------------------------------------------------------ */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    ASSERT_STATE(fmi2GetFMUstate)
    if (nullPointer(S, "fmi2GetFMUstate", "FMUstate", FMUstate)) return fmi2Error;
    StateBlob *b = (StateBlob *)*FMUstate;
    if (b && b->magic != STATE_MAGIC) {
        logError(S, "fmi2GetFMUstate: *FMUstate is not a WMRPlant FMU state");
        return fmi2Error;
    }
    if (!b) {
        b = (StateBlob *)allocate(S, sizeof(StateBlob));
        if (!b) {
            logError(S, "fmi2GetFMUstate: out of memory");
            return fmi2Error;
        }
    }
    fillBlob(S, b);
    *FMUstate = b;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    ASSERT_STATE(fmi2SetFMUstate)
    if (nullPointer(S, "fmi2SetFMUstate", "FMUstate", FMUstate)) return fmi2Error;
    const StateBlob *b = (const StateBlob *)FMUstate;
    if (!checkBlob(S, "fmi2SetFMUstate", b)) return fmi2Error;
    S->state = (ModelState)b->machineState;
    S->time = b->time;
    S->data = b->data;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    ASSERT_STATE(fmi2FreeFMUstate)
    if (!FMUstate || !*FMUstate) return fmi2OK;
    StateBlob *b = (StateBlob *)*FMUstate;
    if (b->magic != STATE_MAGIC) {
        logError(S, "fmi2FreeFMUstate: not a WMRPlant FMU state");
        return fmi2Error;
    }
    b->magic = 0;
    release(S, b);
    *FMUstate = NULL;
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    ASSERT_STATE(fmi2SerializedFMUstateSize)
    if (nullPointer(S, "fmi2SerializedFMUstateSize", "FMUstate", FMUstate) ||
        nullPointer(S, "fmi2SerializedFMUstateSize", "size", size))
        return fmi2Error;
    *size = sizeof(StateBlob);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate,
                                 fmi2Byte serializedState[], size_t size) {
    ASSERT_STATE(fmi2SerializeFMUstate)
    if (nullPointer(S, "fmi2SerializeFMUstate", "FMUstate", FMUstate) ||
        nullPointer(S, "fmi2SerializeFMUstate", "serializedState", serializedState))
        return fmi2Error;
    if (size != sizeof(StateBlob)) {
        logError(S, "fmi2SerializeFMUstate: size must be %u, got %lu",
                 (unsigned)sizeof(StateBlob), (unsigned long)size);
        return fmi2Error;
    }
    if (((const StateBlob *)FMUstate)->magic != STATE_MAGIC) {
        logError(S, "fmi2SerializeFMUstate: not a WMRPlant FMU state");
        return fmi2Error;
    }
    memcpy(serializedState, FMUstate, sizeof(StateBlob));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[],
                                   size_t size, fmi2FMUstate *FMUstate) {
    StateBlob tmp;
    ASSERT_STATE(fmi2DeSerializeFMUstate)
    if (nullPointer(S, "fmi2DeSerializeFMUstate", "serializedState", serializedState) ||
        nullPointer(S, "fmi2DeSerializeFMUstate", "FMUstate", FMUstate))
        return fmi2Error;
    if (size != sizeof(StateBlob)) {
        logError(S, "fmi2DeSerializeFMUstate: a WMRPlant FMU state has %u bytes, got %lu",
                 (unsigned)sizeof(StateBlob), (unsigned long)size);
        return fmi2Error;
    }
    memcpy(&tmp, serializedState, sizeof(StateBlob));
    if (!checkBlob(S, "fmi2DeSerializeFMUstate", &tmp)) return fmi2Error;
    StateBlob *b = (StateBlob *)*FMUstate;
    if (b && b->magic != STATE_MAGIC) {
        logError(S, "fmi2DeSerializeFMUstate: *FMUstate is not a WMRPlant FMU state");
        return fmi2Error;
    }
    if (!b) {
        b = (StateBlob *)allocate(S, sizeof(StateBlob));
        if (!b) {
            logError(S, "fmi2DeSerializeFMUstate: out of memory");
            return fmi2Error;
        }
    }
    *b = tmp;
    *FMUstate = b;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[]) {
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown;
    (void)dvKnown; (void)dvUnknown;
    ASSERT_STATE(fmi2GetDirectionalDerivative)
    logError(S, "fmi2GetDirectionalDerivative: not provided (providesDirectionalDerivative=false)");
    return fmi2Error;
}

/* ---------------------------------------------------------------------------
 * co-simulation
 * ------------------------------------------------------------------------ */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                       size_t nvr, const fmi2Integer order[],
                                       const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    ASSERT_STATE(fmi2SetRealInputDerivatives)
    logError(S, "fmi2SetRealInputDerivatives: inputs are held constant over a step "
             "(canInterpolateInputs=false)");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                        size_t nvr, const fmi2Integer order[],
                                        fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    ASSERT_STATE(fmi2GetRealOutputDerivatives)
    logError(S, "fmi2GetRealOutputDerivatives: not provided (maxOutputDerivativeOrder=0)");
    return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    char msg[MSG_LEN];
    (void)noSetFMUStatePriorToCurrentPoint;
    ASSERT_STATE(fmi2DoStep)
    const double t = currentCommunicationPoint;
    if (!isfinite(t) || fabs(t - S->time) > 1e-9 * fmax(1.0, fabs(S->time))) {
        logError(S, "fmi2DoStep: currentCommunicationPoint %.17g does not match the "
                 "FMU time %.17g", t, S->time);
        return fmi2Error;
    }
    if (!(communicationStepSize > 0) || !isfinite(communicationStepSize)) {
        logError(S, "fmi2DoStep: communicationStepSize must be finite and > 0, got %g",
                 communicationStepSize);
        return fmi2Error;
    }
    if (doStep(&S->data, t, communicationStepSize, msg, sizeof(msg)) != OK) {
        logError(S, "fmi2DoStep: %s", msg);
        S->state = ModelError;
        return fmi2Error;
    }
    /* the master's clock is the reference: no drift from summing steps here */
    S->time = t + communicationStepSize;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    ASSERT_STATE(fmi2CancelStep)
    return fmi2Error; /* unreachable: doStep never returns fmi2Pending */
}

/* FMI 2.0 (4.2.3): a status that is not available gives fmi2Discard, which is no error: it is
 * logged at that level in the category logStatusDiscard, and only with logging on. */
static fmi2Status statusNotAvailable(ModelInstance *comp, const char *fname, int kind) {
    if (comp->loggingOn) {
        logAt(comp, fmi2Discard, "logStatusDiscard", "%s: status kind %d is not available (doStep is "
              "synchronous and never returns fmi2Pending or fmi2Discard)", fname, kind);
    }
    return fmi2Discard;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)value;
    ASSERT_STATE(fmi2GetStatus)
    return statusNotAvailable(S, "fmi2GetStatus", (int)s);
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    ASSERT_STATE(fmi2GetRealStatus)
    if (s == fmi2LastSuccessfulTime) {
        if (nullPointer(S, "fmi2GetRealStatus", "value", value)) return fmi2Error;
        *value = S->time;
        return fmi2OK;
    }
    return statusNotAvailable(S, "fmi2GetRealStatus", (int)s);
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)value;
    ASSERT_STATE(fmi2GetIntegerStatus)
    return statusNotAvailable(S, "fmi2GetIntegerStatus", (int)s);
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    ASSERT_STATE(fmi2GetBooleanStatus)
    if (s == fmi2Terminated) {
        if (nullPointer(S, "fmi2GetBooleanStatus", "value", value)) return fmi2Error;
        *value = fmi2False;
        return fmi2OK;
    }
    return statusNotAvailable(S, "fmi2GetBooleanStatus", (int)s);
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)value;
    ASSERT_STATE(fmi2GetStringStatus)
    return statusNotAvailable(S, "fmi2GetStringStatus", (int)s);
}
