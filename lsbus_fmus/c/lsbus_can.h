/*
 * FMI-LS-BUS CAN operations in C: readers and writers, written from the operation tables of the
 * FMI-LS-BUS 1.0.0 standard (little-endian, packed, length = the whole operation). The same
 * byte layouts and the same problem rules as the project's Python codec (bus/lsbus.py), which
 * tests/test_lsbus_fmu.py holds this header to.
 *
 *   op    name              length   after the 8-byte header (u32 opCode, u32 length)
 *   0x01  Format Error      10 + n   u16 DL, data
 *   0x10  CAN Transmit      16 + DL  u32 id, u8 ide, u8 rtr, u16 DL, data
 *   0x11  CAN FD Transmit   17 + DL  u32 id, u8 ide, u8 brs, u8 esi, u16 DL, data
 *   0x12  CAN XL Transmit   22 + DL  u32 id, u8 ide, u8 sec, u8 sdt, u8 vcid, u32 af, u16 DL, data
 *   0x20  Confirm           12       u32 id
 *   0x30  Arbitration Lost  12       u32 id
 *   0x31  Bus Error         15       u32 id, u8 errorCode, u8 errorFlag, u8 isSender
 *   0x40  Configuration     9 + k    u8 kind (1..3: u32 baud rate; 4: u8 arbitration-lost behaviour)
 *   0x41  Status            9        u8 status
 *   0x42  Wakeup            8
 *
 * ls_next() reads one operation (or one problem) and never reads outside buf[0:n]. Writers
 * return the new end, or -1 (and write nothing) when the buffer has no room.
 */
#ifndef LSBUS_CAN_H
#define LSBUS_CAN_H

#include <stddef.h>
#include <stdint.h>
#include <string.h>

enum {
    LS_OP_FORMAT_ERROR = 0x01, LS_OP_CAN_TRANSMIT = 0x10, LS_OP_CANFD_TRANSMIT = 0x11, LS_OP_CANXL_TRANSMIT = 0x12,
    LS_OP_CONFIRM = 0x20, LS_OP_ARBITRATION_LOST = 0x30, LS_OP_BUS_ERROR = 0x31, LS_OP_CONFIGURATION = 0x40,
    LS_OP_STATUS = 0x41, LS_OP_WAKEUP = 0x42
};

/* problem reasons: bus/lsbus.py PROBLEMS index + 1 */
enum {
    LS_OK = 0, LS_TRUNCATED, LS_BAD_LENGTH, LS_UNKNOWN_OPCODE, LS_LENGTH_MISMATCH, LS_BAD_BOOLEAN, LS_BAD_ID,
    LS_BAD_DATA_LENGTH, LS_BAD_ERROR_CODE, LS_BAD_ERROR_FLAG, LS_BAD_STATUS, LS_BAD_CONFIG_KIND, LS_BAD_CONFIG_VALUE
};

typedef struct {
    uint32_t code;      /* op code (0 if none could be read) */
    size_t off, len;    /* where the operation (or the offending bytes) sits in the buffer */
    int problem;        /* LS_OK or a reason */
    const uint8_t *p;   /* buf + off */
} LsOp;

static inline uint32_t ls_u16(const uint8_t *b) { return (uint32_t)b[0] | ((uint32_t)b[1] << 8); }
static inline uint32_t ls_u32(const uint8_t *b) {
    return (uint32_t)b[0] | ((uint32_t)b[1] << 8) | ((uint32_t)b[2] << 16) | ((uint32_t)b[3] << 24);
}
static inline void ls_w16(uint8_t *b, uint32_t v) { b[0] = (uint8_t)v; b[1] = (uint8_t)(v >> 8); }
static inline void ls_w32(uint8_t *b, uint32_t v) {
    b[0] = (uint8_t)v; b[1] = (uint8_t)(v >> 8); b[2] = (uint8_t)(v >> 16); b[3] = (uint8_t)(v >> 24);
}

static inline int ls_fd_length_ok(uint32_t dl) {
    return dl <= 8 || dl == 12 || dl == 16 || dl == 20 || dl == 24 || dl == 32 || dl == 48 || dl == 64;
}
static inline int ls_id_ok(uint32_t id, uint8_t ide) { return id <= (ide ? 0x1FFFFFFFu : 0x7FFu); }

/* 0 or the reason why one framed operation (p[0:n], header included) is wrong */
static inline int ls_check(const uint8_t *p, uint32_t code, size_t n) {
    switch (code) {
    case LS_OP_CAN_TRANSMIT:
        if (n < 16 || n != 16 + ls_u16(p + 14)) return LS_LENGTH_MISMATCH;
        if (p[12] > 1 || p[13] > 1) return LS_BAD_BOOLEAN;
        if (!ls_id_ok(ls_u32(p + 8), p[12])) return LS_BAD_ID;
        return ls_u16(p + 14) > 8 ? LS_BAD_DATA_LENGTH : LS_OK;
    case LS_OP_CANFD_TRANSMIT:
        if (n < 17 || n != 17 + ls_u16(p + 15)) return LS_LENGTH_MISMATCH;
        if (p[12] > 1 || p[13] > 1 || p[14] > 1) return LS_BAD_BOOLEAN;
        if (!ls_id_ok(ls_u32(p + 8), p[12])) return LS_BAD_ID;
        return ls_fd_length_ok(ls_u16(p + 15)) ? LS_OK : LS_BAD_DATA_LENGTH;
    case LS_OP_CANXL_TRANSMIT:
        if (n < 22 || n != 22 + ls_u16(p + 20)) return LS_LENGTH_MISMATCH;
        if (p[12] > 1 || p[13] > 1) return LS_BAD_BOOLEAN;
        if (!ls_id_ok(ls_u32(p + 8), p[12])) return LS_BAD_ID;
        return (ls_u16(p + 20) < 1 || ls_u16(p + 20) > 2048) ? LS_BAD_DATA_LENGTH : LS_OK;
    case LS_OP_CONFIRM:
    case LS_OP_ARBITRATION_LOST:
        if (n != 12) return LS_LENGTH_MISMATCH;
        return ls_u32(p + 8) > 0x1FFFFFFFu ? LS_BAD_ID : LS_OK;
    case LS_OP_BUS_ERROR:
        if (n != 15) return LS_LENGTH_MISMATCH;
        if (ls_u32(p + 8) > 0x1FFFFFFFu) return LS_BAD_ID;
        if (p[12] < 1 || p[12] > 6) return LS_BAD_ERROR_CODE;
        if (p[13] < 1 || p[13] > 2) return LS_BAD_ERROR_FLAG;
        return p[14] > 1 ? LS_BAD_BOOLEAN : LS_OK;
    case LS_OP_CONFIGURATION:
        if (n < 9) return LS_LENGTH_MISMATCH;
        if (p[8] >= 1 && p[8] <= 3) {
            if (n != 13) return LS_LENGTH_MISMATCH;
            return ls_u32(p + 9) == 0 ? LS_BAD_CONFIG_VALUE : LS_OK;
        }
        if (p[8] == 4) {
            if (n != 10) return LS_LENGTH_MISMATCH;
            return (p[9] < 1 || p[9] > 2) ? LS_BAD_CONFIG_VALUE : LS_OK;
        }
        return LS_BAD_CONFIG_KIND;
    case LS_OP_STATUS:
        if (n != 9) return LS_LENGTH_MISMATCH;
        return (p[8] < 1 || p[8] > 3) ? LS_BAD_STATUS : LS_OK;
    case LS_OP_WAKEUP:
        return n == 8 ? LS_OK : LS_LENGTH_MISMATCH;
    case LS_OP_FORMAT_ERROR:
        return (n < 10 || n != 10 + ls_u16(p + 8)) ? LS_LENGTH_MISMATCH : LS_OK;
    default:
        return LS_UNKNOWN_OPCODE;
    }
}

/* Read the operation at *pos into *op and advance *pos; 0 when buf[*pos:n] is empty. */
static inline int ls_next(const uint8_t *buf, size_t n, size_t *pos, LsOp *op) {
    size_t left;
    uint32_t len;
    if (*pos >= n) return 0;
    left = n - *pos;
    op->off = *pos;
    op->p = buf + *pos;
    if (left < 8) {
        op->code = 0; op->len = left; op->problem = LS_TRUNCATED; *pos = n;
        return 1;
    }
    op->code = ls_u32(op->p);
    len = ls_u32(op->p + 4);
    if (len < 8 || len > left) {
        op->len = left; op->problem = LS_BAD_LENGTH; *pos = n;
        return 1;
    }
    op->len = len;
    op->problem = ls_check(op->p, op->code, len);
    *pos += len;
    return 1;
}

static inline long ls_head(uint8_t *out, size_t cap, size_t pos, uint32_t code, size_t len) {
    if (pos > cap || len > cap - pos) return -1;
    ls_w32(out + pos, code);
    ls_w32(out + pos + 4, (uint32_t)len);
    return (long)pos;
}

/* CAN FD Transmit if fd, else CAN Transmit (rtr only there) */
static inline long ls_put_transmit(uint8_t *out, size_t cap, size_t pos, uint32_t id, int ide, int fd, int rtr,
                                   int brs, int esi, const uint8_t *data, size_t dl) {
    size_t d0;
    if (fd) {
        if (ls_head(out, cap, pos, LS_OP_CANFD_TRANSMIT, 17 + dl) < 0) return -1;
        ls_w32(out + pos + 8, id);
        out[pos + 12] = ide ? 1 : 0; out[pos + 13] = brs ? 1 : 0; out[pos + 14] = esi ? 1 : 0;
        ls_w16(out + pos + 15, (uint32_t)dl);
        d0 = pos + 17;
    } else {
        if (ls_head(out, cap, pos, LS_OP_CAN_TRANSMIT, 16 + dl) < 0) return -1;
        ls_w32(out + pos + 8, id);
        out[pos + 12] = ide ? 1 : 0; out[pos + 13] = rtr ? 1 : 0;
        ls_w16(out + pos + 14, (uint32_t)dl);
        d0 = pos + 16;
    }
    if (dl) memcpy(out + d0, data, dl);
    return (long)(d0 + dl);
}

static inline long ls_put_id_op(uint8_t *out, size_t cap, size_t pos, uint32_t code, uint32_t id) {
    if (ls_head(out, cap, pos, code, 12) < 0) return -1;
    ls_w32(out + pos + 8, id);
    return (long)(pos + 12);
}
#define ls_put_confirm(out, cap, pos, id) ls_put_id_op(out, cap, pos, LS_OP_CONFIRM, id)
#define ls_put_arbitration_lost(out, cap, pos, id) ls_put_id_op(out, cap, pos, LS_OP_ARBITRATION_LOST, id)

static inline long ls_put_bus_error(uint8_t *out, size_t cap, size_t pos, uint32_t id, int code, int flag, int sender) {
    if (ls_head(out, cap, pos, LS_OP_BUS_ERROR, 15) < 0) return -1;
    ls_w32(out + pos + 8, id);
    out[pos + 12] = (uint8_t)code; out[pos + 13] = (uint8_t)flag; out[pos + 14] = sender ? 1 : 0;
    return (long)(pos + 15);
}

static inline long ls_put_configuration(uint8_t *out, size_t cap, size_t pos, int kind, uint32_t value) {
    if (kind == 4) {
        if (ls_head(out, cap, pos, LS_OP_CONFIGURATION, 10) < 0) return -1;
        out[pos + 8] = 4; out[pos + 9] = (uint8_t)value;
        return (long)(pos + 10);
    }
    if (ls_head(out, cap, pos, LS_OP_CONFIGURATION, 13) < 0) return -1;
    out[pos + 8] = (uint8_t)kind;
    ls_w32(out + pos + 9, value);
    return (long)(pos + 13);
}

static inline long ls_put_status(uint8_t *out, size_t cap, size_t pos, int status) {
    if (ls_head(out, cap, pos, LS_OP_STATUS, 9) < 0) return -1;
    out[pos + 8] = (uint8_t)status;
    return (long)(pos + 9);
}

static inline long ls_put_wakeup(uint8_t *out, size_t cap, size_t pos) {
    return ls_head(out, cap, pos, LS_OP_WAKEUP, 8) < 0 ? -1 : (long)(pos + 8);
}

static inline long ls_put_format_error(uint8_t *out, size_t cap, size_t pos, const uint8_t *data, size_t n) {
    if (n > 0xFFFF || ls_head(out, cap, pos, LS_OP_FORMAT_ERROR, 10 + n) < 0) return -1;
    ls_w16(out + pos + 8, (uint32_t)n);
    if (n) memcpy(out + pos + 10, data, n);
    return (long)(pos + 10 + n);
}

static inline long ls_put_xl(uint8_t *out, size_t cap, size_t pos, uint32_t id, int ide, int sec, int sdt, int vcid,
                             uint32_t af, const uint8_t *data, size_t dl) {
    if (ls_head(out, cap, pos, LS_OP_CANXL_TRANSMIT, 22 + dl) < 0) return -1;
    ls_w32(out + pos + 8, id);
    out[pos + 12] = ide ? 1 : 0; out[pos + 13] = sec ? 1 : 0; out[pos + 14] = (uint8_t)sdt; out[pos + 15] = (uint8_t)vcid;
    ls_w32(out + pos + 16, af);
    ls_w16(out + pos + 20, (uint32_t)dl);
    if (dl) memcpy(out + pos + 22, data, dl);
    return (long)(pos + 22 + dl);
}

#endif /* LSBUS_CAN_H */
