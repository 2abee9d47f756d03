"""The adaptive IK gait: what its feet do when the ground is not where the IK gait plans it.

The servos are left out here: a `Ground` stands in for the contact estimate and feels a foot
that is at or below the ground under it, so that each rule of the gait is checked on its own.
What the servos really tell is in test_contact.py, the gait on the simulated robot's terrain in
test_terrain_walks.py.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hexbot.command import Command
from hexbot.errors import HexbotError
from hexbot.gaits import FeelingGait, make_gait
from hexbot.gaits.adaptive import DEPTH, MAX_EXTRA_LIFTS, AdaptiveIkGait
from hexbot.gaits.ik import IkGait
from hexbot.robot import load_robot

ROBOT = load_robot()
DT = 0.02


class Ground:
    """The contact estimate of a world whose ground under leg i is at `height(i, x)` (walking frame,
    x along the walk from where the body started): a foot at or below it is felt, every tick, as a
    perfect estimate would (a heightfield: it has no faces to hold a foot back). The body is taken
    to travel what the gait commands."""

    def __init__(self, gait: AdaptiveIkGait, height):
        self.gait, self.height = gait, height
        n = len(ROBOT.legs)
        self.felt = np.zeros(n, bool)
        self.held = np.zeros(n, bool)
        self.heard = np.ones(n, bool)
        self.residual = np.zeros(n)
        self.threshold = 0.1
        self.travelled = 0.0

    def wanted(self, window, listening):
        return ()

    def tick(self, sent, reads):
        g = self.gait
        self.travelled += g.following.vx * DT
        x = g._feet[:, 0] + self.travelled
        ground = np.array([self.height(i, x[i]) for i in range(len(self.felt))])
        self.felt = g._height <= ground + 1e-6


def walk(gait: AdaptiveIkGait, ticks: int, command: Command | None = None) -> list[np.ndarray]:
    command = command or gait.default_command
    angles = []
    for _ in range(ticks):
        angles.append(gait.step(DT, command))
        gait.feel(angles[-1], ())
    return angles


def walk_watching(gait: AdaptiveIkGait, ticks: int, watch) -> list:
    """What `watch(gait)` says after each of `ticks` steps."""
    seen = []
    for _ in range(ticks):
        gait.feel(gait.step(DT, gait.default_command), ())
        seen.append(watch(gait))
    return seen


def adaptive(height=lambda i, x: 0.0) -> AdaptiveIkGait:
    gait = AdaptiveIkGait(ROBOT)
    gait.sense = Ground(gait, height)
    gait.start(gait.default_command)
    return gait


def test_it_is_a_feeling_gait_made_by_the_ik_setting():
    gait = make_gait("ik", ROBOT, adaptive=True)
    assert isinstance(gait, AdaptiveIkGait) and isinstance(gait, FeelingGait)
    assert not isinstance(make_gait("ik", ROBOT), FeelingGait)
    # It keeps its own cadence, where the swings lift their whole height: the stride limit.
    assert gait.limits == IkGait(ROBOT).limits.one_cadence()
    gait.start(gait.default_command)
    for _ in range(50):
        gait.step(0.02, Command(vx=1.0))
    assert gait.cadence == 1.0 and gait.following.vx == pytest.approx(gait.limits.max_speed)


def test_without_a_contact_section_it_says_how_to_get_one():
    robot = dataclasses.replace(ROBOT, contact=None)
    with pytest.raises(HexbotError, match="no \\[contact\\] section.*hexbot calibrate --contact"):
        AdaptiveIkGait(robot)


def test_on_flat_ground_felt_where_planned_it_walks_the_ik_gait():
    gait, reference = adaptive(), IkGait(ROBOT)
    reference.start(reference.default_command)
    ours = walk(gait, 150)
    theirs = [reference.step(DT, reference.default_command) for _ in range(150)]
    np.testing.assert_allclose(ours, theirs, atol=1e-9)
    assert np.allclose(gait._ground_h, 0.0) and np.allclose(gait._body, 0.0)


def test_it_reads_the_femurs_of_the_legs_in_the_air():
    gait = AdaptiveIkGait(ROBOT)
    gait.start(gait.default_command)
    gait.step(DT, gait.default_command)
    femurs = [ROBOT.joints[ROBOT.joint_names.index(f"{leg.name}.femur")].servo_id for leg in ROBOT.legs]
    assert gait.wanted_reads() == tuple(f for f, up in zip(femurs, ~gait.down) if up)


def test_a_foot_that_lands_early_stops_there_and_the_body_rises_over_it():
    front = ROBOT.legs.index(ROBOT.leg("front_left"))
    gait = adaptive(lambda i, x: 0.02 if i == front and x > 0.33 else 0.0)  # a block under its first foothold
    walk(gait, 120)
    assert gait._ground_h[front] == pytest.approx(0.02, abs=0.01)  # it stood on the block, two reads' descent below its top
    assert np.allclose(np.delete(gait._ground_h, front), 0.0, atol=0.004)  # within a tick's descent
    assert gait._body[0] > 0.0  # the body over the footholds' plane, higher


def test_a_foot_that_finds_no_ground_reaches_down_to_its_depth_limit():
    gait = adaptive(lambda i, x: -0.025 if i == 1 else 0.0)
    walk(gait, 60)
    assert gait._ground_h[1] == pytest.approx(-0.025, abs=0.004)
    nothing = adaptive(lambda i, x: -1.0 if i == 1 else 0.0)
    lowest = min(walk_watching(nothing, 45, lambda g: g._height[1]))
    assert -DEPTH - 1e-9 <= lowest < -0.05  # it reached far down, no further than its limit...
    assert nothing._ground_h[1] == 0.0  # ...but no evidence of a hole is not one: the body stays over its ground


def test_a_foot_that_meets_something_on_its_way_up_lifts_higher():
    gait = adaptive()
    tops = []
    walk(gait, 30)  # into the second tripod's swing
    leg = int(np.flatnonzero(gait._air)[0])
    top = gait._top[leg]
    # Something right under it, in its way up, and only in its.
    gait.sense.height = lambda i, x: gait._height[leg] + 0.002 if i == leg else 0.0
    gait._progress[leg] = 0.3  # on its way up
    gait.feel(np.zeros(18), ())
    assert gait._top[leg] == top  # one push alone may be a gear's play crossed
    gait.feel(np.zeros(18), ())
    tops.append(gait._top[leg])
    assert tops[0] == pytest.approx(top + gait.params.step_height)
    for _ in range(2 * MAX_EXTRA_LIFTS + 2):
        gait.feel(np.zeros(18), ())
    assert gait._top[leg] == pytest.approx(top + MAX_EXTRA_LIFTS * gait.params.step_height)


def test_a_foot_held_back_draws_back_and_rises_at_its_place_before_it_goes_on():
    gait = adaptive()
    walk(gait, 30)
    leg = int(np.flatnonzero(gait._air)[0])
    gait._progress[leg] = 0.3
    before = gait._feet[leg, :2].copy()
    gait.sense.held = np.zeros(len(ROBOT.legs), bool)
    gait.sense.held[leg] = True
    gait.sense.height = lambda i, x: -1.0  # nothing under it: only held back
    for _ in range(3):
        gait.feel(np.zeros(18), ())
    assert gait._rising[leg] and gait._top[leg] > gait.params.step_height
    assert np.hypot(*(gait._feet[leg, :2] - before)) == pytest.approx(0.02, abs=1e-6)  # drawn back along its swing
    gait.sense.held[:] = False
    xy = gait._feet[leg, :2].copy()
    gait.step(DT, gait.default_command)
    assert np.allclose(gait._feet[leg, :2], xy)  # up first, at its place
    assert gait._height[leg] > 0.0
