"""The adaptive controller step as one numba kernel (same equations as adaptive._step_numpy).

Everything a step needs is in a few preallocated arrays so that one call does the chained
transform, the reference (ellipses are evaluated inside the kernel), the kinematic laws,
the lattice RBF evaluation, the control law, the weight law with the consensus term and
the projected beta law. `cache=True` keeps the compiled code across processes.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .telemetry import BarrierViolation
from .trajectory import REF_SIZE, Circle, Curve, Ellipse, Lemniscate, Limacon

KIND_CANONICAL = {"ellipse": Ellipse._canonical, "circle": Circle._canonical, "lemniscate": Lemniscate._canonical,
                  "limacon": Limacon._canonical}

# parameter vector layout
(P_K1, P_K2, P_K3, P_L1, P_L2, P_L31, P_L32, P_K41, P_K42, P_KV1, P_KV2, P_KS, P_EPS, P_GAMMA, P_RHO,
 P_GB1, P_GB2, P_FREEZE, P_VTAU, P_DT, P_INVB2, P_BLO1, P_BLO2, P_BHI1, P_BHI2) = range(25)
P_SIZE = 25


@njit(cache=True)
def _chained_ref(x, y, xd1, yd1, xd2, yd2, xd3, yd3, xd4, yd4, out):
    D = xd1 * xd1 + yd1 * yd1
    N = yd2 * xd1 - xd2 * yd1
    Nd = yd3 * xd1 - xd3 * yd1
    Ndd = yd4 * xd1 + yd3 * xd2 - xd4 * yd1 - xd3 * yd2
    Dd = 2.0 * (xd1 * xd2 + yd1 * yd2)
    Ddd = 2.0 * (xd2 * xd2 + xd1 * xd3 + yd2 * yd2 + yd1 * yd3)
    w = N / D
    q = Nd * D - N * Dd
    wd = q / (D * D)
    wdd = (Ndd * D - N * Ddd) / (D * D) - 2.0 * Dd * q / (D * D * D)
    v = math.sqrt(D)
    vd = Dd / (2.0 * v)
    th = math.atan2(yd1, xd1)
    c = math.cos(th)
    s = math.sin(th)
    x2 = x * c + y * s
    x3 = x * s - y * c
    out[0] = th
    out[1] = x2
    out[2] = x3
    out[3] = w
    out[4] = v - x3 * w
    out[5] = wd
    out[6] = wdd
    out[7] = vd - x2 * w * w - x3 * wd
    out[8] = x
    out[9] = y
    out[10] = v
    out[11] = w


@njit(cache=True)
def _ellipse_ref(a, b, ph, t, out):
    c = math.cos(t + ph)
    s = math.sin(t + ph)
    _chained_ref(a * c, b * s, -a * s, b * c, -a * c, -b * s, a * s, -b * c, a * c, b * s, out)


# trajectory vector layout (Kernel.traj): the kind code and the curve's shape and placement, so
# that the kernel evaluates every `trajectory.KINDS` curve itself (code 0: a trajectory the
# kernel does not know, evaluated in Python and handed in as `ref`)
T_CODE, T_A, T_B, T_PHASE, T_D, T_CR, T_SR, T_CX, T_CY, T_PLACED = range(10)
T_SIZE = 10
CODES = {"ellipse": 1.0, "circle": 1.0, "lemniscate": 2.0, "limacon": 3.0}


@njit(cache=True)
def _curve_ref(traj, t, out):
    """The chained reference of a placed or unplaced ellipse, lemniscate or limacon at time t: the
    operations of trajectory.Curve.derivatives and the kinds' _canonical, in the same order, so
    the result equals trajectory.chained(t) bit for bit (tests/test_study.py)."""
    code = traj[T_CODE]
    a = traj[T_A]
    b = traj[T_B]
    placed = traj[T_PLACED] != 0.0
    d = traj[T_D]
    if placed:
        s = d * t + traj[T_PHASE]
    else:
        s = t + traj[T_PHASE]
    c = math.cos(s)
    sn = math.sin(s)
    if code == 1.0:  # ellipse (a circle is one): q = (a cos s, b sin s)
        q0x, q0y = a * c, b * sn
        q1x, q1y = -a * sn, b * c
        q2x, q2y = -a * c, -b * sn
        q3x, q3y = a * sn, -b * c
        q4x, q4y = a * c, b * sn
    elif code == 2.0:  # lemniscate of Gerono: q = (a cos s, b sin 2s)
        c2 = math.cos(2.0 * s)
        s2 = math.sin(2.0 * s)
        q0x, q0y = a * c, b * s2
        q1x, q1y = -a * sn, 2.0 * b * c2
        q2x, q2y = -a * c, -4.0 * b * s2
        q3x, q3y = a * sn, -8.0 * b * c2
        q4x, q4y = a * c, 16.0 * b * s2
    else:  # limacon r = b + a cos s
        h = 0.5 * a
        c2 = math.cos(2.0 * s)
        s2 = math.sin(2.0 * s)
        q0x, q0y = b * c + h * (1.0 + c2), b * sn + h * s2
        q1x, q1y = -b * sn - 2.0 * h * s2, b * c + 2.0 * h * c2
        q2x, q2y = -b * c - 4.0 * h * c2, -b * sn - 4.0 * h * s2
        q3x, q3y = b * sn + 8.0 * h * s2, -b * c - 8.0 * h * c2
        q4x, q4y = b * c + 16.0 * h * c2, b * sn + 16.0 * h * s2
    if not placed:
        _chained_ref(q0x, q0y, q1x, q1y, q2x, q2y, q3x, q3y, q4x, q4y, out)
        return
    cr = traj[T_CR]
    sr = traj[T_SR]
    f = 1.0
    x0 = f * (cr * q0x - sr * q0y) + traj[T_CX]
    y0 = f * (sr * q0x + cr * q0y) + traj[T_CY]
    f *= d
    x1 = f * (cr * q1x - sr * q1y)
    y1 = f * (sr * q1x + cr * q1y)
    f *= d
    x2 = f * (cr * q2x - sr * q2y)
    y2 = f * (sr * q2x + cr * q2y)
    f *= d
    x3 = f * (cr * q3x - sr * q3y)
    y3 = f * (sr * q3x + cr * q3y)
    f *= d
    x4 = f * (cr * q4x - sr * q4y)
    y4 = f * (sr * q4x + cr * q4y)
    _chained_ref(x0, y0, x1, y1, x2, y2, x3, y3, x4, y4, out)


@njit(cache=True)
def reference(traj, t, out):
    """`_curve_ref` on its own (the reference the kernel uses; for tests and benchmarks)."""
    _curve_ref(traj, t, out)


def trajectory_vector(tr) -> np.ndarray:
    """The kernel's traj vector for a trajectory: code 0 if it is not one of the closed-form kinds."""
    v = np.zeros(T_SIZE)
    kind = getattr(tr, "kind", None)
    # only the kinds' own curves (a subclass with another _canonical is evaluated in Python)
    if not isinstance(tr, Curve) or kind not in CODES or type(tr)._canonical is not KIND_CANONICAL[kind]:
        return v
    v[T_CODE] = CODES[kind]
    v[T_A], v[T_B], v[T_PHASE] = tr.a, tr.b, tr.phase
    v[T_D], v[T_CR], v[T_SR], v[T_CX], v[T_CY] = tr._d, tr._cr, tr._sr, tr.cx, tr.cy
    v[T_PLACED] = 1.0 if tr.placed else 0.0
    return v


@njit(cache=True, nogil=True)
def column_norms(W):
    """(|W[:, 0]|, |W[:, 1]|) of an (n, 2) weight array: each sum of squares in four interleaved
    partial sums (rows i = q mod 4 in partial q, added in row order; the tail rows into partial 0;
    then (p0 + p1) + (p2 + p3)). A single running sum waits out the latency of every add: 2160
    rows, 3 robots, every record step cost the compiled step 2 us a step
    (`benchmarks/bench_cosim.py`); four independent sums overlap. The one rule of the trace's
    weight norms (compiled sampler, `records.sampler.Sampler`)."""
    n = W.shape[0]
    a0 = a1 = a2 = a3 = 0.0
    b0 = b1 = b2 = b3 = 0.0
    m = n - n % 4
    for i in range(0, m, 4):
        a0 += W[i, 0] * W[i, 0]
        a1 += W[i + 1, 0] * W[i + 1, 0]
        a2 += W[i + 2, 0] * W[i + 2, 0]
        a3 += W[i + 3, 0] * W[i + 3, 0]
        b0 += W[i, 1] * W[i, 1]
        b1 += W[i + 1, 1] * W[i + 1, 1]
        b2 += W[i + 2, 1] * W[i + 2, 1]
        b3 += W[i + 3, 1] * W[i + 3, 1]
    for i in range(m, n):
        a0 += W[i, 0] * W[i, 0]
        b0 += W[i, 1] * W[i, 1]
    return math.sqrt((a0 + a1) + (a2 + a3)), math.sqrt((b0 + b1) + (b2 + b3))


@njit(cache=True)
def _sgn(a):
    if a > 0.0:
        return 1.0
    if a < 0.0:
        return -1.0
    return 0.0


@njit(cache=True)
def _barrier_tel(tel, z1, z2, z31, z32, l1, l2, l31, l32):
    """A step stopped at a barrier: its errors into tel's z and |z|/l_e (NaN: not computed), nothing else.
    (The completed step writes the same eight entries inline: it is compiled with `_FAST`, whose
    'arcp' may turn x / l into x * (1 / l), and calling this function there would change its bits;
    here, without fastmath, an error exactly at its barrier gives exactly 1.)"""
    tel[0] = z1
    tel[1] = z2
    tel[2] = z31
    tel[3] = z32
    tel[4] = abs(z1) / l1
    tel[5] = abs(z2) / l2
    tel[6] = abs(z31) / l31
    tel[7] = abs(z32) / l32


_FAST = {'reassoc', 'contract', 'nsz', 'arcp'}  # no 'nnan'/'ninf': finiteness must stay observable


@njit(cache=True, fastmath=_FAST)
def step_kernel(t, px, py, pth, pv, pw, traj, ref, P, W, nbr_sum, a_sum, beta, xi_prev, varrho,
                k, learn, axes, axes_n, gbuf, tel):
    """Returns 0 on success, 1/2/3 if z1 / z2 / z3 reached its barrier. Then W, beta and tel's other
    entries are left as they were (the velocity filter xi_prev, varrho has taken the measurement, as in
    the numpy step) and only tel's z and |z|/l_e are the step's: the errors computed up to the one
    that reached its barrier, NaN beyond it (`_barrier_tel`)."""
    # reference (code 0: handed in by the caller)
    if traj[T_CODE] == 1.0 and traj[T_PLACED] == 0.0:
        _ellipse_ref(traj[T_A], traj[T_B], traj[T_PHASE], t, ref)
    elif traj[T_CODE] != 0.0:
        _curve_ref(traj, t, ref)
    # measured chained state
    c = math.cos(pth)
    s = math.sin(pth)
    x1 = pth
    x2 = px * c + py * s
    x3 = px * s - py * c
    xi1 = pw
    xi2 = pv - x3 * pw
    dt = P[P_DT]
    if k > 0:
        r1 = (xi1 - xi_prev[0]) / dt
        r2 = (xi2 - xi_prev[1]) / dt
        tau = P[P_VTAU]
        if tau > 0.0:
            g = dt / (tau + dt)
            varrho[0] += g * (r1 - varrho[0])
            varrho[1] += g * (r2 - varrho[1])
        else:
            varrho[0] = r1
            varrho[1] = r2
    xi_prev[0] = xi1
    xi_prev[1] = xi2
    l1 = P[P_L1]
    l2 = P[P_L2]
    l31 = P[P_L31]
    l32 = P[P_L32]
    k1 = P[P_K1]
    k2 = P[P_K2]
    k3 = P[P_K3]
    x1d = ref[0]
    x2d = ref[1]
    x3d = ref[2]
    w = ref[3]
    xi2d = ref[4]
    dw = ref[5]
    ddw = ref[6]
    dxi2d = ref[7]
    # kinematic laws
    e = x1d - x1
    x1e = e - 2.0 * math.pi * math.floor((e + math.pi) / (2.0 * math.pi))
    z1 = x3d - x3
    if abs(z1) >= l1:
        _barrier_tel(tel, z1, math.nan, math.nan, math.nan, l1, l2, l31, l32)
        return 1
    B = l1 * l1 - z1 * z1
    Pq = l1 * l1 - 3.0 * z1 * z1
    dz1 = x2d * w - x2 * xi1
    alpha = x2d + B * k1 * z1 * w
    dalpha = xi2d + k1 * Pq * dz1 * w + k1 * B * z1 * dw
    z2 = alpha - x2
    if abs(z2) >= l2:
        _barrier_tel(tel, z1, z2, math.nan, math.nan, l1, l2, l31, l32)
        return 2
    A = l2 * l2 - z2 * z2
    xv1 = w + k3 * x1e
    xv2 = dalpha + A * k2 * z2 * w * w + (A / B) * z1 * w
    ddz1 = xi2d * w + x2d * dw - xi2 * xi1 - x2 * varrho[0]
    ddalpha = dxi2d + k1 * (-6.0 * z1 * dz1 * dz1 * w + Pq * ddz1 * w + 2.0 * Pq * dz1 * dw + B * z1 * ddw)
    dz2 = dalpha - xi2
    dA = -2.0 * z2 * dz2
    dB = -2.0 * z1 * dz1
    dT2 = k2 * ((l2 * l2 - 3.0 * z2 * z2) * dz2 * w * w + 2.0 * A * z2 * w * dw)
    dT3 = (dA * z1 * w + A * dz1 * w + A * z1 * dw) / B - A * z1 * w * dB / (B * B)
    dxv1 = dw + k3 * (w - xi1)
    dxv2 = ddalpha + dT2 + dT3
    z31 = xv1 - xi1
    z32 = xv2 - xi2
    if abs(z31) >= l31 or abs(z32) >= l32:
        _barrier_tel(tel, z1, z2, z31, z32, l1, l2, l31, l32)
        return 3
    # NN input X, lattice RBF activations, f^ = W^T Phi and the weight law (39), fused in one
    # pass over the lattice: z3 is known before the network is evaluated, and each weight row
    # is read for f^ before it is updated, exactly as in the two-pass numpy path.
    X0 = xv1
    X1 = xv2
    X2 = dxv1
    X3 = dxv2
    X4 = x2 * xi1
    X5 = x3
    inv_b2 = P[P_INVB2]
    n0 = axes_n[0]
    n1 = axes_n[1]
    n2 = axes_n[2]
    n3 = axes_n[3]
    n4 = axes_n[4]
    n5 = axes_n[5]
    o1 = n0
    o2 = o1 + n1
    o3 = o2 + n2
    o4 = o3 + n3
    o5 = o4 + n4
    for j in range(n0):
        dd = X0 - axes[j]
        gbuf[j] = math.exp(-dd * dd * inv_b2)
    for j in range(n1):
        dd = X1 - axes[o1 + j]
        gbuf[o1 + j] = math.exp(-dd * dd * inv_b2)
    for j in range(n2):
        dd = X2 - axes[o2 + j]
        gbuf[o2 + j] = math.exp(-dd * dd * inv_b2)
    for j in range(n3):
        dd = X3 - axes[o3 + j]
        gbuf[o3 + j] = math.exp(-dd * dd * inv_b2)
    for j in range(n4):
        dd = X4 - axes[o4 + j]
        gbuf[o4 + j] = math.exp(-dd * dd * inv_b2)
    for j in range(n5):
        dd = X5 - axes[o5 + j]
        gbuf[o5 + j] = math.exp(-dd * dd * inv_b2)
    gdt = P[P_GAMMA] * dt
    rdt = P[P_RHO] * dt
    ga = gdt * z31
    gb = gdt * z32
    keep = 1.0 - rdt * a_sum
    f1 = 0.0
    f2 = 0.0
    n = 0
    for i0 in range(n0):
        p0 = gbuf[i0]
        for i1 in range(n1):
            p1 = p0 * gbuf[o1 + i1]
            for i2 in range(n2):
                p2 = p1 * gbuf[o2 + i2]
                for i3 in range(n3):
                    p3 = p2 * gbuf[o3 + i3]
                    for i4 in range(n4):
                        p4 = p3 * gbuf[o4 + i4]
                        for i5 in range(n5):
                            ph = p4 * gbuf[o5 + i5]
                            wa = W[n, 0]
                            wb = W[n, 1]
                            f1 += ph * wa
                            f2 += ph * wb
                            if learn:
                                W[n, 0] = keep * wa + ga * ph + rdt * nbr_sum[n, 0]
                                W[n, 1] = keep * wb + gb * ph + rdt * nbr_sum[n, 1]
                            n += 1
    # control law
    D1 = l31 * l31 - z31 * z31
    D2 = l32 * l32 - z32 * z32
    sc = (z31 * (dxv1 - varrho[0]) / D1 + z32 * (dxv2 - varrho[1]) / D2
          + P[P_K41] * z31 * z31 / D1 + P[P_K42] * z32 * z32 / D2)
    den = z31 * z31 + z32 * z32 + P[P_EPS] * P[P_EPS]
    t1 = f1 + P[P_KV1] * z31 + P[P_KS] * _sgn(z31) + z31 / den * sc
    t2 = f2 + P[P_KV2] * z32 + P[P_KS] * _sgn(z32) + z32 / den * sc
    w1 = t2
    w2 = t1 - x3 * t2
    sp = w1 / beta[0]
    sm = w2 / beta[1]
    uR = 0.5 * (sp + sm)
    uL = 0.5 * (sp - sm)
    # projected beta law
    if P[P_FREEZE] == 0.0:
        lz1 = x3 * z31 + z32
        lz2 = z31
        rt1 = -P[P_GB1] * sp * lz1
        rt2 = -P[P_GB2] * sm * lz2
        if (beta[0] <= P[P_BLO1] and rt1 < 0.0) or (beta[0] >= P[P_BHI1] and rt1 > 0.0):
            rt1 = 0.0
        if (beta[1] <= P[P_BLO2] and rt2 < 0.0) or (beta[1] >= P[P_BHI2] and rt2 > 0.0):
            rt2 = 0.0
        beta[0] = min(max(beta[0] + dt * rt1, P[P_BLO1]), P[P_BHI1])
        beta[1] = min(max(beta[1] + dt * rt2, P[P_BLO2]), P[P_BHI2])
    tel[0] = z1
    tel[1] = z2
    tel[2] = z31
    tel[3] = z32
    tel[4] = abs(z1) / l1
    tel[5] = abs(z2) / l2
    tel[6] = abs(z31) / l31
    tel[7] = abs(z32) / l32
    tel[8] = f1
    tel[9] = f2
    tel[10] = uR
    tel[11] = uL
    tel[12] = X0
    tel[13] = X1
    tel[14] = X2
    tel[15] = X3
    tel[16] = X4
    tel[17] = X5
    tel[18] = xv1
    tel[19] = xv2
    tel[20] = dxv1
    tel[21] = dxv2
    tel[22] = xi1
    tel[23] = xi2
    tel[24] = varrho[0]
    tel[25] = varrho[1]
    tel[26] = beta[0]
    tel[27] = beta[1]
    tel[28] = x1e
    return 0


class Kernel:
    """Binds an AdaptiveController's arrays to the compiled step."""

    def __init__(self, ctrl):
        p = ctrl.p
        self.ctrl = ctrl
        P = np.zeros(P_SIZE)
        P[P_K1], P[P_K2], P[P_K3] = p.k1, p.k2, p.k3
        P[P_L1], P[P_L2], P[P_L31], P[P_L32] = p.l_e
        P[P_K41], P[P_K42] = p.k41, p.k42
        P[P_KV1], P[P_KV2] = p.Kv
        P[P_KS], P[P_EPS], P[P_GAMMA], P[P_RHO] = p.k_s, p.eps_pinv, p.gamma_w, p.rho
        P[P_GB1], P[P_GB2] = p.gamma_beta
        P[P_FREEZE] = 1.0 if p.freeze_beta else 0.0
        P[P_VTAU], P[P_DT], P[P_INVB2] = p.varrho_tau, ctrl.dt, ctrl.rbf.inv_b2
        P[P_BLO1], P[P_BLO2] = ctrl.beta_lo
        P[P_BHI1], P[P_BHI2] = ctrl.beta_hi
        self.P = P
        self.axes = np.concatenate(ctrl.rbf.axes).astype(np.float64)
        self.axes_n = np.array([len(a) for a in ctrl.rbf.axes], dtype=np.int64)
        self.gbuf = np.zeros(len(self.axes))
        if len(self.axes_n) != 6:
            raise ValueError("the numba backend needs a 6-dimensional RBF lattice")
        self.ref = np.zeros(REF_SIZE)
        # the kernel evaluates every closed-form kind, placed or not (`_curve_ref`); any other
        # trajectory is evaluated in Python (trajectory.chained) and handed in as `ref`
        self.traj = trajectory_vector(ctrl.traj)
        self.in_kernel = self.traj[T_CODE] != 0.0

    def step(self, t, pose, vel):
        c = self.ctrl
        if not self.in_kernel:
            self.ref[:] = c.traj.chained(t)
        status = step_kernel(float(t), float(pose[0]), float(pose[1]), float(pose[2]), float(vel[0]),
                             float(vel[1]), self.traj, self.ref, self.P, c.W, c.nbr_sum, c.a_sum, c.beta,
                             c.xi_prev, c.varrho, c.k, c.learn, self.axes, self.axes_n, self.gbuf, c.tel)
        if status:
            name = ("z1", "z2", "z3")[status - 1]
            raise BarrierViolation(f"{name} reached its barrier at t = {t:.4f} s")
        c.k += 1
        return c.tel[10], c.tel[11]
