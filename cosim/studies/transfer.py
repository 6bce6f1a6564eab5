"""Knowledge transfer as a curve of orbit distance (`wmr-cosim study DIR` with a `[transfer]` table).

A transfer study moves one robot's trajectory away from another's in steps and asks, at every
step, whether the knowledge each robot learned carries over to the other's trajectory:

    [transfer]
    name = "transfer-curve"
    cooperative = "cooperative.toml"      # two robots, law (39)
    decentralized = "decentralized.toml"  # the same robots, law (40)
    parameter = "cy"                      # a field of robot 2's trajectory
    values = [0.0, 0.2, 0.4, 0.6, 1.0, 1.2]
    repeat = 3                            # repetitions per value (below)
    seed = 0
    learning_duration = 300.0             # s of learning (knowledge window: the last 10 %)
    static_duration = 40.0                # s of each static run (pos_rms: the last 10 %)
    starts = ["reference"]                # starts of the static runs (experiments.STARTS)

For every value v and repetition r (a "case"): the two learning runs (cooperative, decentralized,
beta_hat adaptive) with robots[1].trajectory.<parameter> = v, then on each one's knowledge the
static controller (58) on the robots' own trajectories and exchanged (robot 1 on trajectory 2,
robot 2 on trajectory 1), for every start; then offline ||f - W_bar_i^T Phi|| / ||f|| of each
W_bar on both robots' orbits (samples of the cooperative learning run).

Repetitions. In a fault-free run `run.seed` changes nothing (it seeds the fault injection and
the SecOC session nonce only), so repetition r varies the runs' initial conditions instead:
r = 0 keeps the scenario files' starts (phase and x0 as written); r >= 1 draws from
numpy's default_rng([seed, r]) each robot's start phase (uniform on [0, 2 pi); it moves the
start along the same orbit, so the orbit distance is unchanged) and its initial offset
z1(0) = -delta, |delta| uniform on [0.1, 0.25] m with a random sign, at rest.

The orbit distance of a value is `controller.orbits.distances` of the two trajectories'
NN-input orbits (perfect tracking; the symmetric mean in RBF grid spacings is the curve's
x axis, the Hausdorff distance and the overlaps are in the table).

Per case the figures are: offline, each W_bar's error on the other orbit over its error on its
own (`offline_foreign_over_own`, the mean of both robots) for cooperative and decentralized
knowledge; closed loop, per start and kind, the exchange run's pos_rms of each robot over the
pos_rms of the own-knowledge run on that trajectory (the worse of both robots) and the robots
crossing a barrier. The criterion, fixed before the runs: knowledge "transfers" at a value
when in every repetition no robot of the exchange crosses a barrier and the foreign/own
pos_rms ratio is <= 2 (`study.FOREIGN_OVER_OWN_MAX`).

Outputs in DIR: `runs/<case>/<run>` (ordinary run directories, reused when finished),
`results.csv` (one row per case), `curve.csv` (one row per value: medians and ranges over the
repetitions), `metrics.json`, `report.md`, `plots/transfer-vs-distance.png`.
"""
from __future__ import annotations

import csv
import io
import math
import re
import time
from pathlib import Path

import numpy as np

from wmr_cosim.errors import UserError

from .executor import Executor, RunJob, finished_metrics
from .experiments import STARTS, offline_approximation, start_suffix, static_scenario
from ..records.rundir import atomic_write, check_results_dir, results_lock, write_json_atomic
from ..run import fit_window
from ..scenario import Scenario, ScenarioError, load_scenario
from .sweep import read_toml

__all__ = ["TransferError", "load_transfer", "is_transfer", "transfer_cases", "orbit_distance", "run_transfer",
           "curve_rows", "plot_curve"]

CRITERION_RATIO = 2.0  # = study.FOREIGN_OVER_OWN_MAX: transfers if foreign/own pos_rms <= 2 and no violation
KINDS = ("cooperative", "decentralized")
OFFSET_RANGE = (0.1, 0.25)  # m: |z1(0)| of repetitions r >= 1
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
_FIELDS = ("name", "cooperative", "decentralized", "parameter", "values", "repeat", "seed", "learning_duration",
           "static_duration", "starts")
FILES = ("metrics.json", "results.csv", "curve.csv", "report.md")
DIRS = ("plots", "runs")


class TransferError(UserError, ValueError):
    """A bad transfer study file: one line naming the field."""


def _study_file(path: Path) -> Path:
    return path / "study.toml" if path.is_dir() else path


def is_transfer(path: str | Path) -> bool:
    """Whether the study file (or directory) holds a `[transfer]` table."""
    p = _study_file(Path(path))
    try:
        return "transfer" in read_toml(p, TransferError)
    except TransferError:
        return False


def _number(st: dict, key: str, lo: float, hi: float, default=None) -> float:
    v = st.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo < v < hi:
        raise TransferError(f"transfer.{key}: expected a number in ({lo:g}, {hi:g}), got {v!r}")
    return float(v)


def _integer(st: dict, key: str, lo: int, hi: int, default: int) -> int:
    v = st.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise TransferError(f"transfer.{key}: expected an integer in [{lo}, {hi}], got {v!r}")
    return v


def load_transfer(path: str | Path) -> dict:
    """The `[transfer]` table of a study file (a directory means DIR/study.toml), validated; every
    case's scenarios are resolved and checked too (`transfer_cases`, kept as "cases"), so a bad
    value is refused before anything runs."""
    path = _study_file(Path(path))
    data = read_toml(path, TransferError)
    st = data.get("transfer")
    if set(data) != {"transfer"} or not isinstance(st, dict):
        raise TransferError(f"{path}: expected exactly one table [transfer]")
    for k in st:
        if k not in _FIELDS:
            raise TransferError(f"transfer.{k}: unknown field")
    name = st.get("name")
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise TransferError(f"transfer.name: expected a name of letters, digits, _ - . (at most 64), got {name!r}")
    out: dict = {"name": name, "source": path.resolve()}
    for kind in KINDS:
        f = st.get(kind)
        if not isinstance(f, str) or not f:
            raise TransferError(f"transfer.{kind}: required (a scenario file, relative to the study file)")
        p = (path.resolve().parent / f).resolve()
        if not p.is_file():
            raise TransferError(f"transfer.{kind}: file not found: {p}")
        out[kind] = p
    par = st.get("parameter")
    if not isinstance(par, str) or not re.match(r"^[a-z_]+$", par or "") or par == "kind":
        raise TransferError(f"transfer.parameter: expected a field of robot 2's trajectory (e.g. \"cy\"), got {par!r}")
    out["parameter"] = par
    vals = st.get("values")
    if (not isinstance(vals, list) or len(vals) < 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in vals)):
        raise TransferError(f"transfer.values: expected a list of at least 2 numbers, got {vals!r}")
    if any(b <= a for a, b in zip(vals, vals[1:])):
        raise TransferError(f"transfer.values: expected strictly increasing numbers, got {vals!r}")
    out["values"] = [float(v) for v in vals]
    out["repeat"] = _integer(st, "repeat", 1, 100, 1)
    out["seed"] = _integer(st, "seed", 0, 2**63 - 1, 0)
    out["learning_duration"] = _number(st, "learning_duration", 0.0, 1e7)
    out["static_duration"] = _number(st, "static_duration", 0.0, 1e7)
    starts = st.get("starts", ["reference"])
    if (not isinstance(starts, list) or not starts or any(s not in STARTS for s in starts)
            or len(set(starts)) != len(starts)):
        raise TransferError(f"transfer.starts: expected a non-empty list of distinct starts from "
                            f"{', '.join(STARTS)}, got {starts!r}")
    out["starts"] = tuple(starts)
    out["cases"] = transfer_cases(out)  # every case resolves and passes the loader's checks
    return out


def _base(t: dict) -> dict[str, Scenario]:
    scs = {}
    for kind in KINDS:
        try:
            sc = load_scenario(t[kind])
        except ScenarioError as exc:
            raise TransferError(f"transfer.{kind}: {t[kind]}: {exc}") from None
        if sc.run.learning != kind:
            raise TransferError(f"transfer.{kind}: {t[kind].name} has run.learning = {sc.run.learning!r}")
        if sc.n_robots != 2:
            raise TransferError(f"transfer.{kind}: {t[kind].name} has {sc.n_robots} robots; a transfer study has 2")
        scs[kind] = sc
    if scs["cooperative"].to_dict()["robots"] != scs["decentralized"].to_dict()["robots"]:
        raise TransferError("transfer.decentralized: must have the same robots as the cooperative scenario")
    from wmr_cosim.controller.trajectory import KINDS as TRAJ, placement_fields

    tr = scs["cooperative"].robots[1].trajectory
    fields = [*TRAJ[tr["kind"]][1], *placement_fields(tr["kind"])]
    if t["parameter"] not in fields or t["parameter"] == "direction":
        raise TransferError(f"transfer.parameter: robot 2's trajectory ({tr['kind']}) has no numeric field "
                            f"{t['parameter']!r} (fields: " + ", ".join(f for f in fields if f != "direction") + ")")
    return scs


def case_name(k: int, r: int) -> str:
    return f"v{k}-r{r}"


def _starts_of(sc: Scenario, rng) -> dict:
    """Overrides of a repetition r >= 1: each robot's start phase and initial offset z1(0) (module docstring)."""
    from wmr_cosim.controller.trajectory import REF_X1, REF_X2, REF_X3, make_trajectory

    ov = {}
    for i, rb in enumerate(sc.robots):
        tr = dict(rb.trajectory, phase=float(rng.uniform(0.0, 2.0 * math.pi)))
        delta = float(rng.uniform(*OFFSET_RANGE)) * (1.0 if rng.uniform() < 0.5 else -1.0)
        ref = make_trajectory(tr).chained(0.0)
        ov[f"robots[{i}].trajectory"] = tr
        ov[f"robots[{i}].x0"] = [float(ref[REF_X1]), float(ref[REF_X2]), float(ref[REF_X3]) + delta]
        ov[f"robots[{i}].xi0"] = [0.0, 0.0]
    return ov


def _moved(sc: Scenario, tr: dict) -> dict:
    """Overrides that put robot 2 on trajectory `tr` at the same chained offset from it as from its own."""
    from wmr_cosim.controller.trajectory import make_trajectory

    rb = sc.robots[1]
    x0 = np.asarray(rb.x0) - rb.make_trajectory().chained(0.0)[:3] + make_trajectory(tr).chained(0.0)[:3]
    return {"robots[1].trajectory": tr, "robots[1].x0": [float(v) for v in x0]}


def transfer_cases(t: dict) -> list[dict]:
    """Every case: {"value_index", "value", "rep", "name", "learning": {kind: Scenario}} in order.
    Robot 2's trajectory gets parameter = value and keeps its chained offset (`_moved`); repetitions
    r >= 1 then draw both robots' start phases and offsets (`_starts_of`)."""
    base = _base(t)
    T = t["learning_duration"]
    out = []
    for k, v in enumerate(t["values"]):
        for r in range(t["repeat"]):
            name = case_name(k, r)
            scs = {}
            for kind in KINDS:
                sc0 = base[kind]
                ov = {"run.duration": T, "run.knowledge_window": [0.9 * T, T],
                      "run.name": f"{t['name']}-{name}-{kind}"[:64],
                      **_moved(sc0, dict(sc0.robots[1].trajectory, **{t["parameter"]: v}))}
                try:
                    sc = sc0.with_overrides(ov)
                    if r > 0:
                        sc = sc.with_overrides(_starts_of(sc, np.random.default_rng([t["seed"], r])))
                except ScenarioError as exc:
                    raise TransferError(f"transfer.values[{k}] = {v:g}, repetition {r}: {exc}") from None
                scs[kind] = fit_window(sc)
            out.append({"value_index": k, "value": v, "rep": r, "name": name, "learning": scs})
    return out


def orbit_distance(sc: Scenario) -> dict:
    """`controller.orbits.distances` of the two robots' NN-input orbits (grid spacings)."""
    from wmr_cosim.controller.orbits import distances, nn_orbit

    a, b = (nn_orbit(r.make_trajectory()) for r in sc.robots)
    return distances(a, b, sc.controller.rbf)


def static_runs(t: dict, case: dict, kind: str, knowledge: Path) -> dict[str, Scenario]:
    """The static runs of one case on `knowledge` (of learning `kind`): own and exchanged, every start."""
    base = case["learning"]["cooperative"]
    T = t["static_duration"]
    out = {}
    for st in t["starts"]:
        sfx = start_suffix(st)
        for what, perm in (("own", None), ("exchange", (1, 0))):
            name = f"{what}-{kind}{sfx}"
            sc = static_scenario(base, knowledge, f"{t['name']}-{case['name']}-{name}"[:64], perm, (0, 1, 2), start=st)
            out[name] = fit_window(sc.with_overrides({"run.duration": T, "run.knowledge_window": [0.9 * T, T]}))
    return out


def _robots(m: dict) -> list[dict]:
    return [{"pos": float(r["pos_rms_m"]) if r.get("pos_rms_m") is not None else math.nan,
             "viol": int(r.get("constraint_violations") or 0)} for r in m["robots"].values()]


def case_figures(t: dict, case: dict, metrics: dict[str, dict], offline: dict) -> dict:
    """The figures of one case (module docstring) from its runs' metrics and the offline table."""
    names = case["learning"]["cooperative"].names
    row: dict = {"case": case["name"], "value": case["value"], "rep": case["rep"]}
    for kind in KINDS:
        tab = offline[kind]
        own = [tab[names[i]][names[i]] for i in range(2)]
        foreign = [tab[names[i]][names[1 - i]] for i in range(2)]
        row[f"offline_own_{kind}"] = float(np.mean(own))
        row[f"offline_foreign_{kind}"] = float(np.mean(foreign))
        row[f"offline_foreign_over_own_{kind}"] = float(np.mean([f / o for f, o in zip(foreign, own)]))
        row[f"learning_pos_rms_max_{kind}"] = max(x["pos"] for x in _robots(metrics[kind]))
        row[f"learning_violations_{kind}"] = sum(x["viol"] for x in _robots(metrics[kind]))
    row["offline_foreign_dec_over_coop"] = row["offline_foreign_decentralized"] / row["offline_foreign_cooperative"]
    for st in t["starts"]:
        sfx = start_suffix(st)
        for kind in KINDS:
            own, ex = _robots(metrics[f"own-{kind}{sfx}"]), _robots(metrics[f"exchange-{kind}{sfx}"])
            # robot i of the exchange tracks trajectory 1 - i; the own run's robot 1 - i tracked it with its own W_bar
            ratios = [ex[i]["pos"] / own[1 - i]["pos"] for i in range(2)]
            row[f"{st}_{kind}_foreign_over_own"] = max(ratios)
            row[f"{st}_{kind}_exchange_violating"] = sum(1 for x in ex if x["viol"] > 0)
            row[f"{st}_{kind}_own_violating"] = sum(1 for x in own if x["viol"] > 0)
            row[f"{st}_{kind}_exchange_pos_rms_max"] = max(x["pos"] for x in ex)
            row[f"{st}_{kind}_transfers"] = bool(row[f"{st}_{kind}_exchange_violating"] == 0
                                                 and row[f"{st}_{kind}_foreign_over_own"] <= CRITERION_RATIO)
    return row


def curve_rows(rows: list[dict], distances: dict[float, dict], starts) -> list[dict]:
    """One row per value: its orbit distance, and per figure the median, min and max over the
    repetitions; `{start}_{kind}_transfers_all` = the criterion held in every repetition."""
    out = []
    for v in sorted({r["value"] for r in rows}):
        rs = [r for r in rows if r["value"] == v]
        d = distances[v]
        c: dict = {"value": v, "distance_mean": d["mean"], "distance_hausdorff": d["hausdorff"],
                   "overlap": min(d["overlap_ab"], d["overlap_ba"]), "repetitions": len(rs)}
        keys = [k for k in rs[0] if k not in ("case", "value", "rep") and not isinstance(rs[0][k], bool)]
        for k in keys:
            x = np.array([r[k] for r in rs], dtype=float)
            c[f"{k}_median"], c[f"{k}_min"], c[f"{k}_max"] = (float(np.median(x)), float(np.min(x)),
                                                              float(np.max(x)))
        for st in starts:
            for kind in KINDS:
                c[f"{st}_{kind}_transfers_all"] = all(r[f"{st}_{kind}_transfers"] for r in rs)
                # repetitions where a robot crosses even with its own knowledge: transfer is not judged there
                c[f"{st}_{kind}_own_crossing_reps"] = sum(1 for r in rs if r[f"{st}_{kind}_own_violating"])
        c["learning_crossing_reps"] = sum(1 for r in rs if r["learning_violations_cooperative"]
                                          or r["learning_violations_decentralized"])
        out.append(c)
    return out


def _csv(rows: list[dict]) -> bytes:
    buf = io.StringIO()
    keys = list(rows[0]) if rows else []
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(keys)
    for r in rows:
        w.writerow([repr(r[k]) if isinstance(r[k], float) else r[k] for k in keys])
    return buf.getvalue().encode()


def plot_curve(curve: list[dict], rows: list[dict], distances: dict[float, dict], starts, path: Path) -> Path:
    """The plot "knowledge transfer against orbit distance": offline foreign/own error and closed-loop
    foreign/own pos_rms against the mean orbit distance, cooperative and decentralized; medians with
    the range over the repetitions, every repetition a dot, exchanges that crossed a barrier an x."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("offline_foreign_over_own", "offline: foreign / own ‖f − W̄ᵀΦ‖/‖f‖", None)]
    panels += [(f"{st}_{{kind}}_foreign_over_own", f"closed loop, started {('from rest' if st == 'rest' else 'on the reference')}:"
                " foreign / own pos_rms", st) for st in starts]
    fig, axs = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.2), layout="constrained", squeeze=False)
    colours = {"cooperative": "C0", "decentralized": "C3"}
    for ax, (key, title, st) in zip(axs[0], panels):
        for j, kind in enumerate(KINDS):
            k = key.format(kind=kind) if "{kind}" in key else f"{key}_{kind}"
            x = np.array([c["distance_mean"] for c in curve])
            med = np.array([c[f"{k}_median"] for c in curve])
            lo = np.array([c[f"{k}_min"] for c in curve])
            hi = np.array([c[f"{k}_max"] for c in curve])
            ax.errorbar(x + (j - 0.5) * 0.015, med, yerr=[med - lo, hi - med], color=colours[kind], marker="o",
                        ms=4, capsize=3, label=kind)
            xs = [distances[r["value"]]["mean"] + (j - 0.5) * 0.015 for r in rows]
            ax.plot(xs, [r[k] for r in rows], ".", color=colours[kind], alpha=0.4, ms=4)
            if st is not None:
                bad = [(distances[r["value"]]["mean"], r[k]) for r in rows if r[f"{st}_{kind}_exchange_violating"]]
                if bad:
                    ax.plot(*zip(*bad), "x", color=colours[kind], ms=8, label=f"{kind}: barrier crossed")
        ax.axhline(CRITERION_RATIO, color="k", lw=0.8, ls="--", label=f"criterion {CRITERION_RATIO:g}")
        ax.set_yscale("log")
        ax.set_xlabel("mean distance between the NN-input orbits (RBF grid spacings)", fontsize=8)
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7)
    fig.suptitle("knowledge transfer against orbit distance", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def run_transfer(path: str | Path, out: str | Path, *, progress: bool = True, log=print, fresh: bool = False,
                 workers: int | None = 1, scheduler: str | None = None) -> dict:
    """Run the transfer study in `path` into `out` (module docstring): every case's learning runs at
    once on the executor, each learning run's static runs as soon as its knowledge exists; finished
    run directories of the same resolved scenario are reused unless `fresh`."""
    t = load_transfer(path)
    cases = t["cases"]
    out = Path(out).resolve()  # the static scenarios name knowledge files by absolute path
    check_results_dir(out, FILES, DIRS, "study")
    with results_lock(out, "study"):
        t0 = time.perf_counter()
        metrics: dict[str, dict[str, dict]] = {c["name"]: {} for c in cases}
        by_name = {c["name"]: c for c in cases}
        dirs: dict[tuple[str, str], Path] = {}

        def queue(case: dict, todo: dict[str, Scenario], priority: int) -> dict:
            jobs = {}
            for run, sc in todo.items():
                d = out / "runs" / case["name"] / run
                dirs[case["name"], run] = d
                m = None if fresh else finished_metrics(d, sc)
                if m is not None:
                    metrics[case["name"]][run] = m
                    jobs.update(more((case["name"], run), {"status": "reused", "metrics": m}))
                else:
                    jobs[case["name"], run] = RunJob(sc.to_toml(), str(d), reuse=False, progress=False,
                                                     priority=priority)
            return jobs

        def more(key, res) -> dict:
            cname, run = key
            if run not in KINDS:
                return {}
            know = dirs[key] / "knowledge.npz"
            return queue(by_name[cname], static_runs(t, by_name[cname], run, know), 1)

        with Executor(workers=workers, scheduler=scheduler) as ex:
            out.mkdir(parents=True, exist_ok=True)
            first: dict = {}
            for c in cases:
                first.update(queue(c, c["learning"], 2))
            total = sum(len(c["learning"]) * (1 + 2 * len(t["starts"])) for c in cases)
            done = sum(len(v) for v in metrics.values())
            for key, res in ex.run_all(first, more=lambda k, r: more(k, r) if r["status"] != "failed" else {}):
                if res["status"] == "failed":
                    raise UserError(f"{key[0]}/{key[1]}: {res['error']}")
                metrics[key[0]][key[1]] = res["metrics"]
                done += 1
                if progress:
                    log(f"[{done}/{total}] {key[0]}/{key[1]}: wall {res['metrics']['wall_s']:.1f} s")
        rows = []
        for c in cases:
            base = c["learning"]["cooperative"]
            kf = {k: dirs[c["name"], k] / "knowledge.npz" for k in KINDS}
            of = {k: dirs[c["name"], "cooperative"] / "orbits.npz" for k in KINDS}
            rows.append(case_figures(t, c, metrics[c["name"]], offline_approximation(kf, of, base.controller.rbf)))
        dist = {}
        for c in cases:
            if c["value"] not in dist:
                dist[c["value"]] = orbit_distance(c["learning"]["cooperative"])
        curve = curve_rows(rows, dist, t["starts"])
        res = {"study": t["name"], "parameter": t["parameter"], "values": t["values"], "repeat": t["repeat"],
               "seed": t["seed"], "learning_duration_s": t["learning_duration"],
               "static_duration_s": t["static_duration"], "starts": list(t["starts"]),
               "criterion": f"no robot of the exchange crosses a barrier and foreign/own pos_rms <= {CRITERION_RATIO:g}, "
                            "in every repetition",
               "orbit_distances": {repr(v): d for v, d in dist.items()}, "cases": rows, "curve": curve,
               "runs": {c: {r: {"wall_s": m.get("wall_s"), "rtf": m.get("rtf")} for r, m in ms.items()}
                        for c, ms in metrics.items()}}
        res["cpu_s_runs"] = float(sum(m.get("wall_s") or 0.0 for ms in metrics.values() for m in ms.values()))
        res["wall_s"] = time.perf_counter() - t0
        res["answer"] = transfer_answer(res)
        write_json_atomic(out / "metrics.json", res)
        atomic_write(out / "results.csv", lambda fh, b=_csv(rows): fh.write(b))
        atomic_write(out / "curve.csv", lambda fh, b=_csv(curve): fh.write(b))
        plot = plot_curve(curve, rows, dist, t["starts"], out / "plots" / "transfer-vs-distance.png")
        write_transfer_report(out, res, plot)
        return res


def _range(c: dict, k: str, fmt: str = ".2f") -> str:
    return f"{c[k + '_median']:{fmt}} [{c[k + '_min']:{fmt}}, {c[k + '_max']:{fmt}}]"


def transfer_answer(res: dict) -> str:
    """Where along the curve each kind of knowledge stops transferring (the criterion of the module)."""
    parts = []
    for st in res["starts"]:
        for kind in KINDS:
            ok = [c for c in res["curve"] if c[f"{st}_{kind}_transfers_all"]]
            bad = [c for c in res["curve"] if not c[f"{st}_{kind}_transfers_all"]]
            first_bad = min((c["distance_mean"] for c in bad), default=None)
            below = [c["distance_mean"] for c in ok if first_bad is None or c["distance_mean"] < first_bad]
            if first_bad is None:
                s = f"at every distance up to {max(below):.2f} spacings"
            elif not below:
                s = f"at no distance, not even {first_bad:.2f} spacings"
            else:
                s = f"up to {max(below):.2f} spacings, not from {first_bad:.2f}"
            phr = "from rest" if st == "rest" else "on the reference"
            parts.append(f"{kind} knowledge, started {phr}, transfers {s}")
    out = "; ".join(parts) + "."
    for st in res["starts"]:
        for kind in KINDS:
            own = [f"{c['distance_mean']:.2f} ({c[f'{st}_{kind}_own_crossing_reps']} of {c['repetitions']})"
                   for c in res["curve"] if c[f"{st}_{kind}_own_crossing_reps"]]
            if own:
                out += (f" With {kind} knowledge a robot crosses on its own trajectory too (started "
                        f"{'from rest' if st == 'rest' else 'on the reference'}) at {', '.join(own)} spacings "
                        "(repetitions).")
    learn = [f"{c['distance_mean']:.2f}" for c in res["curve"] if c.get("learning_crossing_reps")]
    if learn:
        out += f" Learning itself crosses a barrier at {', '.join(learn)} spacings."
    return out


def write_transfer_report(out: Path, res: dict, plot: Path) -> Path:
    L = [f"# Transfer study {res['study']}", "",
         f"Robot 2's trajectory field `{res['parameter']}` takes {len(res['values'])} values, {res['repeat']} "
         f"repetition(s) each (repetition 0: the scenario files' starts; r >= 1: start phases and z1(0) drawn "
         f"from seed {res['seed']} + r); {res['learning_duration_s']:g} s of learning, static runs of "
         f"{res['static_duration_s']:g} s. Study wall time {res['wall_s']:.0f} s; the runs' own wall times sum to "
         f"{res['cpu_s_runs']:.0f} s (reused runs count their first time).", "",
         f"Criterion (fixed before the runs): knowledge transfers at a distance if {res['criterion']}.", "",
         "## Answer", "", res["answer"], "", f"![transfer]({plot.parent.name}/{plot.name})", "",
         "## The curve (median [min, max] over the repetitions)", ""]
    head = ["value", "orbit distance mean / Hausdorff", "overlap", "offline foreign/own coop", "offline foreign/own dec",
            "offline foreign dec/coop"]
    for st in res["starts"]:
        head += [f"{st}: coop foreign/own pos_rms", f"{st}: dec foreign/own pos_rms", f"{st}: transfers coop / dec"]
    L += ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for c in res["curve"]:
        cells = [f"{c['value']:g}", f"{c['distance_mean']:.2f} / {c['distance_hausdorff']:.2f}", f"{c['overlap']:.2f}",
                 _range(c, "offline_foreign_over_own_cooperative"), _range(c, "offline_foreign_over_own_decentralized"),
                 _range(c, "offline_foreign_dec_over_coop")]
        for st in res["starts"]:
            yn = {k: ("own crosses" if c[f"{st}_{k}_own_crossing_reps"] else
                      "yes" if c[f"{st}_{k}_transfers_all"] else "no") for k in KINDS}
            cells += [_range(c, f"{st}_cooperative_foreign_over_own"), _range(c, f"{st}_decentralized_foreign_over_own"),
                      f"{yn['cooperative']} / {yn['decentralized']}"]
        L.append("| " + " | ".join(cells) + " |")
    L += ["", "## Every case", "", "Robots crossing a barrier (of 2) in the static runs, own trajectories / exchanged.", "",
          "| case | value | learning worst pos_rms coop / dec (mm) | learning crossings coop / dec | " +
          " | ".join(f"{st}: coop own / exchange | {st}: dec own / exchange" for st in res["starts"]) + " |",
          "|" + " --- |" * (4 + 2 * len(res["starts"]))]
    for r in res["cases"]:
        L.append(f"| {r['case']} | {r['value']:g} | {r['learning_pos_rms_max_cooperative'] * 1e3:.3g} / "
                 f"{r['learning_pos_rms_max_decentralized'] * 1e3:.3g} | {r['learning_violations_cooperative']} / "
                 f"{r['learning_violations_decentralized']} | "
                 + " | ".join(f"{r[f'{st}_{k}_own_violating']} / {r[f'{st}_{k}_exchange_violating']}"
                              for st in res["starts"] for k in KINDS) + " |")
    L += ["", "`results.csv`: every case's figures; `curve.csv`: the table above; `metrics.json`: all of it.", ""]
    text = "\n".join(L).encode()
    atomic_write(out / "report.md", lambda fh: fh.write(text))
    return out / "report.md"
