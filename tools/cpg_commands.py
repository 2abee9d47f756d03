"""The steerable CPG's guarantee checked, not assumed: does every unit oscillate, at the gait's period, under every command?

The normalization layer rules out a stable fixed point for any tonic inputs c in [c_min, c_max]
(hexbot.gaits.cpg). In a version 4 file the command does not reach the units at all (it is read
out of them: hexbot.gaits.cpg_command); in a version 3 file it reaches them through c alone, kept
in that range by a sigmoid: so the network cannot come to rest under any command. That says
nothing of the period or of how wide the units swing, and the proof could be misapplied in the
code; this script runs the exported file to see.

It draws --commands twists (vx, vy, wz) uniformly from the box of the model's command limits
(+-max_speed, +-max_sideways, +-max_turn) and keeps those the legs can follow
(CommandLimits.load <= 1), until there are enough (seeded); the stop command (0, 0, 0) and the
default command (the IK gait's, clipped to the limits, as CpgGait walks it) are run besides.
All of them run batched, CHUNK at a time, through the file as torch.jit.load gives it, from
initial_state() for --periods gait periods (470 Euler steps each); the last JUDGED_PERIODS are
judged, and counted twice: the commands under which every unit's u_e - u_f swings (what the
normalization layer guarantees for any tonic inputs in range), and those under which every unit
also keeps the gait's period (what a version 3 file's training must add: tonic inputs that move
far enough with the command change the rhythm, though never stop it). Under each command every
unit's u_e - u_f must

  swing: its peak-to-peak above SWING_FRACTION of that unit's peak-to-peak under the default
         command (a unit heading for a fixed point shrinks toward 0, a unit that still moves a
         joint visibly does not come near it; float32 noise is ~1e-6 of the swing);
  keep the period: its mean period (hexbot.gaits.cpg.oscillation_period, in model units)
         within PERIOD_TOLERANCE of the gait's, 4 pi.

It also reports the joint angles' period error (median over the joints, under each walking
command; under stop the output is the standing pose exactly, and the table says how far from it
the angles are), the fixed-point margins of the network (which depend on c's range alone, not on
the command), and the range of the tonic inputs c reached over every step of every command,
against [c_min, c_max] and beside their range under stop (how far the command moves them).

    python tools/cpg_commands.py [--model FILE.pt] [--commands 1000] [--seed 0] [--periods 40] [--json OUT]

Prints a table of figures (and writes them as JSON with --json); run by hand, not a test. About
half a minute on one core of the 2-core development machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from hexbot.command import Command, CommandLimits
from hexbot.gaits.cpg import PERIOD, STEPS_PER_PERIOD, fixed_point_margins, oscillation_period
from hexbot.gaits.cpg_model import DEFAULT_MODEL, command_limits
from hexbot.gaits.ik import IkParams
from hexbot.robot import load_robot

from cpg_claims import file_params, tonic_inputs  # tools/ is the script's directory, first on sys.path

CHUNK = 100  # commands per batched forward call
JUDGED_PERIODS = 20
SWING_FRACTION = 0.01
PERIOD_TOLERANCE = 0.01
SAMPLE = 2  # Euler steps between the judged samples: 235 a period, the readout (most of a call's cost) half as often


def draw_commands(limits: CommandLimits, count: int, seed: int) -> np.ndarray:
    """count twists (count, 3) uniform in the limits' box, kept where the legs can follow them."""
    rng = np.random.default_rng(seed)
    box = np.array(limits.twist_scale)
    kept: list[np.ndarray] = []
    while len(kept) < count:
        vx, vy, wz = rng.uniform(-box, box)
        if limits.load(Command(vx=vx, vy=vy, wz=wz)) <= 1.0:
            kept.append(np.array([vx, vy, wz]))
    return np.stack(kept)


@dataclasses.dataclass
class Run:
    """What one batch of commands did over the judged periods, per command (B,) or per unit (B, N)."""

    swing: np.ndarray  # (B, N) peak-to-peak of u_e - u_f
    unit_period: np.ndarray  # (B, N) mean period of u_e - u_f, model units (nan: fewer than two crossings)
    joint_period: np.ndarray  # (B, J) mean period of each joint angle, model units
    off_stand: np.ndarray  # (B,) the angles' largest distance from the standing pose, rad
    c_low: np.ndarray  # (B,) the smallest tonic input reached over the whole run
    c_high: np.ndarray  # (B,) the largest


@torch.no_grad()
def run(model, commands: np.ndarray, periods: int) -> Run:
    """The commands (B, 3) run together from initial_state() for `periods` gait periods.

    The drive and the gate reach their command within one period (a full range per stance, and
    no axis has more than a full range to go), so the tonic inputs are read at every step of the
    first period, the drive and the gate checked to be settled after it, and the tonic inputs
    read again over the judged periods, sampled every SAMPLE steps like the units and the angles
    (a period's 235 samples put the crossing-based period and the peak-to-peak well within the
    tolerances)."""
    step = model.step
    n = int(step.n_units)
    command = torch.tensor(commands, dtype=torch.float32)
    state = model.initial_state().repeat(len(command), 1)
    c_seen = []
    for _ in range(STEPS_PER_PERIOD):
        state, _ = model(state, command)
        c_seen.append(tonic_inputs(model, state))
    settled = state[:, 4 * n:].clone()
    state, _ = model(state, command, (periods - JUDGED_PERIODS - 1) * STEPS_PER_PERIOD)
    if not torch.equal(state[:, 4 * n:], settled):
        raise RuntimeError("the drive or the gate still moved after the first period")
    diff, angles = [], []
    for _ in range(JUDGED_PERIODS * STEPS_PER_PERIOD // SAMPLE):
        state, y = model(state, command, SAMPLE)
        diff.append(state[:, :n] - state[:, n:2 * n])
        angles.append(y)
        c_seen.append(tonic_inputs(model, state))
    diff, angles = torch.stack(diff, 1).double().numpy(), torch.stack(angles, 1).double().numpy()  # (B, T, .)
    stand = (model.lower + step.stand * model.span).double().numpy()  # the standing pose in radians
    c_all = torch.stack(c_seen)
    dt = SAMPLE * float(model.dt)
    return Run(swing=np.ptp(diff, axis=1),
               unit_period=np.array([[oscillation_period(d[:, i], dt) for i in range(n)] for d in diff]),
               joint_period=np.array([[oscillation_period(a[:, j], dt) for j in range(a.shape[1])] for a in angles]),
               off_stand=np.abs(angles - stand[:, None]).max(axis=(1, 2)),
               c_low=c_all.amin(dim=(0, 2)).numpy(), c_high=c_all.amax(dim=(0, 2)).numpy())


def run_all(model, commands: np.ndarray, periods: int) -> Run:
    runs = [run(model, commands[i:i + CHUNK], periods) for i in range(0, len(commands), CHUNK)]
    return Run(*(np.concatenate(parts) for parts in zip(*(dataclasses.astuple(r) for r in runs))))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    parser.add_argument("--commands", type=int, default=1000, help="random commands within the limits")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--periods", type=int, default=40, help=f"gait periods a run lasts (the last "
                                                                 f"{JUDGED_PERIODS} judged)")
    parser.add_argument("--json", type=Path, help="write the figures here")
    args = parser.parse_args()
    if args.periods <= JUDGED_PERIODS + 1:
        parser.error(f"--periods must exceed {JUDGED_PERIODS + 1}")
    torch.set_num_threads(1)
    started = time.perf_counter()
    model = torch.jit.load(str(args.model), map_location="cpu")
    limits = command_limits(model) if int(model.version) >= 3 else None
    if limits is None:
        print(f"{args.model} takes no command (version {model.version}): nothing to steer")
        return 1
    default = limits.clip(IkParams().default_command(load_robot()))[0]
    drawn = draw_commands(limits, args.commands, args.seed)
    commands = np.concatenate([[[default.vx, default.vy, default.wz], [0.0, 0.0, 0.0]], drawn])
    result = run_all(model, commands, args.periods)

    threshold = SWING_FRACTION * result.swing[0]  # (N,) per unit, from the default command
    deviation = np.abs(result.unit_period / PERIOD - 1)  # nan where a unit did not cross twice
    swings = result.swing > threshold  # the guarantee: no unit comes to rest
    on_rhythm = deviation <= PERIOD_TOLERANCE  # what training must add: nan compares False
    oscillates = swings & on_rhythm
    walking = slice(2, None)  # the drawn commands
    relative = result.swing[1:] / result.swing[0]
    joint_error = np.nanmedian(np.abs(result.joint_period[walking] / PERIOD - 1), axis=1)
    params, config = file_params(model)
    margins = fixed_point_margins(params, config)
    figures = {
        "model": str(args.model), "seed": args.seed, "periods": args.periods, "judged_periods": JUDGED_PERIODS,
        "limits": {"max_speed": limits.max_speed, "max_sideways": limits.max_sideways, "max_turn": limits.max_turn},
        "default_command": [default.vx, default.vy, default.wz],
        "commands": len(drawn),
        "swing_threshold_fraction": SWING_FRACTION, "period_tolerance": PERIOD_TOLERANCE,
        "all_units_swing": {"drawn": int(swings[walking].all(axis=1).sum()),
                            "stop": bool(swings[1].all()), "default": bool(swings[0].all())},
        "all_units_oscillate": {"drawn": int(oscillates[walking].all(axis=1).sum()),
                                "stop": bool(oscillates[1].all()), "default": bool(oscillates[0].all())},
        "smallest_swing_relative": float(relative.min()),  # over stop and the drawn commands
        "smallest_swing_at": commands[1 + int(np.argmin(relative.min(axis=1)))].tolist(),
        "worst_unit_period_deviation": float(np.nanmax(deviation)) if np.isfinite(deviation).any() else math.nan,
        "units_without_period": int(np.isnan(deviation).sum()),
        "joint_period_error_median_worst": float(np.nanmax(joint_error)),
        "joint_period_error_median_worst_at": drawn[int(np.nanargmax(joint_error))].tolist(),
        "stop_off_stand_rad": float(result.off_stand[1]),
        "margins": {"oscillation": float(margins.oscillation[0]), "stationary": float(margins.stationary[0])},
        "c_range": {"reached": [float(result.c_low.min()), float(result.c_high.max())],
                    "stop": [float(result.c_low[1]), float(result.c_high[1])],
                    "allowed": [config.c_min, config.c_max]},
        "wall_s": time.perf_counter() - started,
    }
    print_figures(figures)
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    met = (figures["all_units_oscillate"]["drawn"] == len(drawn) and figures["all_units_oscillate"]["stop"]
           and config.c_min <= figures["c_range"]["reached"][0] and figures["c_range"]["reached"][1] <= config.c_max)
    print("every command oscillates, c within its range" if met else "NOT met")
    return 0 if met else 1


def print_figures(f: dict) -> None:
    limits, osc, swing = f["limits"], f["all_units_oscillate"], f["all_units_swing"]
    (low, high), (c_min, c_max) = f["c_range"]["reached"], f["c_range"]["allowed"]
    inside = c_min <= low and high <= c_max
    vector = (lambda v: f"({v[0]:+.3f} m/s, {v[1]:+.3f} m/s, {v[2]:+.3f} rad/s)")
    print(f"{f['model']}: {f['commands']} random commands within its limits (forward up to {limits['max_speed']:.3f} "
          f"m/s, sideways {limits['max_sideways']:.3f} m/s, turn {limits['max_turn']:.2f} rad/s; seed {f['seed']}), "
          f"the stop command and the default {vector(f['default_command'])}, each {f['periods']} periods from "
          f"initial_state(), the last {f['judged_periods']} judged")
    print(f"  a unit oscillates: u_e - u_f peak-to-peak above {f['swing_threshold_fraction']:.0%} of its swing "
          f"under the default command, period within {f['period_tolerance']:.0%} of 4 pi")
    rows = [
        ("commands with every unit swinging (no stable fixed point)", f"{swing['drawn']}/{f['commands']}; stop: "
                                                 f"{'yes' if swing['stop'] else 'NO'}; default: "
                                                 f"{'yes' if swing['default'] else 'NO'}"),
        ("commands with every unit swinging at the gait's period", f"{osc['drawn']}/{f['commands']}; stop: "
                                                 f"{'yes' if osc['stop'] else 'NO'}; default: "
                                                 f"{'yes' if osc['default'] else 'NO'}"),
        ("smallest unit swing / its swing at the default (stop, drawn)", f"{f['smallest_swing_relative']:.4f} at {vector(f['smallest_swing_at'])}"),
        ("worst unit period deviation", f"{100 * f['worst_unit_period_deviation']:.3f} % "
                                        f"({f['units_without_period']} unit runs without a period)"),
        ("joint angles' period error, median over joints, worst command",
         f"{100 * f['joint_period_error_median_worst']:.3f} % at {vector(f['joint_period_error_median_worst_at'])}"),
        ("stop: the angles' largest distance from the standing pose", f"{f['stop_off_stand_rad']:.2e} rad"),
        ("fixed-point margins (depend on c's range only, not on the command)",
         f"oscillation {f['margins']['oscillation']:.4f}, stationary {f['margins']['stationary']:.4f} (both > 0: "
         f"no stable fixed point)"),
        ("tonic inputs c reached over every command", f"[{low:.4f}, {high:.4f}], "
                                                      f"{'within' if inside else 'OUTSIDE'} [c_min, c_max] = "
                                                      f"[{c_min:g}, {c_max:g}]; under stop alone "
                                                      f"[{f['c_range']['stop'][0]:.4f}, {f['c_range']['stop'][1]:.4f}]"),
        ("wall time", f"{f['wall_s']:.0f} s"),
    ]
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"  {name:<{width}}  {value}")


if __name__ == "__main__":
    sys.exit(main())
