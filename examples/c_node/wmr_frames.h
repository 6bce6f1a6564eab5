/*
 * wmr_frames.h -- the frames the C node sends and reads, with the codecs generated from bus/wmr.dbc
 * (build.py: `cantools generate_c_source` with --use-round, its round() made rint()).
 *
 * Every physical value is range-checked first (the generated _is_in_phys_range: the DBC's
 * [min|max], NaN refused) and then encoded as the Python codecs do it: raw = round-half-to-even
 * of (value - offset) / scale. The generated encoders without --use-round truncate (y = -2.5 m:
 * raw -249999 instead of -250000), and C's round() rounds halves away from zero where Python's
 * round() rounds them to even; rint() in the default rounding mode (the node never changes it)
 * is Python's rule. Each builder returns the data length, or -1 if a value is outside its
 * signal's range (where the Python encoders raise EncodeRangeError), and is also compiled into
 * codec_check.c, which tests/test_c_node_codec.py holds to the Python codecs byte for byte.
 *
 * The frames it reads (SYNC, its SENS) are taken as the Python decoder (bus.catalog.Catalog.decode)
 * takes them: the DBC's length exactly, every raw value inside its signal's DBC range (the generated
 * _is_in_range: the raw value -2^(n-1) of a signed signal marks an invalid frame), physical value
 * = raw * scale + offset in double (the generated _decode, the same product as cantools'). Each
 * reader returns 0, or -1 for a frame the Python decoder rejects (the node counts it as rejected).
 *
 * Robot WMR_ROBOT (two digits, 0-based DBC index) is chosen at compile time: -DWMR_ROBOT=02, or
 * wmr_robot.h, which build.py writes beside the generated wmr.h.
 */
#ifndef WMR_FRAMES_H
#define WMR_FRAMES_H

#include <stdint.h>

#include "wmr.h"

#ifndef WMR_ROBOT
#include "wmr_robot.h" /* build.py writes it beside wmr.h: #define WMR_ROBOT NN (or compile with -DWMR_ROBOT=NN) */
#endif

#define PASTE3_(a, b, c) a##b##c
#define PASTE3(a, b, c) PASTE3_(a, b, c)
#define MSG(prefix, suffix) PASTE3(prefix, WMR_ROBOT, suffix)

#define CMD_ID MSG(WMR_CMD_, _FRAME_ID)
#define CMD_LEN MSG(WMR_CMD_, _LENGTH)
#define SENS_ID MSG(WMR_SENS_, _FRAME_ID)
#define SENS_LEN MSG(WMR_SENS_, _LENGTH)
#define HB_ID MSG(WMR_HB_, _FRAME_ID)
#define HB_LEN MSG(WMR_HB_, _LENGTH)
#define HB_READY MSG(WMR_HB_, _STATE_READY_CHOICE)
#define HELLO_ID MSG(WMR_HELLO_, _FRAME_ID)
#define HELLO_LEN MSG(WMR_HELLO_, _LENGTH)

/* check, then encode, one signal of a message struct: a value outside the DBC range -> -1 */
#define WMR_SET(msg, var, sig, value)                                                    \
    do {                                                                                 \
        if (!PASTE3(msg, sig, _is_in_phys_range)(value)) return -1;                     \
        (var).sig = PASTE3(msg, sig, _encode)(value);                                    \
    } while (0)

/* CMD(step): the command of step `step` with the voltages u_r, u_l [V] */
static inline int wmr_frame_command(uint8_t *buf, double u_r, double u_l, double step) {
    struct MSG(wmr_cmd_, _t) c;
    MSG(wmr_cmd_, _init)(&c);
    WMR_SET(MSG(wmr_cmd_, _), c, u_r, u_r);
    WMR_SET(MSG(wmr_cmd_, _), c, u_l, u_l);
    WMR_SET(MSG(wmr_cmd_, _), c, step, step);
    return MSG(wmr_cmd_, _pack)(buf, &c, 64);
}

/* HB: node state (HB_READY, ...), rejected frames (saturated at 65535 as the Python nodes do), step */
static inline int wmr_frame_heartbeat(uint8_t *buf, double state, double rejects, double step) {
    struct MSG(wmr_hb_, _t) h;
    MSG(wmr_hb_, _init)(&h);
    if (rejects > 65535.0) rejects = 65535.0;
    WMR_SET(MSG(wmr_hb_, _), h, state, state);
    WMR_SET(MSG(wmr_hb_, _), h, rejects, rejects);
    WMR_SET(MSG(wmr_hb_, _), h, step, step);
    return MSG(wmr_hb_, _pack)(buf, &h, 64);
}

/* HELLO: handshake version, robot count, dt [s] and the 64-bit scenario hash (set raw: factor 1,
 * offset 0, and a double would round it) */
static inline int wmr_frame_hello(uint8_t *buf, double version, double n_robots, double dt_s, uint64_t hash) {
    struct MSG(wmr_hello_, _t) h;
    MSG(wmr_hello_, _init)(&h);
    WMR_SET(MSG(wmr_hello_, _), h, version, version);
    WMR_SET(MSG(wmr_hello_, _), h, n_robots, n_robots);
    WMR_SET(MSG(wmr_hello_, _), h, dt, dt_s);
    h.hash = hash;
    return MSG(wmr_hello_, _pack)(buf, &h, 64);
}

/* check, then decode, one raw signal of an unpacked message: a raw value outside the DBC range -> -1 */
#define WMR_GET(msg, var, sig, out)                                                      \
    do {                                                                                 \
        if (!PASTE3(msg, sig, _is_in_range)((var).sig)) return -1;                      \
        (out) = PASTE3(msg, sig, _decode)((var).sig);                                    \
    } while (0)

/* SYNC: the step counter of a SYNC frame's data (len bytes) */
static inline int wmr_read_sync(const uint8_t *data, int len, double *step) {
    struct wmr_sync_t m;
    if (len != WMR_SYNC_LENGTH || wmr_sync_unpack(&m, data, (size_t)len) != 0) return -1;
    WMR_GET(wmr_sync_, m, step, *step);
    return 0;
}

/* SENS: x, y, theta, v, omega, omega_R, omega_L, i_R, i_L, step (bus.catalog.SENSOR_FIELDS, then step) */
static inline int wmr_read_sensor(const uint8_t *data, int len, double out[10]) {
    struct MSG(wmr_sens_, _t) m;
    if (len != SENS_LEN || MSG(wmr_sens_, _unpack)(&m, data, (size_t)len) != 0) return -1;
    WMR_GET(MSG(wmr_sens_, _), m, x, out[0]);
    WMR_GET(MSG(wmr_sens_, _), m, y, out[1]);
    WMR_GET(MSG(wmr_sens_, _), m, theta, out[2]);
    WMR_GET(MSG(wmr_sens_, _), m, v, out[3]);
    WMR_GET(MSG(wmr_sens_, _), m, omega, out[4]);
    WMR_GET(MSG(wmr_sens_, _), m, omega_r, out[5]);
    WMR_GET(MSG(wmr_sens_, _), m, omega_l, out[6]);
    WMR_GET(MSG(wmr_sens_, _), m, i_r, out[7]);
    WMR_GET(MSG(wmr_sens_, _), m, i_l, out[8]);
    WMR_GET(MSG(wmr_sens_, _), m, step, out[9]);
    return 0;
}

#endif
