/*
 * WMRCanBus: the FMI variables (model interface of fmi3_layer.c): parameters, counters, the
 * terminals' Rx/Tx data and clocks. The value references are those of build.py's modelDescription.
 */
#include <inttypes.h>
#include <stdlib.h>
#include <string.h>

#include "canbus.h"

const char *const MODEL_TOKEN = CANBUS_TOKEN;
const int MODEL_NEEDS_EVENT_MODE = 1;

/* ---- model interface ------------------------------------------------------------------- */
void *model_new(Instance *in) {
    Bus *b = calloc(1, sizeof(Bus));
    (void)in;
    if (!b) return NULL;
    b->p_nominal = 1000000;
    b->p_data = 5000000;
    b->accept = 1;
    b->seed = 1;
    b->err_frame = -1;
    b->err_code = 4;
    b->inflight = -1;
    for (int k = 0; k < NT; k++) {
        b->t[k].behaviour = 1;
        b->t[k].status = 1;
    }
    return b;
}

void model_free(void *m) { free(m); }

fmi3Status model_exit_init(Instance *in) {
    Bus *b = B;
    if (b->p_nominal <= 0 || b->p_data <= 0 || b->p_nominal > 0xFFFFFFFFll || b->p_data > 0xFFFFFFFFll) {
        fmu_log(in, fmi3Error, "logStatusError", "NominalBitRate and DataBitRate must be 1 .. 4294967295 bit/s");
        return fmi3Error;
    }
    if (!(b->p_err >= 0.0 && b->p_err <= 1.0)) {
        fmu_log(in, fmi3Error, "logStatusError", "BusErrorProbability must be within 0 .. 1");
        return fmi3Error;
    }
    if (b->err_code < 1 || b->err_code > 6) {
        fmu_log(in, fmi3Error, "logStatusError", "BusErrorCode must be 1 .. 6 (FMI-LS-BUS error codes)");
        return fmi3Error;
    }
    b->nominal = b->p_nominal;
    b->data_rate = b->p_data;
    b->now = fmu_ns(in->time);
    b->bus_free = b->now;
    return fmi3OK;
}

static int term_of(fmi3ValueReference vr, int *member) {
    if (vr < VR_TERM0) return -1;
    vr -= VR_TERM0;
    if (vr / VR_TERM_STRIDE >= NT) return -1;
    *member = (int)(vr % VR_TERM_STRIDE);
    return (int)(vr / VR_TERM_STRIDE);
}

static fmi3Status unknown(Instance *in, const char *what, fmi3ValueReference vr) {
    fmu_log(in, fmi3Error, "logStatusError", "%s: no such variable (vr %u)", what, vr);
    return fmi3Error;
}

static int fixed_ok(Instance *in, const char *name) {
    if (in->state & (ST_INSTANTIATED | ST_INIT)) return 1;
    fmu_log(in, fmi3Error, "logStatusError", "%s is a fixed parameter: set it before fmi3ExitInitializationMode", name);
    return 0;
}

fmi3Status model_get_float64(Instance *in, fmi3ValueReference vr, fmi3Float64 *v) {
    switch (vr) {
    case VR_TIME: *v = in->time; return fmi3OK;
    case VR_PERR: *v = B->p_err; return fmi3OK;
    case VR_BUSY: *v = (double)B->busy * 1e-9; return fmi3OK;
    default: return unknown(in, "fmi3GetFloat64", vr);
    }
}

fmi3Status model_set_float64(Instance *in, fmi3ValueReference vr, fmi3Float64 v) {
    if (vr != VR_PERR) return unknown(in, "fmi3SetFloat64", vr);
    if (!fixed_ok(in, "BusErrorProbability")) return fmi3Error;
    B->p_err = v;
    return fmi3OK;
}

fmi3Status model_get_int64(Instance *in, fmi3ValueReference vr, fmi3Int64 *v) {
    Bus *b = B;
    switch (vr) {
    case VR_NOMINAL: *v = b->p_nominal; return fmi3OK;
    case VR_DATA: *v = b->p_data; return fmi3OK;
    case VR_BUS_NOMINAL: *v = (in->state & (ST_INSTANTIATED | ST_INIT)) ? b->p_nominal : b->nominal; return fmi3OK;
    case VR_BUS_DATA: *v = (in->state & (ST_INSTANTIATED | ST_INIT)) ? b->p_data : b->data_rate; return fmi3OK;
    case VR_SEED: *v = b->seed; return fmi3OK;
    case VR_ERRFRAME: *v = b->err_frame; return fmi3OK;
    case VR_ERRCODE: *v = b->err_code; return fmi3OK;
    case VR_DELIVERED: *v = b->delivered; return fmi3OK;
    case VR_BUSERRORS: *v = b->bus_errors; return fmi3OK;
    case VR_ARBLOST: *v = b->arb_lost; return fmi3OK;
    case VR_FE_SENT: *v = b->fe_sent; return fmi3OK;
    case VR_FE_RECV: *v = b->fe_recv; return fmi3OK;
    case VR_CONFLICTS: *v = b->conflicts; return fmi3OK;
    case VR_DROPPED: *v = b->dropped; return fmi3OK;
    case VR_UNDELIVERED: *v = b->undelivered; return fmi3OK;
    case VR_LATE: *v = b->late; return fmi3OK;
    case VR_IGNORED: *v = b->ignored; return fmi3OK;
    default: return unknown(in, "fmi3GetInt64", vr);
    }
}

fmi3Status model_set_int64(Instance *in, fmi3ValueReference vr, fmi3Int64 v) {
    Bus *b = B;
    switch (vr) {
    case VR_NOMINAL: if (!fixed_ok(in, "NominalBitRate")) return fmi3Error; b->p_nominal = v; return fmi3OK;
    case VR_DATA: if (!fixed_ok(in, "DataBitRate")) return fmi3Error; b->p_data = v; return fmi3OK;
    case VR_SEED: if (!fixed_ok(in, "Seed")) return fmi3Error; b->seed = v; return fmi3OK;
    case VR_ERRFRAME: if (!fixed_ok(in, "ErrorFrame")) return fmi3Error; b->err_frame = v; return fmi3OK;
    case VR_ERRCODE: if (!fixed_ok(in, "BusErrorCode")) return fmi3Error; b->err_code = v; return fmi3OK;
    default: return unknown(in, "fmi3SetInt64", vr);
    }
}

fmi3Status model_get_uint64(Instance *in, fmi3ValueReference vr, fmi3UInt64 *v) {
    (void)v;
    fmu_log(in, fmi3Error, "logStatusError", "fmi3GetUInt64: no such variable (vr %u)", vr);
    return fmi3Error;
}
fmi3Status model_set_uint64(Instance *in, fmi3ValueReference vr, fmi3UInt64 v) {
    (void)v;
    fmu_log(in, fmi3Error, "logStatusError", "fmi3SetUInt64: no such variable (vr %u)", vr);
    return fmi3Error;
}
fmi3Status model_get_boolean(Instance *in, fmi3ValueReference vr, fmi3Boolean *v) {
    int m, k = term_of(vr, &m);
    if (vr == VR_ACCEPT) { *v = B->accept ? fmi3True : fmi3False; return fmi3OK; }
    if (k >= 0 && m == 4) { *v = fmi3True; return fmi3OK; }  /* BusNotifications: Confirm, Bus Error, Arb. Lost */
    return unknown(in, "fmi3GetBoolean", vr);
}

fmi3Status model_set_boolean(Instance *in, fmi3ValueReference vr, fmi3Boolean v) {
    if (vr != VR_ACCEPT) return unknown(in, "fmi3SetBoolean", vr);
    if (!fixed_ok(in, "AcceptConfiguration")) return fmi3Error;
    B->accept = v ? 1 : 0;
    return fmi3OK;
}

fmi3Status model_get_binary(Instance *in, fmi3ValueReference vr, const uint8_t **v, size_t *n) {
    int m, k = term_of(vr, &m);
    if (k < 0 || m != 1) return unknown(in, "fmi3GetBinary", vr);
    if (in->state & ST_EVENT) evaluate(in);
    *v = B->t[k].tx;
    *n = B->t[k].tx_n;
    return fmi3OK;
}

fmi3Status model_set_binary(Instance *in, fmi3ValueReference vr, const uint8_t *v, size_t n) {
    int m, k = term_of(vr, &m);
    Term *t;
    if (k < 0 || m != 0) return unknown(in, "fmi3SetBinary", vr);
    if (!(in->state & ST_EVENT)) {
        if (n == 0) return fmi3OK;  /* the empty start value */
        fmu_log(in, fmi3Error, "logStatusError", "Node%d.Rx_Data is clocked: set it in Event Mode", k + 1);
        return fmi3Error;
    }
    if (n > RX_CAP) {
        fmu_log(in, fmi3Error, "logStatusError", "Node%d.Rx_Data: %zu bytes, more than its maxSize %d", k + 1, n,
                RX_CAP);
        return fmi3Error;
    }
    t = &B->t[k];
    if (t->rx_new && t->rx_clock) evaluate(in);  /* a second value in the same event: read the first one */
    memcpy(t->rx, v, n);
    t->rx_n = n;
    t->rx_new = 1;
    return fmi3OK;
}

fmi3Status model_get_clock(Instance *in, fmi3ValueReference vr, fmi3Clock *v) {
    int m, k = term_of(vr, &m);
    Term *t;
    if (k < 0 || (m != 2 && m != 3)) return unknown(in, "fmi3GetClock", vr);
    t = &B->t[k];
    if (m == 2) { *v = t->rx_clock ? fmi3ClockActive : fmi3ClockInactive; return fmi3OK; }
    if (!CANBUS_TX_TRIGGERED) { *v = t->tx_clock ? fmi3ClockActive : fmi3ClockInactive; return fmi3OK; }
    if (in->state & ST_EVENT) evaluate(in);
    /* an output clock reads active once per activation */
    *v = (t->tx_clock && !t->tx_seen) ? fmi3ClockActive : fmi3ClockInactive;
    if (*v == fmi3ClockActive) t->tx_seen = 1;
    return fmi3OK;
}

fmi3Status model_set_clock(Instance *in, fmi3ValueReference vr, fmi3Clock v) {
    int m, k = term_of(vr, &m);
    Bus *b = B;
    if (k < 0 || (m != 2 && m != 3)) return unknown(in, "fmi3SetClock", vr);
    if (m == 2) {
        b->t[k].rx_clock = v ? 1 : 0;
        return fmi3OK;
    }
    if (CANBUS_TX_TRIGGERED) {
        fmu_log(in, fmi3Error, "logStatusError", "Node%d.Tx_Clock is an output clock of this build", k + 1);
        return fmi3Error;
    }
    b->t[k].tx_clock = b->t[k].tx_seen = v ? 1 : 0;
    if (v) {  /* the importer's tick of the time we announced: snap to it */
        int64_t due = next_due(b, k);
        if (due != INT64_MAX && due > b->now && due - b->now <= SNAP_NS) b->now = due;
    }
    return fmi3OK;
}

fmi3Status model_get_interval(Instance *in, fmi3ValueReference vr, int64_t *ns, fmi3IntervalQualifier *q) {
    int m, k = term_of(vr, &m);
    int64_t due;
    if (k < 0 || m != 3 || CANBUS_TX_TRIGGERED) return unknown(in, "fmi3GetInterval (no countdown clock)", vr);
    if (in->state & ST_EVENT) evaluate(in);
    due = next_due(B, k);
    if (due == INT64_MAX) {
        *q = fmi3IntervalNotYetKnown;
        *ns = 0;
    } else {
        *q = fmi3IntervalChanged;
        *ns = due - B->now;
    }
    return fmi3OK;
}

fmi3Status model_enter_event_mode(Instance *in) { (void)in; return fmi3OK; }

static int64_t next_event(const Bus *b) {
    int64_t due = INT64_MAX;
    for (int k = 0; k < NT; k++) {
        int64_t d = next_due(b, k);
        if (d < due) due = d;
    }
    return due;
}

fmi3Status model_update_discrete(Instance *in, int *more, int64_t *next_ns) {
    int64_t due;
    *more = 0;
    evaluate(in);
    due = next_event(B);
    *next_ns = (CANBUS_TX_TRIGGERED && due != INT64_MAX) ? due : -1;
    return fmi3OK;
}

fmi3Status model_enter_step_mode(Instance *in) {
    Bus *b = B;
    evaluate(in);
    for (int k = 0; k < NT; k++) {
        Term *t = &b->t[k];
        if (t->rx_new && !t->rx_clock)
            fmu_log(in, fmi3Warning, "logStatusWarning", "Node%d.Rx_Data was set without its Rx_Clock: ignored", k + 1);
        if (t->tx_n > 0 && !t->tx_seen) {
            b->undelivered++;
            fmu_log(in, fmi3Warning, "logStatusWarning", "Node%d: %zu bytes of operations at t = %" PRId64
                    " ns were not read (its Tx_Clock did not tick)", k + 1, t->tx_n, b->now);
        }
        t->tx_n = 0;
        t->tx_clock = t->tx_seen = 0;
        t->rx_clock = 0;
        t->rx_new = 0;
    }
    return fmi3OK;
}

fmi3Status model_do_step(Instance *in, double t_end, int *event) {
    Bus *b = B;
    int64_t end = fmu_ns(t_end), due = next_event(b);
    if (due != INT64_MAX && due < end - SNAP_NS) {
        b->late++;
        if (b->late_logged++ < 10)
            fmu_log(in, fmi3Warning, "logStatusWarning", "fmi3DoStep to %" PRId64 " ns passed the bus event at %" PRId64
                    " ns (the importer did not tick the Tx clocks): deliveries are late", end, due);
    }
    if (end > b->now) b->now = end;  /* (a countdown tick snaps to the announced time: model_set_clock) */
    /* triggered build: a pending event asks for event mode at every communication point, so that an
       importer that reads nextEventTime only then (fmu-manipulation-toolbox 2.0) learns it in time */
    *event = due != INT64_MAX && (CANBUS_TX_TRIGGERED || due <= b->now);
    return fmi3OK;
}
