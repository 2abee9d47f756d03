"""The CPG's contact reflexes (hexbot.gaits.reflex): what its feet do when the ground is not where the
network puts them, and that the network itself runs as it would without them.

As in test_adaptive_gait.py, a `Ground` stands in for the contact estimate: it feels a foot at or
below the ground under it, every tick. The reflexes on the simulated robot's terrain are measured
by `hexbot experiment --gaits cpg+adaptive` (docs/terrain.md).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from hexbot.command import Command
from hexbot.errors import HexbotError
from hexbot.gaits import FeelingGait, make_gait
from hexbot.gaits.adaptive import DEPTH
from hexbot.gaits.reflex import LIFTED, ReflexCpgGait
from hexbot.kinematics import body_fk
from hexbot.robot import load_robot

ROBOT = load_robot()
DT = 0.02


class Ground:
    """A perfect contact estimate over ground `height[i]` m above the stance level under leg i:
    a foot at or below it is felt; `held(i, gait)` says whether leg i is held back this tick."""

    def __init__(self, gait: ReflexCpgGait, height, held=lambda i, gait: False):
        self.gait, self.height, self.is_held = gait, np.asarray(height, float), held
        n = len(ROBOT.legs)
        self.heard = np.ones(n, bool)
        self.felt = np.zeros(n, bool)
        self.held = np.zeros(n, bool)
        self.residual = np.zeros(n)
        self.threshold = 0.1

    def wanted(self, window, listening):
        return ()

    def tick(self, sent, reads):
        g = self.gait
        self.felt = g._height - g._stance <= self.height + 1e-6
        self.held = np.array([self.is_held(i, g) for i in range(len(self.felt))])


def reflexed(height=(0.0,) * 6, held=lambda i, gait: False) -> ReflexCpgGait:
    gait = make_gait("cpg", ROBOT, adaptive=True)
    gait.sense = Ground(gait, height, held)
    return gait


def walk(gait, ticks: int):
    """The joint angles and the commanded feet of `ticks` walking ticks (and the network's state
    after each, for a reflexed gait)."""
    command = gait.default_command
    gait.start(command)
    angles, states = [], []
    for _ in range(ticks):
        angles.append(gait.step(DT, command))
        if isinstance(gait, ReflexCpgGait):
            gait.feel(angles[-1], ())
            states.append(gait.cpg._state.clone())
        else:
            states.append(gait._state.clone())
    return np.array(angles), states


def test_it_is_a_feeling_gait_made_by_the_cpg_adaptive_setting():
    gait = make_gait("cpg", ROBOT, adaptive=True)
    assert isinstance(gait, ReflexCpgGait) and isinstance(gait, FeelingGait)
    assert gait.period == gait.cpg.period
    # It keeps the network's own cadence, whose swings its reflexes are timed to: the stride limit.
    plain = make_gait("cpg", ROBOT).limits
    assert gait.limits == gait.cpg.limits == plain.one_cadence() and plain.max_speed > 1.5 * gait.limits.max_speed
    gait.start(gait.default_command)
    for _ in range(50):
        gait.step(0.02, Command(vx=1.0))
    assert gait.cpg.cadence == 1.0


def test_without_a_contact_section_it_says_how_to_get_one():
    with pytest.raises(HexbotError, match="hexbot calibrate --contact"):
        make_gait("cpg", dataclasses.replace(ROBOT, contact=None), adaptive=True)


def test_the_network_runs_as_it_would_without_its_reflexes():
    # Rough ground under every foot, a leg held back: the reflexes act, the oscillators do not see it.
    plain_angles, plain_states = walk(make_gait("cpg", ROBOT), 150)
    gait = reflexed(height=(0.03, -1.0, 0.0, 0.02, 0.0, -0.01), held=lambda i, g: i == 3)
    angles, states = walk(gait, 150)
    assert all(torch.equal(a, b) for a, b in zip(states, plain_states))
    assert np.abs(angles - plain_angles).max() > 0.05  # and the reflexes did act


def test_on_flat_ground_felt_where_the_network_lands_it_walks_the_network():
    plain, _ = walk(make_gait("cpg", ROBOT), 150)
    angles, _ = walk(reflexed(), 150)
    plain_feet = np.array([body_fk(ROBOT, a) for a in plain])
    feet = np.array([body_fk(ROBOT, a) for a in angles])
    assert np.abs(feet[..., :2] - plain_feet[..., :2]).max() < 1e-6  # across the ground: the network's
    # Down: a foot the readout puts down waits where it is (up to LIFTED above the stance level) for
    # its landing's push, and stands where it felt it.
    assert np.abs(feet[..., 2] - plain_feet[..., 2]).max() < LIFTED + 0.002


def test_a_foot_that_lands_early_stands_on_what_it_found():
    gait = reflexed(height=(0.03, 0.0, 0.0, 0.0, 0.0, 0.0))
    angles, _ = walk(gait, 150)
    assert gait._ground[0] == pytest.approx(0.03, abs=0.006)
    assert np.abs(gait._ground[1:]).max() < 0.006
    feet = np.array([body_fk(ROBOT, a) for a in angles[-50:]])
    lowest = feet[..., 2].min(axis=0)  # each foot's stance, seen from the body
    assert lowest[0] - np.mean(lowest[1:]) == pytest.approx(0.03, abs=0.008)


def test_a_foot_that_finds_no_ground_reaches_down_toward_its_depth_limit_and_keeps_its_ground():
    gait = reflexed(height=(-1.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    heights = []
    gait.start(gait.default_command)
    for _ in range(150):
        gait.feel(gait.step(DT, gait.default_command), ())
        heights.append(gait._height[0] - gait._stance)
    assert -DEPTH - 1e-9 <= min(heights) < -0.6 * DEPTH  # at a swing's pace, within its stance
    assert gait._ground[0] == 0.0  # no evidence of a hole is not one


def test_a_foot_held_back_in_its_swing_lifts_higher():
    def held_early(i, g):
        return i == 0 and g._air[0] and 0.3 <= g._share()[0] < 0.45

    plain = reflexed()
    gait = reflexed(held=held_early)
    top_plain, top = [], []
    for g, tops in ((plain, top_plain), (gait, top)):
        g.start(g.default_command)
        for _ in range(100):
            g.feel(g.step(DT, g.default_command), ())
            tops.append(g._height[0] - g._body)
    assert max(top) - max(top_plain) > 0.8 * gait.step_height
