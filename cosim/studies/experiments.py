"""The paper's experiments end to end (`wmr-cosim paper`).

Runs, each a full co-simulation (FMUs, controller nodes, modelled CAN FD bus):

    cooperative            learning with the consensus weight law (39)         Figs. 3-6
    decentralized          learning with (40) (rho = 0)                        Figs. 12-14 (learning part)
    static-cooperative     static controller (58) with the cooperative W_bar   Figs. 7-8
    static-decentralized   static controller (58) with the decentralized W_bar
    exchange-{A,B}-{cooperative,decentralized}
                           the robots swap trajectories (A: 1->2, 2->3, 3->1; B: 1->3, 2->1, 3->2),
                           each keeping its own W_bar, static controller         Figs. 9-11, 13-14
    cooperative-frozen-beta, decentralized-frozen-beta
                           learning with beta_hat frozen at nominal (the NN alone; docs/errata.md)

and the offline approximation error of every robot's W_bar on its own NN-input orbit and on
the other robots' orbits (sampled X and true f from the last 10 % of the learning runs),
for both kinds of knowledge, with the ratio decentralized / cooperative on foreign orbits.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from wmr_cosim.controller import RBFNetwork, load_knowledge
from wmr_cosim.errors import UserError

from .executor import Executor, RunJob, finished_metrics
from ..records.rundir import check_results_dir, record_sizes, results_lock, write_json_atomic
from ..run import fit_window, run_scenario
from ..scenario import Scenario, load_scenario

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "scenarios"
PERMUTATIONS = {"A": (1, 2, 0), "B": (2, 0, 1)}  # robot r takes trajectory PERM[r] (0-based)


def paper_scenarios(duration: float | None = None) -> dict[str, Scenario]:
    out = {}
    for name, file in [("cooperative", "paper-cooperative.toml"), ("decentralized", "paper-decentralized.toml"),
                       ("cooperative-frozen-beta", "paper-cooperative-frozen-beta.toml"),
                       ("decentralized-frozen-beta", "paper-decentralized-frozen-beta.toml")]:
        sc = load_scenario(SCENARIO_DIR / file)
        if duration is not None:
            sc = sc.with_overrides({"run.duration": float(duration),
                                    "run.knowledge_window": [0.9 * float(duration), float(duration)]})
        out[name] = fit_window(sc)
    return out


def window_steps(sc: Scenario) -> int:
    """Control steps k (t = k dt, 0 <= k < n_steps) inside the knowledge window [t1, t2]: the
    samples of W_bar (`controller.KnowledgeAccumulator`, which compares the same floats)."""
    t1, t2 = sc.run.knowledge_window
    dt, n = sc.run.dt, sc.run.n_steps
    lo = max(0, math.ceil(t1 / dt) - 1)
    return sum(1 for k in range(lo, min(n, math.floor(t2 / dt) + 2)) if t1 <= k * dt <= t2)


def check_knowledge_window(sc: Scenario) -> None:
    """The paper's static runs need the learning runs' knowledge: refuse a window without samples."""
    if sc.run.learning != "static" and window_steps(sc) == 0:
        t1, t2 = sc.run.knowledge_window
        raise UserError(f"--duration: {sc.run.duration:g} s leaves no control step (dt = {sc.run.dt:g} s) in the "
                        f"knowledge window [{t1:g}, {t2:g}] s, so no knowledge is learned for the static runs; "
                        f"use a longer --duration")


STARTS = ("rest", "reference")  # how a static run starts (`static_scenario`)


def start_suffix(start: str) -> str:
    """The run-name suffix of a start: "" for "rest" (the paper's runs keep their names), "-from-reference"."""
    return "" if start == "rest" else f"-from-{start}"


def reference_start(trajectory: dict) -> tuple[tuple[float, float, float], tuple[float, float]]:
    """(x0, xi0) on the reference `trajectory` (a scenario's resolved trajectory table) at t = 0:
    x0 = the desired chained state x_d(0), xi0 = the desired chained velocity xi_d(0). Then
    z1 = z2 = 0, x1e = 0, so the kinematic law gives xi_v = xi_d (controller/kinematics.py:
    alpha = x2d, alpha' = xi2d) and z3 = xi_v - xi = 0: every error is zero and the NN input starts
    on the trajectory's orbit (controller/orbits.py)."""
    from wmr_cosim.controller.trajectory import REF_X1, REF_X2, REF_X3, REF_XI1, REF_XI2, make_trajectory

    ref = make_trajectory(trajectory).chained(0.0)
    return ((float(ref[REF_X1]), float(ref[REF_X2]), float(ref[REF_X3])),
            (float(ref[REF_XI1]), float(ref[REF_XI2])))


def static_scenario(base: Scenario, knowledge: Path, name: str, perm: tuple[int, ...] | None = None,
                    shift: tuple[int, ...] = (2,), start: str = "rest") -> Scenario:
    """The static controller (58) on `knowledge`; with `perm`, robot r tracks trajectory perm[r].

    start = "rest" (the paper's): each robot starts at rest at the same offset from the trajectory
    it tracks as from its own: x0_k - x_dk(0) + x_dk'(0) for the chained components k in `shift`,
    the others kept. The paper's ellipses all start at theta_d = pi/2, x2d = 0 (up to rounding):
    only x3 moves (z1(0) = -0.2); the study's trajectories need all three.
    start = "reference": each robot starts on the trajectory it tracks, with its velocity
    (`reference_start`: every error zero at t = 0), so the NN input is on the orbit from the start."""
    if start not in STARTS:
        raise UserError(f"start: expected one of {', '.join(STARTS)}, got {start!r}")
    # a robot that crosses a barrier stays stopped (0 V) as in the paper's comparison, instead of
    # re-entering on a delayed reference (faults.reentry = "retime", meant for outages)
    ov: dict = {"run.learning": "static", "run.knowledge": str(knowledge), "run.name": name,
                "faults.reentry": "wait"}
    if start == "reference":
        for r in range(base.n_robots):
            tr = dict(base.robots[r if perm is None else perm[r]].trajectory)
            if perm is not None:
                ov[f"robots[{r}].trajectory"] = tr
            x0, xi0 = reference_start(tr)
            ov[f"robots[{r}].x0"] = list(x0)
            ov[f"robots[{r}].xi0"] = list(xi0)
        return base.with_overrides(ov)
    if perm is not None:
        for r, j in enumerate(perm):
            tr = dict(base.robots[j].trajectory)
            ov[f"robots[{r}].trajectory"] = tr
            x0 = list(base.robots[r].x0)
            xd0 = base.robots[r].make_trajectory().chained(0.0)
            xd_new = base.robots[j].make_trajectory().chained(0.0)
            for k in shift:
                x0[k] = x0[k] - xd0[k] + xd_new[k]
            ov[f"robots[{r}].x0"] = [float(v) for v in x0]
    return base.with_overrides(ov)


def offline_approximation(knowledge_files: dict[str, Path], orbit_files: dict[str, Path], spec) -> dict:
    """RMS of f - W_bar_i^T Phi(X) over each robot's orbit samples, relative to RMS f.

    Returns {kind: {robot_i: {orbit_j: rel_err}}} plus, per robot, the mean error on foreign
    orbits and the ratio decentralized / cooperative of those means.
    """
    net = RBFNetwork(spec)
    res: dict = {}
    for kind, kfile in knowledge_files.items():
        kn = load_knowledge(kfile, expect_grid=spec)
        orb = np.load(orbit_files[kind], allow_pickle=False)
        X, F = orb["X"], orb["f"]  # (R, S, 6), (R, S, 2)
        table = {}
        for i, name in enumerate(kn.robots):
            row = {}
            for j, oname in enumerate(kn.robots):
                ok = np.all(np.isfinite(X[j]), axis=1) & np.all(np.isfinite(F[j]), axis=1)
                Xs, Fs = X[j][ok], F[j][ok]
                if len(Xs) == 0:
                    row[oname] = math.nan
                    continue
                step = max(1, len(Xs) // 400)
                Xs, Fs = Xs[::step], Fs[::step]
                pred = np.array([net.phi(x) @ kn.W_bar[i] for x in Xs])
                row[oname] = float(np.sqrt(np.mean((Fs - pred) ** 2)) / np.sqrt(np.mean(Fs ** 2)))
            table[name] = row
        res[kind] = table
    return res


def _foreign_summary(table: dict, names: list[str]) -> dict:
    out = {}
    for kind, rows in table.items():
        own = [rows[n][n] for n in names]
        foreign = [np.mean([rows[n][m] for m in names if m != n]) for n in names]
        out[kind] = {"own_orbit": dict(zip(names, own)), "foreign_orbits_mean": dict(zip(names, foreign))}
    return out


def _finished(d: Path, sc: Scenario) -> dict | None:
    """The metrics of a whole finished run of exactly this scenario in d, else None (`executor.finished_run`:
    the one reuse rule of sweeps and the paper)."""
    return finished_metrics(d, sc)


LEARNING = ("cooperative", "decentralized", "cooperative-frozen-beta", "decentralized-frozen-beta")
PAPER_FILES = ("metrics.json", "report.md", "compare-*.rrd")  # what `run_paper` writes beside its run directories
PAPER_DIRS = ("figures",)


def run_names(exchanges, starts: tuple[str, ...] = ("rest",)) -> list[str]:
    """The run directories of `run_experiments`, in order: learning, then per start static, exchanges."""
    out = list(LEARNING)
    for st in starts:
        sfx = start_suffix(st)
        out += [f"static-{k}{sfx}" for k in ("cooperative", "decentralized")]
        out += [f"exchange-{p}-{k}{sfx}" for p in exchanges for k in ("cooperative", "decentralized")]
    return out


def run_experiments(out: Path, scs: dict[str, Scenario], exchanges: dict[str, tuple[int, ...]], *,
                    shift: tuple[int, ...] = (2,), progress: bool = True, log=print, fresh: bool = False,
                    workers: int | None = 1, scheduler: str | None = None,
                    starts: tuple[str, ...] = ("rest",),
                    static_duration: float | None = None) -> tuple[dict, dict[str, Path]]:
    """The learning runs `scs` (keys `LEARNING`), the static runs on their knowledge, then the
    offline approximation errors; the machinery of `run_paper` and `cosim.studies.study`. On several
    workers a static run starts as soon as the learning run whose knowledge it uses has ended
    (the frozen-beta learning runs, which no run needs, go last); the metrics come in a fixed
    order whatever the order the runs end in.

    Static runs, on the knowledge of "cooperative" and of "decentralized" (adaptive beta), with the
    robots of `scs["cooperative"]`: static-{kind} on the robots' own trajectories, and
    exchange-{name}-{kind} for every exchange, a permutation (robot r takes trajectory perm[r]),
    starting at the same offset from it (`static_scenario`, `shift`); for every start of `starts`
    besides "rest" the same static runs again, started on the reference (names + `start_suffix`).
    `static_duration` (default: the learning runs') sets the static runs' run.duration (the knowledge
    window, unused there, becomes their last 10 %).
    A run directory out/<name> that holds a finished run of the same resolved scenario is reused
    unless `fresh`. Returns ({"duration_s", "experiments", "offline_approximation"}, {name: run dir})."""
    for sc in scs.values():
        check_knowledge_window(sc)
    metrics: dict = {"duration_s": scs["cooperative"].run.duration, "experiments": {}}
    runs: dict[str, Path] = {}
    base = scs["cooperative"]
    order = run_names(exchanges, starts)

    def dependents(name: str) -> dict[str, Scenario]:
        """The static runs on the knowledge of learning run `name` (built once its knowledge exists)."""
        if name not in ("cooperative", "decentralized"):
            return {}
        know = runs[name] / "knowledge.npz"
        out_ = {}
        for st in starts:
            sfx = start_suffix(st)
            out_[f"static-{name}{sfx}"] = static_scenario(base, know, f"static-{name}{sfx}", start=st)
            for pname, perm in exchanges.items():
                rn = f"exchange-{pname}-{name}{sfx}"
                out_[rn] = static_scenario(base, know, rn, perm, shift, start=st)
        if static_duration is not None:
            T = float(static_duration)
            out_ = {k: fit_window(v.with_overrides({"run.duration": T, "run.knowledge_window": [0.9 * T, T]}))
                    for k, v in out_.items()}
        return out_

    def queue(todo: dict[str, Scenario], priority: int) -> dict[str, RunJob]:
        """Jobs for the runs of `todo` that are not finished already; a reused learning run's
        static runs are queued at once."""
        jobs = {}
        for name, sc in todo.items():
            d = out / name
            runs[name] = d
            log(f"[{order.index(name) + 1}] {name}: {sc.run.duration:g} s, learning={sc.run.learning}, "
                f"freeze_beta={sc.controller.freeze_beta}")
            m = None if fresh else _finished(d, sc)
            if m is not None:
                log(f"    reusing {d} (finished run of the same resolved scenario, sha256 {sc.sha256()[:12]})")
                metrics["experiments"][name] = m
                jobs.update(queue(dependents(name), 1))
            else:
                jobs[name] = RunJob(sc.to_toml(), str(d), reuse=False, progress=progress and ex.local,
                                    priority=priority)
        return jobs

    with Executor(workers=workers, scheduler=scheduler) as ex:
        out.mkdir(parents=True, exist_ok=True)  # (once the cluster is there: a --scheduler refused writes nothing)
        # the two learning runs whose knowledge the static runs need first (the cooperative one is
        # the longest), then their static runs as soon as each ends, the frozen-beta runs last
        first = queue({n: scs[n] for n in ("cooperative", "decentralized")}, 2)
        first.update(queue({n: scs[n] for n in LEARNING[2:]}, 0))
        for name, res in ex.run_all(first, more=lambda n, r: queue(dependents(n), 1)):
            if res["status"] == "failed":
                raise UserError(f"{name}: {res['error']}")
            m = metrics["experiments"][name] = res["metrics"]
            worst = max(r["pos_rms_m"] or math.inf for r in m["robots"].values())
            viol = sum(r["constraint_violations"] for r in m["robots"].values())
            log(f"    {name}: wall {m['wall_s']:.1f} s (rtf {m['rtf']:.1f}), worst pos_rms {worst * 1e3:.3f} mm, "
                f"violations {viol}, spread {m['consensus_spread']:.4f}, bus {m['bus']['load_pct']:.1f} %")
    metrics["experiments"] = {name: metrics["experiments"][name] for name in order}
    metrics["offline_approximation"] = offline_summary(runs, base)
    return metrics, runs


def offline_summary(runs: dict[str, Path], base: Scenario) -> dict:
    """`offline_approximation` of the cooperative and decentralized knowledge, adaptive and frozen
    beta, on the orbits of the cooperative run, with the foreign-orbit ratio decentralized /
    cooperative per robot."""
    names = base.names
    spec = base.controller.rbf
    approx = {}
    for suffix in ("", "-frozen-beta"):
        kfiles = {k: runs[k + suffix] / "knowledge.npz" for k in ("cooperative", "decentralized")}
        ofiles = {k: runs[k + suffix] / "orbits.npz" for k in ("cooperative", "decentralized")}
        # orbits of the cooperative run (both kinds track the same trajectories): one common test set
        ofiles = {k: ofiles["cooperative"] for k in ofiles}
        table = offline_approximation(kfiles, ofiles, spec)
        summ = _foreign_summary(table, names)
        ratio = {n: summ["decentralized"]["foreign_orbits_mean"][n] / summ["cooperative"]["foreign_orbits_mean"][n]
                 for n in names}
        approx["frozen_beta" if suffix else "adaptive_beta"] = {"relative_rms_error": table, "summary": summ,
                                                                 "foreign_ratio_dec_over_coop": ratio}
    return approx


def run_paper(out: str | Path, duration: float | None = None, *, progress: bool = True, log=print,
              fresh: bool = False, workers: int | None = 1, scheduler: str | None = None) -> dict:
    """Run every experiment (reusing finished runs of identical scenarios unless `fresh`).

    The runs go to the executor (`cosim.studies.executor`: `workers` processes of an embedded Dask
    cluster, or `scheduler`'s cluster; `workers=1`: here, one after the other): the cooperative
    and decentralized learning runs first, each one's three static and exchange runs as soon as
    its knowledge exists, the frozen-beta learning runs last. Every run is deterministic,
    so the metrics do not depend on the number of workers (only wall_s and rtf do)."""
    out = Path(out).resolve()  # the static scenarios name knowledge files by absolute path
    # a new or empty --out, or an earlier paper's: never a run directory or one holding the user's files
    check_results_dir(out, PAPER_FILES, PAPER_DIRS + tuple(run_names(PERMUTATIONS)), "paper")
    with results_lock(out, "paper"):
        scs = paper_scenarios(duration)
        t_all = time.perf_counter()
        metrics, runs = run_experiments(out, scs, PERMUTATIONS, progress=progress, log=log, fresh=fresh,
                                        workers=workers, scheduler=scheduler)
        metrics["verdicts"] = verdicts(metrics)
        metrics["verdict_scope"] = scope = verdict_scope(metrics["duration_s"])
        metrics["verdict_status"] = verdict_status(metrics["verdicts"], scope)
        from ..compare import write_paper_recordings
        # the verdicts into each trace.rrd, and the compare-*.rrd
        write_paper_recordings(out, runs, metrics["verdict_status"], note=scope["reason"])
        for d in runs.values():
            record_sizes(d, ("trace.rrd",))  # so that the next paper reuses these runs
        metrics["wall_s"] = time.perf_counter() - t_all
        write_json_atomic(out / "metrics.json", metrics)
        from .report import write_report
        write_report(out, metrics, runs)
        return metrics


def paper_duration() -> float:
    """The length of the paper's runs (scenarios/paper-cooperative.toml's run.duration: 500 s), the
    length the thresholds of `verdicts` are the paper's for."""
    return float(load_scenario(SCENARIO_DIR / "paper-cooperative.toml").run.duration)


def verdict_scope(duration_s: float) -> dict:
    """Whether the paper's thresholds judge runs of `duration_s` seconds.

    They are the paper's figures after 500 s of learning (pos_rms <= 1 mm, consensus spread <= 0.01,
    ...): shorter runs have not learned that far, so a MISS there says nothing about the claim (and a
    PASS little). Below the paper's length every verdict is "N/A" with this reason; the figures are
    still in the report. `tests/test_claims.py` holds thresholds measured for 60 s / 12 s runs."""
    need = paper_duration()
    applies = float(duration_s) >= need - 1e-9
    reason = None if applies else (
        f"not applicable: the thresholds are the paper's, for runs of {need:g} s, and these ran {float(duration_s):g} s "
        f"(run `wmr-cosim paper` without --duration, or with --duration {need:g} or more, to judge them)")
    return {"applies": applies, "paper_duration_s": need, "duration_s": float(duration_s), "reason": reason}


def verdict_status(v: dict[str, bool], scope: dict) -> dict[str, str]:
    """Each verdict as reported: "PASS" or "MISS" where the thresholds apply (`verdict_scope`), else "N/A"."""
    return {k: ("PASS" if ok else "MISS") if scope["applies"] else "N/A" for k, ok in v.items()}


def verdicts(m: dict) -> dict:
    """The paper's claims judged by its thresholds on the figures of `m` (True: met). Meaningful for
    runs of the paper's length only (`verdict_scope`, `verdict_status`)."""
    ex = m["experiments"]

    def worst(name, key="pos_rms_m"):
        return max(r[key] for r in ex[name]["robots"].values())

    def viol(name):
        return sum(r["constraint_violations"] for r in ex[name]["robots"].values())

    v = {}
    v["cooperative: no violation, pos_rms <= 1e-3 m, spread <= 1e-2"] = (
        viol("cooperative") == 0 and worst("cooperative") <= 1e-3 and ex["cooperative"]["consensus_spread"] <= 1e-2)
    v["decentralized: no violation, spread >= 0.2"] = (
        viol("decentralized") == 0 and ex["decentralized"]["consensus_spread"] >= 0.2)
    for p, perm in PERMUTATIONS.items():
        c = f"exchange-{p}-cooperative"
        d = f"exchange-{p}-decentralized"
        v[f"{c}: no violation, pos_rms <= 1e-2 m"] = viol(c) == 0 and worst(c) <= 1e-2
        # robots moved to or from trajectory 3 (index 2)
        moved = [r for r, j in enumerate(perm) if j == 2 or r == 2]
        rc = list(ex[c]["robots"].values())
        rd = list(ex[d]["robots"].values())
        v[f"{d}: robots moved to/from trajectory 3 violate or track >= 10x worse than with cooperative knowledge"] = all(
            rd[r]["constraint_violations"] > 0 or rd[r]["pos_rms_m"] >= 10 * rc[r]["pos_rms_m"] for r in moved)
    fr = m["offline_approximation"]["frozen_beta"]["foreign_ratio_dec_over_coop"]
    v["offline error on foreign orbits, decentralized / cooperative >= 10 (frozen beta)"] = min(fr.values()) >= 10
    return v
