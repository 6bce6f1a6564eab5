"""A run's recording written by a helper process that has imported Rerun while the run went on.

Rerun's import takes 0.4-0.9 s: most of what a short `wmr-cosim run` spends beyond its run. A
thread cannot hide it (`wmr_cosim.leanimport.prefetch` does for long runs, whose compiled steps
release the GIL): an import holds the GIL, and a short run's own work is Python too. A process
can, on a machine with a second core. So the `run` command starts a helper (`start`), which
imports the recorder and waits on its stdin; at its end the run hands it the recording's inputs
(`RrdHelper.write`): the trace is the run's own ``trace.npz``, the rest goes into one scratch
file (arrays in an ``.npz``, no pickle; texts and numbers in JSON) that the helper reads and
deletes. The helper writes ``trace.rrd`` with the same `write_recording` as the in-process path
(`recorder.write_recording`: the same file, the same full-disk error) and the run waits for it. An error of the helper is
raised in the run (an `OSError` as itself), and a helper that is gone or cannot take the job
leaves the recording to the in-process path: the helper only ever saves time.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

__all__ = ["RrdHelper", "start", "encode_job", "decode_job", "ENV"]
# (imports nothing of the project at its top but numpy: the helper process's start-up is
# Python, numpy and Rerun)

_JOB = ".rrd-job"  # <stage>/.rrd-job.json and .npz: removed by the helper once read


def _enc(v, arrays: dict, key: str):
    """A JSON form of v with its arrays moved into `arrays` (TypeError for anything else)."""
    if isinstance(v, np.ndarray):
        if v.dtype.hasobject:
            raise TypeError(f"{key}: an object array")
        arrays[key] = v
        return {"a": key}
    if isinstance(v, (bool, int, float, str)) or v is None:
        return {"v": v}
    if isinstance(v, (np.integer, np.floating, np.bool_)):
        return {"v": v.item()}
    if isinstance(v, dict):
        if not all(isinstance(k, str) for k in v):
            raise TypeError(f"{key}: a dict with keys that are not texts")
        return {"d": {k: _enc(x, arrays, f"{key}.{k}") for k, x in v.items()}}
    if isinstance(v, tuple) and hasattr(v, "_fields"):  # a NamedTuple (records.sampler.TextLog)
        return {"nt": f"{type(v).__module__}:{type(v).__qualname__}",
                "f": [_enc(x, arrays, f"{key}.{i}") for i, x in enumerate(v)]}
    if isinstance(v, (list, tuple)):
        return {"t" if isinstance(v, tuple) else "l": [_enc(x, arrays, f"{key}.{i}") for i, x in enumerate(v)]}
    raise TypeError(f"{key}: {type(v).__name__} cannot go to the recording helper")


_NAMED = {"wmr_cosim.cosim.records.sampler:TextLog"}  # the NamedTuples a job may carry


def _dec(j, arrays):
    if "a" in j:
        return arrays[j["a"]]
    if "v" in j:
        return j["v"]
    if "d" in j:
        return {k: _dec(x, arrays) for k, x in j["d"].items()}
    if "nt" in j:
        if j["nt"] not in _NAMED:
            raise ValueError(f"recording job: unknown type {j['nt']}")
        from .sampler import TextLog

        return TextLog(*(_dec(x, arrays) for x in j["f"]))
    if "t" in j:
        return tuple(_dec(x, arrays) for x in j["t"])
    return [_dec(x, arrays) for x in j["l"]]


def encode_job(kw: dict) -> tuple[str, dict]:
    """(JSON text, arrays) of `write_recording`'s keyword arguments (the trace excepted)."""
    arrays: dict = {}
    doc = {k: _enc(v, arrays, k) for k, v in kw.items()}
    return json.dumps(doc, allow_nan=True), arrays


def decode_job(text: str, arrays) -> dict:
    return {k: _dec(v, arrays) for k, v in json.loads(text).items()}


class RrdHelper:
    """The helper process of one run (`start`)."""

    def __init__(self, proc: subprocess.Popen):
        self.proc = proc

    def write(self, stage: Path, **kw) -> bool:
        """Write <stage>/trace.rrd from <stage>/trace.npz and `kw` (`rundir.write_recording`'s
        arguments but the trace) in the helper; False (nothing written) if the helper is gone or
        cannot take the job. Raises the helper's error."""
        where = os.fsencode(Path(stage).resolve())
        if self.proc.poll() is not None or b"\n" in where:  # (the job's path goes as one line)
            return False
        try:
            text, arrays = encode_job(kw)
        except TypeError:
            return False
        base = stage / _JOB
        with open(base.with_suffix(".npz"), "wb") as fh:
            np.savez(fh, **arrays)
        base.with_suffix(".json").write_text(text, encoding="utf-8")
        try:
            out, err = self.proc.communicate(where + b"\n")  # (a helper gone by now: EPIPE ignored)
        finally:
            self._clean(base)
        reply = out.decode("utf-8", "replace").strip().splitlines()
        if self.proc.returncode == 0 and reply and reply[-1] == "ok":
            return True
        last = reply[-1] if reply else ""
        if last.startswith("oserror "):
            _, no, msg = last.split(" ", 2)
            raise OSError(int(no), msg, str(stage / "trace.rrd"))
        if last.startswith("error "):
            raise RuntimeError(f"{stage / 'trace.rrd'}: {last[6:]}")
        tail = err.decode("utf-8", "replace").strip().splitlines()[-1:] or [f"exit status {self.proc.returncode}"]
        raise RuntimeError(f"{stage / 'trace.rrd'}: the recording helper failed: {tail[0]}")

    @staticmethod
    def _clean(base: Path) -> None:
        for suffix in (".npz", ".json"):
            try:
                base.with_suffix(suffix).unlink()
            except FileNotFoundError:
                pass

    def close(self) -> None:
        """End the helper if it did not get a job (it holds nothing: it is killed)."""
        if self.proc.returncode is not None:
            return
        self.proc.kill()
        self.proc.communicate()

    def __enter__(self) -> "RrdHelper":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _spare_core() -> bool:
    """A core this process does not need, by the load average (1 min): a helper on a busy machine
    (a test suite, a sweep beside the run) would only add its start-up's CPU time to the run's."""
    cores = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # (no load average on this system)
        load = 0.0
    return cores >= 2 and load <= cores - 1


ENV = "WMR_COSIM_RRD_HELPER"  # auto (the default), always, never


def start(*, always: bool = False) -> RrdHelper | None:
    """A helper that is importing Rerun now; None where it would not save time (Rerun imported in
    this process already, or no core to spare: `_spare_core`), unless `always` or $WMR_COSIM_RRD_HELPER
    is "always"; None if that is "never" (the test suite's setting: its runs do not depend on the
    load of the machine)."""
    mode = os.environ.get(ENV, "auto").strip().lower() or "auto"
    if mode not in ("auto", "always", "never"):
        from wmr_cosim.errors import UserError

        raise UserError(f"${ENV}: must be auto, always or never, got {os.environ[ENV]!r}")
    if always or mode == "always":
        pass
    elif mode == "never" or "rerun" in sys.modules or not _spare_core():
        return None
    try:
        proc = subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, close_fds=True)
    except OSError:
        return None
    return RrdHelper(proc)


def _serve() -> int:
    from wmr_cosim.leanimport import without_pandas

    with without_pandas():  # pandas hidden, as `leanimport.prefetch` imports it
        from .recorder import write_recording  # Rerun: the import this process is for
    line = sys.stdin.buffer.readline().rstrip(b"\n")
    if not line:
        return 0  # the run ended without a recording for us
    stage = Path(os.fsdecode(line))
    base = stage / _JOB
    try:
        with np.load(base.with_suffix(".npz"), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        kw = decode_job(base.with_suffix(".json").read_text(encoding="utf-8"), arrays)
        from .trace import Trace

        write_recording(stage / "trace.rrd", Trace.load_npz(stage / "trace.npz"), **kw)
    except OSError as exc:
        print(f"oserror {exc.errno or 0} {exc.strerror or exc}", flush=True)
        return 1
    except Exception as exc:  # noqa: BLE001 - reported to the run, which raises it
        print(f"error {type(exc).__name__}: {exc}".replace("\n", " "), flush=True)
        return 1
    print("ok", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_serve())
