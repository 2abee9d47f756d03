"""Serial ports as hexbot's drivers open them, and the one-line errors when they fail.

Both serial drivers, the servo bus (hexbot.drivers.dynamixel) and the IMU (hexbot.drivers.xsens),
open their port the same way and must fail the same way, so the person at the robot reads one
set of messages whichever device is at fault:

- `open_exclusive` opens a port non-blocking and exclusively: two programs on one servo bus
  would read each other's replies and fight over the servos, two on one IMU would each lose
  half its frames; the lock makes the second program fail at open instead. A port that will
  not open is a one-line BusError saying why and what to do (no such port, permission denied
  with the dialout hint, in use by another program).
- `lost_port` is the one-line BusError for a port that goes away mid-run (an unplugged USB
  adapter, a closed pseudo-terminal); `LOST_PORT_ERRORS` is what the serial calls raise then.
  Each driver catches them itself, because each has its own bookkeeping to do when it happens.
"""

from __future__ import annotations

import errno

import serial

from hexbot.errors import BusError

try:
    from termios import error as TermiosError
except ImportError:  # not POSIX: pyserial does not use termios there
    TermiosError = OSError

LOST_PORT_ERRORS = (OSError, TermiosError)
"""What a serial call raises when the port goes away mid-run. OSError covers pyserial's
SerialException and the drivers' own os.read and select; termios.error is no OSError, and it
comes first when pyserial flushes the port (termios.tcflush) after the adapter was unplugged,
as (EIO, 'Input/output error')."""


def open_exclusive(port: str, baudrate: int) -> serial.Serial:
    """`port` opened at `baudrate`, non-blocking (timeout 0) and exclusively locked.

    Raises a one-line BusError naming the port when it will not open.
    """
    try:
        return serial.Serial(port=port, baudrate=baudrate, timeout=0, exclusive=True)
    except OSError as e:  # pyserial's SerialException is an OSError and carries the errno
        raise _open_error(port, e) from None


def lost_port(port: str, cause: BaseException | str) -> BusError:
    """The one-line BusError for a port lost mid-run; `cause` the exception the serial call
    raised, or a few words (e.g. "hang-up") when nothing was raised."""
    reason = cause
    if isinstance(cause, TermiosError) and not isinstance(cause, OSError) and cause.args:
        reason = cause.args[-1]  # termios.error is (errno, text): the text, as an OSError would read
    return BusError(f"{port}: lost the serial port ({reason}); check the USB cable")


def _open_error(port: str, error: OSError) -> BusError:
    """A one-line BusError saying why `port` would not open and what to do."""
    code = getattr(error, "errno", None)
    if code == errno.ENOENT:
        return BusError(f"{port}: no such serial port; check the cable and the name (ls /dev/serial/by-id)")
    if code == errno.EACCES:
        return BusError(
            f"{port}: permission denied; add yourself to the dialout group "
            "(sudo usermod -aG dialout $USER) and log in again"
        )
    # pyserial reports a port locked by another program as "Could not exclusively lock port ...",
    # with flock's EWOULDBLOCK (EAGAIN) when it has the errno; the text tells it when it has not.
    if code in (errno.EAGAIN, errno.EBUSY) or "lock" in str(error).lower():
        return BusError(f"{port}: the port is in use by another program; close it and retry")
    return BusError(f"{port}: cannot open the serial port: {error}")
