"""Re-entry after a gap, compiled: the reference delay that puts a stopped robot deepest inside
its barriers (the node's ``reentry = "retime"``).

`error_ratio_max(P, traj, ref, x0, xi0, t0)` is `controller.kinematics.initial_error_ratios`'
maximum: the chained reference at t0 (`controller.fast._curve_ref`, bit-identical to
`Trajectory.chained`), the kinematic laws with varrho = 0, |z|/l_e of z1, z2, z3, inf when z1 or
z2 is already beyond its barrier; the operations in the order of `kinematic_laws`, compiled
without fastmath so that the result is the Python function's, bit for bit.

`retime_search(...)` is the node's search: delays in strides of 0.01 s over the gap (at most
its last 10 s) plus 2 s; the best delay is taken if it is below 0.9 and at least 0.05 better
than the current one.
"""
from __future__ import annotations

import math

from numba import njit

from wmr_cosim.controller.fast import P_K1, P_K2, P_K3, P_L1, P_L2, P_L31, P_L32, _curve_ref

__all__ = ["error_ratio_max", "retime_search"]


@njit(cache=True, nogil=True, _nrt=False)
def error_ratio_max(P, traj, ref, x1, x2, x3, xi1, xi2, t0):
    """max(initial_error_ratios(...)) at t0 (inf if a ratio is not finite)."""
    _curve_ref(traj, t0, ref)
    l1 = P[P_L1]
    l2 = P[P_L2]
    z1 = ref[2] - x3
    if abs(z1) >= l1:
        return math.inf
    k1 = P[P_K1]
    k2 = P[P_K2]
    k3 = P[P_K3]
    x1d = ref[0]
    x2d = ref[1]
    w = ref[3]
    xi2d = ref[4]
    dw = ref[5]
    e = x1d - x1
    x1e = e - 2.0 * math.pi * math.floor((e + math.pi) / (2.0 * math.pi))
    B = l1 * l1 - z1 * z1
    Pq = l1 * l1 - 3.0 * z1 * z1
    dz1 = x2d * w - x2 * xi1
    alpha = x2d + B * k1 * z1 * w
    dalpha = xi2d + k1 * Pq * dz1 * w + k1 * B * z1 * dw
    z2 = alpha - x2
    if abs(z2) >= l2:
        return math.inf
    A = l2 * l2 - z2 * z2
    xv1 = w + k3 * x1e
    xv2 = dalpha + A * k2 * z2 * w * w + (A / B) * z1 * w
    r1 = abs(z1) / l1
    r2 = abs(z2) / l2
    r3 = abs(xv1 - xi1) / P[P_L31]
    r4 = abs(xv2 - xi2) / P[P_L32]
    if not (math.isfinite(r1) and math.isfinite(r2) and math.isfinite(r3) and math.isfinite(r4)):
        return math.inf
    m = r1
    if r2 > m:
        m = r2
    if r3 > m:
        m = r3
    if r4 > m:
        m = r4
    return m


@njit(cache=True, nogil=True, _nrt=False)
def retime_search(P, traj, ref, x1, x2, x3, xi1, xi2, k, now, dt, stride, horizon, out):
    """The node's re-entry search at step k from the current delay `now` (steps): out[0] = the
    best delay, out[1] = its ratio, out[2] = the current delay's ratio. Returns 1 if the best
    delay is taken (below 0.9 and 0.05 better than now), else 0."""
    w_now = error_ratio_max(P, traj, ref, x1, x2, x3, xi1, xi2, (k - now) * dt)
    best = w_now
    best_d = now
    stop = now + horizon
    if k < stop:
        stop = k
    d = now + stride
    while d <= stop:
        w = error_ratio_max(P, traj, ref, x1, x2, x3, xi1, xi2, (k - d) * dt)
        if w < best:
            best = w
            best_d = d
        d += stride
    out[0] = best_d
    out[1] = best
    out[2] = w_now
    if best_d != now and best < 0.9 and best < w_now - 0.05:
        return 1
    return 0
