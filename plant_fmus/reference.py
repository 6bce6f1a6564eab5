"""Pure-Python reference of the WMRPlant equations (the C FMU's independent twin).

Physics (paper (7)-(9) in physical units, see docs/errata.md M2-M3):

    omega_R,L = (v +- R*omega) / r                      wheel speeds [rad/s]
    L_a di/dt = u - r_a i - k_b n_g omega_wheel          armature (L_a = 0: algebraic)
    tau_R,L   = n_g k_tau i_R,L                          wheel torques [N m]
    m v'      = (tau_R + tau_L)/r - b_v v - f_v sign(v) - d_v sin t
    J omega'  = R (tau_R - tau_L)/r - b_w omega - f_w sign(omega) - d_w cos t
    x' = v cos(theta), y' = v sin(theta), theta' = omega

Dividing the two force equations by k_u1 = n_g k_tau / r_a gives (8)-(9) exactly,
with F = [30 v + 4 sign v, 30 omega + 4 sign omega] when b = 30 k_u1, f = 4 k_u1.

At v = 0 (stick-slip; the same for omega): with F = (tau_R + tau_L)/r - d_v sin t the force
at rest, |F| <= f_v sticks (v stays 0, static friction takes up F), F > f_v slides forward,
F < -f_v backward.

Integration: the communication step is cut into n = ceil(dt / h_max) equal substeps;
each substep is one classical RK4 step of the mechanical state (x, y, theta, v, omega) in the
friction modes of its start. Where a speed reaches 0, or a stuck speed's force leaves the
band, inside a substep, the substep is cut there (Illinois root finding on the RK4 step map,
to 1e-12 of the substep), the speed set to exactly 0 and the rest integrated in the new mode;
so reversals do not cost the scheme its fourth order.
With L_a > 0 the current is written i = i_qs(u, v, omega) + e, i_qs the quasi-static
(L_a = 0) current; the fast deviation e obeys de/dt = -e/tau_e - di_qs/dt with
tau_e = L_a / r_a, which is integrated exactly (exponentially) over the substep with
di_qs/dt frozen at the substep start. The RK4 stages see e through its exact mean over
the substep, (1/h) int_0^h e ds; the state update uses e(h). This is stable for any step
and tends to the L_a = 0 scheme as L_a -> 0 (error proportional to L_a).

(Sampling e at the RK4 stage times s = 0, h/2, h instead, as an earlier version did, does
not: when an input changes, e starts with the jump (u_old - u_new)/r_a and decays within
tau_e << h, but the stage at s = 0 weights that jump as if it lasted h/6, an error that
does not shrink with L_a.)  The C code (plant_fmus/c/model.c) uses the same scheme.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

K_U1_DEFAULT = 10 * 0.2639 / 1.6  # n_g k_tau / r_a of the paper
# classical RK4 is stable for h * lambda in [-2.785, 0] on the real axis; keep a margin
RK4_STABLE_HLAMBDA = 2.5
MAX_SUBSTEPS = 100_000_000  # substeps per communication step the FMU takes (WMR_MAX_SUBSTEPS, c/config.h)
# friction events per substep and their location (c/config.h: WMR_MAX_EVENTS, ...)
MAX_EVENTS = 8
EVENT_ITERATIONS = 100
EVENT_TOLERANCE = 1e-12


@dataclass(frozen=True)
class PlantParams:
    """Physical parameters, SI units. Defaults reproduce the paper's Section 5."""

    m: float = 9.0
    J: float = 5.0
    R: float = 0.2
    r: float = 0.05
    r_a: float = 1.6
    L_a: float = 0.0
    k_b: float = 0.019
    k_tau: float = 0.2639
    n_g: float = 10.0
    b_v: float = 30.0 * K_U1_DEFAULT
    b_w: float = 30.0 * K_U1_DEFAULT
    f_v: float = 4.0 * K_U1_DEFAULT
    f_w: float = 4.0 * K_U1_DEFAULT
    d_v: float = 0.1
    d_w: float = 0.1
    u_max: float = 0.0  # supply-voltage limit [V]; 0 = off
    h_max: float = 1e-3  # internal solver step [s] (benchmarks/plant_accuracy.py: 3.6e-11 m over 10 s)

    @property
    def k_u1(self) -> float:
        return self.n_g * self.k_tau / self.r_a

    @property
    def k_u2(self) -> float:
        return self.n_g * self.k_b * self.k_u1

    def validate(self) -> None:
        for name in ("m", "J", "R", "r", "r_a", "n_g", "k_tau", "h_max"):
            val = getattr(self, name)
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"plant parameter {name} must be > 0, got {val!r}")
        for name in ("L_a", "k_b", "b_v", "b_w", "f_v", "f_w", "u_max"):
            val = getattr(self, name)
            if not (math.isfinite(val) and val >= 0):
                raise ValueError(f"plant parameter {name} must be >= 0, got {val!r}")
        for name in ("d_v", "d_w"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"plant parameter {name} must be finite")
        lam_v, lam_w = self.decay_rates()
        for name, lam, mode in (("m", lam_v, "speed"), ("J", lam_w, "yaw-rate")):
            if not (math.isfinite(lam) and lam * self.h_max <= RK4_STABLE_HLAMBDA):
                raise ValueError(
                    f"plant parameter {name} {getattr(self, name):g} is too small for the solver step: the {mode} "
                    f"mode decays with time constant {1 / lam:.3g} s and RK4 is stable only for h_max <= "
                    f"{RK4_STABLE_HLAMBDA / lam:.3g} s (h_max = {self.h_max:g} s); raise {name} or lower h_max")

    def decay_rates(self) -> tuple[float, float]:
        """|eigenvalues| [1/s] of the linear part of the speed and yaw-rate dynamics that the
        RK4 substeps integrate (back-EMF through the quasi-static current, plus viscous friction):

            lambda_v = (2 n_g^2 k_tau k_b / (r_a r^2) + b_v) / m
            lambda_w = (2 R^2 n_g^2 k_tau k_b / (r_a r^2) + b_w) / J
        """
        emf = 2.0 * self.n_g ** 2 * self.k_tau * self.k_b / (self.r_a * self.r ** 2)
        try:
            return (emf + self.b_v) / self.m, (self.R ** 2 * emf + self.b_w) / self.J
        except (OverflowError, ZeroDivisionError):
            return math.inf, math.inf

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in fields(cls)]


def _sign(a: float) -> float:
    return 1.0 if a > 0.0 else (-1.0 if a < 0.0 else 0.0)


@dataclass
class PlantState:
    t: float = 0.0
    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0
    v: float = 0.0
    omega: float = 0.0
    i_R: float = 0.0  # a state only when L_a > 0
    i_L: float = 0.0


@dataclass
class ReferencePlant:
    """One robot. `step(u_R, u_L, dt)` advances by one communication step (inputs held)."""

    p: PlantParams = field(default_factory=PlantParams)
    s: PlantState = field(default_factory=PlantState)
    u_R: float = 0.0
    u_L: float = 0.0

    def __post_init__(self) -> None:
        self.p.validate()

    @classmethod
    def create(cls, params: PlantParams | None = None, *, x0=0.0, y0=0.0, theta0=0.0,
               v0=0.0, omega0=0.0, **overrides) -> "ReferencePlant":
        p = replace(params or PlantParams(), **overrides)
        plant = cls(p=p, s=PlantState(x=x0, y=y0, theta=theta0, v=v0, omega=omega0))
        # initial currents: quasi-static for zero voltage
        plant.s.i_R, plant.s.i_L = plant.quasi_static_currents(plant.s.v, plant.s.omega)
        return plant

    # -- algebra ----------------------------------------------------------
    def _u(self) -> tuple[float, float]:
        uR, uL = self.u_R, self.u_L
        if self.p.u_max > 0:
            lim = self.p.u_max
            uR = min(max(uR, -lim), lim)
            uL = min(max(uL, -lim), lim)
        return uR, uL

    def wheel_speeds(self, v: float, omega: float) -> tuple[float, float]:
        p = self.p
        return (v + p.R * omega) / p.r, (v - p.R * omega) / p.r

    def quasi_static_currents(self, v: float, omega: float) -> tuple[float, float]:
        p = self.p
        uR, uL = self._u()
        wR, wL = self.wheel_speeds(v, omega)
        g = p.k_b * p.n_g
        return (uR - g * wR) / p.r_a, (uL - g * wL) / p.r_a

    def accelerations(self, t: float, v: float, omega: float, iR: float, iL: float,
                      modes: tuple[float, float, bool, bool] | None = None) -> tuple[float, float]:
        """(v', omega') at time t; `modes` = (sv, sw, stuck_v, stuck_w) as `_modes` decides them
        (default: the modes at the state (v, omega) itself)."""
        sin_t, cos_t = math.sin(t), math.cos(t)
        if modes is None:
            modes = self._modes(sin_t, cos_t, v, omega, iR, iL)
        return self._accel(modes, sin_t, cos_t, v, omega, iR, iL)

    def forces_at_rest(self, sin_t: float, cos_t: float, iR: float, iL: float) -> tuple[float, float]:
        """Force and moment without friction at v = 0 / omega = 0 (what static friction must hold)."""
        p = self.p
        tR = p.n_g * p.k_tau * iR
        tL = p.n_g * p.k_tau * iL
        return (tR + tL) / p.r - p.d_v * sin_t, p.R * (tR - tL) / p.r - p.d_w * cos_t

    @staticmethod
    def _mode(speed: float, f: float, F: float) -> tuple[float, bool]:
        """(direction of the Coulomb force, stuck) of one speed at a segment start."""
        if not f > 0:
            return 0.0, False
        if speed > 0:
            return 1.0, False
        if speed < 0:
            return -1.0, False
        if F > f:
            return 1.0, False
        if F < -f:
            return -1.0, False
        return 0.0, True

    def _modes(self, sin_t, cos_t, v, omega, iR, iL):
        Fv, Mw = self.forces_at_rest(sin_t, cos_t, iR, iL)
        sv, stuck_v = self._mode(v, self.p.f_v, Fv)
        sw, stuck_w = self._mode(omega, self.p.f_w, Mw)
        return sv, sw, stuck_v, stuck_w

    # -- integration --------------------------------------------------------
    def step(self, u_R: float, u_L: float, dt: float) -> None:
        if not (math.isfinite(u_R) and math.isfinite(u_L)):
            raise ValueError("non-finite input voltage")
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"communication step must be > 0, got {dt!r}")
        self.u_R, self.u_L = float(u_R), float(u_L)
        n = max(1, math.ceil(dt / self.p.h_max - 1e-9))
        h = dt / n
        t0 = self.s.t
        for k in range(n):
            self._substep(t0 + k * h, h)
        self.s.t = t0 + dt

    def _begin_segment(self, t: float):
        """Modes and (L_a > 0) the current deviation e0 and its quasi-steady value ess at t."""
        p, s = self.p, self.s
        qR, qL = self.quasi_static_currents(s.v, s.omega)
        inductive = p.L_a > 0
        if (p.f_v > 0 and s.v == 0.0) or (p.f_w > 0 and s.omega == 0.0) or inductive:
            s_t, c_t = math.sin(t), math.cos(t)  # the force at rest matters only at speed 0
            iR, iL = (s.i_R, s.i_L) if inductive else (qR, qL)
            modes = self._modes(s_t, c_t, s.v, s.omega, iR, iL)
        else:
            modes = (0.0 if not p.f_v > 0 else math.copysign(1.0, s.v),
                     0.0 if not p.f_w > 0 else math.copysign(1.0, s.omega), False, False)
        e = None
        if inductive:
            tau_e = p.L_a / p.r_a
            eR0, eL0 = s.i_R - qR, s.i_L - qL
            # d i_qs / dt at the segment start, from the accelerations with the actual current
            vd, wd = self._accel(modes, s_t, c_t, s.v, s.omega, s.i_R, s.i_L)
            g = p.k_b * p.n_g / p.r_a
            dqR = -g * (vd + p.R * wd) / p.r
            dqL = -g * (vd - p.R * wd) / p.r
            e = (eR0, eL0, -tau_e * dqR, -tau_e * dqL)
        return (t, (s.x, s.y, s.theta, s.v, s.omega), modes, e)

    def _accel(self, modes, sin_t, cos_t, v, w, iR, iL):
        p = self.p
        sv, sw, stuck_v, stuck_w = modes
        tR = p.n_g * p.k_tau * iR
        tL = p.n_g * p.k_tau * iL
        vd = 0.0 if stuck_v else ((tR + tL) / p.r - p.b_v * v - p.f_v * sv - p.d_v * sin_t) / p.m
        wd = 0.0 if stuck_w else (p.R * (tR - tL) / p.r - p.b_w * w - p.f_w * sw - p.d_w * cos_t) / p.J
        return vd, wd

    def _rk4(self, seg, h: float):
        """One RK4 step of length h over the segment (its modes held): the end state, e(h), the
        currents and the forces at rest at the end (as model.c's rk4)."""
        p = self.p
        t, s0, modes, e = seg
        if e is not None:
            tau_e = p.L_a / p.r_a
            eR0, eL0, essR, essL = e
            # e(s) = ess + (e0 - ess) exp(-s / tau_e); its mean over [0, h] and its end value
            mean = -math.expm1(-h / tau_e) * tau_e / h
            decay = math.exp(-h / tau_e)
            ebR, ebL = essR + (eR0 - essR) * mean, essL + (eL0 - essL) * mean
            ehR, ehL = essR + (eR0 - essR) * decay, essL + (eL0 - essL) * decay
        else:
            ebR = ebL = ehR = ehL = 0.0
        t_mid, t_end = t + h / 2, t + h
        sn0, cs0 = math.sin(t), math.cos(t)
        snm, csm = math.sin(t_mid), math.cos(t_mid)
        sn1, cs1 = math.sin(t_end), math.cos(t_end)

        def deriv(sn, cs, th, v, w):
            qR, qL = self.quasi_static_currents(v, w)
            vd, wd = self._accel(modes, sn, cs, v, w, qR + ebR, qL + ebL)
            return v * math.cos(th), v * math.sin(th), w, vd, wd

        th, v, w = s0[2], s0[3], s0[4]
        k1 = deriv(sn0, cs0, th, v, w)
        k2 = deriv(snm, csm, th + h / 2 * k1[2], v + h / 2 * k1[3], w + h / 2 * k1[4])
        k3 = deriv(snm, csm, th + h / 2 * k2[2], v + h / 2 * k2[3], w + h / 2 * k2[4])
        k4 = deriv(sn1, cs1, th + h * k3[2], v + h * k3[3], w + h * k3[4])
        s1 = [s0[j] + h / 6 * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j]) for j in range(5)]
        iR, iL = self._end_currents(s1, ehR, ehL)
        Fv, Mw = self.forces_at_rest(sn1, cs1, iR, iL)
        return s1, (ehR, ehL), (iR, iL), (Fv, Mw)

    def _end_currents(self, s1, ehR, ehL):
        qR, qL = self.quasi_static_currents(s1[3], s1[4])
        return (qR + ehR, qL + ehL) if self.p.L_a > 0 else (qR, qL)

    def _phi(self, seg, end, j: int) -> float:
        """Event function of speed j (3: v, 4: omega), > 0 while the segment's mode holds."""
        sv, sw, stuck_v, stuck_w = seg[2]
        if j == 3:
            return self.p.f_v - abs(end[3][0]) if stuck_v else sv * end[0][3]
        return self.p.f_w - abs(end[3][1]) if stuck_w else sw * end[0][4]

    @staticmethod
    def _happened(seg, j: int, phi: float) -> bool:
        stuck = seg[2][2] if j == 3 else seg[2][3]
        return phi < 0 if stuck else phi <= 0

    def _locate(self, seg, h: float, j: int, phi_h: float) -> float:
        """First time in (0, h] of event j (Illinois on the RK4 step map; model.c's locate_event)."""
        sv, sw, stuck_v, stuck_w = seg[2]
        s0 = seg[1]
        if j == 3:
            fa = self.p.f_v if stuck_v else sv * s0[3]
        else:
            fa = self.p.f_w if stuck_w else sw * s0[4]
        a, b, fb, side = 0.0, h, phi_h, 0
        it = 0
        while it < EVENT_ITERATIONS and b - a > EVENT_TOLERANCE * h and fb != 0.0:
            x = (a * fb - b * fa) / (fb - fa) if fb != fa else a
            if not (a < x < b):
                x = 0.5 * (a + b)
            fx = self._phi(seg, self._rk4(seg, x), j)
            if self._happened(seg, j, fx):
                b, fb = x, fx
                if side == -1:
                    fa *= 0.5
                side = -1
            else:
                a, fa = x, fx
                if side == 1:
                    fb *= 0.5
                side = 1
            it += 1
        return b

    def _commit(self, s1, currents) -> None:
        s = self.s
        s.x, s.y, s.theta, s.v, s.omega = s1
        if self.p.L_a > 0:
            s.i_R, s.i_L = currents

    def _substep(self, t: float, h: float) -> None:
        """[t, t + h]: RK4 in the friction modes of its start, cut where a speed reaches 0 or a
        stuck speed breaks away (that speed set to exactly 0, the rest in the new modes)."""
        fv, fw = self.p.f_v > 0, self.p.f_w > 0
        events = 0
        while h > 0:
            seg = self._begin_segment(t)
            end = self._rk4(seg, h)
            tau, hit = h, False
            if events < MAX_EVENTS:
                for j, on in ((3, fv), (4, fw)):
                    if not on:
                        continue
                    phi = self._phi(seg, end, j)
                    if not self._happened(seg, j, phi):
                        continue
                    tj = self._locate(seg, h, j, phi)
                    if not hit or tj < tau:
                        tau = tj
                    hit = True
            if not hit:
                self._commit(end[0], end[2])
                return
            if tau < h:
                end = self._rk4(seg, tau)
            s1 = end[0]
            for j, on in ((3, fv), (4, fw)):
                stuck = seg[2][2] if j == 3 else seg[2][3]
                if on and not stuck and self._happened(seg, j, self._phi(seg, end, j)):
                    s1[j] = 0.0
            self._commit(s1, self._end_currents(s1, *end[1]))
            events += 1
            t += tau
            h -= tau

    # -- outputs --------------------------------------------------------------
    def currents(self) -> tuple[float, float]:
        if self.p.L_a > 0:
            return self.s.i_R, self.s.i_L
        return self.quasi_static_currents(self.s.v, self.s.omega)

    def outputs(self) -> dict[str, float]:
        s = self.s
        wR, wL = self.wheel_speeds(s.v, s.omega)
        iR, iL = self.currents()
        return {"x": s.x, "y": s.y, "theta": s.theta, "v": s.v, "omega": s.omega,
                "omega_R": wR, "omega_L": wL, "i_R": iR, "i_L": iL}


OUTPUT_NAMES = ("x", "y", "theta", "v", "omega", "omega_R", "omega_L", "i_R", "i_L")
INPUT_NAMES = ("u_R", "u_L")
