"""Encoders and decoders generated from the shipped DBCs' layout tables: do not edit.

Written by `python -m wmr_cosim.bus.compiled.codegen` (bus/compiled/codegen.py) from
bus/wmr.dbc and bus/wmr_secoc.dbc. `bus.compiled.codec` calls block g for the messages whose
layout key is KEYS[g]; every other message runs the table code.
"""
# fmt: off
# ruff: noqa
import math

import numpy as np
from numba import njit

from .half import f32_bits, f32_from_bits, f64_bits, f64_from_bits

_JIT = dict(cache=True, nogil=True, _nrt=False)
_INF = math.inf
_I64_MIN = -9223372036854775808

KEYS = (
    (1, 0, ((0, 32, 0, 0, 0, 0, 4294967295, 1, 0, 0),), (('0x1.0000000000000p+0', '0x0.0p+0', '0x0.0p+0', '0x1.fffffffe00000p+31'),)),
    (3, 0, ((0, 16, 1, 0, 1, -32767, 32767, 1, 0, 0), (16, 16, 1, 0, 1, -32767, 32767, 1, 0, 1), (32, 32, 0, 0, 0, 0, 4294967295, 1, 0, 2)), (('0x1.0624dd2f1a9fcp-9', '0x0.0p+0', '-0x1.0622d0e560419p+6', '0x1.0622d0e560419p+6'), ('0x1.0624dd2f1a9fcp-9', '0x0.0p+0', '-0x1.0622d0e560419p+6', '0x1.0622d0e560419p+6'), ('0x1.0000000000000p+0', '0x0.0p+0', '0x0.0p+0', '0x1.fffffffe00000p+31'))),
    (10, 0, ((0, 32, 1, 0, 1, -2147483647, 2147483647, 1, 0, 0), (32, 32, 1, 0, 1, -2147483647, 2147483647, 1, 0, 1), (64, 32, 1, 0, 1, -2147483647, 2147483647, 1, 0, 2), (96, 32, 1, 0, 1, -2147483647, 2147483647, 1, 0, 3), (128, 32, 1, 0, 1, -2147483647, 2147483647, 1, 0, 4), (160, 16, 1, 0, 1, -32767, 32767, 1, 0, 5), (176, 16, 1, 0, 1, -32767, 32767, 1, 0, 6), (192, 16, 1, 0, 1, -32767, 32767, 1, 0, 7), (208, 16, 1, 0, 1, -32767, 32767, 1, 0, 8), (224, 32, 0, 0, 0, 0, 4294967295, 1, 0, 9)), (('0x1.4f8b588e368f1p-17', '0x0.0p+0', '-0x1.4f8b588b97785p+14', '0x1.4f8b588b97785p+14'), ('0x1.4f8b588e368f1p-17', '0x0.0p+0', '-0x1.4f8b588b97785p+14', '0x1.4f8b588b97785p+14'), ('0x1.0c6f7a0b5ed8dp-20', '0x0.0p+0', '-0x1.0c6f7a0945f9ep+11', '0x1.0c6f7a0945f9ep+11'), ('0x1.0c6f7a0b5ed8dp-20', '0x0.0p+0', '-0x1.0c6f7a0945f9ep+11', '0x1.0c6f7a0945f9ep+11'), ('0x1.0c6f7a0b5ed8dp-20', '0x0.0p+0', '-0x1.0c6f7a0945f9ep+11', '0x1.0c6f7a0945f9ep+11'), ('0x1.47ae147ae147bp-8', '0x0.0p+0', '-0x1.47ab851eb851fp+7', '0x1.47ab851eb851fp+7'), ('0x1.47ae147ae147bp-8', '0x0.0p+0', '-0x1.47ab851eb851fp+7', '0x1.47ab851eb851fp+7'), ('0x1.0624dd2f1a9fcp-9', '0x0.0p+0', '-0x1.0622d0e560419p+6', '0x1.0622d0e560419p+6'), ('0x1.0624dd2f1a9fcp-9', '0x0.0p+0', '-0x1.0622d0e560419p+6', '0x1.0622d0e560419p+6'), ('0x1.0000000000000p+0', '0x0.0p+0', '0x0.0p+0', '0x1.fffffffe00000p+31'))),
    (3, 0, ((0, 8, 0, 0, 0, 0, 3, 1, 0, 0), (16, 16, 0, 0, 0, 0, 65535, 1, 0, 1), (32, 32, 0, 0, 0, 0, 4294967295, 1, 0, 2)), (('0x1.0000000000000p+0', '0x0.0p+0', '0x0.0p+0', '0x1.8000000000000p+1'), ('0x1.0000000000000p+0', '0x0.0p+0', '0x0.0p+0', '0x1.fffe000000000p+15'), ('0x1.0000000000000p+0', '0x0.0p+0', '0x0.0p+0', '0x1.fffffffe00000p+31'))),
    (4, 0, ((0, 8, 0, 0, 0, 0, 255, 1, 0, 0), (8, 8, 0, 0, 0, 0, 255, 1, 0, 1), (32, 32, 0, 0, 1, 0, 4294967295, 1, 0, 2), (64, 64, 0, 0, 0, 0, -1, 1, 0, 3)), (('0x1.0000000000000p+0', '0x0.0p+0', '0x0.0p+0', '0x1.fe00000000000p+7'), ('0x1.0000000000000p+0', '0x0.0p+0', '0x0.0p+0', '0x1.fe00000000000p+7'), ('0x1.0c6f7a0b5ed8dp-20', '0x0.0p+0', '0x0.0p+0', '0x1.0c6f7a0a52696p+12'), ('0x1.0000000000000p+0', '0x0.0p+0', '0x0.0p+0', '0x1.0000000000000p+64'))),
    (4, 0, ((0, 16, 1, 0, 1, -32767, 32767, 1, 0, 0), (16, 16, 1, 0, 1, -32767, 32767, 1, 0, 1), (64, 64, 0, 0, 0, 0, -1, 1, 0, 3), (32, 32, 0, 0, 0, 0, 4294967295, 1, 0, 2)), (('0x1.0624dd2f1a9fcp-9', '0x0.0p+0', '-0x1.0622d0e560419p+6', '0x1.0622d0e560419p+6'), ('0x1.0624dd2f1a9fcp-9', '0x0.0p+0', '-0x1.0622d0e560419p+6', '0x1.0622d0e560419p+6'), ('0x1.0000000000000p+0', '0x0.0p+0', '0x0.0p+0', '0x1.0000000000000p+64'), ('0x1.0000000000000p+0', '0x0.0p+0', '0x0.0p+0', '0x1.fffffffe00000p+31'))),
)


@njit(**_JIT)
def _dec0(data, raw_out, val_out):
    """Layout 0: 1 signals."""
    r0 = np.int64(data[0]) | (np.int64(data[1]) << 8) | (np.int64(data[2]) << 16) | (np.int64(data[3]) << 24)  # signal 0: bits 0..31
    if not (0 <= r0 <= 4294967295):
        return 7
    x0 = np.float64(r0)
    raw_out[0] = r0
    val_out[0] = x0
    return 0


@njit(**_JIT)
def _enc0(vals, raws, length, out):
    """Layout 0: out[:length]."""
    v0 = vals[0] if 0 < len(vals) else 0.0
    r0 = raws[0] if 0 < len(raws) else 0
    if not (0 <= r0 <= 4294967295):
        return 1
    for j in range(4):  # out[:length] = 0: the signals' bytes (a constant loop),
        out[j] = 0
    for j in range(4, length):  # then the rest (a secured message's MAC)
        out[j] = 0
    raw0 = r0
    out[0] = out[0] | np.uint8((raw0 & 255))  # signal 0
    out[1] = out[1] | np.uint8(((raw0 >> 8) & 255))  # signal 0
    out[2] = out[2] | np.uint8(((raw0 >> 16) & 255))  # signal 0
    out[3] = out[3] | np.uint8(((raw0 >> 24) & 255))  # signal 0
    return 0


@njit(**_JIT)
def _dec1(data, raw_out, val_out):
    """Layout 1: 3 signals."""
    r0 = np.int64(data[0]) | (np.int64(data[1]) << 8)  # signal 0: bits 0..15
    r0 -= (r0 >> 15) << 16
    if not (-32767 <= r0 <= 32767):
        return 7
    x0 = np.float64(r0) * 0.002 + 0.0
    raw_out[0] = r0
    val_out[0] = x0
    r1 = np.int64(data[2]) | (np.int64(data[3]) << 8)  # signal 1: bits 16..31
    r1 -= (r1 >> 15) << 16
    if not (-32767 <= r1 <= 32767):
        return 7
    x1 = np.float64(r1) * 0.002 + 0.0
    raw_out[1] = r1
    val_out[1] = x1
    r2 = np.int64(data[4]) | (np.int64(data[5]) << 8) | (np.int64(data[6]) << 16) | (np.int64(data[7]) << 24)  # signal 2: bits 32..63
    if not (0 <= r2 <= 4294967295):
        return 7
    x2 = np.float64(r2)
    raw_out[2] = r2
    val_out[2] = x2
    return 0


@njit(**_JIT)
def _enc1(vals, raws, length, out):
    """Layout 1: out[:length]."""
    v0 = vals[0] if 0 < len(vals) else 0.0
    r0 = raws[0] if 0 < len(raws) else 0
    v1 = vals[1] if 1 < len(vals) else 0.0
    r1 = raws[1] if 1 < len(raws) else 0
    v2 = vals[2] if 2 < len(vals) else 0.0
    r2 = raws[2] if 2 < len(raws) else 0
    if not (-65.534 <= v0 <= 65.534):
        return 1
    if not (-65.534 <= v1 <= 65.534):
        return 2
    if not (0 <= r2 <= 4294967295):
        return 3
    for j in range(8):  # out[:length] = 0: the signals' bytes (a constant loop),
        out[j] = 0
    for j in range(8, length):  # then the rest (a secured message's MAC)
        out[j] = 0
    x0 = np.rint((v0 - 0.0) / 0.002)  # half to even
    if -9.223372036854775808e18 <= x0 < 9.223372036854775808e18:
        raw0 = np.int64(x0)
        if not (-32768 <= raw0 < 32768):
            return 1
    else:
        return 1
    out[0] = out[0] | np.uint8((raw0 & 255))  # signal 0
    out[1] = out[1] | np.uint8(((raw0 >> 8) & 255))  # signal 0
    x1 = np.rint((v1 - 0.0) / 0.002)  # half to even
    if -9.223372036854775808e18 <= x1 < 9.223372036854775808e18:
        raw1 = np.int64(x1)
        if not (-32768 <= raw1 < 32768):
            return 2
    else:
        return 2
    out[2] = out[2] | np.uint8((raw1 & 255))  # signal 1
    out[3] = out[3] | np.uint8(((raw1 >> 8) & 255))  # signal 1
    raw2 = r2
    out[4] = out[4] | np.uint8((raw2 & 255))  # signal 2
    out[5] = out[5] | np.uint8(((raw2 >> 8) & 255))  # signal 2
    out[6] = out[6] | np.uint8(((raw2 >> 16) & 255))  # signal 2
    out[7] = out[7] | np.uint8(((raw2 >> 24) & 255))  # signal 2
    return 0


@njit(**_JIT)
def _dec2(data, raw_out, val_out):
    """Layout 2: 10 signals."""
    r0 = np.int64(data[0]) | (np.int64(data[1]) << 8) | (np.int64(data[2]) << 16) | (np.int64(data[3]) << 24)  # signal 0: bits 0..31
    r0 -= (r0 >> 31) << 32
    if not (-2147483647 <= r0 <= 2147483647):
        return 7
    x0 = np.float64(r0) * 1e-05 + 0.0
    raw_out[0] = r0
    val_out[0] = x0
    r1 = np.int64(data[4]) | (np.int64(data[5]) << 8) | (np.int64(data[6]) << 16) | (np.int64(data[7]) << 24)  # signal 1: bits 32..63
    r1 -= (r1 >> 31) << 32
    if not (-2147483647 <= r1 <= 2147483647):
        return 7
    x1 = np.float64(r1) * 1e-05 + 0.0
    raw_out[1] = r1
    val_out[1] = x1
    r2 = np.int64(data[8]) | (np.int64(data[9]) << 8) | (np.int64(data[10]) << 16) | (np.int64(data[11]) << 24)  # signal 2: bits 64..95
    r2 -= (r2 >> 31) << 32
    if not (-2147483647 <= r2 <= 2147483647):
        return 7
    x2 = np.float64(r2) * 1e-06 + 0.0
    raw_out[2] = r2
    val_out[2] = x2
    r3 = np.int64(data[12]) | (np.int64(data[13]) << 8) | (np.int64(data[14]) << 16) | (np.int64(data[15]) << 24)  # signal 3: bits 96..127
    r3 -= (r3 >> 31) << 32
    if not (-2147483647 <= r3 <= 2147483647):
        return 7
    x3 = np.float64(r3) * 1e-06 + 0.0
    raw_out[3] = r3
    val_out[3] = x3
    r4 = np.int64(data[16]) | (np.int64(data[17]) << 8) | (np.int64(data[18]) << 16) | (np.int64(data[19]) << 24)  # signal 4: bits 128..159
    r4 -= (r4 >> 31) << 32
    if not (-2147483647 <= r4 <= 2147483647):
        return 7
    x4 = np.float64(r4) * 1e-06 + 0.0
    raw_out[4] = r4
    val_out[4] = x4
    r5 = np.int64(data[20]) | (np.int64(data[21]) << 8)  # signal 5: bits 160..175
    r5 -= (r5 >> 15) << 16
    if not (-32767 <= r5 <= 32767):
        return 7
    x5 = np.float64(r5) * 0.005 + 0.0
    raw_out[5] = r5
    val_out[5] = x5
    r6 = np.int64(data[22]) | (np.int64(data[23]) << 8)  # signal 6: bits 176..191
    r6 -= (r6 >> 15) << 16
    if not (-32767 <= r6 <= 32767):
        return 7
    x6 = np.float64(r6) * 0.005 + 0.0
    raw_out[6] = r6
    val_out[6] = x6
    r7 = np.int64(data[24]) | (np.int64(data[25]) << 8)  # signal 7: bits 192..207
    r7 -= (r7 >> 15) << 16
    if not (-32767 <= r7 <= 32767):
        return 7
    x7 = np.float64(r7) * 0.002 + 0.0
    raw_out[7] = r7
    val_out[7] = x7
    r8 = np.int64(data[26]) | (np.int64(data[27]) << 8)  # signal 8: bits 208..223
    r8 -= (r8 >> 15) << 16
    if not (-32767 <= r8 <= 32767):
        return 7
    x8 = np.float64(r8) * 0.002 + 0.0
    raw_out[8] = r8
    val_out[8] = x8
    r9 = np.int64(data[28]) | (np.int64(data[29]) << 8) | (np.int64(data[30]) << 16) | (np.int64(data[31]) << 24)  # signal 9: bits 224..255
    if not (0 <= r9 <= 4294967295):
        return 7
    x9 = np.float64(r9)
    raw_out[9] = r9
    val_out[9] = x9
    return 0


@njit(**_JIT)
def _enc2(vals, raws, length, out):
    """Layout 2: out[:length]."""
    v0 = vals[0] if 0 < len(vals) else 0.0
    r0 = raws[0] if 0 < len(raws) else 0
    v1 = vals[1] if 1 < len(vals) else 0.0
    r1 = raws[1] if 1 < len(raws) else 0
    v2 = vals[2] if 2 < len(vals) else 0.0
    r2 = raws[2] if 2 < len(raws) else 0
    v3 = vals[3] if 3 < len(vals) else 0.0
    r3 = raws[3] if 3 < len(raws) else 0
    v4 = vals[4] if 4 < len(vals) else 0.0
    r4 = raws[4] if 4 < len(raws) else 0
    v5 = vals[5] if 5 < len(vals) else 0.0
    r5 = raws[5] if 5 < len(raws) else 0
    v6 = vals[6] if 6 < len(vals) else 0.0
    r6 = raws[6] if 6 < len(raws) else 0
    v7 = vals[7] if 7 < len(vals) else 0.0
    r7 = raws[7] if 7 < len(raws) else 0
    v8 = vals[8] if 8 < len(vals) else 0.0
    r8 = raws[8] if 8 < len(raws) else 0
    v9 = vals[9] if 9 < len(vals) else 0.0
    r9 = raws[9] if 9 < len(raws) else 0
    if not (-21474.83647 <= v0 <= 21474.83647):
        return 1
    if not (-21474.83647 <= v1 <= 21474.83647):
        return 2
    if not (-2147.483647 <= v2 <= 2147.483647):
        return 3
    if not (-2147.483647 <= v3 <= 2147.483647):
        return 4
    if not (-2147.483647 <= v4 <= 2147.483647):
        return 5
    if not (-163.835 <= v5 <= 163.835):
        return 6
    if not (-163.835 <= v6 <= 163.835):
        return 7
    if not (-65.534 <= v7 <= 65.534):
        return 8
    if not (-65.534 <= v8 <= 65.534):
        return 9
    if not (0 <= r9 <= 4294967295):
        return 10
    for j in range(32):  # out[:length] = 0: the signals' bytes (a constant loop),
        out[j] = 0
    for j in range(32, length):  # then the rest (a secured message's MAC)
        out[j] = 0
    x0 = np.rint((v0 - 0.0) / 1e-05)  # half to even
    if -9.223372036854775808e18 <= x0 < 9.223372036854775808e18:
        raw0 = np.int64(x0)
        if not (-2147483648 <= raw0 < 2147483648):
            return 1
    else:
        return 1
    out[0] = out[0] | np.uint8((raw0 & 255))  # signal 0
    out[1] = out[1] | np.uint8(((raw0 >> 8) & 255))  # signal 0
    out[2] = out[2] | np.uint8(((raw0 >> 16) & 255))  # signal 0
    out[3] = out[3] | np.uint8(((raw0 >> 24) & 255))  # signal 0
    x1 = np.rint((v1 - 0.0) / 1e-05)  # half to even
    if -9.223372036854775808e18 <= x1 < 9.223372036854775808e18:
        raw1 = np.int64(x1)
        if not (-2147483648 <= raw1 < 2147483648):
            return 2
    else:
        return 2
    out[4] = out[4] | np.uint8((raw1 & 255))  # signal 1
    out[5] = out[5] | np.uint8(((raw1 >> 8) & 255))  # signal 1
    out[6] = out[6] | np.uint8(((raw1 >> 16) & 255))  # signal 1
    out[7] = out[7] | np.uint8(((raw1 >> 24) & 255))  # signal 1
    x2 = np.rint((v2 - 0.0) / 1e-06)  # half to even
    if -9.223372036854775808e18 <= x2 < 9.223372036854775808e18:
        raw2 = np.int64(x2)
        if not (-2147483648 <= raw2 < 2147483648):
            return 3
    else:
        return 3
    out[8] = out[8] | np.uint8((raw2 & 255))  # signal 2
    out[9] = out[9] | np.uint8(((raw2 >> 8) & 255))  # signal 2
    out[10] = out[10] | np.uint8(((raw2 >> 16) & 255))  # signal 2
    out[11] = out[11] | np.uint8(((raw2 >> 24) & 255))  # signal 2
    x3 = np.rint((v3 - 0.0) / 1e-06)  # half to even
    if -9.223372036854775808e18 <= x3 < 9.223372036854775808e18:
        raw3 = np.int64(x3)
        if not (-2147483648 <= raw3 < 2147483648):
            return 4
    else:
        return 4
    out[12] = out[12] | np.uint8((raw3 & 255))  # signal 3
    out[13] = out[13] | np.uint8(((raw3 >> 8) & 255))  # signal 3
    out[14] = out[14] | np.uint8(((raw3 >> 16) & 255))  # signal 3
    out[15] = out[15] | np.uint8(((raw3 >> 24) & 255))  # signal 3
    x4 = np.rint((v4 - 0.0) / 1e-06)  # half to even
    if -9.223372036854775808e18 <= x4 < 9.223372036854775808e18:
        raw4 = np.int64(x4)
        if not (-2147483648 <= raw4 < 2147483648):
            return 5
    else:
        return 5
    out[16] = out[16] | np.uint8((raw4 & 255))  # signal 4
    out[17] = out[17] | np.uint8(((raw4 >> 8) & 255))  # signal 4
    out[18] = out[18] | np.uint8(((raw4 >> 16) & 255))  # signal 4
    out[19] = out[19] | np.uint8(((raw4 >> 24) & 255))  # signal 4
    x5 = np.rint((v5 - 0.0) / 0.005)  # half to even
    if -9.223372036854775808e18 <= x5 < 9.223372036854775808e18:
        raw5 = np.int64(x5)
        if not (-32768 <= raw5 < 32768):
            return 6
    else:
        return 6
    out[20] = out[20] | np.uint8((raw5 & 255))  # signal 5
    out[21] = out[21] | np.uint8(((raw5 >> 8) & 255))  # signal 5
    x6 = np.rint((v6 - 0.0) / 0.005)  # half to even
    if -9.223372036854775808e18 <= x6 < 9.223372036854775808e18:
        raw6 = np.int64(x6)
        if not (-32768 <= raw6 < 32768):
            return 7
    else:
        return 7
    out[22] = out[22] | np.uint8((raw6 & 255))  # signal 6
    out[23] = out[23] | np.uint8(((raw6 >> 8) & 255))  # signal 6
    x7 = np.rint((v7 - 0.0) / 0.002)  # half to even
    if -9.223372036854775808e18 <= x7 < 9.223372036854775808e18:
        raw7 = np.int64(x7)
        if not (-32768 <= raw7 < 32768):
            return 8
    else:
        return 8
    out[24] = out[24] | np.uint8((raw7 & 255))  # signal 7
    out[25] = out[25] | np.uint8(((raw7 >> 8) & 255))  # signal 7
    x8 = np.rint((v8 - 0.0) / 0.002)  # half to even
    if -9.223372036854775808e18 <= x8 < 9.223372036854775808e18:
        raw8 = np.int64(x8)
        if not (-32768 <= raw8 < 32768):
            return 9
    else:
        return 9
    out[26] = out[26] | np.uint8((raw8 & 255))  # signal 8
    out[27] = out[27] | np.uint8(((raw8 >> 8) & 255))  # signal 8
    raw9 = r9
    out[28] = out[28] | np.uint8((raw9 & 255))  # signal 9
    out[29] = out[29] | np.uint8(((raw9 >> 8) & 255))  # signal 9
    out[30] = out[30] | np.uint8(((raw9 >> 16) & 255))  # signal 9
    out[31] = out[31] | np.uint8(((raw9 >> 24) & 255))  # signal 9
    return 0


@njit(**_JIT)
def _dec3(data, raw_out, val_out):
    """Layout 3: 3 signals."""
    r0 = np.int64(data[0])  # signal 0: bits 0..7
    if not (0 <= r0 <= 3):
        return 7
    x0 = np.float64(r0)
    raw_out[0] = r0
    val_out[0] = x0
    r1 = np.int64(data[2]) | (np.int64(data[3]) << 8)  # signal 1: bits 16..31
    if not (0 <= r1 <= 65535):
        return 7
    x1 = np.float64(r1)
    raw_out[1] = r1
    val_out[1] = x1
    r2 = np.int64(data[4]) | (np.int64(data[5]) << 8) | (np.int64(data[6]) << 16) | (np.int64(data[7]) << 24)  # signal 2: bits 32..63
    if not (0 <= r2 <= 4294967295):
        return 7
    x2 = np.float64(r2)
    raw_out[2] = r2
    val_out[2] = x2
    return 0


@njit(**_JIT)
def _enc3(vals, raws, length, out):
    """Layout 3: out[:length]."""
    v0 = vals[0] if 0 < len(vals) else 0.0
    r0 = raws[0] if 0 < len(raws) else 0
    v1 = vals[1] if 1 < len(vals) else 0.0
    r1 = raws[1] if 1 < len(raws) else 0
    v2 = vals[2] if 2 < len(vals) else 0.0
    r2 = raws[2] if 2 < len(raws) else 0
    if not (0 <= r0 <= 3):
        return 1
    if not (0 <= r1 <= 65535):
        return 2
    if not (0 <= r2 <= 4294967295):
        return 3
    for j in range(8):  # out[:length] = 0: the signals' bytes (a constant loop),
        out[j] = 0
    for j in range(8, length):  # then the rest (a secured message's MAC)
        out[j] = 0
    raw0 = r0
    out[0] = out[0] | np.uint8((raw0 & 255))  # signal 0
    raw1 = r1
    out[2] = out[2] | np.uint8((raw1 & 255))  # signal 1
    out[3] = out[3] | np.uint8(((raw1 >> 8) & 255))  # signal 1
    raw2 = r2
    out[4] = out[4] | np.uint8((raw2 & 255))  # signal 2
    out[5] = out[5] | np.uint8(((raw2 >> 8) & 255))  # signal 2
    out[6] = out[6] | np.uint8(((raw2 >> 16) & 255))  # signal 2
    out[7] = out[7] | np.uint8(((raw2 >> 24) & 255))  # signal 2
    return 0


@njit(**_JIT)
def _dec4(data, raw_out, val_out):
    """Layout 4: 4 signals."""
    r0 = np.int64(data[0])  # signal 0: bits 0..7
    if not (0 <= r0 <= 255):
        return 7
    x0 = np.float64(r0)
    raw_out[0] = r0
    val_out[0] = x0
    r1 = np.int64(data[1])  # signal 1: bits 8..15
    if not (0 <= r1 <= 255):
        return 7
    x1 = np.float64(r1)
    raw_out[1] = r1
    val_out[1] = x1
    r2 = np.int64(data[4]) | (np.int64(data[5]) << 8) | (np.int64(data[6]) << 16) | (np.int64(data[7]) << 24)  # signal 2: bits 32..63
    if not (0 <= r2 <= 4294967295):
        return 7
    x2 = np.float64(r2) * 1e-06 + 0.0
    raw_out[2] = r2
    val_out[2] = x2
    r3 = np.int64(data[8]) | (np.int64(data[9]) << 8) | (np.int64(data[10]) << 16) | (np.int64(data[11]) << 24) | (np.int64(data[12]) << 32) | (np.int64(data[13]) << 40) | (np.int64(data[14]) << 48) | (np.int64(data[15]) << 56)  # signal 3: bits 64..127
    if not (-9223372036854775808 <= (r3 ^ _I64_MIN) <= 9223372036854775807):
        return 7
    x3 = (np.float64(r3) if r3 >= 0 else np.float64(np.uint64(r3)))
    raw_out[3] = r3
    val_out[3] = x3
    return 0


@njit(**_JIT)
def _enc4(vals, raws, length, out):
    """Layout 4: out[:length]."""
    v0 = vals[0] if 0 < len(vals) else 0.0
    r0 = raws[0] if 0 < len(raws) else 0
    v1 = vals[1] if 1 < len(vals) else 0.0
    r1 = raws[1] if 1 < len(raws) else 0
    v2 = vals[2] if 2 < len(vals) else 0.0
    r2 = raws[2] if 2 < len(raws) else 0
    v3 = vals[3] if 3 < len(vals) else 0.0
    r3 = raws[3] if 3 < len(raws) else 0
    if not (0 <= r0 <= 255):
        return 1
    if not (0 <= r1 <= 255):
        return 2
    if not (0.0 <= v2 <= 4294.967295):
        return 3
    if not (-9223372036854775808 <= (r3 ^ _I64_MIN) <= 9223372036854775807):
        return 4
    for j in range(16):  # out[:length] = 0: the signals' bytes (a constant loop),
        out[j] = 0
    for j in range(16, length):  # then the rest (a secured message's MAC)
        out[j] = 0
    raw0 = r0
    out[0] = out[0] | np.uint8((raw0 & 255))  # signal 0
    raw1 = r1
    out[1] = out[1] | np.uint8((raw1 & 255))  # signal 1
    x2 = np.rint((v2 - 0.0) / 1e-06)  # half to even
    if -9.223372036854775808e18 <= x2 < 9.223372036854775808e18:
        raw2 = np.int64(x2)
        if not (0 <= raw2 < 4294967296):
            return 3
    else:
        return 3
    out[4] = out[4] | np.uint8((raw2 & 255))  # signal 2
    out[5] = out[5] | np.uint8(((raw2 >> 8) & 255))  # signal 2
    out[6] = out[6] | np.uint8(((raw2 >> 16) & 255))  # signal 2
    out[7] = out[7] | np.uint8(((raw2 >> 24) & 255))  # signal 2
    raw3 = r3
    out[8] = out[8] | np.uint8((raw3 & 255))  # signal 3
    out[9] = out[9] | np.uint8(((raw3 >> 8) & 255))  # signal 3
    out[10] = out[10] | np.uint8(((raw3 >> 16) & 255))  # signal 3
    out[11] = out[11] | np.uint8(((raw3 >> 24) & 255))  # signal 3
    out[12] = out[12] | np.uint8(((raw3 >> 32) & 255))  # signal 3
    out[13] = out[13] | np.uint8(((raw3 >> 40) & 255))  # signal 3
    out[14] = out[14] | np.uint8(((raw3 >> 48) & 255))  # signal 3
    out[15] = out[15] | np.uint8(((raw3 >> 56) & 255))  # signal 3
    return 0


@njit(**_JIT)
def _dec5(data, raw_out, val_out):
    """Layout 5: 4 signals."""
    r0 = np.int64(data[0]) | (np.int64(data[1]) << 8)  # signal 0: bits 0..15
    r0 -= (r0 >> 15) << 16
    if not (-32767 <= r0 <= 32767):
        return 7
    x0 = np.float64(r0) * 0.002 + 0.0
    raw_out[0] = r0
    val_out[0] = x0
    r1 = np.int64(data[2]) | (np.int64(data[3]) << 8)  # signal 1: bits 16..31
    r1 -= (r1 >> 15) << 16
    if not (-32767 <= r1 <= 32767):
        return 7
    x1 = np.float64(r1) * 0.002 + 0.0
    raw_out[1] = r1
    val_out[1] = x1
    r3 = np.int64(data[4]) | (np.int64(data[5]) << 8) | (np.int64(data[6]) << 16) | (np.int64(data[7]) << 24)  # signal 3: bits 32..63
    if not (0 <= r3 <= 4294967295):
        return 7
    x3 = np.float64(r3)
    raw_out[3] = r3
    val_out[3] = x3
    r2 = np.int64(data[8]) | (np.int64(data[9]) << 8) | (np.int64(data[10]) << 16) | (np.int64(data[11]) << 24) | (np.int64(data[12]) << 32) | (np.int64(data[13]) << 40) | (np.int64(data[14]) << 48) | (np.int64(data[15]) << 56)  # signal 2: bits 64..127
    if not (-9223372036854775808 <= (r2 ^ _I64_MIN) <= 9223372036854775807):
        return 7
    x2 = (np.float64(r2) if r2 >= 0 else np.float64(np.uint64(r2)))
    raw_out[2] = r2
    val_out[2] = x2
    return 0


@njit(**_JIT)
def _enc5(vals, raws, length, out):
    """Layout 5: out[:length]."""
    v0 = vals[0] if 0 < len(vals) else 0.0
    r0 = raws[0] if 0 < len(raws) else 0
    v1 = vals[1] if 1 < len(vals) else 0.0
    r1 = raws[1] if 1 < len(raws) else 0
    v3 = vals[3] if 3 < len(vals) else 0.0
    r3 = raws[3] if 3 < len(raws) else 0
    v2 = vals[2] if 2 < len(vals) else 0.0
    r2 = raws[2] if 2 < len(raws) else 0
    if not (-65.534 <= v0 <= 65.534):
        return 1
    if not (-65.534 <= v1 <= 65.534):
        return 2
    if not (0 <= r3 <= 4294967295):
        return 4
    if not (-9223372036854775808 <= (r2 ^ _I64_MIN) <= 9223372036854775807):
        return 3
    for j in range(16):  # out[:length] = 0: the signals' bytes (a constant loop),
        out[j] = 0
    for j in range(16, length):  # then the rest (a secured message's MAC)
        out[j] = 0
    x0 = np.rint((v0 - 0.0) / 0.002)  # half to even
    if -9.223372036854775808e18 <= x0 < 9.223372036854775808e18:
        raw0 = np.int64(x0)
        if not (-32768 <= raw0 < 32768):
            return 1
    else:
        return 1
    out[0] = out[0] | np.uint8((raw0 & 255))  # signal 0
    out[1] = out[1] | np.uint8(((raw0 >> 8) & 255))  # signal 0
    x1 = np.rint((v1 - 0.0) / 0.002)  # half to even
    if -9.223372036854775808e18 <= x1 < 9.223372036854775808e18:
        raw1 = np.int64(x1)
        if not (-32768 <= raw1 < 32768):
            return 2
    else:
        return 2
    out[2] = out[2] | np.uint8((raw1 & 255))  # signal 1
    out[3] = out[3] | np.uint8(((raw1 >> 8) & 255))  # signal 1
    raw3 = r3
    out[4] = out[4] | np.uint8((raw3 & 255))  # signal 3
    out[5] = out[5] | np.uint8(((raw3 >> 8) & 255))  # signal 3
    out[6] = out[6] | np.uint8(((raw3 >> 16) & 255))  # signal 3
    out[7] = out[7] | np.uint8(((raw3 >> 24) & 255))  # signal 3
    raw2 = r2
    out[8] = out[8] | np.uint8((raw2 & 255))  # signal 2
    out[9] = out[9] | np.uint8(((raw2 >> 8) & 255))  # signal 2
    out[10] = out[10] | np.uint8(((raw2 >> 16) & 255))  # signal 2
    out[11] = out[11] | np.uint8(((raw2 >> 24) & 255))  # signal 2
    out[12] = out[12] | np.uint8(((raw2 >> 32) & 255))  # signal 2
    out[13] = out[13] | np.uint8(((raw2 >> 40) & 255))  # signal 2
    out[14] = out[14] | np.uint8(((raw2 >> 48) & 255))  # signal 2
    out[15] = out[15] | np.uint8(((raw2 >> 56) & 255))  # signal 2
    return 0


@njit(**_JIT, inline="always")
def gen_decode(g, data, raw_out, val_out):
    """Block g's decoder: 0 or the reject code (the caller checked flags, ID and length)."""
    if g == 0:
        return _dec0(data, raw_out, val_out)
    elif g == 1:
        return _dec1(data, raw_out, val_out)
    elif g == 2:
        return _dec2(data, raw_out, val_out)
    elif g == 3:
        return _dec3(data, raw_out, val_out)
    elif g == 4:
        return _dec4(data, raw_out, val_out)
    elif g == 5:
        return _dec5(data, raw_out, val_out)
    return -1


@njit(**_JIT, inline="always")
def gen_encode(g, vals, raws, length, out):
    """Block g's encoder into out[:length] (the message's): 0 or 1 + the first bad signal."""
    if g == 0:
        return _enc0(vals, raws, length, out)
    elif g == 1:
        return _enc1(vals, raws, length, out)
    elif g == 2:
        return _enc2(vals, raws, length, out)
    elif g == 3:
        return _enc3(vals, raws, length, out)
    elif g == 4:
        return _enc4(vals, raws, length, out)
    elif g == 5:
        return _enc5(vals, raws, length, out)
    return -1
