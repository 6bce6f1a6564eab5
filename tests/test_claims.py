"""The paper's claims (docs/results.md, "The paper's results, reproduced") as tests.

Two tiers:

* `slow` (select with ``-m slow``; CI skips them): the full-length assertions on
  ``wmr-cosim paper``'s 500 s experiments, through `run_paper`. Set ``WMR_PAPER_DIR`` to an
  existing ``wmr-cosim paper --out DIR`` directory to reuse its finished runs (run_paper reuses a
  run only if its resolved scenario's SHA-256 matches); otherwise they run all ten
  co-simulations (about 15 minutes on 2 cores).

* CI length (default): the same claims at 60 s of learning and 12 s static / exchange runs,
  with thresholds set from figures measured at exactly these durations (seed 0, this repository
  at the commit that added the file; every figure is written next to its threshold). Where a
  claim only holds after long learning, the test asserts what does hold at 60 s and says so.

Measured at 30 s and 40 s of learning (not used here, the reason for 60 s): with 30 s or 40 s
knowledge the cooperative W_bar does NOT keep exchanged robots inside their barriers (30 s:
exchange-A robot 3, exchange-B robots 1 and 3 cross; 40 s: exchange-B robot 1 crosses within
12 s), while with 60 s knowledge no robot crosses in either permutation. So 60 s is the
shortest learning run measured at which the exchange claim holds.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from wmr_cosim.cosim.studies.experiments import PERMUTATIONS, offline_approximation, paper_scenarios, run_paper, static_scenario
from wmr_cosim.cosim.run import run_scenario

LEARN_S = 60.0
STATIC_S = 12.0
NAMES = ("robot1", "robot2", "robot3")
TRAJ3 = 2  # 0-based index of trajectory 3


def moved_to_or_from_traj3(perm) -> list[int]:
    """0-based robots that take trajectory 3 or leave it (robot 3) in a permutation."""
    return sorted({r for r, j in enumerate(perm) if j == TRAJ3} | {TRAJ3})


def worst(m: dict, key: str = "pos_rms_m") -> float:
    return max(r[key] for r in m["robots"].values())


def violations(m: dict) -> list[int]:
    return [m["robots"][n]["constraint_violations"] for n in NAMES]


def max_ratio(m: dict) -> float:
    return max(max(r["z_max_ratio"]) for r in m["robots"].values())


# ============================================================================ CI length
@pytest.fixture(scope="module")
def ci_runs(tmp_path_factory, fmu_path) -> dict:
    """60 s cooperative and decentralized learning, then the six 12 s static runs (~40 s wall)."""
    out = tmp_path_factory.mktemp("claims")
    scs = paper_scenarios(LEARN_S)
    res: dict = {}
    for kind in ("cooperative", "decentralized"):
        run_scenario(scs[kind], out / kind, fmu_path=fmu_path)
    base = scs["cooperative"]
    cases = [("static", None)] + [(f"exchange-{p}", perm) for p, perm in PERMUTATIONS.items()]
    for prefix, perm in cases:
        for kind in ("cooperative", "decentralized"):
            name = f"{prefix}-{kind}"
            sc = static_scenario(base, out / kind / "knowledge.npz", name, perm)
            run_scenario(sc.with_overrides({"run.duration": STATIC_S}), out / name, fmu_path=fmu_path)
    for d in out.iterdir():
        if (d / "metrics.json").is_file():
            res[d.name] = json.loads((d / "metrics.json").read_text())
    res["_dir"] = out
    res["_spec"] = base.controller.rbf
    return res


def test_ci_cooperative_learning_tracks_inside_the_barriers(ci_runs):
    m = ci_runs["cooperative"]
    assert m["duration_s"] == pytest.approx(LEARN_S)
    assert violations(m) == [0, 0, 0]
    # measured worst pos_rms over the last 6 s: 9.98 mm (robot 3; robots 1, 2: 2.39, 6.32 mm);
    # the paper's 1 mm needs the 500 s run (0.70 mm). 13 mm = measured + 30 %.
    assert worst(m) <= 13e-3
    # measured max |z|/l_e: 0.833 (the start from z1(0) = -0.2 and rest); 0.9 leaves a 10 % margin
    assert max_ratio(m) <= 0.9


def test_ci_consensus_spread_cooperative_far_below_decentralized(ci_runs):
    c = ci_runs["cooperative"]["consensus_spread"]
    d = ci_runs["decentralized"]["consensus_spread"]
    # measured at 60 s: cooperative 0.0737 (0.01 is reached only after long learning: 0.0029 at
    # 500 s), decentralized 0.4588 (0.41 at 500 s: it does not shrink towards consensus)
    assert c <= 0.1
    assert d >= 0.35
    assert d / c >= 4.5  # measured ratio 6.2


def test_ci_decentralized_learning_stays_inside(ci_runs):
    m = ci_runs["decentralized"]
    assert violations(m) == [0, 0, 0]
    assert max_ratio(m) <= 0.9  # measured 0.833


def test_ci_static_with_cooperative_knowledge_stays_inside_decentralized_crosses(ci_runs):
    c, d = ci_runs["static-cooperative"], ci_runs["static-decentralized"]
    assert c["duration_s"] == pytest.approx(STATIC_S)
    assert c["learning"] == "static" and c["bus"]["weight_exchanges"] == 0
    # measured (12 s with 60 s knowledge): no violation, max |z|/l_e 0.833
    assert violations(c) == [0, 0, 0]
    assert max_ratio(c) <= 0.9
    # measured: robot 1 crosses at 3.23 s and stays stopped (4383 of 6000 steps); robots 2 and 3
    # cross later (13.9 s, 24.0 s in the 60 s run), not within 12 s
    assert violations(d)[0] >= 3000


@pytest.mark.parametrize("p", sorted(PERMUTATIONS))
def test_ci_exchange_cooperative_knowledge_keeps_every_robot_inside(ci_runs, p):
    m = ci_runs[f"exchange-{p}-cooperative"]
    assert violations(m) == [0, 0, 0]
    # measured max |z|/l_e: A 0.833, B 0.841 -> 0.9. The paper's pos_rms <= 10 mm needs the 500 s
    # knowledge and run: at 12 s the exchanged robots are still converging (measured pos_rms of the
    # last 1.2 s: A 57, 111, 316 mm; B 117, 175, 299 mm), so no tracking threshold here.
    assert max_ratio(m) <= 0.9


@pytest.mark.parametrize("p", sorted(PERMUTATIONS))
def test_ci_exchange_decentralized_knowledge_crosses_a_barrier(ci_runs, p):
    m = ci_runs[f"exchange-{p}-decentralized"]
    v = violations(m)
    moved = moved_to_or_from_traj3(PERMUTATIONS[p])
    if p == "A":
        # measured: robot 2 (moved to trajectory 3) crosses at 3.22 s (3623 steps); robot 3 (moved
        # away from it) crosses only at 22.2 s in the 60 s run, so within 12 s only robot 2 is asserted
        assert moved == [1, 2]
        assert v[1] >= 2000
    else:
        # measured: robots 1 (to trajectory 3) and 3 (from it) cross, 2224 and 3257 steps (robot 2 too)
        assert moved == [0, 2]
        assert all(v[r] >= 1000 for r in moved)
    cm = ci_runs[f"exchange-{p}-cooperative"]
    assert sum(v) > 0 and sum(violations(cm)) == 0  # the comparison the paper makes


def test_ci_offline_error_on_foreign_orbits_decentralized_worse(ci_runs):
    """|f - W_bar_i^T Phi| / |f| on the other robots' orbits, decentralized over cooperative.

    The claim (>= 10 with beta frozen) holds at 500 s; at 60 s, with adaptive beta (no frozen-beta
    runs in CI), measured ratios 1.61, 1.58, 1.89 (30 s: 1.57, 1.63, 1.69): decentralized knowledge
    is already worse on foreign orbits for every robot; asserted >= 1.3.
    """
    d = ci_runs["_dir"]
    kfiles = {k: d / k / "knowledge.npz" for k in ("cooperative", "decentralized")}
    orbit = d / "cooperative" / "orbits.npz"  # one common test set, as wmr-cosim paper does
    table = offline_approximation(kfiles, {k: orbit for k in kfiles}, ci_runs["_spec"])
    for i in NAMES:
        foreign = {k: np.mean([table[k][i][j] for j in NAMES if j != i]) for k in kfiles}
        assert all(math.isfinite(v) and v > 0 for v in foreign.values())
        assert foreign["decentralized"] / foreign["cooperative"] >= 1.3, i


# ============================================================================ 500 s (slow)
@pytest.fixture(scope="module")
def paper(tmp_path_factory, fmu_path) -> dict:
    out = os.environ.get("WMR_PAPER_DIR")
    out = Path(out) if out else tmp_path_factory.mktemp("paper")
    return run_paper(out, None, progress=False, log=lambda *a: None)


def _ex(paper, name):
    m = paper["experiments"][name]
    assert m["duration_s"] == pytest.approx(500.0)
    return m


@pytest.mark.slow
def test_paper_cooperative_learning(paper):
    m = _ex(paper, "cooperative")
    assert violations(m) == [0, 0, 0]
    assert worst(m) <= 1e-3  # measured (500 s, seed 0, this commit): 0.698 mm; README 0.70 mm
    assert m["consensus_spread"] <= 0.01  # measured 0.0029


@pytest.mark.slow
def test_paper_decentralized_learning_does_not_agree(paper):
    m = _ex(paper, "decentralized")
    assert violations(m) == [0, 0, 0]
    assert m["consensus_spread"] >= 0.2  # measured 0.4129


@pytest.mark.slow
@pytest.mark.parametrize("name", ["static-cooperative", "exchange-A-cooperative", "exchange-B-cooperative"])
def test_paper_cooperative_knowledge_no_violation(paper, name):
    assert violations(_ex(paper, name)) == [0, 0, 0]


@pytest.mark.slow
@pytest.mark.parametrize("p", sorted(PERMUTATIONS))
def test_paper_exchange_cooperative_knowledge_tracks(paper, p):
    assert worst(_ex(paper, f"exchange-{p}-cooperative")) <= 10e-3  # measured 4.22 mm (A), 4.74 mm (B)


@pytest.mark.slow
@pytest.mark.parametrize("p", sorted(PERMUTATIONS))
def test_paper_exchange_decentralized_knowledge_crosses(paper, p):
    v = violations(_ex(paper, f"exchange-{p}-decentralized"))
    # measured: A robots 2, 3 cross (244706, 241010 steps); B robots 1, 3 (245056, 247176; robot 2
    # 5423 steps): every robot moved to or from
    # trajectory 3 crosses a barrier
    assert all(v[r] > 0 for r in moved_to_or_from_traj3(PERMUTATIONS[p])), v


@pytest.mark.slow
def test_paper_static_decentralized_knowledge_crosses(paper):
    assert sum(violations(_ex(paper, "static-decentralized"))) > 0  # measured: robots 1 and 3 (244202, 28486 steps)


@pytest.mark.slow
def test_paper_offline_ratio_frozen_beta(paper):
    ratio = paper["offline_approximation"]["frozen_beta"]["foreign_ratio_dec_over_coop"]
    assert set(ratio) == set(NAMES)
    assert min(ratio.values()) >= 10  # measured 13.08, 13.07, 21.00


@pytest.mark.slow
def test_paper_every_verdict_holds(paper):
    v = paper["verdicts"]
    assert len(v) == 7
    assert [k for k, ok in v.items() if not ok] == []
    assert paper["verdict_scope"]["applies"] and set(paper["verdict_status"].values()) == {"PASS"}
