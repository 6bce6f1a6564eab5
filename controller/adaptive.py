"""Adaptive NN controller (37) with the cooperative weight law (39) and the corrected beta law.

Per control step, from the measured pose and velocity (corrected as in docs/errata.md, C4-C7):

    z3 = xi_v - xi,  X = [xi_v1, xi_v2, xi_v1', xi_v2', x3', x3],  f^ = W^T Phi(X)
    s  = z31 (xi_v1' - varrho1)/(l31^2 - z31^2) + z32 (xi_v2' - varrho2)/(l32^2 - z32^2)
         + k41 z31^2/(l31^2 - z31^2) + k42 z32^2/(l32^2 - z32^2)
    tau = f^ + Kv z3 + k_s sign(z3) + z3 / (|z3|^2 + eps^2) * s
    u  = B1^-1 tau,  B1 = Lambda B(beta^),  B(beta) = [[b1, b1], [b2, -b2]]
    W' = gamma_w Phi z3^T - rho sum_j a_ij (W - W_j)     (39); rho = 0 is (40)
    beta' = Proj(-Gamma_beta U^T Lambda z3),  U = diag(u1 + u2, u1 - u2)   (Lemma 5 projection)

varrho (the actual chained acceleration, not measurable) is the backward difference of the
measured xi over the control period, low-pass filtered with time constant varrho_tau.
Weights and beta are integrated with explicit Euler over the control period.

Two backends compute the same step: "numpy" (readable, built from kinematics.py and rbf.py)
and "numba" (one compiled kernel, controller/fast.py). Tests compare them.

Neighbours' weights arrive whenever the bus delivers them (`set_neighbour`); the consensus sum
uses the latest array of each present neighbour, however old.
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from .kinematics import chained_state, chained_velocity, kinematic_laws
from .params import ControllerParams
from .rbf import RBFNetwork
from .trajectory import Trajectory

# the telemetry layout and the barrier exception are shared with the numba kernel (fast.py)
from .telemetry import (TEL_B1, TEL_B2, TEL_BETA, TEL_DXV, TEL_DXV1, TEL_DXV2, TEL_FH1, TEL_FH2,  # noqa: E402,F401
                        TEL_FHAT, TEL_R1, TEL_R2, TEL_R31, TEL_R32, TEL_RATIO, TEL_SIZE, TEL_U, TEL_UL, TEL_UR,
                        TEL_VR1, TEL_VR2, TEL_X, TEL_X0, TEL_X1, TEL_X1E, TEL_X2, TEL_X3, TEL_X4, TEL_X5, TEL_XI,
                        TEL_XI1, TEL_XI2, TEL_XV, TEL_XV1, TEL_XV2, TEL_Z, TEL_Z1, TEL_Z2, TEL_Z31, TEL_Z32,
                        BarrierViolation)


def _sign(a: float) -> float:
    return 1.0 if a > 0 else (-1.0 if a < 0 else 0.0)


class AdaptiveController:
    """One robot's controller. `learn=False` with W = W-bar is the static learned controller (58)."""

    def __init__(self, params: ControllerParams, trajectory: Trajectory, dt: float, *,
                 neighbours: Mapping[int, float] | None = None, W0: np.ndarray | None = None,
                 learn: bool = True, backend: str = "numba"):
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"control period must be > 0, got {dt!r}")
        if backend not in ("numba", "numpy"):
            raise ValueError(f"unknown backend {backend!r}")
        self.p = params
        self.traj = trajectory
        self.dt = float(dt)
        self.rbf = RBFNetwork(params.rbf)
        self.learn = bool(learn)
        self.backend = backend
        N = self.rbf.size
        if W0 is None:
            self.W = np.zeros((N, 2))
        else:
            W0 = np.asarray(W0, dtype=float)
            if W0.shape != (N, 2):
                raise ValueError(f"initial weights must have shape {(N, 2)}, got {W0.shape}")
            if not np.all(np.isfinite(W0)):
                raise ValueError("initial weights contain non-finite values")
            self.W = W0.copy()
        self.beta_nom = np.array([1.0 / params.nominal_r, params.nominal_R / params.nominal_r])
        self.beta = self.beta_nom.copy()
        self.beta_lo = params.beta_box[0] * self.beta_nom
        self.beta_hi = params.beta_box[1] * self.beta_nom
        self.a = {int(j): float(a) for j, a in (neighbours or {}).items() if a != 0}
        self.nbr: dict[int, np.ndarray] = {}
        self.nbr_sum = np.zeros((N, 2))  # sum_j a_ij W_j over present neighbours
        self.a_sum = 0.0
        self.xi_prev = np.zeros(2)
        self.varrho = np.zeros(2)
        self.k = 0  # steps taken
        self.tel = np.zeros(TEL_SIZE)
        self._fast = None
        if backend == "numba":
            from . import fast  # deferred: numba costs ~0.5 s to import; fast.py does not import this module
            self._fast = fast.Kernel(self)

    # -- consensus input --------------------------------------------------------
    def set_neighbour(self, j: int, Wj: np.ndarray) -> None:
        """Latest weights of neighbour j (whatever the bus delivered, possibly old)."""
        if j not in self.a:
            raise KeyError(f"robot {j} is not a graph neighbour")
        Wj = np.asarray(Wj, dtype=float)
        if Wj.shape != self.W.shape or not np.all(np.isfinite(Wj)):
            raise ValueError(f"neighbour {j}: weights must be finite with shape {self.W.shape}")
        self.nbr[j] = Wj.copy()
        self._recompute_neighbour_sum()

    def drop_neighbour(self, j: int) -> None:
        if self.nbr.pop(j, None) is not None:
            self._recompute_neighbour_sum()

    def _recompute_neighbour_sum(self) -> None:
        self.nbr_sum[:] = 0.0
        self.a_sum = 0.0
        for j, Wj in self.nbr.items():
            self.nbr_sum += self.a[j] * Wj
            self.a_sum += self.a[j]

    # -- the control step -----------------------------------------------------------
    def step(self, t: float, pose, vel) -> tuple[float, float]:
        """One control step at time t from measured pose (x, y, theta) and velocity (v, omega).

        Returns the voltages (u_R, u_L); telemetry is in self.tel (TEL_* layout).
        Raises BarrierViolation if an error has reached its barrier: W, beta^ and the step count
        are then unchanged (the velocity filter has taken the measurement), and of tel only z and
        |z|/l_e are this step's: the errors computed up to the one that reached its barrier (its
        ratio >= 1), NaN beyond it (not computed: the laws are undefined past a barrier); the
        rest of tel is the last completed step's.
        """
        if self._fast is not None:
            return self._fast.step(t, pose, vel)
        return self._step_numpy(t, pose, vel)

    def _step_numpy(self, t: float, pose, vel) -> tuple[float, float]:
        p, tel = self.p, self.tel
        xc = chained_state(*pose)
        xi = np.array(chained_velocity(xc[2], vel[0], vel[1]))
        if self.k > 0:
            raw = (xi - self.xi_prev) / self.dt
            if p.varrho_tau > 0:
                self.varrho += (self.dt / (p.varrho_tau + self.dt)) * (raw - self.varrho)
            else:
                self.varrho[:] = raw
        self.xi_prev[:] = xi
        ref = self.traj.chained(t)
        l1, l2, l31, l32 = p.l_e
        z1 = ref[2] - xc[2]
        nan = math.nan
        if abs(z1) >= l1:
            self._barrier_tel(z1, nan, nan, nan)
            raise BarrierViolation(f"|z1| = {abs(z1):.4g} reached its barrier l_e1 = {l1}")
        kin = kinematic_laws(p, ref, xc, xi, self.varrho)
        if abs(kin.z2) >= l2:
            self._barrier_tel(z1, kin.z2, nan, nan)
            raise BarrierViolation(f"|z2| = {abs(kin.z2):.4g} reached its barrier l_e2 = {l2}")
        z3 = kin.xi_v - xi
        if abs(z3[0]) >= l31 or abs(z3[1]) >= l32:
            self._barrier_tel(z1, kin.z2, z3[0], z3[1])
            raise BarrierViolation(f"z3 = {z3} reached its barrier ({l31}, {l32})")
        x3 = xc[2]
        X = np.array([kin.xi_v[0], kin.xi_v[1], kin.dxi_v[0], kin.dxi_v[1], xc[1] * xi[0], x3])
        phi = self.rbf.phi(X)
        fhat = phi @ self.W
        D1 = l31 * l31 - z3[0] * z3[0]
        D2 = l32 * l32 - z3[1] * z3[1]
        s = (z3[0] * (kin.dxi_v[0] - self.varrho[0]) / D1 + z3[1] * (kin.dxi_v[1] - self.varrho[1]) / D2
             + p.k41 * z3[0] ** 2 / D1 + p.k42 * z3[1] ** 2 / D2)
        pinv = z3 / (z3 @ z3 + p.eps_pinv ** 2)
        tau = (fhat + np.array(p.Kv) * z3 + p.k_s * np.array([_sign(z3[0]), _sign(z3[1])]) + pinv * s)
        # B1 = Lambda B(beta): Lambda^-1 = [[0, 1], [1, -x3]]
        w1 = tau[1]
        w2 = tau[0] - x3 * tau[1]
        sp, sm = w1 / self.beta[0], w2 / self.beta[1]  # u1 + u2, u1 - u2
        uR, uL = 0.5 * (sp + sm), 0.5 * (sp - sm)
        if self.learn:
            self.W += self.dt * (p.gamma_w * np.outer(phi, z3) - p.rho * (self.a_sum * self.W - self.nbr_sum))
        if not p.freeze_beta:
            lz = np.array([x3 * z3[0] + z3[1], z3[0]])  # Lambda z3
            rate = -np.array(p.gamma_beta) * np.array([sp, sm]) * lz
            for i in range(2):
                if (self.beta[i] <= self.beta_lo[i] and rate[i] < 0) or (self.beta[i] >= self.beta_hi[i] and rate[i] > 0):
                    rate[i] = 0.0
            self.beta[:] = np.clip(self.beta + self.dt * rate, self.beta_lo, self.beta_hi)
        self.k += 1
        tel[TEL_Z1], tel[TEL_Z2], tel[TEL_Z31], tel[TEL_Z32] = z1, kin.z2, z3[0], z3[1]
        tel[TEL_R1], tel[TEL_R2] = abs(z1) / l1, abs(kin.z2) / l2
        tel[TEL_R31], tel[TEL_R32] = abs(z3[0]) / l31, abs(z3[1]) / l32
        tel[TEL_FHAT] = fhat
        tel[TEL_UR], tel[TEL_UL] = uR, uL
        tel[TEL_X] = X
        tel[TEL_XV] = kin.xi_v
        tel[TEL_DXV] = kin.dxi_v
        tel[TEL_XI] = xi
        tel[TEL_VR1], tel[TEL_VR2] = self.varrho
        tel[TEL_BETA] = self.beta
        tel[TEL_X1E] = kin.x1e
        return uR, uL

    def _barrier_tel(self, z1: float, z2: float, z31: float, z32: float) -> None:
        """A step stopped at a barrier: its errors into tel's z and |z|/l_e (NaN: not computed), nothing else."""
        tel = self.tel
        l1, l2, l31, l32 = self.p.l_e
        tel[TEL_Z1], tel[TEL_Z2], tel[TEL_Z31], tel[TEL_Z32] = z1, z2, z31, z32
        tel[TEL_R1], tel[TEL_R2] = abs(z1) / l1, abs(z2) / l2
        tel[TEL_R31], tel[TEL_R32] = abs(z31) / l31, abs(z32) / l32

    # -- helpers -------------------------------------------------------------------
    def w_norm(self) -> np.ndarray:
        return np.sqrt((self.W * self.W).sum(axis=0))

    def state_arrays(self) -> dict[str, np.ndarray]:
        """Everything that evolves, for checkpoints (numpy arrays, no pickle)."""
        return {"W": self.W.copy(), "beta": self.beta.copy(), "xi_prev": self.xi_prev.copy(),
                "varrho": self.varrho.copy(), "k": np.array(self.k)}

    def load_state_arrays(self, d: Mapping[str, np.ndarray]) -> None:
        self.W[:] = d["W"]
        self.beta[:] = d["beta"]
        self.xi_prev[:] = d["xi_prev"]
        self.varrho[:] = d["varrho"]
        self.k = int(d["k"])
