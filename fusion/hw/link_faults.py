"""Faults on a simulated device's Modbus link, for the fault-injection tests and HIL: answers that
come late, get lost or arrive garbled, and a device that neither hears nor answers (unplugged).
They act in the server, so they are the same over TCP and over a serial line.
"""

from __future__ import annotations

import asyncio
import enum
import threading
from collections.abc import Callable

from pymodbus.simulator import SimAction


class LinkFault(enum.Enum):
    """What goes wrong with one request on the simulated gripper's link. RS-485 is half duplex:
    while the gripper is still sending an answer it hears nothing, so a late answer costs the
    requests that arrive meanwhile as well."""

    LATE = "late"  # acted on, answered ``late_s`` later; requests arriving meanwhile are lost unanswered
    LOST = "lost"  # acted on, the answer never arrives
    GARBLED = "garbled"  # acted on, the answer arrives with its last byte flipped (its CRC fails)
    SILENT = "silent"  # unplugged: neither acted on nor answered


class LinkFaults:
    """Faults armed for the next requests a simulated device receives, in order; thread-safe.
    :meth:`arm` from anywhere; the server applies them through :meth:`wrap` and :meth:`trace`
    (:class:`fusion.hw.robotiq_sim.RobotiqSimServer`'s ``faults=``)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._armed: list[list] = []  # [fault, how many more requests it hits], in order
        self._late_s = 0.0
        self._busy = 0  # late answers still being sent
        self._drop = 0  # answers to swallow, in sending order
        self._garble = 0
        self.seen: dict[LinkFault, int] = dict.fromkeys(LinkFault, 0)  # requests each fault has hit

    def arm(self, fault: LinkFault, *, requests: int = 1, late_s: float = 0.3) -> None:
        """``fault`` for the next ``requests`` requests; a late answer comes ``late_s`` s (wall time) late."""
        with self._lock:
            self._armed.append([fault, requests])
            self._late_s = late_s

    def _next(self) -> LinkFault | None:
        if not self._armed:
            return None
        run = self._armed[0]
        run[1] -= 1
        if run[1] <= 0:
            self._armed.pop(0)
        return run[0]

    def wrap(self, inner: SimAction) -> SimAction:
        """A device's register hook (pymodbus ``SimDevice.action``) behind these faults."""
        async def action(function_code: int, start_address: int, address: int, count: int,
                         registers: list[int], values: list[int] | list[bool] | None) -> None:
            with self._lock:
                fault = self._next()
                if fault is not None:
                    self.seen[fault] += 1
                deaf = self._busy > 0 or fault is LinkFault.SILENT
                if deaf or fault is LinkFault.LOST:
                    self._drop += 1
                elif fault is LinkFault.GARBLED:
                    self._garble += 1
                elif fault is LinkFault.LATE:
                    self._busy += 1
            if deaf:
                return
            await inner(function_code, start_address, address, count, registers, values)
            if fault is LinkFault.LATE:
                await asyncio.sleep(self._late_s)
                with self._lock:
                    self._busy -= 1

        return action

    def trace(self, inner: Callable[[bool, bytes], bytes]) -> Callable[[bool, bytes], bytes]:
        """The server's packet trace: ``inner`` first, then answers swallowed or garbled as armed."""
        def trace(sending: bool, packet: bytes) -> bytes:
            packet = inner(sending, packet)
            if not sending or not packet:
                return packet
            with self._lock:
                if self._drop:
                    self._drop -= 1
                    return b""
                if self._garble:
                    self._garble -= 1
                    return packet[:-1] + bytes([packet[-1] ^ 0xFF])
            return packet

        return trace
