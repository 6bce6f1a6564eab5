"""The transfer study (cosim/studies/transfer.py, studies/transfer-curve): the file, the family of
trajectories, the repetitions, and the curve's figures, table and plot on synthetic metrics.

Expectations: the orbit distance of the family from `controller.orbits` on trajectories built here
from the scenario file read with tomllib (not through the study's code); the figures of a case
worked out by hand from synthetic metrics; medians and ranges from numpy; the PNG signature.
"""
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from wmr_cosim.controller.orbits import distances, nn_orbit
from wmr_cosim.controller.trajectory import make_trajectory
from wmr_cosim.cosim.studies import transfer as tf

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "studies" / "transfer-curve"


@pytest.fixture(scope="module")
def t():
    return tf.load_transfer(STUDY)


@pytest.fixture(scope="module")
def cases(t):
    return t["cases"]


def test_the_file_loads_and_every_case_validates(t, cases):
    raw = tomllib.loads((STUDY / "study.toml").read_text())["transfer"]
    assert t["values"] == raw["values"] and t["repeat"] == raw["repeat"] and t["parameter"] == "cy"
    assert len(cases) == len(raw["values"]) * raw["repeat"]
    for c in cases:
        for kind in tf.KINDS:
            sc = c["learning"][kind]
            assert sc.run.learning == kind and sc.run.duration == raw["learning_duration"]
            assert sc.robots[1].trajectory.get("cy", 0.0) == c["value"]
            assert sc.robots[0].trajectory["kind"] == sc.robots[1].trajectory["kind"] == "ellipse"
        assert c["learning"]["cooperative"].to_dict()["robots"] == c["learning"]["decentralized"].to_dict()["robots"]


def _family_distance(cy: float, phase2: float = 0.0) -> dict:
    scen = tomllib.loads((STUDY / "cooperative.toml").read_text())
    a, b = (dict(r["trajectory"]) for r in scen["robots"])
    b.update(cy=cy, phase=phase2)
    from wmr_cosim.controller.params import RBFSpec

    rbf = RBFSpec(**{k: tuple(v) if isinstance(v, list) else v for k, v in scen["controller"]["rbf"].items()})
    return distances(nn_orbit(make_trajectory(a), n=256), nn_orbit(make_trajectory(b), n=256), rbf)


def test_the_familys_orbit_distance_is_zero_at_the_start_and_grows_with_the_parameter(t, cases):
    d = [_family_distance(v) for v in t["values"]]
    assert d[0]["mean"] == pytest.approx(0.0, abs=1e-9) and d[0]["overlap_ab"] == 1.0
    means = [x["mean"] for x in d]
    assert all(b > a + 0.1 for a, b in zip(means, means[1:])), means
    assert 1.3 <= means[-1] <= 1.9 and d[-1]["overlap_ab"] == d[-1]["overlap_ba"] == 0.0  # disjoint at the end
    # the study's own figure agrees with this independent one, for every repetition (phases move the
    # start along the orbit, not the orbit)
    for c in (cases[-1], cases[len(cases) // 2 + 1]):  # two values, repetitions 1 and 2
        assert c["rep"] > 0
        assert tf.orbit_distance(c["learning"]["cooperative"])["mean"] == pytest.approx(
            means[c["value_index"]], abs=5e-3)
        assert _family_distance(c["value"], c["learning"]["cooperative"].robots[1].trajectory["phase"])["mean"] == \
            pytest.approx(means[c["value_index"]], abs=5e-3)


def test_repetitions_vary_the_start_and_not_the_orbit(t, cases):
    from wmr_cosim.controller.kinematics import initial_error_ratios

    by = {(c["value_index"], c["rep"]): c["learning"]["cooperative"] for c in cases}
    r0, r1, r2 = by[2, 0], by[2, 1], by[2, 2]
    assert r0.robots[0].trajectory.get("phase", 0.0) == 0.0
    assert len({r.robots[0].trajectory["phase"] for r in (r0, r1, r2)}) == 3
    for sc in (r1, r2):
        for rb in sc.robots:
            z1 = rb.make_trajectory().chained(0.0)[2] - rb.x0[2]
            assert 0.1 <= abs(z1) <= 0.25 and rb.xi0 == (0.0, 0.0)
            assert max(initial_error_ratios(sc.controller, rb.make_trajectory(), rb.x0, rb.xi0)) < 1.0
    assert tf.transfer_cases(t)[5]["learning"]["cooperative"] == cases[5]["learning"]["cooperative"]  # seeded


def test_static_runs_of_a_case(t, cases, tmp_path):
    k = tmp_path / "knowledge.npz"
    k.write_bytes(b"")
    runs = tf.static_runs(t, cases[4], "cooperative", k)
    starts = tomllib.loads((STUDY / "study.toml").read_text())["transfer"]["starts"]
    assert "reference" in starts
    assert set(runs) == {f"{w}-cooperative{'' if st == 'rest' else '-from-' + st}" for w in ("own", "exchange")
                         for st in starts}
    t2 = dict(t, starts=("rest", "reference"))
    assert set(tf.static_runs(t2, cases[4], "cooperative", k)) == {"own-cooperative", "exchange-cooperative",
                                                                   "own-cooperative-from-reference",
                                                                   "exchange-cooperative-from-reference"}
    base = cases[4]["learning"]["cooperative"]
    ex = runs["exchange-cooperative-from-reference"]
    assert ex.robots[0].trajectory == base.robots[1].trajectory and ex.robots[1].trajectory == base.robots[0].trajectory
    assert all(sc.run.duration == t["static_duration"] and sc.run.learning == "static" for sc in runs.values())


def _metrics(pos, viol=(0, 0)):
    return {"robots": {n: {"pos_rms_m": p, "constraint_violations": v} for n, p, v in zip(("fixed", "moved"), pos, viol)}}


def _case(value, rep, ex_coop=(0.002, 0.003), viol=(0, 0)):
    m = {"cooperative": _metrics((0.001, 0.001)), "decentralized": _metrics((0.001, 0.001))}
    for sfx in ("", "-from-reference"):
        m[f"own-cooperative{sfx}"] = _metrics((0.001, 0.002))
        m[f"exchange-cooperative{sfx}"] = _metrics(ex_coop, viol)
        m[f"own-decentralized{sfx}"] = _metrics((0.001, 0.002))
        m[f"exchange-decentralized{sfx}"] = _metrics((0.05, 0.04), (1, 0))
    off = {"cooperative": {"fixed": {"fixed": 0.1, "moved": 0.2}, "moved": {"fixed": 0.3, "moved": 0.1}},
           "decentralized": {"fixed": {"fixed": 0.1, "moved": 0.8}, "moved": {"fixed": 0.9, "moved": 0.2}}}
    return m, off, {"name": f"c{value}-{rep}", "value": value, "rep": rep}


class _Sc:
    names = ["fixed", "moved"]


def test_case_figures_curve_and_plot_on_synthetic_metrics(tmp_path):
    t = {"starts": ("rest", "reference")}
    rows = []
    for v, rep, ex, viol in ((0.0, 0, (0.002, 0.003), (0, 0)), (0.0, 1, (0.0015, 0.001), (0, 0)),
                             (1.0, 0, (0.002, 0.003), (0, 0)), (1.0, 1, (0.002, 0.003), (0, 1))):
        m, off, c = _case(v, rep, ex, viol)
        c["learning"] = {"cooperative": _Sc()}
        rows.append(tf.case_figures(t, c, m, off))
    r = rows[0]
    # robot 1 on trajectory 2: 0.002 / own robot 2's 0.002; robot 2 on trajectory 1: 0.003 / 0.001
    assert r["rest_cooperative_foreign_over_own"] == pytest.approx(3.0)
    assert r["rest_cooperative_transfers"] is False and r["rest_decentralized_exchange_violating"] == 1
    assert rows[1]["reference_cooperative_foreign_over_own"] == pytest.approx(max(0.0015 / 0.002, 0.001 / 0.001))
    assert rows[1]["reference_cooperative_transfers"] is True
    assert r["offline_foreign_over_own_cooperative"] == pytest.approx(np.mean([0.2 / 0.1, 0.3 / 0.1]))
    assert r["offline_foreign_dec_over_coop"] == pytest.approx(np.mean([0.8, 0.9]) / np.mean([0.2, 0.3]))
    dist = {0.0: {"mean": 0.0, "hausdorff": 0.0, "overlap_ab": 1.0, "overlap_ba": 1.0},
            1.0: {"mean": 1.2, "hausdorff": 1.5, "overlap_ab": 0.0, "overlap_ba": 0.2}}
    curve = tf.curve_rows(rows, dist, t["starts"])
    assert [c["value"] for c in curve] == [0.0, 1.0] and curve[1]["overlap"] == 0.0
    x = [rows[0]["rest_cooperative_foreign_over_own"], rows[1]["rest_cooperative_foreign_over_own"]]
    assert curve[0]["rest_cooperative_foreign_over_own_median"] == pytest.approx(np.median(x))
    assert curve[0]["rest_cooperative_foreign_over_own_min"] == min(x)
    assert curve[0]["rest_cooperative_transfers_all"] is False  # repetition 0 failed the ratio
    assert curve[1]["reference_cooperative_transfers_all"] is False  # repetition 1 crossed a barrier
    p = tf.plot_curve(curve, rows, dist, t["starts"], tmp_path / "plots" / "transfer.png")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    csv_text = tf._csv(curve).decode()
    assert csv_text.splitlines()[0].startswith("value,distance_mean,") and len(csv_text.splitlines()) == 3
    res = {"starts": ["reference"], "curve": [dict(curve[0], reference_cooperative_transfers_all=True,
                                                   reference_decentralized_transfers_all=True),
                                              dict(curve[1], reference_decentralized_transfers_all=True)]}
    ans = tf.transfer_answer(res)
    assert "cooperative knowledge, started on the reference, transfers up to 0.00 spacings, not from 1.20" in ans
    assert "decentralized knowledge, started on the reference, transfers at every distance up to 1.20" in ans


@pytest.mark.parametrize("edit, fragment", [
    (("parameter", '"colour"'), "transfer.parameter: robot 2's trajectory (ellipse) has no numeric field 'colour'"),
    (("values", "[0.0, 0.4, 0.2]"), "transfer.values: expected strictly increasing"),
    (("values", "[0.0]"), "transfer.values: expected a list of at least 2 numbers"),
    (("repeat", "0"), "transfer.repeat: expected an integer in [1, 100]"),
    (("starts", '["lead-in"]'), "transfer.starts: expected a non-empty list"),
    (("learning_duration", "-1.0"), "transfer.learning_duration: expected a number"),
    (("values", "[0.0, 9.0]"), "transfer.values[1] = 9, repetition "),
    (("workers", "2"), "transfer.workers: unknown field"),
])
def test_bad_transfer_file_is_refused_naming_the_field(tmp_path, edit, fragment):
    with pytest.raises(tf.TransferError) as exc:
        tf.load_transfer(_edited(tmp_path, *edit))
    assert fragment in str(exc.value) and len(str(exc.value).splitlines()) == 1


def _edited(tmp_path, key, value):
    lines = [ln for ln in (STUDY / "study.toml").read_text().splitlines() if not ln.startswith(key + " ")]
    lines.append(f"{key} = {value}")
    text = "\n".join(lines).replace('"cooperative.toml"', f'"{STUDY / "cooperative.toml"}"').replace(
        '"decentralized.toml"', f'"{STUDY / "decentralized.toml"}"')
    (tmp_path / "study.toml").write_text(text + "\n")
    return tmp_path


def test_bad_transfer_file_is_one_line_exit_2(tmp_path, capsys):
    from wmr_cosim.cosim.cli import main

    assert main(["study", str(_edited(tmp_path, "repeat", "0")), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "transfer.repeat" in err and "Traceback" not in err, err
    assert not (tmp_path / "out").exists()
    assert main(["study", str(STUDY), "--out", str(tmp_path / "out"), "--duration", "5", "--quiet"]) == 2
    assert "--duration and --exchanges do not apply" in capsys.readouterr().err
