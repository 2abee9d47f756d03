"""How long one step of the exported CPG takes, and whether a fresh process reproduces it bit for bit.

Loads the model file with torch.jit.load alone (as the robot does), on one thread, runs a warm-up,
then times 10000 calls of forward(state, steps) -> (state, angles), each on its own with
time.perf_counter_ns, twice: one Euler step a call, and one 50 Hz tick a call (the model's
steps per tick, 10 for the 0.94 s gait, fused into one call as CpgGait runs it). Median and p99
per call, and per Euler step, against targets of median <= 30 us and p99 <= 150 us a step: a
50 Hz tick's 10 steps then take at most 0.3 ms (median) and 1.5 ms (p99) of the 20 ms tick, which
the bus cycle (3.5 ms of wire time at least) and the rest of the loop share.
Then a fresh Python process loads the same file and runs DIGEST_STEPS steps from
initial_state(); the SHA-256 of its angles must equal the one the training process computed
before export (kept in the file's training metadata, "output_digest") and this process's. The
stored digest holds only where MKL computes as it did in training: for the shipped model on an
AVX-512 machine, run with MKL_ENABLE_INSTRUCTIONS=SSE4_2 (docs/facts.md, "TorchScript").

    python tools/cpg_step.py [--model hexbot/gaits/cpg_default.pt] [--steps 10000]

Prints the figures; run by hand, not a test.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "hexbot" / "gaits" / "cpg_default.pt"
WARMUP_STEPS = 1000
MEDIAN_TARGET_US, P99_TARGET_US = 30.0, 150.0


def trace_digest(model_path: str, steps: int) -> str:
    """SHA-256 of the angles of `steps` steps from initial_state() of the file, loaded here."""
    from hexbot.gaits.cpg_training.export import output_digest

    torch.set_num_threads(1)
    return output_digest(torch.jit.load(model_path, map_location="cpu"), steps)


def time_calls(model_path: str, calls: int, steps_per_call: int) -> list[float]:
    """Wall time (microseconds) of each of `calls` calls of `steps_per_call` steps, after a warm-up."""
    torch.set_num_threads(1)
    model = torch.jit.load(model_path, map_location="cpu")
    times = []
    with torch.no_grad():
        state = model.initial_state()
        for _ in range(WARMUP_STEPS):  # TorchScript profiles and optimizes the first runs
            state, _ = model(state, steps_per_call)
        for _ in range(calls):
            start = time.perf_counter_ns()
            state, _ = model(state, steps_per_call)
            times.append((time.perf_counter_ns() - start) / 1e3)
    return times


def steps_per_tick(model_path: str, rate_hz: float = 50.0) -> int:
    model = torch.jit.load(model_path, map_location="cpu")
    return round(model.steps_per_second / rate_hz)


def fresh_process_digest(model_path: str, steps: int) -> str:
    code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import cpg_step; "
            f"print(cpg_step.trace_digest({model_path!r}, {steps}))")
    return subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.strip()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    parser.add_argument("--steps", type=int, default=10000)
    args = parser.parse_args()
    path = str(args.model)

    met = True
    tick = steps_per_tick(path)
    for per_call, what in ((1, "one Euler step a call"), (tick, f"one 50 Hz tick ({tick} steps) a call")):
        times = sorted(time_calls(path, args.steps, per_call))
        median, p99 = statistics.median(times), times[min(len(times) - 1, int(0.99 * len(times)))]
        step_median, step_p99 = median / per_call, p99 / per_call
        met = met and step_median <= MEDIAN_TARGET_US and step_p99 <= P99_TARGET_US
        print(f"{path}, {args.steps} calls on 1 thread, {what}: per call median {median:.1f} us, p99 {p99:.1f} us, "
              f"max {times[-1]:.1f} us; per Euler step median {step_median:.1f} us (target <= {MEDIAN_TARGET_US:g}), "
              f"p99 {step_p99:.1f} us (target <= {P99_TARGET_US:g})")

    stored = json.loads(torch.jit.load(path, map_location="cpu").training_report)["output_digest"]
    steps = stored["steps"]
    mine, fresh = trace_digest(path, steps), fresh_process_digest(path, steps)
    same = mine == fresh == stored["sha256"]
    met = met and same
    print(f"{steps} steps from initial_state(): training process {stored['sha256'][:16]}..., this process "
          f"{mine[:16]}..., fresh process {fresh[:16]}...: {'bit-identical' if same else 'DIFFERENT'}")
    print("all met" if met else "NOT met")
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
