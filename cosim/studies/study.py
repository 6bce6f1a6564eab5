"""Studies beyond the paper: the paper's experiment design on other robots (`wmr-cosim study`).

A study directory holds `study.toml` and two learning scenarios (format: studies/README.md):

    [study]
    name = "diverse-trajectories"
    cooperative = "cooperative.toml"      # law (39); its robots are the study's
    decentralized = "decentralized.toml"  # law (40), the same robots
    exchanges = "cyclic"                  # or "derangements"
    duration = 100.0                      # s per run (optional; default: the scenarios' run.duration)

and `run_study` runs, as `wmr-cosim paper` does (the same machinery, `experiments.run_experiments`):

    cooperative, decentralized                    learning, beta_hat adaptive
    cooperative-frozen-beta, decentralized-frozen-beta
                                                  learning, beta_hat frozen at nominal
    static-{cooperative,decentralized}            the static controller (58) on W_bar, own trajectories
    exchange-<perm>-{cooperative,decentralized}   the same with the robots' trajectories permuted:
                                                  <perm> lists, 1-based, the trajectory robot 1, 2, ...
                                                  takes (exchange-2341: robot 1 -> trajectory 2, ...)

then the offline foreign-orbit errors (W_bar of robot i on the NN-input orbit of robot j, f from
the cooperative run; beta_hat adaptive and frozen), the matrices knowledge x trajectory of the
static runs (pos_rms, violations, max |z|/l_e), the orbit distances, plots, and report.md with
the verdict. DIR/metrics.json holds all of it; DIR/table.csv one row per (kind, robot,
trajectory) of the static runs. Finished run directories of the same resolved scenarios are
reused, so a killed study continues where it stopped.

Exchange sets (`exchange_set`): "cyclic", the n - 1 cyclic shifts r -> (r + s) mod n, each robot's
knowledge on every other trajectory exactly once (a Latin square: n (n - 1) pairs in n - 1 runs);
"derangements", every permutation without a fixed point (9 for 4 robots, each pair 3 times).
Static robots share no weights, so a robot's run depends on its knowledge and its trajectory
only (tests/test_study.py checks this bit for bit); the cyclic shifts then cover what all
derangements would.
"""
from __future__ import annotations

import csv
import io
import itertools
import math
import re
import time
from pathlib import Path

import numpy as np

from wmr_cosim.errors import UserError

from .experiments import LEARNING, STARTS, run_experiments, run_names, start_suffix
from ..records.rundir import atomic_write, check_results_dir, results_lock, write_json_atomic
from ..run import fit_window
from ..scenario import Scenario, ScenarioError, load_scenario
from .sweep import read_toml

__all__ = ["StudyError", "load_study", "study_scenarios", "exchange_set", "exchange_name", "run_study"]

EXCHANGE_SETS = ("cyclic", "derangements")
MAX_EXCHANGE_RUNS = 100_000  # = sweep.MAX_POINTS: runs a study may plan
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class StudyError(UserError, ValueError):
    """A bad study directory or file: one line naming the field."""


def derangement_count(n: int) -> int:
    """!n, the permutations of n without a fixed point (!n = (n - 1) (!(n-1) + !(n-2)))."""
    a, b = 1, 0  # !0, !1
    if n == 0:
        return a
    for k in range(2, n + 1):
        a, b = b, (k - 1) * (a + b)
    return b


def exchange_set(n: int, kind: str = "cyclic") -> list[tuple[int, ...]]:
    """The permutations of the exchange runs for n robots (robot r takes trajectory perm[r]).

    The derangements are counted before they are listed (there are !n of them, e.g. 9.7e34 for
    32 robots): more than `MAX_EXCHANGE_RUNS` runs (two per permutation) is a StudyError, as a
    sweep refuses more than its `MAX_POINTS` runs."""
    if kind == "cyclic":
        return [tuple((r + s) % n for r in range(n)) for s in range(1, n)]
    if kind == "derangements":
        count = derangement_count(n)
        if 2 * count > MAX_EXCHANGE_RUNS:
            raise StudyError(f"study.exchanges: \"derangements\" of {n} robots are {count:.3g} permutations, "
                             f"{2 * count:.3g} exchange runs (at most {MAX_EXCHANGE_RUNS}); use \"cyclic\" "
                             f"({n - 1} permutations put every robot's knowledge on every other trajectory once)")
        return [p for p in itertools.permutations(range(n)) if all(p[r] != r for r in range(n))]
    raise StudyError(f"study.exchanges: expected one of {', '.join(EXCHANGE_SETS)}, got {kind!r}")


def exchange_name(perm: tuple[int, ...]) -> str:
    """'2341' for (1, 2, 3, 0): the 1-based trajectory of robot 1, 2, ... (comma-separated from 10 robots)."""
    sep = "," if len(perm) >= 10 else ""
    return sep.join(str(j + 1) for j in perm)


def load_study(path: str | Path) -> dict:
    """The study file (a study directory means DIR/study.toml): {name, cooperative, decentralized, exchanges}."""
    path = Path(path)
    if path.is_dir():
        path = path / "study.toml"
    data = read_toml(path, StudyError)
    st = data.get("study")
    if set(data) != {"study"} or not isinstance(st, dict):
        raise StudyError(f"{path}: expected exactly one table [study]")
    for k in st:
        if k not in ("name", "cooperative", "decentralized", "exchanges", "duration", "starts", "static_duration"):
            raise StudyError(f"study.{k}: unknown field")
    name = st.get("name")
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise StudyError(f"study.name: expected a name of letters, digits, _ - . (at most 64), got {name!r}")
    dur = st.get("duration")
    if dur is not None and (isinstance(dur, bool) or not isinstance(dur, (int, float)) or not 0 < dur < 1e7):
        raise StudyError(f"study.duration: expected seconds > 0, got {dur!r}")
    sdur = st.get("static_duration")
    if sdur is not None and (isinstance(sdur, bool) or not isinstance(sdur, (int, float)) or not 0 < sdur < 1e7):
        raise StudyError(f"study.static_duration: expected seconds > 0, got {sdur!r}")
    out = {"name": name, "source": path.resolve(), "exchanges": st.get("exchanges", "cyclic"),
           "static_duration": float(sdur) if sdur is not None else None,
           "duration": float(dur) if dur is not None else None, "starts": parse_starts(st.get("starts", ["rest"]))}
    if out["exchanges"] not in EXCHANGE_SETS:
        raise StudyError(f"study.exchanges: expected one of {', '.join(EXCHANGE_SETS)}, got {out['exchanges']!r}")
    for kind in ("cooperative", "decentralized"):
        f = st.get(kind)
        if not isinstance(f, str) or not f:
            raise StudyError(f"study.{kind}: required (a scenario file, relative to the study file)")
        p = (path.resolve().parent / f).resolve()
        if not p.is_file():
            raise StudyError(f"study.{kind}: file not found: {p}")
        out[kind] = p
    return out


def parse_starts(v) -> tuple[str, ...]:
    """study.starts: a non-empty list of distinct starts of the static runs ("rest", "reference")."""
    if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v):
        raise StudyError(f"study.starts: expected a non-empty list of strings from {', '.join(STARTS)}, got {v!r}")
    for x in v:
        if x not in STARTS:
            raise StudyError(f"study.starts: unknown start {x!r} (expected {', '.join(STARTS)})")
    if len(set(v)) != len(v):
        raise StudyError(f"study.starts: {v!r} lists a start twice")
    return tuple(v)


def study_scenarios(study: dict, duration: float | None = None) -> dict[str, Scenario]:
    """The four learning scenarios (keys `experiments.LEARNING`); frozen beta = the same scenario with
    controller.freeze_beta = true and "-frozen-beta" appended to its run name. `duration` (else the
    study file's, else the scenarios' own) sets run.duration, and the knowledge window to its last 10 %."""
    duration = duration if duration is not None else study.get("duration")
    out = {}
    for kind in ("cooperative", "decentralized"):
        try:
            sc = load_scenario(study[kind])
        except ScenarioError as exc:
            raise StudyError(f"study.{kind}: {study[kind]}: {exc}") from None
        want = "cooperative" if kind == "cooperative" else "decentralized"
        if sc.run.learning != want:
            raise StudyError(f"study.{kind}: {study[kind].name} has run.learning = {sc.run.learning!r}, "
                             f"expected {want!r}")
        if duration is not None:
            sc = sc.with_overrides({"run.duration": float(duration),
                                    "run.knowledge_window": [0.9 * float(duration), float(duration)]})
        out[kind] = fit_window(sc)
        out[f"{kind}-frozen-beta"] = out[kind].with_overrides(
            {"controller.freeze_beta": True, "run.name": f"{sc.run.name}-frozen-beta"})
    coop, dec = out["cooperative"], out["decentralized"]
    if coop.to_dict()["robots"] != dec.to_dict()["robots"]:
        raise StudyError(f"study.decentralized: {study['decentralized'].name} must have the same robots "
                         f"(names, trajectories, x0, plants) as {study['cooperative'].name}")
    if coop.n_robots < 2:
        raise StudyError(f"study.cooperative: {study['cooperative'].name}: a study needs at least 2 robots")
    return {k: out[k] for k in LEARNING}


# -- the study ---------------------------------------------------------------------------------

# thresholds of the verdict, fixed before the study was run (studies/README.md, "Studies")
FOREIGN_OVER_OWN_MAX = 2.0  # generalises: pos_rms on a foreign trajectory <= 2x that trajectory's own knowledge's
DEC_OVER_COOP_MIN = 10.0  # the paper's contrast: decentralized knowledge >= 10x worse (or crosses a barrier)


def _robot(m: dict, name: str) -> dict:
    r = m["robots"][name]
    pos = r.get("pos_rms_m")
    zmax = r.get("z_max_ratio") or []
    return {"pos_rms_m": float(pos) if pos is not None else math.nan,
            "violations": int(r.get("constraint_violations") or 0),
            "z_max_ratio": max((float(z) for z in zmax if z is not None), default=math.nan)}


def static_matrices(experiments: dict, names: list[str], exchanges: dict[str, tuple[int, ...]],
                    suffix: str = "") -> dict:
    """{kind: {"pos_rms_m" | "violations" | "z_max_ratio" | "runs": n x n}}: row i = robot i with its
    W_bar, column j = on trajectory j; the diagonal from static-{kind}, the rest from the exchanges
    (the runs of one start: run names + `suffix`, `experiments.start_suffix`).
    A cell covered by several runs (derangements) keeps the worst value; "spread_pos_rms_m" is the
    largest difference between the runs of one cell (0 when the robots do not interact)."""
    n = len(names)
    out = {}
    for kind in ("cooperative", "decentralized"):
        cells: dict[tuple[int, int], list[dict]] = {}
        for i, nm in enumerate(names):
            run = f"static-{kind}{suffix}"
            cells.setdefault((i, i), []).append(dict(_robot(experiments[run], nm), run=run))
        for pname, perm in exchanges.items():
            run = f"exchange-{pname}-{kind}{suffix}"
            for i, nm in enumerate(names):
                cells.setdefault((i, perm[i]), []).append(dict(_robot(experiments[run], nm), run=run))
        M = {k: [[math.nan] * n for _ in range(n)] for k in ("pos_rms_m", "violations", "z_max_ratio")}
        runs = [[[] for _ in range(n)] for _ in range(n)]
        spread = 0.0
        for (i, j), vals in cells.items():
            pos = [v["pos_rms_m"] for v in vals]
            M["pos_rms_m"][i][j] = max(pos)
            M["violations"][i][j] = max(v["violations"] for v in vals)
            M["z_max_ratio"][i][j] = max(v["z_max_ratio"] for v in vals)
            runs[i][j] = [v["run"] for v in vals]
            spread = max(spread, max(pos) - min(pos))
        out[kind] = dict(M, runs=runs, spread_pos_rms_m=spread)
    return out


def verdicts(mats: dict, approx: dict, names: list[str]) -> dict:
    """The study's verdicts (bools) and the figures behind them."""
    n = len(names)
    off = [(i, j) for i in range(n) for j in range(n) if i != j]
    c, d = mats["cooperative"], mats["decentralized"]
    fig: dict = {}
    fig["coop_foreign_violations"] = sum(c["violations"][i][j] for i, j in off)
    fig["dec_foreign_violations"] = sum(d["violations"][i][j] for i, j in off)
    # pos_rms of robot i's knowledge on trajectory j over that of trajectory j's own knowledge (static)
    fig["coop_foreign_over_own"] = max(c["pos_rms_m"][i][j] / c["pos_rms_m"][j][j] for i, j in off)
    fig["dec_foreign_over_own"] = max(d["pos_rms_m"][i][j] / d["pos_rms_m"][j][j] for i, j in off)
    dec_worse = [d["violations"][i][j] > 0 or d["pos_rms_m"][i][j] >= DEC_OVER_COOP_MIN * c["pos_rms_m"][i][j]
                 for i, j in off]
    fig["dec_worse_cells"] = sum(dec_worse)
    fig["cells"] = len(off)
    fig["coop_own_violating_robots"] = sum(1 for i in range(n) if c["violations"][i][i] > 0)
    fig["dec_own_violating_robots"] = sum(1 for i in range(n) if d["violations"][i][i] > 0)
    fig["coop_foreign_violating_cells"] = sum(1 for i, j in off if c["violations"][i][j] > 0)
    fig["dec_foreign_violating_cells"] = sum(1 for i, j in off if d["violations"][i][j] > 0)
    fig["robots"] = n
    fr = approx["frozen_beta"]["foreign_ratio_dec_over_coop"]
    fig["offline_ratio_frozen_min"] = min(fr.values())
    co = approx["frozen_beta"]["summary"]["cooperative"]
    fig["offline_coop_foreign_over_own_max"] = max(co["foreign_orbits_mean"][nm] / co["own_orbit"][nm] for nm in names)
    v = {
        "cooperative knowledge: no violation on any foreign trajectory": fig["coop_foreign_violations"] == 0,
        f"cooperative knowledge: pos_rms on every foreign trajectory <= {FOREIGN_OVER_OWN_MAX:g}x that "
        "trajectory's own cooperative knowledge": bool(fig["coop_foreign_over_own"] <= FOREIGN_OVER_OWN_MAX),
        f"offline, frozen beta: every cooperative W_bar's error on foreign orbits <= {FOREIGN_OVER_OWN_MAX:g}x "
        "on its own": bool(fig["offline_coop_foreign_over_own_max"] <= FOREIGN_OVER_OWN_MAX),
        f"decentralized knowledge on every foreign trajectory: a violation or pos_rms >= {DEC_OVER_COOP_MIN:g}x "
        "the cooperative knowledge's": all(dec_worse),
        f"offline error on foreign orbits, decentralized / cooperative >= {DEC_OVER_COOP_MIN:g} (frozen beta)":
            bool(fig["offline_ratio_frozen_min"] >= DEC_OVER_COOP_MIN),
    }
    return {"verdicts": v, "figures": fig}


START_PHRASE = {"rest": "started from rest", "reference": "started on the reference"}


def answer(v: dict, f: dict, approx: dict, duration: float, start: str = "rest") -> str:
    """The answer to "does cooperative knowledge generalise to distinct orbits?", from the verdicts and
    their figures (`verdicts`) of the static runs of one start."""
    ok = list(v.values())
    n, cells = f["robots"], f["cells"]
    co = approx["frozen_beta"]["summary"]["cooperative"]
    own = list(co["own_orbit"].values())
    foreign = list(co["foreign_orbits_mean"].values())
    ratio = list(approx["frozen_beta"]["foreign_ratio_dec_over_coop"].values())
    offline = (f"Offline (β̂ frozen), cooperative W̄ approximates f with a relative error of {min(own):.3f}–"
               f"{max(own):.3f} on its own orbit and {min(foreign):.3f}–{max(foreign):.3f} on the others' (mean); "
               f"decentralized W̄ is {min(ratio):.2f}–{max(ratio):.2f} times worse there.")
    closed = (f"Closed loop (static controller (58), {duration:g} s of learning, {START_PHRASE[start]}): "
              f"with cooperative knowledge "
              f"{f['coop_own_violating_robots']} of {n} robots cross a barrier on their own trajectory and "
              f"{f['coop_foreign_violating_cells']} of {cells} (knowledge, foreign trajectory) cells cross; with "
              f"decentralized knowledge {f['dec_own_violating_robots']} of {n} and {f['dec_foreign_violating_cells']} "
              f"of {cells}.")
    if ok[0] and ok[1]:
        head = "Yes." if ok[3] and ok[4] else "Yes, but not because of cooperation alone (see the verdicts)."
    elif ok[0]:
        head = ("Partly: no violation, but some foreign trajectories are tracked clearly worse than with their own "
                "knowledge.")
    elif f["coop_own_violating_robots"]:
        head = (f"No, not after {duration:g} s of learning: the cooperative W̄ does not even keep the static "
                "controller inside the barriers on the robots' own trajectories.")
    else:
        head = "No: with cooperative knowledge some robot crosses a barrier on another robot's trajectory."
    return f"{head} {closed} {offline}"


STUDY_FILES = ("metrics.json", "table.csv", "report.md")  # what `run_study` writes beside its run directories
STUDY_DIRS = ("plots",)


def run_study(path: str | Path, out: str | Path, duration: float | None = None, *, progress: bool = True,
              log=print, fresh: bool = False, workers: int | None = 1, scheduler: str | None = None,
              exchanges: str | None = None) -> dict:
    """Run the study in `path` (a directory with study.toml, or the file) into `out`."""
    study = load_study(path)
    kind = exchanges or study["exchanges"]
    out = Path(out).resolve()  # the static scenarios name knowledge files by absolute path
    scs = study_scenarios(study, duration)
    base = scs["cooperative"]
    names = base.names
    ex = {exchange_name(p): p for p in exchange_set(base.n_robots, kind)}
    starts = study["starts"]
    check_results_dir(out, STUDY_FILES, STUDY_DIRS + tuple(run_names(ex, STARTS)), "study")
    with results_lock(out, "study"):
        t0 = time.perf_counter()
        metrics, runs = run_experiments(out, scs, ex, shift=(0, 1, 2), progress=progress, log=log, fresh=fresh,
                                        workers=workers, scheduler=scheduler, starts=starts,
                                        static_duration=study["static_duration"])
        metrics = {"study": study["name"], "exchange_set": kind, "static_duration_s": study["static_duration"],
                   "exchanges": {k: list(p) for k, p in ex.items()}, "robots": names, "starts": list(starts),
                   **metrics}
        metrics["by_start"] = {}
        for st in starts:
            mats = static_matrices(metrics["experiments"], names, ex, start_suffix(st))
            res = {"static_matrices": mats, **verdicts(mats, metrics["offline_approximation"], names)}
            res["answer"] = answer(res["verdicts"], res["figures"], metrics["offline_approximation"],
                                   metrics["duration_s"], st)
            metrics["by_start"][st] = res
        # the first start's results also at the top level (the layout of studies with one start)
        metrics.update({k: v for k, v in metrics["by_start"][starts[0]].items()})
        metrics["orbit_distances"] = _orbit_distances(base)
        metrics["wall_s"] = time.perf_counter() - t0
        write_json_atomic(out / "metrics.json", metrics)
        _write_table(out, metrics["by_start"], names)
        write_report(out, metrics)
        return metrics


def _orbit_distances(sc: Scenario) -> dict:
    from wmr_cosim.controller.orbits import distance_table, nn_orbit

    tab = distance_table({r.name: nn_orbit(r.make_trajectory()) for r in sc.robots}, sc.controller.rbf)
    return {f"{a}|{b}": v for (a, b), v in tab.items()}


def _write_table(out: Path, by_start: dict, names: list[str]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["start", "knowledge", "robot", "trajectory", "runs", "pos_rms_m", "own_pos_rms_m", "foreign_over_own",
                "violations", "z_max_ratio"])
    for st, res in by_start.items():
        for kind, M in res["static_matrices"].items():
            for i, a in enumerate(names):
                for j, b in enumerate(names):
                    own = M["pos_rms_m"][j][j]
                    w.writerow([st, kind, a, b, " ".join(M["runs"][i][j]), repr(M["pos_rms_m"][i][j]), repr(own),
                                repr(M["pos_rms_m"][i][j] / own), M["violations"][i][j],
                                repr(M["z_max_ratio"][i][j])])
    data = buf.getvalue().encode()
    atomic_write(out / "table.csv", lambda fh: fh.write(data))


# -- report ------------------------------------------------------------------------------------

def _mm(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{x * 1e3:.3g}"


def _matrix_md(names: list[str], cell) -> list[str]:
    lines = ["| knowledge of \\ on trajectory of | " + " | ".join(names) + " |",
             "| --- |" + " --- |" * len(names)]
    for i, a in enumerate(names):
        lines.append(f"| {a} | " + " | ".join(cell(i, j) for j in range(len(names))) + " |")
    return lines


def write_report(out: Path, m: dict) -> Path:
    names = m["robots"]
    by_start = m.get("by_start") or {"rest": {k: m[k] for k in ("static_matrices", "verdicts", "figures", "answer")}}
    plots = _plots(out, m, by_start)
    L = [f"# Study {m['study']}", "",
         f"{m['duration_s']:g} s of learning per run; {len(m['experiments'])} co-simulations (WMRPlant FMUs, "
         "controller nodes, NN weights over the modelled CAN FD bus), study wall time "
         f"{m['wall_s']:.0f} s (finished runs reused). Exchange set `{m['exchange_set']}`: "
         + ", ".join(f"`exchange-{k}`" for k in m["exchanges"]) + " (robot r takes the trajectory of the r-th "
         "digit). `metrics.json` holds everything below; `table.csv` one row per cell of the matrices.", "",
         "## Does cooperative knowledge generalise to distinct orbits?", ""]
    for st, res in by_start.items():
        L += [f"**Static runs {START_PHRASE[st]}.** " + res["answer"], ""]
    L += ["| verdict | " + " | ".join(START_PHRASE[st] for st in by_start) + " |",
          "| --- |" + " --- |" * len(by_start)]
    for k in next(iter(by_start.values()))["verdicts"]:
        L.append(f"| {k} | " + " | ".join("PASS" if res["verdicts"][k] else "MISS" for res in by_start.values())
                 + " |")
    L.append("")
    for st, res in by_start.items():
        f = res["figures"]
        L += [f"Figures, {START_PHRASE[st]}: steps in violation, summed over the {f['cells']} foreign cells: "
              f"{f['coop_foreign_violations']} (cooperative), {f['dec_foreign_violations']} (decentralized); worst "
              f"foreign/own pos_rms {f['coop_foreign_over_own']:.2f} (cooperative), {f['dec_foreign_over_own']:.2f} "
              f"(decentralized); cells where decentralized knowledge is >= {DEC_OVER_COOP_MIN:g}x worse or crosses: "
              f"{f['dec_worse_cells']} of {f['cells']}; offline foreign-orbit ratio decentralized / cooperative "
              f"(frozen beta) at least {f['offline_ratio_frozen_min']:.2f}.", ""]
    L += ["## Runs", "", "| run | learning | worst pos_rms (mm) | violations | consensus spread | wall (s) | rtf |",
          "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, e in m["experiments"].items():
        pos = [r["pos_rms_m"] for r in e["robots"].values() if r.get("pos_rms_m") is not None]
        L.append(f"| {name} | {e.get('learning', '')} | {_mm(max(pos)) if pos else '-'} | "
                 f"{sum(r['constraint_violations'] for r in e['robots'].values())} | "
                 f"{e.get('consensus_spread', math.nan):.4f} | {e.get('wall_s', math.nan):.0f} | "
                 f"{e.get('rtf', math.nan):.1f} |")
    for st, res in by_start.items():
        for kind in ("cooperative", "decentralized"):
            M = res["static_matrices"][kind]
            L += ["", f"## Static runs on {kind} knowledge, {START_PHRASE[st]}: pos_rms (mm), violations, "
                  "max |z|/l_e", "",
                  "Row: the robot and its W_bar; column: the trajectory it tracks (the diagonal: `static-"
                  f"{kind}{start_suffix(st)}`, its own). Last 10 % of each run.", ""]
            L += _matrix_md(names, lambda i, j, M=M: f"{_mm(M['pos_rms_m'][i][j])}, {M['violations'][i][j]}, "
                                                     f"{M['z_max_ratio'][i][j]:.2f}")
            if M["spread_pos_rms_m"] > 0:
                L += ["", f"Cells covered by several runs differ by up to {_mm(M['spread_pos_rms_m'])} mm."]
    for beta in ("adaptive_beta", "frozen_beta"):
        a = m["offline_approximation"][beta]
        L += ["", f"## Offline approximation error, {beta.replace('_', ' ')}", "",
              "‖f − W̄ᵢᵀΦ(X)‖/‖f‖ on the NN-input samples of robot j's orbit (last 10 % of the cooperative "
              "learning run).", ""]
        for kind in ("cooperative", "decentralized"):
            t = a["relative_rms_error"][kind]
            L += [f"{kind}:", ""] + _matrix_md(names, lambda i, j, t=t: f"{t[names[i]][names[j]]:.3f}") + [""]
        L += ["Foreign-orbit mean, decentralized / cooperative: "
              + ", ".join(f"{n} {a['foreign_ratio_dec_over_coop'][n]:.2f}" for n in names) + "."]
    L += ["", "## Distances between the NN-input orbits (grid spacings, perfect tracking)", "",
          "| A | B | mean | Hausdorff | overlap A | overlap B |", "| --- | --- | --- | --- | --- | --- |"]
    for k, d in m["orbit_distances"].items():
        a, b = k.split("|")
        L.append(f"| {a} | {b} | {d['mean']:.2f} | {d['hausdorff']:.2f} | {d['overlap_ab']:.2f} | "
                 f"{d['overlap_ba']:.2f} |")
    L += ["", "## Plots", ""] + [f"![{p.stem}](plots/{p.name})" for p in plots] + [""]
    text = "\n".join(L).encode()
    atomic_write(out / "report.md", lambda fh: fh.write(text))
    return out / "report.md"


def _plots(out: Path, m: dict, by_start: dict) -> list[Path]:
    """Two figures: the static pos_rms matrices (cooperative, decentralized) and the offline errors with
    the foreign-orbit ratio. Colours on log10 scales; few ticks (plots are most of a rerun's time)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = m["robots"]
    n = len(names)
    d = out / "plots"
    d.mkdir(exist_ok=True)

    def lim(*mats):  # one log10 colour scale for the panels compared side by side
        v = np.concatenate([np.asarray(M, dtype=float).ravel() for M in mats])
        v = np.log10(v[np.isfinite(v) & (v > 0)])
        return (float(v.min()), float(v.max())) if v.size else (None, None)

    def heat(ax, A, title, fmt, viol=None, scale=(None, None)):
        A = np.asarray(A, dtype=float)
        ax.imshow(np.log10(np.where(A > 0, A, np.nan)), cmap="viridis", vmin=scale[0], vmax=scale[1])
        for i in range(n):
            for j in range(n):
                mark = " ✗" if viol is not None and viol[i][j] else ""
                ax.text(j, i, fmt(A[i, j]) + mark, ha="center", va="center", color="w", fontsize=8)
        ax.set_xticks(range(n), names, rotation=30, fontsize=8)
        ax.set_yticks(range(n), names, fontsize=8)
        ax.set_xlabel("on the trajectory of", fontsize=8)
        ax.set_ylabel("W̄ of", fontsize=8)
        ax.set_title(title, fontsize=9)

    files = []
    for st, res in by_start.items():
        fig, axs = plt.subplots(1, 2, figsize=(9, 4.2), layout="constrained")
        sc = lim(*(res["static_matrices"][k]["pos_rms_m"] for k in ("cooperative", "decentralized")))
        sc = tuple(v + 3.0 for v in sc) if sc[0] is not None else sc  # m -> mm
        for ax, kind in zip(axs, ("cooperative", "decentralized")):
            M = res["static_matrices"][kind]
            heat(ax, np.asarray(M["pos_rms_m"]) * 1e3, f"{kind} W̄, {START_PHRASE[st]}: pos_rms (mm), ✗ violation",
                 lambda x: f"{x:.3g}", M["violations"], sc)
        files.append(d / f"static-pos-rms{start_suffix(st)}.png")
        fig.savefig(files[-1], dpi=80)
        plt.close(fig)
    fig, axs = plt.subplots(1, 3, figsize=(13, 4.2), layout="constrained")
    a = m["offline_approximation"]["frozen_beta"]["relative_rms_error"]
    tabs = {kind: [[a[kind][p][q] for q in names] for p in names] for kind in ("cooperative", "decentralized")}
    sc = lim(*tabs.values())
    for ax, kind in zip(axs[:2], ("cooperative", "decentralized")):
        heat(ax, tabs[kind], f"offline ‖f − f̂‖/‖f‖, {kind}, frozen β", lambda x: f"{x:.2f}", scale=sc)
    x = np.arange(n)
    for k, (beta, lab) in enumerate((("adaptive_beta", "adaptive β"), ("frozen_beta", "frozen β"))):
        r = m["offline_approximation"][beta]["foreign_ratio_dec_over_coop"]
        axs[2].bar(x + (k - 0.5) * 0.38, [r[nm] for nm in names], 0.38, label=lab)
    axs[2].axhline(DEC_OVER_COOP_MIN, color="k", lw=0.8, ls="--", label=f"{DEC_OVER_COOP_MIN:g}")
    axs[2].set_yscale("log")
    axs[2].set_xticks(x, names, rotation=30, fontsize=8)
    axs[2].set_title("foreign-orbit error, decentralized / cooperative", fontsize=9)
    axs[2].legend(fontsize=8)
    files.append(d / "offline-errors.png")
    fig.savefig(files[-1], dpi=80)
    plt.close(fig)
    return files
