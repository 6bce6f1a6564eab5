"""The step loop of the real-time plant side, under the wall clock (`cosim.hil.wallclock.WallClock`).

One communication step k (docs/design.md, "One communication step"):

    clock.begin_step(k)       wait for t0 + k dt
    clock.exchange(k)         SYNC(k) and every robot's sensor frame out; commands collected until
                              the step's deadline (every frame for the plant side through the bridge)
    bridge.settle(k)          deadline misses, the watchdog (the compiled bridge, `cosim.step.bridge`)
    sampler.sample(k, y, u)   the trace
    plants doStep(dt)         with the bridge's voltages; peaks tracked
    clock.end_step(k)         log flush, overrun and slip accounting, slack-time GC

The lockstep co-simulation is the compiled step (`cosim.step.lockstep.Cosimulation`).
"""
from __future__ import annotations

import re
import time

from wmr_cosim.bus.catalog import EncodeRangeError
from wmr_cosim.errors import UserError

from ..assembly import System
from ..scenario import Scenario

__all__ = ["Engine", "PlantOutOfRange"]


class PlantOutOfRange(UserError):
    """A robot's plant state left what its sensor frame can carry (parameters that validate, such
    as an enormous friction or disturbance amplitude, that drive the plant beyond any sensor):
    the run ends with one line naming the robot, exit 2, nothing written."""


def _out_of_range(sc: Scenario, k: int, exc: EncodeRangeError) -> UserError:
    m = re.match(r"SENS_(\d+)\.", str(exc))
    if m is None or int(m.group(1)) >= sc.n_robots:
        return exc  # not a sensor frame: a bug, the traceback stays
    r = int(m.group(1))
    return PlantOutOfRange(f"{sc.robots[r].name}: its plant state left what its sensor frame carries at t = "
                           f"{k * sc.run.dt:.3f} s ({exc}); the parameters of robots[{r}].plant (friction, "
                           f"disturbance, ...) drive it out of any sensor's range")


class Engine:
    """Runs a `System` step by step under a clock (module docstring)."""

    def __init__(self, system: System, clock, *, progress: bool = False):
        self.system = system
        self.clock = clock
        self.progress = progress
        self.sc = system.sc
        self.dt = system.sc.run.dt
        self.n_steps = system.sc.run.n_steps
        self.k = 0
        self.wall_s = 0.0  # wall time inside run() (checkpoint writes excluded)

    def step(self) -> None:
        k = self.k
        s = self.system
        clock = self.clock
        s.bridge.begin(k)
        clock.begin_step(k)
        clock.exchange(k)
        bridge = s.bridge
        bridge.settle(k)
        u, y, dt = bridge.u, s.y, self.dt
        sampler = s.sampler
        sampler.sample(k, y, u)
        sampler.track_voltages(u)
        for r, p in enumerate(s.plants):
            y[r] = p.step(u[r, 0], u[r, 1], dt)
        sampler.track_currents(y)
        clock.end_step(k)
        self.k = k + 1

    def run(self, until_step: int | None = None, *, checkpoint=None) -> None:
        """Step to `until_step` (default: the end). `checkpoint(engine)` is called after every
        step whose index is a multiple of `checkpoint.every_steps` (if given). With `progress`:
        `cosim.progress.Progress` on stderr (a bar on a terminal, a few plain lines otherwise)."""
        from ..progress import Progress

        n = self.n_steps if until_step is None else min(until_step, self.n_steps)
        every = checkpoint.every_steps if checkpoint is not None else 0
        start_k = self.k
        prog = Progress(f"{self.sc.run.name}{self.clock.label}", n, start=start_k, quiet=not self.progress)
        report_every = max(1, min(256, (n - start_k) // 200))  # Progress throttles its own output
        t0 = time.perf_counter()
        self.clock.start(self)
        try:
            while self.k < n:
                try:
                    self.step()
                except EncodeRangeError as exc:
                    raise _out_of_range(self.sc, self.k, exc) from None
                k = self.k
                if every and k % every == 0 and k < n:
                    self.wall_s += time.perf_counter() - t0
                    checkpoint(self)
                    t0 = time.perf_counter()
                if (k - start_k) % report_every == 0:
                    self._show(prog, k)
        finally:
            self.clock.finish(self)
            self.wall_s += time.perf_counter() - t0
            self._show(prog, self.k)
            prog.close()

    def _show(self, prog, k: int) -> None:
        if prog.quiet:
            return

        def extra() -> str:  # called only when it is shown (the wall clock's status sorts its jitter)
            status = self.clock.status()
            return f"t = {k * self.dt:.1f} s" + (f", {status}" if status else "")

        prog.update(k, extra=extra)

    def state(self) -> dict:
        raise NotImplementedError("real-time runs have no checkpoints")
