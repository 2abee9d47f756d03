"""Waiting in tests: every wait has a deadline, and running out of it says what did not come.

A feature that breaks must fail the suite, not hang it. The deadlines are generous on purpose
(the suite runs on loaded 2-core machines): they only turn a hang into a failure, and a wait that
succeeds returns as soon as its condition holds, so a long deadline costs a passing test nothing.
Never assert on how long a wait took.
"""

from __future__ import annotations

import os
import select
import time
from typing import Callable, IO, TypeVar

WAIT = 20.0
"""s: the deadline of a wait for something that should come within a second or two."""

T = TypeVar("T")


def wait_until(condition: Callable[[], T], what: str | Callable[[], str], timeout: float = WAIT,
               poll: float = 0.01) -> T:
    """Call `condition` until it returns something true, and return that; fail after `timeout` s.

    `what` names what was waited for, as the failure message ends ("waited 20 s for <what>"); a
    callable is asked only on failure, so it can tell how far things got (e.g. how many samples
    did come). An exception from `condition` goes straight through: a test may wait for one.
    """
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"waited {timeout:g} s for {what() if callable(what) else what}")
        time.sleep(poll)


def read_line(stream: IO, what: str, timeout: float = WAIT) -> str:
    """The next line from a child's pipe (text or bytes), without its newline; fail after `timeout` s.

    Reads the pipe's file descriptor byte by byte, so nothing beyond the line is taken from it and
    a later `communicate()` still gets the rest. Fails too if the pipe closes before a whole line.
    Only for a pipe nothing has read through its buffer yet.
    """
    fd = stream.fileno()
    deadline = time.monotonic() + timeout
    line = bytearray()
    while not line.endswith(b"\n"):
        remaining = deadline - time.monotonic()
        if remaining <= 0 or not select.select([fd], [], [], remaining)[0]:
            raise AssertionError(f"waited {timeout:g} s for {what} (got {bytes(line)!r})")
        byte = os.read(fd, 1)
        if not byte:
            raise AssertionError(f"the pipe closed before {what} (got {bytes(line)!r})")
        line += byte
    return line[:-1].decode()
