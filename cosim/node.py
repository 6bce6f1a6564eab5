"""Controller node: one robot's controller wrapped in bus I/O.

A node sees only what the bus carries. It acts on SYNC(k) plus its own sensor frame of
step k: it runs the controller, sends its command frame for step k and, every
`weight_period_steps` steps (staggered by robot), the segment frames of its NN weights.
Weight frames of its graph neighbours are reassembled and verified by a
`bus.weights.WeightReceiver`; every complete array is folded into the consensus term.

Frames go out through `send(msg)`: in lockstep mode the master's bus model queues them
(arbitration, bus time), in real-time mode they go straight to the python-can bus. The
node code is the same for a virtual bus, python-can-remote and SocketCAN hardware.

`NodePort` is one python-can bus interface shared by the nodes of one process (several
controllers behind one CAN adapter); it dispatches received frames by ID.
"""
from __future__ import annotations

import math
from typing import Callable

import can
import numpy as np

from bus.catalog import Catalog
from bus.weights import WeightReceiver, WeightSender
from controller import AdaptiveController, BarrierViolation, KnowledgeAccumulator

U_LIMIT = 65.5  # |u| the command frame can carry [V] (DBC range 65.534 V)


class ControllerNode:
    def __init__(self, index: int, ctrl: AdaptiveController, catalog: Catalog, dt: float, *,
                 neighbours: tuple[int, ...] = (), weight_sender: WeightSender | None = None,
                 weight_period_steps: int = 0, weight_offset: int = 0,
                 knowledge_window: tuple[float, float] | None = None, heartbeat_period_steps: int = 0,
                 send: Callable[[can.Message], None] | None = None):
        self.index = index
        self.ctrl = ctrl
        self.cat = catalog
        self.dt = dt
        self.neighbours = tuple(neighbours)
        self.send = send
        self.sync_id = catalog.frame_id("sync")
        self.sensor_id = catalog.frame_id("sensor", index)
        self.weight_ids = {catalog.frame_id("weight", j): j for j in self.neighbours}
        self.sender = weight_sender
        self.period = int(weight_period_steps)
        self.offset = int(weight_offset)
        self.hb_period = int(heartbeat_period_steps)
        self.receiver = None
        if self.neighbours and ctrl.learn:
            self.receiver = WeightReceiver(self.neighbours, ctrl.W.shape, catalog=catalog,
                                           on_array=self._on_array)
        self.acc = None
        if knowledge_window is not None and ctrl.learn:
            self.acc = KnowledgeAccumulator(knowledge_window[0], knowledge_window[1], ctrl.W.shape)
        self.sync_step = -1
        self.meas_step = -1
        self.done_step = -1
        self.pose = (0.0, 0.0, 0.0)
        self.vel = (0.0, 0.0)
        self.u = (0.0, 0.0)
        self.counts = {"commands_sent": 0, "weight_exchanges": 0, "weight_frames_sent": 0,
                       "weight_arrays_accepted": 0, "barrier_violations": 0, "saturated_commands": 0,
                       "ignored_frames": 0}
        self.z_max = np.zeros(4)
        self.violating = False

    # -- receive --------------------------------------------------------------------
    def interested(self) -> set[int]:
        return {self.sync_id, self.sensor_id, *self.weight_ids}

    def on_message(self, msg: can.Message) -> None:
        """Handle one received frame (never raises for bad frames: they are counted)."""
        fid = msg.arbitration_id
        if fid == self.sync_id:
            fr = self.cat.decode(msg)
            if fr is not None:
                self.sync_step = int(fr.fields["step"])
        elif fid == self.sensor_id:
            fr = self.cat.decode(msg)
            if fr is not None:
                f = fr.fields
                self.pose = (f["x"], f["y"], f["theta"])
                self.vel = (f["v"], f["omega"])
                self.meas_step = int(f["step"])
        elif fid in self.weight_ids:
            if self.receiver is not None:
                self.receiver.feed(msg)
            return
        else:
            if self.cat.kind_of(fid) is None:
                self.cat.rejects.add("unknown_id")
            else:
                self.counts["ignored_frames"] += 1
            return
        if self.sync_step == self.meas_step and self.meas_step > self.done_step:
            self.compute(self.meas_step)

    def _on_array(self, sender: int, seq: int, W: np.ndarray) -> None:
        self.ctrl.set_neighbour(sender, W)
        self.counts["weight_arrays_accepted"] += 1

    # -- act ------------------------------------------------------------------------------
    def compute(self, k: int) -> None:
        t = k * self.dt
        try:
            uR, uL = self.ctrl.step(t, self.pose, self.vel)
            self.violating = False
        except BarrierViolation:
            # the BLF laws are undefined beyond a barrier: safe stop until the error is back inside
            uR, uL = 0.0, 0.0
            self.counts["barrier_violations"] += 1
            self.violating = True
        if not (math.isfinite(uR) and math.isfinite(uL)):
            uR, uL = 0.0, 0.0
        if abs(uR) > U_LIMIT or abs(uL) > U_LIMIT:
            self.counts["saturated_commands"] += 1
            uR = min(max(uR, -U_LIMIT), U_LIMIT)
            uL = min(max(uL, -U_LIMIT), U_LIMIT)
        self.u = (uR, uL)
        np.maximum(self.z_max, self.ctrl.tel[4:8], out=self.z_max)
        self.done_step = k
        self.send(self.cat.encode_command(self.index, k, uR, uL))
        self.counts["commands_sent"] += 1
        if self.acc is not None:
            self.acc.update(t, self.ctrl.W)
        if self.sender is not None and self.period > 0 and k % self.period == self.offset:
            frames = self.sender.encode(self.ctrl.W)
            for m in frames:
                self.send(m)
            self.counts["weight_exchanges"] += 1
            self.counts["weight_frames_sent"] += len(frames)
        if self.hb_period > 0 and k % self.hb_period == self.offset % self.hb_period:
            rej = sum(self.cat.rejects.as_dict().values())
            self.send(self.cat.encode_heartbeat(self.index, k, "fault" if self.violating else "running",
                                                rejects=min(rej, 0xFFFF)))

    def rejects(self) -> dict[str, int]:
        out = dict(self.cat.rejects.as_dict())
        if self.receiver is not None:
            for key, n in self.receiver.rejects.as_dict().items():
                out[f"weight_{key}"] = n
        return {k: v for k, v in out.items() if v}


class NodePort:
    """One python-can bus shared by the nodes of this process; dispatches frames by ID.

    A frame one local node sends is handed to the other local nodes directly (local
    loopback, as SocketCAN echoes a frame to the other sockets of the host) and goes out
    on the bus once; the bus itself does not echo it back.
    """

    def __init__(self, bus: can.BusABC, nodes: list[ControllerNode]):
        self.bus = bus
        self.nodes = nodes
        self.routes: dict[int, list[ControllerNode]] = {}
        for n in nodes:
            for fid in n.interested():
                self.routes.setdefault(fid, []).append(n)
        self.catalog = nodes[0].cat if nodes else Catalog()

    def dispatch(self, msg: can.Message, origin: ControllerNode | None = None) -> None:
        targets = self.routes.get(msg.arbitration_id)
        if targets is None:
            if self.catalog.kind_of(msg.arbitration_id) is None:
                self.catalog.rejects.add("unknown_id")
            return
        for node in targets:
            if node is not origin:
                node.on_message(msg)

    def recv_one(self) -> bool:
        """Handle one frame if one is waiting (non-blocking)."""
        msg = self.bus.recv(0)
        if msg is None:
            return False
        self.dispatch(msg)
        return True

    def drain(self, timeout: float = 0.0) -> int:
        """Handle every frame waiting on the bus (the first wait up to `timeout`); returns how many."""
        recv = self.bus.recv
        n = 0
        msg = recv(timeout)
        while msg is not None:
            n += 1
            self.dispatch(msg)
            msg = recv(0)
        return n

    def transmit(self, msg: can.Message, origin: ControllerNode | None = None) -> None:
        """Send on the bus and loop back to the other local nodes."""
        self.bus.send(msg)
        self.dispatch(msg, origin)
