/*
 * The interface between fmi3_layer.c (the FMI 3.0 Co-Simulation functions, the state machine,
 * logging) and one model: canbus.c (the WMRCanBus Bus Simulation FMU) or canode.c (the
 * example Network FMU). A model handles its own value references; the layer checks states and
 * pointers and loops over the arrays.
 *
 * Variable types used by these FMUs: Float64, Int64, UInt64, Boolean, Binary, Clock. Time is the
 * importer's double; models keep integer nanoseconds (fmu_ns()).
 */
#ifndef FMI3_MODEL_H
#define FMI3_MODEL_H

#include <stdint.h>
#include "fmi3Functions.h"

enum {
    ST_INSTANTIATED = 1, ST_INIT = 2, ST_EVENT = 4, ST_STEP = 8, ST_TERMINATED = 16, ST_ERROR = 32,
    ST_CONFIGURATION = 64
};

typedef struct Instance {
    char *name;
    fmi3InstanceEnvironment env;
    fmi3LogMessageCallback logMessage;
    int loggingOn;
    int state;
    double time;        /* the importer's time at the last communication point */
    void *model;
} Instance;

/* log through the importer: always for a status other than OK, else only with logging on */
void fmu_log(Instance *in, fmi3Status status, const char *category, const char *fmt, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 4, 5)))
#endif
    ;

/* t seconds as integer nanoseconds (rounded) */
int64_t fmu_ns(double t);

/* provided by the model */
extern const char *const MODEL_TOKEN;   /* instantiationToken of modelDescription.xml */
extern const int MODEL_NEEDS_EVENT_MODE;
void *model_new(Instance *in);
void model_free(void *m);
fmi3Status model_exit_init(Instance *in);           /* parameters checked, the initial outputs ready */
fmi3Status model_get_float64(Instance *in, fmi3ValueReference vr, fmi3Float64 *v);
fmi3Status model_set_float64(Instance *in, fmi3ValueReference vr, fmi3Float64 v);
fmi3Status model_get_int64(Instance *in, fmi3ValueReference vr, fmi3Int64 *v);
fmi3Status model_set_int64(Instance *in, fmi3ValueReference vr, fmi3Int64 v);
fmi3Status model_get_uint64(Instance *in, fmi3ValueReference vr, fmi3UInt64 *v);
fmi3Status model_set_uint64(Instance *in, fmi3ValueReference vr, fmi3UInt64 v);
fmi3Status model_get_boolean(Instance *in, fmi3ValueReference vr, fmi3Boolean *v);
fmi3Status model_set_boolean(Instance *in, fmi3ValueReference vr, fmi3Boolean v);
fmi3Status model_get_binary(Instance *in, fmi3ValueReference vr, const uint8_t **v, size_t *n);
fmi3Status model_set_binary(Instance *in, fmi3ValueReference vr, const uint8_t *v, size_t n);
fmi3Status model_get_clock(Instance *in, fmi3ValueReference vr, fmi3Clock *v);
fmi3Status model_set_clock(Instance *in, fmi3ValueReference vr, fmi3Clock v);
/* a countdown clock's interval in ns (*q = fmi3IntervalNotYetKnown: no tick planned) */
fmi3Status model_get_interval(Instance *in, fmi3ValueReference vr, int64_t *ns, fmi3IntervalQualifier *q);
fmi3Status model_enter_event_mode(Instance *in);
/* *more: the model has new clocked outputs for this instant (another super-dense iteration);
   *next_ns: the time of the model's next event (for output clocks), -1 if none */
fmi3Status model_update_discrete(Instance *in, int *more, int64_t *next_ns);
fmi3Status model_enter_step_mode(Instance *in);
/* advance to t_end (the importer's t + h); *event: the model needs event mode at t_end */
fmi3Status model_do_step(Instance *in, double t_end, int *event);

#endif
