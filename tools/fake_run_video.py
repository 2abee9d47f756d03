"""A fake run filmed and tracked: the tracker's speed against the body's truth and the gait's nominal speed.

Runs `hexbot run --backend fake --duration D --video walk.mp4` (default camera: 1280x720, 30 fps),
then `hexbot track` on the video with the command the run printed, and prints:

- the tracker's mean speed and distance;
- the truth from the body odometry, measured the same way (the tracker's velocity window over
  the truth of every frame) and as distance over time;
- the IK gait's nominal speed (step length / half period);
- the run's tick jitter and bus cycle time (the filming is after the run, but the emulator
  samples its plant for the trajectory during it).

    python tools/fake_run_video.py [--duration 10] [--keep DIR]

Run by hand; not a test.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from hexbot.vision.synthetic import read_truth
from hexbot.gaits.ik import IkParams
from hexbot.vision.velocity import window_velocities


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of walking (default 10)")
    parser.add_argument("--keep", type=Path, help="write the video and its files here instead of a temporary folder")
    args = parser.parse_args()
    folder = args.keep or Path(tempfile.mkdtemp(prefix="hexbot-video-"))
    folder.mkdir(parents=True, exist_ok=True)
    video, report = folder / "walk.mp4", folder / "run.json"
    hexbot = [sys.executable, "-m", "hexbot"]
    run = subprocess.run([*hexbot, "run", "--backend", "fake", "--duration", str(args.duration), "--video", str(video),
                          "--report", str(report)], capture_output=True, text=True, check=True)
    print(run.stdout.strip())
    track_command = shlex.split(run.stdout.strip().splitlines()[-1].removeprefix("track it: "))[1:]
    tracked = json.loads(subprocess.run([*hexbot, *track_command, "--json"], capture_output=True, text=True,
                                        check=True).stdout)

    truth = read_truth(f"{video}.truth.csv")
    t = np.array([g["t"] for g in truth])
    x, y = np.array([g["x"] for g in truth]), np.array([g["y"] for g in truth])
    vx, vy = window_velocities(t, x, y, np.ones(len(t), dtype=bool))
    truth_speed = float(np.nanmean(np.hypot(vx, vy)))
    truth_distance = math.hypot(x[-1] - x[0], y[-1] - y[0])
    nominal = IkParams().speed
    r = json.loads(report.read_text())

    print("\n| figure | speed m/s | distance m |\n|---|---|---|")
    print(f"| tracker (hexbot track, floor mode) | {tracked['mean_speed']:.4f} | {tracked['distance']:.4f} |")
    print(f"| truth, windowed as the tracker | {truth_speed:.4f} | {truth_distance:.4f} |")
    print(f"| truth, distance / time | {truth_distance / (t[-1] - t[0]):.4f} | |")
    print(f"| IK gait nominal (step / half period) | {nominal:.4f} | |")
    print(f"\ntracker vs truth: speed {100 * (tracked['mean_speed'] / truth_speed - 1):+.2f} %, distance "
          f"{100 * (tracked['distance'] / truth_distance - 1):+.2f} %; truth vs nominal "
          f"{100 * (truth_speed / nominal - 1):+.2f} %; detected {100 * tracked['detection_rate']:.1f} % of "
          f"{tracked['frames']} frames")
    print(f"run: jitter p99 {r['tick_jitter_ms']['p99']:.3f} ms, bus p99 {r['bus_cycle_ms']['p99']:.3f} ms, "
          f"{r['missed_deadlines']} missed deadlines, {sum(f['count'] for f in r['faults'])} faults; "
          f"load average {os.getloadavg()[0]:.2f}")
    if not args.keep:
        print(f"(files in {folder})")


if __name__ == "__main__":
    main()
