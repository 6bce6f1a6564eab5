/*
 * wmr_frames.h -- the frames the C node sends, built with the codecs generated from bus/wmr.dbc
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
 * Robot WMR_ROBOT (two digits, 0-based DBC index) is chosen at compile time: -DWMR_ROBOT=02.
 */
#ifndef WMR_FRAMES_H
#define WMR_FRAMES_H

#include <stdint.h>

#include "wmr.h"

#ifndef WMR_ROBOT
#error "compile with -DWMR_ROBOT=NN (the robot's two-digit DBC index)"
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

#endif
