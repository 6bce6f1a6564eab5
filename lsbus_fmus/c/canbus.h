/*
 * WMRCanBus: the bus state shared by canbus.c (the wire: arbitration, timing, deliveries) and
 * canbus_vars.c (the FMI variables: parameters, outputs, terminals, clocks). See canbus.c.
 */
#ifndef CANBUS_H
#define CANBUS_H

#include <stdint.h>

#include "canbus_config.h"
#include "fmi3_model.h"
#include "lsbus_can.h"

#define NT CANBUS_NODES
#define POOL 1024
#define RX_CAP 65536
#define TX_CAP 65536
#define OB_CAP 65536
#define OB_N 512
#define SNAP_NS 1000 /* a Tx clock tick within 1 us of the announced time is that time */

enum { F_FD = 1, F_BRS = 2, F_ESI = 4, F_EXT = 8, F_RTR = 16 };  /* bus/compiled/frames.py FL_* */

/* value references (modelDescription.xml is generated with the same numbers by build.py) */
enum {
    VR_TIME = 0, VR_NOMINAL = 1, VR_DATA = 2, VR_ACCEPT = 3, VR_PERR = 4, VR_SEED = 5, VR_ERRFRAME = 6,
    VR_ERRCODE = 7,
    VR_DELIVERED = 20, VR_BUSERRORS = 21, VR_ARBLOST = 22, VR_FE_SENT = 23, VR_FE_RECV = 24, VR_CONFLICTS = 25,
    VR_DROPPED = 26, VR_BUSY = 27, VR_UNDELIVERED = 28, VR_LATE = 29, VR_IGNORED = 30, VR_BUS_NOMINAL = 31,
    VR_BUS_DATA = 32,
    VR_TERM0 = 100, VR_TERM_STRIDE = 10  /* + 0 Rx_Data, 1 Tx_Data, 2 Rx_Clock, 3 Tx_Clock, 4 BusNotifications */
};

typedef struct {
    int used, term, retries;
    uint32_t id;
    uint8_t flags;
    uint16_t dl;
    uint8_t data[64];
    int64_t t_enq;
    uint64_t seq;
} PFrame;

typedef struct { int64_t due; uint32_t off, len; } OEntry;

typedef struct {
    uint8_t rx[RX_CAP];
    size_t rx_n;
    int rx_new, rx_clock;
    uint8_t tx[TX_CAP];
    size_t tx_n;
    int tx_clock;   /* Tx_Clock active at this instant (countdown: ticked by the importer; triggered: by us) */
    int tx_seen;    /* the importer ticked it (countdown) or read it active (triggered) at this instant */
    uint8_t ob[OB_CAP];
    size_t ob_n;
    OEntry oe[OB_N];
    int oe_n;
    int behaviour, status;
} Term;

typedef struct {
    /* parameters */
    int64_t p_nominal, p_data, seed, err_frame, err_code;
    int accept;
    double p_err;
    /* bus */
    int64_t nominal, data_rate, now, bus_free, fl_start, fl_end;
    int nominal_set, data_set, inflight, fl_error;
    uint64_t seq;
    PFrame pool[POOL];
    Term t[NT];
    /* counters */
    int64_t delivered, bus_errors, arb_lost, fe_sent, fe_recv, conflicts, dropped, busy, undelivered, late, ignored;
    int late_logged;
} Bus;

#define B ((Bus *)in->model)

/* canbus.c */
void evaluate(Instance *in);                 /* Rx read, frames ending by now done, outboxes due now flushed */
int64_t next_due(const Bus *b, int k);       /* terminal k's next delivery time, INT64_MAX if none */

#endif
