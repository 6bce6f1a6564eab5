"""DIR/report.md for `wmr-cosim paper`: what was run, a metrics table, verdicts, figures."""
from __future__ import annotations

import math
from pathlib import Path

from ..records import plots
from ..records.trace import Trace

# experiment -> the paper figures its plots correspond to
FIGURES = {
    "cooperative": ("Fig. 3 tracking errors", "Fig. 4 approximation", "Fig. 5 weights of robot 2",
                    "Fig. 6 weight norms"),
    "static-cooperative": ("Fig. 7 tracking errors", "Fig. 8 approximation"),
    "exchange-A-cooperative": ("Fig. 9 tracking errors", "Fig. 10 approximation", "Fig. 11 xy paths"),
    "decentralized": ("Fig. 12 weight norms",),
    "exchange-A-decentralized": ("Fig. 13 tracking errors", "Fig. 14 approximation"),
}


def _fmt(x, scale=1.0, digits=3):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x * scale:.{digits}g}"


def _log_names(runs: dict[str, Path]) -> str:
    """The CAN log file names of the runs (`bus.log.run_logs`: `[bus] log`, bus.log.gz by default)."""
    from wmr_cosim.bus.log import LogError, run_logs

    names: list[str] = []
    for d in runs.values():
        try:
            names += [p.name for p, _ in run_logs(d) if p.name not in names]
        except LogError:  # a run without a log ([bus] log = "")
            continue
    return ", ".join(f"`{n}`" for n in names) or "(none: `[bus] log` is empty)"


def make_figures(run_dir: Path, fig_dir: Path, name: str) -> list[Path]:
    tr = Trace.load_npz(run_dir / "trace.npz")
    fig_dir.mkdir(parents=True, exist_ok=True)
    out = [plots.plot_tracking_errors(tr, fig_dir / f"{name}-tracking-errors.png"),
           plots.plot_approximation(tr, fig_dir / f"{name}-approximation.png"),
           plots.plot_xy(tr, fig_dir / f"{name}-xy.png")]
    if not name.startswith(("static", "exchange")):
        out.append(plots.plot_weight_norms(tr, fig_dir / f"{name}-weight-norms.png"))
        out.append(plots.plot_weights(tr, fig_dir / f"{name}-weights-robot2.png", robot=min(1, tr.n_robots - 1)))
    return out


def write_report(out: Path, metrics: dict, runs: dict[str, Path]) -> Path:
    out = Path(out)
    fig_dir = out / "figures"
    lines = ["# wmr-cosim: the paper's experiments", ""]
    lines.append(f"Duration {metrics['duration_s']:g} s per experiment; every experiment is a full co-simulation "
                 "(WMRPlant FMUs, controller nodes, NN weights over the modelled CAN FD bus). "
                 f"Run directories (Rerun `trace.rrd`, `metrics.json`, the CAN log {_log_names(runs)}, resolved scenario, knowledge) "
                 "are beside this file; `metrics.json` here holds every experiment's metrics.")
    recs = sorted(out.glob("compare-*.rrd"))
    if recs:
        lines += ["", "## Recordings", "",
                  "Each run's `trace.rrd` holds its scenario, metrics and these verdicts (tab \"About\"). "
                  "Runs side by side, the same quantities of both in one view (open with `rerun FILE`):", ""]
        lines += [f"- [{p.name}]({p.name})" for p in recs]
    lines += ["", "## Verdicts", ""]
    scope = metrics.get("verdict_scope") or {"applies": True}
    if scope["applies"]:
        for k, ok in metrics["verdicts"].items():
            lines.append(f"- {'PASS' if ok else 'MISS'}: {k}")
    else:
        lines += [f"Every verdict is N/A, {scope['reason'].removeprefix('not applicable: ')}. Shorter runs have not "
                  f"learned for as long as the paper's, so its thresholds would judge nothing; the metrics below are "
                  f"the {scope['duration_s']:g} s figures. For information, whether the {scope['duration_s']:g} s "
                  "figures meet the paper's thresholds:", ""]
        for k, ok in metrics["verdicts"].items():
            lines.append(f"- N/A: {k} (at {scope['duration_s']:g} s: {'met' if ok else 'not met'})")
    lines += ["", "## Metrics", "",
              "| experiment | robot | pos_rms [mm] | max z/l_e | violations | f_err_rms / f_rms (1, 2) | "
              "u_cmd / u_applied peak [V] | i_peak [A] | spread | bus load % | wall [s] | rtf |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, m in metrics["experiments"].items():
        first = True
        for rname, r in m["robots"].items():
            zmax = max(v for v in r["z_max_ratio"] if v is not None) if r["z_max_ratio"] else None
            fe = r["f_err_rms"] or [None, None]
            fr = r["f_rms"] or [None, None]
            rel = " / ".join(_fmt(a / b if a is not None and b else None) for a, b in zip(fe, fr))
            lines.append(f"| {name if first else ''} | {rname} | {_fmt(r['pos_rms_m'], 1e3)} | {_fmt(zmax)} | "
                         f"{r['constraint_violations']} | {rel} | {_fmt(r['u_cmd_peak_V'])} / {_fmt(r['u_applied_peak_V'])} | {_fmt(r['i_peak_A'])} | "
                         f"{_fmt(m['consensus_spread']) if first else ''} | "
                         f"{_fmt(m['bus']['load_pct']) if first else ''} | "
                         f"{_fmt(m['wall_s']) if first else ''} | {_fmt(m['rtf']) if first else ''} |")
            first = False
    approx = metrics.get("offline_approximation", {})
    if approx:
        lines += ["", "## Offline approximation of the learned knowledge", "",
                  "Relative RMS error ||f - W_bar_i^T Phi(X)|| / ||f|| of robot i's knowledge on the NN-input orbit "
                  "of robot j (samples from the last 10 % of the cooperative learning run).", ""]
        for beta_kind, a in approx.items():
            lines.append(f"### {beta_kind.replace('_', ' ')}")
            lines.append("")
            lines.append("| knowledge | robot | own orbit | foreign orbits (mean) | dec / coop on foreign orbits |")
            lines.append("|---|---|---|---|---|")
            for kind in ("cooperative", "decentralized"):
                s = a["summary"][kind]
                for rname in s["own_orbit"]:
                    ratio = a["foreign_ratio_dec_over_coop"][rname] if kind == "decentralized" else None
                    lines.append(f"| {kind} | {rname} | {_fmt(s['own_orbit'][rname])} | "
                                 f"{_fmt(s['foreign_orbits_mean'][rname])} | {_fmt(ratio)} |")
            lines.append("")
    lines += ["", "## Figures", ""]
    for name, d in runs.items():
        if name not in FIGURES and not name.endswith("frozen-beta"):
            continue
        figs = make_figures(d, fig_dir, name)
        lines.append(f"### {name}" + (f" ({'; '.join(FIGURES[name])})" if name in FIGURES else ""))
        lines.append("")
        for f in figs:
            lines.append(f"![{f.stem}](figures/{f.name})")
        lines.append("")
    path = out / "report.md"
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
    return path
