"""Chained-form transform (10) and the kinematic BLF laws (18)-(25), in closed form.

Measured pose q = (x, y, theta) and velocity eta = (v, omega) map to chained
coordinates x = Omega(q), xi = Lambda^-1 eta with Lambda = [[x3, 1], [1, 0]]:

    x1 = theta, x2 = x cos th + y sin th, x3 = x sin th - y cos th
    xi1 = omega, xi2 = v - x3 omega

Kinematic laws (l1, l2 the error bounds l_e1, l_e2):

    z1 = x3d - x3,   B = l1^2 - z1^2
    alpha = x2d + B k1 z1 xi1d                                       (22)
    z2 = alpha - x2, A = l2^2 - z2^2
    xi_v2 = alpha' + A k2 z2 xi1d^2 + (A / B) z1 xi1d                   (23)
    xi_v1 = xi1d + k3 x1e,  x1e = wrap(x1d - x1)                        (25)

alpha' and xi_v' are derived here in closed form (the paper prints no formula; docs/errata.md C2):

    z1'  = x2d xi1d - x2 xi1
    alpha' = xi2d + k1 (l1^2 - 3 z1^2) z1' xi1d + k1 B z1 xi1d'
    z1'' = xi2d xi1d + x2d xi1d' - xi2 xi1 - x2 varrho1
    alpha'' = xi2d' + k1 [-6 z1 z1'^2 xi1d + P z1'' xi1d + 2 P z1' xi1d' + B z1 xi1d'']
              with P = l1^2 - 3 z1^2
    z2' = alpha' - xi2
    xi_v1' = xi1d' + k3 (xi1d - xi1)
    xi_v2' = alpha'' + k2 [(l2^2 - 3 z2^2) z2' xi1d^2 + 2 A z2 xi1d xi1d']
             + [(-2 z2 z2') z1 xi1d + A z1' xi1d + A z1 xi1d'] / B + 2 A z1^2 z1' xi1d / B^2

varrho = xi' is the (estimated) actual chained acceleration.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .params import ControllerParams
from .trajectory import (REF_DDXI1, REF_DXI1, REF_DXI2, REF_X1, REF_X2, REF_X3, REF_XI1, REF_XI2,
                         Trajectory)


def wrap_angle(a: float) -> float:
    """Wrap to [-pi, pi) (a - 2 pi floor((a + pi) / 2 pi); the numba kernel uses the same formula)."""
    return a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))


def chained_state(x: float, y: float, theta: float) -> tuple[float, float, float]:
    c, s = math.cos(theta), math.sin(theta)
    return theta, x * c + y * s, x * s - y * c


def chained_velocity(x3: float, v: float, omega: float) -> tuple[float, float]:
    """xi = Lambda^-1 eta."""
    return omega, v - x3 * omega


def pose_from_chained(x1: float, x2: float, x3: float) -> tuple[float, float, float]:
    c, s = math.cos(x1), math.sin(x1)
    return x2 * c + x3 * s, x2 * s - x3 * c, x1


def velocity_from_chained(x3: float, xi1: float, xi2: float) -> tuple[float, float]:
    """eta = Lambda xi = (x3 xi1 + xi2, xi1)."""
    return x3 * xi1 + xi2, xi1


@dataclass
class KinematicResult:
    z1: float
    z2: float
    x1e: float
    alpha: float
    dalpha: float
    xi_v: np.ndarray  # (2,)
    dxi_v: np.ndarray  # (2,)
    dz1: float
    dz2: float


def kinematic_laws(p: ControllerParams, ref: np.ndarray, xc, xi, varrho) -> KinematicResult:
    """Virtual velocity xi_v and its time derivative from the measured chained state.

    ref: the chained reference vector (trajectory.REF_* layout) at this time.
    xc = (x1, x2, x3), xi = (xi1, xi2), varrho = estimated (xi1', xi2').
    """
    l1, l2 = p.l_e[0], p.l_e[1]
    k1, k2, k3 = p.k1, p.k2, p.k3
    x1, x2, x3 = xc
    xi1, xi2 = xi
    x1d, x2d, x3d = ref[REF_X1], ref[REF_X2], ref[REF_X3]
    w, xi2d = ref[REF_XI1], ref[REF_XI2]
    dw, ddw, dxi2d = ref[REF_DXI1], ref[REF_DDXI1], ref[REF_DXI2]

    x1e = wrap_angle(x1d - x1)
    z1 = x3d - x3
    B = l1 * l1 - z1 * z1
    P = l1 * l1 - 3.0 * z1 * z1
    dz1 = x2d * w - x2 * xi1
    alpha = x2d + B * k1 * z1 * w
    dalpha = xi2d + k1 * P * dz1 * w + k1 * B * z1 * dw
    z2 = alpha - x2
    A = l2 * l2 - z2 * z2
    xv1 = w + k3 * x1e
    xv2 = dalpha + A * k2 * z2 * w * w + (A / B) * z1 * w

    ddz1 = xi2d * w + x2d * dw - xi2 * xi1 - x2 * varrho[0]
    ddalpha = dxi2d + k1 * (-6.0 * z1 * dz1 * dz1 * w + P * ddz1 * w + 2.0 * P * dz1 * dw + B * z1 * ddw)
    dz2 = dalpha - xi2
    dA = -2.0 * z2 * dz2
    dB = -2.0 * z1 * dz1
    dT2 = k2 * ((l2 * l2 - 3.0 * z2 * z2) * dz2 * w * w + 2.0 * A * z2 * w * dw)
    dT3 = (dA * z1 * w + A * dz1 * w + A * z1 * dw) / B - A * z1 * w * dB / (B * B)
    dxv1 = dw + k3 * (w - xi1)
    dxv2 = ddalpha + dT2 + dT3
    return KinematicResult(z1=z1, z2=z2, x1e=x1e, alpha=alpha, dalpha=dalpha,
                           xi_v=np.array([xv1, xv2]), dxi_v=np.array([dxv1, dxv2]), dz1=dz1, dz2=dz2)


def lyapunov_v2_rate(p: ControllerParams, kin: KinematicResult, ref: np.ndarray, x2: float, xi1: float) -> float:
    """(24): V2' = -(k1 z1^2 + k2 z2^2) xi1d^2 + z1 x2 (xi1d - xi1) / (l1^2 - z1^2) when xi2 = xi_v2."""
    l1 = p.l_e[0]
    w = ref[REF_XI1]
    z1, z2 = kin.z1, kin.z2
    return -(p.k1 * z1 * z1 + p.k2 * z2 * z2) * w * w + z1 * x2 * (w - xi1) / (l1 * l1 - z1 * z1)


def initial_error_ratios(p: ControllerParams, trajectory: Trajectory, x0, xi0, t0: float = 0.0) -> np.ndarray:
    """|z|/l_e for (z1, z2, z3_1, z3_2) at t0 from a chained initial state x0 and velocity xi0.

    varrho is taken as 0 (robot at rest or unknown acceleration). A ratio >= 1 is outside the barrier.
    """
    ref = trajectory.chained(t0)
    l1, l2 = p.l_e[0], p.l_e[1]
    z1 = ref[REF_X3] - x0[2]
    if abs(z1) >= l1:
        return np.array([abs(z1) / l1, np.inf, np.inf, np.inf])
    kin = kinematic_laws(p, ref, x0, xi0, (0.0, 0.0))
    if abs(kin.z2) >= l2:
        return np.array([abs(z1) / l1, abs(kin.z2) / l2, np.inf, np.inf])
    z3 = kin.xi_v - np.asarray(xi0, dtype=float)
    return np.array([abs(z1) / l1, abs(kin.z2) / l2, abs(z3[0]) / p.l_e[2], abs(z3[1]) / p.l_e[3]])
