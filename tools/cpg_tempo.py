"""The CPG's tempo checked: under commands beyond the stride limit, does it step at the IK gait's cadence, and walk its walk?

Beyond the stride limit both gaits step faster (docs/driving.md, "Cadence"): the IK gait shortens
its cycle by the cadence the twist needs and lifts its swings as much less, the CPG runs that many
times its Euler steps a second and is given the twist over the cadence and the lift share
(docs/cpg.md, "Tempo"). This script runs both through
the gaits as the runtime steps them (hexbot.gaits.make_gait, the shipped model unless --model),
on the robot file given (default: the shipped one), and judges two things:

1. Period. --commands twists (vx, vy, wz) drawn uniformly from the box of the CPG's limits and
   kept where they are within them (CommandLimits.load <= 1), seeded; the stop and the fastest
   forward walk besides. Under each, the gait is built afresh, walks SETTLE_S s under the command
   at 50 Hz, then JUDGED_CYCLES cycles more; every unit's u_e - u_f (from the network's state)
   must keep the period the IK gait walks that command at (its own period over
   CommandLimits.cadence), within PERIOD_TOLERANCE (hexbot.gaits.cpg.oscillation_period, mean
   over the cycles judged). Under stop the units keep the own period.
2. Fit. The command grid's held-out commands (hexbot.training.ik_grid: within the stride limit,
   never trained on), each also scaled up to the limits (the top cadence of its direction): the
   CPG's joint angles against the IK gait's under the same command, both stepped every FIT_DT s
   from their start, over JUDGED_CYCLES cycles after SETTLE_CYCLES; RMSE in the model's [0, 1]
   joint scale (its lower and span, as training judges it), at the one time shift common to all
   joints that fits best (the two gaits start at other points of the cycle). The two columns
   should agree: at k times the cadence each gait walks its stride-limit walk, its swings 1/k as
   high, k times as fast (the CPG's lower swings are its readout's lift terms, fitted on the IK
   gait's at 0.75 and 0.5 of the lift and judged at 0.6).

    python tools/cpg_tempo.py [--model FILE.pt] [--robot FILE.toml] [--commands 1000] [--seed 0]

Prints the figures; run by hand, not a test. About two minutes on one core.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from hexbot.command import STAND, Command
from hexbot.gaits import make_gait
from hexbot.gaits.cpg import oscillation_period
from hexbot.gaits.ik import IkGait, IkParams
from hexbot.robot import load_robot
from hexbot.training.ik_grid import grid_commands

SETTLE_S = 1.5  # s from the command to the first cycle judged: the cadence and the drive settle
JUDGED_CYCLES = 8
PERIOD_TOLERANCE = 0.01
TICK = 0.02  # s, the runtime's 50 Hz
FIT_DT = 0.002  # s between the samples the fit compares
SETTLE_CYCLES = 3


def drawn_commands(limits, count: int, seed: int) -> list[Command]:
    rng = np.random.default_rng(seed)
    box = np.array(limits.twist_scale)
    found = []
    while len(found) < count:
        command = Command(*(rng.uniform(-1.0, 1.0, 3) * box))
        if limits.load(command) <= 1.0:
            found.append(command)
    return found


def unit_periods(cpg_args: dict, robot, command: Command) -> tuple[np.ndarray, float]:
    """Each unit's period (s) of u_e - u_f under `command`, and the period the IK gait walks it at."""
    gait = make_gait("cpg", robot, **cpg_args)
    gait.start(command)
    for _ in range(int(SETTLE_S / TICK)):
        gait.step(TICK, command)
    wanted = gait.own_period / gait.limits.cadence(command)
    n = int(gait.model.initial_state().shape[1] - 4) // 4  # units: [u_e, u_f, v_e, v_f] then drive, gate
    swings = []
    for _ in range(int(JUDGED_CYCLES * wanted / TICK)):
        gait.step(TICK, command)
        state = gait._state[0].numpy()
        swings.append(state[:n] - state[n:2 * n])
    swings = np.array(swings)
    return np.array([oscillation_period(swings[:, i], TICK) for i in range(n)]), wanted


def trajectory(gait, command: Command, seconds: float) -> np.ndarray:
    angles = [gait.start(command)]
    angles += [gait.step(FIT_DT, command) for _ in range(int(round(seconds / FIT_DT)))]
    return np.array(angles)


def fit(cpg_args: dict, robot, command: Command, lower: np.ndarray, span: np.ndarray) -> float:
    """RMSE of the CPG's joints against the IK gait's under `command`, [0, 1] scale, best common shift."""
    teacher = IkGait(robot, IkParams())
    period = teacher.own_period / teacher.limits.cadence(command)
    seconds = (SETTLE_CYCLES + JUDGED_CYCLES + 1) * period
    cpg = (trajectory(make_gait("cpg", robot, **cpg_args), command, seconds) - lower) / span
    ik = (trajectory(teacher, command, seconds) - lower) / span
    start, length = int(SETTLE_CYCLES * period / FIT_DT), int(JUDGED_CYCLES * period / FIT_DT)
    judged = cpg[start:start + length]
    cycle = int(round(period / FIT_DT))
    return min(float(np.sqrt(np.mean((judged - ik[start + s:start + s + length]) ** 2))) for s in range(cycle))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="a CPG file (default: the shipped model)")
    parser.add_argument("--robot", help="robot file (default: the shipped one)")
    parser.add_argument("--commands", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    robot = load_robot(args.robot)
    cpg_args = {} if args.model is None else {"model": args.model}
    probe = make_gait("cpg", robot, **cpg_args)
    limits = probe.limits
    if limits is None:
        print("the model takes no command: it has no tempo to check")
        return 1
    fastest = limits.clip(Command(vx=10.0))[0]
    commands = [STAND, fastest] + drawn_commands(limits, args.commands, args.seed)
    worst, failed, beyond = 0.0, 0, 0
    for command in commands:
        periods, wanted = unit_periods(cpg_args, robot, command)
        error = float(np.max(np.abs(periods / wanted - 1.0))) if np.all(np.isfinite(periods)) else math.inf
        worst = max(worst, error)
        failed += error > PERIOD_TOLERANCE
        beyond += limits.cadence(command) > 1.0
    print(f"period: {len(commands)} commands (stop, the fastest forward {fastest.vx:.3f} m/s at "
          f"{limits.cadence(fastest):.2f} times the cadence, {args.commands} drawn, {beyond} of all beyond the stride "
          f"limit); every unit within {100 * PERIOD_TOLERANCE:g} % of the IK gait's period under "
          f"{len(commands) - failed}/{len(commands)}; worst deviation {100 * worst:.3f} %")

    lower, span = probe.model.lower[0].double().numpy(), probe.model.span[0].double().numpy()
    grid, held_out = grid_commands(IkGait(robot, IkParams()))
    stride_rows, top_rows = [], []
    for command, held in zip(grid, held_out):
        if not held:
            continue
        top = Command(*(np.array([command.vx, command.vy, command.wz]) / limits.load(command)))
        stride_rows.append(fit(cpg_args, robot, command, lower, span))
        top_rows.append((fit(cpg_args, robot, top, lower, span), limits.cadence(top)))
    fits = np.array(stride_rows)
    tops = np.array([f for f, _ in top_rows])
    cadences = np.array([k for _, k in top_rows])
    print(f"fit: {len(fits)} held-out commands, RMSE against the IK gait ([0, 1] joint scale, best common shift):")
    print(f"  at the commands (own cadence):          median {np.median(fits):.4f}, worst {fits.max():.4f}")
    print(f"  scaled to the limits ({cadences.min():.2f} to {cadences.max():.2f} times the cadence): median "
          f"{np.median(tops):.4f}, worst {tops.max():.4f}")
    met = failed == 0 and tops.max() <= 0.05 and fits.max() <= 0.05
    print("all met (periods within 1 %, fits <= 0.05)" if met else "NOT met")
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
