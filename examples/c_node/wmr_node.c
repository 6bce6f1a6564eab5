/*
 * wmr_node -- a foreign controller node in C: raw SocketCAN (CAN FD), codecs generated from
 * bus/wmr.dbc by `cantools generate_c_source` (build.py). It knows the bus only through the
 * generated wmr.h: frame IDs, lengths and signal layouts are the DBC's, nothing is written here.
 *
 *   wmr_node IFNAME U_R U_L SCENARIO_HASH N_ROBOTS DT_S [IDLE_S]
 *
 * Robot WMR_ROBOT (two digits, 0-based DBC index, chosen at compile time: -DWMR_ROBOT=02).
 * Until the first SYNC it sends a heartbeat (state "ready") and its HELLO frame every 100 ms,
 * as the Python controllers do: the start-up handshake of real-time mode, announcing the
 * scenario it was configured for (SCENARIO_HASH: the 16 hex digits `wmr-cosim handshake
 * SCENARIO` prints, with its robot count and dt); the plant side starts only when every robot
 * has announced its scenario. For every step k it answers SYNC(k) and the robot's sensor frame of step k
 * with one command frame CMD(k) carrying the constant voltages U_R, U_L. It stops on SIGTERM or
 * SIGINT, or IDLE_S seconds (default 30) without a SYNC, and prints its counters as one JSON line.
 *
 * Frames the DBC does not allow (classic CAN for these CAN FD messages, a length other than the
 * DBC's, a raw value outside its signal's DBC range) are counted in "rejected" and never used, as
 * the Python decoder rejects them (wmr_frames.h: wmr_read_sync, wmr_read_sensor); other IDs,
 * extended and remote frames are kept out by the kernel filter (and ignored by the core alike).
 *
 * The behaviour is the core's (wmr_core.c, shared with the FMI-LS-BUS Network FMU cnode_fmu.c);
 * this file is the SocketCAN transport, the command line and the idle timeout.
 *
 * The frames it sends are built in wmr_frames.h: range-checked, and rounded as the Python codecs
 * round (half to even), so its bytes are theirs. U_R, U_L, N_ROBOTS or DT_S outside the DBC's
 * ranges are refused at start (exit 2), where the Python encoders would raise.
 */
#include <errno.h>
#include <math.h>
#include <net/if.h>
#include <poll.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include <linux/can.h>
#include <linux/can/raw.h>

#include "wmr_core.h"

static volatile sig_atomic_t stop_flag = 0;
static void on_signal(int sig) { (void)sig; stop_flag = 1; }

static int64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + (int64_t)ts.tv_nsec;
}

static double now_s(void) { return 1e-9 * (double)now_ns(); }

/* one frame of the core (CAN FD, BRS set); counted by the core when written */
static void send_frame(int s, WmrCore *core, const WmrFrame *w) {
    struct canfd_frame f;
    memset(&f, 0, sizeof f);
    f.can_id = w->id;
    f.len = (uint8_t)w->len;
    f.flags = CANFD_BRS;
    memcpy(f.data, w->data, (size_t)w->len);
    if (write(s, &f, CANFD_MTU) == CANFD_MTU) wmr_core_sent(core, w);
}

int main(int argc, char **argv) {
    if (argc < 7) {
        fprintf(stderr, "usage: %s IFNAME U_R U_L SCENARIO_HASH N_ROBOTS DT_S [IDLE_S]\n", argv[0]);
        return 2;
    }
    const char *ifname = argv[1];
    const double u_r = atof(argv[2]), u_l = atof(argv[3]);
    char *end = NULL;
    const unsigned long long scenario_hash = strtoull(argv[4], &end, 16);
    if (end == argv[4] || *end != '\0') {
        fprintf(stderr, "wmr_node: SCENARIO_HASH: expected hex digits (wmr-cosim handshake SCENARIO), got %s\n",
                argv[4]);
        return 2;
    }
    const int n_robots = atoi(argv[5]);
    const double dt_s = atof(argv[6]);
    const double idle_s = argc > 7 ? atof(argv[7]) : 30.0;
    WmrCore core;
    switch (wmr_core_init(&core, u_r, u_l, (uint64_t)scenario_hash, (double)n_robots, dt_s)) {
    case WMR_CORE_BAD_VOLTAGE:
        fprintf(stderr, "wmr_node: U_R, U_L: outside the DBC range of CMD u_R, u_L\n");
        return 2;
    case WMR_CORE_BAD_HELLO:
        fprintf(stderr, "wmr_node: N_ROBOTS, DT_S: outside the DBC range of HELLO n_robots, dt\n");
        return 2;
    default:
        break;
    }

    int s = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (s < 0) { perror("wmr_node: socket(PF_CAN)"); return 1; }
    int on = 1;
    if (setsockopt(s, SOL_CAN_RAW, CAN_RAW_FD_FRAMES, &on, sizeof on) < 0) {
        perror("wmr_node: CAN_RAW_FD_FRAMES");
        return 1;
    }
    /* kernel acceptance filter: standard data frames with the SYNC or our sensor ID only */
    struct can_filter flt[2] = {
        {wmr_core_sync_id(), CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_SFF_MASK},
        {wmr_core_sensor_id(), CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_SFF_MASK},
    };
    if (setsockopt(s, SOL_CAN_RAW, CAN_RAW_FILTER, flt, sizeof flt) < 0) {
        perror("wmr_node: CAN_RAW_FILTER");
        return 1;
    }
    struct ifreq ifr;
    memset(&ifr, 0, sizeof ifr);
    strncpy(ifr.ifr_name, ifname, IFNAMSIZ - 1);
    if (ioctl(s, SIOCGIFINDEX, &ifr) < 0) { perror("wmr_node: SIOCGIFINDEX"); return 1; }
    struct sockaddr_can addr;
    memset(&addr, 0, sizeof addr);
    addr.can_family = AF_CAN;
    addr.can_ifindex = ifr.ifr_ifindex;
    if (bind(s, (struct sockaddr *)&addr, sizeof addr) < 0) { perror("wmr_node: bind"); return 1; }
    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);

    double t_last = now_s();
    const double t_start = t_last;

    while (!stop_flag) {
        WmrFrame out[2];
        int n_out = wmr_core_tick(&core, now_ns(), out);
        for (int i = 0; i < n_out; i++) send_frame(s, &core, &out[i]);
        double t = now_s();
        if (t - (core.started ? t_last : t_start) > idle_s) break;
        struct pollfd p = {s, POLLIN, 0};
        int r = poll(&p, 1, 50);
        if (r < 0) { if (errno == EINTR) continue; perror("wmr_node: poll"); return 1; }
        if (r == 0) continue;
        struct canfd_frame f;
        ssize_t nb = read(s, &f, sizeof f);
        if (nb < 0) { if (errno == EINTR) continue; perror("wmr_node: read"); return 1; }
        if (f.can_id & CAN_ERR_FLAG) continue; /* not a frame (error frames are not asked for) */
        /* nb == CAN_MTU: a classic CAN frame (every message of the DBC is CAN FD): rejected */
        int ext = (f.can_id & CAN_EFF_FLAG) != 0, rtr = (f.can_id & CAN_RTR_FLAG) != 0;
        uint32_t id = f.can_id & (ext ? CAN_EFF_MASK : CAN_SFF_MASK);
        int verdict = wmr_core_receive(&core, id, ext, rtr, nb == CANFD_MTU, f.data, f.len, out, &n_out);
        if (verdict == WMR_RX_SYNC) t_last = now_s();
        if (n_out) send_frame(s, &core, &out[0]);
    }
    close(s);
    char v[32] = "null", w[32] = "null";
    if (!isnan(core.last_v)) snprintf(v, sizeof v, "%.9g", core.last_v);
    if (!isnan(core.last_w)) snprintf(w, sizeof w, "%.9g", core.last_w);
    printf("{\"robot_index\": %d, \"syncs\": %ld, \"sensors\": %ld, \"commands\": %ld, \"rejected\": %ld, "
           "\"heartbeats\": %ld, \"last_step\": %lld, \"v\": %s, \"omega\": %s}\n",
           wmr_core_robot_index(), core.syncs, core.sensors, core.commands, core.rejected, core.heartbeats,
           (long long)core.sync_step, v, w);
    fflush(stdout);
    return 0;
}
