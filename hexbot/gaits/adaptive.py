"""The adaptive IK gait: the IK gait of hexbot.gaits.ik, with feet that feel for the ground.

It steps as the IK gait does (every pattern, steered by the same commands, the same stances and
timing, up to the stride limit: it keeps its own cadence) and reads the femurs of the legs it listens to every tick (a FeelingGait: its swinging
legs and those reaching for the ground, hexbot.contact), which changes four things:

- the swing: the IK gait's triangle, from where the foot lifted to `step_height` above the higher
  of that and where it plans to land (the footholds' plane under its foothold), and down to its
  plan. A foot that meets something on its way up (OBSTACLE_READS pushes in a row, from
  IGNORE_AT_LIFT to OBSTACLE_UNTIL of its swing) or is held back (HELD_READS reads in a row: its
  femur drives into a step's face) lifts `step_height` higher, up to MAX_EXTRA_LIFTS times a
  swing; held back, it draws back WITHDRAW along its swing and rises at its place before it goes
  on over;
- the landing: a foot that feels the ground (LAND_READS pushes in a row) from LAND_FROM of its
  swing on stops there, at the height its pushes began, and its stance begins; one felt within
  NEAR_PLAN above its plan goes on to its foothold as the IK gait's foot does, whose swing the
  robot file's stride gain was measured on. A foot at its planned height unfelt keeps reaching
  down, after SEEK_DELAY ticks, at a swing's pace to DEPTH below its plan, taking half the push for
  the ground (hexbot.contact.SEEK_SHARE); one that finds nothing stands at its limit, and keeps
  the ground it stood on before;
- the body: each leg remembers the height of the ground it stood on last. The plane through those
  six heights (least squares) is the ground the body walks over: the body keeps `stance_height`
  above it, takes TILT_SHARE of its slope in roll and pitch, and stands up to TALLER higher where
  the footholds are rough (their spread about the plane); it moves to its pose at BODY_RATE;
- rough ground: a surprise (a foothold SURPRISE above its plan or SURPRISE_BELOW below it, a foot
  that found nothing, an obstacle) makes the gait walk as on rough ground for ROUGH_MEMORY: swings
  ROUGH_LIFT times as high, the body TALLER.

Every foot is kept within its legs' reach from the body as posed (`_angles`): a plan beyond it goes
as far as it can, a foot left beyond reach across the ground is dragged toward its neutral point,
and footholds that no pose reaches are forgotten rather than the walk ended.

Heights are in the walking frame: vertical, fixed to the ground the robot started on (0), so a
robot that climbs a step has its grounds at the step's height. The gait sees no IMU: the body's
attitude is kept relative to its footholds' plane, and an attitude that the legs' compliance gives
the trunk on top of that is not corrected.

On flat ground every foot lands where the IK gait plans it, so the walk is the IK gait's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from hexbot.command import Command
from hexbot.contact import ContactSense, in_a_row, judged, pushed
from hexbot.errors import HexbotError, UnreachableError
from hexbot.gaits.ik import IkGait, IkParams, _in_body, toward
from hexbot.hardware import JointRead
from hexbot.kinematics import body_ik, leg_ik_many, standing_feet
from hexbot.robot import Robot, UnloadedLoad

LAND_FROM = 0.7  # share of a swing from which its reads are a touchdown's, and a foot that feels the ground stops
# there (about the swing's top, 0.5, the femur's torque turns over and a worn gear train's play reads as a push)
IGNORE_AT_LIFT = 0.25  # share of a swing at its start whose felt push is the ground it leaves
NEAR_PLAN = 0.01  # m above its plan within which a foot felt early is down where planned, only early
LAND_READS = 2  # reads in a row that must feel the ground for a landing: one alone may be the leg's own jolt
OBSTACLE_UNTIL = 0.4  # share of a swing until which a push up is an obstacle's (not about its top either)
HELD_READS = 3  # reads in a row that must find a swinging leg held back for an obstacle (a gear's play: one)
MAX_EXTRA_LIFTS = 2  # times a swing may lift step_height higher for an obstacle
WITHDRAW = 0.02  # m a foot held back draws back along its swing before it rises: it is behind its plan
RISEN = 0.005  # m below its raised top at which a foot that met an obstacle goes on forward
HELD_LAST = 0.2  # share of a swing left at which it goes on forward however high it got
OBSTACLE_READS = 2  # reads in a row that must feel a push on the way up: one alone is a gear's play crossed
DEPTH = 0.07  # m a foot reaches below its plan for ground it has not found (its reach may stop it sooner)
SEEK_DELAY = 2  # ticks a foot waits at its planned height before it reaches further down
MAX_STEP = 0.08  # m off its footholds' plane beyond which a felt foothold is taken for a misreading
TALLER = 0.04  # m the body stands higher at most on rough footholds, or after an obstacle
ROUGH = 0.01  # m spread of the footholds about their plane at which the body stands TALLER higher
SURPRISE = 0.015  # m off its plan a foothold must be to tell of rough ground (its reads' latency is 5 mm)
SURPRISE_BELOW = 0.025  # m below its plan: the trunk sags on its legs' compliance, up to 2 cm at a leg on flat ground
ROUGH_MEMORY = 3.0  # s the gait walks as on rough ground after a surprise (an obstacle, a foothold off its plan)
ROUGH_LIFT = 2.0  # times step_height a swing lifts on rough ground
BODY_RATE = (0.05, 0.3)  # m/s of the body's height, rad/s of its roll and pitch
REACH_MARGIN = 0.005  # m kept from the legs' reach, up and down
MAX_TILT = math.radians(25.0)  # the most roll or pitch the body takes from its footholds' plane
TILT_SHARE = 0.5  # of the plane's slope the body takes: the rest its legs take up, which levels the trunk
# and leaves the legs at the lower end room to lift (a ramp steeper than their reach tilts it further)


class AdaptiveIkGait(IkGait):
    """The IK gait of `params`, its feet feeling for the ground (see the module doc)."""

    def __init__(self, robot: Robot, params: IkParams = IkParams(), unloaded: UnloadedLoad | None = None):
        """`unloaded`: the femurs' load in the air to feel with (default: the robot file's [contact])."""
        unloaded = unloaded or robot.contact
        if unloaded is None:
            raise HexbotError(f"{robot.source} has no [contact] section: the adaptive gait needs the femurs' load "
                              "in the air; put the robot on a stand and run 'hexbot calibrate --contact' "
                              "(docs/terrain.md)")
        self.sense = ContactSense(robot, unloaded)
        self._band = _vertical_band(robot, params)
        super().__init__(robot, params)
        # It steps at its own cadence: beyond the stride limit the IK gait lowers its swings as it
        # steps faster (hexbot.gaits.ik), and feeling for the ground wants the whole swing and its time.
        self.limits = self.limits.one_cadence()
        # The footholds' plane is fitted at the neutral points, fixed: its least squares is one product.
        self._plane_fit = np.linalg.pinv(np.column_stack([np.ones(len(self.neutral)), self.neutral[:, :2]]))

    # --- the Gait protocol ------------------------------------------------------------------

    def start(self, command: Command) -> np.ndarray:
        n = len(self.neutral)
        self._ground_h = np.zeros(n)  # the ground each leg stood on last, walking frame
        self._plan = np.zeros(n)  # where the current swing plans to land
        self._top = np.zeros(n)  # the current swing's top
        self._from = np.zeros(n)  # the height the current swing lifted from
        self._extra = np.zeros(n, int)  # extra lifts of the current swing
        self._rising = np.zeros(n, bool)  # it met an obstacle: rising at its place before it goes on
        self._on_plan = np.zeros(n, bool)  # it felt the ground about its plan before its touch-down
        self._lifted_xy = self.neutral[:, :2].copy()  # where the current swing lifted off
        self._progress = np.zeros(n)  # the current swing's progress
        self._landed = np.zeros(n, bool)  # down before its swing window ended (felt the ground)
        self._seeking = np.zeros(n, bool)  # past its planned touch-down, reaching for the ground
        self._waited = np.zeros(n, int)  # ticks a seeking foot has waited at its plan
        self._pushes = np.zeros(n, int)  # reads in a row that felt a push, while listened to
        self._holds = np.zeros(n, int)  # reads in a row that found the leg held back
        self._pushed_at = np.zeros(n)  # the foot's height at the first of its pushes in a row
        self._push_landing = np.zeros(n, bool)  # the last read's push came in the touchdown window
        self._rough = 0.0  # s the gait walks as on rough ground yet
        self._felt: tuple[bool | None, ...] = (None,) * n  # what this tick's reads of them felt (felt())
        self._height = np.zeros(n)  # each foot's height now, walking frame
        self._body = np.zeros(3)  # the body over the footholds: height, roll, pitch
        self._dt = 0.0
        angles = super().start(command)
        self._height = self._feet[:, 2] - self.neutral[:, 2]  # legs the start puts mid-swing are lifted
        self._top = np.where(self._air, self._lift, 0.0)
        return angles

    def step(self, dt: float, command: Command) -> np.ndarray:
        self._dt = dt
        self._rough = max(0.0, self._rough - dt)
        self._landed &= self._phases() >= self.duty  # the flag lasts until its swing window ends
        self._body = self._approach_body(self._body, self._body_target(), dt)
        return super().step(dt, command)

    def wanted_reads(self) -> tuple[int, ...]:
        """The femurs of the legs it listens to, those in their touchdown window first."""
        return self.sense.wanted(self._touchdown_window(self._swing_share()), self._listening())

    def feel(self, sent: np.ndarray, reads: Sequence[JointRead]) -> None:
        self.sense.tick(sent, reads)
        share = self._swing_share()
        window = self._touchdown_window(share)  # as the reads came, before any foot lands on them
        # Reads in a row, counted from IGNORE_AT_LIFT on: before, a foot may still be leaving the ground.
        heard = self.sense.heard & self._listening() & (~self._air | (share >= IGNORE_AT_LIFT))
        push = pushed(self.sense, self._seeking)
        self._felt = judged(self.sense.heard, window, push)
        self._pushes = in_a_row(self._pushes, heard, push)
        # Where each foot was as the pushes in a row began in its touchdown window (its own height
        # once they began before it: a foot pushed on its way down stands no higher than it is).
        began = heard & push & ((self._pushes == 1) | ~self._push_landing)
        self._pushed_at = np.where(began, self._height, self._pushed_at)
        self._push_landing = np.where(heard, push & window, self._push_landing)
        self._holds = in_a_row(self._holds, heard, self.sense.held)
        for i in np.flatnonzero(heard):
            u = share[i] if self._air[i] else 1.0
            if self._pushes[i] >= LAND_READS and self._air[i] and u >= LAND_FROM and (
                    self._pushed_at[i] - self._plan[i] < NEAR_PLAN):
                # Down about where it planned, before its time (the servos lag): it goes on to its
                # foothold as the IK gait's foot does, whose stride the robot file's gain was
                # measured on, and stands there at its touch-down.
                self._on_plan[i] = True
            elif self._pushes[i] >= LAND_READS and (self._seeking[i] or (self._air[i] and u >= LAND_FROM)):
                self._land(i, felt=True)
            elif self._air[i] and u >= IGNORE_AT_LIFT and (
                    self._holds[i] >= HELD_READS
                    or (self._pushes[i] >= OBSTACLE_READS and u < OBSTACLE_UNTIL)):
                self._met(i)

    def _met(self, i: int) -> None:
        """Swinging foot i met something on its way up or forward: it lifts step_height higher (up
        to MAX_EXTRA_LIFTS times a swing) and goes on, and the body stands taller for a while."""
        if self._extra[i] < MAX_EXTRA_LIFTS:
            self._extra[i] += 1
            self._top[i] = max(self._top[i], self._height[i]) + self.params.step_height
        if not self._rising[i]:  # held back: its foot is behind where the swing has it; it draws back to it
            along = self._foothold(i) - self._lifted_xy[i]
            norm = float(np.hypot(*along))
            if norm > 1e-6:
                self._feet[i, :2] -= WITHDRAW * along / norm
        self._rising[i] = True
        self._rough = ROUGH_MEMORY
        self._pushes[i] = self._holds[i] = 0

    def felt(self) -> tuple[bool | None, ...]:
        """What this tick's reads felt of each foot in its touchdown window (as the reads came), as
        the gait takes it (hexbot.contact.pushed, judged)."""
        return self._felt

    def _swing_share(self) -> np.ndarray:
        """Each leg's share of its swing since it lifted (meaningful for the legs in the air)."""
        return (self._progress - self._lift_from) / (1.0 - self._lift_from)

    def _touchdown_window(self, share: np.ndarray) -> np.ndarray:
        """The legs in their touchdown window: coming down from LAND_FROM of their swing on, or
        reaching for the ground."""
        return self._seeking | (self._air & (share >= LAND_FROM))

    # --- the IK gait's hooks ------------------------------------------------------------------

    def _ground_z(self, i: int) -> float:
        return float(self.neutral[i, 2] + self._ground_h[i])

    def _needs_step(self, i: int, progress: float) -> bool:
        return not self._landed[i] and super()._needs_step(i, progress)

    def _lift_off(self, i: int, progress: float) -> None:
        super()._lift_off(i, progress)
        self._seeking[i] = False
        self._from[i] = self._height[i]
        self._plan[i] = self._plane_at(self._foothold(i))
        self._top[i] = max(self._from[i], self._plan[i]) + self._lift[i] * (ROUGH_LIFT if self._rough > 0.0 else 1.0)
        self._extra[i] = 0
        self._rising[i] = False
        self._on_plan[i] = False
        self._lifted_xy[i] = self._feet[i, :2]
        self._pushes[i] = self._holds[i] = 0

    def _swing(self, i: int, s0: float, s1: float) -> None:
        """Leg i's swing from progress s0 to s1 toward its foothold: the IK gait's triangle from
        where it lifted up to its top and down to its plan, which `feel` may raise on the way."""
        target = self._foothold(i)
        xy = self._feet[i, :2]
        self._progress[i] = s1
        if s1 >= 1.0 - 1e-12:  # its planned touch-down, felt or not
            xy[:] = target
            self._set_height(i, self._plan[i])
            self._seeking[i] = True
            self._waited[i] = 0
            if self._on_plan[i]:  # felt already, about here
                self._land(i, felt=True)
            self._air[i] = False
            return
        u = self._lifted(i, s1)
        if self._rising[i] and (self._height[i] >= self._top[i] - RISEN or u >= 1.0 - HELD_LAST):
            self._rising[i] = False
        if self._rising[i]:  # it met something: up first, at its place, then on over it
            h, own = self._top[i], 0.0
        else:
            xy += (target - xy) * ((s1 - s0) / (1.0 - s0))
            h = self._triangle(i, u)
            own = abs(h - self._triangle(i, self._lifted(i, s0)))
        # The triangle's own motion is followed as it goes (a rough swing's is twice the plain one's);
        # a top or a plan raised mid-swing on top of it at the pace of a swing, not in a jump.
        self._set_height(i, toward(self._height[i], h, own + 2.0 * self._climb_speed() * self._dt))

    def _triangle(self, i: int, u: float) -> float:
        """Leg i's height at share u of its swing: up from where it lifted to its top, down to its plan."""
        if u < 0.5:
            return self._from[i] + (self._top[i] - self._from[i]) * 2.0 * u
        return self._top[i] + (self._plan[i] - self._top[i]) * (2.0 * u - 1.0)

    def _lifted(self, i: int, s: float) -> float:
        """Swing progress s as a share of leg i's swing since it lifted (a late lift-off swings less)."""
        return (s - self._lift_from[i]) / (1.0 - self._lift_from[i])

    def _with_ground(self, i: int, seconds: float) -> None:
        super()._with_ground(i, seconds)
        if not self._air[i]:
            if self._seeking[i] and seconds > 0.0:
                self._waited[i] += 1
                if self._waited[i] > SEEK_DELAY:
                    deepest = self._plan[i] - DEPTH
                    self._set_height(i, max(deepest, self._height[i] - self._climb_speed() * seconds))
                    if self._height[i] <= deepest + 1e-9:  # nothing there: stand at the depth limit
                        self._land(i, felt=False)

    def _angles(self) -> np.ndarray:
        """Joint angles for the feet seen from the body over its footholds' plane, each foot kept
        within its legs' reach (the band it stays in reach in where it is): a foot the plan puts
        beyond it (a swing lifted over an obstacle, a foot reaching down) goes as far as it can. A
        foot left beyond the legs' reach across the ground (one that landed early, short of its
        foothold, at the end of its stance) is drawn toward its neutral point until it is in reach:
        it drags, rather than the walk ending."""
        angles = self._reached()
        if angles is None:
            # Its footholds have drifted where no pose of the body reaches them all (footholds
            # misread): it forgets them, takes the ground to be level where the body stands, and
            # steps on from its feet drawn to where they are in reach.
            self._forget_footholds()
            angles = self._reached()
        return angles

    def _reached(self) -> np.ndarray | None:
        """The joint angles of `_angles`, or None if no foot drawn toward its neutral point helps."""
        pose = Command(height=self._now.height + self._body[0], roll=self._now.roll + self._body[1],
                       pitch=self._now.pitch + self._body[2])
        feet = _in_body(self._feet, pose)
        for i in range(len(feet)):
            low, high = self._band_at(i, feet[i, :2])
            feet[i, 2] = min(max(feet[i, 2], self.neutral[i, 2] + low + REACH_MARGIN),
                             self.neutral[i, 2] + high - REACH_MARGIN)
        for pull in np.linspace(0.0, 1.0, 11):
            drawn = feet.copy()
            drawn[:, :2] += pull * (self.neutral[:, :2] - feet[:, :2])
            try:
                angles = body_ik(self.robot, drawn)
            except UnreachableError:
                continue
            if np.all(angles >= self._lower) and np.all(angles <= self._upper):
                return angles
        return None

    def _forget_footholds(self) -> None:
        self._ground_h[:] = 0.0
        self._body[:] = 0.0
        self._height = np.where(self._air, self._lift, 0.0)
        self._plan[:] = self._from[:] = 0.0
        self._top = self._lift.copy()
        self._feet[:, 2] = self.neutral[:, 2] + self._height
        self._feet[:, :2] = self.neutral[:, :2]  # dragged there: the last way out of a misread walk

    # --- its own ----------------------------------------------------------------------------

    def _listening(self) -> np.ndarray:
        """The legs whose femurs it reads every tick: in the air, or reaching for the ground."""
        return self._air | self._seeking

    def _land(self, i: int, felt: bool) -> None:
        """Foot i stands where it is; `felt`: on ground it felt. One that found nothing down to its
        depth limit stands there, and the ground it counts is the one it stood on before (no
        evidence of a hole is not one). A foothold SURPRISE or more above its plan or SURPRISE_BELOW
        below it, or none found, is a surprise: the gait walks as on rough ground for ROUGH_MEMORY."""
        if felt:  # where the foot was when it first felt the push: the reads that confirmed it came later
            self._set_height(i, max(self._height[i], self._pushed_at[i]))
        felt = felt and abs(self._height[i] - self._plane_at(self._feet[i, :2])) <= MAX_STEP
        if felt:
            self._ground_h[i] = self._height[i]
        off = self._height[i] - self._plan[i]
        if not felt or off >= SURPRISE or off <= -SURPRISE_BELOW:
            self._rough = ROUGH_MEMORY
        self._seeking[i] = False
        if self._air[i]:
            self._air[i] = False
            self._landed[i] = True

    def _set_height(self, i: int, h: float) -> None:
        """Foot i at walking-frame height h."""
        self._height[i] = h
        self._feet[i, 2] = self.neutral[i, 2] + h

    def _band_at(self, i: int, xy: np.ndarray) -> tuple[float, float]:
        """The band (below, above its neutral height) foot i stays in reach in at xy (body frame)."""
        step = BAND_GRID[1] - BAND_GRID[0]
        last = len(BAND_GRID) - 1
        a, b = (min(max(round((xy[k] - self.neutral[i, k] - BAND_GRID[0]) / step), 0), last) for k in (0, 1))
        low, high = self._band
        if low[i, a, b] > high[i, a, b]:  # far off its neutral point: the band at its neutral point
            a = b = last // 2
        return float(low[i, a, b]), float(high[i, a, b])

    def _climb_speed(self) -> float:
        """m/s a foot reaches further down, or up to a raised top, at: a full lift over half a swing."""
        return self.params.step_height / (0.5 * (1.0 - self.duty) * self.period)

    def _plane(self) -> tuple[float, float, float]:
        """The plane through the legs' last grounds at their neutral points (least squares): height
        at the body's centre, slope along x and along y."""
        a, b, c = self._plane_fit @ self._ground_h
        return float(a), float(b), float(c)

    def _plane_at(self, xy: np.ndarray) -> float:
        a, b, c = self._plane()
        return a + b * float(xy[0]) + c * float(xy[1])

    def _body_target(self) -> np.ndarray:
        """Height, roll and pitch the body moves to: over the footholds' plane, taller where rough."""
        a, b, c = self._plane()
        xy = self.neutral[:, :2]
        spread = float(np.std(self._ground_h - (a + xy @ np.array([b, c]))))
        taller = TALLER * (1.0 if self._rough > 0.0 else min(1.0, spread / ROUGH))
        roll = max(-MAX_TILT, min(MAX_TILT, TILT_SHARE * math.atan(c)))
        pitch = max(-MAX_TILT, min(MAX_TILT, -TILT_SHARE * math.atan(b)))
        return np.array([a + taller, roll, pitch])

    def _approach_body(self, now: np.ndarray, target: np.ndarray, dt: float) -> np.ndarray:
        return np.array([toward(now[0], target[0], BODY_RATE[0] * dt), toward(now[1], target[1], BODY_RATE[1] * dt),
                         toward(now[2], target[2], BODY_RATE[1] * dt)])


BAND_GRID = np.linspace(-0.1, 0.1, 21)  # m, offsets of a foot from its neutral point the band is worked out at


def _vertical_band(robot: Robot, params: IkParams) -> tuple[np.ndarray, np.ndarray]:
    """Per leg and per cell of BAND_GRID x BAND_GRID (the foot's x and y off its neutral point, body
    frame), how far (m) below and above its neutral height the foot stays in reach within the joint
    limits: (legs, 21, 21) lows and highs, the band the gait keeps the feet in. A cell out of reach
    at the neutral height has an empty band (low > high)."""
    neutral = standing_feet(robot, params.foot_reach, params.stance_height)
    lower = np.array([j.lower for j in robot.joints]).reshape(-1, 3)
    upper = np.array([j.upper for j in robot.joints]).reshape(-1, 3)
    offsets = np.linspace(-0.1, 0.1, 101)  # 2 mm apart
    zero = len(offsets) // 2
    g = len(BAND_GRID)
    low, high = np.full((len(neutral), g, g), 1.0), np.full((len(neutral), g, g), -1.0)
    dx, dy, dz = np.meshgrid(BAND_GRID, BAND_GRID, offsets, indexing="ij")
    for i, foot in enumerate(neutral):
        points = np.stack([foot[0] + dx, foot[1] + dy, foot[2] + dz], axis=-1).reshape(-1, 3)
        angles = leg_ik_many(robot.geometry, robot.legs[i], points)
        inside = np.all((angles >= lower[i]) & (angles <= upper[i]), axis=1).reshape(g, g, len(offsets))
        for a in range(g):
            for b in range(g):
                column = inside[a, b]
                if not column[zero]:
                    continue
                outside = np.flatnonzero(~column)
                below, above = outside[outside < zero], outside[outside > zero]
                low[i, a, b] = offsets[below[-1] + 1] if len(below) else offsets[0]
                high[i, a, b] = offsets[above[0] - 1] if len(above) else offsets[-1]
    return low, high
