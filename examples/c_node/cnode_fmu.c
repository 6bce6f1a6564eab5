/*
 * WMRCNode -- the foreign C node (wmr_core.c) as an FMI-LS-BUS CAN Network FMU: FMI 3.0
 * Co-Simulation with event mode, one CAN bus terminal CanChannel (Rx_Data, Rx_Clock, Tx_Data,
 * Tx_Clock: an output triggered clock). The FMI 3 functions and the state machine are
 * lsbus_fmus/c/fmi3_layer.c, the LS-BUS operations lsbus_fmus/c/lsbus_can.h; this file is only
 * the node's transport, as wmr_node.c is its SocketCAN transport. Built by build.py --fmu.
 *
 * Time is the FMU's simulation time in integer ns. Before the first SYNC the core's heartbeat
 * and HELLO are due every 100 ms from the start time: they go out at the first communication
 * point at or after that time (doStep asks for event mode; fmi3UpdateDiscreteStates gives the
 * time as nextEventTime, so an importer that honours it lands exactly on it). A frame received
 * in event mode (CAN FD Transmit, CAN Transmit) goes to the core at once; the command it answers
 * goes out in the same instant (Tx_Clock ticks in the next super-dense iteration). Each tick of
 * Tx_Clock carries the operations made since the previous tick. Confirm, Bus Error, Arbitration
 * Lost and Format Error are counted; a malformed operation counts as a Format Error received;
 * CAN XL frames and Wakeup are ignored. With NominalBitRate / DataBitRate > 0 the node sends
 * Configuration operations (CAN, CAN FD baud rate) before its first frame.
 *
 * Log lines (category "Frames", with logging on; times in ns):
 *   tx t_ns=... id=0x... kind=FD-BRS ext=0 dl=... data=...
 *   rx t_ns=... op=frame id=0x... kind=CAN|CAN-RTR|FD|FD-BRS ext=0|1 dl=... data=... verdict=sync|sensor|rejected
 *   rx t_ns=... op=confirm|arbitration-lost|bus-error|format-error|problem ...
 * (frames the node's acceptance filter ignores are not logged).
 */
#include <inttypes.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3_model.h"
#include "lsbus_can.h"
#include "wmr_core.h"
#include "cnode_config.h"

enum { VR_TIME = 0, VR_RX_DATA = 1, VR_TX_DATA = 2, VR_RX_CLOCK = 3, VR_TX_CLOCK = 4,
       VR_U_R = 20, VR_U_L = 21, VR_N_ROBOTS = 22, VR_DT = 23, VR_DIGEST = 24, VR_NOMINAL = 25, VR_DATA = 26,
       VR_SYNCS = 30, VR_SENSORS = 31, VR_COMMANDS = 32, VR_REJECTED = 33, VR_HEARTBEATS = 34, VR_LAST_STEP = 35,
       VR_V = 36, VR_OMEGA = 37, VR_CONFIRMS = 38, VR_BUS_ERRORS = 39, VR_FORMAT_ERRORS = 40, VR_ARB_LOST = 41,
       VR_ROBOT = 42 };

#define BUF 65536

typedef struct {
    WmrCore core;
    double u_r, u_l, dt;           /* parameters */
    int64_t n_robots, nominal, data_rate;
    uint64_t digest;
    uint8_t rx[BUF], tx[BUF];
    size_t rx_n, tx_n;
    int rx_new, rx_clock, tx_clock, tx_taken, emitted, config_sent;
    int64_t now;
    int64_t confirms, bus_errors, format_errors, arb_lost;
} Node;

const char *const MODEL_TOKEN = CNODE_TOKEN;
const int MODEL_NEEDS_EVENT_MODE = 1;

#define N ((Node *)in->model)

static const char *kind_of(int fd, int brs, int rtr) {
    if (fd) return brs ? "FD-BRS" : "FD";
    return rtr ? "CAN-RTR" : "CAN";
}

static void hex(char *out, const uint8_t *d, size_t n) {
    for (size_t j = 0; j < n; j++) snprintf(out + 2 * j, 3, "%02X", d[j]);
    out[2 * n] = 0;
}

/* room for a new operation: the operations of the last tick were read, start a new value */
static void tx_begin(Node *n) {
    if (n->tx_taken) { n->tx_n = 0; n->tx_taken = 0; }
}

static void tx_mark(Instance *in) {
    Node *n = N;
    n->tx_clock = 1;
    if (in->state & ST_EVENT) n->emitted = 1;
}

static void put_config(Instance *in) {
    Node *n = N;
    long e;
    if (n->config_sent) return;
    n->config_sent = 1;
    tx_begin(n);
    if (n->nominal > 0 && (e = ls_put_configuration(n->tx, BUF, n->tx_n, 1, (uint32_t)n->nominal)) > 0) {
        n->tx_n = (size_t)e;
        tx_mark(in);
    }
    if (n->data_rate > 0 && (e = ls_put_configuration(n->tx, BUF, n->tx_n, 2, (uint32_t)n->data_rate)) > 0) {
        n->tx_n = (size_t)e;
        tx_mark(in);
    }
}

static void put_frame(Instance *in, const WmrFrame *f) {
    Node *n = N;
    char h[2 * 64 + 1];
    long e;
    put_config(in);
    tx_begin(n);
    e = ls_put_transmit(n->tx, BUF, n->tx_n, f->id, 0, 1, 0, 1, 0, f->data, (uint16_t)f->len);
    if (e < 0) {
        fmu_log(in, fmi3Warning, "logStatusWarning", "Tx_Data full: frame 0x%" PRIX32 " not sent", f->id);
        return;
    }
    n->tx_n = (size_t)e;
    wmr_core_sent(&n->core, f);
    tx_mark(in);
    hex(h, f->data, (size_t)f->len);
    fmu_log(in, fmi3OK, "Frames", "tx t_ns=%" PRId64 " id=0x%" PRIX32 " kind=FD-BRS ext=0 dl=%d data=%s", n->now,
            f->id, f->len, h);
}

static void tick(Instance *in) {
    WmrFrame out[2];
    int k = wmr_core_tick(&N->core, N->now, out);
    for (int i = 0; i < k; i++) put_frame(in, &out[i]);
}

static const char *const VERDICT[] = {"ignored", "rejected", "sync", "sensor"};

static void frame_in(Instance *in, const uint8_t *p, int fd) {
    Node *n = N;
    uint32_t id = ls_u32(p + 8);
    int ext = p[12], flag = p[13];  /* CAN: rtr; CAN FD: brs */
    uint16_t dl = (uint16_t)ls_u16(p + (fd ? 15 : 14));
    const uint8_t *d = p + (fd ? 17 : 16);
    WmrFrame out;
    int n_out = 0;
    int verdict = wmr_core_receive(&n->core, id, ext, fd ? 0 : flag, fd, d, dl, &out, &n_out);
    if (verdict != WMR_RX_IGNORED && in->loggingOn) {
        char h[2 * 64 + 1];
        hex(h, d, dl > 64 ? 64 : dl);
        fmu_log(in, fmi3OK, "Frames", "rx t_ns=%" PRId64 " op=frame id=0x%" PRIX32 " kind=%s ext=%d dl=%u data=%s "
                "verdict=%s", n->now, id, kind_of(fd, fd && flag, !fd && flag), ext, (unsigned)dl, h, VERDICT[verdict]);
    }
    if (n_out) put_frame(in, &out);
}

static void receive(Instance *in) {
    Node *n = N;
    size_t pos = 0;
    LsOp op;
    if (!(n->rx_new && n->rx_clock)) return;
    n->rx_new = 0;
    while (ls_next(n->rx, n->rx_n, &pos, &op)) {
        const uint8_t *p = op.p;
        if (op.problem) {
            n->format_errors++;
            fmu_log(in, fmi3OK, "Frames", "rx t_ns=%" PRId64 " op=problem reason=%d len=%zu", n->now, op.problem, op.len);
            continue;
        }
        switch (op.code) {
        case LS_OP_CAN_TRANSMIT: frame_in(in, p, 0); break;
        case LS_OP_CANFD_TRANSMIT: frame_in(in, p, 1); break;
        case LS_OP_CONFIRM:
            n->confirms++;
            fmu_log(in, fmi3OK, "Frames", "rx t_ns=%" PRId64 " op=confirm id=0x%" PRIX32, n->now, ls_u32(p + 8));
            break;
        case LS_OP_ARBITRATION_LOST:
            n->arb_lost++;
            fmu_log(in, fmi3OK, "Frames", "rx t_ns=%" PRId64 " op=arbitration-lost id=0x%" PRIX32, n->now,
                    ls_u32(p + 8));
            break;
        case LS_OP_BUS_ERROR:
            n->bus_errors++;
            fmu_log(in, fmi3OK, "Frames", "rx t_ns=%" PRId64 " op=bus-error id=0x%" PRIX32 " code=%d flag=%d sender=%d",
                    n->now, ls_u32(p + 8), p[12], p[13], p[14]);
            break;
        case LS_OP_FORMAT_ERROR:
            n->format_errors++;
            fmu_log(in, fmi3OK, "Frames", "rx t_ns=%" PRId64 " op=format-error dl=%u", n->now, (unsigned)ls_u16(p + 8));
            break;
        default:  /* CAN XL frames, Wakeup, a bus simulation's own operations */
            break;
        }
    }
}

void *model_new(Instance *in) {
    Node *n = calloc(1, sizeof(Node));
    (void)in;
    if (n) { n->n_robots = 1; n->dt = 0.002; }
    return n;
}
void model_free(void *m) { free(m); }

fmi3Status model_exit_init(Instance *in) {
    Node *n = N;
    switch (wmr_core_init(&n->core, n->u_r, n->u_l, n->digest, (double)n->n_robots, n->dt)) {
    case WMR_CORE_BAD_VOLTAGE:
        fmu_log(in, fmi3Error, "logStatusError", "u_R = %g, u_L = %g: outside the DBC range of CMD u_R, u_L",
                n->u_r, n->u_l);
        return fmi3Error;
    case WMR_CORE_BAD_HELLO:
        fmu_log(in, fmi3Error, "logStatusError", "n_robots = %" PRId64 ", dt = %g: outside the DBC range of HELLO "
                "n_robots, dt", n->n_robots, n->dt);
        return fmi3Error;
    default:
        break;
    }
    if (n->nominal < 0 || n->nominal > 0xFFFFFFFFLL || n->data_rate < 0 || n->data_rate > 0xFFFFFFFFLL) {
        fmu_log(in, fmi3Error, "logStatusError", "NominalBitRate, DataBitRate: 0 (no Configuration) or a rate in bit/s");
        return fmi3Error;
    }
    n->now = fmu_ns(in->time);
    tick(in);  /* the first heartbeat and HELLO at the start time */
    return fmi3OK;
}

static int fixed_ok(Instance *in, const char *name) {
    if (in->state & (ST_INSTANTIATED | ST_INIT)) return 1;
    fmu_log(in, fmi3Error, "logStatusError", "%s is a fixed parameter: set it before fmi3ExitInitializationMode", name);
    return 0;
}

static fmi3Status unknown(Instance *in, const char *fn, fmi3ValueReference vr) {
    fmu_log(in, fmi3Error, "logStatusError", "%s: no such variable (vr %u)", fn, vr);
    return fmi3Error;
}

fmi3Status model_get_float64(Instance *in, fmi3ValueReference vr, fmi3Float64 *v) {
    Node *n = N;
    switch (vr) {
    case VR_TIME: *v = in->time; return fmi3OK;
    case VR_U_R: *v = n->u_r; return fmi3OK;
    case VR_U_L: *v = n->u_l; return fmi3OK;
    case VR_DT: *v = n->dt; return fmi3OK;
    case VR_V: *v = n->core.last_v; return fmi3OK;
    case VR_OMEGA: *v = n->core.last_w; return fmi3OK;
    default: return unknown(in, "fmi3GetFloat64", vr);
    }
}
fmi3Status model_set_float64(Instance *in, fmi3ValueReference vr, fmi3Float64 v) {
    Node *n = N;
    switch (vr) {
    case VR_U_R: if (!fixed_ok(in, "u_R")) return fmi3Error; n->u_r = v; return fmi3OK;
    case VR_U_L: if (!fixed_ok(in, "u_L")) return fmi3Error; n->u_l = v; return fmi3OK;
    case VR_DT: if (!fixed_ok(in, "dt")) return fmi3Error; n->dt = v; return fmi3OK;
    default: return unknown(in, "fmi3SetFloat64", vr);
    }
}

fmi3Status model_get_int64(Instance *in, fmi3ValueReference vr, fmi3Int64 *v) {
    Node *n = N;
    switch (vr) {
    case VR_N_ROBOTS: *v = n->n_robots; return fmi3OK;
    case VR_NOMINAL: *v = n->nominal; return fmi3OK;
    case VR_DATA: *v = n->data_rate; return fmi3OK;
    case VR_SYNCS: *v = n->core.syncs; return fmi3OK;
    case VR_SENSORS: *v = n->core.sensors; return fmi3OK;
    case VR_COMMANDS: *v = n->core.commands; return fmi3OK;
    case VR_REJECTED: *v = n->core.rejected; return fmi3OK;
    case VR_HEARTBEATS: *v = n->core.heartbeats; return fmi3OK;
    case VR_LAST_STEP: *v = n->core.sync_step; return fmi3OK;
    case VR_CONFIRMS: *v = n->confirms; return fmi3OK;
    case VR_BUS_ERRORS: *v = n->bus_errors; return fmi3OK;
    case VR_FORMAT_ERRORS: *v = n->format_errors; return fmi3OK;
    case VR_ARB_LOST: *v = n->arb_lost; return fmi3OK;
    case VR_ROBOT: *v = wmr_core_robot_index() + 1; return fmi3OK;
    default: return unknown(in, "fmi3GetInt64", vr);
    }
}
fmi3Status model_set_int64(Instance *in, fmi3ValueReference vr, fmi3Int64 v) {
    Node *n = N;
    switch (vr) {
    case VR_N_ROBOTS: if (!fixed_ok(in, "n_robots")) return fmi3Error; n->n_robots = v; return fmi3OK;
    case VR_NOMINAL: if (!fixed_ok(in, "NominalBitRate")) return fmi3Error; n->nominal = v; return fmi3OK;
    case VR_DATA: if (!fixed_ok(in, "DataBitRate")) return fmi3Error; n->data_rate = v; return fmi3OK;
    default: return unknown(in, "fmi3SetInt64", vr);
    }
}
fmi3Status model_get_uint64(Instance *in, fmi3ValueReference vr, fmi3UInt64 *v) {
    if (vr != VR_DIGEST) return unknown(in, "fmi3GetUInt64", vr);
    *v = N->digest;
    return fmi3OK;
}
fmi3Status model_set_uint64(Instance *in, fmi3ValueReference vr, fmi3UInt64 v) {
    if (vr != VR_DIGEST) return unknown(in, "fmi3SetUInt64", vr);
    if (!fixed_ok(in, "scenario_digest")) return fmi3Error;
    N->digest = v;
    return fmi3OK;
}
fmi3Status model_get_boolean(Instance *in, fmi3ValueReference vr, fmi3Boolean *v) {
    (void)v; return unknown(in, "fmi3GetBoolean", vr);
}
fmi3Status model_set_boolean(Instance *in, fmi3ValueReference vr, fmi3Boolean v) {
    (void)v; return unknown(in, "fmi3SetBoolean", vr);
}

fmi3Status model_get_binary(Instance *in, fmi3ValueReference vr, const uint8_t **v, size_t *n) {
    if (vr != VR_TX_DATA) return unknown(in, "fmi3GetBinary", vr);
    if (in->state & ST_EVENT) receive(in);
    *v = N->tx;
    *n = N->tx_n;
    if (in->state & ST_EVENT) N->tx_taken = 1;
    return fmi3OK;
}

fmi3Status model_set_binary(Instance *in, fmi3ValueReference vr, const uint8_t *v, size_t n) {
    if (vr != VR_RX_DATA) return unknown(in, "fmi3SetBinary", vr);
    if (!(in->state & ST_EVENT)) return n == 0 ? fmi3OK : fmi3Error;
    if (n > BUF) {
        fmu_log(in, fmi3Error, "logStatusError", "CanChannel.Rx_Data: %zu bytes, more than its maxSize", n);
        return fmi3Error;
    }
    if (N->rx_new) receive(in);
    memcpy(N->rx, v, n);
    N->rx_n = n;
    N->rx_new = 1;
    return fmi3OK;
}

fmi3Status model_get_clock(Instance *in, fmi3ValueReference vr, fmi3Clock *v) {
    Node *n = N;
    if (vr == VR_RX_CLOCK) { *v = n->rx_clock; return fmi3OK; }
    if (vr != VR_TX_CLOCK) return unknown(in, "fmi3GetClock", vr);
    receive(in);  /* answers go out in this instant */
    *v = n->tx_clock ? fmi3ClockActive : fmi3ClockInactive;
    n->tx_clock = 0;  /* an output clock is active once per activation */
    return fmi3OK;
}

fmi3Status model_set_clock(Instance *in, fmi3ValueReference vr, fmi3Clock v) {
    if (vr == VR_RX_CLOCK) { N->rx_clock = v ? 1 : 0; return fmi3OK; }
    return unknown(in, "fmi3SetClock", vr);
}

fmi3Status model_get_interval(Instance *in, fmi3ValueReference vr, int64_t *ns, fmi3IntervalQualifier *q) {
    (void)ns; (void)q;
    return unknown(in, "fmi3GetInterval (Tx_Clock is a triggered output clock)", vr);
}

fmi3Status model_enter_event_mode(Instance *in) { (void)in; return fmi3OK; }

fmi3Status model_update_discrete(Instance *in, int *more, int64_t *next_ns) {
    Node *n = N;
    receive(in);
    *more = n->emitted;  /* a new answer in this instant: another iteration, so that the importer passes it on */
    n->emitted = 0;
    *next_ns = wmr_core_next_tick(&n->core);
    if (*next_ns >= 0 && *next_ns <= n->now) *next_ns = -1;  /* due now: doStep handles it */
    return fmi3OK;
}

fmi3Status model_enter_step_mode(Instance *in) {
    Node *n = N;
    receive(in);
    n->tx_n = 0;
    n->tx_taken = 0;
    n->emitted = 0;
    n->tx_clock = 0;
    n->rx_clock = 0;
    n->rx_new = 0;
    return fmi3OK;
}

fmi3Status model_do_step(Instance *in, double t_end, int *event) {
    Node *n = N;
    int64_t end = fmu_ns(t_end);
    if (end > n->now) n->now = end;
    tick(in);
    *event = n->tx_clock;
    return fmi3OK;
}
