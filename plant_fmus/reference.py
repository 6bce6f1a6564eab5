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

Integration: the communication step is cut into n = ceil(dt / h_max) equal substeps;
each substep is one classical RK4 step of the mechanical state (x, y, theta, v, omega).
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

    def accelerations(self, t: float, v: float, omega: float, iR: float, iL: float) -> tuple[float, float]:
        p = self.p
        tR = p.n_g * p.k_tau * iR
        tL = p.n_g * p.k_tau * iL
        vdot = ((tR + tL) / p.r - p.b_v * v - p.f_v * _sign(v) - p.d_v * math.sin(t)) / p.m
        wdot = (p.R * (tR - tL) / p.r - p.b_w * omega - p.f_w * _sign(omega) - p.d_w * math.cos(t)) / p.J
        return vdot, wdot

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

    def _substep(self, t: float, h: float) -> None:
        p, s = self.p, self.s
        La = p.L_a
        if La > 0:
            tau_e = La / p.r_a
            qR, qL = self.quasi_static_currents(s.v, s.omega)
            eR0, eL0 = s.i_R - qR, s.i_L - qL
            # d i_qs / dt at the substep start, from the accelerations with the actual current
            vd, wd = self.accelerations(t, s.v, s.omega, s.i_R, s.i_L)
            g = p.k_b * p.n_g / p.r_a
            dqR = -g * (vd + p.R * wd) / p.r
            dqL = -g * (vd - p.R * wd) / p.r
            essR, essL = -tau_e * dqR, -tau_e * dqL
            # e(s) = ess + (e0 - ess) exp(-s / tau_e); its mean over [0, h] and its end value
            mean = -math.expm1(-h / tau_e) * tau_e / h
            decay = math.exp(-h / tau_e)
            ebR, ebL = essR + (eR0 - essR) * mean, essL + (eL0 - essL) * mean
            ehR, ehL = essR + (eR0 - essR) * decay, essL + (eL0 - essL) * decay
        else:
            ebR = ebL = ehR = ehL = 0.0

        def deriv(sub: float, th: float, v: float, w: float):
            qR, qL = self.quasi_static_currents(v, w)
            vd, wd = self.accelerations(t + sub, v, w, qR + ebR, qL + ebL)
            return v * math.cos(th), v * math.sin(th), w, vd, wd

        th, v, w = s.theta, s.v, s.omega
        k1 = deriv(0.0, th, v, w)
        k2 = deriv(h / 2, th + h / 2 * k1[2], v + h / 2 * k1[3], w + h / 2 * k1[4])
        k3 = deriv(h / 2, th + h / 2 * k2[2], v + h / 2 * k2[3], w + h / 2 * k2[4])
        k4 = deriv(h, th + h * k3[2], v + h * k3[3], w + h * k3[4])
        s.x += h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        s.y += h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        s.theta += h / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        s.v += h / 6 * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3])
        s.omega += h / 6 * (k1[4] + 2 * k2[4] + 2 * k3[4] + k4[4])
        if La > 0:
            qR, qL = self.quasi_static_currents(s.v, s.omega)
            s.i_R, s.i_L = qR + ehR, qL + ehL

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
