"""How long one step of the exported CPG takes, and whether a fresh process reproduces it bit for bit.

Loads the model file with torch.jit.load alone (as the robot does), on one thread, runs a warm-up,
then times 10000 calls of forward -> (state, angles), each on its own with time.perf_counter_ns:
one Euler step a call, and one 50 Hz tick a call (the model's steps per tick, 10 for the 0.94 s
gait, fused into one call as CpgGait runs it). A file that takes a command (version 3 to 5) runs
forward(state, command, steps) under the fastest forward walk it was trained on (command_scale's
vx, the command its digest is taken under; for a file that lifts, with the lift share 1, as
CpgGait gives it at the own cadence); a version 2 file forward(state, steps), as it takes
no command. For a model that takes a command, ticks are also timed under a command that changes
every tick (full and half speed in turn, and a lift share of 1 and 0.5), so that the drive and the
gate never settle: a version 4 or 5 file then moves them in closed form once a call, and a version
3 file at every Euler step, recomputing its tonic inputs (a steady command leaves them as they
are, and a file saved by this hexbot reads through the readout it kept there:
hexbot.gaits.cpg_command). Median and p99 per call, and per Euler step, against targets of median <= 30 us and
p99 <= 150 us a step: a 50 Hz tick's 10 steps then take at most 0.3 ms (median) and 1.5 ms (p99)
of the 20 ms tick, which the bus cycle (3.5 ms of wire time at least) and the rest of the loop
share. The same figures are taken of other files (--compare, default the model shipped before
steering, tests/data/cpg_v2.pt, and the one shipped before version 4, tests/data/cpg_v3.pt) in the
same run, and printed beside them; the targets are judged on --model. The files take turns, ROUNDS
rounds of a share of each row's calls each, so that a machine whose speed wanders over the run
(a loaded one, or one whose clock moves) slows them alike.
Then, for each file, a fresh Python process loads it and runs DIGEST_STEPS steps from
initial_state() (under the same walking command for a file that takes one:
hexbot.training.export.output_digest); the SHA-256 of its angles must equal the one the exporting
process computed (kept in the file's training metadata, "output_digest") and this process's. The
stored digest holds only where MKL computes as the exporting process did: for the model shipped
in version 3 on an AVX-512 machine, run with MKL_ENABLE_INSTRUCTIONS=SSE4_2 (docs/facts.md,
"TorchScript").

    python tools/cpg_step.py [--model hexbot/gaits/cpg_default.pt] [--compare FILE ...] [--steps 10000]

Prints the figures; run by hand, not a test.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MODEL = ROOT / "hexbot" / "gaits" / "cpg_default.pt"
COMPARED = [ROOT / "tests" / "data" / "cpg_v2.pt", ROOT / "tests" / "data" / "cpg_v3.pt"]
WARMUP_STEPS = 1000
ROUNDS = 10
MEDIAN_TARGET_US, P99_TARGET_US = 30.0, 150.0


@dataclass
class Timing:
    """Wall times of one way of calling a model, microseconds a call, in the order taken."""

    what: str
    steps_per_call: int
    times: list[float]

    @property
    def median(self) -> float:
        return statistics.median(self.times)

    @property
    def p99(self) -> float:
        return sorted(self.times)[min(len(self.times) - 1, int(0.99 * len(self.times)))]

    def met(self) -> bool:
        return self.median / self.steps_per_call <= MEDIAN_TARGET_US and self.p99 / self.steps_per_call <= P99_TARGET_US


def load(model_path: str):
    """The file as torch.jit.load gives it, a version 2 file seen through the later versions' contract."""
    from hexbot.gaits.cpg_model import with_command

    return with_command(torch.jit.load(model_path, map_location="cpu"))


def trace_digest(model_path: str, steps: int) -> str:
    """SHA-256 of the angles of `steps` steps from initial_state() of the file, loaded here."""
    from hexbot.training.export import output_digest

    torch.set_num_threads(1)
    return output_digest(load(model_path), steps)


class Caller:
    """One way of calling a model, timed a share at a time: its state goes on from share to share."""

    def __init__(self, what: str, model, steps_per_call: int, commands: list[torch.Tensor]):
        self.model, self.steps_per_call, self.commands = model, steps_per_call, commands
        self.timing = Timing(what, steps_per_call, [])
        with torch.no_grad():
            self.state = model.initial_state()
            for i in range(WARMUP_STEPS):  # TorchScript profiles and optimizes the first runs
                self.state, _ = model(self.state, commands[i % len(commands)], steps_per_call)

    @torch.no_grad()
    def time(self, calls: int) -> None:
        """Time `calls` more calls, each under the next of the commands in turn (microseconds)."""
        for _ in range(calls):
            command = self.commands[len(self.timing.times) % len(self.commands)]
            start = time.perf_counter_ns()
            self.state, _ = self.model(self.state, command, self.steps_per_call)
            self.timing.times.append((time.perf_counter_ns() - start) / 1e3)


def callers(model_path: str) -> list[Caller]:
    """One Euler step a call and one 50 Hz tick a call under the walking command; for a model
    that takes a command, also ticks under a command that changes every tick."""
    from hexbot.gaits.cpg_model import lifts
    from hexbot.training.export import digest_command

    model = load(model_path)
    tick = round(model.steps_per_second / 50.0)
    walk = digest_command(model)  # the fastest forward walk it was trained on (zero: takes none)
    if lifts(model):
        walk = torch.cat([walk, torch.ones(1, 1)], 1)
    found = [Caller("one Euler step a call", model, 1, [walk]),
             Caller(f"one 50 Hz tick ({tick} steps) a call", model, tick, [walk])]
    if model.command_limits:
        # Full and half speed in turn: the drive never reaches its target.
        found.append(Caller("one tick a call, the command changing every tick", model, tick, [walk, walk / 2]))
    return found


def timings(paths: list[str], calls: int) -> dict[str, list[Timing]]:
    """Each file's timings (`callers`), the files taking turns over ROUNDS rounds."""
    torch.set_num_threads(1)
    found = {path: callers(path) for path in paths}
    for round_ in range(ROUNDS):
        share = calls * (round_ + 1) // ROUNDS - calls * round_ // ROUNDS
        for caller in (c for path in paths for c in found[path]):
            caller.time(share)
    return {path: [caller.timing for caller in row] for path, row in found.items()}


def fresh_process_digest(model_path: str, steps: int) -> str:
    code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import cpg_step; "
            f"print(cpg_step.trace_digest({model_path!r}, {steps}))")
    return subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.strip()


def digest_check(model_path: str) -> bool:
    """Whether this process and a fresh one reproduce the digest the exporting process stored."""
    stored = json.loads(torch.jit.load(model_path, map_location="cpu").training_report)["output_digest"]
    steps = stored["steps"]
    mine, fresh = trace_digest(model_path, steps), fresh_process_digest(model_path, steps)
    same = mine == fresh == stored["sha256"]
    print(f"{model_path}: {steps} steps from initial_state(): stored at export {stored['sha256'][:16]}..., this "
          f"process {mine[:16]}..., fresh process {fresh[:16]}...: {'bit-identical' if same else 'DIFFERENT'}")
    return same


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    parser.add_argument("--compare", type=Path, nargs="*", default=COMPARED,
                        help="models timed beside it (default: the ones shipped before steering and before version 4)")
    parser.add_argument("--steps", type=int, default=10000, help="calls timed per row")
    args = parser.parse_args()
    paths = [str(args.model)] + [str(path) for path in args.compare]
    rows = timings(paths, args.steps)

    print(f"{args.steps} calls a row on 1 thread, microseconds; targets per Euler step: median <= "
          f"{MEDIAN_TARGET_US:g}, p99 <= {P99_TARGET_US:g} (met is judged on --model)")
    names = [f"{path} (v{int(load(path).version)})" for path in paths]
    print(f"  {'':<50}" + "".join(f"  {name[-44:]:>44}" for name in names))
    print(f"  {'':<50}" + "  {:>44}".format("call median / p99, Euler step median / p99") * len(paths))
    longest = max(rows.values(), key=len)  # a steerable model has one row more
    for row, what in enumerate(timing.what for timing in longest):
        cells = []
        for path in paths:
            found = rows[path]
            if row < len(found):
                t = found[row]
                cells.append(f"{t.median:.1f} / {t.p99:.1f}, {t.median / t.steps_per_call:.1f} / "
                             f"{t.p99 / t.steps_per_call:.1f}")
            else:
                cells.append("- (takes no command)")
        print(f"  {what:<50}" + "".join(f"  {cell:>44}" for cell in cells))
    met = all(t.met() for t in rows[paths[0]])
    for path in paths:
        met = digest_check(path) and met
    print("all met" if met else "NOT met")
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
