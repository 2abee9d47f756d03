"""What every command module of the CLI shares: the parser class, exit codes, option helpers.

Options that several commands take (`--port`, `--robot`, `--baudrate`) are declared here once,
so they read and default the same everywhere. The servo bus's baud rate is the robot file's
unless `--baudrate` says otherwise: the file is where a robot's bus speed is written down.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EXIT_OK, EXIT_FAULT, EXIT_USAGE, EXIT_ABORTED = 0, 1, 2, 130
"""0 done (a stop asked for with Ctrl-C or SIGTERM included); 1 a run ended by a fault or a bus
error (the robot was still brought to rest), or a check that found a mismatch; 2 bad input (one
line, never a traceback); 130 stopped at once by a second Ctrl-C."""


class Parser(argparse.ArgumentParser):
    """argparse, with usage errors on one line like every other hexbot error."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def add_port(parser: argparse.ArgumentParser, device: str = "the servo bus", example: str = "/dev/ttyUSB0",
             required: bool = True) -> None:
    parser.add_argument("--port", required=required, help=f"serial port of {device}, e.g. {example}")


def add_robot(parser: argparse.ArgumentParser, purpose: str = "") -> None:
    parser.add_argument("--robot", type=Path, help=f"robot description file{purpose} "
                        "(default: the shipped calibration/phantomx.toml)")


def add_baudrate(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--baudrate", type=int, help="servo bus speed in bit/s (default: the robot file's)")


def add_servo_bus(parser: argparse.ArgumentParser, port_required: bool = True, robot_purpose: str = "") -> None:
    """--port, --robot and --baudrate: what a command needs to reach the robot's servos."""
    add_port(parser, required=port_required)
    add_robot(parser, robot_purpose)
    add_baudrate(parser)


def open_servo_bus(args: argparse.Namespace, robot):
    """The AX-12A bus on --port at --baudrate or the robot file's, open; warns of a slow adapter."""
    from hexbot.drivers.dynamixel import Ax12Bus

    from hexbot.assembly import slow_adapter_warning

    bus = Ax12Bus(args.port, args.baudrate or robot.baudrate, names=robot.servo_names)
    bus.open()
    slow = slow_adapter_warning(bus)
    if slow:
        warn(slow)
    return bus


def positive_float(text: str) -> float:
    value = _number(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def non_negative_float(text: str) -> float:
    value = _number(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {text}")
    return value


def adapter_latency_ms(text: str) -> float:
    """An FTDI latency timer in ms: 0 (no adapter) or 1 to 255, the values the chip takes."""
    value = _number(text)
    if value != 0 and not 1 <= value <= 255:
        raise argparse.ArgumentTypeError(f"an FTDI latency timer is 1 to 255 ms (or 0: no adapter), got {text}")
    return value


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def check_parent(option: str, path: Path | None) -> None:
    """A one-line HexbotError now, before anything moves, for an output file whose folder is missing."""
    from hexbot.errors import HexbotError

    if path is not None and not path.parent.is_dir():
        raise HexbotError(f"{option} {path}: no such directory {path.parent}")


def warn(message: str) -> None:
    print(f"hexbot: warning: {message}", file=sys.stderr)
