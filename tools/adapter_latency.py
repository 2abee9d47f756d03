"""The feedback reads that fit a 50 Hz tick behind an FTDI adapter's latency timer.

Runs `hexbot run --backend fake --adapter-latency MS` for each latency asked (the fake robot
behind an emulated FTDI adapter, hexbot.fakes.servos.timing.LatencyTimer) and prints one
Markdown row each: how the run ended, missed deadlines, reads per second, the oldest servo's
feedback age p50/p99, bus and jitter p99, and whether the run told the user to set the timer to
1 ms, and the host's CPU steal during the run. Figures depend on the machine's load; run it on a
quiet machine.

    python tools/adapter_latency.py [--latencies 1,4,16] [--duration 30]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path


def cpu_times() -> list[int]:
    """The machine's CPU time so far by kind (Linux /proc/stat: user, nice, system, idle, iowait,
    irq, softirq, steal), in clock ticks."""
    with open("/proc/stat") as stat:
        return [int(v) for v in stat.readline().split()[1:9]]


def run(latency_ms: float, duration: float, report: Path) -> tuple[dict, str, float]:
    """One fake run behind the emulated adapter: its JSON report, what it printed on stderr, and
    the share of the machine's CPU time the host took for itself meanwhile (steal, from a shared
    virtual machine: when it is high, the run's process stood still at times and missed ticks)."""
    before = cpu_times()
    result = subprocess.run([sys.executable, "-m", "hexbot", "run", "--backend", "fake", "--duration", f"{duration:g}",
                             "--adapter-latency", f"{latency_ms:g}", "--report", str(report)],
                            capture_output=True, text=True)
    if not report.exists():
        raise SystemExit(f"the run at {latency_ms:g} ms wrote no report:\n{result.stderr}")
    spent = [b - a for a, b in zip(before, cpu_times())]
    return json.loads(report.read_text()), result.stderr, spent[7] / max(1, sum(spent))


def row(latency_ms: float, report: dict, stderr: str, steal: float) -> str:
    ages = report["feedback_age"]
    told = "yes" if "latency timer to 1 ms" in stderr else "no"
    ended = report["ended"] if len(report["ended"]) < 60 else report["ended"][:57] + "..."
    return (f"| {latency_ms:g} | {ended} | {report['missed_deadlines']} | {report['reads_per_s']:.0f} | "
            f"{max(a['p50_s'] for a in ages):.3f} | {max(a['p99_s'] for a in ages):.3f} | "
            f"{report['bus_cycle_ms']['p99']:.1f} | {report['tick_jitter_ms']['p99']:.1f} | "
            f"{sum(f['count'] for f in report['faults'])} | {told} | {100 * steal:.0f} % |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--latencies", default="1,4,16", help="latency timers to emulate, ms (default 1,4,16)")
    parser.add_argument("--duration", type=float, default=30.0, help="s of walking a run (default 30)")
    args = parser.parse_args()
    print("| latency timer, ms | ended | missed deadlines | reads/s | feedback age p50, s (oldest servo) | "
          "feedback age p99, s (oldest servo) | bus p99, ms | jitter p99, ms | failed reads | told to set 1 ms | "
          "CPU steal |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for latency in (float(text) for text in args.latencies.split(",")):
            report, stderr, steal = run(latency, args.duration, Path(tmp) / f"report-{latency:g}.json")
            print(row(latency, report, stderr, steal), flush=True)


if __name__ == "__main__":
    main()
