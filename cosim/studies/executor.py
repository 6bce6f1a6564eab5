"""Many runs at once: in this process, on an embedded Dask `LocalCluster`, or on a Dask cluster.

    with Executor(workers=2) as ex:                  # LocalCluster, one process per worker
        for key, result in ex.run_all(jobs):         # jobs: {key: RunJob}; results as they finish
            ...

`workers=1` without a scheduler runs the jobs here, one after the other (no Dask at all).
`scheduler="tcp://host:8786"` uses an existing cluster. The embedded cluster binds
127.0.0.1 only and has no dashboard.

What a worker gets is small and plain: the resolved scenario as TOML text (`RunJob.scenario`),
the run directory to write, and flags. It builds the WMRPlant FMU once per FMI version its jobs'
scenarios name (`[plant] fmi`), in its own folder (`_worker_fmu`: the worker's local directory;
here: the project's build folder), and reuses it for every job; FMU handles never cross a process boundary. What comes back is a small dict
(`run_job`'s result: status, the metrics, the one-line error); traces, recordings and logs
stay in the run directories, which must be on a filesystem every worker and the caller see
(one machine: any folder; a cluster: a shared mount).

A job that fails (a user error, an exception in the run, a worker that died) gives a result
with status "failed" and a one-line error; it never stops the other jobs.
"""
from __future__ import annotations

import json
import logging
import os
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

__all__ = ["RunJob", "Executor", "run_job", "default_workers", "finished_run", "finished_metrics"]


@dataclass(frozen=True)
class RunJob:
    scenario: str  # resolved scenario TOML (Scenario.to_toml())
    out_dir: str  # absolute path of the run directory
    reuse: bool = True  # a finished run of the same resolved scenario in out_dir is returned as is
    progress: bool = False  # the run's own progress line (only for jobs run in this process)
    priority: int = 0  # higher first, among the jobs waiting for a worker


def default_workers() -> int:
    """One worker per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


_FMU: dict[int, Path] = {}


def _worker_fmu(fmi: int = 2) -> Path:
    """The FMU (FMI version `fmi`: 2 or 3) of this worker process: built once into its own folder,
    then reused."""
    fmu = _FMU.get(fmi)
    if fmu is None or not fmu.is_file():
        from wmr_cosim.plant_fmus.build import build_fmu, default_fmu, default_fmu3

        try:
            from distributed import get_worker

            folder = Path(get_worker().local_directory) / "wmr-fmu"
        except (ImportError, ValueError):
            folder = None
        if folder is not None:
            fmu = build_fmu(folder, fmi_version=f"{fmi}.0")
        else:
            fmu = default_fmu3() if fmi == 3 else default_fmu()
        _FMU[fmi] = fmu
    return fmu


def finished_run(out_dir: Path, sc) -> tuple[dict | None, str | None]:
    """(metrics, None) if out_dir holds a whole finished run of scenario `sc`; else (None, why it is not
    reused): None if out_dir is not there, else one phrase (a file missing, cut or empty:
    `rundir.incomplete_run`; metrics of another scenario). Cheap: sizes against the manifest, no hashing."""
    from ..records.rundir import incomplete_run

    out_dir = Path(out_dir)
    if not os.path.lexists(out_dir):
        return None, None
    why = incomplete_run(out_dir, sc)
    if why is not None:
        return None, why
    try:
        m = json.loads((out_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        return None, "metrics.json cannot be read"
    if not isinstance(m, dict) or m.get("scenario_sha256") != sc.sha256():
        return None, "it holds a run of another scenario"
    return m, None


def finished_metrics(out_dir: Path, sc) -> dict | None:
    """The metrics of a whole finished run of scenario `sc` in out_dir, else None (`finished_run`)."""
    return finished_run(out_dir, sc)[0]


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if not isinstance(exc, _user_error()) else text


def _user_error():
    from wmr_cosim.errors import UserError

    return UserError


def run_job(job: RunJob) -> dict:
    """Run one job (in a worker or here): {"status": "ok"|"reused"|"failed", "metrics", "error", "wall_s"},
    and "rerun" (why) where out_dir held an earlier run that was not whole (`finished_run`) and was run again."""
    t0 = time.perf_counter()
    try:
        from ..run import run_scenario
        from ..scenario import parse_scenario

        sc = parse_scenario(tomllib.loads(job.scenario))
        out = Path(job.out_dir)
        why = None
        if job.reuse:
            m, why = finished_run(out, sc)
            if m is not None:
                return {"status": "reused", "metrics": m, "error": None, "wall_s": 0.0}
        m = run_scenario(sc, out, progress=job.progress, fmu_path=_worker_fmu(sc.plant.fmi))
        res = {"status": "ok", "metrics": m, "error": None, "wall_s": time.perf_counter() - t0}
        if why is not None:  # an earlier run there was not whole: it was run again
            res["rerun"] = why
        return res
    except Exception as exc:  # noqa: BLE001 - a failed job is a result, not the end of the sweep
        return {"status": "failed", "metrics": None, "error": _one_line(exc), "wall_s": time.perf_counter() - t0}


CONNECT_S = 5.0  # s to connect to a --scheduler and to read its greeting
CLIENT_DEADLINE_S = 30.0  # s distributed's Client may take to start once the greeting was a Dask one
GREETING_MAX = 1 << 20  # bytes: a Dask handshake is a few hundred


class _ClientDeadline(Exception):
    pass


class _deadline:
    """SIGALRM after `seconds` raises in the waiting main thread (distributed's Client waits for a
    handshake read that has no timeout); elsewhere (not the main thread) no deadline."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.old = None

    def __enter__(self):
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            def expired(signum, frame):
                raise _ClientDeadline(f"no answer within {self.seconds:g} s")
            self.old = signal.signal(signal.SIGALRM, expired)
            signal.setitimer(signal.ITIMER_REAL, self.seconds)
        return self

    def __exit__(self, *exc) -> None:
        import signal

        if self.old is not None:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, self.old)


def check_scheduler(address: str) -> None:
    """Before distributed sees `address`: UserError (one line) unless it is tcp://HOST:PORT (or
    HOST:PORT) and a server there greets as a Dask scheduler does.

    distributed itself reads an SSH server's banner as the length of a 2.8 EiB frame (and tries
    to allocate it), waits for ever on a server that says nothing, and raises TypeError for
    tls:// without a security configuration and for ucx:// without UCX. A Dask server writes its
    handshake first: an 8-byte little-endian length, then that many bytes (a few hundred); this
    is read here, with a timeout, on a connection of its own."""
    import socket

    from wmr_cosim.errors import UserError

    scheme, sep, rest = address.partition("://")
    if not sep:
        scheme, rest = "tcp", address
    if scheme != "tcp":
        why = {"tls": "tls:// needs a TLS security configuration, which --scheduler does not take",
               "ucx": "ucx:// needs UCX"}.get(scheme, f"{scheme}:// is not a transport --scheduler takes")
        raise UserError(f"--scheduler {address}: {why}; give tcp://HOST:PORT (through an SSH tunnel if the "
                        "scheduler is remote)")
    host, colon, port_text = rest.rstrip("/").rpartition(":")
    host = host.strip("[]")
    if not colon or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise UserError(f"--scheduler {address}: expected tcp://HOST:PORT")
    port = int(port_text)
    try:
        sock = socket.create_connection((host, port), timeout=CONNECT_S)
    except OSError as exc:
        raise UserError(f"--scheduler: cannot connect to {address} ({exc.strerror or exc})") from None
    try:
        sock.settimeout(CONNECT_S)
        head = _read_exactly(sock, 8)
        n = int.from_bytes(head, "little") if len(head) == 8 else 0
        if len(head) < 8:
            raise UserError(f"--scheduler: {address} is not a Dask scheduler (it closed the connection without "
                            "a Dask handshake)")
        if not 0 < n <= GREETING_MAX:
            raise UserError(f"--scheduler: {address} is not a Dask scheduler (its first bytes {head!r} are no "
                            "Dask handshake)")
        if len(_read_exactly(sock, n)) < n:
            raise UserError(f"--scheduler: {address} is not a Dask scheduler (a handshake cut short)")
    except socket.timeout:
        raise UserError(f"--scheduler: {address} is not a Dask scheduler (no Dask handshake within "
                        f"{CONNECT_S:g} s)") from None
    except OSError as exc:
        raise UserError(f"--scheduler: cannot connect to {address} ({exc.strerror or exc})") from None
    finally:
        sock.close()


def _read_exactly(sock, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(min(n - len(buf), 65536))
        if not chunk:
            break
        buf += chunk
    return bytes(buf)


class Executor:
    """Runs `RunJob`s here (workers=1), on an embedded LocalCluster, or on a scheduler's cluster."""

    def __init__(self, workers: int | None = None, scheduler: str | None = None):
        from wmr_cosim.errors import UserError

        if workers is not None and workers < 1:
            raise UserError(f"--workers: must be >= 1, got {workers}")
        self.scheduler = scheduler
        self.workers = workers if workers is not None else (None if scheduler else default_workers())
        self.client = None
        self.cluster = None

    @property
    def local(self) -> bool:
        return self.scheduler is None and self.workers == 1

    def __enter__(self) -> "Executor":
        if self.local:
            return self
        from wmr_cosim.errors import UserError

        try:
            from distributed import Client, LocalCluster
        except ImportError:  # pragma: no cover - a dependency of the project
            raise UserError("--workers/--scheduler need dask distributed (pip install distributed)") from None
        if self.scheduler is not None:
            check_scheduler(self.scheduler)
            try:
                with _deadline(CLIENT_DEADLINE_S):
                    self.client = Client(self.scheduler, timeout=f"{CONNECT_S:g}s")
            except Exception as exc:  # noqa: BLE001 - distributed raises many types for a peer that is no scheduler
                raise UserError(f"--scheduler: cannot connect to {self.scheduler} "
                                f"({type(exc).__name__}: {' '.join(str(exc).split())[:120]})") from None
        else:
            self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                        host="127.0.0.1", dashboard_address=None, silence_logs=logging.ERROR,
                                        worker_dashboard_address=None)
            self.client = Client(self.cluster)
        return self

    def __exit__(self, *exc) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        self.client = self.cluster = None

    def run_all(self, jobs: dict, more=None) -> Iterator[tuple[object, dict]]:
        """Yield (key, result) for every job, in the order they finish.

        `more(key, result)`, if given, is called after each result has been consumed and returns
        further jobs ({key: RunJob}, possibly empty) that are queued at once: a job that needs an
        earlier one's output (a static run on a learning run's knowledge) starts as soon as that
        one ends, instead of after a whole phase. Waiting jobs start highest `priority` first,
        then in the order they were queued."""
        if self.client is None:
            queue = list(jobs.items())
            while queue:
                i = max(range(len(queue)), key=lambda n: (queue[n][1].priority, -n))
                key, job = queue.pop(i)
                res = run_job(job)
                yield key, res
                if more is not None:
                    queue.extend(more(key, res).items())
            return
        from distributed import as_completed

        futures: dict = {}

        def submit(batch: dict) -> list:
            new = []
            for key, job in batch.items():
                fut = self.client.submit(run_job, job, key=f"wmr-run-{len(futures)}-{time.time_ns()}", pure=False,
                                         priority=job.priority)
                futures[fut] = key
                new.append(fut)
            return new

        done = as_completed(submit(jobs))
        for fut in done:
            key = futures[fut]
            try:
                res = fut.result()
            except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker: the job failed, the others go on
                res = {"status": "failed", "metrics": None, "error": _one_line(exc), "wall_s": None}
            yield key, res
            if more is not None:
                for f in submit(more(key, res)):
                    done.add(f)
