"""Analytic bus load, the consensus period limit, and the `wmr-cosim bus-load` command."""
from __future__ import annotations

import json
import os
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

from wmr_cosim.bus.config import BusConfig
from wmr_cosim.bus.load import (
    consensus_period_limit, disagreement_radius, held_consensus_matrix, laplacian_eigmax, load_table,
)
from wmr_cosim.cosim.cli import main

PATH3 = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=float)


# ------------------------------------------------------------------ load table
def test_paper_scenario_defaults_fit_with_hand_computed_sums():
    t = load_table(3, 0.002)  # BusConfig() defaults: 1M/5M BRS, delta every 0.1 s
    rows = {r.kind: r for r in t.rows}
    # hand sums (the frame-length formulas of docs/design.md; 34 nominal bits, the rest at 5 Mbit/s):
    # SYNC 4 B: stuff(22+32)=67, +28+12 = 107 bits -> 34 + 73/5 = 48.6 us, 500/s
    # CMD 8 B: 147 bits -> 56.6 us, 1500/s; SENS 32 B: stuff(278)=347, +33+12 = 392 -> 105.6 us, 1500/s
    # WSEG 64 B: 169.6 us; (147 + 9*16)/10 = 29.1 frames per exchange, 3 robots, every 0.1 s
    # HB 8 B: 56.6 us, 3 x 10/s
    expect = {"sync": (500, 107, 48.6), "command": (1500, 147, 56.6), "sensor": (1500, 392, 105.6),
              "weight": (873, 712, 169.6), "heartbeat": (30, 147, 56.6)}
    assert set(rows) == set(expect)
    for kind, (fps, bits, us) in expect.items():
        r = rows[kind]
        assert r.frames_per_s == pytest.approx(fps)
        assert r.bits_per_frame == bits
        assert r.us_per_frame == pytest.approx(us)
        assert r.load_pct == pytest.approx(100 * fps * us * 1e-6)
    total = 100 * (500 * 48.6 + 1500 * 56.6 + 1500 * 105.6 + 873 * 169.6 + 30 * 56.6) * 1e-6
    assert t.total_pct == pytest.approx(total) and total == pytest.approx(41.74, abs=0.01)
    assert t.fits


def test_the_sums_that_rule_out_the_alternatives():
    base = BusConfig()
    # full float16 arrays every 0.1 s: 3 x 147 x 169.6 us per 0.1 s = 74.8 % for the weights alone
    t = load_table(3, 0.002, replace(base, weight_encoding="float16"))
    assert {r.kind: r for r in t.rows}["weight"].load_pct == pytest.approx(100 * 3 * 147 * 169.6e-6 / 0.1)
    assert not t.fits
    # float16 fits only at ~0.3 s or more: beyond 90 % of the consensus limit (1/3 s)
    assert not load_table(3, 0.002, replace(base, weight_encoding="float16", weight_period=0.3)).fits
    # dt = 1 ms: the periodic frames alone are 53.5 % at 1M/5M
    t1 = load_table(3, 0.001, replace(base, weight_period=1e9, heartbeat_period=0))
    assert t1.total_pct == pytest.approx(100 * (1000 * 48.6 + 3000 * 56.6 + 3000 * 105.6) * 1e-6, rel=1e-3)
    assert t1.total_pct > 50
    # no weights, no robots
    assert load_table(0, 0.002).rows[0].kind == "sync" and len(load_table(0, 0.002).rows) == 3


def test_load_table_json_and_text():
    t = load_table(3, 0.002)
    d = json.loads(json.dumps(t.to_dict()))
    assert d["fits"] is True and d["bus"]["weight_encoding"] == "delta"
    assert [r["kind"] for r in d["rows"]] == ["sync", "command", "sensor", "weight", "heartbeat"]
    text = t.format()
    assert "fits under the 50 % design limit" in text and "41.7 %" in text


# ------------------------------------------------------------------ consensus
def test_consensus_limit_value_and_defaults_well_inside():
    assert laplacian_eigmax(PATH3) == pytest.approx(3.0)
    assert consensus_period_limit(2.0, 3.0) == pytest.approx(1 / 3)
    assert BusConfig().weight_period <= 0.5 * consensus_period_limit(2.0, laplacian_eigmax(PATH3))
    for bad in ((0, 3), (2, 0), (-1, 3), (float("nan"), 3)):
        with pytest.raises(ValueError):
            consensus_period_limit(*bad)


def _simulate_sampled(A, rho, T, w0, exchanges, substeps=20):
    """Direct simulation: the coupling -rho sum_j a_ij (W_i - W_j) evaluated at each exchange
    from the exchanged (held) values and integrated over the period in substeps."""
    w = w0.copy()
    h = T / substeps
    for _ in range(exchanges):
        held = w.copy()
        rate = -rho * (A * (held[:, None] - held[None, :])).sum(axis=1)
        for _ in range(substeps):
            w = w + h * rate
    return w


def _simulate_continuous(A, rho, T, w0, exchanges, substeps=200):
    """Own weight integrated continuously (RK4) against held neighbour weights."""
    w = w0.copy()
    h = T / substeps
    d = A.sum(axis=1)
    for _ in range(exchanges):
        held = w.copy()
        pull = A @ held

        def f(x):
            return -rho * (d * x - pull)

        for _ in range(substeps):
            k1 = f(w)
            k2 = f(w + 0.5 * h * k1)
            k3 = f(w + 0.5 * h * k2)
            k4 = f(w + h * k3)
            w = w + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return w


def _disagreement(w):
    return np.linalg.norm(w - w.mean())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_consensus_bound_against_direct_simulation(seed):
    rng = np.random.default_rng(seed)
    if seed == 0:
        A, rho = PATH3, 2.0
    else:  # random weighted connected graph (a spanning path plus random edges)
        n = 5
        A = np.zeros((n, n))
        for i in range(n - 1):
            A[i, i + 1] = A[i + 1, i] = rng.uniform(0.5, 2)
        for _ in range(3):
            i, j = rng.choice(n, 2, replace=False)
            A[i, j] = A[j, i] = rng.uniform(0.5, 2)
        rho = rng.uniform(0.5, 3)
    Tmax = consensus_period_limit(rho, laplacian_eigmax(A))
    w0 = rng.normal(size=len(A))
    d0 = _disagreement(w0)
    below = _simulate_sampled(A, rho, 0.97 * Tmax, w0, 400)
    above = _simulate_sampled(A, rho, 1.03 * Tmax, w0, 400)
    assert _disagreement(below) < 1e-3 * d0
    assert _disagreement(above) > 1e3 * d0
    # the mean (consensus value) is preserved below the bound
    assert below.mean() == pytest.approx(w0.mean())
    # the closed-form one-exchange map equals the simulation
    M = held_consensus_matrix(A, rho, 0.8 * Tmax, "sampled")
    assert np.allclose(M @ w0, _simulate_sampled(A, rho, 0.8 * Tmax, w0, 1))
    assert disagreement_radius(held_consensus_matrix(A, rho, 0.999 * Tmax)) < 1
    assert disagreement_radius(held_consensus_matrix(A, rho, 1.001 * Tmax)) > 1


def test_continuous_own_weight_variant_is_stable_beyond_the_bound():
    """Variant (b) of the docstring: no finite bound; the limit is sufficient for it."""
    rho = 2.0
    Tmax = consensus_period_limit(rho, 3.0)
    rng = np.random.default_rng(4)
    w0 = rng.normal(size=3)
    for T in (0.5 * Tmax, 3 * Tmax, 10 * Tmax):
        P = held_consensus_matrix(PATH3, rho, T, "continuous")
        assert np.allclose(P @ w0, _simulate_continuous(PATH3, rho, T, w0, 1), atol=1e-9)
        assert disagreement_radius(P) < 1
        assert _disagreement(_simulate_continuous(PATH3, rho, T, w0, 60, substeps=50)) < _disagreement(w0)
    # its modes for the path graph: exp(-rho T) and exp(-rho T) + exp(-2 rho T) - 1
    T = 0.4
    ev = sorted(np.linalg.eigvals(held_consensus_matrix(PATH3, rho, T, "continuous")).real)
    a = np.exp(-rho * T)
    assert ev == pytest.approx(sorted([1.0, a, a + a * a - 1]))


# ------------------------------------------------------------------ CLI
SCENARIO = """
[run]
name = "paper"
dt = 0.002

[[robots]]
name = "r1"
[[robots]]
name = "r2"
[[robots]]
name = "r3"

[bus]
{bus}
"""


def _write(tmp_path, bus=""):
    p = tmp_path / "sc.toml"
    p.write_text(SCENARIO.format(bus=bus))
    return p


def test_cli_bus_load_json(tmp_path, capsys):
    p = _write(tmp_path, 'data_bitrate = 5000000\nweight_encoding = "delta"')
    assert main(["bus-load", str(p), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["n_robots"] == 3 and d["dt"] == 0.002 and d["fits"] is True
    assert d["total_pct"] == pytest.approx(41.74, abs=0.01)
    assert {r["kind"] for r in d["rows"]} == {"sync", "command", "sensor", "weight", "heartbeat"}


def test_cli_bus_load_text_and_overload_exit_code(tmp_path, capsys):
    p = _write(tmp_path)
    assert main(["bus-load", str(p)]) == 0
    out = capsys.readouterr().out
    assert "verdict: worst case 41.7 % fits under the 50 % design limit" in out
    p = _write(tmp_path, 'weight_encoding = "float16"\nweight_period = 0.1')
    assert main(["bus-load", str(p)]) == 1
    assert "EXCEEDS" in capsys.readouterr().out


@pytest.mark.parametrize("bus, msg", [
    ("bogus = 1", "bus.bogus: unknown field"),
    ('data_bitrate = "5M"', "bus.data_bitrate: expected an integer"),
    ("brs = 1", "bus.brs: expected true or false"),
    ("weight_period = true", "bus.weight_period: expected a number"),
    ('weight_encoding = "int8"', "bus.weight_encoding: must be one of float32, float16, delta"),
    ('url = "udp_multicast://x"', "bus.url: unknown bus URL scheme"),
    ("weight_period = -0.1", "bus.weight_period: must be > 0"),
])
def test_cli_bus_load_bad_fields_exit_2(tmp_path, capsys, bus, msg):
    p = _write(tmp_path, bus)
    assert main(["bus-load", str(p)]) == 2
    err = capsys.readouterr().err
    assert msg in err and err.count("\n") == 1


def test_cli_bus_load_missing_and_broken_files(tmp_path, capsys):
    assert main(["bus-load", str(tmp_path / "nope.toml")]) == 2
    assert "scenario file not found" in capsys.readouterr().err
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)  # opening it to read would block until a writer came: refused before that
    assert main(["bus-load", str(fifo)]) == 2
    err = capsys.readouterr().err
    assert "not a regular file" in err and "fifo.toml" in err and err.count("\n") == 1
    # a directory name that is not UTF-8 (bytes from another locale): one line before any run,
    # not a UnicodeEncodeError when the resolved scenario is written at the end
    odd = Path(os.fsdecode(bytes(tmp_path) + b"/bad\xffdir"))
    odd.mkdir()
    (odd / "s.toml").write_text("")
    assert main(["bus-load", str(odd / "s.toml")]) == 2
    err = capsys.readouterr().err
    assert "is not valid UTF-8" in err and err.count("\n") == 1
    bad = tmp_path / "bad.toml"
    bad.write_text("[bus\nurl = 3")
    assert main(["bus-load", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "invalid TOML" in err and err.count("\n") == 1


def test_every_busconfig_field_has_a_simple_type():
    types = BusConfig.field_types()
    assert set(types) == {f.name for f in fields(BusConfig)}
    assert set(types.values()) <= {str, int, float, bool}
    for f in fields(BusConfig):
        assert isinstance(getattr(BusConfig(), f.name), types[f.name])
    BusConfig().validate()


def test_cli_bus_load_counts_weights_only_where_they_flow(tmp_path, capsys):
    """Decentralized learning sends no weights: its budget is the control frames alone (hand sums from
    the frame times above: SYNC 48.6 us x 500/s, CMD 56.6 us and SENS 105.6 us x 1500/s, HB 56.6 us
    x 30/s = 2.43 + 8.49 + 15.84 + 0.17 %); parity frames add ceil(0.5 n) per exchange of n."""
    p = _write(tmp_path)
    assert main(["bus-load", str(p), "--json"]) == 0
    coop = json.loads(capsys.readouterr().out)
    dec = tmp_path / "dec.toml"
    dec.write_text(p.read_text().replace("[run]", '[run]\nlearning = "decentralized"', 1))
    assert main(["bus-load", str(dec), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert {r["kind"] for r in d["rows"]} == {"sync", "command", "sensor", "heartbeat"}
    assert d["total_pct"] == pytest.approx(2.43 + 8.49 + 15.84 + 0.17, abs=0.02)
    par = tmp_path / "par.toml"
    par.write_text(p.read_text() + "\n[faults]\nweight_parity = 0.5\n")
    assert main(["bus-load", str(par), "--json"]) == 0
    w = {r["kind"]: r for r in json.loads(capsys.readouterr().out)["rows"]}["weight"]
    w0 = {r["kind"]: r for r in coop["rows"]}["weight"]
    assert w["frames_per_s"] / w0["frames_per_s"] == pytest.approx(1.5, rel=0.02)
