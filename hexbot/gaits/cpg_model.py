"""The exported CPG: a TorchScript file with a documented step contract, and the gait that runs it.

The step contract of a hexbot CPG file (format "hexbot-cpg", version 5), loadable with
`torch.jit.load` alone:

    initial_state() -> state            the restart state, (1, 4N + 4) float32: the units
                                        (u_e = 0.1, u_f = -0.1, v = 0), then the drive (3) and
                                        the gate (1) the command moves (hexbot.gaits.cpg_command),
                                        each a multiple of 1/R (R = step.stance_steps)
    forward(state, command, steps=1)    `steps` Euler steps of the network under `command`, (1, 3)
        -> (state, angles)              float32: vx, vy, wz in m/s, m/s, rad/s, or (1, 4): then
                                        the swings' lift as a share of the trained one (1: as
                                        at the own cadence, what (1, 3) means); a 50 Hz tick of
                                        the 0.94 s gait is 10 steps, any number of steps is one
                                        call: the state after the last step, and its 18 joint
                                        angles in radians, canonical joint order, (1, 18). Ten
                                        calls of one step and one call of ten give bit-identical
                                        results.

The command reaches the readout and the gate, not the units: their rhythm is the same under every
command. A step keeps the readout it read through at the last settled drive and gate (a file saved
by this hexbot: hexbot.gaits.cpg_command), which changes how long a call takes, never what it gives.
Its metadata, attributes of the module:

    format, version      "hexbot-cpg", 5
    joint_names          the canonical joint order the angles follow
    dt                   the Euler step in model time units
    steps_per_second     Euler steps per second of wall time (the real-time scaling: the model's
                         period, 4 pi units, lasts the IK gait's period on the robot)
    period               the gait period in seconds
    warmup_steps         steps to run from initial_state() before the output is on its cycle
    lower, upper         per-joint ranges (rad) that undo the [0, 1] normalization of training
    command_axes         ["vx", "vy", "wz"], the order of the command's values
    command_scale        (1, 3): the command is divided by it, then clamped to [-1, 1] on each axis
                         and rounded to the nearest multiple of 1/R
    command_limits       the walking limits the model was trained within, as JSON
                         (hexbot.command.CommandLimits.to_json); "" for a model that takes no
                         command (it walks the one gait it learned whatever it is given)
    lifts                whether the lift share moves its swings (its readout has terms in it):
                         only such a model steps faster than its own cadence (CpgGait)
    training_report      a JSON string: how the model was trained and how well it fits

Older files still load, each running the step it was saved with, and step at their own cadence
only (they take a command of 3 values, and lift their swings as at it). Version 4 files are
version 5's without the lift share; version 3 files have the same contract, with a drive that
lands on the command unrounded and a tonic pathway (tonic inputs that follow the drive and the
gate through learned gains); version 2 files (forward(state, steps), no
command: the models before steering) walk the gait they learned, and take no command
(`CpgGait.limits` is None).

`load_cpg` checks all of it and refuses a file that does not keep the contract with a one-line
reason, before any motor moves. `CpgGait` steps the model at whatever rate the runtime asks.
"""

# No "from __future__ import annotations" here: TorchScript reads the class annotations below.
import json
import warnings
from pathlib import Path
from typing import List, Optional

import numpy as np
import torch
from torch import Tensor, nn

from hexbot.command import Command, CommandLimits
from hexbot.errors import HexbotError
from hexbot.gaits.cpg import PERIOD
from hexbot.gaits.cpg_command import COMMAND_AXES, SteerableStep
from hexbot.gaits.ik import toward
from hexbot.robot import Robot

FORMAT = "hexbot-cpg"
FORMAT_VERSION = 5
"""Version 5: the command's lift share lowers the swings (version 4 had none, and the drive on a
grid of 1/R that version 5 keeps; version 3 also fed the command to the tonic inputs; version 2
ran the one gait learned; version 1 one step a call)."""
READABLE_VERSIONS = (2, 3, 4, 5)
DEFAULT_MODEL = Path(__file__).with_name("cpg_default.pt")
SAME_STANCES = 0.02
"""How far a robot's stride limits may be from a model's, direction by direction, beyond a common
ratio (a stride gain of its own), for the model to walk it (`stride_limits`)."""


class CpgPolicy(nn.Module):
    """A trained CPG with the step contract of the module docstring; script it to export it.

    command_limits: what the model was trained to follow, None for a model that takes no command;
    command_scale (3,): the twist the step's [-1, 1] drive is scaled by."""

    format: str
    version: int
    joint_names: List[str]
    dt: float
    steps_per_second: float
    period: float
    warmup_steps: int
    command_axes: List[str]
    command_limits: str
    lifts: bool
    training_report: str  # not `training`: nn.Module's train/eval flag has that name

    def __init__(self, step: SteerableStep, joint_names: list[str], lower: np.ndarray, upper: np.ndarray,
                 period: float, warmup_steps: int, training_report: dict, command_scale=(1.0, 1.0, 1.0),
                 command_limits: Optional[CommandLimits] = None):
        super().__init__()
        if step.n_out != len(joint_names):
            raise ValueError(f"the network has {step.n_out} outputs for {len(joint_names)} joints")
        self.step = step
        self.format = FORMAT
        self.version = FORMAT_VERSION
        self.joint_names = list(joint_names)
        self.dt = float(step.dt)
        self.period = float(period)
        self.steps_per_second = PERIOD / step.dt / self.period
        self.warmup_steps = int(warmup_steps)
        self.command_axes = list(COMMAND_AXES)
        self.command_limits = "" if command_limits is None else command_limits.to_json()
        self.lifts = step.lift_degree > 0
        self.training_report = json.dumps(training_report)
        self.register_buffer("start", step.initial_state())
        self.register_buffer("lower", torch.as_tensor(lower, dtype=torch.float32).reshape(1, -1))
        self.register_buffer("span", torch.as_tensor(upper - lower, dtype=torch.float32).reshape(1, -1))
        self.register_buffer("command_scale", torch.as_tensor(command_scale, dtype=torch.float32).reshape(1, 3))
        # What a command of 3 or 4 values is divided by: the scale, and 1 for the lift share.
        self.register_buffer("divisor", torch.cat([self.command_scale, torch.ones(1, 1)], 1))

    def forward(self, state: Tensor, command: Tensor, steps: int = 1) -> tuple[Tensor, Tensor]:
        state, y = self.step(state, command / self.divisor[:, :command.shape[1]], steps)
        return state, torch.addcmul(self.lower, y, self.span)

    @torch.jit.export
    def initial_state(self) -> Tensor:
        return self.start.clone()


def export_cpg(policy: CpgPolicy, path: str | Path) -> None:
    """Compile the policy with TorchScript and write it to path (without the readout its step kept
    from the runs before, SteerableStep.forget)."""
    policy.step.forget()
    with warnings.catch_warnings():
        # TorchScript is deprecated in favour of torch.export, but it is what a small robot
        # computer can load with torch.jit.load alone and step without Python-side graphs.
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = torch.jit.script(policy)
    scripted.save(str(path))


class Version2:
    """A version 2 file seen through the contract of the later versions: it takes a command and ignores it."""

    def __init__(self, model):
        self.model = model
        for name in ("format", "version", "joint_names", "dt", "steps_per_second", "period", "warmup_steps",
                     "training_report", "lower", "span"):
            setattr(self, name, getattr(model, name))
        self.command_limits = ""

    def __call__(self, state: Tensor, command: Tensor, steps: int = 1) -> tuple[Tensor, Tensor]:
        return self.model(state, steps)

    def initial_state(self) -> Tensor:
        return self.model.initial_state()


def load_cpg(path: str | Path, robot: Robot):
    """Load a CPG file and check its contract against the robot; HexbotError with the reason.

    A version 2 file comes back wrapped in `Version2`, so every caller steps it as the later versions."""
    model = _load_script(Path(path))
    where = f"{path}: not a hexbot CPG model"
    try:
        format_, version = model.format, model.version
        names = list(model.joint_names)
        steps_per_second, warmup = float(model.steps_per_second), int(model.warmup_steps)
    except (AttributeError, RuntimeError):
        raise HexbotError(f"{where} (it has no hexbot-cpg metadata)") from None
    if format_ != FORMAT or version not in READABLE_VERSIONS:
        raise HexbotError(f"{where} (format {format_!r} version {version}, expected {FORMAT!r} "
                          f"{' or '.join(map(str, READABLE_VERSIONS))})")
    model = with_command(model)
    if names != list(robot.joint_names):
        raise HexbotError(f"{path}: the model drives {len(names)} joints {_first_difference(names, robot)}; "
                          f"robot {robot.name!r} has {len(robot.joint_names)}")
    if not (steps_per_second > 0 and warmup >= 0):
        raise HexbotError(f"{where} (steps_per_second {steps_per_second}, warmup_steps {warmup})")
    try:
        command_limits(model)
    except (ValueError, KeyError, TypeError) as e:
        raise HexbotError(f"{where} (its command_limits are not readable: {e})") from None
    _check_step(model, where, len(names))
    return model


def with_command(model):
    """A loaded file stepped as forward(state, command, steps): a version 2 file wrapped in
    `Version2`, the later ones as they are."""
    return Version2(model) if int(model.version) == 2 else model


def lifts(model) -> bool:
    """Whether a loaded model lowers its swings by the command's lift share (`lifts`, version 5 on)."""
    return bool(getattr(model, "lifts", False))


def command_limits(model) -> Optional[CommandLimits]:
    """What a loaded model follows (None: it takes no command)."""
    text = str(model.command_limits)
    return CommandLimits.from_json(text) if text else None


def _load_script(path: Path) -> torch.jit.ScriptModule:
    if not path.is_file():
        raise HexbotError(f"{path}: no such CPG model file")
    try:
        return torch.jit.load(str(path), map_location="cpu")
    except (RuntimeError, ValueError) as e:
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise HexbotError(f"{path}: not a TorchScript file ({reason[:120]})") from None


def _first_difference(names: list[str], robot: Robot) -> str:
    for mine, theirs in zip(names, robot.joint_names):
        if mine != theirs:
            return f"in another order or naming ({mine!r} where the robot has {theirs!r})"
    return "(a different joint count)"


def _check_step(model, where: str, joints: int) -> None:
    """One step from the initial state must give a state of the same shape and finite angles."""
    try:
        with torch.no_grad():
            state = model.initial_state()
            next_state, angles = model(state, torch.zeros(1, 3))
    except RuntimeError as e:
        raise HexbotError(f"{where} (its step fails: {str(e).strip().splitlines()[0][:120]})") from None
    if next_state.shape != state.shape or tuple(angles.shape) != (1, joints):
        raise HexbotError(f"{where} (a step gives state {tuple(next_state.shape)} and angles "
                          f"{tuple(angles.shape)}; expected {tuple(state.shape)} and (1, {joints}))")
    if not torch.isfinite(angles).all():
        raise HexbotError(f"{where} (its first step gives non-finite angles)")


class CpgGait:
    """A CPG model as a gait: each step runs the network for the tick's share of wall time.

    The network is run from its restart state through `warmup_steps` at construction, under the
    default command, so the start pose is already on the limit cycle and the runtime's start ramp
    leads smoothly into it. A model that takes a command (`limits`) follows the runtime's
    command within the robot's own tripod limits at the nominal pose (`stride_limits` below; the
    pose held at the nominal one); one that takes no command (`limits` None, e.g. a version 2
    file) walks the gait it learned and a run refuses a command source for it. Its default
    command is the IK gait's, clipped.

    Tempo: as the IK gait does, a model that `lifts` steps faster beyond the stride limit. At
    `cadence` k (the limits' cadence of the command, approached at the IK gait's rate of one own
    cadence per stance) it runs k times its Euler steps per second, which scales its time
    constants Ta and Tr by 1 / k in wall time: its whole motion, k times as fast. It is given the
    command divided by k, which lies on the stride limit it was trained on, and the lift share
    1 / k, so its output is the stride limit's walk with swings 1/k as high at k times the time,
    as the IK gait's is. Nothing in the network's units changes with the tempo, so its guarantee
    (no stable fixed point, hexbot.gaits.cpg) is the trained network's. A model that does not
    lift (a file before version 5) steps at its own cadence only: faster, its swings would turn
    the joints faster than the robot's cap.
    """

    def __init__(self, model, robot: Robot, default_command: Command):
        torch.set_num_threads(1)  # one small network: threads only add wake-up latency
        self.model = model
        self.joint_names = robot.joint_names
        self.lifts = lifts(model)
        self.limits, self._stride_scale = stride_limits(model, robot)
        self.default_command = default_command if self.limits is None else self.limits.clip(default_command)[0]
        self.own_period = float(model.period)
        self.steps_per_second = float(model.steps_per_second)
        self._rate = 1.0 / (0.5 * self.own_period)  # cadence per second: one own cadence a tripod stance
        self._state = model.initial_state()
        self._given = self.default_command
        self._aim = self.cadence = self._cadence_of(self.default_command)
        self._command = self._stride_command(self.default_command)
        self._step(max(1, int(model.warmup_steps)))
        self._time = 0.0  # s of network time since the start: wall time times the cadence
        self._steps_done = 0
        # torch brings ~160k long-lived Python objects, whose full collection takes ~75 ms: the
        # runtime moves them out of the collector's reach before its loop starts (Runtime.run).

    @property
    def period(self) -> float:
        """s, one cycle at the cadence the network steps at now."""
        return self.own_period / self.cadence

    def start(self, command: Command) -> np.ndarray:
        """The pose the network is in: a walk goes on from where the last one left the network."""
        self._time, self._steps_done = 0.0, 0
        self._follow(command)
        return self._angles

    def step(self, dt: float, command: Command) -> np.ndarray:
        """Joint angles (18,) in radians after `dt` more seconds under `command`."""
        self._follow(command)
        cadence = toward(self.cadence, self._aim, self._rate * dt)
        if cadence != self.cadence:
            self.cadence = cadence
            if self.lifts:
                self._command[0, 3] = 1.0 / cadence
        self._time += dt * self.cadence
        # Steps are counted from the start, not added up a tick at a time, so the network keeps
        # its time exactly whatever the rate: its Euler step need not divide the tick.
        target = int(round(self._time * self.steps_per_second))
        if target > self._steps_done:
            self._step(target - self._steps_done)  # one call for the whole tick
            self._steps_done = target
        return self._angles

    def _follow(self, command: Command) -> None:
        if self.limits is not None and command != self._given:  # a source repeats its command: clip it once
            self._given = command
            clipped = self.limits.clip(command)[0]
            self._aim = self._cadence_of(clipped)
            self._command = self._stride_command(clipped)

    def _cadence_of(self, command: Command) -> float:
        return 1.0 if self.limits is None else self.limits.cadence(command)

    def _stride_command(self, command: Command) -> Tensor:
        """What the network is given for `command`, whose cadence the gait approaches (`_aim`): its
        twist at the own cadence, in the model's terms, and for a model that lifts, the lift share
        of the cadence now (`step` moves it with the cadence)."""
        k = self._aim * self._stride_scale
        twist = [command.vx / k, command.vy / k, command.wz / k]
        return torch.tensor([twist + [1.0 / self.cadence] if self.lifts else twist], dtype=torch.float32)

    def _step(self, steps: int) -> None:
        with torch.no_grad():
            self._state, angles = self.model(self._state, self._command, steps)
        self._angles = angles[0].double().numpy()


def stride_limits(model, robot: Robot) -> tuple[Optional[CommandLimits], float]:
    """What a loaded model follows on `robot`, and by what the robot's twist is divided for it.

    The model's limits are those of the IK tripod it learned, at its own cadence; the robot's
    tripod makes the same stances if its legs are the same, whatever its stride gain (which only
    says how far the body travels on them). So the limits are the robot's (at the nominal pose,
    stepping faster beyond the stride limit as its tripod does), and a twist is given to the
    model scaled by the ratio of the two stride gains: the stance the robot's tripod would make
    for it. A robot whose legs make other stances (its stride limit in some direction more than
    SAME_STANCES off that ratio) is refused: the model would walk them wrong. A model that does
    not lift its swings less (`lifts`) follows the stride limit alone.
    None and 1 for a model that takes no command."""
    trained = command_limits(model)
    if trained is None:
        return None, 1.0
    from hexbot.gaits.ik import IkParams, derive_limits

    mine = derive_limits(robot, IkParams()).nominal()
    if not lifts(model):
        mine = mine.one_cadence()
    ratios = np.array(_flat(mine.one_cadence().foot_speeds)) / np.array(_flat(trained.foot_speeds))
    same_feet = np.allclose(np.array(mine.feet), np.array(trained.feet), atol=1e-6)
    if not same_feet or np.ptp(ratios) > SAME_STANCES * ratios.mean():
        raise HexbotError(f"the CPG model was trained on legs that walk {trained.max_speed:.3f} m/s forward at its "
                          f"own cadence; the legs of {robot.source} walk {mine.one_cadence().max_speed:.3f} (other "
                          "stances): train a model for this robot ('hexbot record-ik', 'hexbot train')")
    return mine, float(ratios.mean())


def _flat(table) -> list[float]:
    return [x for item in table for x in _flat(item)] if isinstance(table, tuple) else [table]


def make_cpg_gait(robot: Robot, model: str | Path | None = None) -> CpgGait:
    """The CPG gait from a model file (default: the model shipped with hexbot)."""
    path = Path(model) if model is not None else DEFAULT_MODEL
    if model is None and not path.is_file():
        raise HexbotError(f"the CPG model shipped with hexbot is missing ({path}): reinstall hexbot, "
                          "or train one with 'hexbot train' and pass it with --model FILE.pt")
    from hexbot.gaits.ik import IkParams

    return CpgGait(load_cpg(path, robot), robot, IkParams().default_command(robot))
