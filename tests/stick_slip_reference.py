"""An independent reference for the plant with Coulomb friction: scipy's DOP853 with events.

Written afresh from the equations of docs/fmu.md (not from plant_fmus/), L_a = 0:

    i_R,L  = (u_R,L - k_b n_g (v +- R omega)/r) / r_a
    F(t,v) = n_g k_tau (i_R + i_L)/r - b_v v - d_v sin t          (force without Coulomb friction)
    M(t,w) = R n_g k_tau (i_R - i_L)/r - b_w omega - d_w cos t    (moment without Coulomb friction)
    sliding (v != 0):  m v' = F - f_v sign v
    at v = 0:          |F| <= f_v: sticks (v' = 0, friction = -F);  F > f_v: slides forward,
                       F < -f_v: slides backward (the same for omega with M, f_w, J)

Each held-input interval is integrated mode by mode: a sliding mode ends at the event v = 0 (the
component is set to exactly 0 and its new mode decided by the rule above), a sticking mode at
the event |F(t, 0)| = f_v. The events are located by solve_ivp on DOP853's dense output with
rtol = atol = 1e-12.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp


class StickSlipReference:
    """The plant of `params` (a PlantParams or anything with its attributes), from `state0`
    = (x, y, theta, v, omega) at time t0."""

    def __init__(self, params, state0=(0.0, 0.0, 0.0, 0.0, 0.0), t0: float = 0.0, rtol: float = 1e-12):
        self.p = params
        self.s = np.array(state0, float)
        self.t = float(t0)
        self.rtol = rtol
        self.events = 0  # located mode changes

    def _forces(self, t, v, w, uR, uL):
        p = self.p
        g = p.k_b * p.n_g
        iR = (uR - g * (v + p.R * w) / p.r) / p.r_a
        iL = (uL - g * (v - p.R * w) / p.r) / p.r_a
        c = p.n_g * p.k_tau
        F = c * (iR + iL) / p.r - p.b_v * v - p.d_v * math.sin(t)
        M = p.R * c * (iR - iL) / p.r - p.b_w * w - p.d_w * math.cos(t)
        return F, M

    def _mode(self, value, force, limit):
        if value != 0.0 or limit == 0.0:
            return 2  # sliding with sign(value) (or no Coulomb friction: no mode)
        if force > limit:
            return 1
        if force < -limit:
            return -1
        return 0

    def step(self, uR: float, uL: float, dt: float) -> np.ndarray:
        p = self.p
        t, t_end, s = self.t, self.t + dt, self.s.copy()
        forced = {}  # a mode set by a release event (the force has just left the band)
        while t < t_end:
            Fv, _ = self._forces(t, 0.0, s[4], uR, uL)
            _, Mw = self._forces(t, s[3], 0.0, uR, uL)
            mv = forced.get("v", self._mode(s[3], Fv, p.f_v))
            mw = forced.get("w", self._mode(s[4], Mw, p.f_w))
            forced = {}
            sv = math.copysign(1.0, s[3]) if mv == 2 else float(mv)
            sw = math.copysign(1.0, s[4]) if mw == 2 else float(mw)
            if p.f_v == 0.0:
                sv = 0.0
            if p.f_w == 0.0:
                sw = 0.0

            def rhs(tt, y):
                F, M = self._forces(tt, y[3], y[4], uR, uL)
                vd = 0.0 if mv == 0 else (F - p.f_v * sv) / p.m
                wd = 0.0 if mw == 0 else (M - p.f_w * sw) / p.J
                return [y[3] * math.cos(y[2]), y[3] * math.sin(y[2]), y[4], vd, wd]

            events, kinds = [], []

            def add(fun, direction, kind):
                fun.terminal = True
                fun.direction = direction
                events.append(fun)
                kinds.append(kind)

            if mv != 0 and p.f_v > 0:
                add(lambda tt, y, sv=sv: sv * y[3], -1, ("v", 0))
            elif mv == 0:
                add(lambda tt, y: self._forces(tt, 0.0, y[4], uR, uL)[0] - p.f_v, 1, ("v", 1))
                add(lambda tt, y: self._forces(tt, 0.0, y[4], uR, uL)[0] + p.f_v, -1, ("v", -1))
            if mw != 0 and p.f_w > 0:
                add(lambda tt, y, sw=sw: sw * y[4], -1, ("w", 0))
            elif mw == 0:
                add(lambda tt, y: self._forces(tt, y[3], 0.0, uR, uL)[1] - p.f_w, 1, ("w", 1))
                add(lambda tt, y: self._forces(tt, y[3], 0.0, uR, uL)[1] + p.f_w, -1, ("w", -1))

            sol = solve_ivp(rhs, (t, t_end), s, method="DOP853", rtol=self.rtol, atol=self.rtol,
                            events=events or None)
            assert sol.status in (0, 1), sol.message
            if sol.status == 0:
                s = sol.y[:, -1]
                break
            i = next(i for i, te in enumerate(sol.t_events) if len(te))
            t = float(sol.t_events[i][0])
            s = sol.y_events[i][0].copy()
            self.events += 1
            which, release = kinds[i]
            s[3 if which == "v" else 4] = 0.0
            if release:  # slides in the direction of the force that left the band
                forced[which] = release
        self.s, self.t = s, t_end
        return self.s.copy()


def run_stick_slip(params, u_of_t, dt: float, n: int, state0=(0.0, 0.0, 0.0, 0.0, 0.0)):
    """States (x, y, theta, v, omega) at the n step ends, inputs u_of_t(k dt) held over step k;
    also the number of located mode changes."""
    ref = StickSlipReference(params, state0)
    out = np.empty((n, 5))
    for k in range(n):
        out[k] = ref.step(*u_of_t(k * dt), dt)
    return out, ref.events
