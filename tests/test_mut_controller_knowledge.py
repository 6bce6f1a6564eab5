"""controller/knowledge.py: every field round-trips, every validation branch refuses (one
line, naming the field), file naming, atomic writes, the window mean's inclusive bounds."""
from __future__ import annotations

import json

import numpy as np
import pytest

from wmr_cosim.controller import Knowledge, KnowledgeAccumulator, KnowledgeError, RBFSpec, load_knowledge, save_knowledge
from wmr_cosim.controller import knowledge as K

SMALL = RBFSpec(lo=(0.0, -1.0), hi=(1.0, 1.0), n=(2, 3), width=0.5)


def _kn(robots=2, **kw):
    W = np.random.default_rng(3).normal(size=(robots, SMALL.size, 2))
    return Knowledge(W_bar=W, robots=[f"r{i}" for i in range(robots)], grid=SMALL, window=(1.5, 4.0), **kw)


def test_every_field_round_trips(tmp_path):
    kn = _kn(samples=123, scenario={"name": "s", "sha256": "cd" * 32}, learning="decentralized", freeze_beta=True)
    npz, meta = save_knowledge(tmp_path / "k", kn)
    back = load_knowledge(npz, expect_grid=SMALL, expect_robots=2)
    assert np.array_equal(back.W_bar, kn.W_bar) and back.W_bar.dtype == np.float64
    assert back.robots == ["r0", "r1"] and back.grid == SMALL and back.window == (1.5, 4.0)
    assert back.samples == 123 and back.scenario == {"name": "s", "sha256": "cd" * 32}
    assert back.learning == "decentralized" and back.freeze_beta is True
    assert np.array_equal(back.for_robot(1), kn.W_bar[1])
    m = json.loads(meta.read_text())
    assert m["format"] == "wmr-cosim/knowledge" and m["version"] == 1 and m["shape"] == [2, 6, 2]
    assert m["grid"] == {"lo": [0.0, -1.0], "hi": [1.0, 1.0], "n": [2, 3]} and m["width"] == 0.5
    import hashlib
    assert m["sha256"] == hashlib.sha256(kn.W_bar.astype("<f8").tobytes()).hexdigest()
    # the JSON path names the same pair; defaults of optional fields
    assert load_knowledge(meta).samples == 123
    del m["samples"], m["scenario"], m["learning"], m["freeze_beta"]
    meta.write_text(json.dumps(m))
    d = load_knowledge(npz)
    assert (d.samples, d.scenario, d.learning, d.freeze_beta) == (0, {}, "", False)


def test_file_names(tmp_path):
    for name, npz in [("k", "k.npz"), ("k.npz", "k.npz"), ("k.json", "k.npz"), ("k.v1", "k.v1.npz")]:
        a, b = K._paths(tmp_path / name)
        assert (a.name, b.name) == (npz, npz[:-4] + ".json")
    npz, meta = save_knowledge(tmp_path / "sub" / "dir" / "k.v1", _kn())
    assert npz.exists() and meta.exists() and npz.name == "k.v1.npz"
    assert sorted(p.name for p in npz.parent.iterdir()) == ["k.v1.json", "k.v1.npz"]  # no temp files left


def test_save_converts_and_refuses(tmp_path):
    kn = _kn()
    kn.W_bar = np.asfortranarray(kn.W_bar.astype(np.float32))
    npz, _ = save_knowledge(tmp_path / "f32", kn)
    back = load_knowledge(npz)
    assert back.W_bar.dtype == np.float64 and np.array_equal(back.W_bar, kn.W_bar.astype(np.float64))
    for W, robots in [(np.zeros((2, 6)), 2), (np.zeros((2, 6, 3)), 2), (np.zeros((2, 7, 2)), 2), (np.zeros((3, 6, 2)), 2)]:
        with pytest.raises(ValueError):
            save_knowledge(tmp_path / "bad", Knowledge(W_bar=W, robots=[f"r{i}" for i in range(robots)], grid=SMALL,
                                                       window=(0, 1)))
    W = np.zeros((2, 6, 2))
    W[1, 2, 0] = np.inf
    with pytest.raises(ValueError):
        save_knowledge(tmp_path / "bad", Knowledge(W_bar=W, robots=["a", "b"], grid=SMALL, window=(0, 1)))
    assert not (tmp_path / "bad.npz").exists() and not (tmp_path / "bad.json").exists()


def test_atomic_write_failure_leaves_the_old_file(tmp_path):
    target = tmp_path / "x.bin"
    target.write_bytes(b"old")

    def boom(fh):
        fh.write(b"partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        K._atomic_write(target, boom)
    assert target.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["x.bin"]
    K._atomic_write(target, lambda fh: fh.write(b"new"))
    assert target.read_bytes() == b"new" and [p.name for p in tmp_path.iterdir()] == ["x.bin"]


def _edit(tmp_path, change, name="k"):
    npz, meta = save_knowledge(tmp_path / name, _kn())
    m = json.loads(meta.read_text())
    change(m)
    meta.write_text(json.dumps(m))
    return npz


EDITS = {
    "version-str": (lambda m: m.update(version="1"), "'version' has the wrong type"),
    "version-bool": (lambda m: m.update(version=True), "'version' has the wrong type"),
    "version-2": (lambda m: m.update(version=2), "unsupported version 2"),
    "robots-str": (lambda m: m.update(robots="r0"), "'robots' has the wrong type"),
    "robots-int": (lambda m: m.update(robots=[1, 2]), "robots"),
    "shape": (lambda m: m.update(shape=[2, 6, 3]), "shape"),
    "grid-list": (lambda m: m.update(grid=[1, 2]), "'grid' has the wrong type"),
    "grid-none": (lambda m: m["grid"].update(n=[None, 3]), "'grid' must have"),
    "grid-scalar": (lambda m: m["grid"].update(lo=5), "'grid' must have"),
    "grid-key": (lambda m: m["grid"].pop("hi"), "grid"),
    "grid-lengths": (lambda m: m["grid"].update(lo=[0.0]), "grid"),
    "grid-value": (lambda m: m["grid"].update(n=["x", 3]), "'grid' must have"),
    "width-bool": (lambda m: m.update(width=True), "'width' has the wrong type"),
    "width-str": (lambda m: m.update(width="0.5"), "'width' has the wrong type"),
    "width-nan": (lambda m: m.update(width=float("nan")), "'width' has the wrong type"),
    "window-3": (lambda m: m.update(window=[0, 1, 2]), "window"),
    "window-str": (lambda m: m.update(window=[0, "1"]), "window"),
    "window-dict": (lambda m: m.update(window={"a": 1}), "'window' has the wrong type"),
    "sha-int": (lambda m: m.update(sha256=5), "'sha256' has the wrong type"),
    "sha-other": (lambda m: m.update(sha256="0" * 64), "checksum"),
    "format": (lambda m: m.update(format="other"), "format"),
    "no-format": (lambda m: m.pop("format"), "format"),
    "no-window": (lambda m: m.pop("window"), "window"),
}


@pytest.mark.parametrize("edit", list(EDITS))
def test_metadata_edits_are_refused_naming_the_field(tmp_path, edit):
    change, word = EDITS[edit]
    npz = _edit(tmp_path, change)
    with pytest.raises(KnowledgeError, match=word) as exc:
        load_knowledge(npz)
    assert "\n" not in str(exc.value)


def test_width_may_be_an_integer(tmp_path):
    npz = _edit(tmp_path, lambda m: m.update(width=1, grid={**m["grid"]}))
    assert load_knowledge(npz).grid.width == 1.0


@pytest.mark.parametrize("field, value", [("lo", (0.0, -2.0)), ("hi", (1.0, 2.0)), ("n", (3, 2)), ("width", 0.6)])
def test_expected_grid_must_match_in_every_component(tmp_path, field, value):
    npz, _ = save_knowledge(tmp_path / "k", _kn())
    other = RBFSpec(**{**{"lo": SMALL.lo, "hi": SMALL.hi, "n": SMALL.n, "width": SMALL.width}, field: value})
    with pytest.raises(KnowledgeError, match="grid"):
        load_knowledge(npz, expect_grid=other)
    assert load_knowledge(npz, expect_grid=RBFSpec(lo=(0, -1), hi=(1, 1), n=(2, 3), width=0.5)).grid == SMALL


def test_json_that_is_not_an_object_and_weights_that_are_not_an_npz(tmp_path):
    npz, meta = save_knowledge(tmp_path / "k", _kn())
    meta.write_text("[1, 2]")
    with pytest.raises(KnowledgeError, match="object"):
        load_knowledge(npz)
    npz2, _ = save_knowledge(tmp_path / "j", _kn())
    npz2.write_bytes(b"\x00" * 100)
    with pytest.raises(KnowledgeError, match="npz"):
        load_knowledge(npz2)
    npz3, _ = save_knowledge(tmp_path / "f", _kn())
    np.savez(npz3, W_bar=_kn().W_bar.astype(np.float32))
    with pytest.raises(KnowledgeError, match="float32"):
        load_knowledge(npz3)
    npz4, _ = save_knowledge(tmp_path / "m", _kn())
    npz4.unlink()
    with pytest.raises(KnowledgeError, match="not found"):
        load_knowledge(npz4)


def test_accumulator_window_is_inclusive():
    acc = KnowledgeAccumulator(1.0, 2.0, (2,))
    for t, v in [(0.999, 100.0), (1.0, 1.0), (1.5, 2.0), (2.0, 6.0), (2.001, 100.0)]:
        acc.update(t, np.array([v, -v]))
    assert acc.count == 3 and np.allclose(acc.mean(), [3.0, -3.0])
    KnowledgeAccumulator(0.0, 1e-9, (1,))
    for t1, t2 in [(-0.1, 1.0), (1.0, 1.0), (2.0, 1.0)]:
        with pytest.raises(ValueError):
            KnowledgeAccumulator(t1, t2, (1,))
    with pytest.raises(ValueError, match="no samples"):
        KnowledgeAccumulator(0.0, 1.0, (1,)).mean()
