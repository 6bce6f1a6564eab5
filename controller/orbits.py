"""NN-input orbits of reference trajectories and the distances between them.

Under perfect tracking (z1 = z2 = 0, z3 = 0, x1e = 0, the measured chained state and velocity equal
the desired ones, varrho = xi_d') the controller's six NN inputs (adaptive.py, fast.py)

    X = [xi_v1, xi_v2, xi_v1', xi_v2', x2 xi1, x3]

reduce to the reference alone, independently of the gains (kinematics.kinematic_laws with every
error zero: alpha = x2d, xi_v = xi_d, xi_v' = xi_d'):

    X_d(t) = [omega_d, xi2d, omega_d', xi2d', x2d omega_d, x3d]

Over one period this is a closed curve in R^6, the trajectory's NN-input orbit: the region of the
RBF lattice where that robot learns. The chained coordinates are invariant under a rotation of the
plane about the origin, so two trajectories that differ by such a rotation (the paper's ellipses
(0.8, 1) and (1, 0.8)) have the same orbit, traversed with a shift in time.

Distances are measured in units of the RBF grid spacing per dimension ((hi - lo)/(n - 1); the width
b where n = 1): there a distance below about 0.5 means "the same neurons fire". For two orbits A
and B (time-uniform samples, so a point's weight is the time the robot spends there):

- `directed(A, B)`: for each point of A, its distance to the closed polyline through B;
- `mean_distance`: the symmetric mean, (mean directed(A, B) + mean directed(B, A)) / 2;
- `hausdorff`: max(max directed(A, B), max directed(B, A));
- `overlap(A, B, eps)`: the share of A's time within eps of B.

`box_excursion` says how far an orbit leaves the RBF box (in spacings; 0 inside).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .params import RBFSpec
from .trajectory import (REF_DXI1, REF_DXI2, REF_X2, REF_X3, REF_XI1, REF_XI2, Trajectory, chained_many)

NN_INPUTS = ("xi_v1", "xi_v2", "xi_v1'", "xi_v2'", "x2 xi1", "x3")
DEFAULT_SAMPLES = 1024
OVERLAP_EPS = 0.5  # grid spacings: closer than half a spacing, the nearest centre is the same


def nn_inputs_from_reference(ref: np.ndarray) -> np.ndarray:
    """X_d from chained reference vectors (rows in the trajectory.REF_* layout): shape (n, 6)."""
    ref = np.atleast_2d(ref)
    w = ref[:, REF_XI1]
    return np.stack([w, ref[:, REF_XI2], ref[:, REF_DXI1], ref[:, REF_DXI2], ref[:, REF_X2] * w, ref[:, REF_X3]],
                    axis=1)


def nn_orbit(traj: Trajectory, n: int = DEFAULT_SAMPLES, period: float | None = None) -> np.ndarray:
    """The NN-input orbit under perfect tracking: X_d at n times evenly spread over one period, (n, 6)."""
    T = float(period if period is not None else getattr(traj, "period"))
    t = np.arange(int(n)) * (T / int(n))
    return nn_inputs_from_reference(chained_many(traj, t))


def grid_spacing(rbf: RBFSpec) -> np.ndarray:
    """Spacing of the RBF lattice per dimension; the width b for a dimension with a single centre."""
    lo, hi, n = (np.asarray(v, dtype=float) for v in (rbf.lo, rbf.hi, rbf.n))
    sp = np.where(n > 1, (hi - lo) / np.maximum(n - 1, 1), rbf.width)
    return np.where(sp > 0, sp, rbf.width)


def normalise(X: np.ndarray, rbf: RBFSpec) -> np.ndarray:
    """Orbit points in grid spacings (divided per dimension by `grid_spacing`)."""
    return np.asarray(X, dtype=float) / grid_spacing(rbf)


def directed(A: np.ndarray, B: np.ndarray, *, closed: bool = True, chunk: int = 256) -> np.ndarray:
    """Distance of every point of A (n, d) to the polyline through B (m, d), closed by default."""
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    P0 = B
    P1 = np.roll(B, -1, axis=0) if closed else B[1:]
    if not closed:
        P0 = B[:-1]
    if len(P0) == 0:  # a single point
        P0 = P1 = B
    seg = P1 - P0  # (m, d)
    L2 = (seg * seg).sum(axis=1)
    safe = np.where(L2 > 0, L2, 1.0)
    out = np.empty(len(A))
    for i in range(0, len(A), chunk):
        a = A[i:i + chunk]  # (c, d)
        rel = a[:, None, :] - P0[None, :, :]  # (c, m, d)
        u = np.clip((rel * seg[None]).sum(axis=2) / safe, 0.0, 1.0)
        u = np.where(L2 > 0, u, 0.0)
        diff = rel - u[..., None] * seg[None]
        out[i:i + chunk] = np.sqrt((diff * diff).sum(axis=2).min(axis=1))
    return out


def distances(A: np.ndarray, B: np.ndarray, rbf: RBFSpec, eps: float = OVERLAP_EPS) -> dict:
    """Symmetric mean distance, Hausdorff distance and both overlaps of two orbits (grid spacings)."""
    a, b = normalise(A, rbf), normalise(B, rbf)
    dab, dba = directed(a, b), directed(b, a)
    return {"mean": 0.5 * (float(dab.mean()) + float(dba.mean())),
            "hausdorff": max(float(dab.max()), float(dba.max())),
            "overlap_ab": float((dab <= eps).mean()), "overlap_ba": float((dba <= eps).mean())}


def distance_table(orbits: dict[str, np.ndarray], rbf: RBFSpec, eps: float = OVERLAP_EPS) -> dict:
    """`distances` for every pair of named orbits: {(name_i, name_j): {...}} for i < j."""
    names = list(orbits)
    return {(p, q): distances(orbits[p], orbits[q], rbf, eps) for i, p in enumerate(names) for q in names[i + 1:]}


def box_excursion(X: np.ndarray, rbf: RBFSpec) -> np.ndarray:
    """Per dimension, how far the orbit leaves the RBF box [lo, hi], in grid spacings (0 = inside)."""
    X = np.asarray(X, dtype=float)
    lo, hi = np.asarray(rbf.lo, dtype=float), np.asarray(rbf.hi, dtype=float)
    out = np.maximum(np.maximum(lo - X, X - hi), 0.0).max(axis=0)
    return out / grid_spacing(rbf)


def run_orbits(run_dir: str | Path) -> np.ndarray:
    """The sampled NN inputs of a run directory's orbits.npz (last 10 % of the run): (robots, n, 6)."""
    with np.load(Path(run_dir) / "orbits.npz", allow_pickle=False) as z:
        return np.asarray(z["X"], dtype=float)
