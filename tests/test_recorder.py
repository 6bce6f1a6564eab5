"""Trace buffers (npz round trip) and the Rerun recording (read back with rerun.chunk.RrdReader)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from wmr_cosim.cosim.records.recorder import robot_colors, write_rrd
from wmr_cosim.cosim.records.trace import Trace, TraceError

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_recorder import synthetic_trace  # noqa: E402


def small_trace(n=400, capacity=500, robots=3, n_weights=30, n_snap=10, filled_snaps=6) -> Trace:
    rng = np.random.default_rng(1)
    tr = Trace.allocate([f"robot{k + 1}" for k in range(robots)], capacity, n_weights, n_snap,
                        meta={"scenario": "unit"})
    for k in range(n):
        tr.record(k * 0.01, x=rng.standard_normal(robots), y=rng.standard_normal(robots),
                  theta=rng.standard_normal(robots), xd=rng.standard_normal(robots), yd=rng.standard_normal(robots),
                  z=rng.standard_normal((robots, 4)) * 0.1, z_ratio=rng.random((robots, 4)),
                  f=rng.standard_normal((robots, 2)) * 100, fhat=rng.standard_normal((robots, 2)) * 100,
                  w_norm=rng.random((robots, 2)), u=rng.standard_normal((robots, 2)),
                  i=rng.standard_normal((robots, 2)), beta=rng.random((robots, 2)), bus_load=rng.random() * 50)
    for k in range(filled_snaps):
        tr.add_snapshot(k * 0.5, rng.standard_normal((robots, n_weights, 2)).astype(np.float32))
    return tr


def read_series(path, entity, component="Scalars:scalars"):
    """(times [ns], values) of one entity, sorted by time (chunks come unordered)."""
    store = RrdReader(path).stream().filter(content=entity, components=component).collect()
    ts, vs = [], []
    for ch in store.stream().to_chunks():
        if ch.entity_path != entity or ch.is_static:
            continue
        rb = ch.to_record_batch()
        names = rb.schema.names
        ts.append(rb.column(names.index("sim_time")).cast(pa.int64()).to_numpy())
        vs.extend(rb.column(names.index(component)).to_pylist())
    t = np.concatenate(ts) if ts else np.array([], dtype=np.int64)
    order = np.argsort(t, kind="stable")
    return t[order], [vs[k] for k in order]


def entity_paths(path):
    return {ch.entity_path for ch in RrdReader(path).stream().collect().stream().to_chunks()}


# ---------------------------------------------------------------------------------------------
# trace


def test_allocate_shapes_and_nan_fill():
    tr = Trace.allocate(["a", "b"], 7, 11, 3)
    assert tr.t.shape == (7,) and tr.x.shape == (2, 7) and tr.z.shape == (2, 7, 4) and tr.f.shape == (2, 7, 2)
    assert tr.bus_load.shape == (7,) and tr.w_snap.shape == (2, 3, 11, 2) and tr.w_snap.dtype == np.float32
    assert np.isnan(tr.z).all() and tr.n == 0
    tr.record(0.0, z=np.ones((2, 4)))
    assert tr.n == 1 and (tr.z[:, 0] == 1).all() and np.isnan(tr.z[:, 1:]).all()
    with pytest.raises(TraceError):
        tr.record(0.1, nonsense=1)


def test_truncated_is_a_view_up_to_n():
    tr = small_trace()
    tv = tr.truncated()
    assert tv.t.shape == (400,) and tv.z.shape == (3, 400, 4) and tv.w_snap.shape == (3, 6, 30, 2)
    assert np.shares_memory(tv.z, tr.z)
    assert not np.isnan(tv.z).any()


def test_trace_full_raises():
    tr = Trace.allocate(["a"], 1, 1, 1)
    tr.record(0.0)
    with pytest.raises(TraceError, match="full"):
        tr.record(0.01)
    tr.add_snapshot(0.0, np.zeros((1, 1, 2)))
    with pytest.raises(TraceError, match="full"):
        tr.add_snapshot(1.0, np.zeros((1, 1, 2)))


def test_npz_round_trip_and_resume(tmp_path):
    tr = small_trace()
    p = tr.save_npz(tmp_path / "trace.npz")
    assert p == tmp_path / "trace.npz" and p.exists()
    # plain arrays only: a pickle-free load must work
    with np.load(p, allow_pickle=False) as z:
        assert z["names"].dtype.kind == "U"
    back = Trace.load_npz(p)
    assert back.equals(tr)
    assert back.names == tr.names and back.meta == {"scenario": "unit"}
    np.testing.assert_array_equal(back.z[:, :400], tr.z[:, :400])
    np.testing.assert_array_equal(back.w_snap[:, :6], tr.w_snap[:, :6])
    # capacity is kept: a checkpoint can be filled further
    assert back.capacity == 500 and back.snap_capacity == 10
    back.record(4.0, x=np.zeros(3))
    assert back.n == 401 and not back.equals(tr)


def test_load_npz_rejects_foreign_files(tmp_path):
    p = tmp_path / "other.npz"
    np.savez(p, a=np.arange(3))
    with pytest.raises(TraceError, match="missing"):
        Trace.load_npz(p)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(TraceError):
        Trace.load_npz(tmp_path / "junk.npz")
    with pytest.raises(TraceError, match="not found"):
        Trace.load_npz(tmp_path / "none.npz")


@pytest.mark.parametrize("cut", [0.1, 0.5, 0.9, 0.99])
def test_load_npz_refuses_a_truncated_or_damaged_trace_in_one_line(tmp_path, cut):
    """A trace.npz cut short (a copy interrupted, a full disk) or with a damaged member is a
    TraceError naming the file (one line in the CLI), never zipfile's or zlib's own exception."""
    data = small_trace().save_npz(tmp_path / "trace.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[:int(len(data) * cut)])
    with pytest.raises(TraceError, match="cut.npz: not a readable trace file") as ei:
        Trace.load_npz(tmp_path / "cut.npz")
    assert "\n" not in str(ei.value)
    # one byte flipped in the middle of the compressed members: CRC or inflate error
    bad = bytearray(data)
    bad[len(bad) // 2] ^= 0xFF
    (tmp_path / "flip.npz").write_bytes(bytes(bad))
    with pytest.raises(TraceError, match="flip.npz"):
        Trace.load_npz(tmp_path / "flip.npz")


# ---------------------------------------------------------------------------------------------
# recording


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    tr = small_trace()
    path = tmp_path_factory.mktemp("rrd") / "run.rrd"
    out = write_rrd(tr, path, recording_id="unit-test-rec",
                    extra_scalars={"drops": (np.array([0.5, 1.0, 2.0]), np.array([1.0, 3.0, 4.0]))},
                    events=[(1.5, "node robot2 missed a deadline", "WARN"), (0.2, "start")])
    return tr, out


def test_file_has_one_recording_and_a_blueprint(recorded):
    tr, path = recorded
    reader = RrdReader(path)
    recs = reader.recordings()
    assert len(recs) == 1 and recs[0].application_id == "wmr-cosim" and recs[0].recording_id == "unit-test-rec"
    bps = reader.blueprints()
    assert len(bps) == 1 and bps[0].application_id == "wmr-cosim"
    # the blueprint store describes our views
    views = {}
    for ch in reader.stream(store=bps[0]).collect().stream().to_chunks():
        rb = ch.to_record_batch()
        if "ViewBlueprint:display_name" in rb.schema.names:
            name = rb.column(rb.schema.names.index("ViewBlueprint:display_name")).to_pylist()[0][0]
            kind = rb.column(rb.schema.names.index("ViewBlueprint:class_identifier")).to_pylist()[0][0]
            views[name] = kind
    assert views["xy paths [m] (desired: pale, actual: solid)"] == "2D"
    for z in ("z1", "z2", "z3,1", "z3,2"):
        assert views[f"{z} with barriers ±l_e"] == "TimeSeries"
    assert views["weight norms ‖Ŵ1‖, ‖Ŵ2‖ (all robots)"] == "TimeSeries"
    assert {"voltages u_R, u_L [V]", "currents i_R, i_L [A]", "bus load [%]", "events"} <= set(views)
    assert sum(1 for v in views if "vs f̂" in v) == 6  # per robot and channel


def test_entity_paths(recorded):
    tr, path = recorded
    paths = entity_paths(path)
    for r in tr.names:
        for e in ("z/z1", "z/z2", "z/z31", "z/z32", "z_ratio", "f/f1", "f/f2", "fhat/f1", "fhat/f2",
                  "u/u_R", "u/u_L", "i/i_R", "i/i_L", "beta/beta1", "beta/beta2", "pose/theta"):
            assert f"/{r}/{e}" in paths
        for e in ("actual", "desired", "position", "target"):
            assert f"/map/{r}/{e}" in paths
        assert {f"/weights/{r}/w_norm1", f"/weights/{r}/w_norm2", f"/weights_top/{r}/w1"} <= paths
    assert {"/bus/load", "/barriers/z1", "/barriers/z32", "/extra/drops", "/events"} <= paths


@pytest.mark.parametrize("entity,getter", [
    ("/robot1/z/z1", lambda tr: tr.z[0, :, 0]),
    ("/robot3/z/z32", lambda tr: tr.z[2, :, 3]),
    ("/robot2/f/f2", lambda tr: tr.f[1, :, 1]),
    ("/robot2/fhat/f1", lambda tr: tr.fhat[1, :, 0]),
    ("/weights/robot3/w_norm2", lambda tr: tr.w_norm[2, :, 1]),
    ("/robot1/u/u_L", lambda tr: tr.u[0, :, 1]),
    ("/robot2/i/i_R", lambda tr: tr.i[1, :, 0]),
    ("/robot3/beta/beta1", lambda tr: tr.beta[2, :, 0]),
    ("/robot1/pose/theta", lambda tr: tr.theta[0]),
    ("/bus/load", lambda tr: tr.bus_load),
])
def test_values_equal_the_buffers(recorded, entity, getter):
    tr, path = recorded
    t_ns, vals = read_series(path, entity)
    n = tr.n  # only the valid part (400 of a capacity of 500) is written
    assert len(vals) == n
    np.testing.assert_array_equal(t_ns, np.round(tr.t[:n] * 1e9).astype(np.int64))
    got = np.array([v[0] for v in vals])
    assert all(len(v) == 1 for v in vals)
    np.testing.assert_array_equal(got, getter(tr)[:n])  # float64 all the way


def test_multi_series_entities(recorded):
    tr, path = recorded
    _, vals = read_series(path, "/robot2/z_ratio")
    np.testing.assert_array_equal(np.array(vals), tr.z_ratio[1, :tr.n])
    # barrier lines at +-l_e, at the first and last sample
    t_ns, vals = read_series(path, "/barriers/z31")
    assert list(t_ns) == [0, round(tr.t[tr.n - 1] * 1e9)]
    assert vals == [[1.5, -1.5], [1.5, -1.5]]
    # top weights of robot 1, channel 1: the 8 largest final |W|
    t_ns, vals = read_series(path, "/weights_top/robot1/w1")
    w = tr.w_snap[0, :tr.n_snap, :, 0]
    idx = np.sort(np.argsort(-np.abs(w[-1]))[:8])
    np.testing.assert_allclose(np.array(vals), w[:, idx], rtol=0, atol=0)
    assert len(t_ns) == tr.n_snap
    _, vals = read_series(path, "/extra/drops")
    assert [v[0] for v in vals] == [1.0, 3.0, 4.0]


def test_map_paths_and_static_styling(recorded):
    tr, path = recorded
    store = RrdReader(path).stream().filter(content="/map/robot2/actual").collect()
    strips = []
    for ch in store.stream().to_chunks():
        assert ch.is_static
        rb = ch.to_record_batch()
        if "LineStrips2D:strips" in rb.schema.names:
            strips = rb.column(rb.schema.names.index("LineStrips2D:strips")).to_pylist()[0]
        if "LineStrips2D:colors" in rb.schema.names:
            rgba = rb.column(rb.schema.names.index("LineStrips2D:colors")).to_pylist()[0][0]
            assert rgba >> 8 == (robot_colors(3)[1][0] << 16 | robot_colors(3)[1][1] << 8 | robot_colors(3)[1][2])
    xy = np.array(strips[0])
    np.testing.assert_allclose(xy, np.stack([tr.x[1, :tr.n], tr.y[1, :tr.n]], axis=1), rtol=1e-6, atol=1e-6)
    # series styling is static: names of the z1 line of robot 1
    store = RrdReader(path).stream().filter(content="/robot1/z/z1", components="SeriesLines:names").collect()
    names = [ch.to_record_batch() for ch in store.stream().to_chunks()]
    assert names and all(ch.is_static for ch in store.stream().to_chunks())
    col = names[0].column(names[0].schema.names.index("SeriesLines:names")).to_pylist()
    assert col == [["robot1 z1"]]


def test_events(recorded):
    _, path = recorded
    t_ns, texts = read_series(path, "/events", "TextLog:text")
    assert [x[0] for x in texts] == ["start", "node robot2 missed a deadline"]
    assert list(t_ns) == [200_000_000, 1_500_000_000]


def test_empty_trace_is_refused(tmp_path):
    with pytest.raises(TraceError, match="empty"):
        write_rrd(Trace.allocate(["a"], 10, 2, 1), tmp_path / "x.rrd")
    assert not (tmp_path / "x.rrd").exists()


def test_write_3_robots_50k_samples_by_columns(tmp_path, monkeypatch):
    """3.5 M scalars, column logging: every sample of a series comes back, in time order, when the
    row bound allows them all; and the number of calls into Rerun does not grow with the number of
    samples (per-sample logging would take minutes). The write time (0.4-0.55 s on a loaded 2-core
    machine) is printed by `benchmarks/bench_recorder.py --test-size`, not asserted."""
    calls = {"n": 0}
    for name in ("log", "send_columns"):
        orig = getattr(rr.RecordingStream, name)

        def counted(self, *a, _orig=orig, **k):
            calls["n"] += 1
            return _orig(self, *a, **k)
        monkeypatch.setattr(rr.RecordingStream, name, counted)
    per_size = {}
    for n in (5_000, 50_000):
        tr = synthetic_trace(3, n, n_weights=64, n_snap=50)
        calls["n"] = 0
        write_rrd(tr, tmp_path / f"big{n}.rrd", max_rows=50_000)
        per_size[n] = calls["n"]
    assert per_size[50_000] == per_size[5_000] > 0, per_size
    tr = synthetic_trace(3, 50_000, n_weights=64, n_snap=50)
    write_rrd(tr, tmp_path / "big0.rrd", max_rows=50_000)
    t_ns, vals = read_series(tmp_path / "big0.rrd", "/robot3/z/z2")
    assert len(vals) == 50_000
    np.testing.assert_array_equal(np.asarray(vals)[:, 0], tr.z[2, :50_000, 1])
    np.testing.assert_array_equal(np.asarray(t_ns), np.round(tr.t[:50_000] * 1e9).astype(np.int64))


def test_long_series_are_drawn_from_their_envelope(tmp_path):
    """At the default bound (20 000 rows) a 50 000-sample series keeps, of every bucket of 5
    consecutive samples, the samples holding its minimum and maximum (computed here by reshaping),
    real samples only, and the file shrinks accordingly; a 4-column entity keeps every column's
    extremes; points (weight exchanges) are not decimated."""
    from wmr_cosim.cosim.records.recorder import MAX_SERIES_ROWS

    n = 50_000
    tr = synthetic_trace(3, n, n_weights=64, n_snap=50)
    tr.z[2, 31_337, 1] = 5.0  # a one-sample spike
    write_rrd(tr, tmp_path / "full.rrd", max_rows=n)
    tex = (np.arange(0, 3.0, 0.5), np.arange(6.0), ["frames"])
    write_rrd(tr, tmp_path / "env.rrd", extra_scalars={"bus/weight_exchange/robot1": tex})
    assert MAX_SERIES_ROWS == 20_000
    t_ns, vals = read_series(tmp_path / "env.rrd", "/robot3/z/z2")
    v = np.asarray(vals)[:, 0]
    t_ns = np.asarray(t_ns)
    assert len(v) <= MAX_SERIES_ROWS + 2 and np.all(np.diff(t_ns) > 0)
    idx = np.searchsorted(np.round(tr.t[:n] * 1e9).astype(np.int64), t_ns)
    np.testing.assert_array_equal(v, tr.z[2, idx, 1])  # real samples
    buckets = tr.z[2, :n, 1].reshape(-1, 5)
    shown = np.zeros(n, dtype=bool)
    shown[idx] = True
    assert {0, n - 1} <= set(idx.tolist())
    lo = np.arange(0, n, 5) + buckets.argmin(axis=1)
    hi = np.arange(0, n, 5) + buckets.argmax(axis=1)
    assert shown[lo].all() and shown[hi].all() and 5.0 in v
    _, zr = read_series(tmp_path / "env.rrd", "/robot1/z_ratio")
    zr = np.asarray(zr)
    for j in range(4):
        assert zr[:, j].max() == tr.z_ratio[0, :n, j].max() and zr[:, j].min() == tr.z_ratio[0, :n, j].min()
    _, pts = read_series(tmp_path / "env.rrd", "/bus/weight_exchange/robot1")
    assert len(pts) == 6
    full, env = (tmp_path / "full.rrd").stat().st_size, (tmp_path / "env.rrd").stat().st_size
    assert env < 0.6 * full, (env, full)


def test_recording_name_and_properties_from_meta(recorded):
    _, path = recorded
    props = {}
    for ch in RrdReader(path).stream().collect().stream().to_chunks():
        if ch.entity_path.startswith("/__properties"):
            rb = ch.to_record_batch()
            for name in rb.schema.names[1:]:
                props[(ch.entity_path, name)] = rb.column(rb.schema.names.index(name)).to_pylist()[0][0]
    assert props[("/__properties", "RecordingInfo:name")] == "unit"
    assert props[("/__properties/wmr_cosim", "scenario")] == "unit"
