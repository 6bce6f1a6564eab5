/*
 * WMRPlant -- interface between the FMI layer (fmi2.c) and the model (model.c).
 *
 * model.c knows nothing about FMI types; fmi2.c knows nothing about physics.
 * All state lives in the ModelInstance: no globals, so any number of
 * instances can run side by side in one process.
 */
#ifndef WMRPLANT_MODEL_H
#define WMRPLANT_MODEL_H

#include <stddef.h>
#include "config.h"

/* Internal functions stay out of the shared library's dynamic symbol table
 * whatever flags an importer compiles with (no interposition between FMUs). */
#if (defined(__GNUC__) || defined(__clang__)) && !defined(_WIN32)
#define WMR_INTERNAL __attribute__((visibility("hidden")))
#else
#define WMR_INTERNAL
#endif

/* The model API between model.c and the FMI layers is the only extern code outside the fmi2/fmi3
 * functions; its names carry the model identifier, so that this source-code FMU links statically
 * beside another one (whose model may well have a setStartValues or a doStep of its own). */
#define setStartValues    WMRPlant_setStartValues
#define calculateValues   WMRPlant_calculateValues
#define validateModelData WMRPlant_validateModelData
#define checkReal         WMRPlant_checkReal
#define setReal           WMRPlant_setReal
#define getReal           WMRPlant_getReal
#define doStep            WMRPlant_doStep

/* Same numbering as fmi2Status. */
typedef enum { OK = 0, Warning = 1, Discard = 2, Error = 3, Fatal = 4 } Status;

/* FMI 2.0 co-simulation states, as bit masks (see the masks in fmi2.c). */
typedef enum {
    StartAndEnd        = 1 << 0,
    Instantiated       = 1 << 1,
    InitializationMode = 1 << 2,
    StepComplete       = 1 << 3,
    StepInProgress     = 1 << 4,
    StepFailed         = 1 << 5,
    StepCanceled       = 1 << 6,
    Terminated         = 1 << 7,
    ModelError         = 1 << 8,
    ModelFatal         = 1 << 9
} ModelState;

typedef void (*LoggerFn)(void *env, const char *instanceName, int status,
                         const char *category, const char *message, ...);
typedef void *(*AllocFn)(size_t n, size_t size);
typedef void (*FreeFn)(void *p);

typedef struct {
    /* environment (not part of the FMU state) */
    char *instanceName;
    LoggerFn logger;
    AllocFn allocateMemory;
    FreeFn freeMemory;
    void *componentEnvironment;
    int loggingOn;          /* debug messages (category logEvents) */

    /* FMU state (copied by fmi2GetFMUstate / serialized) */
    ModelState state;
    double time;
    ModelData data;
} ModelInstance;

/* ---- model API, implemented in model.c ---------------------------------- */

/* default values of all inputs, parameters and the initial state */
WMR_INTERNAL void setStartValues(ModelData *d);

/* Instantiated / InitializationMode: state := initial state from parameters
 * (x = x0, ..., currents quasi-static for zero voltage). */
WMR_INTERNAL void calculateValues(ModelData *d);

/* Check every parameter (and that every double is finite).  On failure write
 * a message naming the variable into msg and return Error. */
WMR_INTERNAL Status validateModelData(const ModelData *d, char *msg, size_t len);

/* Check that `value` may be written to `vr` in machine state `state` (causality,
 * variability, finiteness, physical range).  Does not write anything. */
WMR_INTERNAL Status checkReal(ModelState state, unsigned int vr, double value, char *msg, size_t len);

/* Write a value previously accepted by checkReal; in Instantiated /
 * InitializationMode the initial state is recomputed. */
WMR_INTERNAL void setReal(ModelState state, ModelData *d, unsigned int vr, double value);

/* Read one variable (time is passed in).  Error for an unknown vr or a
 * non-finite result (never handed out). */
WMR_INTERNAL Status getReal(const ModelData *d, double time, unsigned int vr, double *value,
               char *msg, size_t len);

/* Advance by one communication step h from time t (inputs held).  On failure
 * the data are left unchanged and msg explains why. */
WMR_INTERNAL Status doStep(ModelData *d, double t, double h, char *msg, size_t len);

#endif /* WMRPLANT_MODEL_H */
