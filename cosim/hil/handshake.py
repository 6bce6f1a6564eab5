"""The start-up handshake of real-time mode: the plant side and every controller run one scenario.

Before the first SYNC every process announces a HELLO frame (bus/wmr.dbc: the master's at
0x740, robot k's controller at 0x741 + k) with the digest of the scenario it runs, its dt
and its robot count. A process that receives a HELLO with another digest sends its own
once more (so the other side sees the mismatch too) and stops with one line naming both
digests, dts and robot counts (`ScenarioMismatch`, exit 2). A controller sends its first HELLO
as soon as its bus is open, before it builds and warms up its node (numba's code loaded or
compiled: seconds, minutes under an emulated CPU), so the plant side sees it, and a scenario
mismatch, at once; after the warm-up it sends its HELLO with "ready" heartbeats (authenticated
in the run's session with `[security] auth`). The plant side starts the steps only when every
robot's controller has sent a HELLO with its digest and a valid "ready" heartbeat; a
controller acts on no SYNC before the plant's matching HELLO.

What is hashed (`handshake_digest`): the resolved scenario, `Scenario.to_dict()` (every
default filled in), as canonical JSON: keys sorted at every level, separators "," and ":",
no NaN or infinity, UTF-8; prefixed with the line ``wmr-cosim handshake 1``; SHA-256; the
first 8 bytes, little endian, as an unsigned 64-bit integer. Left out are the fields that
may legitimately differ between the processes of one run (`EXCLUDED`):

    run.name              a label (recording id, file names)
    run.duration          the plant side ends the run; controllers run while SYNCs come
    run.knowledge_window  follows run.duration (``--duration``); lockstep knowledge output only
    run.record_period     the plant side's trace sampling
    run.realtime          the mode of the process
    run.knowledge         a path on the controller's machine (the file itself is checked when
                          it is loaded: grid, robots, sha256)
    bus.url               each process's way onto the bus (the relay's virtual channel,
                          remote://HOST:PORT, socketcan://IF on each machine)
    bus.log               the plant side's log file name
    security.key_file     a path on each machine (the same key may sit anywhere; whether
                          authentication is on, and the MAC length, are hashed; a wrong
                          key shows as frames with bad MACs, never as a path)

No path of a machine is hashed: the digest's input is the same wherever the files are.

Everything else is in: dt, seed, learning mode, graph, every controller gain and the RBF
grid, every robot's name, plant parameters, trajectory and initial state, the bus bit rates,
weight-exchange and heartbeat settings, the [faults] reactions, and the plant FMU's FMI version
(``[plant] fmi = 3``: the plant side and every controller must name the same; the default 2 is
left out of `Scenario.to_dict`, so the digests of scenarios without [plant] stand). Two files
that differ only in key order, comments or the excluded fields give the same digest.
"""
from __future__ import annotations

import can

from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.secoc import NONCE_BYTES
from wmr_cosim.errors import UserError

from ..parts import DIGEST_EXCLUDED, digest_dict, scenario_digest

__all__ = ["c_node_parameters", "EXCLUDED", "VERSION", "ScenarioMismatch", "handshake_digest", "handshake_dict", "describe",
           "mismatch_text", "hello_frame"]

VERSION = 1
EXCLUDED = DIGEST_EXCLUDED
handshake_dict = digest_dict  # the digest is cosim.parts' (the lockstep session nonce takes it too)
handshake_digest = scenario_digest


class ScenarioMismatch(UserError):
    """The other side of a real-time run announced another scenario (one line, exit 2)."""


def describe(digest: int, dt: float, n_robots: int) -> str:
    return f"{int(digest):016x} (dt {dt * 1e3:g} ms, {int(n_robots)} robots)"


def mismatch_text(who_else: str, theirs: dict, who_me: str, mine: dict) -> str:
    """One line: both sides' digests, dts and robot counts; `theirs`/`mine` are HELLO fields."""
    if int(theirs.get("version", VERSION)) != VERSION:
        return (f"scenario handshake: {who_else} speaks handshake version {int(theirs['version'])}, "
                f"{who_me} version {VERSION} (run the same wmr-cosim on both sides)")
    return (f"scenario mismatch: {who_else} runs scenario {describe(theirs['hash'], theirs['dt'], theirs['n_robots'])}, "
            f"{who_me} {describe(mine['hash'], mine['dt'], mine['n_robots'])}; start every process from the "
            f"same scenario (the digest covers the resolved scenario except {', '.join(EXCLUDED)})")


def hello_frame(cat: Catalog, r: int | None, hello: dict, secoc=None, nonce: bytes | None = None) -> can.Message:
    """The HELLO of robot r's controller (None: the plant side) with the fields `hello` (version,
    n_robots, dt, hash); with authentication (`secoc`) signed under the long-term key, carrying
    `nonce` (default: the session nonce of `secoc`; a controller's is the one it took, zeros before)."""
    msg = cat.encode_hello(r, hello["n_robots"], hello["dt"], hello["hash"], version=hello["version"])
    return secoc.sign_hello(msg, nonce) if secoc is not None else msg


class _HelloTap:
    """A controller's bus until the start-up handshake is done (cosim/hil/handshake.py): it checks the
    plant side's HELLO (another scenario digest: this side's HELLO once more, then
    `ScenarioMismatch`) and refuses a SYNC that comes before it. `send` is the bus's own.

    With authentication (`node.ns.secoc`) a HELLO counts only with a valid MAC (under the long-term
    key): one without is counted (`bad_hello`) and ignored, never fatal, since any process on the
    bus can send one; the plant side's authentic HELLO carries the run's session nonce, which the
    node switches to. A SYNC before it cannot be checked yet: it goes to the node (whose MAC check
    refuses it), not to a mismatch."""

    def __init__(self, bus, cat: Catalog, r: int, hello: dict, name: str, bus_url: str, node=None):
        self.bus = bus
        self.send = bus.send
        self.cat, self.r, self.hello, self.name, self.bus_url = cat, r, hello, name, bus_url
        self.master_id = cat.frame_id("hello", None)
        self.sync_id = cat.frame_id("sync")
        self.ok = False
        self.node = node
        self.secoc = node.ns.secoc if node is not None else None
        self.nonce = bytes(NONCE_BYTES)  # the plant side's session nonce, once its HELLO came
        self.bad_hello = 0

    def my_hello(self) -> can.Message:
        return hello_frame(self.cat, self.r, self.hello, self.secoc, self.nonce)

    def recv(self, timeout=None):
        msg = self.bus.recv(timeout)
        if msg is not None and not self.ok:
            fid = msg.arbitration_id
            if fid == self.master_id:
                fr = self.cat.decode(msg)
                if fr is not None:
                    nonce = None
                    if self.secoc is not None:
                        nonce = self.secoc.verify_hello(fid, msg.data)
                        if nonce is None:
                            self.bad_hello += 1  # not from a key holder: ignored
                            return msg
                    f = fr.fields
                    if int(f["version"]) != self.hello["version"] or int(f["hash"]) != self.hello["hash"]:
                        self.bus.send(self.my_hello())  # the plant side stops too
                        raise ScenarioMismatch(f"{self.name}: " + mismatch_text(
                            f"the plant side on {self.bus_url}", f, "this controller", self.hello))
                    if nonce is not None:
                        self.nonce = nonce
                        self.node.ns.set_session(nonce)  # every MAC of the run from now on
                    self.ok = True
            elif fid == self.sync_id and self.secoc is None:
                raise ScenarioMismatch(f"{self.name}: SYNC on {self.bus_url} before the plant side's HELLO "
                                       "(the plant side runs another version of wmr-cosim?)")
        return msg


def c_node_parameters(scenario, u_R: float, u_L: float) -> dict:
    """The C-node Network FMU's parameters (`lsbus_fmus.c_node`) for a loaded scenario: the constant
    voltages and what its HELLO announces, as `wmr-cosim handshake --json` prints them (robots,
    dt_s, digest) and the SocketCAN program takes them (`$(wmr-cosim handshake --args S)`)."""
    return {"u_R": float(u_R), "u_L": float(u_L), "n_robots": int(scenario.n_robots), "dt": float(scenario.run.dt),
            "scenario_digest": int(handshake_digest(scenario))}
