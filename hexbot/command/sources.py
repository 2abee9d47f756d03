"""Command sources known before the walk begins: a timed script of steps (`hexbot run --script`).

A script is a TOML file of steps, each a command held for a number of seconds, in order:

    # forward 3 s, then turn left on the spot for 2 s
    [[step]]
    vx = 0.1
    seconds = 3

    [[step]]
    wz = 0.3
    seconds = 2

A step's fields are those of a Command (vx, vy, wz in m/s and rad/s; height, roll, pitch in m and
rad), each 0 when left out, and `seconds`, which it must give. After the last step the robot stands
(`STAND`) until the walk ends. A step beyond the gait's limits is clipped (`CommandLimits.clip`) and
said once, when the script meets the gait, before torque comes on: an experiment asks for a speed
and should hear at once that it will walk another.
"""

from __future__ import annotations

import bisect
import math
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

from hexbot.command import COMMAND_FIELDS, STAND, Command, CommandError, CommandLimits



@dataclass(frozen=True)
class ScriptStep:
    """One command held for `seconds` s."""

    command: Command
    seconds: float


class ScriptError(CommandError):
    """A script file that cannot be read as steps: one line naming the file and the step."""


@dataclass(frozen=True)
class Script:
    """Steps walked one after the other from the walk's start, then standing; a CommandSource."""

    steps: tuple[ScriptStep, ...]
    source: str = "the script"  # the file it came from, for what it says

    def __post_init__(self):
        ends, total = [], 0.0
        for step in self.steps:
            total += step.seconds
            ends.append(total)
        object.__setattr__(self, "_ends", ends)

    @property
    def duration(self) -> float:
        """s, the steps' total: the walk's length unless the run is given another."""
        return self._ends[-1] if self._ends else 0.0

    def command(self, t: float) -> Command:
        """The step in force `t` s into the walk (a step owns [its start, its end)); STAND after the last."""
        index = bisect.bisect_right(self._ends, t)
        return self.steps[index].command if index < len(self.steps) else STAND

    def within(self, limits: CommandLimits) -> tuple[Script, list[str]]:
        """The script with every step brought within `limits`, and a sentence for each step changed."""
        steps, said = [], []
        for number, step in enumerate(self.steps, start=1):
            command, changes = limits.clip(step.command)
            steps.append(replace(step, command=command))
            said += [f"{self.source} step {number}: {change}" for change in changes]
        return replace(self, steps=tuple(steps)), said

    @classmethod
    def load(cls, path: Path) -> Script:
        """Read a script file; a file that is not one is a one-line ScriptError naming it and the step."""
        path = Path(path)
        try:
            document = tomllib.loads(path.read_text(encoding="utf-8"))
        except OSError as e:
            raise ScriptError(f"script {path}: cannot read it: {e.strerror or e}") from None
        except UnicodeDecodeError:
            raise ScriptError(f"script {path}: not UTF-8 text") from None
        except tomllib.TOMLDecodeError as e:  # its message names the line and column
            raise ScriptError(f"script {path}: not TOML: {e}") from None
        extra = [key for key in document if key != "step"]
        if extra:
            raise ScriptError(f"script {path}: unknown table or key {extra[0]!r}; a script is [[step]] tables")
        raw = document.get("step")
        if not isinstance(raw, list) or not raw:
            raise ScriptError(f"script {path}: no steps; write each as a [[step]] table with seconds = ...")
        return cls(tuple(_step(path, number, table) for number, table in enumerate(raw, start=1)), str(path))


def _step(path: Path, number: int, table: object) -> ScriptStep:
    where = f"script {path} step {number}"
    if not isinstance(table, dict):
        raise ScriptError(f"{where}: not a table; write it as [[step]]")
    unknown = [key for key in table if key not in (*COMMAND_FIELDS, "seconds")]
    if unknown:
        raise ScriptError(f"{where}: unknown key {unknown[0]!r}; a step takes seconds and "
                          f"{', '.join(COMMAND_FIELDS)}")
    if "seconds" not in table:
        raise ScriptError(f"{where}: give its length, seconds = ...")
    seconds = table["seconds"]
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not 0 < seconds < math.inf:
        raise ScriptError(f"{where}: seconds must be a positive number, got {seconds!r}")
    values = {key: value for key, value in table.items() if key != "seconds"}
    try:
        command = Command(**values)
    except CommandError as e:
        raise ScriptError(f"{where}: {e}") from None
    return ScriptStep(command, float(seconds))
