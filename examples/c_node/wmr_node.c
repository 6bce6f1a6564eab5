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
 * DBC's, a raw value outside its signal's DBC range, extended or remote frames, which the kernel
 * filter already keeps out) are counted in "rejected" and never used, as the Python decoder
 * rejects them (wmr_frames.h: wmr_read_sync, wmr_read_sensor).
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

#include "wmr.h"
#include "wmr_frames.h"

#define INDEX_(n) (1##n - 100)
#define INDEX(n) INDEX_(n)

static volatile sig_atomic_t stop_flag = 0;
static void on_signal(int sig) { (void)sig; stop_flag = 1; }

static double now_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static int send_fd(int s, uint32_t id, const uint8_t *data, int len) {
    struct canfd_frame f;
    memset(&f, 0, sizeof f);
    f.can_id = id;
    f.len = (uint8_t)len;
    f.flags = CANFD_BRS;
    memcpy(f.data, data, (size_t)len);
    return write(s, &f, CANFD_MTU) == CANFD_MTU ? 0 : -1;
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
    {
        uint8_t probe[64];
        if (wmr_frame_command(probe, u_r, u_l, 0.0) < 0) {
            fprintf(stderr, "wmr_node: U_R, U_L: outside the DBC range of CMD u_R, u_L\n");
            return 2;
        }
        if (wmr_frame_hello(probe, 1.0, (double)n_robots, dt_s, (uint64_t)scenario_hash) < 0) {
            fprintf(stderr, "wmr_node: N_ROBOTS, DT_S: outside the DBC range of HELLO n_robots, dt\n");
            return 2;
        }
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
        {WMR_SYNC_FRAME_ID, CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_SFF_MASK},
        {SENS_ID, CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_SFF_MASK},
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

    long syncs = 0, sensors = 0, commands = 0, rejected = 0, heartbeats = 0;
    int64_t sync_step = -1, answered = -1, sens_step = -1;
    double last_v = NAN, last_w = NAN;
    double t_last = now_s(), t_hb = 0.0;
    const double t_start = t_last;
    int started = 0;

    while (!stop_flag) {
        double t = now_s();
        if (!started && t - t_hb >= 0.1) {
            uint8_t buf[64];
            int n = wmr_frame_heartbeat(buf, (double)HB_READY, 0.0, 0.0);
            if (n == HB_LEN && send_fd(s, HB_ID, buf, n) == 0) heartbeats++;
            n = wmr_frame_hello(buf, 1.0, (double)n_robots, dt_s, (uint64_t)scenario_hash);
            if (n == HELLO_LEN) send_fd(s, HELLO_ID, buf, n);
            t_hb = t;
        }
        if (t - (started ? t_last : t_start) > idle_s) break;
        struct pollfd p = {s, POLLIN, 0};
        int r = poll(&p, 1, 50);
        if (r < 0) { if (errno == EINTR) continue; perror("wmr_node: poll"); return 1; }
        if (r == 0) continue;
        struct canfd_frame f;
        ssize_t nb = read(s, &f, sizeof f);
        if (nb < 0) { if (errno == EINTR) continue; perror("wmr_node: read"); return 1; }
        if (nb != CANFD_MTU || (f.can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG))) {
            rejected++; /* classic CAN frame (every message of the DBC is CAN FD), or not a data frame */
            continue;
        }
        uint32_t id = f.can_id & CAN_SFF_MASK;
        if (id == WMR_SYNC_FRAME_ID) {
            double step;
            if (wmr_read_sync(f.data, f.len, &step) != 0) { rejected++; continue; }
            sync_step = (int64_t)step;
            syncs++;
            started = 1;
            t_last = now_s();
        } else if (id == SENS_ID) {
            double y[10];
            if (wmr_read_sensor(f.data, f.len, y) != 0) { rejected++; continue; }
            sens_step = (int64_t)y[9];
            last_v = y[3];
            last_w = y[4];
            sensors++;
        } else {
            rejected++;
            continue;
        }
        if (sync_step >= 0 && sens_step == sync_step && answered != sync_step) {
            uint8_t buf[64];
            int n = wmr_frame_command(buf, u_r, u_l, (double)sync_step);
            if (n == CMD_LEN && send_fd(s, CMD_ID, buf, n) == 0) commands++;
            answered = sync_step;
        }
    }
    close(s);
    char v[32] = "null", w[32] = "null";
    if (!isnan(last_v)) snprintf(v, sizeof v, "%.9g", last_v);
    if (!isnan(last_w)) snprintf(w, sizeof w, "%.9g", last_w);
    printf("{\"robot_index\": %d, \"syncs\": %ld, \"sensors\": %ld, \"commands\": %ld, \"rejected\": %ld, "
           "\"heartbeats\": %ld, \"last_step\": %lld, \"v\": %s, \"omega\": %s}\n",
           INDEX(WMR_ROBOT), syncs, sensors, commands, rejected, heartbeats, (long long)sync_step, v, w);
    fflush(stdout);
    return 0;
}
