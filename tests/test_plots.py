"""PNG figures from a trace: produced, valid, non-trivial, and a clear error on an empty trace."""
from __future__ import annotations

import struct
import sys
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from wmr_cosim.cosim.records import plots
from wmr_cosim.cosim.records.trace import Trace, TraceError

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_recorder import synthetic_trace  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TAB_BLUE, TAB_ORANGE, TAB_GREEN, TAB_RED = (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40)


@pytest.fixture(scope="module")
def trace():
    return synthetic_trace(3, 8_000, n_weights=40, n_snap=30)


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def has_color(path: Path, rgb, tol=12, min_pixels=30) -> bool:
    img = (mpimg.imread(path)[..., :3] * 255).round().astype(int)
    close = np.all(np.abs(img - np.array(rgb)) <= tol, axis=-1)
    return int(close.sum()) >= min_pixels


FIGURES = [
    ("tracking", lambda tr, p: plots.plot_tracking_errors(tr, p)),
    ("approx", lambda tr, p: plots.plot_approximation(tr, p)),
    ("wnorm", lambda tr, p: plots.plot_weight_norms(tr, p)),
    ("weights", lambda tr, p: plots.plot_weights(tr, p, robot=2, k=8)),
    ("xy", lambda tr, p: plots.plot_xy(tr, p)),
]


@pytest.fixture(scope="module")
def figures(trace, tmp_path_factory):
    """Each figure drawn once (matplotlib takes ~1 s per multi-panel figure)."""
    d = tmp_path_factory.mktemp("figs")
    out = {}
    for name, fn in FIGURES:
        want = d / "sub" / f"{name}.png"
        out[name] = (want, fn(trace, want))
    return out


@pytest.mark.parametrize("name", [f[0] for f in FIGURES])
def test_figure_is_a_valid_nontrivial_png(figures, name):
    want, out = figures[name]
    assert out == want and out.exists()  # returns the path, creates missing directories
    w, h = png_size(out)
    assert 500 <= w <= 2500 and 300 <= h <= 2500
    size = out.stat().st_size
    assert 15_000 < size < 1_500_000, size  # drawn, but decimated: modest
    # real content: many distinct colours, not a blank canvas
    rgb = (mpimg.imread(out)[..., :3] * 255).round().astype(np.int32)
    packed = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
    assert len(np.unique(packed)) > 50


def test_robot_colours_and_barriers_are_drawn(figures):
    p = figures["tracking"][1]
    for rgb in (TAB_BLUE, TAB_ORANGE, TAB_GREEN, TAB_RED):  # three robots and the red barrier lines
        assert has_color(p, rgb), rgb
    p = figures["wnorm"][1]
    assert has_color(p, TAB_GREEN) and not has_color(p, TAB_RED)  # no barrier in the weight norms


def test_one_robot_only_draws_its_colour(tmp_path):
    tr = synthetic_trace(1, 2000, n_weights=10, n_snap=5)
    p = plots.plot_tracking_errors(tr, tmp_path / "e.png")
    assert has_color(p, TAB_BLUE) and not has_color(p, TAB_ORANGE)


@pytest.mark.parametrize("name,fn", FIGURES, ids=[f[0] for f in FIGURES])
def test_empty_trace_raises_a_clear_error(tmp_path, name, fn):
    empty = Trace.allocate(["robot1", "robot2"], 100, 10, 5)
    with pytest.raises(TraceError, match="empty"):
        fn(empty, tmp_path / f"{name}.png")
    assert not (tmp_path / f"{name}.png").exists()


def test_weights_need_snapshots(tmp_path):
    tr = synthetic_trace(2, 500, n_weights=10, n_snap=1)
    tr.n_snap = 0
    with pytest.raises(TraceError, match="snapshots"):
        plots.plot_weights(tr, tmp_path / "w.png")
    assert "weights" not in plots.plot_all(tr, tmp_path / "all")
    with pytest.raises(TraceError, match="robot number 5"):
        plots.plot_weights(synthetic_trace(2, 500, n_weights=10, n_snap=3), tmp_path / "w.png", robot=5)


def test_plot_all_writes_every_figure(tmp_path):
    tr = synthetic_trace(2, 3000, n_weights=10, n_snap=5)
    paths = plots.plot_all(tr, tmp_path)
    assert set(paths) == {"tracking_errors", "approximation", "weight_norms", "xy", "weights"}
    assert all(p.exists() and p.parent == tmp_path for p in paths.values())


def test_decimate_keeps_extremes_and_bounds_the_size():
    n = 1_000_003
    t = np.arange(n) * 1e-3
    y = np.sin(t)
    y[123_457] = 50.0  # a one-sample spike
    y[765_431] = -70.0
    tt, yy = plots.decimate(t, y, max_points=2000)
    assert len(tt) <= 2000 and len(tt) == len(yy)
    assert yy.max() == 50.0 and yy.min() == -70.0
    assert t[123_457] in tt and t[765_431] in tt
    assert np.all(np.diff(tt) >= 0)  # still a time series
    # short input untouched
    t2, y2 = plots.decimate(t[:100], y[:100])
    assert t2 is t[:100] or np.array_equal(t2, t[:100])


def test_decimate_handles_nan_buckets():
    t = np.arange(10_000, dtype=float)
    y = np.full(10_000, np.nan)
    y[5000:] = 1.0
    tt, yy = plots.decimate(t, y, max_points=100)
    assert np.isnan(yy[: len(yy) // 2 - 1]).all() and (yy[-10:] == 1.0).all()
