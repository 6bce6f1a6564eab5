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

Kinds (`KINDS`, the scenario's `trajectory.kind`): `Ellipse` (the paper's), `Circle`, `Lemniscate`
(Gerono's figure eight) and `Limacon`, each a closed curve with its first four derivatives in
closed form, placed by a rotation, a centre, a direction and a rate (`Curve`): period 2 pi / rate s.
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


def _cos_sin(s):
    """(cos s, sin s): math for a plain number (bit-identical to the scalar code), numpy for arrays."""
    if isinstance(s, (float, int)):
        return math.cos(s), math.sin(s)
    s = np.asarray(s, dtype=float)
    return np.cos(s), np.sin(s)


DIRECTIONS = {"ccw": 1.0, "cw": -1.0}


class Curve(Trajectory):
    """A closed curve q(s), s in [0, 2 pi), placed in the plane and traversed at `rate` rad/s:

        p(t) = (cx, cy) + R(rotation) q(d t + phase),   d = rate ("ccw") or -rate ("cw")

    so p^(k)(t) = d^k R(rotation) q^(k)(d t + phase) for k >= 1. Subclasses give q and its first
    four derivatives in closed form (`_canonical`) as trigonometric polynomials: every derivative
    is continuous and the trajectory is periodic, period 2 pi / rate. With the identity placement
    (rotation 0, centre (0, 0), "ccw", rate 1) `derivatives` returns q(t + phase) untouched:
    bit-identical to the ellipse code from before placements existed (the numba kernel evaluates
    exactly that case).
    """

    def __init__(self, *, phase: float = 0.0, rotation: float = 0.0, cx: float = 0.0, cy: float = 0.0,
                 direction: str = "ccw", rate: float = 1.0):
        for name, v in (("phase", phase), ("rotation", rotation), ("cx", cx), ("cy", cy)):
            if not math.isfinite(v):
                raise ValueError(f"{self.kind} {name} must be finite, got {v!r}")
        if direction not in DIRECTIONS:
            raise ValueError(f"{self.kind} direction must be 'ccw' or 'cw', got {direction!r}")
        _positive(self.kind, rate=rate)
        self.phase, self.rotation = float(phase), float(rotation)
        self.cx, self.cy = float(cx), float(cy)
        self.direction = direction
        self.rate = float(rate)
        self.period = 2.0 * math.pi / self.rate
        self._d = DIRECTIONS[direction] * self.rate
        self._cr, self._sr = math.cos(self.rotation), math.sin(self.rotation)

    @property
    def placed(self) -> bool:
        """False for the identity placement (rotation 0, centre (0, 0), counter-clockwise, rate 1)."""
        return (self.rotation != 0.0 or self.cx != 0.0 or self.cy != 0.0 or self.direction != "ccw"
                or self.rate != 1.0)

    def _canonical(self, s):
        """(q, q', q'', q''', q'''') at s, each a pair (x, y) of floats or numpy arrays."""
        raise NotImplementedError

    def derivatives(self, t):
        if not self.placed:
            return self._canonical(t + self.phase)
        d, cr, sr = self._d, self._cr, self._sr
        q = self._canonical(d * t + self.phase)
        out = []
        f = 1.0
        for k, (qx, qy) in enumerate(q):
            x = f * (cr * qx - sr * qy)
            y = f * (sr * qx + cr * qy)
            if k == 0:
                x, y = x + self.cx, y + self.cy
            out.append((x, y))
            f *= d
        return tuple(out)

    def position(self, t):
        if not isinstance(t, (float, int)):
            t = np.asarray(t, dtype=float)
        p = self.derivatives(t)[0]
        return p[0], p[1]

    def min_speed(self, n: int = 4096) -> float:
        """Smallest |p'| over one period, sampled at n points (the heading atan2(y', x') needs > 0)."""
        t = np.arange(n) * (self.period / n)
        vx, vy = self.derivatives(t)[1]
        return float(np.sqrt(vx * vx + vy * vy).min())

    def _placement_repr(self) -> str:
        out = f"phase={self.phase}"
        if self.placed:
            out += (f", rotation={self.rotation}, cx={self.cx}, cy={self.cy}, direction={self.direction!r}, "
                    f"rate={self.rate}")
        return out


def _positive(kind: str, **vals: float) -> None:
    for name, v in vals.items():
        if not (v > 0 and math.isfinite(v)):
            raise ValueError(f"{kind} {name} must be > 0, got {v!r}")


class Ellipse(Curve):
    """q(s) = (a cos s, b sin s), placed as in `Curve` (the paper's trajectories: Ellipse(a, b))."""

    kind = "ellipse"

    def __init__(self, a: float, b: float, phase: float = 0.0, *, rotation: float = 0.0, cx: float = 0.0,
                 cy: float = 0.0, direction: str = "ccw", rate: float = 1.0):
        if not (a > 0 and b > 0 and math.isfinite(a) and math.isfinite(b)):
            raise ValueError(f"ellipse semi-axes must be > 0, got a={a!r}, b={b!r}")
        self.a, self.b = float(a), float(b)
        super().__init__(phase=phase, rotation=rotation, cx=cx, cy=cy, direction=direction, rate=rate)

    def _canonical(self, s):
        a, b = self.a, self.b
        c, s = _cos_sin(s)
        return ((a * c, b * s), (-a * s, b * c), (-a * c, -b * s), (a * s, -b * c), (a * c, b * s))

    def __repr__(self) -> str:
        return f"Ellipse(a={self.a}, b={self.b}, {self._placement_repr()})"


class Circle(Ellipse):
    """Radius r around (cx, cy): p(t) = (cx + r cos(d t + phase), cy + r sin(d t + phase))."""

    kind = "circle"

    def __init__(self, radius: float, phase: float = 0.0, *, cx: float = 0.0, cy: float = 0.0,
                 direction: str = "ccw", rate: float = 1.0):
        _positive("circle", radius=radius)
        self.radius = float(radius)
        super().__init__(radius, radius, phase, cx=cx, cy=cy, direction=direction, rate=rate)

    def __repr__(self) -> str:
        return f"Circle(radius={self.radius}, {self._placement_repr()})"


class Lemniscate(Curve):
    """Lemniscate of Gerono (a figure eight): q(s) = (a cos s, b sin 2s), |x| <= a, |y| <= b.

    |q'|^2 = a^2 sin^2 s + 4 b^2 cos^2 2s never vanishes (sin s = 0 gives cos 2s = 1): the heading
    is defined everywhere. The curvature changes sign at the crossing (omega_d < 0 on one lobe).
    At s = 0 the point is (a, 0), heading +y, like the paper's ellipses.
    """

    kind = "lemniscate"

    def __init__(self, a: float, b: float, phase: float = 0.0, *, rotation: float = 0.0, cx: float = 0.0,
                 cy: float = 0.0, direction: str = "ccw", rate: float = 1.0):
        _positive("lemniscate", a=a, b=b)
        self.a, self.b = float(a), float(b)
        super().__init__(phase=phase, rotation=rotation, cx=cx, cy=cy, direction=direction, rate=rate)

    def _canonical(self, s):
        a, b = self.a, self.b
        c, sn = _cos_sin(s)
        c2, s2 = _cos_sin(2.0 * s)
        return ((a * c, b * s2), (-a * sn, 2.0 * b * c2), (-a * c, -4.0 * b * s2), (a * sn, -8.0 * b * c2),
                (a * c, 16.0 * b * s2))

    def __repr__(self) -> str:
        return f"Lemniscate(a={self.a}, b={self.b}, {self._placement_repr()})"


class Limacon(Curve):
    """Limacon of Pascal r = b + a cos s about its pole:

        q(s) = ((b + a cos s) cos s, (b + a cos s) sin s) = (b cos s + a/2 (1 + cos 2s), b sin s + a/2 sin 2s)

    |q'|^2 = a^2 + b^2 + 2 a b cos s: the smallest speed is |b - a| (b = a is the cardioid, with a
    cusp, refused). b >= 2a: convex; a < b < 2a: dimpled (the curvature changes sign); b < a: an
    inner loop. At s = 0 the point is (a + b, 0), heading +y.
    """

    kind = "limacon"

    def __init__(self, a: float, b: float, phase: float = 0.0, *, rotation: float = 0.0, cx: float = 0.0,
                 cy: float = 0.0, direction: str = "ccw", rate: float = 1.0):
        _positive("limacon", a=a, b=b)
        if a == b:
            raise ValueError(f"limacon with a = b = {a!r} is a cardioid: zero speed at its cusp")
        self.a, self.b = float(a), float(b)
        super().__init__(phase=phase, rotation=rotation, cx=cx, cy=cy, direction=direction, rate=rate)

    def _canonical(self, s):
        a, b = self.a, self.b
        h = 0.5 * a
        c, sn = _cos_sin(s)
        c2, s2 = _cos_sin(2.0 * s)
        return ((b * c + h * (1.0 + c2), b * sn + h * s2),
                (-b * sn - 2.0 * h * s2, b * c + 2.0 * h * c2),
                (-b * c - 4.0 * h * c2, -b * sn - 4.0 * h * s2),
                (b * sn + 8.0 * h * s2, -b * c - 8.0 * h * c2),
                (b * c + 16.0 * h * c2, b * sn + 16.0 * h * s2))

    def __repr__(self) -> str:
        return f"Limacon(a={self.a}, b={self.b}, {self._placement_repr()})"


class FunctionTrajectory(Trajectory):
    """Any trajectory given as f(t) -> (p, p', p'', p''', p'''')."""

    def __init__(self, func: Callable[[float], tuple]):
        self.func = func

    def derivatives(self, t: float):
        return self.func(t)


# kind -> (class, its shape fields, in constructor order). Every kind also takes the placement
# fields below; a circle has no rotation (it would only shift its phase).
KINDS = {
    "ellipse": (Ellipse, ("a", "b")),
    "circle": (Circle, ("radius",)),
    "lemniscate": (Lemniscate, ("a", "b")),
    "limacon": (Limacon, ("a", "b")),
}
PLACEMENT = {"phase": 0.0, "rotation": 0.0, "cx": 0.0, "cy": 0.0, "direction": "ccw", "rate": 1.0}


def placement_fields(kind: str) -> tuple[str, ...]:
    return tuple(k for k in PLACEMENT if not (kind == "circle" and k == "rotation"))


def make_trajectory(spec: dict) -> Trajectory:
    """Build a trajectory from a scenario table, e.g. {kind = "ellipse", a = 0.8, b = 1.0}.

    The shape fields of `KINDS` are required; the placement fields (`PLACEMENT`) default to the
    identity placement.
    """
    kind = spec.get("kind", "ellipse")
    if kind not in KINDS:
        raise ValueError(f"unknown trajectory kind {kind!r}")
    cls, shape = KINDS[kind]
    kw = {k: spec.get(k, PLACEMENT[k]) for k in placement_fields(kind) if k != "phase"}
    return cls(*(spec[k] for k in shape), spec.get("phase", 0.0), **kw)


def chained_many(traj: Trajectory, t) -> np.ndarray:
    """`chained_from_derivatives` at every time of an array: shape (len(t), REF_SIZE).
    Used for orbits over a whole period (`controller.orbits`)."""
    t = np.atleast_1d(np.asarray(t, dtype=float))
    out = np.empty((t.size, REF_SIZE))
    for i, ti in enumerate(t):
        out[i] = chained_from_derivatives(*traj.derivatives(float(ti)))
    return out
