"""Progress (cosim/progress.py): plain lines at the stated cadence off a terminal (never a carriage
return), a tqdm bar on one (a pty), nothing when quiet; the engine's and the CLI's progress through it.

The expected lines are worked out in the test from the rule (a line once both 10 % of the steps and
30 s have passed since the last one; one closing line unless the last line was at the end), with a
fake clock, so no test depends on the machine's speed.
"""
from __future__ import annotations

import io
import os
import pty
import re
import select
import subprocess
import sys
from pathlib import Path

import pytest

from wmr_cosim.cosim.progress import LINE_FRACTION, LINE_SECONDS, Progress

ROOT = Path(__file__).resolve().parents[1]


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _drive(total: int, seconds_per_step: float, **kw) -> tuple[str, list[int], int]:
    """Run a Progress over `total` steps on a StringIO; (output, k of each plain line, extra calls)."""
    clock, out, calls = FakeClock(), io.StringIO(), [0]

    def extra() -> str:
        calls[0] += 1
        return "ok"

    p = Progress("job", total, out, clock=clock, **kw)
    for k in range(1, total + 1):
        clock.t += seconds_per_step
        p.update(k, extra=extra)
    p.close()
    text = out.getvalue()
    ks = [int(m) for m in re.findall(r"\((\d+)/%d steps\)" % total, text)]
    return text, ks, calls[0]


def _expected(total: int, seconds_per_step: float) -> list[int]:
    """The rule, written again: a line at step k once k - last >= 10 % of total and 30 s have passed."""
    ks, last_k, last_t = [], 0, 0.0
    for k in range(1, total + 1):
        t = k * seconds_per_step
        if t - last_t >= LINE_SECONDS - 1e-9 and (k - last_k) >= LINE_FRACTION * total - 1e-9:
            ks.append(k)
            last_k, last_t = k, t
    if not (ks and ks[-1] == total):
        ks.append(total)  # the closing line
    return ks


@pytest.mark.parametrize("total,sps", [(3600, 1.0),    # 1 h: 10 % (6 min) is rarer than 30 s
                                       (100, 1.0),     # 100 s: 30 s is rarer than 10 %
                                       (1000, 0.01),   # 10 s: no line before the closing one
                                       (7, 13.0)])     # few long steps
def test_plain_lines_follow_the_rarer_of_ten_percent_and_thirty_seconds(total, sps):
    text, ks, calls = _drive(total, sps)
    assert "\r" not in text and "\x1b" not in text
    assert ks == _expected(total, sps)
    assert len(text.splitlines()) == len(ks)  # nothing else is printed
    assert calls == len(ks)  # the status function is called only for the lines it goes into
    assert text.splitlines()[-1].startswith("  [job] ") and ", ok" in text.splitlines()[-1]
    if total == 3600:
        assert ks == list(range(360, 3601, 360))  # every 10 %, and the last one is the closing line
        assert "eta 54 min" in text.splitlines()[0]  # 3240 s left after the first 360


def test_closing_line_says_where_an_interrupted_task_stopped():
    clock, out = FakeClock(), io.StringIO()
    p = Progress("run", 200, out, clock=clock, start=50)  # a resumed run: steps 50..200
    clock.t += 5.0
    p.update(80)
    p.close()
    p.close()  # a second close prints nothing more
    assert out.getvalue() == "  [run] stopped at 40 % (80/200 steps), wall 5 s\n"


def test_quiet_prints_nothing_and_line_every_zero_prints_every_update():
    out = io.StringIO()
    with Progress("x", 10, out, quiet=True) as p:
        for k in range(11):
            p.update(k, extra=lambda: 1 / 0)  # never called
        p.write("not shown")
    assert out.getvalue() == ""
    clock = FakeClock()
    with Progress("sweep", 3, out, unit="run", line_every=(0.0, 0.0), clock=clock) as p:
        for k in (1, 2, 3):
            p.update(k, extra=f"point {k}: ok")
        p.write("  point 3: FAILED: why")
    lines = out.getvalue().splitlines()
    assert [ln.split(", wall")[0] for ln in lines[:3]] == [f"  [sweep] {p} % ({k}/3 runs)" for k, p in
                                                            ((1, 33), (2, 67), (3, 100))]
    assert lines[3] == "  point 3: FAILED: why" and len(lines) == 4  # no closing line: the last one said it


def _read_pty(fd: int, until: float = 5.0) -> bytes:
    data = b""
    while True:
        r, _, _ = select.select([fd], [], [], until)
        if not r:
            return data
        try:
            chunk = os.read(fd, 65536)
        except OSError:  # the other end closed
            return data
        if not chunk:
            return data
        data += chunk
        until = 0.5


def test_a_bar_on_a_terminal():
    master, slave = pty.openpty()
    stream = os.fdopen(slave, "w", buffering=1, encoding="utf-8")
    try:
        assert stream.isatty()
        clock = FakeClock()
        p = Progress("cooperative", 50, stream, clock=clock)
        assert p.bar is not None
        for k in range(1, 51):
            clock.t += 1.0
            p.update(k, extra="t = 1.0 s")
        p.write("a line that stays")
        p.close()
        stream.flush()
        text = _read_pty(master).decode("utf-8", "replace")
    finally:
        stream.close()
        os.close(master)
    assert "\r" in text  # redrawn in place
    assert re.search(r"cooperative: 100%\|.+\| 50/50", text), text
    assert "a line that stays" in text and "t = 1.0 s" in text


def test_engine_progress_off_a_terminal_has_no_carriage_return(tmp_path, fmu_path, capfd):
    from wmr_cosim.cosim.run import run_scenario
    from wmr_cosim.cosim.scenario import load_scenario

    sc = load_scenario(ROOT / "scenarios" / "paper-cooperative.toml").with_overrides(
        {"run.duration": 0.2, "run.knowledge_window": [0.18, 0.2]})
    run_scenario(sc, tmp_path / "r", progress=True, fmu_path=fmu_path)
    err = capfd.readouterr().err
    assert "\r" not in err
    # a 0.2 s run takes less than 30 s of wall time: only the closing line
    assert re.fullmatch(r"  \[paper-cooperative\] done 100 % \(100/100 steps\), wall \d+ s, t = 0\.2 s\n", err), err


def test_cli_run_on_a_terminal_draws_a_bar(tmp_path, fmu_path):
    """`wmr-cosim run` with stderr on a pty: tqdm's bar, redrawn with carriage returns, left at 100 %."""
    master, slave = pty.openpty()
    env = dict(os.environ, COLUMNS="120")
    proc = subprocess.Popen([sys.executable, "-m", "wmr_cosim.cosim.cli", "run",
                             str(ROOT / "scenarios" / "paper-cooperative.toml"), "--duration", "0.4",
                             "--out", str(tmp_path / "r")], stdout=subprocess.PIPE, stderr=slave, stdin=subprocess.DEVNULL,
                            env=env)
    os.close(slave)
    try:
        text = b""
        while proc.poll() is None:
            text += _read_pty(master, 1.0)
        text += _read_pty(master, 0.5)
    finally:
        os.close(master)
    assert proc.wait(timeout=60) == 0, text
    text = text.decode("utf-8", "replace")
    assert "\r" in text and re.search(r"paper-cooperative: 100%\|.+\| 200/200", text), text
