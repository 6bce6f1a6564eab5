"""Evaluation oracle: the true unknown dynamics f(X) of (31), for metrics only.

    f = M1 xi_v' + C1 xi_v + X1 xi + F1        (G1 = 0)

with the matrices of (61) in the units of (8) (forces divided by k_u1 = n_g k_tau / r_a):

    M1 = [[m x3^2 + J, m x3], [m x3, m]] / k_u1
    C1 = [[m x3 x3', 0], [m x3', 0]] / k_u1
    X1 = 2 k_u2 / (k_u1 r^2) [[x3^2 + R^2, x3], [x3, 1]],  k_u2 = n_g k_b k_u1
    F1 = Lambda^T F,  F = [b_v v + f_v sign v, b_w omega + f_w sign omega] / k_u1

evaluated with the measured xi and the controller's xi_v, xi_v' and the PLANT's parameters
(docs/errata.md C3). Never used inside the controller: it knows the plant. `plant` is any object with
the attributes m, J, R, r, r_a, k_b, k_tau, n_g, b_v, b_w, f_v, f_w (plant_fmus.PlantParams).
"""
from __future__ import annotations

import numpy as np

from .telemetry import TEL_DXV, TEL_X, TEL_XI, TEL_XV


def _sign(a):
    return np.sign(a)


def chained_matrices(plant, x3: float, dx3: float):
    """(M1, C1, X1) of (61) in the units of (8)."""
    ku1 = plant.n_g * plant.k_tau / plant.r_a
    ku2 = plant.n_g * plant.k_b * ku1
    m, J, R, r = plant.m, plant.J, plant.R, plant.r
    M1 = np.array([[m * x3 * x3 + J, m * x3], [m * x3, m]]) / ku1
    C1 = np.array([[m * x3 * dx3, 0.0], [m * dx3, 0.0]]) / ku1
    X1 = 2.0 * ku2 / (ku1 * r * r) * np.array([[x3 * x3 + R * R, x3], [x3, 1.0]])
    return M1, C1, X1


def friction_chained(plant, x3: float, v: float, omega: float) -> np.ndarray:
    ku1 = plant.n_g * plant.k_tau / plant.r_a
    F = np.array([plant.b_v * v + plant.f_v * _sign(v), plant.b_w * omega + plant.f_w * _sign(omega)]) / ku1
    return np.array([x3 * F[0] + F[1], F[0]])


def true_f(plant, x3: float, dx3: float, xi, xi_v, dxi_v, v: float, omega: float) -> np.ndarray:
    M1, C1, X1 = chained_matrices(plant, x3, dx3)
    return (M1 @ np.asarray(dxi_v) + C1 @ np.asarray(xi_v) + X1 @ np.asarray(xi)
            + friction_chained(plant, x3, v, omega))


def true_f_scalar(plant, x3: float, dx3: float, xi1: float, xi2: float, xv1: float, xv2: float,
                  dxv1: float, dxv2: float, v: float, omega: float) -> tuple[float, float]:
    """true_f in plain float arithmetic (the same formula; cheap enough to call every record)."""
    ku1 = plant.n_g * plant.k_tau / plant.r_a
    m, J, R, r = plant.m, plant.J, plant.R, plant.r
    c = 2.0 * plant.n_g * plant.k_b / (r * r)  # 2 k_u2 / (k_u1 r^2)
    sv = 1.0 if v > 0 else (-1.0 if v < 0 else 0.0)
    sw = 1.0 if omega > 0 else (-1.0 if omega < 0 else 0.0)
    Fv = (plant.b_v * v + plant.f_v * sv) / ku1
    Fw = (plant.b_w * omega + plant.f_w * sw) / ku1
    f1 = ((m * x3 * x3 + J) * dxv1 + m * x3 * dxv2 + m * x3 * dx3 * xv1) / ku1 \
        + c * ((x3 * x3 + R * R) * xi1 + x3 * xi2) + x3 * Fv + Fw
    f2 = (m * x3 * dxv1 + m * dxv2 + m * dx3 * xv1) / ku1 + c * (x3 * xi1 + xi2) + Fv
    return f1, f2


def true_f_from_telemetry(plant, tel: np.ndarray, v: float, omega: float) -> np.ndarray:
    """true_f from an AdaptiveController's telemetry vector (TEL_* layout) and the measured velocity."""
    X = tel[TEL_X]
    return true_f(plant, X[5], X[4], tel[TEL_XI], tel[TEL_XV], tel[TEL_DXV], v, omega)
