"""The serial-port helper both serial drivers share (hexbot.drivers.serial_port).

The servo bus and the IMU must fail the same way on a port that will not open or goes away, so
each open failure is checked through both drivers, with the exact one-line message.
"""

from __future__ import annotations

import errno
import os
import termios

import pytest
import serial

from hexbot.drivers.dynamixel import Ax12Bus
from hexbot.drivers.serial_port import lost_port, open_exclusive
from hexbot.drivers.xsens import XsensMTi
from hexbot.errors import BusError

DRIVERS = {"servo bus": lambda port: Ax12Bus(port, echo=False), "IMU": XsensMTi}
PORT = "/dev/ttyUSB7"
DIALOUT = "permission denied; add yourself to the dialout group (sudo usermod -aG dialout $USER) and log in again"
IN_USE = "the port is in use by another program; close it and retry"


def open_error(driver: str, port: str) -> str:
    with pytest.raises(BusError) as error:
        DRIVERS[driver](port).open()
    message = str(error.value)
    assert "\n" not in message
    return message


@pytest.fixture
def pty_path():
    master, slave = os.openpty()
    yield os.ttyname(slave)
    os.close(master)
    os.close(slave)


@pytest.mark.parametrize("driver", DRIVERS)
def test_a_missing_port_reads_the_same_through_both_drivers(driver, tmp_path):
    missing = str(tmp_path / "ttyUSB9")
    assert open_error(driver, missing) == (
        f"{missing}: no such serial port; check the cable and the name (ls /dev/serial/by-id)")


@pytest.mark.parametrize("driver", DRIVERS)
def test_a_port_another_program_holds_reads_the_same_through_both_drivers(driver, pty_path):
    held = open_exclusive(pty_path, 115_200)
    try:
        assert open_error(driver, pty_path) == f"{pty_path}: {IN_USE}"
    finally:
        held.close()
    with DRIVERS[driver](pty_path):  # free again: it opens
        pass


# What pyserial raises, as the OS would make it fail (tests may run as root, for whom a port's
# permissions do not apply), and what both drivers must say.
REFUSALS = [
    (serial.SerialException(errno.EACCES, f"could not open port {PORT}: [Errno 13] Permission denied"), DIALOUT),
    (serial.SerialException(errno.EAGAIN, f"Could not exclusively lock port {PORT}: [Errno 11] busy"), IN_USE),
    (serial.SerialException(errno.EBUSY, f"could not open port {PORT}: [Errno 16] Device or resource busy"), IN_USE),
    (serial.SerialException(f"Could not exclusively lock port {PORT}"), IN_USE),  # no errno: told by the text
    (serial.SerialException(errno.EIO, "Input/output error"),
     "cannot open the serial port: [Errno 5] Input/output error"),
]


@pytest.mark.parametrize("driver", DRIVERS)
@pytest.mark.parametrize("refusal, expected", REFUSALS, ids=["EACCES", "EAGAIN", "EBUSY", "lock", "other"])
def test_each_refusal_reads_the_same_through_both_drivers(driver, refusal, expected, monkeypatch):
    def refuse(*args, **settings):
        raise refusal

    monkeypatch.setattr(serial, "Serial", refuse)
    assert open_error(driver, PORT) == f"{PORT}: {expected}"


def test_a_lost_port_is_one_line_whatever_the_serial_call_raised():
    def said(cause):
        return str(lost_port(PORT, cause))

    eio = f"{PORT}: lost the serial port (%s); check the USB cable"
    assert said(OSError(errno.EIO, "Input/output error")) == eio % "[Errno 5] Input/output error"
    # pyserial's flush raises termios.error (errno, text), which is no OSError: the text is told.
    assert said(termios.error(errno.EIO, "Input/output error")) == eio % "Input/output error"
    assert said("hang-up") == eio % "hang-up"
