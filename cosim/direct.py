"""Direct closed loop: the controllers and the Python plant reference called directly, no FMU, no bus.

The baseline for the co-simulation benchmark's overhead ratio and the controller library's
closed-loop tests. Neighbour weights are folded in every `exchange_every` steps (1 = ideal,
continuous consensus).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from wmr_cosim.controller import AdaptiveController, ControllerParams, pose_from_chained
from wmr_cosim.controller.trajectory import Trajectory
from wmr_cosim.plant_fmus import PlantParams, ReferencePlant
from wmr_cosim.timebase import steps


@dataclass
class DirectResult:
    t: np.ndarray  # (T,)
    pos_err: np.ndarray  # (R, T) distance to the reference point [m]
    z_ratio_max: np.ndarray  # (R, 4) max |z|/l_e over the run
    u_peak: np.ndarray  # (R,)
    W: list[np.ndarray]  # final weights
    beta: list[np.ndarray]
    beta_min: np.ndarray  # (R, 2) min/max of beta over the run
    beta_max: np.ndarray

    def pos_rms(self, t1: float, t2: float) -> np.ndarray:
        sel = (self.t >= t1) & (self.t <= t2)
        return np.sqrt(np.mean(self.pos_err[:, sel] ** 2, axis=1))

    def consensus_spread(self) -> float:
        Ws = self.W
        mean_norm = float(np.mean([np.linalg.norm(W) for W in Ws]))
        worst = max(np.linalg.norm(Ws[i] - Ws[j]) for i in range(len(Ws)) for j in range(len(Ws)))
        return float(worst / mean_norm) if mean_norm > 0 else 0.0


def direct_closed_loop(params: ControllerParams, trajectories: list[Trajectory], x0s: list, adjacency,
                       dt: float, duration: float, *, plant: PlantParams | None = None, backend: str = "numba",
                       exchange_every: int = 1, W0: list | None = None, learn: bool = True,
                       on_step=None) -> DirectResult:
    A = np.asarray(adjacency, dtype=float)
    R = len(trajectories)
    plant = plant or PlantParams(h_max=dt)
    ctrls, plants = [], []
    for i in range(R):
        nbrs = {j: A[i, j] for j in range(R) if A[i, j] != 0}
        ctrls.append(AdaptiveController(params, trajectories[i], dt, neighbours=nbrs, backend=backend,
                                        W0=None if W0 is None else W0[i], learn=learn))
        x, y, th = pose_from_chained(*x0s[i])
        plants.append(ReferencePlant.create(plant, x0=x, y0=y, theta0=th))
    n = steps(duration, dt)
    t_arr = np.arange(n) * dt
    err = np.zeros((R, n))
    zmax = np.zeros((R, 4))
    upk = np.zeros(R)
    bmin = np.full((R, 2), np.inf)
    bmax = np.full((R, 2), -np.inf)
    us = [(0.0, 0.0)] * R
    for k in range(n):
        t = k * dt
        for i in range(R):
            s = plants[i].s
            c = ctrls[i]
            us[i] = c.step(t, (s.x, s.y, s.theta), (s.v, s.omega))
            xd, yd = trajectories[i].position(t)
            err[i, k] = math.hypot(s.x - xd, s.y - yd)
            np.maximum(zmax[i], c.tel[4:8], out=zmax[i])
            upk[i] = max(upk[i], abs(us[i][0]), abs(us[i][1]))
            np.minimum(bmin[i], c.beta, out=bmin[i])
            np.maximum(bmax[i], c.beta, out=bmax[i])
        if R > 1 and k % exchange_every == 0:
            for i in range(R):
                for j in ctrls[i].a:
                    ctrls[i].set_neighbour(j, ctrls[j].W)
        if on_step is not None:
            on_step(k, ctrls, plants)
        for i in range(R):
            plants[i].step(us[i][0], us[i][1], dt)
    return DirectResult(t=t_arr, pos_err=err, z_ratio_max=zmax, u_peak=upk, W=[c.W.copy() for c in ctrls],
                        beta=[c.beta.copy() for c in ctrls], beta_min=bmin, beta_max=bmax)


PAPER_TRAJECTORIES = ((0.8, 1.0), (1.0, 0.8), (1.2, 1.0))
PAPER_X0 = ((math.pi / 2, 0.0, 1.0), (math.pi / 2, 0.0, 1.2), (math.pi / 2, 0.0, 1.4))
PAPER_ADJACENCY = ((0, 1, 0), (1, 0, 1), (0, 1, 0))
