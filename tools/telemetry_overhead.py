"""What logging costs the 50 Hz loop: tick jitter with and without `--log`, in one invocation.

Runs `hexbot run --gait ik --backend fake` alternately without and with `--log` (so a change
of machine load hits both alike), `--runs` pairs, and prints every run's tick jitter
p50/p99/max, missed deadlines and bus p99, then the median p99 of each side, the median of the
pairs' differences and their spread. The target: the p99 with the log within 0.2 ms of the p99
without. On a machine shared with other work, the runs' own spread is often larger than that:
compare the difference with it before drawing a conclusion.

    python tools/telemetry_overhead.py [--duration 15] [--runs 6]

Timing figures depend on the machine's load: the script prints the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def run(duration: float, log: Path | None, report: Path) -> dict:
    command = [sys.executable, "-m", "hexbot", "run", "--gait", "ik", "--backend", "fake",
               "--duration", str(duration), "--report", str(report)]
    if log is not None:
        command += ["--log", str(log)]
    subprocess.run(command, check=True, capture_output=True, timeout=duration + 120)
    return json.loads(report.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=15.0, help="seconds of walking a run (default: 15)")
    parser.add_argument("--runs", type=int, default=6, help="pairs of runs (default: 6)")
    args = parser.parse_args()
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    p99 = {"without": [], "with": []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.runs):
            for side in ("without", "with"):
                log = Path(tmp) / f"run{i}.mcap" if side == "with" else None
                r = run(args.duration, log, Path(tmp) / "report.json")
                j = r["tick_jitter_ms"]
                p99[side].append(j["p99"])
                size = f", log {log.stat().st_size / 1e6:.2f} MB" if log else ""
                print(f"run {i + 1} {side:7s} --log: jitter p50 {j['p50']:.3f} p99 {j['p99']:.3f} max {j['max']:.3f} ms, "
                      f"{r['missed_deadlines']} missed, bus p99 {r['bus_cycle_ms']['p99']:.3f} ms{size}", flush=True)
    without, with_log = statistics.median(p99["without"]), statistics.median(p99["with"])
    differences = [w - wo for w, wo in zip(p99["with"], p99["without"])]
    print(f"median jitter p99: without --log {without:.3f} ms, with --log {with_log:.3f} ms")
    print(f"pairs' differences (with - without): median {statistics.median(differences):+.3f} ms, "
          f"from {min(differences):+.3f} to {max(differences):+.3f} ms; spread of the runs without --log: "
          f"{min(p99['without']):.3f} to {max(p99['without']):.3f} ms (target: within 0.2 ms)")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
