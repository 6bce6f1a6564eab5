"""bus/load.py: cases mutation testing found untested.

Expectations: load rows from the CAN FD frame formula written here (34 nominal bits, the
rest at the data rate), the verdict exactly at the limit, the held-consensus maps against
their definitions (I - rho T L; exp of the own-weight ODE integrated here in closed form),
the disagreement radius against the second-largest eigenvalue modulus of a symmetric map,
the text table.
"""
from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from wmr_cosim.bus.config import BusConfig
from wmr_cosim.bus.load import (LoadTable, consensus_period_limit, disagreement_radius, held_consensus_matrix, laplacian,
                                load_table)


def fd_us(n, nom=1e6, dat=5e6):
    n = next(k for k in (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64) if k >= n)
    L = 22 + 8 * n
    bits = L + (L - 1) // 4 + (28 if n <= 16 else 33) + 12
    return (34 / nom + (bits - 34) / dat) * 1e6, bits


@pytest.mark.parametrize("n, dt, cfg", [
    (5, 0.004, BusConfig(nominal_bitrate=500_000, data_bitrate=2_000_000, weight_encoding="float32",
                         weight_period=0.5, heartbeat_period=0.25)),
    (2, 0.001, BusConfig(weight_encoding="delta", weight_keyframe_every=4, weight_max_frames=7, weight_period=0.2)),
    (1, 0.01, BusConfig(weight_encoding="float16", heartbeat_period=0.0, weight_period=1.0)),
])
def test_rows_from_the_frame_formula(n, dt, cfg):
    t = load_table(n, dt, cfg, n_weights=4320)
    rows = {r.kind: r for r in t.rows}
    nom, dat = cfg.nominal_bitrate, cfg.data_bitrate
    key = math.ceil((12 + 2 * 4320) / 59)
    F = {"float32": math.ceil((12 + 4 * 4320) / 59), "float16": key,
         "delta": (key + (cfg.weight_keyframe_every - 1) * min(key, cfg.weight_max_frames)) / cfg.weight_keyframe_every}
    expect = {"sync": (1 / dt, 4), "command": (n / dt, 8), "sensor": (n / dt, 32),
              "weight": (n * F[cfg.weight_encoding] / cfg.weight_period, 64)}
    if cfg.heartbeat_period:
        expect["heartbeat"] = (n / cfg.heartbeat_period, 8)
    assert list(rows) == [k for k in ("sync", "command", "sensor", "weight", "heartbeat") if k in expect]
    total = 0.0
    for kind, (fps, nb) in expect.items():
        us, bits = fd_us(nb, nom, dat)
        r = rows[kind]
        assert (r.bytes, r.bits_per_frame) == (nb, bits)
        assert r.frames_per_s == pytest.approx(fps, rel=1e-12)
        assert r.us_per_frame == pytest.approx(us, rel=1e-12)
        assert r.load_pct == pytest.approx(100 * fps * us * 1e-6, rel=1e-12)
        total += 100 * fps * us * 1e-6
    assert t.total_pct == pytest.approx(total, rel=1e-12) and t.fits == (total <= 50.0)
    burst_ms = key * fd_us(64, nom, dat)[0] / 1e3 if cfg.weight_encoding != "float32" else F["float32"] * fd_us(64, nom, dat)[0] / 1e3
    assert f"burst {burst_ms:.1f} ms/robot" in rows["weight"].note
    if cfg.weight_encoding == "delta":
        d = min(key, cfg.weight_max_frames) if cfg.weight_max_frames else key
        assert rows["weight"].note.startswith(
            f"key-frame {key} frames every {cfg.weight_keyframe_every} exchanges, deltas <= {d};")
    else:
        assert rows["weight"].note.startswith(f"{math.ceil(F[cfg.weight_encoding])} frames per exchange;")


def test_delta_note_without_a_cap():
    t = load_table(3, 0.002, BusConfig(weight_encoding="delta", weight_max_frames=0, weight_keyframe_every=5))
    note = {r.kind: r for r in t.rows}["weight"].note
    key = math.ceil((12 + 2 * 4320) / 59)
    assert note.startswith(f"key-frame {key} frames every 5 exchanges, deltas <= {key};")


def test_no_brs_runs_everything_at_the_nominal_rate():
    t = load_table(3, 0.002, BusConfig(brs=False, heartbeat_period=0), n_weights=0)
    for r in t.rows:
        assert r.us_per_frame == pytest.approx(r.bits_per_frame / 1e6 * 1e6, rel=1e-12)
    assert [r.kind for r in t.rows] == ["sync", "command", "sensor"]  # no weights, no heartbeats
    assert "(no BRS)" in t.format()


def test_verdict_exactly_at_the_limit_fits():
    t = load_table(3, 0.002)
    at = LoadTable(t.n_robots, t.dt, t.config, t.rows, t.total_pct, limit_pct=t.total_pct)
    assert at.fits and at.to_dict()["fits"] is True and "fits under" in at.format()
    over = at._replace(limit_pct=math.nextafter(t.total_pct, 0))
    assert not over.fits and "EXCEEDS" in over.format()


def test_format_lists_every_row_and_the_sum():
    t = load_table(2, 0.004, BusConfig(weight_encoding="float16", weight_period=0.5))
    text = t.format()
    lines = text.splitlines()
    assert lines[0].startswith("worst-case bus load: 2 robots, dt = 4 ms, 1 Mbit/s / 5 Mbit/s BRS, weights float16")
    body = {ln.split()[0]: ln.split() for ln in lines[3:] if ln and ln.split()[0] in
            ("sync", "command", "sensor", "weight", "heartbeat", "total")}
    assert set(body) == {"sync", "command", "sensor", "weight", "heartbeat", "total"}
    assert float(body["total"][1]) == pytest.approx(sum(r.frames_per_s for r in t.rows), abs=0.05)
    assert float(body["total"][2]) == pytest.approx(t.total_pct, abs=0.005)
    for r in t.rows:
        assert float(body[r.kind][1]) == pytest.approx(r.frames_per_s, abs=0.05)
        assert float(body[r.kind][5]) == pytest.approx(r.load_pct, abs=0.005)
    d = t.to_dict()
    assert d["n_robots"] == 2 and d["dt"] == 0.004 and d["limit_pct"] == 50.0
    assert d["total_pct"] == t.total_pct and d["bus"] == json.loads(json.dumps(d["bus"]))


def test_load_table_arguments():
    for n, dt in ((-1, 0.002), (3, 0.0), (3, -1.0), (3, math.nan), (3, math.inf)):
        with pytest.raises(ValueError):
            load_table(n, dt)
    assert load_table(0, 0.002).total_pct == pytest.approx(100 * 500 * fd_us(4)[0] * 1e-6)


PATH3 = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], float)
WEIGHTED = np.array([[0, 0.3, 1.7], [0.3, 0, 0.9], [1.7, 0.9, 0]])


@pytest.mark.parametrize("A", [PATH3, WEIGHTED], ids=["path", "weighted"])
def test_held_consensus_maps_by_definition(A):
    rho, T = 2.0, 0.15
    L = np.diag(A.sum(1)) - A
    assert np.array_equal(laplacian(A), L)
    assert np.allclose(held_consensus_matrix(A, rho, T), np.eye(3) - rho * T * L, rtol=0, atol=1e-15)
    assert np.allclose(held_consensus_matrix(A, rho, T, own="sampled"), np.eye(3) - rho * T * L, atol=1e-15)
    # continuous own weight: w_i' = -rho (d_i w_i - sum_j a_ij w_j(held)) solved exactly over T
    d = A.sum(1)
    M = np.zeros((3, 3))
    for j in range(3):
        w0 = np.eye(3)[j]
        pull = A @ w0
        M[:, j] = pull / d + (w0 - pull / d) * np.exp(-rho * d * T)
    C = held_consensus_matrix(A, rho, T, own="continuous")
    assert np.allclose(C, M, rtol=1e-13, atol=1e-15)
    assert np.allclose(C.sum(axis=1), 1.0)  # row-stochastic
    with pytest.raises(ValueError):
        held_consensus_matrix(A, rho, T, own="other")
    isolated = np.zeros((3, 3))
    isolated[0, 1] = isolated[1, 0] = 1.0
    with pytest.raises(ValueError, match="neighbour"):
        held_consensus_matrix(isolated, rho, T, own="continuous")


@pytest.mark.parametrize("A", [PATH3, WEIGHTED], ids=["path", "weighted"])
def test_disagreement_radius_is_the_largest_non_consensus_mode(A):
    L = np.diag(A.sum(1)) - A
    lam = np.sort(np.linalg.eigvalsh(L))  # lam[0] = 0 is the consensus mode
    for rho, T in ((2.0, 0.1), (2.0, 0.3), (1.0, 1.5)):
        M = np.eye(3) - rho * T * L
        assert disagreement_radius(M) == pytest.approx(np.abs(1 - rho * T * lam[1:]).max(), rel=1e-12)
    assert consensus_period_limit(2.0, lam[-1]) == pytest.approx(2 / (2.0 * lam[-1]))
    assert disagreement_radius(np.array([[0.5]])) == 0.0


@pytest.mark.parametrize("A", [np.zeros((2, 3)), np.array([[0, 1], [0.5, 0]]), np.array([[0, -1], [-1, 0]]),
                               np.array([[1, 1], [1, 0]]), np.zeros(3)], ids=["non-square", "asymmetric", "negative",
                                                                              "diagonal", "1-d"])
def test_laplacian_refuses_bad_adjacency(A):
    with pytest.raises(ValueError):
        laplacian(A)


def test_consensus_period_limit_arguments():
    for rho, lam in ((math.inf, 3.0), (2.0, math.inf), (2.0, math.nan), (2.0, -1.0)):
        with pytest.raises(ValueError):
            consensus_period_limit(rho, lam)
    assert consensus_period_limit(0.5, 4.0) == 1.0


def test_disagreement_radius_of_two_robots():
    A = np.array([[0.0, 1.3], [1.3, 0.0]])  # L has eigenvalues 0 and 2.6
    for rho, T in ((2.0, 0.1), (1.0, 0.5)):
        assert disagreement_radius(held_consensus_matrix(A, rho, T)) == pytest.approx(abs(1 - rho * T * 2.6), rel=1e-12)


def test_header_bit_rates_are_in_mbit_per_s():
    t = load_table(1, 0.002, BusConfig(nominal_bitrate=999_999, data_bitrate=2_500_000))
    assert "0.999999 Mbit/s / 2.5 Mbit/s BRS" in t.format().splitlines()[0]
