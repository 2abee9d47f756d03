"""The steerable CPG's training set: the IK tripod gait recorded at a grid of commands, and the
transitions between them, with the command beside every sample.

The grid is laid out in normalized twist, each of vx, vy, wz divided by the IK gait's own limit on
that axis (`CommandLimits.max_speed`, `max_sideways`, `max_turn` at the nominal pose), so that
1 on an axis is the fastest the legs follow on it alone (GridSpec's defaults):

    trained   every point of {-1, -0.5, 0, 0.5, 1}^3 but the origin, brought within the gait's
              limits (`CommandLimits.clip`: a twist too fast for the legs is scaled down whole,
              so the corners land on the limit's surface); duplicates removed
    held out  every point of {-0.75, -0.25, 0.25, 0.75}^3, clipped the same way, and dropped if
              it lands within 0.05 of a trained point (a corner and a point on its
              diagonal can clip to the same command); never trained on, only judged
    stop      the standing pose (STAND): the IK gait does not move, so it is one pose
    lifts     every trained command on the stride limit (where the gait steps faster for a
              faster twist, its swings lifted 1/k as high at k times its cadence) walked with
              its swings lifted `lift_shares` of their height, at the own cadence: the stride
              limit's walk as the gait steps it at cadence 1 / share, slowed to the own
              cadence; held out, every held-out command scaled onto the stride limit (once for
              each direction), at `held_out_lift_share`, a lift never trained

Each command is recorded the way `hexbot record-ik` records the default one (hexbot.gaits.
ik_dataset): 5 cycles at 470 points a cycle, after the safety filter, smoothed with the same
Gaussian and downsampled by 3, but one cycle later, after a cycle of walking at that command: the
gait starts every walk at the start of its cycle with its feet where that command puts them, so
the cycles all begin at the same phase and the recording is periodic from the first (checked:
`record_grid` raises if a recording is not). All joints are normalized with one range, the
smallest that holds every recording, so that one readout serves every command.

The transitions are one walk through the trained commands in a seeded random order, STOP among
them, each held two cycles, as the IK gait walks it with its rate-limited approach
to every new command: the command of each sample is beside it.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hexbot.command import STAND, Command, CommandLimits
from hexbot.errors import HexbotError
from hexbot.gaits.ik import IkGait, IkParams
from hexbot.robot import Robot
from hexbot.safety import SafetyFilter
from hexbot.training.ik_dataset import Recording, _gaussian_smooth_periodic

@dataclass(frozen=True)
class GridSpec:
    """Where the grid's commands lie, in normalized twist (module docstring), and the walk.

    held_out_gap: the normalized distance within which a held-out command counts as a trained one
    (and is dropped); transition_cycles: how long the walk holds each command; seed: its order;
    lift_shares, held_out_lift_share: the swings' lifts recorded on the stride limit, as shares
    of the gait's step_height (0.5: as at the gait's top cadence, twice its own; none: no lifts).
    """

    trained_levels: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)
    held_out_levels: tuple[float, ...] = (-0.75, -0.25, 0.25, 0.75)
    held_out_gap: float = 0.05
    transition_cycles: int = 2
    seed: int = 0
    lift_shares: tuple[float, ...] = (0.75, 0.5)
    held_out_lift_share: float = 0.6


@dataclass(frozen=True)
class Lifts:
    """The IK gait on the stride limit with lower swings: commands (L, 3), as a grid's; shares (L,)
    of the step height the swings lift; held_out (L,) bool; signals (L, samples, 18), normalized
    and timed as the grid's."""

    commands: np.ndarray
    shares: np.ndarray
    held_out: np.ndarray
    signals: np.ndarray


@dataclass(frozen=True)
class CommandGrid:
    """The IK gait at many commands, normalized with one range.

    commands (C, 3): vx, vy, wz of each recorded command (m/s, m/s, rad/s); held_out (C,) bool;
    signals (C, samples, 18) in [0, 1], one gait cycle every `samples_per_period` samples, all at
    the same phase; stand (18,) the standing pose, normalized the same way; scale (3,) the
    normalization of the twist (the gait's limit on each axis); transition_signals (S, 18) and
    transition_commands (S, 3): the walk through the commands, the command of each sample.
    angle = lower + signal * (upper - lower).
    """

    commands: np.ndarray
    held_out: np.ndarray
    signals: np.ndarray
    stand: np.ndarray
    scale: np.ndarray
    transition_signals: np.ndarray
    transition_commands: np.ndarray
    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    sample_dt: float
    period: float
    gait: IkParams
    recording: Recording
    limits: CommandLimits
    spec: GridSpec = GridSpec()
    lifts: Lifts | None = None  # None: a grid recorded before lifts were (its model steps at its own cadence)

    @property
    def trained(self) -> np.ndarray:
        return ~self.held_out

    @property
    def normalized(self) -> np.ndarray:
        """The commands divided by `scale` (C, 3): each axis in [-1, 1]."""
        return self.commands / self.scale

    def save(self, path: str | Path) -> None:
        meta = {"gait": _fields(self.gait), "recording": _fields(self.recording), "kind": "hexbot-ik-grid",
                "limits": self.limits.to_json(), "spec": _fields(self.spec)}
        lifts = {} if self.lifts is None else {f"lift_{name}": getattr(self.lifts, name) for name in _LIFT_ARRAYS}
        np.savez(path, commands=self.commands, held_out=self.held_out, signals=self.signals, stand=self.stand,
                 scale=self.scale, transition_signals=self.transition_signals,
                 transition_commands=self.transition_commands, joint_names=np.array(self.joint_names),
                 lower=self.lower, upper=self.upper, sample_dt=self.sample_dt, period=self.period,
                 meta=json.dumps(meta), **lifts)

    @classmethod
    def load(cls, path: str | Path) -> CommandGrid:
        """Read a file written by save(); HexbotError if it is missing or not such a file."""
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                if meta.get("kind") != "hexbot-ik-grid":
                    raise ValueError("it holds no command grid")
                arrays = {name: data[name] for name in ("commands", "held_out", "signals", "stand", "scale",
                                                       "transition_signals", "transition_commands", "lower", "upper")}
                lifts = Lifts(*(data[f"lift_{name}"] for name in _LIFT_ARRAYS)) if "lift_signals" in data else None
                return cls(**arrays, joint_names=tuple(str(n) for n in data["joint_names"]),
                           sample_dt=float(data["sample_dt"]), period=float(data["period"]),
                           gait=IkParams(**meta["gait"]), recording=Recording(**meta["recording"]),
                           limits=CommandLimits.from_json(meta["limits"]),
                           spec=GridSpec(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["spec"].items()}),
                           lifts=lifts)
        except FileNotFoundError:
            raise HexbotError(f"{path}: no such command grid file; make one with 'hexbot record-ik --grid'") from None
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise HexbotError(f"{path}: not a hexbot command grid ({e})") from None


_LIFT_ARRAYS = ("commands", "shares", "held_out", "signals")


def _fields(params) -> dict:
    return {name: getattr(params, name) for name in params.__dataclass_fields__}


def grid_commands(gait: IkGait, spec: GridSpec = GridSpec()) -> tuple[list[Command], list[bool]]:
    """The recorded commands (module docstring) and, for each, whether it is held out: within the
    stride limit, where the gait steps at its own cadence (faster, the CPG's tempo takes over)."""
    limits = gait.limits.one_cadence()
    scale = np.array(limits.twist_scale)

    def clipped(levels) -> list[np.ndarray]:
        twists = []
        for point in itertools.product(levels, repeat=3):
            if any(point):
                command, _ = limits.clip(Command(*(np.array(point) * scale)))
                twists.append(_twist(command) / scale)
        return _distinct(twists)

    trained = clipped(spec.trained_levels)
    held_out = [p for p in clipped(spec.held_out_levels)
                if min(np.abs(p - other).max() for other in trained) > spec.held_out_gap]
    if not held_out:
        raise HexbotError("the command grid holds out no command (each lands on a trained one): nothing to judge "
                          "the model by; choose held-out levels between the trained ones")
    commands = [Command(*(p * scale)) for p in trained + held_out]
    return commands, [False] * len(trained) + [True] * len(held_out)


def record_grid(robot: Robot, spec: GridSpec = GridSpec(), gait_params: IkParams = IkParams(),
                recording: Recording = Recording()) -> CommandGrid:
    """Record the IK gait over the command grid and along the transition walk (module docstring)."""
    gait = IkGait(robot, gait_params)
    limits = gait.limits.one_cadence()
    scale = np.array(limits.twist_scale)
    per_cycle = recording.points // recording.cycles
    dt = gait.period / per_cycle
    commands, held_out = grid_commands(gait, spec)
    raw = [_steady(robot, gait, command, recording) for command in commands]
    order = np.random.default_rng(spec.seed).permutation([i for i, h in enumerate(held_out) if not h])
    walk = [(commands[i], spec.transition_cycles * per_cycle) for i in order]
    walk.insert(len(walk) // 2, (STAND, spec.transition_cycles * per_cycle))
    transition = _walk(robot, gait, walk, dt)
    transition_commands = np.concatenate([np.tile(_twist(c), (ticks, 1)) for c, ticks in walk])
    stand = gait.start(STAND)
    lifted = lift_commands(gait, commands, held_out, spec)
    lifted_raw = _lifted_walks(robot, lifted, gait_params, recording)

    everything = np.concatenate(raw + lifted_raw + [transition, stand[None]])
    lower, upper = everything.min(axis=0), everything.max(axis=0)
    upper = np.where(upper > lower, upper, lower + 1.0)  # a joint that never moves stays at 0
    return CommandGrid(
        commands=np.array([_twist(c) for c in commands]),
        held_out=np.array(held_out),
        signals=np.stack([_prepared(a, lower, upper, recording) for a in raw]),
        stand=(stand - lower) / (upper - lower),
        scale=scale,
        transition_signals=_prepared(transition, lower, upper, recording, periodic=False),
        transition_commands=transition_commands[:: recording.downsample],
        joint_names=robot.joint_names,
        lower=lower,
        upper=upper,
        sample_dt=dt * recording.downsample,
        period=gait.period,
        gait=gait_params,
        recording=recording,
        limits=limits.nominal(),
        spec=spec,
        lifts=_lifts(lifted, [_prepared(a, lower, upper, recording) for a in lifted_raw]),
    )


def lift_commands(gait: IkGait, commands: list[Command], held_out: list[bool],
                  spec: GridSpec = GridSpec()) -> list[tuple[Command, float, bool]]:
    """(command, lift share, held out) of the grid's lifts (module docstring): each trained
    command on the stride limit at every one of spec.lift_shares, each held-out one scaled onto
    it at spec.held_out_lift_share."""
    if not spec.lift_shares:
        return []
    limits = gait.limits.one_cadence()
    trained = [c for c, held in zip(commands, held_out) if not held and abs(limits.stride_load(c) - 1.0) < 1e-6]
    scaled = _distinct([_twist(c) / limits.stride_load(c) for c, held in zip(commands, held_out) if held])
    return ([(c, share, False) for share in spec.lift_shares for c in trained]
            + [(Command(*twist), spec.held_out_lift_share, True) for twist in scaled])


def record_lifts(robot: Robot, lower: np.ndarray, upper: np.ndarray, spec: GridSpec = GridSpec(),
                 gait_params: IkParams = IkParams(), recording: Recording = Recording()) -> Lifts | None:
    """The lifts record_grid records, normalized with the range [lower, upper] (a model's)."""
    gait = IkGait(robot, gait_params)
    lifted = lift_commands(gait, *grid_commands(gait, spec), spec)
    walks = _lifted_walks(robot, lifted, gait_params, recording)
    return _lifts(lifted, [_prepared(a, lower, upper, recording) for a in walks])


def _lifted_walks(robot: Robot, lifted: list[tuple[Command, float, bool]], gait_params: IkParams,
                  recording: Recording) -> list[np.ndarray]:
    """The raw angles of each lift: its command walked with the swings lifted its share of their height."""
    gaits = {share: IkGait(robot, replace(gait_params, step_height=share * gait_params.step_height))
             for share in {share for _, share, _ in lifted}}
    return [_steady(robot, gaits[share], command, recording) for command, share, _ in lifted]


def _lifts(lifted: list[tuple[Command, float, bool]], signals: list[np.ndarray]) -> Lifts | None:
    if not lifted:
        return None
    return Lifts(commands=np.array([_twist(c) for c, _, _ in lifted]), shares=np.array([share for _, share, _ in lifted]),
                 held_out=np.array([held for _, _, held in lifted]), signals=np.stack(signals))


def _twist(command: Command) -> np.ndarray:
    return np.array([command.vx, command.vy, command.wz])


def _distinct(twists: list[np.ndarray]) -> list[np.ndarray]:
    """The twists without repeats (within 1e-9 on every axis), in order."""
    found: list[np.ndarray] = []
    for twist in twists:
        if all(np.abs(twist - other).max() > 1e-9 for other in found):
            found.append(twist)
    return found


def record_at(robot: Robot, commands: list[Command], lower: np.ndarray, upper: np.ndarray,
              gait_params: IkParams = IkParams(), recording: Recording = Recording()) -> np.ndarray:
    """The IK gait's signals (C, samples, 18) at these commands, recorded and normalized as a
    grid's with the range [lower, upper] (a model's): its targets at commands of one's choosing."""
    gait = IkGait(robot, gait_params)
    return np.stack([_prepared(_steady(robot, gait, c, recording), lower, upper, recording) for c in commands])


def _steady(robot: Robot, gait: IkGait, command: Command, recording: Recording) -> np.ndarray:
    """`recording.cycles` cycles at the command after one cycle of walking it, raw angles."""
    per_cycle = recording.points // recording.cycles
    angles = _walk(robot, gait, [(command, (recording.cycles + 1) * per_cycle)], gait.period / per_cycle)[per_cycle:]
    if np.abs(angles[per_cycle:] - angles[:-per_cycle]).max() > 1e-6:
        raise HexbotError(f"the IK gait is not periodic at {command.line()}: it cannot be a CPG's target")
    return angles


def _prepared(angles: np.ndarray, lower: np.ndarray, upper: np.ndarray, recording: Recording,
              periodic: bool = True) -> np.ndarray:
    """Normalized by the range, smoothed (a periodic recording only) and downsampled."""
    normalized = (angles - lower) / (upper - lower)
    if periodic:
        normalized = _gaussian_smooth_periodic(normalized, recording.sigma)
    return normalized[:: recording.downsample]


def _walk(robot: Robot, gait: IkGait, steps: list[tuple[Command, int]], dt: float) -> np.ndarray:
    """The joint angles the runtime would send walking each (command, ticks) in turn from the
    start of the first, safety filter included."""
    angles = [gait.start(steps[0][0])]
    for index, (command, ticks) in enumerate(steps):
        angles += [gait.step(dt, command) for _ in range(ticks - (1 if index == 0 else 0))]
    safety = SafetyFilter.for_robot(robot, dt)
    safety.reset(angles[0])
    return np.array([safety(a) for a in angles])
