"""Issue 23 (the second red-team pass), items 11-13: sweeps and studies against careless use.

Expectations: the stated error contract (one line, exit 2, nothing written); the number of
derangements from the subfactorial recurrence written here; what a fake "scheduler" (an SSH
banner, an HTTP server, silence) sends, written in the test; the rows of two sweeps into one
directory against the runs each was given.
"""
from __future__ import annotations

import math
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import run_cli

ROOT = Path(__file__).resolve().parents[1]
RING = ROOT / "scenarios" / "ring-32-local.toml"


def one_line(rc: int, err: str, *fragments: str, code: int = 2) -> str:
    assert rc == code, (rc, err)
    assert err.count("\n") == 1 and err.endswith("\n"), repr(err)
    assert "Traceback" not in err and "error" in err, err
    for f in fragments:
        assert f in err, (f, err)
    return err.strip()


def wmr(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "wmr_cosim.cosim.cli", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout)


# -- item 13: derangements are counted before they are listed ---------------------------------------

def _subfactorial(n: int) -> int:
    a, b = 1, 0  # !0, !1
    if n == 0:
        return a
    for k in range(2, n + 1):
        a, b = b, (k - 1) * (a + b)
    return b


def _ring_study(tmp_path: Path, exchanges: str) -> Path:
    d = tmp_path / "study32"
    d.mkdir(parents=True)
    text = RING.read_text()
    (d / "cooperative.toml").write_text(text.replace('[run]\n', '[run]\nlearning = "cooperative"\n', 1))
    dec = text.replace('[run]\n', '[run]\nlearning = "decentralized"\n', 1).replace("rho = 0.5\n", "rho = 0.0\n", 1)
    (d / "decentralized.toml").write_text(dec)
    (d / "study.toml").write_text(f'[study]\nname = "ring32"\ncooperative = "cooperative.toml"\n'
                                  f'decentralized = "decentralized.toml"\nexchanges = "{exchanges}"\n')
    return d


def test_derangements_of_32_robots_are_refused_at_once(tmp_path):
    """!32 = 9.6e34 permutations: one line naming the count, within seconds (it hung before), from
    the study file and from --exchanges alike; the cyclic exchanges of the same study are accepted."""
    from wmr_cosim.cosim.studies.study import StudyError, exchange_set

    assert _subfactorial(4) == 9 and _subfactorial(8) == 14833  # the recurrence itself
    d = _ring_study(tmp_path, "derangements")
    out = tmp_path / "out"
    t = time.monotonic()
    res = wmr("study", str(d), "--out", str(out), "--workers", "1", "--quiet", timeout=30)
    one_line(res.returncode, res.stderr, "derangements", f"{_subfactorial(32):.3g}")
    assert time.monotonic() - t < 30 and not out.exists()
    res = wmr("study", str(_ring_study(tmp_path / "c", "cyclic")), "--out", str(out), "--exchanges",
              "derangements", "--workers", "1", "--quiet", timeout=30)
    one_line(res.returncode, res.stderr, "derangements")
    assert len(exchange_set(32, "cyclic")) == 31
    for n in range(2, 8):
        assert len(exchange_set(n, "derangements")) == _subfactorial(n)
    with pytest.raises(StudyError, match="derangements"):
        exchange_set(9, "derangements")  # !9 = 133496 exchange pairs: 266 992 runs


# -- item 11: --scheduler at something that is no Dask scheduler ------------------------------------

class _FakeServer:
    """A TCP server on 127.0.0.1 that greets every connection as `kind` says (written here)."""

    GREETINGS = {"ssh": b"SSH-2.0-OpenSSH_8.9p1 Ubuntu-3ubuntu0.6\r\n",  # read as a 2.8 EiB frame length
                 "garbage": b"\x08\x00\x00\x00\x00\x00\x00\x00" + b"\xff" * 64,  # a frame of 8 bytes: no message
                 "close": b"", "silent": b""}

    def __init__(self, kind: str):
        self.kind = kind
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.port = self.sock.getsockname()[1]
        self.conns: list[socket.socket] = []
        self.stop = False
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while not self.stop:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(c)
            if self.kind == "close":
                c.close()
            elif self.GREETINGS[self.kind]:
                c.sendall(self.GREETINGS[self.kind])

    def close(self):
        self.stop = True
        self.sock.close()
        for c in self.conns:
            c.close()


@pytest.mark.parametrize("kind", ["ssh", "garbage", "close", "silent"])
def test_a_scheduler_address_that_is_no_dask_scheduler_is_one_line(tmp_path, kind):
    """An SSH server, a server sending junk, one closing at once, one that never answers (this
    hung for ever): one line, exit 2, within the connect timeout, nothing written."""
    srv = _FakeServer(kind)
    try:
        out = tmp_path / "out"
        t = time.monotonic()
        res = wmr("sweep", str(ROOT / "studies" / "gamma-period.toml"), "--out", str(out), "--scheduler",
                  f"tcp://127.0.0.1:{srv.port}", "--quiet", timeout=60)
        one_line(res.returncode, res.stderr, "--scheduler", f"127.0.0.1:{srv.port}")
        assert time.monotonic() - t < 45 and not out.exists()
    finally:
        srv.close()


@pytest.mark.parametrize("address", ["tls://127.0.0.1:8786", "ucx://127.0.0.1:8786", "inproc://x", "ws://127.0.0.1:1",
                                     "127.0.0.1", "tcp://127.0.0.1:99999", "tcp://:8786"])
def test_scheduler_addresses_of_other_transports_or_malformed_are_one_line(tmp_path, address):
    rc, _, err = run_cli(["sweep", str(ROOT / "studies" / "gamma-period.toml"), "--out", str(tmp_path / "o"),
                          "--scheduler", address, "--quiet"])
    one_line(rc, err, "--scheduler")
    assert not (tmp_path / "o").exists()


# -- item 12: one sweep, paper or study at a time in a directory -----------------------------------

@pytest.mark.parametrize("cmd", ["sweep", "paper", "study"])
def test_a_second_sweep_paper_or_study_into_a_busy_directory_is_one_line(tmp_path, cmd):
    """The first holds the directory while it waits on a --scheduler that never answers (a server
    of this test: it sees the connection, so the first has begun); a second into the same --out
    at that moment is one line, exit 2 (two sweeps at once rewrote each other's results.csv)."""
    args = {"sweep": ["sweep", str(ROOT / "studies" / "gamma-period.toml")],
            "paper": ["paper", "--duration", "0.05"],
            "study": ["study", str(ROOT / "studies" / "diverse-trajectories"), "--duration", "0.05"]}[cmd]
    out = tmp_path / "out"
    srv = _FakeServer("silent")
    first = subprocess.Popen([sys.executable, "-m", "wmr_cosim.cosim.cli", *args, "--out", str(out), "--scheduler",
                              f"tcp://127.0.0.1:{srv.port}", "--quiet"], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not srv.conns and time.monotonic() < deadline and first.poll() is None:
            time.sleep(0.02)
        assert srv.conns, first.communicate()
        rc, _, err = run_cli([*args, "--out", str(out), "--workers", "1", "--quiet"])
        one_line(rc, err, str(out), "another")
        first.terminate()  # (it would end on its silent scheduler after the connect timeout)
        _, err1 = first.communicate(timeout=60)
        assert first.returncode == 143 and "terminated" in err1, err1  # it unwound: its lock is removed
        assert not out.exists()
        assert not list(tmp_path.glob(".*lock"))  # both locks gone
    finally:
        if first.poll() is None:
            first.kill()
        srv.close()
