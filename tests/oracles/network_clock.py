"""Lockstep over several modelled buses (``bus.topology = "local"``; `bus.network.BusNetwork`).

The step is the lockstep clock's (cosim/clocks.py): SYNC(k) and the sensor frames go out at the
step start, the in-process nodes react at the bus time of each delivery, sensor deadlines are
timers. What changes is where frames travel: robot k's SYNC, sensor frame and command on its
local bus ``local-k``, NN weights and heartbeats on the ``shared`` bus (bus/topology.py). A
frame is delivered to the receivers attached to its bus: SYNC on ``local-k`` reaches controller
k only; commands reach the plant side; weights and heartbeats every other controller. Each bus
has its own log (`bus-local-3.log`, `bus-shared.log`: `bus.topology.log_name`). Faults pass
through the same manipulator: what it queues goes onto the frame's own bus.
"""
from __future__ import annotations

from .network import BusNetwork

from .assembly import System
from .clocks import LockstepClock
from wmr_cosim.cosim.faults import ORIGIN_MASTER

__all__ = ["NetworkClock"]


class NetworkClock(LockstepClock):
    """Steps as fast as they compute, over a network of modelled buses (module docstring): the
    lockstep clock's step, timers and run hooks; deliveries per bus."""

    def __init__(self, system: System, loggers: list | None, wire_robot: list[int | None]):
        self.s = s = system
        net: BusNetwork = s.sched
        self.net = net
        net.on_timer = self._on_timer
        self.direct = True
        self.loggers = loggers or [None] * len(net.wires)
        self.wire_robot = wire_robot  # robot index of a local wire, None for the shared bus
        self.sync_id = s.cat.encode_sync(0).arbitration_id
        fi = s.faults
        if fi is not None:  # the manipulator queues onto the network, which puts each frame on its bus
            self._enqueue_master = lambda fid, nb, t, item: fi.send(ORIGIN_MASTER, item[1], t)
        else:
            self._enqueue_master = net.enqueue
        self._on_deliver = self._on_wire_delivery  # LockstepClock.exchange: net.advance(on_delivery=...)

    def _on_wire_delivery(self, d, wire: int) -> None:
        s = self.s
        origin, msg = d.item
        if s.faults is not None:
            msg = s.faults.deliver(origin, msg, s.bridge.k, d.t_done)
            if msg is None:
                return
        msg.timestamp = d.t_done * 1e-9
        log = self.loggers[wire]
        if log is not None:
            log.on_message_received(msg)
        s.now = d.t_done
        port = s.node_port
        if msg.arbitration_id == self.sync_id and self.wire_robot[wire] is not None:
            node = s.nodes[self.wire_robot[wire]]  # a local bus's SYNC: its one controller
            if id(node) not in port.offline:
                node.on_message(msg)
            return
        if origin >= 0:
            port.dispatch(msg, s.nodes[origin])
            s.bridge.accept(msg)
        elif origin == ORIGIN_MASTER:
            port.dispatch(msg)
        else:  # a foreign node (babbling, injecting)
            port.dispatch(msg)
            s.bridge.accept(msg)

    def quiesce(self) -> None:
        """Every frame is delivered by the network itself: nothing waits anywhere."""

    def state(self) -> dict:
        raise NotImplementedError("checkpoints of a multi-bus topology")  # refused before a run starts

    def load_state(self, st: dict) -> None:
        raise NotImplementedError("checkpoints of a multi-bus topology")
