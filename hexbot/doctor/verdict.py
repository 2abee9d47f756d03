"""What one check of `hexbot doctor` says: a `Verdict` (ok, warn, fail or skipped), what it found,
and the one command that fixes it."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class Status(Enum):
    """How a check came out. Only FAIL makes `hexbot doctor` exit 1: a WARN still lets the robot
    walk (slower, or less protected), a SKIP is a check whose device was not given or whose
    prerequisite failed."""

    OK = "ok"
    WARN = "warn"
    FAIL = "fail"
    SKIP = "skip"


@dataclass(frozen=True)
class Verdict:
    """One check's outcome: `found` says what was seen, `fix` the command (or action) that
    makes the check pass; None when there is nothing to fix."""

    check: str
    status: Status
    found: str
    fix: str | None = None

    @property
    def failed(self) -> bool:
        return self.status is Status.FAIL

    def lines(self) -> list[str]:
        """The verdict as a user reads it: `fail  servo ids: ...`, then the fix indented below."""
        head = f"{self.status.value:<4}  {self.check}: {self.found}"
        return [head] + ([f"      fix: {self.fix}"] if self.fix else [])

    def to_dict(self) -> dict:
        return {"check": self.check, "status": self.status.value, "found": self.found, "fix": self.fix}


def ok(check: str, found: str) -> Verdict:
    return Verdict(check, Status.OK, found)


def warn(check: str, found: str, fix: str | None) -> Verdict:
    return Verdict(check, Status.WARN, found, fix)


def fail(check: str, found: str, fix: str | None) -> Verdict:
    return Verdict(check, Status.FAIL, found, fix)


def skip(check: str, why: str) -> Verdict:
    return Verdict(check, Status.SKIP, why)
