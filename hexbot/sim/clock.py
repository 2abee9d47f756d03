"""The simulated clock of `--fast` runs: the world advances only while the run's loop sleeps.

The run and the simulator are two processes joined by a socket pair. The run's `SteppedClock`
is its runtime's clock (hexbot.runtime.Clock): `now()` is the world's time, and
`sleep_until(deadline)` asks the simulator to advance its world to the deadline and waits until
it has. Between two sleeps the world stands still, however long the run's tick takes on this
machine (its bus transactions, the gait, the log): the drivers still talk to the emulators over
their ptys, byte for byte, but the simulated robot sees every command land at the instant its
tick was due. A run is then as fast as the machine allows and, for a seed, the same every time.

What it does not measure: deadlines, jitter and bus times on this clock are zero by
construction (the report says so); real-time runs measure those.

The wire format is one little-endian float64 each way: the deadline, then the time reached.
This module imports nothing heavy, so the run's side does not load the simulator.
"""

from __future__ import annotations

import socket
import struct
import time

from hexbot.errors import HexbotError

_TIME = struct.Struct("<d")


class SteppedClock:
    """The run's side: a Clock whose time is the simulated world's, advanced by sleeping."""

    def __init__(self, channel: socket.socket, timeout: float = 30.0):
        self.channel = channel
        self.channel.settimeout(timeout)  # a simulator that died mid-step must not hang the run
        self._now = 0.0
        self._first: tuple[float, float] | None = None  # (world, wall) time at the first sleep
        self._wall = 0.0  # wall time at the last wake-up

    def real_time_factor(self) -> float | None:
        """World seconds per wall second from the first sleep to the last wake-up (None before two)."""
        if self._first is None or self._wall <= self._first[1]:
            return None
        return (self._now - self._first[0]) / (self._wall - self._first[1])

    def now(self) -> float:
        return self._now

    def sleep_until(self, deadline: float) -> None:
        if deadline <= self._now:
            return
        if self._first is None:
            self._first = (self._now, time.perf_counter())
        try:
            self.channel.sendall(_TIME.pack(deadline))
            self._now = _TIME.unpack(_receive(self.channel, _TIME.size))[0]
            self._wall = time.perf_counter()
        except (OSError, EOFError) as e:
            raise HexbotError(f"the simulator stopped answering its clock ({e or 'closed'}); see its error above") from None


def serve_clock(channel: socket.socket, advance) -> None:
    """The simulator's side: advance(deadline) -> time reached, for every deadline the run sends,
    until the run closes its end."""
    while True:
        try:
            data = _receive(channel, _TIME.size)
        except (EOFError, OSError):
            return
        channel.sendall(_TIME.pack(advance(_TIME.unpack(data)[0])))


def _receive(channel: socket.socket, size: int) -> bytes:
    data = b""
    while len(data) < size:
        chunk = channel.recv(size - len(data))
        if not chunk:
            raise EOFError("closed")
        data += chunk
    return data
