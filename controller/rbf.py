"""Lattice Gaussian RBF network: phi_k(X) = exp(-|X - c_k|^2 / b^2), centres on a regular grid.

On a lattice the Gaussian factorises: phi_k = prod_d exp(-(X_d - c_{k,d})^2 / b^2), so the 2160
activations are the outer product of six short vectors (22 exponentials instead of 2160).
Centres are ordered C-style over the dimensions (last dimension fastest).
"""
from __future__ import annotations

import numpy as np

from .params import RBFSpec


class RBFNetwork:
    def __init__(self, spec: RBFSpec = RBFSpec()):
        if not (len(spec.lo) == len(spec.hi) == len(spec.n)):
            raise ValueError("rbf: lo, hi and n must have the same length")
        if spec.width <= 0:
            raise ValueError("rbf.width must be > 0")
        if any(int(k) < 1 for k in spec.n):
            raise ValueError("rbf.n entries must be >= 1")
        self.spec = spec
        self.dim = len(spec.n)
        self.axes = [np.linspace(lo, hi, int(n)) if int(n) > 1 else np.array([(lo + hi) / 2.0])
                     for lo, hi, n in zip(spec.lo, spec.hi, spec.n)]
        self.size = spec.size
        self.inv_b2 = 1.0 / (spec.width * spec.width)

    def centres(self) -> np.ndarray:
        """(N, dim) array of all centres, in the network's order."""
        grids = np.meshgrid(*self.axes, indexing="ij")
        return np.stack([g.ravel() for g in grids], axis=1)

    def phi(self, X) -> np.ndarray:
        """Activations (N,) via the lattice factorisation."""
        X = np.asarray(X, dtype=float)
        out = np.exp(-((X[0] - self.axes[0]) ** 2) * self.inv_b2)
        for d in range(1, self.dim):
            g = np.exp(-((X[d] - self.axes[d]) ** 2) * self.inv_b2)
            out = np.multiply.outer(out, g).ravel()
        return out

    def phi_direct(self, X) -> np.ndarray:
        """Activations by the direct sum over all centres (reference for tests)."""
        X = np.asarray(X, dtype=float)
        d2 = ((self.centres() - X[None, :]) ** 2).sum(axis=1)
        return np.exp(-d2 * self.inv_b2)

    def __call__(self, W: np.ndarray, X) -> np.ndarray:
        """Network output W^T Phi(X), shape (W.shape[1],)."""
        return self.phi(X) @ W
