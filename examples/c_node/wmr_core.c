/*
 * wmr_core.c -- the C node's behaviour (wmr_core.h), shared by wmr_node.c (SocketCAN) and
 * cnode_fmu.c (FMI-LS-BUS Network FMU). Frames are built and read by wmr_frames.h, over the
 * codecs generated from the DBC; nothing here knows an ID or a layout of its own.
 */
#include <math.h>
#include <string.h>

#include "wmr.h"
#include "wmr_frames.h"
#include "wmr_core.h"

#define INDEX_(n) (1##n - 100)
#define INDEX(n) INDEX_(n)

int wmr_core_robot_index(void) { return INDEX(WMR_ROBOT); }
uint32_t wmr_core_sync_id(void) { return WMR_SYNC_FRAME_ID; }
uint32_t wmr_core_sensor_id(void) { return SENS_ID; }
uint32_t wmr_core_command_id(void) { return CMD_ID; }

int wmr_core_init(WmrCore *c, double u_r, double u_l, uint64_t hash, double n_robots, double dt_s) {
    uint8_t probe[64];
    memset(c, 0, sizeof *c);
    c->u_r = u_r;
    c->u_l = u_l;
    c->hash = hash;
    c->n_robots = n_robots;
    c->dt_s = dt_s;
    c->sync_step = c->answered = c->sens_step = -1;
    c->last_v = c->last_w = NAN;
    if (wmr_frame_command(probe, u_r, u_l, 0.0) < 0) return WMR_CORE_BAD_VOLTAGE;
    if (wmr_frame_hello(probe, 1.0, n_robots, dt_s, hash) < 0) return WMR_CORE_BAD_HELLO;
    return WMR_CORE_OK;
}

int64_t wmr_core_next_tick(const WmrCore *c) {
    if (c->started) return -1;
    return c->hb_sent_once ? c->t_hb_ns + WMR_HB_PERIOD_NS : 0;
}

int wmr_core_tick(WmrCore *c, int64_t t_ns, WmrFrame out[2]) {
    int k = 0, n;
    if (c->started || (c->hb_sent_once && t_ns - c->t_hb_ns < WMR_HB_PERIOD_NS)) return 0;
    n = wmr_frame_heartbeat(out[k].data, (double)HB_READY, 0.0, 0.0);
    if (n == HB_LEN) { out[k].id = HB_ID; out[k].len = n; k++; }
    n = wmr_frame_hello(out[k].data, 1.0, c->n_robots, c->dt_s, c->hash);
    if (n == HELLO_LEN) { out[k].id = HELLO_ID; out[k].len = n; k++; }
    c->t_hb_ns = t_ns;
    c->hb_sent_once = 1;
    return k;
}

int wmr_core_receive(WmrCore *c, uint32_t id, int ext, int rtr, int fd, const uint8_t *data, int len,
                     WmrFrame *out, int *n_out) {
    int verdict;
    *n_out = 0;
    if (ext || rtr || (id != WMR_SYNC_FRAME_ID && id != SENS_ID)) return WMR_RX_IGNORED;  /* the filter */
    if (!fd) { c->rejected++; return WMR_RX_REJECTED; }  /* classic CAN: every message of the DBC is CAN FD */
    if (id == WMR_SYNC_FRAME_ID) {
        double step;
        if (wmr_read_sync(data, len, &step) != 0) { c->rejected++; return WMR_RX_REJECTED; }
        c->sync_step = (int64_t)step;
        c->syncs++;
        c->started = 1;
        verdict = WMR_RX_SYNC;
    } else {
        double y[10];
        if (wmr_read_sensor(data, len, y) != 0) { c->rejected++; return WMR_RX_REJECTED; }
        c->sens_step = (int64_t)y[9];
        c->last_v = y[3];
        c->last_w = y[4];
        c->sensors++;
        verdict = WMR_RX_SENSOR;
    }
    if (c->sync_step >= 0 && c->sens_step == c->sync_step && c->answered != c->sync_step) {
        int n = wmr_frame_command(out->data, c->u_r, c->u_l, (double)c->sync_step);
        if (n == CMD_LEN) { out->id = CMD_ID; out->len = n; *n_out = 1; }
        c->answered = c->sync_step;
    }
    return verdict;
}

int wmr_core_sent(WmrCore *c, const WmrFrame *f) {
    if (f->id == HB_ID) { c->heartbeats++; return WMR_SENT_HEARTBEAT; }
    if (f->id == CMD_ID) { c->commands++; return WMR_SENT_COMMAND; }
    return f->id == HELLO_ID ? WMR_SENT_HELLO : 0;
}
