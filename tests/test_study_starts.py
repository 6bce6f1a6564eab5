"""The starts of a study's static runs (`study.starts`, `experiments.static_scenario(start=...)`).

Expectations, independent of the code under test: the kinematic errors at t = 0 from
`controller.kinematics.initial_error_ratios` (the loader's barrier check); the reference's
Cartesian position, heading and speeds from central differences of `Trajectory.position`
(not the chained form the start is built from); the rest start's documented offset rule.
"""
import math
from pathlib import Path

import numpy as np
import pytest

from wmr_cosim.controller.kinematics import initial_error_ratios
from wmr_cosim.errors import UserError
from wmr_cosim.cosim.studies.experiments import STARTS, run_names, static_scenario
from wmr_cosim.cosim.studies.study import exchange_set, load_study, study_scenarios

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "studies" / "diverse-trajectories"
H = 1e-4  # s, central differences (error ~ H^2 for the slope, ~ 1e-16 / H^2 for the curvature)


@pytest.fixture(scope="module")
def base():
    return study_scenarios(load_study(STUDY), 1.0)["cooperative"]


@pytest.fixture(scope="module")
def know(tmp_path_factory):
    """A knowledge file's path (the loader checks that it exists; nothing here reads it)."""
    p = tmp_path_factory.mktemp("k") / "knowledge.npz"
    p.write_bytes(b"")
    return p


def _perms(n):
    return [None] + exchange_set(n, "cyclic")


def _cartesian_reference(traj):
    """(x, y, heading, v, omega) of a trajectory at t = 0 from its position alone (central differences)."""
    p = [np.asarray(traj.position(t), dtype=float) for t in (-2 * H, -H, 0.0, H, 2 * H)]
    d1 = (p[3] - p[1]) / (2 * H)
    d2 = (p[3] - 2 * p[2] + p[1]) / (H * H)
    v = float(np.hypot(*d1))
    omega = float((d1[0] * d2[1] - d1[1] * d2[0]) / v ** 2)  # heading rate of a planar curve
    return float(p[2][0]), float(p[2][1]), math.atan2(d1[1], d1[0]), v, omega


@pytest.mark.parametrize("perm", range(4))
def test_reference_start_has_every_error_zero_and_the_references_velocity(base, know, perm):
    p = _perms(base.n_robots)[perm]
    sc = static_scenario(base, know, "s", p, shift=(0, 1, 2), start="reference")
    for r, robot in enumerate(sc.robots):
        j = r if p is None else p[r]
        assert robot.trajectory == base.robots[j].trajectory
        ratios = initial_error_ratios(sc.controller, robot.make_trajectory(), robot.x0, robot.xi0)
        assert np.all(np.abs(ratios) < 1e-9), (robot.name, ratios)
        x, y, th, v, om = robot.initial_pose()
        xr, yr, thr, vr, omr = _cartesian_reference(robot.make_trajectory())
        assert x == pytest.approx(xr, abs=1e-12) and y == pytest.approx(yr, abs=1e-12)
        assert math.remainder(th - thr, 2 * math.pi) == pytest.approx(0.0, abs=1e-7)
        assert v == pytest.approx(vr, rel=1e-6) and om == pytest.approx(omr, rel=1e-4, abs=1e-5)


def test_rest_start_keeps_the_offset_and_starts_at_rest(base, know):
    """The paper's start (the default): at rest, with the robot's own offset from the trajectory it tracks."""
    p = exchange_set(base.n_robots, "cyclic")[0]
    sc = static_scenario(base, know, "s", p, shift=(0, 1, 2))
    assert sc == static_scenario(base, know, "s", p, shift=(0, 1, 2), start="rest")
    for r, robot in enumerate(sc.robots):
        assert robot.xi0 == (0.0, 0.0)
        off_own = np.subtract(base.robots[r].x0, base.robots[r].make_trajectory().chained(0.0)[:3])
        off_new = np.subtract(robot.x0, robot.make_trajectory().chained(0.0)[:3])
        assert np.allclose(off_own, off_new, atol=1e-12)
        assert max(initial_error_ratios(sc.controller, robot.make_trajectory(), robot.x0, robot.xi0)) > 0.1


def test_unknown_start_is_refused(base, know):
    with pytest.raises(UserError, match="start: expected one of rest, reference"):
        static_scenario(base, know, "s", start="lead-in")


def test_run_names_per_start():
    names = run_names({"21": (1, 0)}, STARTS)
    assert len(names) == len(set(names)) == 4 + 2 * 4
    assert "static-cooperative" in names and "exchange-21-decentralized-from-reference" in names
    assert run_names({"21": (1, 0)}) == names[:8]  # a rest-only study keeps the paper's names


@pytest.mark.parametrize("value, fragment", [
    ('["rest", "lead-in"]', "study.starts: unknown start 'lead-in'"),
    ('["rest", "rest"]', "lists a start twice"),
    ("[]", "study.starts: expected a non-empty list"),
    ('"rest"', "study.starts: expected a non-empty list"),
    ('["rest"]\nstatic_duration = -1.0', "study.static_duration: expected seconds > 0"),
])
def test_bad_starts_are_one_line_exit_2(tmp_path, capsys, value, fragment):
    from wmr_cosim.cosim.cli import main

    (tmp_path / "study.toml").write_text(f'[study]\nname = "x"\ncooperative = "{STUDY / "cooperative.toml"}"\n'
                                         f'decentralized = "{STUDY / "decentralized.toml"}"\nstarts = {value}\n')
    assert main(["study", str(tmp_path), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and fragment in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_the_diverse_study_runs_both_starts_with_shorter_static_runs():
    st = load_study(STUDY)
    assert st["starts"] == ("rest", "reference") and 0 < st["static_duration"] < st["duration"]
