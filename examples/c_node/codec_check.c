/*
 * codec_check -- the C node's encoders on values read from stdin, for tests/test_c_node_codec.py.
 *
 *   codec_check < lines       (build.py --program codec_check)
 *
 * One frame per line; prints its data bytes in hex, or "range" where a value is outside its
 * signal's DBC range (the builder returned -1):
 *
 *   cmd U_R U_L STEP                 wmr_frame_command (the node's CMD)
 *   hb STATE REJECTS STEP            wmr_frame_heartbeat
 *   hello VERSION N_ROBOTS DT HASH   wmr_frame_hello (HASH: hex, set raw)
 *   sens X Y THETA V OMEGA OMEGA_R OMEGA_L I_R I_L STEP
 *   sync STEP                        the other two messages, with the same generated encoders
 *
 * and the node's readers (the frames it decodes) on frame data given in hex; they print the
 * decoded values (%.17g, which names the double exactly), or "range" where the reader refuses
 * the frame (a length other than the DBC's, a raw value outside its range):
 *
 *   dsync HEX                        wmr_read_sync: step
 *   dsens HEX                        wmr_read_sensor: X Y THETA V OMEGA OMEGA_R OMEGA_L I_R I_L STEP
 *
 * Numbers are read with strtod, which gives the double Python's repr() names.
 */
#include <ctype.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "wmr.h"
#include "wmr_frames.h"

static int frame_sensor(uint8_t *buf, const double *v) {
    struct MSG(wmr_sens_, _t) m;
    MSG(wmr_sens_, _init)(&m);
    WMR_SET(MSG(wmr_sens_, _), m, x, v[0]);
    WMR_SET(MSG(wmr_sens_, _), m, y, v[1]);
    WMR_SET(MSG(wmr_sens_, _), m, theta, v[2]);
    WMR_SET(MSG(wmr_sens_, _), m, v, v[3]);
    WMR_SET(MSG(wmr_sens_, _), m, omega, v[4]);
    WMR_SET(MSG(wmr_sens_, _), m, omega_r, v[5]);
    WMR_SET(MSG(wmr_sens_, _), m, omega_l, v[6]);
    WMR_SET(MSG(wmr_sens_, _), m, i_r, v[7]);
    WMR_SET(MSG(wmr_sens_, _), m, i_l, v[8]);
    WMR_SET(MSG(wmr_sens_, _), m, step, v[9]);
    return MSG(wmr_sens_, _pack)(buf, &m, 64);
}

static int frame_sync(uint8_t *buf, double step) {
    struct wmr_sync_t m;
    wmr_sync_init(&m);
    WMR_SET(wmr_sync_, m, step, step);
    return wmr_sync_pack(buf, &m, 64);
}

/* frame data from hex digits (up to 64 bytes): its length, or -1 */
static int from_hex(const char *p, uint8_t *buf) {
    int n = 0;
    while (*p == ' ') p++;
    for (; p[0] && p[0] != '\n'; p += 2) {
        unsigned int b;
        if (n == 64 || !isxdigit((unsigned char)p[0]) || !isxdigit((unsigned char)p[1]) ||
            sscanf(p, "%2x", &b) != 1)
            return -1;
        buf[n++] = (uint8_t)b;
    }
    return n;
}

static void print_values(const double *v, int n) {
    for (int i = 0; i < n; i++) printf(i ? " %.17g" : "%.17g", v[i]);
    putchar('\n');
}

int main(void) {
    char line[1024];
    while (fgets(line, sizeof line, stdin)) {
        char kind[16];
        double v[10] = {0};
        uint8_t buf[64];
        int n = -2, off = 0;
        if (sscanf(line, "%15s%n", kind, &off) != 1) continue;
        char *p = line + off, *end;
        int k = 0;
        if (strcmp(kind, "dsync") == 0 || strcmp(kind, "dsens") == 0) {  /* the readers */
            const int sync = strcmp(kind, "dsync") == 0, len = from_hex(p, buf);
            if (len < 0) puts("bad line");
            else if (sync ? wmr_read_sync(buf, len, v) : wmr_read_sensor(buf, len, v)) puts("range");
            else print_values(v, sync ? 1 : 10);
            continue;
        }
        if (strcmp(kind, "hello") == 0) {  /* three numbers and a hex hash */
            for (; k < 3; k++, p = end) v[k] = strtod(p, &end);
            n = wmr_frame_hello(buf, v[0], v[1], v[2], strtoull(p, &end, 16));
        } else {
            for (; k < 10; k++, p = end) {
                v[k] = strtod(p, &end);
                if (end == p) break;
            }
            if (strcmp(kind, "cmd") == 0 && k == 3) n = wmr_frame_command(buf, v[0], v[1], v[2]);
            else if (strcmp(kind, "hb") == 0 && k == 3) n = wmr_frame_heartbeat(buf, v[0], v[1], v[2]);
            else if (strcmp(kind, "sens") == 0 && k == 10) n = frame_sensor(buf, v);
            else if (strcmp(kind, "sync") == 0 && k == 1) n = frame_sync(buf, v[0]);
        }
        if (n == -1) {
            puts("range");
        } else if (n < 0) {
            puts("bad line");
        } else {
            for (int i = 0; i < n; i++) printf("%02x", buf[i]);
            putchar('\n');
        }
    }
    return 0;
}
