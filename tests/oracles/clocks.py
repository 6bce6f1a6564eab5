"""The Python lockstep clock: `LockstepClock`, the step of the former Python co-simulation (the twin
of `cosim.step.chunk`)."""
from __future__ import annotations

from wmr_cosim.cosim.faults import ORIGIN_MASTER

from .assembly import System

__all__ = ["LockstepClock"]


class LockstepClock:
    """Steps as fast as they compute, over the modelled CAN FD bus (module docstring)."""

    label = ""

    def __init__(self, system: System):
        self.s = s = system
        s.sched.on_timer = self._on_timer
        fi = s.faults
        self.direct = s.master_bus is None  # assemble(transport="direct"): no python-can bus in the loop
        if fi is not None:
            self._enqueue_master = lambda fid, nb, t, item: fi.send(ORIGIN_MASTER, item[1], t)
            self._on_deliver = self._on_delivery_faults
        else:
            self._enqueue_master = s.sched.enqueue
            # the one-call path, unless a subclass intercepts deliveries (tests' attackers do)
            inline = self.direct and type(self)._deliver is LockstepClock._deliver
            self._on_deliver = self._on_delivery_direct if inline else self._on_delivery

    # -- the step -----------------------------------------------------------------------
    def begin_step(self, k: int) -> None:
        if self.s.faults is not None:
            self.s.faults.begin_step(k)

    def exchange(self, k: int) -> None:
        s = self.s
        t_ns = k * s.sched.step_ns
        cat, y, enqueue = s.cat, s.y, self._enqueue_master
        sec = s.bridge.secoc  # authentication: the plant side's MACs on SYNC and sensor frames
        m = cat.encode_sync(k)
        if sec is not None:
            sec.sign_frame(m, 4)
        enqueue(m.arbitration_id, len(m.data), t_ns, (ORIGIN_MASTER, m))
        offline = s.bridge.offline
        for r in range(len(s.plants)):
            if offline[r]:
                continue
            m = cat.encode_sensor(r, k, y[r])
            if sec is not None:
                sec.sign_frame(m, 32)
            enqueue(m.arbitration_id, len(m.data), t_ns, (ORIGIN_MASTER, m))
        s.sched.advance(on_delivery=self._on_deliver)
        self.quiesce()  # anything else on the channels
        if s.faults is not None:
            s.faults.end_step(k)

    def end_step(self, k: int) -> None:
        pass

    # -- deliveries --------------------------------------------------------------------------
    def _on_timer(self, t_ns: int, mask: int, step: int) -> None:
        s = self.s
        s.now = t_ns
        nodes = s.nodes
        r = 0
        while mask:
            if mask & 1 and nodes[r].done_step < step:  # (the usual case: answered already)
                nodes[r].on_sensor_deadline(step)
            mask >>= 1
            r += 1

    def _on_delivery_faults(self, d) -> None:
        """Delivery through the manipulator (loss, bit flips): the receivers get its frame, if any."""
        msg = self.s.faults.deliver(d.item[0], d.item[1], self.s.bridge.k, d.t_done)
        if msg is not None:
            self._deliver(d, d.item[0], msg)

    def _on_delivery(self, d) -> None:
        origin, msg = d.item
        self._deliver(d, origin, msg)

    def _deliver(self, d, origin: int, msg) -> None:
        if self.direct:
            self._deliver_direct(d, origin, msg)
            return
        s = self.s
        msg.timestamp = d.t_done * 1e-9
        if s.logger is not None:
            s.logger.on_message_received(msg)
        s.now = d.t_done
        if origin >= 0:  # a node's frame: the other nodes (local loopback) and the bridge's bus
            s.node_port.transmit(msg, s.nodes[origin])
            m = s.master_bus.recv(0)
            if m is not None:
                s.bridge.accept(m)
        elif origin == ORIGIN_MASTER:
            s.master_bus.send(msg)
            s.node_port.recv_one()
        else:  # a foreign node (babbling, injecting): every receiver gets it
            s.node_port.dispatch(msg)
            s.bridge.accept(msg)

    def _on_delivery_direct(self, d) -> None:
        """`_on_delivery` without the `direct` test of `_deliver` (the usual path: no faults)."""
        origin, msg = d.item
        self._deliver_direct(d, origin, msg)

    def _deliver_direct(self, d, origin: int, msg) -> None:
        """`_deliver` without the python-can buses: the same receivers in the same order, the same
        frame object (the bus copies only made each receiver its own `can.Message`; no receiver
        changes a frame it gets)."""
        s = self.s
        msg.timestamp = d.t_done * 1e-9
        if s.logger is not None:
            s.logger.on_message_received(msg)
        s.now = d.t_done
        if origin >= 0:  # a node's frame: the other nodes (local loopback), then the plant side
            s.node_port.dispatch(msg, s.nodes[origin])
            s.bridge.accept(msg)
        elif origin == ORIGIN_MASTER:
            s.node_port.dispatch(msg)
        else:  # a foreign node (babbling, injecting): every receiver gets it
            s.node_port.dispatch(msg)
            s.bridge.accept(msg)

    def quiesce(self) -> None:
        """Hand over every frame still waiting on the python-can channels (none with the direct
        transport: it has delivered every frame already)."""
        if self.direct:
            return
        s = self.s
        recv, accept = s.master_bus.recv, s.bridge.accept
        msg = recv(0)
        while msg is not None:
            accept(msg)
            msg = recv(0)
        s.node_port.drain()

    # -- run, checkpoints ------------------------------------------------------------------
    def start(self, engine) -> None:
        pass

    def finish(self, engine) -> None:
        pass

    def status(self) -> str:
        return ""

    def state(self) -> dict:
        return {"now": self.s.now}

    def load_state(self, st: dict) -> None:
        self.s.now = int(st["now"])
