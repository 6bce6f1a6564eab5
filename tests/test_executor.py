"""`cosim.executor.Executor.run_all`: jobs queued while others run (`more`), priorities, every result once.

The jobs here carry scenario text that does not parse, so each one fails in milliseconds with
its one-line error: the test is about scheduling, not about runs (test_sweep.py and
test_paper.py run real ones).
"""
from __future__ import annotations

from wmr_cosim.cosim.studies.executor import Executor, RunJob


def _job(tmp_path, name: str, priority: int = 0) -> RunJob:
    return RunJob(f"this is not toml {name} = [", str(tmp_path / name), priority=priority)


def test_here_jobs_run_by_priority_and_queued_ones_after_their_parent(tmp_path):
    """workers=1: one after another, highest priority first, ties in queue order; a job `more` queues
    when its parent ends competes with the waiting ones by its priority."""
    jobs = {"low": _job(tmp_path, "low", 0), "high": _job(tmp_path, "high", 2), "mid": _job(tmp_path, "mid", 1),
            "mid2": _job(tmp_path, "mid2", 1)}
    children = {"high": {"child-of-high": _job(tmp_path, "child-of-high", 5)},
                "low": {"child-of-low": _job(tmp_path, "child-of-low", 0)}}
    with Executor(workers=1) as ex:
        got = [(k, r["status"], r["error"]) for k, r in ex.run_all(jobs, more=lambda k, r: children.get(k, {}))]
    assert [k for k, _, _ in got] == ["high", "child-of-high", "mid", "mid2", "low", "child-of-low"]
    assert all(s == "failed" and e and "\n" not in e for _, s, e in got)


def test_on_a_local_cluster_every_job_and_every_queued_job_ends_once(tmp_path):
    """Two Dask workers on 127.0.0.1: each job, those queued by `more` too (two levels), yields one
    result, and a queued job only after its parent's."""
    jobs = {f"j{i}": _job(tmp_path, f"j{i}", i % 3) for i in range(4)}

    def more(key, res):
        if key.count("/") < 2:
            return {f"{key}/{c}": _job(tmp_path, f"{key.replace('/', '-')}-{c}", 1) for c in "ab"}
        return {}

    with Executor(workers=2) as ex:
        order = [k for k, r in ex.run_all(jobs, more=more) if r["status"] == "failed"]
    expect = set(jobs) | {f"{j}/{c}" for j in jobs for c in "ab"} | {f"{j}/{c}/{d}" for j in jobs for c in "ab" for d in "ab"}
    assert sorted(order) == sorted(expect)
    for k in order:
        if "/" in k:
            assert order.index(k.rsplit("/", 1)[0]) < order.index(k)
