"""Rewrite a version 4 or 5 hexbot CPG file as a version 5 file of this hexbot's step: its network
and readout as they are, for a version 4 file with the readout's terms in the swings' lift deficit
fitted as phase (d) fits them; then compare the two.

Beyond the stride limit the IK gait steps faster and lifts its swings 1/k as high at k times its
cadence (hexbot.gaits.ik); a version 5 file follows it there through terms of its readout in the
lift deficit (hexbot.gaits.cpg_command), which a version 4 file lacks, so it steps at its own
cadence only. This script reads the file's buffers (the units' a = dt/Tr, b = dt/Ta, beta,
inhibition and tonic inputs c; the readout polynomial; the standing pose), rebuilds them in a
command pathway (hexbot.training.steering's CommandPathway.of_step, which checks they come through
bit for bit) and writes the policy of its frozen step (hexbot.gaits.cpg_command's SteerableStep,
the code a file runs is saved in it) with the file's training report, marked "upgraded", and the
output digest taken again here as the training process takes it.

A version 4 file gets its lift terms: the script records the IK gait's lifts on the default robot
as `hexbot record-ik --grid` does (hexbot.training.ik_grid's record_lifts, with the file's joint
range), fits the lift terms on the trained ones at the phase shift of the file's training report
(hexbot.training.steering's fit_lifts), judges the held-out ones (judge_lifts) and adds both to
the report's phase (d) (the rest was measured on the file as it was). A version 5 file keeps its
terms: it is stepped by this hexbot's code, the same operations but where a newer step sums them in
another order (the report's figures were measured on the file as it was).

Then both files are run side by side from initial_state() in 50 Hz ticks (hexbot.gaits.cpg_model's
contract), through the warm-up under the walking command the digest is taken under, then under
the stop, the default command and --commands random commands within the limits, each held for
--seconds: the largest joint difference over each, which the terms in the lift deficit leave at
zero (they are zero at the own lift), and another order of sums at its rounding.

    python tools/cpg_upgrade.py OLD.pt NEW.pt [--commands 20] [--seconds 2] [--seed 0]

Run by hand, not a test. About two minutes for a version 4 file, most of it recording the lifts;
seconds for a version 5 one.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from hexbot.gaits.cpg_model import CpgPolicy, command_limits, export_cpg
from hexbot.gaits.ik import IkParams
from hexbot.robot import load_robot
from hexbot.training.evaluation import scripted
from hexbot.training.export import DIGEST_STEPS, digest_command, output_digest
from hexbot.training.ik_grid import record_lifts
from hexbot.training.settings import SteeringConfig
from hexbot.training.steering import CommandPathway, fit_lifts, judge_lifts

from cpg_commands import draw_commands  # tools/ is the script's directory, first on sys.path

TICK_STEPS = 10  # Euler steps of a 50 Hz tick of the 0.94 s gait


def upgraded(old, config: SteeringConfig = SteeringConfig()) -> CpgPolicy:
    """The version 5 policy of a loaded version 4 or 5 file (module docstring), its report amended."""
    version = int(old.version)
    if version not in (4, 5):
        raise ValueError(f"a version {version} file, not version 4 or 5")
    limits = command_limits(old)
    if limits is None:
        raise ValueError("it takes no command: there is no stride limit to step faster beyond")
    report = json.loads(old.training_report)
    pathway = CommandPathway.of_step(old.step, config.lift_degree)
    lower = old.lower[0].double().numpy()  # float32 values, whose sum and difference float64 keeps exact
    upper = lower + old.span[0].double().numpy()
    if version == 4:
        (phase,) = [p for p in report["phases"] if p["name"] == "command"]
        lifts = record_lifts(load_robot(), lower, upper)  # on the default robot, the file's range
        scale = old.command_scale[0].double().numpy()
        phase["notes"].update(fit_lifts(pathway, lifts, scale, int(phase["notes"]["shift_steps"]), config))
        phase["evaluation"]["lifts"] = judge_lifts(scripted(pathway.freeze()), lifts, scale, config)
        measured = "the command phase's lift fit and its evaluation's lifts"
    else:
        measured = "nothing: its terms are the file's, the step this hexbot's"
    report["upgraded"] = {"from_version": version, "to_version": 5, "figures_measured_on_version": version,
                          "measured_on_version_5": measured, "before": report.get("upgraded")}
    policy = CpgPolicy(pathway.freeze(), list(old.joint_names), lower, upper,
                       period=float(old.period), warmup_steps=int(old.warmup_steps), training_report=report,
                       command_scale=tuple(float(x) for x in old.command_scale[0]), command_limits=limits)
    report["output_digest"] = {"steps": DIGEST_STEPS, "sha256": output_digest(policy, DIGEST_STEPS)}
    policy.training_report = json.dumps(report)
    return policy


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
    parser.add_argument("old", type=Path, help="a version 4 or 5 hexbot CPG file")
    parser.add_argument("new", type=Path, help="where to write it as a version 5 file of this hexbot's step")
    parser.add_argument("--commands", type=int, default=20, help="random commands within the limits")
    parser.add_argument("--seconds", type=float, default=2.0, help="how long each command is held")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    old = torch.jit.load(str(args.old), map_location="cpu")
    try:
        policy = upgraded(old)
    except ValueError as e:
        print(f"{args.old}: not upgraded: {e}", file=sys.stderr)
        return 1
    export_cpg(policy, args.new)
    new = torch.jit.load(str(args.new), map_location="cpu")
    report = json.loads(new.training_report)
    (phase,) = [p for p in report["phases"] if p["name"] == "command"]
    if int(old.version) == 4:
        worst = phase["evaluation"]["lifts"]["worst"]
        print(f"lifts: fitted on {phase['notes']['lifts_trained']} (rmse {phase['notes']['lift_fit_rmse']:.4f}), "
              f"{phase['notes']['lifts_held_out']} held out: free-run rmse up to {worst['rmse']:.4f}, "
              f"frequency error up to {worst['frequency_error']:.2e}")
    stored = report["output_digest"]
    reloaded = output_digest(new, DIGEST_STEPS)
    print(f"{args.new}: version {new.version}, output digest {stored['sha256'][:16]}... "
          f"({'reproduced' if reloaded == stored['sha256'] else 'NOT reproduced'} by the file as loaded)")
    walk = digest_command(old)
    warmup_ticks = round(int(old.warmup_steps) / TICK_STEPS)
    ticks_each = round(args.seconds * 50)
    limits = command_limits(old)
    default = limits.clip(IkParams().default_command(load_robot()))[0]
    held = [torch.zeros(1, 3), torch.tensor([[default.vx, default.vy, default.wz]])]
    held += [torch.tensor(c[None], dtype=torch.float32) for c in draw_commands(limits, args.commands, args.seed)]
    worst = differences(old, new, [(walk, warmup_ticks)] + [(command, ticks_each) for command in held])
    print(f"largest joint difference, the old file against the new, run side by side in 50 Hz ticks: "
          f"{worst[0]:.2e} rad over the warm-up ({warmup_ticks} ticks under {walk.tolist()[0]})")
    print(f"  then {ticks_each} ticks each: the stop {worst[1]:.2e} rad, the default {worst[2]:.2e} rad, "
          f"{len(held) - 2} random commands {max(worst[3:], default=0.0):.2e} rad at worst")
    return 0 if reloaded == stored["sha256"] else 1


if __name__ == "__main__":
    sys.exit(main())
