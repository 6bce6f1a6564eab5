"""Shared pytest fixtures and the hypothesis profiles.

Profiles (docs/testing.md):

- ``ci`` (the default): deterministic. ``derandomize=True`` derives every example from the test's
  own source, so two runs of the suite try the same inputs; no example database (nothing is
  replayed from an earlier run or another machine); no deadline (a loaded 2-core machine);
  ``print_blob=True`` so a failure prints the ``@reproduce_failure`` line.
- ``fuzz``: randomized, 10x the examples of every test, for hand runs:
  ``python -m pytest --hypothesis-profile=fuzz tests/...`` or ``HYPOTHESIS_PROFILE=fuzz``.

Tests ask for ``max_examples=examples(n)``: n under ``ci``, n times the profile's factor otherwise.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from wmr_cosim.leanimport import import_can_lean

# python-can without asammdf and pandas, as the CLI imports it (bus.log loads them for .mf4 files):
# about 1 s of every test process's start here, half a minute in the emulated SocketCAN guest
import_can_lean()

# `wmr-cosim run` writes its recording in a helper process when the machine has a core to spare
# (cosim.records.rrdhelper): in the suite never, so that no run depends on the load; the tests
# of the helper ask for it (and test_rundir's full disk runs both ways)
os.environ.setdefault("WMR_COSIM_RRD_HELPER", "never")

# the number of examples a test asks for is scaled by max_examples / _BASE of the loaded profile
_BASE = 100
FUZZ_FACTOR = 10

# WMR_TESTS_WITHOUT_HYPOTHESIS=1: for runs of test files that use no hypothesis, where its import
# is what start-up costs most (the SocketCAN tests in the emulated guest: about 35 s there)
if os.environ.get("WMR_TESTS_WITHOUT_HYPOTHESIS") != "1":
    from hypothesis import settings

    settings.register_profile("ci", max_examples=_BASE, derandomize=True, database=None, deadline=None,
                              print_blob=True)
    settings.register_profile("fuzz", max_examples=FUZZ_FACTOR * _BASE, derandomize=False, database=None,
                              deadline=None, print_blob=True)
    # the hypothesis pytest plugin loads --hypothesis-profile later (pytest_configure), overriding this
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def examples(n: int) -> int:
    """`n` examples under the ci profile, scaled by the loaded profile (fuzz: 10 n).

    Called in ``@settings(max_examples=examples(n))``, i.e. at import of the test module, which
    pytest does after the plugin has loaded the profile named on the command line."""
    from hypothesis import settings

    return max(1, n * settings().max_examples // _BASE)


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long runs (minutes of simulated time); deselect with -m 'not slow'")
    config.addinivalue_line("markers", "socketcan: needs AF_CAN and vcan0/vcan1 (CAN FD); where the kernel has none: "
                            "tools/vcan-guest -- .venv/bin/python -m pytest -m socketcan")
    config.addinivalue_line("markers", "realtime: runs wall-clock real-time processes on this machine and asserts what "
                            "they held; these files are collected last (`pytest_collection_modifyitems`)")


@pytest.fixture(scope="module", autouse=True)
def _realtime_files_run_alone(request, tmp_path_factory):
    """A `realtime` file runs alone: it holds a lock that the session's xdist workers share
    exclusively, and every other file holds it shared. So it starts when the other worker's file
    is done, and nothing starts beside it. Two real-time runs side by side on two cores starve
    each other's processes (CI at 9dda768), and so does a real-time run beside a file that keeps
    the other core busy (CI at 4a8ea8d: a 3 s run at 5 ms held 4.7 % of its commands, and a robot
    that lockstep takes to 0.83 of a barrier reached it)."""
    import fcntl

    mode = fcntl.LOCK_SH if request.node.get_closest_marker("realtime") is None else fcntl.LOCK_EX
    with open(tmp_path_factory.getbasetemp().parent / "wmr-realtime.lock", "a+") as fh:
        fcntl.flock(fh.fileno(), mode)
        yield


def _socketcan_missing() -> str:
    """'' if AF_CAN works and vcan0, vcan1 exist, else why not."""
    from wmr_cosim.bus.url import socketcan_available

    ok, why = socketcan_available()
    if not ok:
        return why
    missing = [i for i in ("vcan0", "vcan1") if not Path(f"/sys/class/net/{i}").exists()]
    return f"no {' and no '.join(missing)} (tools/vcan-guest creates them)" if missing else ""


def pytest_collection_modifyitems(config, items):
    """`realtime` tests go last, in their files' order, each file alone (the fixture above):
    pytest-xdist (--dist loadfile) hands out files in collection order, so they run when the
    machine's other jobs are most likely done (in CI the SocketCAN guest, which emulates two CPUs
    beside the suite's start; a controller process starved in its first second's transient can
    reach its barrier). `socketcan` tests skip
    where AF_CAN or vcan0/vcan1 are missing, except under WMR_REQUIRE_SOCKETCAN=1 (CI's guest
    run), where that is an error: they must run there."""
    items.sort(key=lambda it: "realtime" in it.keywords)  # (stable: the order within each group is kept)
    marked = [it for it in items if "socketcan" in it.keywords]
    if not marked:
        return
    why = _socketcan_missing()
    if not why:
        return
    if os.environ.get("WMR_REQUIRE_SOCKETCAN") == "1":
        raise pytest.UsageError(f"WMR_REQUIRE_SOCKETCAN=1 but SocketCAN is unusable here: {why}")
    skip = pytest.mark.skip(reason=f"SocketCAN unavailable ({why}): tools/vcan-guest -- "
                                   ".venv/bin/python -m pytest -m socketcan")
    for it in marked:
        it.add_marker(skip)


def run_cli(args: list[str]) -> tuple[int, str, str]:
    """`wmr-cosim ARGS` in this process (the same code path as the command, no interpreter
    start-up): (exit code, stdout, stderr)."""
    import contextlib
    import io

    from wmr_cosim.cosim import cli

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            rc = cli.main(args)
        except SystemExit as exc:  # argparse
            rc = int(exc.code)
    return rc, out.getvalue(), err.getvalue()


def rrd_scalars(path, entity: str):
    """(sim_time [s], first scalar) of `entity` in a recording, in time order (NaN samples included),
    read back with rerun's `RrdReader`."""
    import numpy as np
    from rerun.chunk import RrdReader

    store = RrdReader(str(path)).stream().filter(content=entity, components="Scalars:scalars").collect()
    ts, vals = [], []
    for ch in store.stream().to_chunks():
        rb = ch.to_record_batch()
        cols = {n: rb.column(i) for i, n in enumerate(rb.schema.names)}
        tcol = next(c for n, c in cols.items() if "sim_time" in n)
        vcol = next(c for n, c in cols.items() if n.endswith("scalars") or "Scalars" in n)
        ts.extend(round(t.total_seconds() * 1e9) if hasattr(t, "total_seconds") else int(getattr(t, "value", t))
                  for t in tcol.to_pylist())
        vals.extend(x[0] if isinstance(x, list) else x for x in vcol.to_pylist())
    order = np.argsort(np.array(ts), kind="stable")
    return np.array(ts, dtype=float)[order] * 1e-9, np.array(vals, dtype=float)[order]


@pytest.fixture(scope="session")
def fmu_path() -> Path:
    """The WMRPlant FMU, built (only if its sources changed) by plant_fmus.default_fmu()."""
    from wmr_cosim.plant_fmus import default_fmu

    return default_fmu()
