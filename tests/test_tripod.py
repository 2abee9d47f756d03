"""The IK tripod gait: foot paths, phase relations, joint limits, parameters and the gait registry."""

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest

from hexbot.errors import HexbotError, UnreachableError
from hexbot.gaits import GAITS, Gait, make_gait
from hexbot.gaits.tripod import TripodGait, TripodParams
from hexbot.kinematics import body_ik
from hexbot.robot import load_robot

ROBOT = load_robot()
NAMES = [leg.name for leg in ROBOT.legs]
TRIPOD_A = [NAMES.index(n) for n in ("front_left", "middle_right", "rear_left")]
TRIPOD_B = [NAMES.index(n) for n in ("front_right", "middle_left", "rear_right")]

# The properties of the foot paths hold for any parameters, so check a second, different set too.
GAITS_UNDER_TEST = [
    TripodGait(ROBOT),
    TripodGait(ROBOT, TripodParams(step_length=0.05, step_height=0.02, period=1.3, stance_height=0.09, foot_reach=0.14)),
]
gaits = pytest.mark.parametrize("gait", GAITS_UNDER_TEST, ids=["default", "custom"])


def offsets(gait, t):
    """Every foot's displacement from its neutral point at time t, (6, 3)."""
    return gait.feet(t) - gait.neutral


def cycle_times(gait, n=200, start=0.0, stop=1.0):
    """n times spread over [start, stop) of a period, each in the middle of its slot, so never
    exactly at a lift-off or touch-down."""
    return (start + (stop - start) * (np.arange(n) + 0.5) / n) * gait.period


def on_ground(gait, t):
    """Which feet are on the ground (z = -stance_height) at time t, (6,) bool."""
    return np.isclose(gait.feet(t)[:, 2], -gait.params.stance_height, rtol=0, atol=1e-12)


# --- phase relations -----------------------------------------------------------------------

@gaits
def test_legs_of_one_tripod_move_identically_about_their_neutral_points(gait):
    for t in cycle_times(gait):
        d = offsets(gait, t)
        for tripod in (TRIPOD_A, TRIPOD_B):
            np.testing.assert_allclose(d[tripod], np.broadcast_to(d[tripod[0]], (3, 3)), atol=1e-12)


@gaits
def test_the_second_tripod_repeats_the_first_half_a_period_later(gait):
    for t in cycle_times(gait):
        np.testing.assert_allclose(offsets(gait, t + gait.period / 2)[TRIPOD_A], offsets(gait, t)[TRIPOD_B], atol=1e-12)


@gaits
def test_exactly_one_tripod_is_on_the_ground_and_the_first_supports_first(gait):
    for t in cycle_times(gait):
        ground = on_ground(gait, t)
        first_half = (t % gait.period) < gait.period / 2
        stance, swing = (TRIPOD_A, TRIPOD_B) if first_half else (TRIPOD_B, TRIPOD_A)
        assert ground[stance].all() and not ground[swing].any(), f"t = {t:.4f} s"


@gaits
def test_one_tripod_touches_down_in_front_as_the_other_lifts_off_behind(gait):
    half = gait.params.step_length / 2
    for t, a_x, b_x in ((0.0, half, -half), (gait.period / 2, -half, half)):
        assert on_ground(gait, t).all()
        np.testing.assert_allclose(offsets(gait, t)[TRIPOD_A, 0], a_x, atol=1e-12)
        np.testing.assert_allclose(offsets(gait, t)[TRIPOD_B, 0], b_x, atol=1e-12)


@gaits
def test_the_gait_repeats_every_period(gait):
    for t in cycle_times(gait, n=50, start=-1.0, stop=1.0):
        for k in (1, 3):
            np.testing.assert_allclose(gait.feet(t + k * gait.period), gait.feet(t), atol=1e-12)


# --- the foot path of one leg --------------------------------------------------------------

def velocity(gait, t, dt=1e-4):
    return (gait.feet(t + dt) - gait.feet(t - dt)) / (2 * dt)


@gaits
def test_stance_feet_move_straight_backward_at_the_gait_speed_on_the_ground(gait):
    stance_times = cycle_times(gait, stop=0.5)  # tripod A supports the body in the first half
    start = gait.feet(0.0)[TRIPOD_A]
    for t in stance_times:
        np.testing.assert_allclose(velocity(gait, t)[TRIPOD_A], [[-gait.params.speed, 0.0, 0.0]] * 3, atol=1e-9)
        feet = gait.feet(t)[TRIPOD_A]
        np.testing.assert_array_equal(feet[:, 1:], start[:, 1:])  # y and z do not move at all


@gaits
def test_a_stance_covers_one_step_length_in_half_a_period(gait):
    travelled = gait.feet(0.0)[TRIPOD_A, 0] - gait.feet(gait.period / 2 - 1e-12)[TRIPOD_A, 0]
    np.testing.assert_allclose(travelled, gait.params.step_length, atol=1e-9)
    assert gait.params.speed == pytest.approx(gait.params.step_length / (gait.period / 2))


@gaits
def test_swing_feet_move_straight_forward_at_the_gait_speed(gait):
    for t in cycle_times(gait, start=0.5):
        v = velocity(gait, t)[TRIPOD_A]
        np.testing.assert_allclose(v[:, :2], [[gait.params.speed, 0.0]] * 3, atol=1e-9)


@gaits
def test_swing_height_is_a_triangle_peaking_at_step_height_at_mid_swing(gait):
    h, ground = gait.params.step_height, -gait.params.stance_height
    swing = np.linspace(0.0, 1.0, 101)  # 0 at lift-off, 1 at touch-down
    heights = np.array([gait.feet((0.5 + 0.5 * s) * gait.period)[TRIPOD_A[0], 2] - ground for s in swing])
    np.testing.assert_allclose(heights, h * (1 - np.abs(2 * swing - 1)), atol=1e-12)
    assert heights[50] == pytest.approx(h, abs=1e-12) and heights.max() == pytest.approx(h, abs=1e-12)


# --- joint angles --------------------------------------------------------------------------

@gaits
def test_every_pose_over_a_cycle_is_reachable_and_within_the_joint_limits(gait):
    lower = np.array([j.lower for j in ROBOT.joints])
    upper = np.array([j.upper for j in ROBOT.joints])
    for t in np.linspace(0.0, gait.period, 1001):  # about 1 ms apart, lift-off and touch-down included
        angles = gait.angles(t)  # raises UnreachableError if a foot target is out of reach
        outside = (angles < lower) | (angles > upper)
        assert not outside.any(), f"t = {t:.4f} s: {[ROBOT.joint_names[i] for i in np.flatnonzero(outside)]}"


def test_angles_are_body_ik_of_the_feet_in_canonical_order():
    gait = GAITS_UNDER_TEST[0]
    assert gait.joint_names == ROBOT.joint_names
    angles = gait.angles(0.3)
    assert angles.shape == (18,) and angles.dtype == np.float64
    np.testing.assert_array_equal(angles, body_ik(ROBOT, gait.feet(0.3)))


# --- parameters ----------------------------------------------------------------------------

def test_default_parameters():
    p = TripodParams()
    assert (p.step_length, p.step_height, p.period, p.stance_height, p.foot_reach) == (0.08, 0.03, 0.94, 0.10, 0.13)
    assert p.speed == pytest.approx(0.08 / 0.47)


@pytest.mark.parametrize("field", [f.name for f in dataclasses.fields(TripodParams)])
@pytest.mark.parametrize("value", [0.0, -0.05, math.nan, math.inf, True, "0.1"])
def test_each_parameter_must_be_a_positive_number(field, value):
    with pytest.raises(HexbotError, match=rf"^tripod gait: {field} must be a positive number, got "):
        TripodParams(**{field: value})


def test_step_height_must_be_below_stance_height():
    with pytest.raises(HexbotError, match=r"^tripod gait: step_height \(0\.1 m\) must be below stance_height \(0\.1 m\)"):
        TripodParams(step_height=0.1, stance_height=0.1)


def test_the_gait_needs_the_six_tripod_legs():
    five_legs = dataclasses.replace(ROBOT, legs=ROBOT.legs[:5])
    with pytest.raises(HexbotError, match=r"the tripod gait needs exactly the legs .*'phantomx' .* lacks rear_right$"):
        TripodGait(five_legs)
    extra = dataclasses.replace(ROBOT, legs=ROBOT.legs + (dataclasses.replace(ROBOT.legs[0], name="tail"),))
    with pytest.raises(HexbotError, match=r"has legs it cannot move: tail$"):
        TripodGait(extra)


# --- the gait registry ---------------------------------------------------------------------

def test_make_gait_ik_builds_the_tripod_with_the_given_settings():
    gait = make_gait("ik", ROBOT, step_length=0.06, period=1.0)
    assert isinstance(gait, TripodGait) and isinstance(gait, Gait)
    assert gait.params == TripodParams(step_length=0.06, period=1.0)
    assert "ik" in GAITS


def test_make_gait_rejects_an_unknown_name_or_setting():
    with pytest.raises(HexbotError, match=r"^unknown gait 'x'; choose one of: ik, cpg$"):
        make_gait("x", ROBOT)
    with pytest.raises(HexbotError, match=r"^gait 'ik' has no setting 'step_lenght'; its settings are: step_length, "):
        make_gait("ik", ROBOT, step_lenght=0.05)


def test_running_the_ik_gait_imports_neither_torch_nor_opencv():
    # A fresh interpreter: this test process may have imported them for other tests.
    code = ("import sys; from hexbot.robot import load_robot; from hexbot.gaits import make_gait; "
            "make_gait('ik', load_robot()).angles(0.1); "
            "print(sorted(m for m in ('torch', 'cv2') if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert result.stdout.strip() == "[]"


def test_settings_that_leave_the_workspace_fail_at_construction():
    robot = load_robot()
    with pytest.raises(UnreachableError):
        TripodGait(robot, TripodParams(step_length=0.3))
    with pytest.raises(HexbotError, match=r"tibia would reach .* outside its limits"):
        TripodGait(robot, TripodParams(foot_reach=0.06, stance_height=0.07, step_length=0.005, step_height=0.002))
