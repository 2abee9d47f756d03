"""Checks of a serial port before anything talks through it: it exists, this user may open it,
no other program holds it, and (a USB-serial adapter) its latency timer is 1 ms.

They open the port only to see that it opens, and send nothing.
"""

from __future__ import annotations

import os

from hexbot.doctor.verdict import Verdict, fail, ok, warn
from hexbot.errors import BusError

DIALOUT_FIX = "sudo usermod -aG dialout $USER, then log out and in again (or: sudo tools/install_udev_rule.sh)"
LATENCY_FIX = "sudo tools/install_udev_rule.sh (sets every FTDI adapter's latency timer to 1 ms; docs/hardware.md)"


def check_exists(check: str, port: str) -> Verdict:
    """The device node is there: an adapter unplugged or a wrong name shows here first."""
    if not os.path.exists(port):
        return fail(check, f"{port} does not exist",
                    "plug the adapter in and find its name with: ls -l /dev/serial/by-id/")
    real = os.path.realpath(port)
    return ok(check, f"{port} exists" + (f" (-> {real})" if real != port else ""))


def check_access(check: str, port: str) -> Verdict:
    """This user may read and write it: serial ports belong to the dialout group on Debian and
    Ubuntu, and a new user is not in it."""
    if os.access(port, os.R_OK | os.W_OK):
        return ok(check, f"{port} is readable and writable by this user")
    return fail(check, f"{port}: permission denied (the port belongs to the dialout group)", DIALOUT_FIX)


def check_free(check: str, port: str, baudrate: int) -> Verdict:
    """No other program holds it: hexbot's drivers open ports exclusively (two programs on one bus
    would read each other's replies), so a port held elsewhere fails every command."""
    from hexbot.drivers.serial_port import open_exclusive

    try:
        open_exclusive(port, baudrate).close()
    except BusError as e:
        if "in use" in str(e):
            return fail(check, f"{port} is held by another program", f"close it (find it with: fuser -v {port})")
        if "permission" in str(e):
            return fail(check, str(e), DIALOUT_FIX)
        return fail(check, str(e), f"check that {port} is a serial port (ls -l /dev/serial/by-id/)")
    return ok(check, f"{port} opens exclusively at {baudrate} baud")


def check_latency_timer(check: str, latency_ms: int | None, port: str) -> Verdict:
    """An FTDI adapter holds every reply until its latency timer runs out (16 ms as shipped): a
    servo read then costs up to 16 ms instead of ~0.2 ms, and a 20 ms tick has room for one."""
    if latency_ms is None:
        return ok(check, f"{port} has no latency timer (not an FTDI USB-serial adapter: a CDC-ACM "
                  "adapter such as the USB2AX, or a pseudo-terminal)")
    if latency_ms <= 1:
        return ok(check, f"{latency_ms} ms")
    return warn(check, f"{latency_ms} ms: every servo reply waits up to {latency_ms} ms in the adapter, so a "
                f"50 Hz tick has room for about {max(1, 20 // latency_ms)} feedback reads instead of all", LATENCY_FIX)
