"""The IK gait: at its default command the tripod gait hexbot always walked; under other commands
feet that move with the ground, steps that follow the command, standing and starting again,
limits, and the gait registry."""

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from hexbot.command import STAND, Command, CommandLimits
from hexbot.errors import HexbotError
from hexbot.gaits import GAITS, Gait, make_gait, play
from hexbot.gaits.ik import PATTERNS, SWING_SPEED_SHARE, IkGait, IkParams
from hexbot.kinematics import body_fk, body_ik, standing_feet
from hexbot.robot import load_robot
from hexbot.safety import SafetyFilter

ROBOT = load_robot()
NAMES = [leg.name for leg in ROBOT.legs]
TRIPOD_A = [NAMES.index(n) for n in ("front_left", "middle_right", "rear_left")]
LOWER = np.array([j.lower for j in ROBOT.joints])
UPPER = np.array([j.upper for j in ROBOT.joints])
CUSTOM = IkParams(step_length=0.05, step_height=0.02, period=1.3, stance_height=0.09, foot_reach=0.14)
FEET_DOWN = {"tripod": 3, "ripple": 4, "wave": 5}  # at least, at every instant


def reference_feet(params: IkParams, t: float) -> np.ndarray:
    """The tripod gait as hexbot walked it before it could be steered, in closed form: each foot
    straight back on the ground over the first half of its cycle, straight forward on a triangle
    of step_height over the second, the second tripod half a period behind the first."""
    feet = standing_feet(ROBOT, params.foot_reach, params.stance_height)
    half, period = params.step_length / 2, params.period
    for i, name in enumerate(NAMES):
        phase = (t / period - (0.0 if i in TRIPOD_A else 0.5)) % 1.0
        if phase < 0.5:
            feet[i, 0] += half - params.step_length * phase / 0.5
        else:
            swing = (phase - 0.5) / 0.5
            feet[i, 0] += -half + params.step_length * swing
            feet[i, 2] += params.step_height * (1.0 - abs(2.0 * swing - 1.0))
    return feet


def walk(gait: IkGait, script, dt=0.02):
    """Step the gait through (command, seconds) pairs from standing; the angles (ticks, 18), the
    feet (ticks, n, 3) at the nominal pose, which feet were down (ticks, n)."""
    angles, feet, down = [gait.start(STAND)], [gait.feet], [gait.down]
    for command, seconds in script:
        for _ in range(int(round(seconds / dt))):
            angles.append(gait.step(dt, command))
            feet.append(gait.feet)
            down.append(gait.down)
    return np.array(angles), np.array(feet), np.array(down)


# --- the default command: the gait the shipped CPG was trained on ---------------------------

@pytest.mark.parametrize("params", [IkParams(), CUSTOM], ids=["default", "custom"])
@pytest.mark.parametrize("dt", [0.02, 0.002, 1 / 137])  # the run's 50 Hz, the training set's grid, neither
def test_the_default_command_walks_the_tripod_gait_as_before(params, dt):
    gait = IkGait(ROBOT, params)
    command = gait.default_command
    assert command == Command(vx=params.step_length / (params.period / 2) / ROBOT.stride_gain)
    ticks = int(5 * gait.period / dt)
    angles = play(gait, command, dt, ticks)
    expected = np.array([body_ik(ROBOT, reference_feet(params, k * dt)) for k in range(ticks)])
    np.testing.assert_allclose(angles, expected, rtol=0, atol=1e-9)


def test_default_parameters():
    p = IkParams()
    assert (p.pattern, p.step_length, p.step_height, p.period, p.stance_height, p.foot_reach) == (
        "tripod", 0.08, 0.03, 0.94, 0.10, 0.13)
    assert p.speed == pytest.approx(0.08 / 0.47)
    assert IkGait(ROBOT).limits.load(p.default_command(ROBOT)) <= 1.0  # what `hexbot run` walks is within the limits


# --- under a command ----------------------------------------------------------------------------

def ground_velocity(command: Command, xy: np.ndarray) -> np.ndarray:
    """How a planted foot at xy moves in the body frame under the twist: -(v + w x p), the
    stance lengthened by the robot's stride gain."""
    return ROBOT.stride_gain * np.array([-command.vx + command.wz * xy[1], -command.vy - command.wz * xy[0]])


@pytest.mark.parametrize("command", [Command(vx=0.1), Command(vy=-0.05), Command(wz=0.3),
                                     Command(vx=0.1, wz=0.3), Command(vx=-0.08, vy=0.04, wz=-0.2)],
                         ids=["forward", "right", "turn", "arc", "mixed"])
def test_stance_feet_move_with_the_ground_under_the_twist(command):
    gait = IkGait(ROBOT)
    dt = 0.02
    _, feet, down = walk(gait, [(command, 6.0)], dt)
    assert gait.following == command  # it has reached the command by then
    moved = 0
    for k in range(100, len(feet) - 1):  # after the acceleration (one stance)
        for i in np.flatnonzero(down[k] & down[k + 1]):
            velocity = (feet[k + 1, i, :2] - feet[k, i, :2]) / dt
            # Turning, the tick's motion is an arc; its chord differs from the velocity by O(w dt).
            np.testing.assert_allclose(velocity, ground_velocity(command, 0.5 * (feet[k, i, :2] + feet[k + 1, i, :2])),
                                       atol=1e-3)
            assert feet[k + 1, i, 2] == feet[k, i, 2]  # on the ground, at the ground's height
            moved += 1
    assert moved > 400  # 200 ticks, three feet or more down at each


@pytest.mark.parametrize("pattern", list(PATTERNS))
def test_a_zero_command_settles_into_standing_with_every_foot_down(pattern):
    gait = IkGait(ROBOT, IkParams(pattern=pattern))
    limits = gait.limits
    angles, feet, down = walk(gait, [(Command(vx=0.8 * limits.max_speed, wz=0.3 * limits.max_turn), 4.0),
                                     (STAND, 3 * gait.period)])
    assert gait.standing and down[-1].all()
    np.testing.assert_allclose(feet[-1], gait.neutral, atol=1e-4)  # on its neutral point, to 0.1 mm
    # Once standing, nothing moves: no leg left in the air, no step in place.
    moving = np.flatnonzero(np.any(np.abs(angles - angles[-1]) > 1e-12, axis=1))
    settled = moving[-1] + 1
    assert len(angles) - settled > 10 and np.all(down[settled:])


@pytest.mark.parametrize("pattern", list(PATTERNS))
def test_the_robot_stands_within_the_settle_time_of_a_stop_whenever_it_comes(pattern):
    gait = IkGait(ROBOT, IkParams(pattern=pattern))
    limits = gait.limits
    rng = np.random.default_rng(7)
    dt = 0.02
    for _ in range(12):
        walking = Command(vx=rng.uniform(-1, 1) * limits.max_speed, vy=rng.uniform(-0.5, 0.5) * limits.max_sideways,
                          wz=rng.uniform(-0.5, 0.5) * limits.max_turn)
        walk(gait, [(walking, rng.uniform(0.3, 3.0))], dt)  # from standing, stopped at any point of the cycle
        ticks = 0
        while not gait.standing:
            gait.step(dt, STAND)
            ticks += 1
        assert ticks * dt <= gait.settle_time + dt
        assert gait.down.all()


@pytest.mark.parametrize("pattern", list(PATTERNS))
def test_a_command_from_standing_starts_walking_without_a_jolt(pattern):
    gait = IkGait(ROBOT, IkParams(pattern=pattern))
    command = Command(vx=gait.limits.max_speed)
    dt = 0.02
    angles, feet, down = walk(gait, [(STAND, 0.5), (command, 2 * gait.period)], dt)
    # Standing, nothing moves; then the body speeds up at the gait's acceleration: the stance
    # feet's speed grows by at most one stance's worth of the limit per stance, from zero.
    assert np.all(feet[:26] == feet[0]) and down[:26].all()
    assert np.any(feet[-1] != feet[0])  # and it does walk
    first = [np.linalg.norm(feet[k + 1, 0, :2] - feet[k, 0, :2]) / dt for k in range(25, 30) if down[k, 0] and down[k + 1, 0]]
    assert all(s <= ROBOT.stride_gain * command.vx * (k + 1) * dt / gait.stance_time + 1e-9 for k, s in enumerate(first))
    assert np.abs(np.diff(angles, axis=0)).max() / dt <= ROBOT.max_joint_speed


@pytest.mark.parametrize("pattern", list(PATTERNS))
def test_full_forward_to_full_reverse_stays_under_the_speed_cap(pattern):
    gait = IkGait(ROBOT, IkParams(pattern=pattern))
    full = gait.limits.max_speed
    dt = 0.02
    angles, feet, down = walk(gait, [(Command(vx=full), 3.0), (Command(vx=-full), 3.0), (Command(vx=full), 3.0)], dt)
    # The gait itself keeps every joint under the cap: the safety filter has nothing to clamp.
    safety = SafetyFilter.for_robot(ROBOT, dt)
    safety.reset(angles[0])
    for a in angles:
        safety(a)
    assert safety.clamped_ticks == 0
    # No foot jumps: a tick moves a foot no further than a swing at its fastest.
    assert np.linalg.norm(np.diff(feet, axis=0), axis=2).max() < 0.02
    assert down.sum(axis=1).min() >= FEET_DOWN[pattern]


@pytest.mark.parametrize("pattern", list(PATTERNS))
def test_random_commands_keep_the_legs_in_reach_under_the_cap_and_on_their_feet(pattern):
    """Commands anywhere, far beyond the limits too, held for random times: every pose reachable
    within the joint limits, no joint faster than the cap, never fewer feet down than the pattern
    keeps, and the gait standing again at the end."""
    gait = IkGait(ROBOT, IkParams(pattern=pattern))
    rng = np.random.default_rng(15)
    script = []
    for _ in range(60):
        scale = rng.choice([0.3, 1.0, 3.0])
        script.append((Command(vx=scale * rng.uniform(-0.3, 0.3), vy=scale * rng.uniform(-0.3, 0.3),
                               wz=scale * rng.uniform(-1.5, 1.5), height=rng.uniform(-0.03, 0.03),
                               roll=rng.uniform(-0.1, 0.1), pitch=rng.uniform(-0.1, 0.1)), rng.uniform(0.05, 1.5)))
        if rng.random() < 0.15:
            script.append((STAND, rng.uniform(0.1, 3.0)))
    script.append((STAND, 4 * gait.period))
    dt = 0.02
    angles, _, down = walk(gait, script, dt)  # raises UnreachableError for a pose out of reach
    assert np.all(angles >= LOWER - 1e-9) and np.all(angles <= UPPER + 1e-9)
    assert np.abs(np.diff(angles, axis=0)).max() / dt <= ROBOT.max_joint_speed
    assert down.sum(axis=1).min() >= FEET_DOWN[pattern]
    assert gait.standing


def test_the_body_pose_moves_the_body_over_the_feet():
    gait = IkGait(ROBOT)
    dt = 0.02
    gait.start(STAND)
    for _ in range(200):
        angles = gait.step(dt, Command(height=0.01, roll=math.radians(2)))
    assert gait.standing  # a pose is not a walk: no foot lifts
    feet = body_fk(ROBOT, angles)
    left = [i for i, leg in enumerate(ROBOT.legs) if leg.y > 0]
    right = [i for i, leg in enumerate(ROBOT.legs) if leg.y < 0]
    # Raised 10 mm: the feet lie lower in the body frame; rolled right side down: the right feet
    # come up toward the body, the left ones go down.
    mean = feet[:, 2].mean()
    assert mean == pytest.approx(-0.11, abs=1e-3)
    assert feet[right, 2].mean() > mean > feet[left, 2].mean()


# --- limits -------------------------------------------------------------------------------------

def test_limits_are_derived_from_the_legs_and_clip_by_scaling_the_whole_twist():
    limits = IkGait(ROBOT).limits
    assert 0.15 < limits.max_speed < 0.3 and 0.05 < limits.max_sideways < limits.max_speed
    assert 0.3 < limits.max_turn < 2.0
    too_fast = Command(vx=1.0, wz=3.0)
    clipped, said = limits.clip(too_fast)
    assert limits.load(clipped) == pytest.approx(1.0)
    assert clipped.wz / clipped.vx == pytest.approx(3.0)  # the same arc, slower
    assert len(said) == 1 and "scaled to" in said[0]
    within, said = limits.clip(Command(vx=0.1))
    assert within == Command(vx=0.1) and said == []
    clipped, said = limits.clip(Command(height=0.5, roll=-1.0))
    assert clipped.height == limits.height[1] and clipped.roll == -limits.tilt and len(said) == 2


def test_a_posed_body_walks_slower():
    limits = IkGait(ROBOT).limits
    walking = Command(vx=limits.max_speed)
    assert limits.load(dataclasses.replace(walking, pitch=limits.tilt)) > limits.load(walking)


def test_uniform_limits_bound_every_direction_alike():
    limits = CommandLimits.uniform(0.2, [(0.1, 0.0), (-0.1, 0.0)], (-0.01, 0.01), 0.1)
    assert limits.max_speed == pytest.approx(0.2) and limits.max_sideways == pytest.approx(0.2)
    assert limits.max_turn == pytest.approx(2.0)


# --- cadence ------------------------------------------------------------------------------------

@pytest.mark.parametrize("pattern", list(PATTERNS))
def test_within_the_stride_limit_the_gait_keeps_its_own_cadence(pattern):
    """The cadence changes nothing below the stride limit: the same angles, to the bit, as the gait
    whose limits cannot step faster."""
    stepping, steady = IkGait(ROBOT, IkParams(pattern=pattern)), IkGait(ROBOT, IkParams(pattern=pattern))
    steady.limits = steady.limits.one_cadence()
    stride, turn = steady.limits.max_speed, steady.limits.max_turn
    script = [(Command(vx=stride), 2.0), (Command(vx=-0.5 * stride, wz=0.4 * turn), 2.0), (STAND, 3.0)]
    assert np.array_equal(walk(stepping, script)[0], walk(steady, script)[0])
    assert stepping.cadence == 1.0 and stepping.period == stepping.own_period


@pytest.mark.parametrize("pattern", list(PATTERNS))
@pytest.mark.parametrize("direction", [(1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0), (0.6, 0.0, 0.9)],
                         ids=["forward", "right", "turn", "arc"])
def test_beyond_the_stride_limit_it_steps_the_same_stances_faster(pattern, direction):
    """A twist k times the stride limit walks the stride limit's stances k times as fast, its swings
    lifted 1/k as high: its joint angles are those of the stride limit's walk with that lift at k
    times the time, which the CPG's tempo relies on; up to the top cadence, where the fastest joint
    turns at about the swing's share of the cap."""
    gait = IkGait(ROBOT, IkParams(pattern=pattern))
    fastest, _ = gait.limits.clip(Command(*(100.0 * np.array(direction))))
    k = gait.limits.cadence(fastest)
    assert k > 1.05 and gait.limits.stride_load(fastest) == pytest.approx(k)
    stride = Command(fastest.vx / k, fastest.vy / k, fastest.wz / k)
    assert gait.limits.stride_load(stride) == pytest.approx(1.0)
    dt = 0.01
    ticks = int(3 * gait.own_period / dt)
    fast = play(gait, fastest, dt, ticks)
    assert gait.period == pytest.approx(gait.own_period / k)
    lower = IkParams(pattern=pattern, step_height=IkParams().step_height / k)
    slow = play(IkGait(ROBOT, lower), stride, dt * k, ticks)
    np.testing.assert_allclose(fast, slow, atol=1e-9)
    # The top cadence is worked out on straight stances at an even pace, at five shares of the
    # stride between which it is interpolated: the walk comes near the swing's share of the cap
    # (the turn on the spot least, 87 %: its feet's stances are arcs, its middle feet's between
    # shares), and within the cap itself.
    speed = np.abs(np.diff(fast, axis=0)).max() / dt
    assert 0.85 * SWING_SPEED_SHARE * ROBOT.max_joint_speed < speed <= ROBOT.max_joint_speed


def test_the_cadence_changes_smoothly_with_the_command():
    """From a slow walk to the top speed and back: no foot jumps, every joint under the cap, the
    cadence rising with the twist and falling again to the own one."""
    gait = IkGait(ROBOT)
    top, stride = gait.limits.max_speed, gait.limits.one_cadence().max_speed
    assert top > 1.4 * stride
    dt = 0.02
    angles, feet, down = [gait.start(Command(vx=0.05))], [gait.feet], [gait.down]
    cadences = []
    for command, seconds in ((Command(vx=0.05), 1.0), (Command(vx=top), 3.0), (Command(vx=0.05), 3.0)):
        for _ in range(int(seconds / dt)):
            angles.append(gait.step(dt, command))
            feet.append(gait.feet)
            down.append(gait.down)
            cadences.append(gait.cadence)
    assert max(cadences) == pytest.approx(top / stride, rel=1e-6) and cadences[-1] == 1.0
    assert np.abs(np.diff(cadences)).max() <= dt / (0.5 * gait.own_period) * top / stride + 1e-9
    assert np.abs(np.diff(angles, axis=0)).max() / dt <= ROBOT.max_joint_speed
    assert np.linalg.norm(np.diff(feet, axis=0), axis=2).max() < 0.02
    assert np.array(down).sum(axis=1).min() >= 3


def test_limits_with_cadence_round_trip_through_json_and_older_files_step_at_one_cadence():
    limits = IkGait(ROBOT).limits
    assert CommandLimits.from_json(limits.to_json()) == limits
    older = json.loads(limits.to_json())
    del older["cadences"]
    assert CommandLimits.from_json(json.dumps(older)) == limits.one_cadence()
    assert limits.one_cadence().max_speed < limits.max_speed


# --- parameters ---------------------------------------------------------------------------------

@pytest.mark.parametrize("field", ["step_length", "step_height", "period", "stance_height", "foot_reach",
                                   "highest", "max_tilt"])
@pytest.mark.parametrize("value", [0.0, -0.05, math.nan, math.inf, True, "0.1"])
def test_each_parameter_must_be_a_positive_number(field, value):
    with pytest.raises(HexbotError, match=rf"^ik gait: {field} must be a positive number, got "):
        IkParams(**{field: value})


def test_step_height_must_be_below_stance_height_and_the_pattern_known():
    with pytest.raises(HexbotError, match=r"^ik gait: step_height \(0\.1 m\) must be below stance_height \(0\.1 m\)"):
        IkParams(step_height=0.1, stance_height=0.1)
    with pytest.raises(HexbotError, match=r"^ik gait: unknown pattern 'gallop'; choose one of: tripod, ripple, wave$"):
        IkParams(pattern="gallop")


def test_the_gait_needs_the_six_legs_its_pattern_names():
    five_legs = dataclasses.replace(ROBOT, legs=ROBOT.legs[:5])
    with pytest.raises(HexbotError, match=r"the tripod gait needs exactly the legs .*'phantomx' .* lacks rear_right$"):
        IkGait(five_legs)
    extra = dataclasses.replace(ROBOT, legs=ROBOT.legs + (dataclasses.replace(ROBOT.legs[0], name="tail"),))
    with pytest.raises(HexbotError, match=r"has legs it cannot move: tail$"):
        IkGait(extra)


def test_settings_that_leave_the_workspace_fail_at_construction():
    with pytest.raises(HexbotError, match=r"^ik gait: a step_length of 0\.3 m walks at .* use a shorter step"):
        IkGait(ROBOT, IkParams(step_length=0.3))
    with pytest.raises(HexbotError, match=r"^ik gait: the body pose range .* out of reach"):
        IkGait(ROBOT, IkParams(max_tilt=math.radians(20)))


# --- the gait registry --------------------------------------------------------------------------

def test_make_gait_ik_builds_the_gait_with_the_given_settings():
    gait = make_gait("ik", ROBOT, step_length=0.06, period=1.0, pattern="tripod")
    assert isinstance(gait, IkGait) and isinstance(gait, Gait)
    assert gait.params == IkParams(step_length=0.06, period=1.0)
    assert make_gait("ik", ROBOT, pattern="wave").pattern.name == "wave"
    assert "ik" in GAITS


def test_make_gait_rejects_an_unknown_name_or_setting():
    with pytest.raises(HexbotError, match=r"^unknown gait 'x'; choose one of: ik, cpg$"):
        make_gait("x", ROBOT)
    with pytest.raises(HexbotError, match=r"^gait 'ik' has no setting 'step_lenght'; its settings are: pattern, "):
        make_gait("ik", ROBOT, step_lenght=0.05)


def test_running_the_ik_gait_imports_neither_torch_nor_opencv():
    # A fresh interpreter: this test process may have imported them for other tests.
    code = ("import sys; from hexbot.robot import load_robot; from hexbot.gaits import make_gait; "
            "g = make_gait('ik', load_robot()); g.start(g.default_command); g.step(0.02, g.default_command); "
            "print(sorted(m for m in ('torch', 'cv2') if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert result.stdout.strip() == "[]"
