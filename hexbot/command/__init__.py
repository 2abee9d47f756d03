"""What the robot is asked to do: walk with a body velocity, hold a body pose.

A `Command` is a twist in the body frame (forward and sideways speed, turn rate) and a pose
offset of the body over its feet (height, roll, pitch), in SI units. A steerable gait takes one at
every tick (hexbot.gaits: `Gait.step(dt, command)`); the gait's `CommandLimits` say what it can
follow, and `clip` brings any command within them and says what it changed.

Where commands come from is a `CommandSource`: a constant (`--cmd`), a timed script, the keyboard
(`hexbot drive`), or newline-delimited JSON from another program (hexbot.command.sources and its
neighbours). The runtime asks its source once a tick and never waits on it.

Conventions: x forward, y left, z up (the robot file's body frame); wz positive turns left
(counter-clockwise seen from above); roll positive lowers the right side, pitch positive lowers
the nose (right-handed rotations about x and y).
"""

from __future__ import annotations

import json
import math
import numbers
from dataclasses import dataclass, fields, replace
from typing import Protocol, Sequence

from hexbot.errors import HexbotError


class CommandError(HexbotError):
    """A command that cannot be followed at all (not a number, not finite): refused, not clipped."""


@dataclass(frozen=True)
class Command:
    """A body velocity and a body pose offset. The default is standing still at the gait's pose."""

    vx: float = 0.0  # m/s, forward
    vy: float = 0.0  # m/s, to the left
    wz: float = 0.0  # rad/s, turning left
    height: float = 0.0  # m, the body raised above the gait's stance height (negative: lowered)
    roll: float = 0.0  # rad, about the body's x axis (positive: right side down)
    pitch: float = 0.0  # rad, about the body's y axis (positive: nose down)

    def __post_init__(self):
        # A gait makes a few of these a tick: a float, the common case, is only checked finite.
        for name in COMMAND_FIELDS:
            value = getattr(self, name)
            if type(value) is not float:
                # bool is a numbers.Real too, but {"vx": true} is a mistake, not a speed.
                if isinstance(value, bool) or not isinstance(value, numbers.Real):
                    raise CommandError(f"command {name} must be a finite number, got {value!r}")
                value = float(value)
                object.__setattr__(self, name, value)
            if not math.isfinite(value):
                raise CommandError(f"command {name} must be a finite number, got {value!r}")

    @property
    def walking(self) -> bool:
        """Whether it asks the body to move over the ground (a pose alone does not)."""
        return self.vx != 0.0 or self.vy != 0.0 or self.wz != 0.0

    def line(self) -> str:
        """The command in one short line, for a status line or a message."""
        text = f"vx {self.vx:+.3f} m/s, vy {self.vy:+.3f} m/s, wz {self.wz:+.2f} rad/s"
        if self.height or self.roll or self.pitch:
            text += (f", height {1e3 * self.height:+.0f} mm, roll {math.degrees(self.roll):+.1f} deg, "
                     f"pitch {math.degrees(self.pitch):+.1f} deg")
        return text

    @classmethod
    def parse(cls, text: str) -> Command:
        """`vx,vy,wz` or `vx,vy,wz,height,roll,pitch` (m/s, rad/s, m, rad), as `--cmd` takes it."""
        parts = [part.strip() for part in text.split(",")]
        if len(parts) not in (3, len(COMMAND_FIELDS)):
            raise CommandError(f"command {text!r}: give vx,vy,wz (m/s, m/s, rad/s), or those and height,roll,pitch "
                               "(m, rad)")
        try:
            values = [float(part) for part in parts]
        except ValueError:
            raise CommandError(f"command {text!r}: every part must be a number") from None
        return cls(**dict(zip(COMMAND_FIELDS, values)))


COMMAND_FIELDS = tuple(field.name for field in fields(Command))
"""The names of a command's values, in order: the keys a script or a stream of commands gives."""

STAND = Command()
"""Standing still at the gait's own pose: what a lost command source falls back to."""


@dataclass(frozen=True)
class CommandLimits:
    """What a gait can follow, derived by the gait from its legs' reach and the joint speed cap.

    A twist moves the foot at (x, y) over the ground at (vx - wz y, vy + wz x) relative to the
    body; how fast a leg can keep up depends on the direction (a middle leg stepping along its
    length folds its knee faster than one stepping across) and on the body's pose (a tilted
    body brings some feet closer). So the walking part is bounded per pose, per foot and per
    direction of that motion: `foot_speeds[h][t][i][k]` is how fast foot i may go when the body
    moves over it in direction k * 360 / K deg from straight ahead, with the body's height offset
    at h / (H - 1) of its limit on its side and its tilt at t / (T - 1) of its limit (0: nominal,
    1: at the limit), interpolated between. The pose part is bounded axis by axis.

    Those foot speeds are the stride limit: the longest stances the legs make at the gait's own
    cadence. A gait that also steps faster (`cadences`, per foot and direction: how many times its
    own cadence a stance of a share of its stride limit may be stepped at, at the nominal pose) walks beyond
    it: a twist that needs `stride_load` times the stride limit is stepped at that many times the
    cadence, with the stride kept at the limit, up to `top_cadence` (a foot whose stance is shorter
    than its limit may step faster, as less of its swing is the stride).
    `load` and everything derived from it (clip, max_speed, line) are of that whole envelope; with
    no cadences (the default, and every limits file written before them) it is the stride limit.
    """

    feet: tuple[tuple[float, float], ...]  # (x, y) of each neutral foot, m, body frame
    foot_speeds: tuple  # m/s, nested [height level][tilt level][foot][direction]
    height: tuple[float, float]  # m, the lowest and highest body offset
    tilt: float  # rad, the largest roll and the largest pitch
    cadences: tuple = ()  # [foot][share of its stride limit, 0 to 1][direction]: the fastest cadence, >= 1; (): 1

    @classmethod
    def uniform(cls, foot_speed: float, feet: Sequence[Sequence[float]], height: tuple[float, float],
                tilt: float) -> CommandLimits:
        """The same foot speed in every direction and at every pose."""
        return cls(neutral_xy(feet), (((tuple((float(foot_speed),) for _ in feet)),),), height, tilt)

    def nominal(self) -> CommandLimits:
        """These walking limits at the nominal pose only, with no pose range: what a gait that
        walks at its own pose alone can follow (the steerable CPG)."""
        return CommandLimits(self.feet, ((self.foot_speeds[0][0],),), (0.0, 0.0), 0.0, self.cadences)

    def one_cadence(self) -> CommandLimits:
        """These limits without stepping faster: the stride limit alone."""
        return replace(self, cadences=())

    def with_cadences(self, cadences: tuple) -> CommandLimits:
        """These limits, stepped up to `cadences` (another limits' table: the same feet and directions)."""
        if cadences and len(cadences) != len(self.feet):
            raise ValueError("the cadence table does not match the feet")
        return replace(self, cadences=cadences)

    def to_json(self) -> str:
        return json.dumps({"feet": self.feet, "foot_speeds": self.foot_speeds, "height": self.height,
                           "tilt": self.tilt, "cadences": self.cadences})

    @classmethod
    def from_json(cls, text: str) -> CommandLimits:
        """The limits to_json wrote; ValueError (or KeyError, TypeError) if the text is not such."""
        data = json.loads(text)

        def frozen(x):
            return tuple(frozen(item) for item in x) if isinstance(x, list) else float(x)

        limits = cls(frozen(data["feet"]), frozen(data["foot_speeds"]), frozen(data["height"]), float(data["tilt"]),
                     frozen(data.get("cadences", [])))
        if not (len(limits.feet) and all(len(speeds) == len(limits.feet)
                                         for table in limits.foot_speeds for speeds in table)):
            raise ValueError("the foot speed tables do not match the feet")
        if limits.cadences and len(limits.cadences) != len(limits.feet):
            raise ValueError("the cadence table does not match the feet")
        return limits

    def pose_levels(self, command: Command) -> tuple[float, float]:
        """How far the command's height offset and tilt are toward their limits: 0 nominal, 1 at it."""
        low, high = self.height
        height = command.height / high if command.height > 0 else (command.height / low if command.height < 0 else 0.0)
        tilt = max(abs(command.roll), abs(command.pitch)) / self.tilt if self.tilt > 0 else 0.0
        return min(1.0, height), min(1.0, tilt)

    def load(self, command: Command) -> float:
        """How much of the walking limit the command's twist takes at its pose: 1 at the limit
        (of the stride stepped at up to the top cadence)."""
        return self.stride_load(command) / self.top_cadence(command)

    def stride_load(self, command: Command) -> float:
        """How much of the stride limit the command's twist takes at its pose: 1 at the limit,
        beyond it the cadence the twist needs."""
        corners = _bilinear(self.pose_levels(command), len(self.foot_speeds), len(self.foot_speeds[0]))
        worst = 0.0
        for i, (speed, direction) in self._feet_moving(command):
            limit = sum(weight * _around(self.foot_speeds[h][t][i], direction) for (h, t), weight in corners)
            worst = max(worst, speed / limit) if limit > 0 else math.inf
        return worst

    def top_cadence(self, command: Command) -> float:
        """The fastest cadence the twist's direction may be stepped at (times the gait's own): the
        lowest of its moving feet's, each at the share of its stride limit it walks when the
        busiest foot is on its own (at the nominal pose); 1 with no cadences."""
        if not self.cadences:
            return 1.0
        moving = list(self._feet_moving(command))
        loads = [speed / _around(self.foot_speeds[0][0][i], direction) for i, (speed, direction) in moving]
        busiest = max(loads, default=0.0)
        top = math.inf
        for (i, (_, direction)), load in zip(moving, loads):
            shares = self.cadences[i]  # [stance share][direction], shares evenly from 0 to 1
            position = load / busiest * (len(shares) - 1)
            below = min(int(position), len(shares) - 2)
            weight = position - below
            # Between shares in the time a cycle takes at the top cadence, as the joint speeds grow
            # with the stride about linearly.
            top = min(top, 1.0 / ((1.0 - weight) / _around(shares[below], direction)
                                  + weight / _around(shares[below + 1], direction)))
        return top if moving else 1.0

    @property
    def max_cadence(self) -> float:
        """The fastest cadence of any twist, times the gait's own (1 with no cadences): its busiest
        foot's at the foot's whole stride limit, at the most."""
        return max((k for foot in self.cadences for k in foot[-1]), default=1.0)

    def cadence(self, command: Command) -> float:
        """The cadence the twist is stepped at, times the gait's own: 1 within the stride limit,
        beyond it as much faster as the twist needs (up to top_cadence)."""
        return min(max(1.0, self.stride_load(command)), self.top_cadence(command))

    def _feet_moving(self, command: Command):
        """(foot index, (speed, direction of its motion)) of each foot the twist moves."""
        for i, (x, y) in enumerate(self.feet):
            ux, uy = command.vx - command.wz * y, command.vy + command.wz * x
            speed = math.hypot(ux, uy)
            if speed > 0.0:
                yield i, (speed, math.atan2(uy, ux))

    @property
    def max_speed(self) -> float:
        """m/s, the fastest straight walk forward (or backward: the slower of the two), at the nominal pose."""
        return 1.0 / max(self.load(Command(vx=1.0)), self.load(Command(vx=-1.0)))

    @property
    def max_sideways(self) -> float:
        """m/s, the fastest walk to either side."""
        return 1.0 / max(self.load(Command(vy=1.0)), self.load(Command(vy=-1.0)))

    @property
    def max_turn(self) -> float:
        """rad/s, the fastest turn on the spot, either way."""
        return 1.0 / max(self.load(Command(wz=1.0)), self.load(Command(wz=-1.0)))

    @property
    def twist_scale(self) -> tuple[float, float, float]:
        """(max_speed, max_sideways, max_turn): the fastest twist on each axis alone, what a
        normalized twist (each axis in [-1, 1]) is scaled by."""
        return (self.max_speed, self.max_sideways, self.max_turn)

    def clip(self, command: Command) -> tuple[Command, list[str]]:
        """The command brought within the limits, and a sentence for each change (none: unchanged).

        A pose offset beyond its range is clamped on that axis alone; then a twist too fast for
        that pose is scaled down whole, so it keeps its direction and its arc's radius.
        """
        clipped, changes = self._clipping(command)
        return clipped, [f"{problem}: {change}" for problem, change in changes]

    def beyond(self, command: Command) -> list[str]:
        """What of the command lies beyond the limits, a sentence each (none: it is within them)."""
        return [problem for problem, _ in self._clipping(command)[1]]

    def _clipping(self, command: Command) -> tuple[Command, list[tuple[str, str]]]:
        changes: list[tuple[str, str]] = []
        low, high = self.height
        if not low <= command.height <= high:
            height = min(max(command.height, low), high)
            changes.append((f"height {1e3 * command.height:+.0f} mm is outside [{1e3 * low:+.0f}, {1e3 * high:+.0f}] mm",
                            f"held at {1e3 * height:+.0f} mm"))
            command = replace(command, height=height)
        for axis in ("roll", "pitch"):
            angle = getattr(command, axis)
            if abs(angle) > self.tilt:
                held = math.copysign(self.tilt, angle)
                changes.append((f"{axis} {math.degrees(angle):+.1f} deg is beyond +-{math.degrees(self.tilt):.1f} deg",
                                f"held at {math.degrees(held):+.1f} deg"))
                command = replace(command, **{axis: held})
        load = self.load(command)  # at the pose as held: a posed body walks slower
        if load > 1.0 + 1e-9:
            scaled = replace(command, vx=command.vx / load, vy=command.vy / load, wz=command.wz / load)
            posed = " at this pose" if any(self.pose_levels(command)) else ""
            changes.append((f"vx {command.vx:+.3f} m/s, vy {command.vy:+.3f} m/s, wz {command.wz:+.2f} rad/s is "
                            f"{load:.2f} times what the legs can follow{posed}",
                            f"scaled to vx {scaled.vx:+.3f} m/s, vy {scaled.vy:+.3f} m/s, wz {scaled.wz:+.2f} rad/s"))
            command = scaled
        return command, changes

    def line(self) -> str:
        """The limits in one line, for `hexbot drive` and the docs."""
        low, high = self.height
        walk = (f"forward up to {self.max_speed:.3f} m/s, sideways up to {self.max_sideways:.3f} m/s, turn up to "
                f"{self.max_turn:.2f} rad/s on the spot")
        if self.cadences:
            walk += f", stepping faster beyond a stride limit of {self.one_cadence().max_speed:.3f} m/s forward"
        if low == high == 0.0 and self.tilt == 0.0:
            return walk + ", at the nominal pose only"
        return (walk + f" (less with the body tilted), height {1e3 * low:+.0f} to {1e3 * high:+.0f} mm, roll and pitch "
                f"up to {math.degrees(self.tilt):.1f} deg")


def _bilinear(levels: tuple[float, float], rows: int, columns: int) -> list[tuple[tuple[int, int], float]]:
    """The table cells around a point of [0, 1]^2 on a rows x columns grid, with their weights."""
    cells = []
    for level, size in zip(levels, (rows, columns)):
        if size == 1:
            cells.append(((0, 1.0),))
            continue
        position = level * (size - 1)
        below = min(int(position), size - 2)
        share = position - below
        cells.append(((below, 1.0 - share), (below + 1, share)))
    return [((h, t), wh * wt) for h, wh in cells[0] for t, wt in cells[1] if wh * wt > 0.0]


def _around(values: Sequence[float], angle: float) -> float:
    """Linear interpolation in a table of values evenly spaced around the circle from angle 0."""
    k = len(values)
    if k == 1:
        return values[0]
    position = (angle % math.tau) / math.tau * k
    below = int(position) % k
    share = position - int(position)
    return (1.0 - share) * values[below] + share * values[(below + 1) % k]


class EndOfCommands(Exception):
    """What a source's `command(t)` raises when its driver is done (the x key) or gone (a terminal
    that closed): the walk ends at that tick and the robot sits down. The message is how the run
    ended, as its report says it."""


class CommandSource(Protocol):
    """Where a run's commands come from. The runtime asks once a tick, so it must return at once.

    A source that owns the run's terminal (the keyboard) may also have `hang_up()`: the run then
    tells it of a SIGHUP instead of stopping at once, and it ends the walk its own way."""

    def command(self, t: float) -> Command:
        """The command in force `t` s after the walk began (run clock); raises EndOfCommands to
        end the walk."""
        ...


class Constant:
    """One command for the whole walk (`hexbot run --cmd`, or the gait's default)."""

    def __init__(self, command: Command):
        self._command = command

    def command(self, t: float) -> Command:
        return self._command


def neutral_xy(feet: Sequence[Sequence[float]]) -> tuple[tuple[float, float], ...]:
    """The (x, y) of each foot of a (n, 3) array of feet, as CommandLimits keeps them."""
    return tuple((float(foot[0]), float(foot[1])) for foot in feet)
