"""The inverse-kinematics gait: legs that step under a commanded body velocity and pose.

Each leg keeps its foot on the ground for `duty` of every cycle (its stance) and swings it for
the rest; a pattern names the duty and when in the cycle each leg's stance begins:

    tripod  duty 1/2: two tripods in antiphase, three feet always down (the reference gait the
            CPG learns from, the paper's)
    ripple  duty 2/3: on each side a wave from back to front, the sides half a cycle apart; four
            feet down
    wave    duty 5/6: one leg at a time, back to front on the left, then on the right; five down

Every tick moves each foot, in the body frame at the nominal pose:

    stance: with the ground under the twist the body follows: a ground point at p moves at
            -(v + w x p), so walking, turning on the spot and arcs are one rule;
    swing:  toward its foothold, where a stance centred on the leg's neutral point begins under
            that twist (half a stance's travel ahead of neutral). The foot covers the remaining
            distance in the remaining swing time, so a foothold that moves with the command is
            followed without a jump; it lifts on a triangle that peaks at `step_height` at
            mid-swing (at k times the own cadence, step_height / k: see Cadence).

The twist and the pose the feet follow approach the command at a limited rate (the twist within
a stance from rest to the stride limit, and on at that rate beyond it; the pose at POSE_RATE), so a command that jumps from full
forward to full reverse is a smooth change: the feet on the ground slow with the body, and each
swinging foot's foothold moves with the twist until it lands (one fixed at lift-off would leave
the next stance off-centre by half a stance's travel at the speed the body gained or lost while
the foot was in the air). The body pose offset (height, roll, pitch) moves the body over the feet, not the feet; the
pose limits hold for feet near their neutral points, so where a foot left far out by a fast walk
cannot be reached with the body posed, the pose gives way as far and as long as that foot needs.

Standing: under a command that does not walk, each leg that is off its neutral point steps there
at its turn, one that is on it stays down; once every foot is down on its neutral point the cycle
stops. A walking command from standing restarts the cycle where the first legs lift at once.

The default command (`IkParams.default_command`: forward with stances of one `step_length`)
walks the tripod gait exactly as hexbot always walked it, from the same first pose: the gait the
shipped CPG was trained on.

The robot's stride gain (its file's [walk] stride_gain) says how much longer a stance must be
than the body's travel over it: the servos lag their goals and turn back before reaching them,
and the planted feet creep. The gait commands each stance that much longer, so the body walks
what it is commanded; the limits are in the body's speeds.

Limits (`derive_limits`): the gait works out the longest stance its legs can make in every
direction, at every body pose within the pose limits, with the swing's joint speeds under the
robot's cap: the stride limit, at the pattern's own cadence.

Cadence: a twist beyond the stride limit is walked by stepping faster. The stride stays at the
limit and the cycle shortens by the factor k the twist needs (`CommandLimits.cadence`, the
`cadence` here, approached at the twist's own rate), and the swings lift step_height / k: the
foot rises and falls no faster than at the own cadence. So the legs make the stride limit's
stances, only faster: the walk at k times the cadence is the stride limit's walk with swings 1/k
as high, with time running k times as fast. Lifted as high, the swings' joint speeds would grow
k times too, and at the 3 cm lift they run out at 1.43 times the cadence (0.222 m/s forward);
lowered, they grow less, so the top cadence (`cadence_table`, where the steady walk's fastest
joint turns at SWING_SPEED_SHARE of the robot's joint speed cap, the rest, as for a swing at
the own cadence, for a foothold that moves with the command; at most TOP_CADENCE) is 1.74 times
the cadence, 0.270 m/s, with swings of 1.7 cm (docs/driving.md has the figures). The price is
the lower swing at speed: on rough ground, walk within the stride limit. Within the stride
limit nothing changes: the cadence is the own one, and the walk is the one it was before
cadence, to the bit. A command over the whole envelope is scaled down (hexbot.command).
"""

from __future__ import annotations

import functools
import math
import numbers
from dataclasses import dataclass, fields, replace

import numpy as np

from hexbot.command import STAND, Command, CommandLimits, neutral_xy
from hexbot.errors import HexbotError, UnreachableError
from hexbot.kinematics import body_ik, leg_ik_many, standing_feet
from hexbot.robot import Robot


@dataclass(frozen=True)
class Pattern:
    """Which legs are on the ground when: the duty factor and each leg's stance start."""

    name: str
    duty: float  # the share of a cycle a foot is on the ground
    starts: dict[str, float]  # leg name -> when its stance begins, in cycles after the cycle's start
    period: float  # s, the pattern's own cycle unless IkParams.period says otherwise
    step_length: float  # m a foot travels in a stance at the default command, unless IkParams says otherwise


TRIPODS = (
    ("front_left", "middle_right", "rear_left"),
    ("front_right", "middle_left", "rear_right"),
)
"""The two tripods; the first starts its stance at the cycle's start, the second half a cycle later."""

PATTERNS = {pattern.name: pattern for pattern in (
    Pattern("tripod", 1 / 2, {name: 0.5 * k for k, tripod in enumerate(TRIPODS) for name in tripod}, 0.94, 0.08),
    Pattern("ripple", 2 / 3, {"rear_left": 0.0, "middle_left": 1 / 3, "front_left": 2 / 3,
                              "rear_right": 1 / 2, "middle_right": 5 / 6, "front_right": 1 / 6}, 1.2, 0.06),
    Pattern("wave", 5 / 6, {"rear_left": 0.0, "middle_left": 1 / 6, "front_left": 2 / 6,
                            "rear_right": 3 / 6, "middle_right": 4 / 6, "front_right": 5 / 6}, 1.8, 0.04),
)}
"""The gait patterns by name (`hexbot run --pattern`). The tripod's period is the paper's, 5 cycles
in 4.7 s, and its step the one hexbot always walked (0.17 m/s); the others are slower, with
shorter steps, as their shorter swings must still cover a whole stance within the joint speed cap."""

POSE_RATE = (0.02, 0.1)
"""How fast the body pose follows its command: m/s of height, rad/s of roll and of pitch."""

STANCE_RANGE = (-0.75, 0.5)
"""Where a foot may be along its direction of travel, in stances of the fastest walk from its
neutral point: it touches down half a stance ahead; under the gait's acceleration a stance that
speeds up all the way goes at most a quarter of a stance further back than half (see
derive_limits), and a stance from standing goes no further."""

SWING_SPEED_SHARE = 0.9
"""The share of the robot's joint speed cap a swing may use; the rest is for the body's own
motion (pose changes) and a foothold that moves with the command."""

POSE_LEVELS = (0.0, 1.0)
"""Shares of the pose limits the walking limits are worked out at (CommandLimits.foot_speeds), for
the height offset and the tilt apart: nominal, and at the limit. Between them CommandLimits
interpolates, which errs on the safe side as the longest stance falls off toward the limits, not
before (worked out at 0.5 as well, the tripod's forward limit was 0.161 m/s against 0.162 nominal
and 0.033 at the limits). Height alone costs the tripod no speed (0.155 m/s at -5 and +20 mm);
3 deg of tilt takes it to 0.099, and both together to 0.028."""

DIRECTIONS = 24
"""Directions of travel the limits are worked out for, evenly around from straight ahead."""

STRIDE_SHARES = tuple(np.linspace(0.0, 1.0, 5))
"""Shares of a foot's stride limit the cadence table is worked out at (CommandLimits.top_cadence):
in a twist at the stride limit only the busiest foot makes its longest stance."""

TOP_CADENCE = 2.0
"""The fastest the gait steps, times its own cadence, whatever the joint speeds allow: the tripod's
0.94 s cycle at 0.47 s, a swing of 12 ticks at 50 Hz, lifted half as high."""

_AT_NEUTRAL = 1e-4  # m: a foot this close to its neutral point needs no step to stand


@dataclass(frozen=True)
class IkParams:
    """Shape and timing of the IK gait; lengths in metres, times in seconds, angles in radians."""

    pattern: str = "tripod"  # one of PATTERNS
    step_length: float | None = None  # how far a foot travels in one stance at the default command; None: the pattern's
    step_height: float = 0.03  # peak lift of a swinging foot above the ground (at the own cadence; 1/k of it at k times it)
    period: float | None = None  # one full cycle of a leg; None: the pattern's (the tripod's 0.94 s)
    stance_height: float = 0.10  # height of the body origin above the feet at the nominal pose
    foot_reach: float = 0.13  # horizontal distance of a neutral foot from its coxa mount
    lowest: float = -0.005  # the lowest body height offset a command may ask (lowered, the lifted feet fold the knees)
    highest: float = 0.02  # the highest
    max_tilt: float = math.radians(3.0)  # the largest roll and pitch a command may ask

    def __post_init__(self):
        if self.pattern not in PATTERNS:
            raise HexbotError(f"ik gait: unknown pattern {self.pattern!r}; choose one of: {', '.join(PATTERNS)}")
        # Resolved here, so the settings a run logs are the ones it walked.
        for name in ("period", "step_length"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, getattr(PATTERNS[self.pattern], name))
        for field in fields(self):
            value = getattr(self, field.name)
            if field.name in ("pattern", "lowest"):
                continue
            # bool is a numbers.Real too, but step_length=True is a typo, not a length.
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) or value <= 0:
                raise HexbotError(f"ik gait: {field.name} must be a positive number, got {value!r}")
        if not (isinstance(self.lowest, numbers.Real) and -self.stance_height < self.lowest <= 0.0):
            raise HexbotError(f"ik gait: lowest must be a body height offset between -stance_height and 0, "
                              f"got {self.lowest!r}")
        if self.step_height >= self.stance_height:
            raise HexbotError(f"ik gait: step_height ({self.step_height:g} m) must be below stance_height "
                              f"({self.stance_height:g} m), or the swinging feet would rise to the body")

    @property
    def height(self) -> tuple[float, float]:
        """m, the range of the body height offset a command may ask."""
        return (self.lowest, self.highest)

    @property
    def speed(self) -> float:
        """m/s, how fast the feet slide back in a stance of one stride."""
        return self.step_length / (PATTERNS[self.pattern].duty * self.period)

    def default_command(self, robot: Robot) -> Command:
        """What `hexbot run` walks without a command: straight ahead with stances of one stride,
        at the speed that carries the body on `robot` (its stride gain)."""
        return Command(vx=self.speed / robot.stride_gain)


class IkGait:
    """The IK gait of a hexapod: foot targets stepped under a command, joint angles by body_ik."""

    def __init__(self, robot: Robot, params: IkParams = IkParams()):
        self.robot = robot
        self.params = params
        self.pattern = PATTERNS[params.pattern]
        self.duty = self.pattern.duty
        self.own_period = params.period  # s, one cycle at the gait's own cadence (within the stride limit)
        self.cadence = 1.0  # times the own cadence the legs step at now (limits.cadence of the twist followed)
        self.joint_names = robot.joint_names
        self.neutral = standing_feet(robot, params.foot_reach, params.stance_height)  # (n, 3), body frame
        self._starts = _stance_starts(robot, self.pattern)
        self.limits = derive_limits(robot, params)
        self._lower = np.array([joint.lower for joint in robot.joints]) - 1e-9
        self._upper = np.array([joint.upper for joint in robot.joints]) + 1e-9
        self.default_command = params.default_command(robot)
        if self.limits.stride_load(self.default_command) > 1.0:
            raise HexbotError(
                f"ik gait: a step_length of {params.step_length:g} m walks at {params.speed:.3f} m/s, but the legs of "
                f"{robot.source} make stances of {self.limits.one_cadence().max_speed:.3f} m/s forward at "
                f"{params.period:g} s a cycle; use a shorter step or another stance")
        self.start(STAND)

    # --- the Gait protocol ------------------------------------------------------------------

    def start(self, command: Command) -> np.ndarray:
        """Begin again: walking `command` at once from the start of a cycle (for the tripod: the
        first tripod just down, the other about to lift), or standing on the neutral feet."""
        self._given = command
        command, _ = self.limits.clip(command)
        self._target = self._now = command
        self.cadence = self._aim = self.limits.cadence(command)
        self._cycle = 0.0  # where in the cycle the legs are, [0, 1)
        self._feet = self.neutral.copy()  # foot targets at the nominal body pose
        self._air = np.zeros(len(self.neutral), dtype=bool)
        self._lift = np.zeros(len(self.neutral))  # the current swing's peak lift
        self._lift_from = np.zeros(len(self.neutral))  # swing progress when the current swing lifted
        self._standing = not command.walking
        if command.walking:
            for i, phase in enumerate(self._phases()):
                if phase < self.duty:  # down, phase * period into its stance
                    self._feet[i, :2] = self._ground(self.neutral[i, :2], phase * self.period - self.stance_time / 2)
                else:  # on its way from lift-off to its foothold
                    s = self._swing_progress(phase)
                    lift_off = self._ground(self.neutral[i, :2], self.stance_time / 2)
                    self._feet[i, :2] = lift_off + s * (self._foothold(i) - lift_off)
                    self._air[i], self._lift[i] = True, self.params.step_height
                    self._feet[i, 2] = self._ground_z(i) + self._lift[i] * _triangle(s) / self.cadence
        return self._angles()

    def step(self, dt: float, command: Command) -> np.ndarray:
        """Advance `dt` s under `command` (clipped to the limits); the joint angles then."""
        if command != self._given:  # a source repeats its command tick after tick: clip it once
            self._given, (self._target, _) = command, self.limits.clip(command)
        following = self._approach(self._now, self._target, dt)
        if following != self._now:  # the cadence is the twist's (and pose's): worked out when they move
            self._now, self._aim = following, self.limits.cadence(following)
        # At the twist's own rate (_approach), which a twist alone never outruns; a pose change
        # moves the stride limit and can (near the tilt limit, a tenth of a cadence a tick), and
        # the swings' lift follows the cadence.
        self.cadence = toward(self.cadence, self._aim, dt / (self.duty * self.own_period))
        if self._standing:
            if not (self._now.walking or self._target.walking):
                return self._angles()  # standing still; only the pose may move
            # From standing every foot is on its neutral point, which suits any point of the
            # cycle: restart where the first legs lift at once.
            self._standing, self._cycle = False, 0.0
        before = self._phases()
        advance = dt / self.period
        self._cycle = (self._cycle + advance) % 1.0
        for i, phase in enumerate(before):
            self._move_leg(i, phase, phase + advance)
        if not (self._now.walking or self._target.walking or self._air.any()) and self._on_neutral().all():
            self._standing = True
        return self._angles()

    @property
    def feet(self) -> np.ndarray:
        """The foot targets (n, 3), body frame at the nominal pose (before the commanded pose)."""
        return self._feet.copy()

    @property
    def down(self) -> np.ndarray:
        """Which feet are on the ground, (n,) bool."""
        return ~self._air

    @property
    def period(self) -> float:
        """s, one cycle at the cadence the legs step at now."""
        return self.own_period / self.cadence

    @property
    def stance_time(self) -> float:
        """s a foot is down each cycle, at the cadence now."""
        return self.duty * self.period

    @property
    def settle_time(self) -> float:
        """s, the longest from a command that stops walking to standing: the body slows to a halt
        within as many stances at the own cadence as its fastest cadence (_approach), then every
        leg off its neutral point steps there at its turn, within a cycle."""
        return (self.limits.max_cadence * self.duty + 1.0) * self.own_period

    @property
    def standing(self) -> bool:
        """Whether the cycle has stopped with every foot down on its neutral point."""
        return self._standing

    @property
    def following(self) -> Command:
        """The twist and pose the feet follow now, on their way to the command (rate limited)."""
        return self._now

    # --- one leg over one tick -----------------------------------------------------------------

    def _move_leg(self, i: int, begin: float, end: float) -> None:
        """Move leg i from phase `begin` to `end` (cycles, end - begin < 1), through its lift-off
        at phase `duty` and its touch-down at phase 1 if the tick crosses them."""
        pos = begin
        while pos < end - 1e-12:
            phase = pos % 1.0
            lap = pos - phase
            if phase < self.duty:  # its stance: on the ground, with the ground
                until = min(end, lap + self.duty)
                self._with_ground(i, (until - pos) * self.period)
            else:  # its swing window
                until = min(end, lap + 1.0)
                if not self._air[i] and self._needs_step(i, self._swing_progress(phase)):
                    self._lift_off(i, self._swing_progress(phase))
                if self._air[i]:
                    self._swing(i, self._swing_progress(phase), self._swing_progress(until - lap))
                else:  # staying down this cycle: with the ground
                    self._with_ground(i, (until - pos) * self.period)
            pos = until

    def _needs_step(self, i: int, progress: float) -> bool:
        """Whether leg i, down in its swing window, lifts: it must when the body walks or its foot
        is off its foothold, but only with enough of the window left for a swing at a sane speed."""
        if progress > 0.75:
            return False
        moving = self._now.walking or self._target.walking
        return moving or bool(np.hypot(*(self._feet[i, :2] - self._foothold(i))) > _AT_NEUTRAL)

    def _lift_off(self, i: int, progress: float) -> None:
        # A swing that starts late in its window (the restart from standing) lifts less, so its
        # foot rises no faster than a whole swing's.
        self._air[i] = True
        self._lift_from[i] = progress
        self._lift[i] = self.params.step_height * (1.0 - progress)

    def _swing(self, i: int, s0: float, s1: float) -> None:
        """Leg i's swing from progress s0 to s1 (1: touch-down) toward its current foothold."""
        target = self._foothold(i)
        xy = self._feet[i, :2]
        if s1 >= 1.0 - 1e-12:
            xy[:] = target
            self._feet[i, 2] = self._ground_z(i)
            self._air[i] = False
            return
        xy += (target - xy) * ((s1 - s0) / (1.0 - s0))
        lifted = (s1 - self._lift_from[i]) / (1.0 - self._lift_from[i])
        # Stepping k times faster, a swing lifts 1/k as high (module docstring, Cadence).
        self._feet[i, 2] = self._ground_z(i) + self._lift[i] * _triangle(lifted) / self.cadence

    def _with_ground(self, i: int, seconds: float) -> None:
        if seconds > 0.0:
            self._feet[i, :2] = self._ground(self._feet[i, :2], seconds)

    # --- where things are ----------------------------------------------------------------------

    def _ground(self, xy: np.ndarray, seconds: float) -> np.ndarray:
        """Where the ground point at `xy` (body frame) is `seconds` later under the current twist
        (earlier for negative seconds): it turns by -wz t about the turning centre, or, walking
        straight, slides by -v t."""
        c = self._now
        seconds *= self.robot.stride_gain  # the stance commanded longer than the body travels
        if abs(c.wz * seconds) < 1e-9:
            return np.array([xy[0] - c.vx * seconds, xy[1] - c.vy * seconds])
        centre = np.array([-c.vy / c.wz, c.vx / c.wz])  # the point of the body frame the ground turns about
        angle = -c.wz * seconds
        cos, sin = math.cos(angle), math.sin(angle)
        dx, dy = xy[0] - centre[0], xy[1] - centre[1]
        return centre + np.array([cos * dx - sin * dy, sin * dx + cos * dy])

    def _foothold(self, i: int) -> np.ndarray:
        """Where leg i touches down under the current twist: half a stance ahead of its neutral point."""
        return self._ground(self.neutral[i, :2], -self.stance_time / 2)

    def _ground_z(self, i: int) -> float:
        return float(self.neutral[i, 2])

    def _phases(self) -> np.ndarray:
        """Each leg's phase in its own cycle, [0, 1): below duty it is in stance."""
        return (self._cycle - self._starts) % 1.0

    def _swing_progress(self, phase: float) -> float:
        """0 at lift-off, 1 at touch-down."""
        return (phase - self.duty) / (1.0 - self.duty)

    def _on_neutral(self) -> np.ndarray:
        return np.hypot(*(self._feet[:, :2] - self.neutral[:, :2]).T) <= _AT_NEUTRAL

    def _approach(self, now: Command, target: Command, dt: float) -> Command:
        """`now` moved toward `target` by what dt allows: the twist by at most dt / (duty *
        own_period) of the stride limit (limits.stride_load), the pose at POSE_RATE.

        That acceleration takes a stance that begins at rest to the fastest stride as it ends, so
        such a stance ends no further back than STANCE_RANGE allows. Beyond the stride limit the
        twist grows at the same rate and the cadence with it (limits.cadence), the stride staying
        at the limit: the legs step as they do at the limit, only faster."""
        dvx, dvy, dwz = target.vx - now.vx, target.vy - now.vy, target.wz - now.wz
        change = self.limits.stride_load(Command(dvx, dvy, dwz, now.height, now.roll, now.pitch))
        scale = min(1.0, dt / (self.duty * self.own_period) / change) if change > 0 else 1.0
        return Command(now.vx + scale * dvx, now.vy + scale * dvy, now.wz + scale * dwz,
                       toward(now.height, target.height, POSE_RATE[0] * dt),
                       toward(now.roll, target.roll, POSE_RATE[1] * dt),
                       toward(now.pitch, target.pitch, POSE_RATE[1] * dt))

    def _angles(self) -> np.ndarray:
        """Joint angles for the feet, seen from the body at the pose it follows.

        The pose gives way to the feet: where a foot left far out by a fast walk cannot be reached
        with the body posed (the pose limits hold for feet near their neutral points), the pose
        is scaled back toward the nominal one just as far as the legs need, and approaches its
        command again from there."""
        angles = self._reach(self._now)
        if angles is not None:
            return angles
        fits, fails = 0.0, 1.0
        for _ in range(10):
            middle = 0.5 * (fits + fails)
            if self._reach(_posed(self._now, middle)) is not None:
                fits = middle
            else:
                fails = middle
        self._now = _posed(self._now, fits)
        angles = self._reach(self._now)
        if angles is None:  # the nominal pose is in reach within the limits; this is a bug if it is not
            return body_ik(self.robot, self._feet)  # raises UnreachableError, naming the leg
        return angles

    def _reach(self, pose: Command) -> np.ndarray | None:
        """The joint angles for the feet from the body at `pose`, or None if some joint is beyond
        its limits or some foot out of reach."""
        try:
            angles = body_ik(self.robot, _in_body(self._feet, pose))
        except UnreachableError:
            return None
        if np.any(angles < self._lower) or np.any(angles > self._upper):
            return None
        return angles


@functools.lru_cache(maxsize=16)  # a few hundred ms of numpy: once per robot and gait settings
def derive_limits(robot: Robot, params: IkParams) -> CommandLimits:
    """The command limits of the IK gait on this robot.

    The pose limits are the params' (lowest to highest body height, max_tilt), checked: the
    neutral stance, lifted feet included, must be in reach at every corner of them. The walking
    limit is, for every leg and every direction the body may move in at that foot (24 of them),
    the longest stance D the leg can make: every point of STANCE_RANGE * D along that direction
    in reach on the ground and within the joint limits at the poses of the edges of the pose range
    (`poses` below; for the height offset and the tilt apart, POSE_LEVELS), the swing back over
    that range, lifted by step_height, in reach too, and its joint speeds (a swing takes
    (1 - duty) * period) within SWING_SPEED_SHARE of the robot's cap. 90 % of it is the limit (a
    turning foot's stance is an arc, not a chord); a foot may then slide at D / (duty * period).
    """
    pattern = PATTERNS[params.pattern]
    neutral = standing_feet(robot, params.foot_reach, params.stance_height)
    lower = np.array([joint.lower for joint in robot.joints]).reshape(-1, 3)
    upper = np.array([joint.upper for joint in robot.joints]).reshape(-1, 3)
    low, high = params.height

    def poses(height_level: float, tilt_level: float) -> list[Command]:
        """The poses at these shares of the height and tilt limits: the height at either limit
        times its share, the tilt (the larger of roll and pitch) on the edge of its square, at
        the corners and the middles of the sides, where reach is lost first."""
        heights = {height_level * low, height_level * high}
        t = tilt_level * params.max_tilt
        tilts = {(r, p) for r in (-t, 0.0, t) for p in (-t, 0.0, t) if max(abs(r), abs(p)) == t}
        return [Command(height=h, roll=r, pitch=p) for h in heights for r, p in tilts]

    every = [pose for h in POSE_LEVELS for t in POSE_LEVELS for pose in poses(h, t)]
    swing_time = (1.0 - pattern.duty) * params.period
    directions = np.linspace(0.0, math.tau, DIRECTIONS, endpoint=False)
    along = np.stack([np.cos(directions), np.sin(directions)], axis=1)  # (k, 2)
    reach = np.linspace(*STANCE_RANGE, 17)  # stances from neutral, along the direction of travel
    lift = params.step_height * np.array([_triangle(s) for s in np.linspace(0.0, 1.0, len(reach))])
    max_move = SWING_SPEED_SHARE * robot.max_joint_speed * swing_time / (len(lift) - 1)  # rad between samples

    def fits(i: int, stance: np.ndarray, poses: list[Command]) -> np.ndarray:
        """Per direction, whether leg i can make a stance of stance[k] m in direction k at every pose."""
        flat = neutral[i, :2] + stance[:, None, None] * reach[None, :, None] * along[:, None, :]  # (k, 17, 2)
        ground = np.concatenate([flat, np.full(flat.shape[:2] + (1,), neutral[i, 2])], axis=2)
        swing = ground[:, ::-1].copy()  # from the rearmost point to the foremost, lifted
        swing[..., 2] += lift
        # The swing's joint speeds first, at the nominal pose alone (NaN, out of reach: too fast);
        # then, for the directions whose swing is not too fast, the reach at every pose at once.
        angles = leg_ik_many(robot.geometry, robot.legs[i], swing.reshape(-1, 3)).reshape(len(stance), len(lift), 3)
        with np.errstate(invalid="ignore"):
            ok = np.abs(np.diff(angles, axis=1)).max(axis=(1, 2)) <= max_move
        path = np.concatenate([ground[ok], swing[ok]], axis=1)  # (those directions, 34, 3)
        posed = np.concatenate([_in_body(path.reshape(-1, 3), pose) for pose in poses])
        angles = leg_ik_many(robot.geometry, robot.legs[i], posed)
        inside = np.all((angles >= lower[i] - 1e-9) & (angles <= upper[i] + 1e-9), axis=1)  # NaN: False
        ok[ok] = inside.reshape(len(poses), *path.shape[:2]).all(axis=(0, 2))
        return ok

    for i in range(len(robot.legs)):
        if not fits(i, np.zeros(DIRECTIONS), every).all():
            raise HexbotError(f"ik gait: the body pose range (height {1e3 * low:+.0f} to {1e3 * high:+.0f} mm, tilt "
                              f"+-{math.degrees(params.max_tilt):.1f} deg) takes the foot of {robot.legs[i].name} out "
                              f"of reach in {robot.source}, with its lift; narrow it, or choose another foot_reach "
                              "or stance_height")
    def table(corners: list[Command]) -> tuple[tuple[float, ...], ...]:
        """Per leg and direction, the fastest a foot may slide at every one of these poses."""
        legs = []
        for i in range(len(robot.legs)):
            shortest, longest = np.zeros(DIRECTIONS), np.full(DIRECTIONS, 0.3)
            for _ in range(9):  # to 0.6 mm
                middle = 0.5 * (shortest + longest)
                ok = fits(i, middle, corners)
                shortest, longest = np.where(ok, middle, shortest), np.where(ok, longest, middle)
            # In the body's speed: a stance of D carries the body D / stride_gain.
            legs.append(tuple(float(v) for v in 0.9 * shortest / (pattern.duty * params.period * robot.stride_gain)))
        return tuple(legs)

    speeds = tuple(tuple(table(poses(h, t)) for t in POSE_LEVELS) for h in POSE_LEVELS)
    return CommandLimits(feet=neutral_xy(neutral), foot_speeds=speeds, height=params.height, tilt=params.max_tilt,
                         cadences=cadence_table(robot, params, neutral, speeds[0][0]))


def cadence_table(robot: Robot, params: IkParams, neutral: np.ndarray, strides: tuple) -> tuple:
    """Per leg and direction (as `strides`, the stride limit at the nominal pose), how many times
    its own cadence the gait may step a stance of the stride limit: the cadence at which the
    fastest joint of the steady walk there, swing or stance, turns at SWING_SPEED_SHARE of the
    robot's joint speed cap, at most TOP_CADENCE.

    At k times its cadence the gait walks k times the speed with the same stances (IkGait), its
    swings lifted 1/k as high: its stances' joint paths are those of the stride limit, k times
    faster; its swings' are those of a lower swing, k times faster. The steady walk's stance runs
    on the ground from the foothold, half a stance ahead of the neutral point, to half a stance
    behind; its swing back over the same line, lifted on the triangle, both at an even pace."""
    pattern = PATTERNS[params.pattern]
    directions = np.linspace(0.0, math.tau, DIRECTIONS, endpoint=False)
    along = np.stack([np.cos(directions), np.sin(directions)], axis=1)  # (k, 2)
    progress = np.linspace(0.0, 1.0, 65)
    triangle = np.array([_triangle(s) for s in progress])
    stance_time, swing_time = pattern.duty * params.period, (1.0 - pattern.duty) * params.period
    cap = SWING_SPEED_SHARE * robot.max_joint_speed
    # Every stride share and direction of a leg at once, a row each: (share, direction) flattened.
    shares = np.repeat(STRIDE_SHARES, DIRECTIONS)
    along = np.tile(along, (len(STRIDE_SHARES), 1))  # (rows, 2)
    table = []
    for i, leg in enumerate(robot.legs):

        def fastest(path: np.ndarray, seconds: float) -> np.ndarray:
            """Per row, rad/s of the fastest joint along the path (rows, p, 3) at an even pace."""
            angles = leg_ik_many(robot.geometry, leg, path.reshape(-1, 3)).reshape(len(path), len(progress), 3)
            return np.abs(np.diff(angles, axis=1)).max(axis=(1, 2)) * (len(progress) - 1) / seconds

        stance = shares * np.tile(strides[i], len(STRIDE_SHARES)) * stance_time * robot.stride_gain  # m, per row
        ahead = neutral[i, :2] + 0.5 * stance[:, None] * along  # (rows, 2): the foothold
        line = ahead[:, None, :] - progress[None, :, None] * stance[:, None, None] * along[:, None, :]  # (rows, p, 2)
        ground = np.concatenate([line, np.full(line.shape[:2] + (1,), neutral[i, 2])], axis=2)
        with np.errstate(divide="ignore"):  # a stance of no length turns no joint
            top = cap / fastest(ground, stance_time)
        # The swing's joint speeds grow with k, if less than k times (its lift shrinks): the
        # fastest k it allows, to 1e-5 by bisection.
        fits, fails = np.ones(len(shares)), np.full(len(shares), TOP_CADENCE + 1e-6)
        for _ in range(17):
            k = 0.5 * (fits + fails)
            swing = ground[:, ::-1].copy()
            swing[..., 2] += (params.step_height / k)[:, None] * triangle
            ok = k * fastest(swing, swing_time) <= cap
            fits, fails = np.where(ok, k, fits), np.where(ok, fails, k)
        cadences = np.clip(np.minimum(top, fits), 1.0, TOP_CADENCE).reshape(len(STRIDE_SHARES), DIRECTIONS)
        table.append(tuple(tuple(float(k) for k in row) for row in cadences))
    return tuple(table)


def _in_body(feet: np.ndarray, pose: Command) -> np.ndarray:
    """Feet given at the nominal body pose, seen from the body raised by pose.height and turned
    by pose.roll (about x) and pose.pitch (about y): R^T (p - (0, 0, height))."""
    if not (pose.height or pose.roll or pose.pitch):
        return feet
    cr, sr, cp, sp = math.cos(pose.roll), math.sin(pose.roll), math.cos(pose.pitch), math.sin(pose.pitch)
    # R = Ry(pitch) Rx(roll): the body's axes in the nominal frame.
    rotation = np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])
    return (feet - np.array([0.0, 0.0, pose.height])) @ rotation


def _posed(command: Command, share: float) -> Command:
    """The command with its pose offset scaled by `share` toward the nominal pose."""
    return replace(command, height=share * command.height, roll=share * command.roll, pitch=share * command.pitch)


def toward(value: float, target: float, step: float) -> float:
    """value moved toward target by at most step, landing on it when within reach."""
    return target if abs(target - value) <= step else value + math.copysign(step, target - value)


def _triangle(s: float) -> float:
    """0 at lift-off and touch-down, 1 at mid-swing."""
    return 1.0 - abs(2.0 * s - 1.0)


def _stance_starts(robot: Robot, pattern: Pattern) -> np.ndarray:
    """When each leg's stance begins (cycles), robot.legs order; checks the legs first."""
    names = [leg.name for leg in robot.legs]
    missing = [name for name in pattern.starts if name not in names]
    extra = [name for name in names if name not in pattern.starts]
    if missing or extra:
        problem = f"lacks {', '.join(missing)}" if missing else f"has legs it cannot move: {', '.join(extra)}"
        raise HexbotError(f"the {pattern.name} gait needs exactly the legs {', '.join(pattern.starts)}; "
                          f"robot {robot.name!r} ({robot.source}) {problem}")
    return np.array([pattern.starts[name] for name in names])
