"""wmr_cosim.leanimport: python-can without asammdf, and Rerun recordings written without pandas,
while pandas stays importable in other threads and afterwards (checked in fresh interpreters)."""
from __future__ import annotations

import subprocess
import sys
import textwrap


def _py(code: str) -> str:
    res = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return res.stdout.strip()


def test_import_can_lean_leaves_asammdf_out_and_mf4_loads_it_when_asked():
    out = _py("""
        import sys
        from wmr_cosim.leanimport import import_can_lean
        import_can_lean()
        import can
        print("asammdf" in sys.modules, "pandas" in sys.modules)
        from wmr_cosim.bus.log import mf4_module
        print(mf4_module().asammdf is not None)
    """)
    assert out.splitlines() == ["False False", "True"]


def test_a_recording_is_written_without_pandas_and_pandas_imports_elsewhere(tmp_path):
    out = _py(f"""
        import sys, threading
        import numpy as np
        from wmr_cosim.cosim.records.recorder import RrdRecorder, make_blueprint
        from wmr_cosim.leanimport import without_pandas
        seen = []
        with RrdRecorder({str(tmp_path / 'a.rrd')!r}, make_blueprint(["robot1"], with_events=True)) as rec:
            rec.log_events("/events", [0.0, 1.0], ["start", "stop"])
            rec.log_scalar_columns("/robot1/z/z1", np.arange(3.0), np.ones(3), names="z1")
            seen.append("pandas" in sys.modules)
            t = threading.Thread(target=lambda: seen.append(__import__("pandas").__name__))
            t.start(); t.join()                   # another thread imports it as usual
        print(seen[0], seen[1])
        with without_pandas():
            pass
        import pandas                              # and so does this one afterwards
        print(pandas.__name__)
    """)
    assert out.splitlines() == ["False pandas", "pandas"]
    from rerun.chunk import RrdReader
    assert RrdReader(tmp_path / "a.rrd") is not None


def test_inside_the_block_pandas_is_refused_in_this_thread():
    out = _py("""
        from wmr_cosim.leanimport import without_pandas
        with without_pandas():
            with without_pandas():
                pass
            try:
                import pandas
                print("imported")
            except ModuleNotFoundError as exc:
                print("refused", exc.name)
    """)
    assert out == "refused pandas"


def test_prefetch_imports_in_a_thread_without_pandas_and_leaves_errors_to_the_caller():
    out = _py("""
        import sys
        from wmr_cosim.leanimport import prefetch
        t = prefetch(".records.recorder", "wmr_cosim.cosim")
        t.join(120)
        print(not t.is_alive(), "wmr_cosim.cosim.records.recorder" in sys.modules, "rerun" in sys.modules,
              "pandas" in sys.modules)
        print(prefetch("wmr_cosim.cosim.records.recorder"))   # imported already: nothing to do
        t = prefetch("wmr_cosim.no_such_module")
        t.join(30)
        try:
            import wmr_cosim.no_such_module
        except ModuleNotFoundError as e:
            print("caller:", e.name)
    """)
    assert out.splitlines() == ["True True True False", "None", "caller: wmr_cosim.no_such_module"]
