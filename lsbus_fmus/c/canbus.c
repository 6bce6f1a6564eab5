/*
 * WMRCanBus: an FMI-LS-BUS CAN / CAN FD Bus Simulation FMU for CANBUS_NODES Network FMUs
 * (terminals Node1..NodeN; N fixed at build time in canbus_config.h).
 *
 * The wire follows the project's bus model (bus/timing.py), in integer nanoseconds:
 *
 *  - Arbitration: whenever the wire is idle, the pending frame with the lowest ID among those
 *    received at or before that instant starts (equal IDs: the one received first); frames of
 *    error-passive nodes come after those of error-active nodes (the suspend transmission of
 *    ISO 11898-1, as FMI-LS-BUS asks). A frame on the wire is never pre-empted; a frame that
 *    arrives at the very instant another one started (a later super-dense iteration of the same
 *    event) still takes part in that arbitration.
 *  - Frame time: worst-case bit stuffing and the BRS data phase, exactly frame_bits /
 *    frame_time_ns of bus/timing.py per frame (CAN FD Transmit: FD, BRS from the operation,
 *    11/29-bit from Ide; CAN Transmit: classic, a remote frame without data field), rounded up to
 *    whole ns.
 *  - At the end of a frame every other node gets the frame (CAN / CAN FD Transmit) and the
 *    sender a Confirm (none when every other node is bus-off), all through their Tx_Data with
 *    the countdown Tx_Clock of their terminal ticking at that instant.
 *  - Lost arbitration: BUFFER_AND_RETRANSMIT (the default) keeps the frame for the next
 *    arbitration; DISCARD_AND_NOTIFY drops it and tells the node with Arbitration Lost at the end
 *    of the winning frame.
 *  - Error injection (parameters BusErrorProbability + Seed, or ErrorFrame): the chosen attempt
 *    occupies the wire for its frame time plus 7 nominal bits (error flag and delimiter instead of
 *    EOF), then every node gets Bus Error (the sender with isSender; the primary error flag once:
 *    the sender for BIT and ACK errors, else the first other terminal); a BUFFER_AND_RETRANSMIT
 *    sender's frame is retransmitted, a DISCARD_AND_NOTIFY sender's is dropped.
 *  - Configuration: the first CAN (FD) baud rate a node configures sets the bus's nominal (data)
 *    rate, unless AcceptConfiguration is false; a rate that disagrees afterwards is a warning and
 *    counts in ConfigurationConflicts. Status: kept per node (passive nodes lose ties, bus-off
 *    nodes neither send nor receive). Wakeup: to every other node one nominal bit later.
 *  - A malformed operation, or a CAN XL Transmit (not simulated), is answered with a Format
 *    Error carrying it, one nominal bit later.
 *
 * The log (loggingOn, category "Frames") has one line per delivered frame, bus error and lost
 * arbitration: who sent it, when it was queued, started and ended.
 */
#include <inttypes.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "canbus.h"

/* ---- frame timing: bus/timing.py ------------------------------------------------------ */
static const int FD_LEN[] = {0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64};

static int64_t fd_length(int64_t n) {
    for (int i = 0; i < 16; i++)
        if (FD_LEN[i] >= n) return FD_LEN[i];
    return 64;
}

static int64_t stuff(int64_t bits) { return bits + (bits - 1) / 4; }

static int64_t frame_bits(int64_t n, int fd, int ext) {
    if (fd) {
        n = fd_length(n);
        return stuff((ext ? 41 : 22) + 8 * n) + (n <= 16 ? 28 : 33) + 12;
    }
    return stuff((ext ? 39 : 19) + 8 * n + 16) + 12;
}

/* ceil((nom/nominal + dat/data) s) in ns, exactly (bus/timing.py frame_time_ns), in 64-bit integers:
   nom e9 / nominal = q1 + r1/nominal, dat e9 / data = q2 + r2/data, and the fractions add to 0, <= 1 or > 1 */
static int64_t bits_ns(int64_t nom, int64_t dat, int64_t nominal, int64_t data) {
    uint64_t a = (uint64_t)nom * 1000000000u, b = (uint64_t)dat * 1000000000u, n = (uint64_t)nominal,
             d = (uint64_t)data;
    uint64_t q1 = a / n, r1 = a % n, q2 = b / d, r2 = b % d;  /* rates <= 2^32 - 1: the products fit */
    uint64_t extra = (r1 == 0 && r2 == 0) ? 0 : (r1 * d <= n * (d - r2) ? 1 : 2);
    return (int64_t)(q1 + q2 + extra);
}

static int64_t frame_ns(const Bus *b, const PFrame *f, int extra_nominal_bits) {
    int fd = f->flags & F_FD, ext = (f->flags & F_EXT) != 0;
    int64_t n = (f->flags & F_RTR) ? 0 : f->dl;
    int64_t total = frame_bits(n, fd, ext), nom = total, dat = 0;
    if (fd && (f->flags & F_BRS)) {
        nom = ext ? 57 : 34;
        dat = total - nom;
    }
    return bits_ns(nom + extra_nominal_bits, dat, b->nominal, b->data_rate);
}

static int64_t bit_ns(const Bus *b) { return bits_ns(1, 0, b->nominal, b->data_rate); }

/* ---- deterministic error decisions: a function of (seed, frame, attempt) only ---------- */
static uint64_t splitmix64(uint64_t x) {
    x += 0x9E3779B97F4A7C15ull;
    x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
    x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
    return x ^ (x >> 31);
}

static int attempt_fails(const Bus *b, const PFrame *f) {
    if (b->err_frame >= 0 && f->seq == (uint64_t)b->err_frame && f->retries == 0) return 1;
    if (b->p_err > 0.0) {
        uint64_t h = splitmix64((uint64_t)b->seed ^ splitmix64(f->seq * 1000003u + (uint64_t)f->retries));
        return (double)(h >> 11) * 0x1.0p-53 < b->p_err;
    }
    return 0;
}

/* ---- outboxes: operations waiting for their instant ------------------------------------- */

static uint8_t *ob_reserve(Instance *in, int k, int64_t due, size_t len) {
    Term *t = &B->t[k];
    if (t->oe_n >= OB_N || t->ob_n + len > OB_CAP) {
        B->undelivered++;
        fmu_log(in, fmi3Warning, "logStatusWarning", "Node%d: outbox full, an operation of %zu bytes is lost",
                k + 1, len);
        return NULL;
    }
    t->oe[t->oe_n].due = due;
    t->oe[t->oe_n].off = (uint32_t)t->ob_n;
    t->oe[t->oe_n].len = (uint32_t)len;
    t->oe_n++;
    t->ob_n += len;
    return t->ob + t->ob_n - len;
}

static void ob_frame(Instance *in, int k, int64_t due, const PFrame *f) {
    uint8_t *p = ob_reserve(in, k, due, (f->flags & F_FD ? 17u : 16u) + f->dl);
    if (p) ls_put_transmit(p, 17 + 64, 0, f->id, f->flags & F_EXT, f->flags & F_FD, f->flags & F_RTR,
                           f->flags & F_BRS, f->flags & F_ESI, f->data, f->dl);
}

static void ob_id_op(Instance *in, int k, int64_t due, uint32_t code, uint32_t id) {
    uint8_t *p = ob_reserve(in, k, due, 12);
    if (p) ls_put_id_op(p, 12, 0, code, id);
}

static void ob_format_error(Instance *in, int k, int64_t due, const uint8_t *op, size_t n) {
    uint8_t *p;
    if (n > 0xFFFF) n = 0xFFFF;
    p = ob_reserve(in, k, due, 10 + n);
    if (p) ls_put_format_error(p, 10 + n, 0, op, n);
    B->fe_sent++;
}

int64_t next_due(const Bus *b, int k) {
    int64_t best = INT64_MAX;
    const Term *t = &b->t[k];
    for (int i = 0; i < t->oe_n; i++)
        if (t->oe[i].due < best) best = t->oe[i].due;
    if (b->inflight >= 0 && b->fl_end < best) best = b->fl_end;
    return best;
}

static void flush(Instance *in, int k) {
    Term *t = &B->t[k];
    int keep = 0;
    size_t w = 0;
    for (int i = 0; i < t->oe_n; i++) {
        OEntry e = t->oe[i];
        if (e.due <= B->now) {
            if (t->tx_n + e.len <= TX_CAP) {
                memcpy(t->tx + t->tx_n, t->ob + e.off, e.len);
                t->tx_n += e.len;
            } else {
                B->undelivered++;
                fmu_log(in, fmi3Warning, "logStatusWarning", "Node%d: Tx_Data full, an operation is lost", k + 1);
            }
        } else {
            memmove(t->ob + w, t->ob + e.off, e.len);
            e.off = (uint32_t)w;
            w += e.len;
            t->oe[keep++] = e;
        }
    }
    t->oe_n = keep;
    t->ob_n = w;
    if (CANBUS_TX_TRIGGERED && t->tx_n > 0) t->tx_clock = 1;
}

/* ---- the wire -------------------------------------------------------------------------- */
static const char *kind_of(uint8_t fl) {
    if (fl & F_FD) return (fl & F_BRS) ? "FD-BRS" : "FD";
    return (fl & F_RTR) ? "CAN-RTR" : "CAN";
}

static void log_frame(Instance *in, const char *what, const PFrame *f, int64_t start, int64_t end) {
    char hex[2 * 64 + 1];
    if (!in->loggingOn) return;
    for (int j = 0; j < f->dl; j++) snprintf(hex + 2 * j, 3, "%02X", f->data[j]);
    hex[2 * f->dl] = 0;
    fmu_log(in, fmi3OK, "Frames", "%s t_ns=%" PRId64 " start_ns=%" PRId64 " queued_ns=%" PRId64
            " from=Node%d id=0x%" PRIX32 " kind=%s ext=%d dl=%u data=%s", what, end, start, f->t_enq, f->term + 1,
            f->id, kind_of(f->flags), (f->flags & F_EXT) ? 1 : 0, (unsigned)f->dl, hex);
}

static int passive(const Bus *b, int term) { return b->t[term].status == 2; }

/* start the next frame if the wire is idle; 0 if none could start by now */
static int start_next(Instance *in) {
    Bus *b = B;
    int64_t tmin = INT64_MAX, t0;
    int best = -1;
    if (b->inflight >= 0) return 0;
    for (int i = 0; i < POOL; i++)
        if (b->pool[i].used && b->pool[i].t_enq < tmin) tmin = b->pool[i].t_enq;
    if (tmin == INT64_MAX) return 0;
    t0 = tmin > b->bus_free ? tmin : b->bus_free;
    if (t0 > b->now) return 0;
    for (int i = 0; i < POOL; i++) {
        const PFrame *f = &b->pool[i], *g;
        if (!f->used || f->t_enq > t0) continue;
        if (best < 0) { best = i; continue; }
        g = &b->pool[best];
        if (passive(b, f->term) != passive(b, g->term)) {
            if (!passive(b, f->term)) best = i;
        } else if (f->id < g->id || (f->id == g->id && f->seq < g->seq)) {
            best = i;
        }
    }
    b->inflight = best;
    b->fl_start = t0;
    b->fl_error = attempt_fails(b, &b->pool[best]);
    b->fl_end = t0 + frame_ns(b, &b->pool[best], b->fl_error ? 7 : 0);
    return 1;
}

static void complete(Instance *in) {
    Bus *b = B;
    PFrame *f = &b->pool[b->inflight];
    int64_t T = b->fl_end;
    int s = f->term;
    b->busy += T - b->fl_start;
    if (b->fl_error) {
        int code = (int)b->err_code, primary = s;
        if (code != 1 && code != 5)
            for (int k = 0; k < NT; k++)
                if (k != s) { primary = k; break; }
        for (int k = 0; k < NT; k++) {
            uint8_t *p = ob_reserve(in, k, T, 15);
            if (p) ls_put_bus_error(p, 15, 0, f->id, code, k == primary ? 1 : 2, k == s);
        }
        b->bus_errors++;
        log_frame(in, "bus-error", f, b->fl_start, T);
        if (b->t[s].behaviour == 1) f->retries++;
        else f->used = 0;
    } else {
        int others = 0;
        for (int k = 0; k < NT; k++) {
            if (k == s || b->t[k].status == 3) continue;
            ob_frame(in, k, T, f);
            others++;
        }
        if (others > 0 || NT == 1) ob_id_op(in, s, T, LS_OP_CONFIRM, f->id);
        b->delivered++;
        log_frame(in, "frame", f, b->fl_start, T);
        f->used = 0;
    }
    for (int i = 0; i < POOL; i++) {  /* lost arbitration at fl_start, DISCARD_AND_NOTIFY nodes */
        PFrame *g = &b->pool[i];
        if (!g->used || i == b->inflight || g->term == s || g->t_enq > b->fl_start || b->t[g->term].behaviour != 2)
            continue;
        ob_id_op(in, g->term, T, LS_OP_ARBITRATION_LOST, g->id);
        b->arb_lost++;
        log_frame(in, "arbitration-lost", g, b->fl_start, T);
        g->used = 0;
    }
    b->bus_free = T;
    b->inflight = -1;
}

static int enqueue(Instance *in, int k, const LsOp *op) {
    Bus *b = B;
    const uint8_t *p = op->p;
    PFrame *f = NULL;
    if (b->t[k].status == 3) {
        b->dropped++;
        fmu_log(in, fmi3Warning, "logStatusWarning", "Node%d is bus-off (its Status) and sent a frame: dropped", k + 1);
        return 0;
    }
    for (int i = 0; i < POOL; i++)
        if (!b->pool[i].used) { f = &b->pool[i]; break; }
    if (!f) {
        b->dropped++;
        fmu_log(in, fmi3Warning, "logStatusWarning", "the bus holds %d pending frames; a frame of Node%d is dropped",
                POOL, k + 1);
        return 0;
    }
    memset(f, 0, sizeof *f);
    f->used = 1;
    f->term = k;
    f->id = ls_u32(p + 8);
    if (p[12]) f->flags |= F_EXT;
    if (op->code == LS_OP_CANFD_TRANSMIT) {
        f->flags |= F_FD | (p[13] ? F_BRS : 0) | (p[14] ? F_ESI : 0);
        f->dl = (uint16_t)ls_u16(p + 15);
        memcpy(f->data, p + 17, f->dl);
    } else {
        if (p[13]) f->flags |= F_RTR;
        f->dl = (uint16_t)ls_u16(p + 14);
        memcpy(f->data, p + 16, f->dl);
    }
    f->t_enq = b->now;
    f->seq = b->seq++;
    return 1;
}

static const char *const REASONS[] = {"", "truncated", "bad_length", "unknown_opcode", "length_mismatch",
                                      "bad_boolean", "bad_id", "bad_data_length", "bad_error_code", "bad_error_flag",
                                      "bad_status", "bad_config_kind", "bad_config_value"};

static void configure(Instance *in, int k, const uint8_t *p) {
    Bus *b = B;
    int kind = p[8];
    if (kind == 4) {
        b->t[k].behaviour = p[9];
        fmu_log(in, fmi3OK, "Frames", "Node%d: arbitration lost behaviour %s", k + 1,
                p[9] == 1 ? "BUFFER_AND_RETRANSMIT" : "DISCARD_AND_NOTIFY");
        return;
    }
    if (kind == 3) {
        fmu_log(in, fmi3Warning, "logStatusWarning", "Node%d configured a CAN XL baud rate; CAN XL is not simulated",
                k + 1);
        return;
    }
    {
        int64_t v = ls_u32(p + 9), *rate = kind == 1 ? &b->nominal : &b->data_rate;
        int *set = kind == 1 ? &b->nominal_set : &b->data_set;
        const char *what = kind == 1 ? "CAN" : "CAN FD";
        if (v == *rate) {
            *set = 1;
        } else if (b->accept && !*set) {
            fmu_log(in, fmi3OK, "Frames", "Node%d configured the %s baud rate %" PRId64 " bit/s: the bus runs at it",
                    k + 1, what, v);
            *rate = v;
            *set = 1;
        } else {
            b->conflicts++;
            fmu_log(in, fmi3Warning, "logStatusWarning",
                    "Node%d configured the %s baud rate %" PRId64 " bit/s, but the bus runs at %" PRId64 " bit/s (%s)",
                    k + 1, what, v, *rate, b->accept ? "configured first by another node" :
                    "AcceptConfiguration = false");
        }
    }
}

static void receive(Instance *in, int k) {
    Bus *b = B;
    Term *t = &b->t[k];
    size_t pos = 0;
    LsOp op;
    int64_t soon = b->now + bit_ns(b);
    while (ls_next(t->rx, t->rx_n, &pos, &op)) {
        if (op.problem) {
            fmu_log(in, fmi3Warning, "logStatusWarning", "Node%d sent a malformed operation (%s, %zu bytes at %zu): "
                    "answered with Format Error", k + 1, REASONS[op.problem], op.len, op.off);
            ob_format_error(in, k, soon, op.p, op.len);
            continue;
        }
        switch (op.code) {
        case LS_OP_CAN_TRANSMIT:
        case LS_OP_CANFD_TRANSMIT:
            enqueue(in, k, &op);
            break;
        case LS_OP_CANXL_TRANSMIT:
            fmu_log(in, fmi3Warning, "logStatusWarning", "Node%d sent CAN XL Transmit: CAN XL is not simulated by "
                    "this bus (answered with Format Error)", k + 1);
            ob_format_error(in, k, soon, op.p, op.len);
            break;
        case LS_OP_CONFIGURATION:
            configure(in, k, op.p);
            break;
        case LS_OP_STATUS:
            t->status = op.p[8];
            fmu_log(in, fmi3OK, "Frames", "Node%d: status %s", k + 1,
                    t->status == 1 ? "ERROR_ACTIVE" : t->status == 2 ? "ERROR_PASSIVE" : "BUS_OFF");
            if (t->status == 3)
                for (int i = 0; i < POOL; i++)
                    if (b->pool[i].used && b->pool[i].term == k && i != b->inflight) {
                        b->pool[i].used = 0;
                        b->dropped++;
                    }
            break;
        case LS_OP_WAKEUP:
            for (int j = 0; j < NT; j++)
                if (j != k) {
                    uint8_t *p = ob_reserve(in, j, soon, 8);
                    if (p) ls_put_wakeup(p, 8, 0);
                }
            break;
        case LS_OP_FORMAT_ERROR:
            b->fe_recv++;
            fmu_log(in, fmi3Warning, "logStatusWarning", "Node%d reports a Format Error on %u bytes it received", k + 1,
                    (unsigned)ls_u16(op.p + 8));
            break;
        default:  /* Confirm, Arbitration Lost, Bus Error: a bus simulation's operations */
            b->ignored++;
            fmu_log(in, fmi3Warning, "logStatusWarning", "Node%d sent operation 0x%02X, which only a bus simulation "
                    "sends: ignored", k + 1, (unsigned)op.code);
        }
    }
}

/* everything up to now: new Rx, frames ending by now, the next start, the due outboxes */
void evaluate(Instance *in) {
    Bus *b = B;
    int any = 0;
    for (int k = 0; k < NT; k++)
        if (b->t[k].rx_new && b->t[k].rx_clock) {
            int64_t before = (int64_t)b->seq;
            receive(in, k);
            b->t[k].rx_new = 0;
            any |= (int64_t)b->seq != before;
        }
    if (any && b->inflight >= 0 && b->fl_start == b->now)
        b->inflight = -1;  /* new frames at the instant the wire was taken: arbitrate again */
    for (;;) {
        if (b->inflight < 0 && !start_next(in)) break;
        if (b->fl_end > b->now) break;
        complete(in);
    }
    for (int k = 0; k < NT; k++) flush(in, k);
}

