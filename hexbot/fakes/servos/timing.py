"""The wire time of a 1 Mbps half-duplex bus, for the emulator's wire-time mode: when the bus is
free and an answer has fully arrived (`BusTimeline`), the bytes waiting for that moment
(`Outgoing`), and waiting for it to the microsecond (`wait_until`)."""

from __future__ import annotations

import time
from dataclasses import dataclass

from hexbot.drivers import ax12


_SPIN_BEFORE = 0.3e-3  # time.sleep overshoots by up to ~0.1 ms; spin the rest for ~us accuracy


class BusTimeline:
    """When the half-duplex bus is free: each byte takes 10 us at 1 Mbps, one talker at a time."""

    def __init__(self):
        self.busy_until = 0.0

    def instruction(self, arrival: float, size: int) -> None:
        """An instruction goes on the wire once it has arrived and the bus is free."""
        self.busy_until = max(arrival, self.busy_until) + size * ax12.SECONDS_PER_BYTE_AT_1MBPS

    def reply(self, return_delay: float, size: int) -> float:
        """A status packet follows after the return delay; returns when it has fully arrived."""
        self.busy_until += return_delay + size * ax12.SECONDS_PER_BYTE_AT_1MBPS
        return self.busy_until


def wait_until(deadline: float) -> None:
    """Sleep, then spin on perf_counter, until `deadline` (a perf_counter time)."""
    remaining = deadline - time.perf_counter()
    if remaining > _SPIN_BEFORE:
        time.sleep(remaining - _SPIN_BEFORE)
    while time.perf_counter() < deadline:
        pass


@dataclass(frozen=True)
class Outgoing:
    """Bytes for the host, and the perf_counter time they would have fully arrived."""

    due: float
    data: bytes
