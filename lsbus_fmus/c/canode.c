/*
 * WMRCanNode: an example FMI-LS-BUS CAN Network FMU (terminal CanChannel) that sends a fixed
 * schedule of CAN / CAN FD frames and logs every operation it receives. The schedule, the
 * Configuration operations it sends first and its Tx clock kind are fixed at build time in
 * canode_config.h (lsbus_fmus/build.py writes it):
 *
 *  - NODE_TX_COUNTDOWN 0: Tx_Clock is an output triggered clock. A frame scheduled at t is sent
 *    at the first communication point at or after t (doStep returns eventHandlingNeeded).
 *    NODE_REPLY_TO / NODE_REPLY_ID (>= 0): a frame with ID NODE_REPLY_TO that arrives is answered
 *    at the same instant with the same data under ID NODE_REPLY_ID.
 *  - NODE_TX_COUNTDOWN 1: Tx_Clock is an input countdown clock whose interval is the time to
 *    the next scheduled frame, so every frame goes out at exactly its scheduled time.
 *
 * Log lines (category "Frames", with logging on), times in integer ns of the importer's time:
 *   tx t_ns=... id=0x... kind=... dl=... data=...
 *   rx t_ns=... op=frame id=0x... kind=CAN|CAN-RTR|FD|FD-BRS ext=0|1 dl=... data=...
 *   rx t_ns=... op=confirm|arbitration-lost id=0x...
 *   rx t_ns=... op=bus-error id=0x... code=... flag=... sender=...
 *   rx t_ns=... op=format-error|wakeup|problem|other ...
 */
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3_model.h"
#include "lsbus_can.h"

typedef struct {
    int64_t t_ns;
    uint32_t id;
    uint8_t flags;  /* 1 FD, 2 BRS, 4 ESI, 8 extended ID, 16 remote (bus/compiled/frames.py FL_*) */
    uint16_t dl;
    uint8_t data[64];
} NodeFrame;

#include "canode_config.h"

enum { VR_TIME = 0, VR_RX_DATA = 1, VR_TX_DATA = 2, VR_RX_CLOCK = 3, VR_TX_CLOCK = 4,
       VR_RX_FRAMES = 10, VR_CONFIRMS = 11, VR_ARBLOST = 12, VR_BUSERRORS = 13, VR_FORMATERRORS = 14, VR_SENT = 15 };

#define BUF 65536
#define SNAP_NS 1000

typedef struct {
    uint8_t rx[BUF], tx[BUF];
    size_t rx_n, tx_n;
    int rx_new, rx_clock, tx_clock, emitted, config_sent;  /* emitted: Tx made in event mode since the last update */
    int next;  /* next schedule index */
    int64_t now;
    int64_t rx_frames, confirms, arb_lost, bus_errors, format_errors, sent;
} Node;

const char *const MODEL_TOKEN = NODE_TOKEN;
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

static void put_frame(Instance *in, uint32_t id, uint8_t fl, const uint8_t *data, uint16_t dl) {
    Node *n = N;
    char h[2 * 64 + 1];
    long e = ls_put_transmit(n->tx, BUF, n->tx_n, id, fl & 8, fl & 1, fl & 16, fl & 2, fl & 4, data, dl);
    if (e < 0) {
        fmu_log(in, fmi3Warning, "logStatusWarning", "Tx_Data full: frame 0x%" PRIX32 " not sent", id);
        return;
    }
    n->tx_n = (size_t)e;
    n->sent++;
    n->tx_clock = 1;
    if (in->state & ST_EVENT) n->emitted = 1;
    hex(h, data, dl);
    fmu_log(in, fmi3OK, "Frames", "tx t_ns=%" PRId64 " id=0x%" PRIX32 " kind=%s ext=%d dl=%u data=%s", n->now, id,
            kind_of(fl & 1, fl & 2, fl & 16), (fl & 8) ? 1 : 0, (unsigned)dl, h);
}

static void put_config(Instance *in) {
    Node *n = N;
    if (n->config_sent) return;
    n->config_sent = 1;
    for (int i = 0; i < NODE_NCONFIG; i++) {
        long e = ls_put_configuration(n->tx, BUF, n->tx_n, (int)NODE_CONFIG[i][0], NODE_CONFIG[i][1]);
        if (e > 0) n->tx_n = (size_t)e;
    }
    if (NODE_NCONFIG > 0) n->tx_clock = 1;
}

static void send_due(Instance *in) {
    Node *n = N;
    while (n->next < NODE_NSCHED && NODE_SCHEDULE[n->next].t_ns <= n->now) {
        const NodeFrame *f = &NODE_SCHEDULE[n->next++];
        put_config(in);
        put_frame(in, f->id, f->flags, f->data, f->dl);
    }
}

static void receive(Instance *in) {
    Node *n = N;
    size_t pos = 0;
    LsOp op;
    char h[2 * 64 + 1];
    if (!(n->rx_new && n->rx_clock)) return;
    n->rx_new = 0;
    while (ls_next(n->rx, n->rx_n, &pos, &op)) {
        const uint8_t *p = op.p;
        if (op.problem) {
            fmu_log(in, fmi3OK, "Frames", "rx t_ns=%" PRId64 " op=problem reason=%d len=%zu", n->now, op.problem, op.len);
            continue;
        }
        switch (op.code) {
        case LS_OP_CAN_TRANSMIT:
        case LS_OP_CANFD_TRANSMIT: {
            int fd = op.code == LS_OP_CANFD_TRANSMIT;
            uint16_t dl = (uint16_t)ls_u16(p + (fd ? 15 : 14));
            uint32_t id = ls_u32(p + 8);
            const uint8_t *d = p + (fd ? 17 : 16);
            n->rx_frames++;
            hex(h, d, dl > 64 ? 64 : dl);
            fmu_log(in, fmi3OK, "Frames", "rx t_ns=%" PRId64 " op=frame id=0x%" PRIX32 " kind=%s ext=%d dl=%u data=%s",
                    n->now, id, kind_of(fd, fd && p[13], !fd && p[13]), p[12], (unsigned)dl, h);
            if (NODE_REPLY_TO >= 0 && !NODE_TX_COUNTDOWN && id == (uint32_t)NODE_REPLY_TO && dl <= 64) {
                uint8_t fl = (uint8_t)((fd ? 1 : 0) | (fd && p[13] ? 2 : 0) | (p[12] ? 8 : 0));
                put_frame(in, (uint32_t)NODE_REPLY_ID, fl, d, dl);
            }
            break;
        }
        case LS_OP_CONFIRM:
        case LS_OP_ARBITRATION_LOST:
            if (op.code == LS_OP_CONFIRM) n->confirms++; else n->arb_lost++;
            fmu_log(in, fmi3OK, "Frames", "rx t_ns=%" PRId64 " op=%s id=0x%" PRIX32, n->now,
                    op.code == LS_OP_CONFIRM ? "confirm" : "arbitration-lost", ls_u32(p + 8));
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
        case LS_OP_WAKEUP:
            fmu_log(in, fmi3OK, "Frames", "rx t_ns=%" PRId64 " op=wakeup", n->now);
            break;
        default:
            fmu_log(in, fmi3OK, "Frames", "rx t_ns=%" PRId64 " op=other code=0x%02X", n->now, (unsigned)op.code);
        }
    }
}

void *model_new(Instance *in) { (void)in; return calloc(1, sizeof(Node)); }
void model_free(void *m) { free(m); }

fmi3Status model_exit_init(Instance *in) {
    Node *n = N;
    n->now = fmu_ns(in->time);
    if (!NODE_TX_COUNTDOWN) put_config(in);  /* a countdown node sends it with its first frame */
    return fmi3OK;
}

fmi3Status model_get_float64(Instance *in, fmi3ValueReference vr, fmi3Float64 *v) {
    if (vr != VR_TIME) return fmi3Error;
    *v = in->time;
    return fmi3OK;
}
fmi3Status model_set_float64(Instance *in, fmi3ValueReference vr, fmi3Float64 v) {
    (void)in; (void)vr; (void)v; return fmi3Error;
}

fmi3Status model_get_int64(Instance *in, fmi3ValueReference vr, fmi3Int64 *v) {
    Node *n = N;
    switch (vr) {
    case VR_RX_FRAMES: *v = n->rx_frames; return fmi3OK;
    case VR_CONFIRMS: *v = n->confirms; return fmi3OK;
    case VR_ARBLOST: *v = n->arb_lost; return fmi3OK;
    case VR_BUSERRORS: *v = n->bus_errors; return fmi3OK;
    case VR_FORMATERRORS: *v = n->format_errors; return fmi3OK;
    case VR_SENT: *v = n->sent; return fmi3OK;
    default:
        fmu_log(in, fmi3Error, "logStatusError", "fmi3GetInt64: no such variable (vr %u)", vr);
        return fmi3Error;
    }
}
fmi3Status model_set_int64(Instance *in, fmi3ValueReference vr, fmi3Int64 v) {
    (void)in; (void)vr; (void)v; return fmi3Error;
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
    (void)in; (void)vr; (void)v; return fmi3Error;
}
fmi3Status model_set_boolean(Instance *in, fmi3ValueReference vr, fmi3Boolean v) {
    (void)in; (void)vr; (void)v; return fmi3Error;
}

fmi3Status model_get_binary(Instance *in, fmi3ValueReference vr, const uint8_t **v, size_t *n) {
    if (vr != VR_TX_DATA) return fmi3Error;
    if (in->state & ST_EVENT) receive(in);
    *v = N->tx;
    *n = N->tx_n;
    return fmi3OK;
}

fmi3Status model_set_binary(Instance *in, fmi3ValueReference vr, const uint8_t *v, size_t n) {
    if (vr != VR_RX_DATA) return fmi3Error;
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
    if (vr != VR_TX_CLOCK) return fmi3Error;
    if (!NODE_TX_COUNTDOWN) {
        receive(in);  /* answers go out in this instant */
        *v = n->tx_clock ? fmi3ClockActive : fmi3ClockInactive;
        n->tx_clock = 0;  /* an output clock is active once per activation */
    } else {
        *v = n->tx_clock ? fmi3ClockActive : fmi3ClockInactive;
    }
    return fmi3OK;
}

fmi3Status model_set_clock(Instance *in, fmi3ValueReference vr, fmi3Clock v) {
    Node *n = N;
    if (vr == VR_RX_CLOCK) { n->rx_clock = v ? 1 : 0; return fmi3OK; }
    if (vr == VR_TX_CLOCK && NODE_TX_COUNTDOWN) {
        n->tx_clock = v ? 1 : 0;
        if (v && n->next < NODE_NSCHED) {
            int64_t due = NODE_SCHEDULE[n->next].t_ns;
            if (due > n->now && due - n->now <= SNAP_NS) n->now = due;
            send_due(in);
        }
        return fmi3OK;
    }
    return fmi3Error;
}

fmi3Status model_get_interval(Instance *in, fmi3ValueReference vr, int64_t *ns, fmi3IntervalQualifier *q) {
    Node *n = N;
    if (vr != VR_TX_CLOCK || !NODE_TX_COUNTDOWN) return fmi3Error;
    if (n->next >= NODE_NSCHED) { *q = fmi3IntervalNotYetKnown; *ns = 0; return fmi3OK; }
    *q = fmi3IntervalChanged;
    *ns = NODE_SCHEDULE[n->next].t_ns - n->now;
    if (*ns <= 0) *ns = 1;  /* overdue (the importer stepped past it): as soon as possible */
    (void)in;
    return fmi3OK;
}

fmi3Status model_enter_event_mode(Instance *in) { (void)in; return fmi3OK; }

fmi3Status model_update_discrete(Instance *in, int *more, int64_t *next_ns) {
    Node *n = N;
    *next_ns = -1;
    receive(in);
    *more = n->emitted;  /* a new answer in this instant: another iteration, so that the importer passes it on */
    n->emitted = 0;
    return fmi3OK;
}

fmi3Status model_enter_step_mode(Instance *in) {
    Node *n = N;
    receive(in);
    n->tx_n = 0;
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
    if (!NODE_TX_COUNTDOWN) send_due(in);
    *event = n->tx_n > 0;
    return fmi3OK;
}
