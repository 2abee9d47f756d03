"""Contact reflexes on the CPG's readout: the CPG gait with feet that feel for the ground.

The network runs as it always does: its oscillators, their state and its normalization layer are
not touched, so its guarantee (no stable fixed point, hexbot.gaits.cpg) holds whatever the
reflexes do. After it, each tick, its joint angles are turned into feet (forward kinematics), each
foot's height is changed by what its femur felt (hexbot.contact), and the feet are turned back into
joint angles. Only heights change: where a foot goes across the ground is the network's.

What each leg does is read off the readout: its foot's lift above the stance level (the IK gait's,
which the network imitates: within 2 mm of it in stance, up to 2.6 cm in a swing). A foot lifted
more than LIFTED is swinging, and its share of its swing is counted in the ticks its last swing
took (SWING_TICKS before it has swung once). The reflexes, with the adaptive IK gait's shares of a
swing and thresholds (hexbot.gaits.adaptive), are three:

- elevator: a swinging foot from IGNORE_AT_LIFT of its swing on that is held back (HELD_READS
  reads in a row), or pushed up before OBSTACLE_UNTIL (OBSTACLE_READS), lifts `step_height`
  higher, up to MAX_EXTRA_LIFTS times a swing; the extra lift is whole to the swing's middle (or to
  where it was met, if later) and gone at its end;
- landing: a foot in its touchdown window (from LAND_FROM of its swing on) that feels the ground
  (LAND_READS) stays at that height until it lifts again, unless that is within NEAR_PLAN of where
  it planned to land: then it goes on down with the readout; the ground it stands on (its height above the stance level) is
  where its next swing starts and ends;
- searching: a foot down on the readout that has felt nothing for SEEK_DELAY ticks reaches
  further down at a swing's pace, up to DEPTH below where it planned to land, taking half the
  push for the ground (hexbot.contact.SEEK_SHARE); one that finds nothing keeps the ground it
  stood on before.

A surprise (a foothold SURPRISE off the ground it stood on before, an obstacle, no ground found)
makes it walk as on rough ground for ROUGH_MEMORY: the readout's swings ROUGH_LIFT times as high.
The body is the network's: nothing levels it over its footholds (the adaptive IK gait does).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hexbot.command import Command
from hexbot.contact import ContactSense, in_a_row, judged, pushed
from hexbot.errors import HexbotError, UnreachableError
from hexbot.gaits.adaptive import (BODY_RATE, DEPTH, HELD_READS, IGNORE_AT_LIFT, LAND_FROM, LAND_READS,
                                   MAX_EXTRA_LIFTS, NEAR_PLAN, OBSTACLE_READS, OBSTACLE_UNTIL, ROUGH_LIFT, ROUGH_MEMORY,
                                   SEEK_DELAY, SURPRISE, TALLER)
from hexbot.gaits.ik import PATTERNS, IkParams, toward
from hexbot.hardware import JointRead
from hexbot.kinematics import body_fk, leg_ik
from hexbot.robot import Robot, UnloadedLoad

LIFTED = 0.005  # m above the stance level from which the readout's foot is swinging
SWING_TICKS = 20  # ticks a swing of the shipped network lifts above LIFTED, at 50 Hz


class ReflexCpgGait:
    """The CPG gait `cpg` (hexbot.gaits.cpg_model.CpgGait) with contact reflexes on its readout
    (see the module doc); a FeelingGait."""

    def __init__(self, cpg, robot: Robot, params: IkParams = IkParams(), unloaded: UnloadedLoad | None = None):
        unloaded = unloaded or robot.contact
        if unloaded is None:
            raise HexbotError(f"{robot.source} has no [contact] section: the CPG's reflexes need the femurs' load "
                              "in the air; put the robot on a stand and run 'hexbot calibrate --contact' "
                              "(docs/terrain.md)")
        self.cpg = cpg
        self.robot = robot
        self.sense = ContactSense(robot, unloaded)
        self.joint_names = cpg.joint_names
        self.period = cpg.period
        # The network keeps its own cadence, as the adaptive IK gait does: the reflexes are timed to
        # its swings there (SWING_TICKS), and stepping faster it lowers them. The gait clips every
        # command to its limits, so its limits are the stride limit.
        if cpg.limits is not None:
            cpg.limits = cpg.limits.one_cadence()
        self.limits = cpg.limits
        self.default_command = cpg.default_command
        self.step_height = params.step_height
        self._stance = -params.stance_height  # the readout's stance level, body frame
        self._lower = np.array([j.lower for j in robot.joints]).reshape(-1, 3) - 1e-9
        self._upper = np.array([j.upper for j in robot.joints]).reshape(-1, 3) + 1e-9
        # m/s a foot reaches down, or up to a raised swing, at: a full lift over half a swing of the
        # tripod the network imitates.
        self._pace = params.step_height / (0.5 * (1.0 - PATTERNS["tripod"].duty) * cpg.period)

    # --- the Gait protocol ------------------------------------------------------------------

    def start(self, command: Command) -> np.ndarray:
        n = len(self.robot.legs)
        self._ground = np.zeros(n)  # the ground each leg stood on last, above the stance level
        self._held_at = np.full(n, np.nan)  # the height a landed foot stays at until it lifts (NaN: not landed)
        self._swung = np.zeros(n, int)  # ticks of the current swing
        self._swing_ticks = np.full(n, SWING_TICKS)  # ticks its last swing took
        self._extra = np.zeros(n)  # m the current swing lifts higher (elevator)
        self._fade_from = np.full(n, 0.5)  # the share of its swing from which the extra lift fades
        self._seeking = np.zeros(n, bool)  # down on the readout, unfelt: reaching for the ground
        self._waited = np.zeros(n, int)
        self._pushes = np.zeros(n, int)  # reads in a row that felt a push
        self._pushed_at = np.zeros(n)  # the foot's height at the first of them
        self._on_plan = np.zeros(n, bool)  # felt the ground about where it planned, before the readout put it down
        self._holds = np.zeros(n, int)  # reads in a row that found the leg held back
        self._rough = 0.0  # s it walks as on rough ground yet
        self._body = 0.0  # m the body stands above the stance level: its footholds' mean ground, approached
        self._felt: tuple[bool | None, ...] = (None,) * n  # what this tick's reads felt (felt())
        network = self.cpg.start(command)
        readout = body_fk(self.robot, network)
        self._lift = readout[:, 2] - self._stance
        self._air = self._lift > LIFTED
        self._height = readout[:, 2].copy()  # each foot's height, the stance level's frame
        return self._angles(network, readout, self._height)

    def step(self, dt: float, command: Command) -> np.ndarray:
        self._rough = max(0.0, self._rough - dt)
        network = self.cpg.step(dt, command)
        readout = body_fk(self.robot, network)
        before = self._lift
        self._lift = readout[:, 2] - self._stance
        lifting = (self._lift > LIFTED) & ~self._air
        self._lift_off(np.flatnonzero(lifting))
        touching = (self._lift <= LIFTED) & self._air
        self._swing_ticks = np.where(touching, np.maximum(self._swung, 1), self._swing_ticks)
        self._air = self._lift > LIFTED
        self._swung = np.where(self._air, self._swung + 1, 0)
        share = self._share()
        for i in np.flatnonzero(touching & self._on_plan):  # felt about here already
            self._land(i, felt=True)
        self._seeking |= touching & np.isnan(self._held_at)  # down on the readout, felt nothing yet
        self._waited[touching] = 0
        gain = ROUGH_LIFT if self._rough > 0.0 else 1.0
        extra = self._extra * np.clip((1.0 - share) / (1.0 - self._fade_from), 0.0, 1.0)
        target = self._stance + self._ground + np.where(self._air, gain * self._lift + extra, 0.0)
        target = np.where(np.isnan(self._held_at), target, self._held_at)
        own = np.abs(gain * (self._lift - before))  # the readout's own motion this tick, followed as it goes
        for i in range(len(target)):
            if self._seeking[i]:
                self._waited[i] += 1
                if self._waited[i] > SEEK_DELAY:
                    deepest = self._stance + self._ground[i] - DEPTH
                    target[i] = max(deepest, self._height[i] - self._pace * dt)
                    if self._height[i] <= deepest + 1e-9:
                        self._land(i, felt=False)
                else:  # it waits where it is, up to LIFTED above its plan, for the push of its landing
                    target[i] = self._height[i]
            self._height[i] = toward(self._height[i], target[i], own[i] + 2.0 * self._pace * dt)
        # The body keeps its height over its footholds (their mean ground): the network's stance
        # height above the ground it walks on, rather than a drift of every foot's small misreads.
        taller = TALLER if self._rough > 0.0 else 0.0
        self._body = toward(self._body, float(np.mean(self._ground)) + taller, BODY_RATE[0] * dt)
        return self._angles(network, readout, self._height - self._body)

    def wanted_reads(self) -> tuple[int, ...]:
        """The femurs of the legs it listens to, those in their touchdown window first."""
        return self.sense.wanted(self._touchdown_window(), self._listening())

    def feel(self, sent: np.ndarray, reads: Sequence[JointRead]) -> None:
        self.sense.tick(sent, reads)
        window = self._touchdown_window()  # as the reads came, before any foot lands on them
        heard = self.sense.heard & self._listening()
        push = pushed(self.sense, self._seeking)
        self._felt = judged(self.sense.heard, window, push)
        self._pushes = in_a_row(self._pushes, heard, push)
        self._pushed_at = np.where(heard & push & (self._pushes == 1), self._height, self._pushed_at)
        self._holds = in_a_row(self._holds, heard, self.sense.held)
        share = self._share()
        swinging = self._air & np.isnan(self._held_at) & (share >= IGNORE_AT_LIFT)  # off the ground it left
        rising = swinging & (share < OBSTACLE_UNTIL)
        planned = self._stance + self._ground
        for i in np.flatnonzero(heard):
            if self._pushes[i] >= LAND_READS and window[i]:
                if self._air[i] and self._pushed_at[i] - planned[i] < NEAR_PLAN:
                    self._on_plan[i] = True  # down about where it planned, before the readout's time
                else:
                    self._land(i, felt=True)
            elif swinging[i] and (self._holds[i] >= HELD_READS or (rising[i] and self._pushes[i] >= OBSTACLE_READS)):
                self._met(i)

    def felt(self) -> tuple[bool | None, ...]:
        """What this tick's reads felt of each foot in its touchdown window, as the reflexes take it
        (hexbot.contact.pushed, judged)."""
        return self._felt

    # --- its own ----------------------------------------------------------------------------

    def _listening(self) -> np.ndarray:
        """The legs whose femurs it reads every tick: swinging, or reaching for the ground."""
        return (self._air & np.isnan(self._held_at)) | self._seeking

    def _share(self) -> np.ndarray:
        """Each leg's share of its swing (meaningful for the legs in the air)."""
        return self._swung / self._swing_ticks

    def _touchdown_window(self) -> np.ndarray:
        """The legs coming down from LAND_FROM of their swing on, or reaching for the ground."""
        return (self._air & (self._share() >= LAND_FROM) & np.isnan(self._held_at)) | self._seeking

    def _lift_off(self, legs: np.ndarray) -> None:
        for i in legs:
            self._held_at[i] = np.nan
            self._seeking[i] = self._on_plan[i] = False
            self._extra[i], self._fade_from[i] = 0.0, 0.5
            self._pushes[i] = self._holds[i] = 0

    def _met(self, i: int) -> None:
        """Swinging foot i met something on its way up: it lifts step_height higher, and the gait
        walks as on rough ground for a while."""
        if self._extra[i] < MAX_EXTRA_LIFTS * self.step_height - 1e-9:
            self._extra[i] += self.step_height
            self._fade_from[i] = min(max(0.5, self._share()[i]), 0.9)
        self._rough = ROUGH_MEMORY
        self._pushes[i] = self._holds[i] = 0

    def _land(self, i: int, felt: bool) -> None:
        """Foot i stands where it is until it lifts again; a foothold SURPRISE off the ground it
        stood on before, or none found, is a surprise."""
        before = self._ground[i]
        if felt:  # where the foot was when it first felt the push: the reads that confirmed it came later
            self._height[i] = max(self._height[i], self._pushed_at[i])
        self._held_at[i] = self._height[i]
        ground = self._height[i] - self._stance
        if not felt or abs(ground - before) >= SURPRISE:
            self._rough = ROUGH_MEMORY
        if felt:
            self._ground[i] = ground
        self._seeking[i] = self._on_plan[i] = False

    def _angles(self, network: np.ndarray, readout: np.ndarray, heights: np.ndarray) -> np.ndarray:
        """The network's joint angles with the feet at `heights`; a leg that cannot reach its
        height within its joint limits keeps the network's angles."""
        angles = network.copy()
        for i, leg in enumerate(self.robot.legs):
            if abs(heights[i] - readout[i, 2]) < 1e-9:
                continue
            try:
                solved = leg_ik(self.robot.geometry, leg, (readout[i, 0], readout[i, 1], heights[i]))
            except UnreachableError:
                solved = None
            if solved is not None and np.all(solved >= self._lower[i]) and np.all(solved <= self._upper[i]):
                angles[3 * i:3 * i + 3] = solved
        return angles
