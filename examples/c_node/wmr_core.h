/*
 * wmr_core.h -- the behaviour of the foreign C node, independent of how frames reach it: one
 * core with a frame-in / frames-out API, used by the SocketCAN program (wmr_node.c) and by the
 * FMI-LS-BUS Network FMU (cnode_fmu.c). Codecs: wmr_frames.h over the code generated from the
 * DBC (build.py). Robot WMR_ROBOT (two digits, 0-based DBC index) is chosen at compile time.
 *
 * Behaviour (times are integer nanoseconds of any monotonic clock: CLOCK_MONOTONIC in the
 * program, the simulation time in the FMU):
 *  - Until the first SYNC, wmr_core_tick() gives a heartbeat (state "ready") and the HELLO frame
 *    (handshake version 1, robot count, dt, scenario digest) every 100 ms, the first at once.
 *  - wmr_core_receive() takes one frame from the bus. The acceptance filter of the program's
 *    socket: standard (11-bit) data frames with the SYNC or the robot's SENS ID; everything else
 *    is WMR_RX_IGNORED and not counted. A frame with one of those IDs that the DBC does not
 *    allow (classic CAN, where every message of the DBC is CAN FD; a length other than the
 *    DBC's; a raw value outside its signal's range) is WMR_RX_REJECTED and counted.
 *  - For each step k, on SYNC(k) and the robot's SENS of step k (in either order), it gives one
 *    command frame CMD(k) with the constant voltages u_R, u_L, once.
 * Every frame it gives is CAN FD with BRS, standard ID. The caller reports what it really sent
 * with wmr_core_sent() (the heartbeat and command counters count frames sent).
 */
#ifndef WMR_CORE_H
#define WMR_CORE_H

#include <stdint.h>

#define WMR_HB_PERIOD_NS 100000000LL /* heartbeat and HELLO period before the first SYNC */

typedef struct {
    uint32_t id;    /* standard 11-bit ID */
    int len;        /* data length (a CAN FD length) */
    uint8_t data[64];
} WmrFrame;         /* a frame the node sends: CAN FD, BRS set */

typedef struct {
    double u_r, u_l, dt_s;
    double n_robots;
    uint64_t hash;
    int started;                /* a valid SYNC was received */
    int hb_sent_once;
    int64_t t_hb_ns;            /* time of the last heartbeat */
    int64_t sync_step, answered, sens_step;
    long syncs, sensors, commands, rejected, heartbeats;
    double last_v, last_w;      /* v, omega of the last valid sensor frame (NaN before) */
} WmrCore;

enum { WMR_CORE_OK = 0, WMR_CORE_BAD_VOLTAGE = 1, WMR_CORE_BAD_HELLO = 2 };
enum { WMR_RX_IGNORED = 0, WMR_RX_REJECTED = 1, WMR_RX_SYNC = 2, WMR_RX_SENSOR = 3 };
enum { WMR_SENT_HEARTBEAT = 1, WMR_SENT_HELLO = 2, WMR_SENT_COMMAND = 3 };

/* the node with its configuration: WMR_CORE_OK, or WMR_CORE_BAD_VOLTAGE (u_r, u_l outside the DBC
 * range of CMD u_R, u_L), WMR_CORE_BAD_HELLO (n_robots, dt_s outside that of HELLO) */
int wmr_core_init(WmrCore *c, double u_r, double u_l, uint64_t hash, double n_robots, double dt_s);

/* the frames due at t_ns (before the first SYNC: HB and HELLO every 100 ms): how many, in out[0..1] */
int wmr_core_tick(WmrCore *c, int64_t t_ns, WmrFrame out[2]);

/* the time of the next frame wmr_core_tick() will give, or -1 (none: the node runs on SYNC) */
int64_t wmr_core_next_tick(const WmrCore *c);

/* one received frame: ext (29-bit ID), rtr (remote), fd (CAN FD); WMR_RX_*, and *n_out (0 or 1)
 * command frames in out */
int wmr_core_receive(WmrCore *c, uint32_t id, int ext, int rtr, int fd, const uint8_t *data, int len,
                     WmrFrame *out, int *n_out);

/* the caller sent f (counts heartbeats and commands); returns WMR_SENT_* or 0 */
int wmr_core_sent(WmrCore *c, const WmrFrame *f);

/* 0-based DBC index of the robot and the IDs of its frames (the generated header's) */
int wmr_core_robot_index(void);
uint32_t wmr_core_sync_id(void);
uint32_t wmr_core_sensor_id(void);
uint32_t wmr_core_command_id(void);

#endif
