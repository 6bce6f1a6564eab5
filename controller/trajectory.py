"""Reference trajectories and the chained-form reference x_d = Omega(q_d), xi_d (paper (14)).

A trajectory is a planar curve p(t) = (x_d(t), y_d(t)) given with its first four time
derivatives. From it, in closed form (docs/errata.md T1: theta_d = atan2(y', x'), v_d, omega_d):

    theta_d = atan2(y', x')            v_d = sqrt(x'^2 + y'^2)
    omega_d = (y'' x' - x'' y') / (x'^2 + y'^2)
    x1d = theta_d, x2d = x cos th + y sin th, x3d = x sin th - y cos th
    xi1d = omega_d,  xi2d = v_d - x3d omega_d

and the derivatives the laws need: xi1d' = omega_d', xi1d'' = omega_d'', xi2d' =
v_d' - x2d omega_d^2 - x3d omega_d' (using x3d' = x2d xi1d).

`chained(t)` returns a float64 array laid out by the REF_* indices below.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

# layout of the chained reference vector
REF_X1, REF_X2, REF_X3, REF_XI1, REF_XI2, REF_DXI1, REF_DDXI1, REF_DXI2, REF_XD, REF_YD, REF_V, REF_W = range(12)
REF_SIZE = 12


def chained_from_derivatives(p, p1, p2, p3, p4) -> np.ndarray:
    """Chained reference from the curve and its derivatives (each a pair (x, y))."""
    x, y = p
    xd1, yd1 = p1
    xd2, yd2 = p2
    xd3, yd3 = p3
    xd4, yd4 = p4
    D = xd1 * xd1 + yd1 * yd1
    if D <= 0.0:
        raise ValueError("reference trajectory has zero speed: heading undefined")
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
    c, s = math.cos(th), math.sin(th)
    x2 = x * c + y * s
    x3 = x * s - y * c
    out = np.empty(REF_SIZE)
    out[REF_X1] = th
    out[REF_X2] = x2
    out[REF_X3] = x3
    out[REF_XI1] = w
    out[REF_XI2] = v - x3 * w
    out[REF_DXI1] = wd
    out[REF_DDXI1] = wdd
    out[REF_DXI2] = vd - x2 * w * w - x3 * wd
    out[REF_XD] = x
    out[REF_YD] = y
    out[REF_V] = v
    out[REF_W] = w
    return out


class Trajectory:
    """A planar reference curve with derivatives; subclass or use FunctionTrajectory."""

    kind = "generic"

    def derivatives(self, t: float):
        """(p, p', p'', p''', p'''') at time t, each a pair (x, y)."""
        raise NotImplementedError

    def chained(self, t: float) -> np.ndarray:
        return chained_from_derivatives(*self.derivatives(t))

    def position(self, t):
        p = self.derivatives(t)[0]
        return p[0], p[1]


class Ellipse(Trajectory):
    """x_d = a cos(t + phase), y_d = b sin(t + phase) (the paper's trajectories, phase 0)."""

    kind = "ellipse"

    def __init__(self, a: float, b: float, phase: float = 0.0):
        if not (a > 0 and b > 0 and math.isfinite(a) and math.isfinite(b)):
            raise ValueError(f"ellipse semi-axes must be > 0, got a={a!r}, b={b!r}")
        self.a, self.b, self.phase = float(a), float(b), float(phase)

    def derivatives(self, t: float):
        a, b = self.a, self.b
        c, s = math.cos(t + self.phase), math.sin(t + self.phase)
        return ((a * c, b * s), (-a * s, b * c), (-a * c, -b * s), (a * s, -b * c), (a * c, b * s))

    def position(self, t):
        if isinstance(t, (float, int)):
            return self.a * math.cos(t + self.phase), self.b * math.sin(t + self.phase)
        t = np.asarray(t, dtype=float)
        return self.a * np.cos(t + self.phase), self.b * np.sin(t + self.phase)

    def __repr__(self) -> str:
        return f"Ellipse(a={self.a}, b={self.b}, phase={self.phase})"


class FunctionTrajectory(Trajectory):
    """Any trajectory given as f(t) -> (p, p', p'', p''', p'''')."""

    def __init__(self, func: Callable[[float], tuple]):
        self.func = func

    def derivatives(self, t: float):
        return self.func(t)


def make_trajectory(spec: dict) -> Trajectory:
    """Build a trajectory from a scenario table, e.g. {kind = "ellipse", a = 0.8, b = 1.0}."""
    kind = spec.get("kind", "ellipse")
    if kind == "ellipse":
        return Ellipse(spec["a"], spec["b"], spec.get("phase", 0.0))
    raise ValueError(f"unknown trajectory kind {kind!r}")
