"""Faults of the emulated servos: the knobs the server reads on every packet (`Faults`), and the
--fault grammar (`parse_fault`, FAULT_FORMS) that schedules them from the command line
(`ScheduledFault`: a kind, a time, a servo)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

from hexbot.drivers import ax12
from hexbot.errors import HexbotError


@dataclass
class Faults:
    """Fault knobs, read on every packet: change them at any time, even while serving."""

    silent: set[int] = field(default_factory=set)  # servos that hear nothing, answer nothing
    corrupt: set[int] = field(default_factory=set)  # their status packets carry a wrong checksum
    errors: dict[int, set[str]] = field(default_factory=dict)  # ax12.ERROR_BITS names added to status
    drop_rate: float = 0.0  # probability that a status packet is lost
    echo: bool = False  # the adapter sends every byte it transmits back to the host
    short_status: set[int] = field(default_factory=set)  # they answer READ with no data (LEN=2)


class FaultKind(Enum):
    """The kinds of fault a --fault spec can switch on."""

    SILENT = "silent"
    CORRUPT = "corrupt"
    SHORT = "short"
    ERROR = "error"
    DROP = "drop"
    ECHO = "echo"


@dataclass(frozen=True)
class ScheduledFault:
    """A fault to switch on `at` seconds after the emulator starts; it then stays on."""

    kind: FaultKind
    at: float = 0.0
    servo_id: int | None = None  # for SILENT, CORRUPT, SHORT and ERROR
    errors: frozenset[str] = frozenset()  # for ERROR
    drop_rate: float = 0.0  # for DROP

    def apply(self, faults: Faults) -> None:
        """Switch this fault on in `faults`."""
        match self.kind:
            case FaultKind.SILENT:
                faults.silent.add(self.servo_id)
            case FaultKind.CORRUPT:
                faults.corrupt.add(self.servo_id)
            case FaultKind.SHORT:
                faults.short_status.add(self.servo_id)
            case FaultKind.ERROR:
                faults.errors.setdefault(self.servo_id, set()).update(self.errors)
            case FaultKind.DROP:
                faults.drop_rate = self.drop_rate
            case FaultKind.ECHO:
                faults.echo = True


FAULT_FORMS = "silent:ID[@T], corrupt:ID[@T], short:ID[@T], error:ID=NAME[+NAME...][@T], drop:P[@T], echo[@T]"
_ERROR_NAMES = tuple(name for _, name in ax12.ERROR_BITS)


def parse_fault(spec: str) -> ScheduledFault:
    """A --fault spec -> the fault, e.g. 'silent:7@10' = servo 7 goes silent 10 s after start.

    Raises HexbotError naming the valid forms when the spec is not one of them.
    """
    try:
        return _parse_fault(spec)
    except ValueError as e:
        raise HexbotError(
            f"bad fault {spec!r}: {e}; valid forms: {FAULT_FORMS} "
            f"(ID a servo id, T seconds after start, P a probability 0..1, NAME one of {', '.join(_ERROR_NAMES)})"
        ) from None


def _parse_fault(spec: str) -> ScheduledFault:
    body, has_time, when = spec.partition("@")
    at = _parse_seconds(when) if has_time else 0.0
    kind_name, has_arg, arg = body.partition(":")
    try:
        kind = FaultKind(kind_name)
    except ValueError:
        raise ValueError(f"unknown fault {kind_name!r}") from None
    if kind is FaultKind.ECHO:
        if has_arg:
            raise ValueError("echo takes no argument")
        return ScheduledFault(kind, at)
    if kind is FaultKind.DROP:
        return ScheduledFault(kind, at, drop_rate=_parse_probability(arg))
    if kind is FaultKind.ERROR:
        id_text, _, names = arg.partition("=")
        return ScheduledFault(kind, at, _parse_servo_id(id_text), errors=_parse_error_names(names))
    return ScheduledFault(kind, at, _parse_servo_id(arg))


def _parse_seconds(text: str) -> float:
    try:
        seconds = float(text)
    except ValueError:
        raise ValueError(f"time {text!r} is not a number of seconds") from None
    if not (math.isfinite(seconds) and seconds >= 0):
        raise ValueError(f"time {text!r} must be seconds >= 0")
    return seconds


def _parse_probability(text: str) -> float:
    try:
        p = float(text)
    except ValueError:
        raise ValueError(f"drop probability {text!r} is not a number") from None
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"drop probability {text!r} must be within 0..1")
    return p


def _parse_servo_id(text: str) -> int:
    if not text.isdigit() or int(text) > ax12.MAX_ID:
        raise ValueError(f"servo id {text!r} must be an integer 0..{ax12.MAX_ID}")
    return int(text)


def _parse_error_names(text: str) -> frozenset[str]:
    names = frozenset(text.split("+"))
    unknown = sorted(names - set(_ERROR_NAMES))
    if unknown:
        raise ValueError(f"unknown error bit {unknown[0]!r}")
    return names
