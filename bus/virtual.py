"""python-can's in-process ``virtual`` bus with a cheaper per-receiver copy.

`FastVirtualBus` is a `can.interfaces.virtual.VirtualBus`: same channel registry, same
queues, fully interoperable with plain ``can.Bus(interface="virtual")`` instances on the
same channel. Only two things differ, both for speed in the co-simulation's hot loop:

* ``send`` copies the message for each receiver field by field (a new `can.Message` with
  its own ``bytearray``) instead of ``copy.deepcopy`` (about 4x cheaper; same result:
  every receiver gets an independent message with channel, is_rx and timestamp set);
* ``recv(0)`` polls the queue with ``get_nowait`` instead of a zero-timeout wait.

(A ``queue.SimpleQueue`` receive queue would be faster still, but on CPython 3.11 its timed
``get`` can wait forever when the remaining time turns negative inside the C code: a timed
``recv`` could hang. The receive queue stays python-can's ``queue.Queue``.)

Timestamps are preserved (``preserve_timestamps=True``): the co-simulation stamps frames
with simulated time.
"""
from __future__ import annotations

import queue
import time
from typing import Any, Optional

import can
from can.interfaces.virtual import VirtualBus

Message = can.Message


class FastVirtualBus(VirtualBus):
    def __init__(self, channel: Any = "channel-0", receive_own_messages: bool = False,
                 preserve_timestamps: bool = True, **kwargs: Any) -> None:
        super().__init__(channel=channel, receive_own_messages=receive_own_messages,
                         preserve_timestamps=preserve_timestamps, **kwargs)

    def _recv_internal(self, timeout: Optional[float]):
        self._check_if_open()
        try:
            if timeout is not None and timeout <= 0:
                return self.queue.get_nowait(), False
            return self.queue.get(block=True, timeout=timeout), False
        except queue.Empty:
            return None, False

    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        own = self.queue
        all_sent = True
        for bus_queue in self.channel:
            if bus_queue is own and not self.receive_own_messages:
                continue
            copy = Message(timestamp=timestamp, arbitration_id=msg.arbitration_id,
                           is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                           is_error_frame=msg.is_error_frame, channel=self.channel_id, dlc=msg.dlc,
                           data=bytearray(msg.data), is_fd=msg.is_fd, is_rx=bus_queue is not own,
                           bitrate_switch=msg.bitrate_switch, error_state_indicator=msg.error_state_indicator,
                           check=False)
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")
