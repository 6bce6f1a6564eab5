"""PNG figures of a run, like the paper's Figs. 3-14 (matplotlib, Agg backend).

    plot_tracking_errors(trace, "errors.png")    # z1, z2, z3_1, z3_2 with barriers +-l_e  (Figs. 3, 7, 9, 13)
    plot_approximation(trace, "approx.png")      # f vs f_hat per robot and channel, + zoom (Figs. 4, 8, 10, 14)
    plot_weight_norms(trace, "wnorm.png")        # |W_i,1|, |W_i,2| of all robots          (Figs. 6, 12)
    plot_weights(trace, "w.png", robot=2, k=8)   # k individual weights of one robot       (Fig. 5)
    plot_xy(trace, "xy.png")                     # desired and actual paths                (Fig. 11)

One figure per file; each function returns the path. Long traces are decimated for
drawing with a min/max envelope per pixel column, so spikes stay visible and files
stay small. An empty trace raises `TraceError`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from .envelope import envelope_rows  # noqa: E402
from .trace import Trace, TraceError  # noqa: E402

__all__ = ["plot_tracking_errors", "plot_approximation", "plot_weight_norms", "plot_weights", "plot_xy",
           "plot_all", "decimate"]

DPI = 110
MAX_POINTS = 3000  # per drawn line (an envelope of 2 points per bucket)
Z_LABELS = (r"$z_1$", r"$z_2$", r"$z_{3,1}$", r"$z_{3,2}$")
LE_LABELS = (r"$l_{e1}$", r"$l_{e2}$", r"$l_{e31}$", r"$l_{e32}$")
BARRIER_STYLE = dict(color="tab:red", linestyle="--", linewidth=1.3)
# same palette as the Rerun recording (tab10 without red, which marks barriers)
_COLORS = ["tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:gray",
           "tab:olive", "tab:cyan"]


def _color(r: int) -> str:
    return _COLORS[r % len(_COLORS)]


def decimate(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Min/max envelope decimation (`envelope.envelope_rows`): at most ~max_points points, the
    extremes of every bucket kept."""
    t = np.asarray(t)
    y = np.asarray(y)
    if t.shape[0] <= max_points:
        return t, y
    idx = envelope_rows(y, max_points - 2)  # (room for the first and last sample)
    return t[idx], y[idx]


def _valid(trace: Trace, what: str) -> Trace:
    if trace.n < 1:
        raise TraceError(f"the trace is empty (no samples recorded): nothing to plot for {what}")
    return trace.truncated()


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, format="png")
    plt.close(fig)
    return path


def _margins(fig: Figure, *, left: float = 0.85, right: float = 0.2, top: float = 0.75, bottom: float = 0.6,
             wspace: float = 0.75, hspace: float = 0.45) -> None:
    """Fixed margins and gaps in inches (`subplots_adjust` takes fractions of the figure).

    Instead of `tight_layout`, which measures every tick label and costs two thirds of a figure's
    time (1.6 of 2.8 s for the 4x3 tracking figure): the labels here are short and of known size,
    so margins of fixed width fit them. `wspace`/`hspace` are the gaps between axes [in]."""
    w, h = fig.get_size_inches()
    gs = fig.axes[0].get_subplotspec().get_gridspec() if fig.axes else None
    nrows, ncols = gs.get_geometry() if gs is not None else (1, 1)
    aw = (w - left - right - wspace * (ncols - 1)) / ncols  # one axes' width [in]
    ah = (h - top - bottom - hspace * (nrows - 1)) / nrows
    fig.subplots_adjust(left=left / w, right=1 - right / w, top=1 - top / h, bottom=bottom / h,
                        wspace=wspace / aw if ncols > 1 else 0.2, hspace=hspace / ah if nrows > 1 else 0.2)


def _title(trace: Trace, what: str) -> str:
    name = trace.meta.get("scenario") or trace.meta.get("name")
    return f"{what} — {name}" if name else what


def plot_tracking_errors(trace: Trace, path: str | Path, *, bounds: Sequence[float] | None = None) -> Path:
    """z1, z2, z3_1, z3_2 against time with the barriers +-l_e (one column per robot, or overlaid)."""
    tr = _valid(trace, "the tracking errors")
    l_e = np.asarray(bounds if bounds is not None else tr.l_e, dtype=float).reshape(4)
    R = tr.n_robots
    per_robot = R <= 4
    ncol = R if per_robot else 1
    fig, axes = plt.subplots(4, ncol, figsize=(3.6 * ncol + 1.6, 8.5), sharex=True, squeeze=False)
    for j in range(4):
        for r in range(R):
            ax = axes[j, r if per_robot else 0]
            tt, zz = decimate(tr.t, tr.z[r, :, j])
            ax.plot(tt, zz, color=_color(r), linewidth=1.0, label=tr.names[r])
        for c in range(ncol):
            ax = axes[j, c]
            ax.axhline(l_e[j], **BARRIER_STYLE, label=f"±{LE_LABELS[j]} = ±{l_e[j]:g}")
            ax.axhline(-l_e[j], **BARRIER_STYLE)
            ax.axhline(0.0, color="0.6", linewidth=0.5)
            ax.set_ylim(-1.15 * l_e[j], 1.15 * l_e[j])
            ax.grid(True, alpha=0.3)
            if c == 0:
                ax.set_ylabel(Z_LABELS[j])
            if j == 0:
                ax.set_title(tr.names[c] if per_robot else "all robots")
            if j == 3:
                ax.set_xlabel("time [s]")
        axes[j, 0].legend(loc="upper right", fontsize=7, framealpha=0.8)
    fig.suptitle(_title(tr, "Tracking errors and barrier bounds"))
    _margins(fig, left=0.8, wspace=0.55, hspace=0.3, top=0.65)
    return _save(fig, path)


def plot_approximation(trace: Trace, path: str | Path, *, zoom_seconds: float | None = None) -> Path:
    """f (true, evaluation oracle) vs f_hat = W_hat^T Phi, per robot and channel, plus the last seconds zoomed."""
    tr = _valid(trace, "the NN approximation")
    R = tr.n_robots
    t = tr.t
    span = float(t[-1] - t[0])
    zs = zoom_seconds if zoom_seconds is not None else min(10.0, max(span * 0.2, 0.0))
    z0 = t[-1] - zs
    fig, axes = plt.subplots(R, 4, figsize=(15, 2.4 * R + 1.2), squeeze=False,
                             gridspec_kw={"width_ratios": [3, 1.3, 3, 1.3]})
    for r in range(R):
        for j in range(2):
            ax_full, ax_zoom = axes[r, 2 * j], axes[r, 2 * j + 1]
            f, fh = tr.f[r, :, j], tr.fhat[r, :, j]
            tt, ff = decimate(t, f)
            th, hh = decimate(t, fh)
            ax_full.plot(tt, ff, color="0.25", linewidth=1.6, label=f"$f_{j + 1}$ (true)")
            ax_full.plot(th, hh, color=_color(r), linewidth=0.9, label=rf"$\hat f_{j + 1} = \hat W^T\Phi$")
            ax_full.set_ylabel(f"{tr.names[r]}\n$f_{j + 1}$" if j == 0 else f"$f_{j + 1}$")
            sel = t >= z0
            ax_zoom.plot(t[sel], f[sel], color="0.25", linewidth=1.6)
            ax_zoom.plot(t[sel], fh[sel], color=_color(r), linewidth=0.9)
            for ax in (ax_full, ax_zoom):
                ax.grid(True, alpha=0.3)
            if r == 0:
                ax_full.set_title(f"channel {j + 1}")
                ax_zoom.set_title(f"last {zs:.3g} s")
            if r == R - 1:
                ax_full.set_xlabel("time [s]")
                ax_zoom.set_xlabel("time [s]")
            ax_full.legend(loc="lower right", fontsize=7, framealpha=0.8)
    fig.suptitle(_title(tr, "Unknown dynamics f and its NN approximation"))
    _margins(fig, left=1.0, wspace=0.8, hspace=0.75, top=0.7)
    return _save(fig, path)


def plot_weight_norms(trace: Trace, path: str | Path) -> Path:
    """||W_hat_i,1|| and ||W_hat_i,2|| of all robots (consensus shows as coinciding curves)."""
    tr = _valid(trace, "the weight norms")
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), squeeze=False)
    for j in range(2):
        ax = axes[0, j]
        for r in range(tr.n_robots):
            tt, ww = decimate(tr.t, tr.w_norm[r, :, j])
            ax.plot(tt, ww, color=_color(r), linewidth=1.2, label=tr.names[r])
        ax.set_xlabel("time [s]")
        ax.set_ylabel(rf"$\|\hat W_{{i,{j + 1}}}\|$")
        ax.set_title(f"output channel {j + 1}")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(_title(tr, "Norms of the NN weights"))
    _margins(fig, left=0.8, wspace=0.8, top=0.75)
    return _save(fig, path)


def plot_weights(trace: Trace, path: str | Path, robot: int | str = 1, k: int = 8) -> Path:
    """The k weights of one robot (1-based number or name) with the largest final |value|, per channel."""
    tr = _valid(trace, "the weights")
    if tr.n_snap < 1 or tr.n_weights < 1:
        raise TraceError("the trace has no weight snapshots: nothing to plot for the weights")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    r = tr.robot_index(robot)
    k = min(k, tr.n_weights)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), squeeze=False)
    cmap = plt.get_cmap("viridis")
    for j in range(2):
        ax = axes[0, j]
        w = tr.w_snap[r, :, :, j]
        idx = np.sort(np.argsort(-np.abs(w[-1]), kind="stable")[:k])
        for q, i in enumerate(idx):
            ax.plot(tr.w_snap_t, w[:, i], color=cmap(q / max(1, k - 1)), linewidth=1.1,
                    label=rf"$\hat W_{{{j + 1}}}[{i}]$")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("weight value")
        ax.set_title(f"channel {j + 1}: {k} largest final |weights|")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    fig.suptitle(_title(tr, f"NN weights of {tr.names[r]}"))
    _margins(fig, left=0.8, wspace=0.8, top=0.75)
    return _save(fig, path)


def plot_xy(trace: Trace, path: str | Path) -> Path:
    """Desired (dark, dashed, on top) and actual (solid) paths in the plane, start and end marked."""
    tr = _valid(trace, "the paths")
    fig, ax = plt.subplots(figsize=(7, 6.5))
    step = max(1, tr.n // 20000)
    for r in range(tr.n_robots):
        c = _color(r)
        dark = tuple(0.55 * v for v in matplotlib.colors.to_rgb(c))
        ax.plot(tr.x[r, ::step], tr.y[r, ::step], color=c, linewidth=1.4, alpha=0.7, zorder=2,
                label=f"{tr.names[r]} actual")
        # desired on top, dark and dashed, so it stays visible once the robot tracks it
        ax.plot(tr.xd[r, ::step], tr.yd[r, ::step], color=dark, linestyle="--", linewidth=1.0, zorder=3,
                label=f"{tr.names[r]} desired")
        ax.plot(tr.x[r, 0], tr.y[r, 0], marker="o", color=c, markersize=6, linestyle="none")
        ax.plot(tr.x[r, -1], tr.y[r, -1], marker="s", color=c, markersize=5, linestyle="none")
    ax.plot([], [], marker="o", color="0.3", linestyle="none", label="start")
    ax.plot([], [], marker="s", color="0.3", linestyle="none", label="end")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(_title(tr, "Desired and actual paths"))
    _margins(fig, left=0.8, top=0.45, bottom=0.6)
    return _save(fig, path)


def plot_all(trace: Trace, out_dir: str | Path, *, robot: int | str = 1) -> dict[str, Path]:
    """Every figure into out_dir; the weights figure only when there are snapshots."""
    out = Path(out_dir)
    paths = {
        "tracking_errors": plot_tracking_errors(trace, out / "tracking_errors.png"),
        "approximation": plot_approximation(trace, out / "approximation.png"),
        "weight_norms": plot_weight_norms(trace, out / "weight_norms.png"),
        "xy": plot_xy(trace, out / "xy.png"),
    }
    if trace.n_snap > 0 and trace.n_weights > 0:
        paths["weights"] = plot_weights(trace, out / "weights.png", robot=robot)
    return paths
