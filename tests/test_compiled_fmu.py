"""plant_fmus/compiled.py: WMRPlant FMUs stepped by function address from nopython code, and the
compiled logger.

Expectations: ``PlantFMU.step`` (the ctypes fast path) gives the outputs, bit for bit, and the
default ctypes logger (``_LogSink``) gives the message tuples; numba's own cache statistics say
whether a fresh process compiled anything.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from wmr_cosim.plant_fmus import PlantFMU, PlantFMUError
from wmr_cosim.plant_fmus import compiled as C

DT = 2e-3
INIT = [dict(x0=0.0, y0=0.0, theta0=0.0), dict(x0=1.0, y0=-0.5, theta0=0.3, v0=0.2),
        dict(x0=-2.0, y0=1.5, theta0=-1.0, omega0=0.1)]
PARAMS = [None, {"m": 11.0}, {"h_max": 2.5e-4}]


def _plants(fmu_path, compiled_log: bool, prefix: str) -> list[PlantFMU]:
    return [PlantFMU(fmu_path, PARAMS[i], name=f"{prefix}{i}", compiled_log=compiled_log, **INIT[i])
            for i in range(3)]


def _arrays(plants):
    fn = C.function_addresses(plants)
    comps = C.comp_addresses(plants)
    vr_in, vr_out = C.value_references(plants)
    return fn, comps, vr_in, vr_out, C.plant_times(plants)


def _close(*groups):
    for g in groups:
        for p in g:
            p.close()


def test_step_plants_is_bit_identical_to_plantfmu_step(fmu_path):
    n = 400
    rng = np.random.default_rng(20240611)
    U = rng.uniform(-12.0, 12.0, size=(n, 3, 2))
    comp = _plants(fmu_path, True, "c")
    plain = _plants(fmu_path, False, "p")  # default ctypes logger, stepped by PlantFMU.step
    try:
        s0 = [p.get_state_bytes() for p in comp]
        fn, comps, vr_in, vr_out, t = _arrays(comp)
        y = np.zeros((3, 9))
        status = np.zeros(3, np.int32)
        Yc = np.empty((n, 3, 9))
        for k in range(n):
            u = np.ascontiguousarray(U[k])
            assert C.step_plants(fn, comps, u, y, t, DT, vr_in, vr_out, status) == -1
            assert status.tolist() == [0, 0, 0]
            Yc[k] = y
        C.store_times(comp, t)
        for p in comp:  # the FMU's own clock agrees with the times handed back
            assert p.time == p.get("time")
        Yp = np.array([[plain[r].step(U[k, r, 0], U[k, r, 1], DT) for r in range(3)] for k in range(n)])
        # the same instances again, from their saved start states, through PlantFMU.step
        for p, s in zip(comp, s0):
            p.set_state_bytes(s)
        Ys = np.array([[comp[r].step(U[k, r, 0], U[k, r, 1], DT) for r in range(3)] for k in range(n)])
        assert np.array_equal(Yc.view(np.int64), Yp.view(np.int64))
        assert np.array_equal(Yc.view(np.int64), Ys.view(np.int64))
        assert t.tolist() == [p.time for p in plain]
        # not trivially equal: the robots moved, differently
        assert np.all(np.abs(Yc[-1] - Yc[0]).max(axis=1) > 1e-2)
        assert not np.array_equal(Yc[:, 0], Yc[:, 1])
    finally:
        _close(comp, plain)


def test_errors_return_the_robot_and_status_and_log_the_fmus_message(fmu_path):
    comp = _plants(fmu_path, True, "r")
    ref = _plants(fmu_path, False, "r")  # same names: the same texts from the ctypes logger
    try:
        fn, comps, vr_in, vr_out, t = _arrays(comp)
        y = np.zeros((3, 9))
        status = np.zeros(3, np.int32)
        u = np.full((3, 2), 1.5)
        assert C.step_plants(fn, comps, u, y, t, DT, vr_in, vr_out, status) == -1
        for p in ref:
            p.step(1.5, 1.5, DT)

        # NaN voltage of robot 1: fmi2SetReal rejects it; robot 0 has stepped, robot 2 is not reached
        u[1, 0] = math.nan
        t_before = t.copy()
        code = C.step_plants(fn, comps, u, y, t, DT, vr_in, vr_out, status)
        assert code == 4 * 1 + C.CALL_SET_REAL and C.failure(code) == (1, "fmi2SetReal")
        assert status.tolist() == [0, 3, -1]
        assert t[0] == t_before[0] + DT and t[1] == t_before[1] and t[2] == t_before[2]
        got = comp[1].drain_log()
        with pytest.raises(PlantFMUError) as exc:
            ref[1].step(math.nan, 1.5, DT)
        assert got == [ref[1].log[-1]]
        assert got[0][0] == 3 and got[0][1] == "logStatusError" and "must be finite" in got[0][2]
        assert exc.value.messages == [got[0][2]]
        assert comp[1].drain_log() == []  # drained once

        # wrong communication point of robot 2 (robots 0, 1 step on)
        ref[0].step(1.5, 1.5, DT)
        u[1, 0] = 1.5
        t[2] += 0.25
        code = C.step_plants(fn, comps, u, y, t, DT, vr_in, vr_out, status)
        assert C.failure(code) == (2, "fmi2DoStep") and status.tolist() == [0, 0, 3]
        got = comp[2].drain_log()
        ref[2]._t += 0.25
        with pytest.raises(PlantFMUError):
            ref[2].step(1.5, 1.5, DT)
        assert got == [ref[2].log[-1]] and "does not match the FMU time" in got[0][2]

        # nothing was changed by the rejected calls: fix the time, and every robot steps on as before
        t[2] -= 0.25
        ref[2]._t -= 0.25
        ref[0].step(1.5, 1.5, DT)
        ref[1].step(1.5, 1.5, DT)
        for _ in range(3):
            assert C.step_plants(fn, comps, u, y, t, DT, vr_in, vr_out, status) == -1
            yr = np.array([p.step(1.5, 1.5, DT) for p in ref])
            assert np.array_equal(y.view(np.int64), yr.view(np.int64))
    finally:
        _close(comp, ref)


def test_compiled_log_keeps_status_category_and_percent_text(fmu_path):
    """The texts of the ctypes sink: '%%' undone, category and status kept, NULL-free."""
    from ctypes import c_char_p

    a = PlantFMU(fmu_path, name="pct", compiled_log=True)
    b = PlantFMU(fmu_path, name="pct")
    try:
        cats = (c_char_p * 1)(b"100%_sure %d")
        for p in (a, b):
            assert p._slave.dll.fmi2SetDebugLogging(p._c, 1, 1, cats) == 3
        got = a.drain_log()
        assert got == [b.log[-1]]
        assert '"100%_sure %d"' in got[0][2]
        # the PlantFMU methods quote the drained messages in their errors, as with the ctypes logger
        with pytest.raises(PlantFMUError) as ea:
            a.set_parameter("m", -1.0)
        with pytest.raises(PlantFMUError) as eb:
            b.set_parameter("m", -1.0)
        assert ea.value.messages == eb.value.messages and ea.value.messages
        assert list(a.log) == list(b.log)
    finally:
        a.close()
        b.close()


def test_ring_overflow_drops_the_oldest_and_counts_them(fmu_path):
    from ctypes import c_double, c_uint

    a = PlantFMU(fmu_path, name="small", compiled_log=True, log_bytes=512)
    b = PlantFMU(fmu_path, name="small", log_size=1000)
    try:
        vr = (c_uint * 1)(a._vr["b_v"])
        for k in range(40):  # 40 different messages ("... b_v must be >= 0, got -k.5 ..."), no drain between
            for p in (a, b):
                assert p._setReal(p._c, vr, 1, (c_double * 1)(-k - 0.5)) == 3
        b_log = list(b.log)
        ring = a._ring
        got = ring.drain()
        assert len(b_log) == 40 and len(set(b_log)) == 40
        assert ring.count == 40 and ring.dropped == 40 - len(got) and 0 < len(got) < 40
        assert got == b_log[-len(got):]
        assert sum(4 + len(c) + len(m.encode()) for _, c, m in got) <= 512
        # and the instance still works: a good value goes in, and its errors are quoted as before
        a.set_parameter("b_v", 0.25)
        assert a.get("b_v") == 0.25
    finally:
        a.close()
        b.close()


_CHILD = textwrap.dedent("""
    import json, sys
    import numpy as np
    from wmr_cosim.plant_fmus import PlantFMU
    from wmr_cosim.plant_fmus import compiled as C
    plants = [PlantFMU(sys.argv[1], name=f"s{i}", compiled_log=True, x0=float(i)) for i in range(2)]
    ref = [PlantFMU(sys.argv[1], name=f"q{i}", x0=float(i)) for i in range(2)]
    fn, comps = C.function_addresses(plants), C.comp_addresses(plants)
    vi, vo = C.value_references(plants)
    t, y, st = C.plant_times(plants), np.zeros((2, 9)), np.zeros(2, np.int32)
    u = np.array([[3.0, -2.0], [1.0, 4.0]])
    same = True
    for k in range(20):
        code = C.step_plants(fn, comps, u, y, t, 2e-3, vi, vo, st)
        yr = np.array([p.step(*u[i], 2e-3) for i, p in enumerate(ref)])
        same = same and code == -1 and np.array_equal(y.view(np.int64), yr.view(np.int64))
    s = C.step_plants.stats
    print(json.dumps({"hits": sum(s.cache_hits.values()), "misses": sum(s.cache_misses.values()),
                      "logger_hits": C.fmu_logger.cache_hits, "same": bool(same), "fn": int(fn[1])}))
""")


def test_the_cache_serves_a_new_process_without_recompiling(fmu_path):
    # this process has compiled (or loaded) step_plants and the logger: the cache is populated
    plants = [PlantFMU(fmu_path, name="w", compiled_log=True)]
    try:
        fn, comps, vi, vo, t = _arrays(plants)
        assert C.step_plants(fn, comps, np.zeros((1, 2)), np.zeros((1, 9)), t, DT, vi, vo,
                             np.zeros(1, np.int32)) == -1
    finally:
        _close(plants)
    env = dict(os.environ, NUMBA_DEBUG_CACHE="0")
    runs = []
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", _CHILD, str(fmu_path)], capture_output=True, text=True,
                             env=env, timeout=120)
        assert out.returncode == 0, out.stderr
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    for r in runs:
        assert r["same"] and r["hits"] == 1 and r["misses"] == 0 and r["logger_hits"] == 1
