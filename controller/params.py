"""Controller constants. Paper values are the defaults; docs/errata.md gives the ones the paper omits."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RBFSpec:
    """Lattice of Gaussian centres on a box (paper Section 5: 4x5x3x4x3x3 = 2160 centres)."""

    lo: tuple[float, ...] = (-1.5, -2.0, 0.0, -1.5, -1.0, 0.0)
    hi: tuple[float, ...] = (1.5, 2.0, 2.0, 1.5, 1.0, 2.0)
    n: tuple[int, ...] = (4, 5, 3, 4, 3, 3)
    width: float = 1.4  # b in exp(-|X - c|^2 / b^2)

    @property
    def size(self) -> int:
        out = 1
        for k in self.n:
            out *= int(k)
        return out


@dataclass(frozen=True)
class ControllerParams:
    # kinematic BLF laws (22), (23), (25)
    k1: float = 1.3
    k2: float = 1.5
    k3: float = 1.5
    # error bounds l_e1, l_e2, l_e31, l_e32 (the controller needs the error bounds: docs/errata.md T2)
    l_e: tuple[float, float, float, float] = (0.35, 0.35, 1.5, 1.2)
    # dynamic law (37)
    k41: float = 2.0
    k42: float = 2.0
    Kv: tuple[float, float] = (60.0, 60.0)
    k_s: float = 0.5  # robust gain (must exceed |tau~| <= 0.12: docs/errata.md K2)
    eps_pinv: float = 1e-3  # regularisation of (z3^T)^+ = z3 / (|z3|^2 + eps^2)
    # weight law (39): W' = gamma_w Phi z3^T - rho sum_j a_ij (W_i - W_j)
    gamma_w: float = 300.0
    rho: float = 2.0
    # beta law ((41) corrected, docs/errata.md C6): beta' = Proj(-Gamma_beta U^T Lambda z3)
    gamma_beta: tuple[float, float] = (0.05, 0.01)
    beta_box: tuple[float, float] = (0.5, 2.0)  # projection box, multiples of the nominal beta
    nominal_r: float = 0.05  # nominal wheel radius for beta(0) = [1/r, R/r]
    nominal_R: float = 0.2
    freeze_beta: bool = False
    # varrho = measured xi' : backward difference, low-pass filtered with this time constant (0 = off)
    varrho_tau: float = 0.01
    rbf: RBFSpec = RBFSpec()
