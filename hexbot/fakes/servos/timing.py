"""The wire time of a 1 Mbps half-duplex bus, for the emulator's wire-time mode: when the bus is
free and an answer has fully arrived (`BusTimeline`), the bytes waiting for that moment
(`Outgoing`), and waiting for it to the microsecond (`wait_until`); and when a USB-serial
adapter's latency timer would hand those bytes to the host (`LatencyTimer`)."""

from __future__ import annotations

import math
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


def wait_until(deadline: float, spin: float = _SPIN_BEFORE) -> None:
    """Sleep, then spin on perf_counter for the last `spin` s, until `deadline` (a perf_counter time)."""
    remaining = deadline - time.perf_counter()
    if remaining > spin:
        time.sleep(remaining - spin)
    while time.perf_counter() < deadline:
        pass


@dataclass(frozen=True)
class Outgoing:
    """Bytes for the host, and the perf_counter time they would have fully arrived."""

    due: float
    data: bytes


FTDI_PAYLOAD = 62
"""User bytes in one FTDI USB packet to the host (64 bytes, 2 of them status): a full buffer is sent at once."""


class LatencyTimer:
    """When an FTDI USB-serial adapter hands received bytes to the host (FTDI AN232B-04).

    The chip holds what it receives until its 62-byte payload buffer is full or its latency timer
    times out. The timer measures the time since data was last sent to the host and restarts at
    every transfer; when it times out the chip sends its status bytes and whatever it holds, even
    nothing, so it restarts then too. The timer therefore ticks every `latency` seconds from the
    last transfer, and a short reply waits for the next tick: between 0 and `latency` after its
    last byte, `latency` at worst (docs/facts.md).
    """

    def __init__(self, latency: float, start: float):
        if not latency > 0:
            raise ValueError(f"latency must be positive, got {latency!r}")
        self.latency = latency
        self.last_transfer = start  # perf_counter time of the last packet to the host

    def deliver(self, data: bytes, last_byte_at: float) -> list[Outgoing]:
        """The USB packets that carry `data` to the host, whose last byte came off the wire at
        `last_byte_at` (one byte every 10 us before it); packets must be fed in time order."""
        byte = ax12.SECONDS_PER_BYTE_AT_1MBPS
        first_byte_at = last_byte_at - (len(data) - 1) * byte
        packets, start = [], 0
        while start < len(data):
            expiry = self._expiry_after(first_byte_at + start * byte)
            full = start + FTDI_PAYLOAD
            full_at = first_byte_at + (full - 1) * byte
            if full <= len(data) and full_at < expiry:
                end, sent_at = full, full_at  # the buffer fills before the timer runs out
            else:
                end = min(len(data), start + FTDI_PAYLOAD, int((expiry - first_byte_at) / byte) + 1)
                sent_at = expiry
            packets.append(Outgoing(sent_at, data[start:end]))
            self.last_transfer, start = sent_at, end
        return packets

    def _expiry_after(self, t: float) -> float:
        """The first time-out of the timer at or after `t` (empty time-outs keep its phase)."""
        ticks = max(1, math.ceil((t - self.last_transfer) / self.latency - 1e-9))
        return self.last_transfer + ticks * self.latency
