"""Rewrite a version 3 hexbot CPG file as version 4 from its own trained parameters, and compare the two.

A version 3 file's step feeds its drive and gate to the units' tonic inputs through learned gains
K; version 4 has no such pathway (hexbot.gaits.cpg_command). A file whose gains are all zero (as
phase (d) leaves them when it keeps the least-squares readout, as for the model hexbot shipped
in version 3) runs the same network in both: this script reads the file's buffers (the units' a
= dt/Tr, b = dt/Ta, beta, inhibition and tonic inputs c_min + c_span sigmoid(c_hat); the readout
polynomial; the standing pose; the drive's rate) and its metadata, builds the version 4 step and
policy from them, and writes it with the training report the file had (its figures measured on
the version 3 step, as its "upgraded" entry says), the output digest taken again here
(hexbot.training.export.output_digest) as the training process takes it. A file with a nonzero gain
is refused: only its own step walks it, and it loads as it is.

Then both files, loaded with torch.jit.load, are run side by side from initial_state() in 50 Hz
ticks, through the warm-up under the walking command the digest is taken under (command_scale's
vx), then under the stop, the default command and --commands random commands within the limits
(tools/cpg_commands.py's draw), each held for --seconds: the largest joint difference over each.
The two differ where version 4 rounds differently (its Euler step and its readout are matrix
products), where it rounds the command to its grid of 1/R (a drive up to half of 1/R off), and
where version 3's drive and gate, added up in floats, reach their ends a step or two later (after
a stop from the fastest forward walk, its drive is zero 236 Euler steps on and its gate 471;
version 4's 235 and 469).

    python tools/cpg_upgrade.py OLD.pt NEW.pt [--commands 20] [--seconds 2] [--seed 0]

Run by hand, not a test.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from hexbot.gaits.cpg import CPGConfig, CPGParams
from hexbot.gaits.cpg_command import SteerableStep
from hexbot.gaits.cpg_model import CpgPolicy, command_limits, export_cpg
from hexbot.gaits.ik import IkParams
from hexbot.robot import load_robot
from hexbot.training.export import DIGEST_STEPS, digest_command, output_digest

from cpg_commands import draw_commands  # tools/ is the script's directory, first on sys.path

TICK_STEPS = 10  # Euler steps of a 50 Hz tick of the 0.94 s gait


def upgraded(old) -> CpgPolicy:
    """The version 4 policy of a loaded version 3 file whose tonic gains are zero."""
    if int(old.version) != 3:
        raise ValueError(f"a version {int(old.version)} file, not version 3")
    step = old.step
    if bool(step.tonic_gain.any()):
        raise ValueError("its tonic gains are not zero: only its own version 3 step walks it")
    n, dt = int(step.n_units), float(step.dt)
    inhibition = step.inhibition
    params = CPGParams(ta=(dt / step.b)[None], tr=(dt / step.a)[None], w_fe=inhibition[0, n].reshape(1, 1),
                       beta=step.beta[None], w=inhibition[:n, :n][None],
                       c=(step.c_min + step.c_span * torch.sigmoid(step.c_hat)).reshape(1, 2, n),
                       w_out=step.w_out[None], b_out=step.b_out[None])
    config = CPGConfig(parametrization="raw", dt=dt, c_min=float(step.c_min),
                       c_max=float(step.c_min + step.c_span))
    new_step = SteerableStep(params, config, step.w_out, step.b_out, step.powers, step.stand,
                             round(1.0 / float(step.rate)), takes_command=bool(step.takes_command))
    for name in ("a", "b", "beta", "inhibition", "c_min", "c_span"):
        if not torch.equal(getattr(new_step, name), getattr(step, name)):
            raise ValueError(f"its {name} did not come through bit for bit")
    lower = old.lower[0].double().numpy()  # float32 values, whose sum and difference float64 keeps exact
    limits = command_limits(old)
    command = {} if limits is None else {"command_scale": tuple(float(x) for x in old.command_scale[0]),
                                         "command_limits": limits}
    return CpgPolicy(new_step, list(old.joint_names), lower, lower + old.span[0].double().numpy(),
                     period=float(old.period), warmup_steps=int(old.warmup_steps),
                     training_report=json.loads(old.training_report), **command)


def write(old_path: Path, new_path: Path) -> None:
    old = torch.jit.load(str(old_path), map_location="cpu")
    policy = upgraded(old)
    report = json.loads(old.training_report)
    report["output_digest"] = {"steps": DIGEST_STEPS, "sha256": output_digest(policy, DIGEST_STEPS)}
    report["upgraded"] = {"from_version": 3, "to_version": 4, "figures_measured_on_version": 3}
    policy.training_report = json.dumps(report)
    export_cpg(policy, new_path)


@torch.no_grad()
def differences(old, new, schedule: list[tuple[torch.Tensor, int]]) -> list[float]:
    """The largest joint difference (rad) of the two files run side by side from initial_state(),
    a 50 Hz tick a call, over each (command, ticks) of the schedule in turn."""
    states = [old.initial_state(), new.initial_state()]
    worst = []
    for command, ticks in schedule:
        worst.append(0.0)
        for _ in range(ticks):
            (s_old, a_old), (s_new, a_new) = old(states[0], command, TICK_STEPS), new(states[1], command, TICK_STEPS)
            states = [s_old, s_new]
            worst[-1] = max(worst[-1], float((a_old - a_new).abs().max()))
    return worst


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old", type=Path, help="a version 3 hexbot CPG file")
    parser.add_argument("new", type=Path, help="where to write it as version 4")
    parser.add_argument("--commands", type=int, default=20, help="random commands within the limits")
    parser.add_argument("--seconds", type=float, default=2.0, help="how long each command is held")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    try:
        write(args.old, args.new)
    except ValueError as e:
        print(f"{args.old}: not upgraded: {e}", file=sys.stderr)
        return 1
    old, new = (torch.jit.load(str(path), map_location="cpu") for path in (args.old, args.new))
    stored = json.loads(new.training_report)["output_digest"]
    reloaded = output_digest(new, DIGEST_STEPS)
    print(f"{args.new}: version {new.version}, output digest {stored['sha256'][:16]}... "
          f"({'reproduced' if reloaded == stored['sha256'] else 'NOT reproduced'} by the file as loaded)")
    walk = digest_command(old)
    warmup_ticks = round(int(old.warmup_steps) / TICK_STEPS)
    ticks_each = round(args.seconds * 50)
    limits = command_limits(old)
    held = []
    if limits is not None:
        default = limits.clip(IkParams().default_command(load_robot()))[0]
        held = [torch.zeros(1, 3), torch.tensor([[default.vx, default.vy, default.wz]])]
        held += [torch.tensor(c[None], dtype=torch.float32) for c in draw_commands(limits, args.commands, args.seed)]
    worst = differences(old, new, [(walk, warmup_ticks)] + [(command, ticks_each) for command in held])
    print(f"largest joint difference, version 3 against version 4, run side by side in 50 Hz ticks: "
          f"{worst[0]:.2e} rad over the warm-up ({warmup_ticks} ticks under {walk.tolist()[0]})")
    if held:
        print(f"  then {ticks_each} ticks each: the stop {worst[1]:.2e} rad, the default {worst[2]:.2e} rad, "
              f"{len(held) - 2} random commands {max(worst[3:], default=0.0):.2e} rad at worst")
    return 0 if reloaded == stored["sha256"] else 1


if __name__ == "__main__":
    sys.exit(main())
