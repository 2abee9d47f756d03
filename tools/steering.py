"""The steering table: does the simulated robot walk what it is commanded?

Runs a gait (the IK gait, or with --gait cpg the steerable CPG) on the simulated robot (`hexbot run
--backend sim --fast --video`) under
commands: forward at 0.05, 0.10 and 0.15 m/s, sideways at 0.05 m/s, turning on the spot at
0.3 rad/s, an arc of 0.10 m/s and 0.3 rad/s, and a scripted sequence (stand, forward, turn,
sideways, stop). Each walk is measured twice: by the camera tracker on the rendered video (as
`hexbot track` measures a real robot's) and by the simulator's truth of the trunk. Speeds, turn
rates and the arc's radius are taken over the walk after its first STEADY_AFTER seconds (the
body settling onto the gait); the sequence is judged at every change of command: how far the
trunk dropped below its height just before the change, and how far it tipped from level.

    python tools/steering.py --out /tmp/steering        # prints the table, writes steering.json
    python tools/steering.py --gait cpg --out /tmp/steering-cpg [--model FILE.pt]

Prints a markdown table (docs/simulation.md, "Steering", holds one); takes a few minutes.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hexbot.assembly import RunSpec, run
from hexbot.command import STAND, Command
from hexbot.command.sources import Script, ScriptStep
from hexbot.sim.recording import read_truth_rows

STEADY_AFTER = 1.0  # s of each walk left out of its speed: the trunk settles onto the gait
TRANSITION = 1.0  # s after a change of command judged for drop and tilt (and the same before, for the level)


@dataclass(frozen=True)
class Case:
    name: str
    steps: tuple[tuple[Command, float], ...]  # (command, seconds)
    measure: str  # "speed", "turn", "arc" or "sequence"
    wanted: float = 0.0  # what the walk should measure: m/s, rad/s, or the arc's radius in m (none for a sequence)


CASES = (
    Case("forward 0.05 m/s", ((Command(vx=0.05), 10.0),), "speed", 0.05),
    Case("forward 0.10 m/s", ((Command(vx=0.10), 10.0),), "speed", 0.10),
    Case("forward 0.15 m/s", ((Command(vx=0.15), 10.0),), "speed", 0.15),
    Case("sideways 0.05 m/s", ((Command(vy=0.05), 10.0),), "speed", 0.05),
    Case("turn 0.3 rad/s", ((Command(wz=0.3), 10.0),), "turn", 0.3),
    Case("arc 0.10 m/s, 0.3 rad/s", ((Command(vx=0.10, wz=0.3), 6.0),), "arc", 0.10 / 0.3),
    Case("sequence", ((STAND, 2.0), (Command(vx=0.10), 4.0), (Command(wz=0.3), 4.0), (Command(vy=0.05), 4.0),
                      (STAND, 3.0)), "sequence"),
)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("steering"), help="folder for the videos and the JSON")
    parser.add_argument("--seed", type=int, default=0, help="the simulated world's draw (default 0, nominal)")
    parser.add_argument("--gait", default="ik", choices=("ik", "cpg"), help="the gait to steer (default ik)")
    parser.add_argument("--model", type=Path, help="--gait cpg: the CPG file (default: the shipped model)")
    parser.add_argument("--pattern", default="tripod", help="the IK gait's pattern (default tripod)")
    parser.add_argument("--only", help="run only the cases whose name contains this")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for case in CASES:
        if args.only and args.only not in case.name:
            continue
        began = time.perf_counter()
        result = measure(case, args)
        result["wall_s"] = round(time.perf_counter() - began, 1)
        results.append(result)
        print(f"{case.name}: {json.dumps(result)}", file=sys.stderr)
    (args.out / "steering.json").write_text(json.dumps(results, indent=2) + "\n")
    print(table(results))
    return 0


def measure(case: Case, args) -> dict:
    """Run one case on the simulator and measure it by the truth and by the camera."""
    from hexbot.experiment.filmed import track_film
    from hexbot.vision.velocity import VelocityWindow

    slug = case.name.split(" ")[0] + "".join(c for c in case.name if c.isdigit())
    video = args.out / f"{slug}.mp4"
    duration = sum(seconds for _, seconds in case.steps)
    source = Script(tuple(ScriptStep(command, seconds) for command, seconds in case.steps), case.name)
    spec = RunSpec(gait=args.gait, model=args.model, backend="sim", fast=True, duration=duration, video=video,
                   seed=args.seed, pattern=args.pattern if args.gait == "ik" else None)
    outcome = run(spec, warn=lambda line: print(f"warning: {line}", file=sys.stderr), commands=lambda gait: source)
    rows = read_truth_rows(video.with_name(video.name + ".sim") / "truth.csv")
    start, end = _walk_window(outcome)
    truth = np.array([(r.t - start, r.x, r.y, r.z, r.roll, r.pitch, r.yaw) for r in rows if start <= r.t <= end])
    result = {"case": case.name, "gait": args.gait, "measure": case.measure, "wanted": case.wanted,
              "command": [c.line() for c, _ in case.steps],
              "ended": outcome.report.ended, "falls": outcome.summary["sim"]["truth"]["falls"]}
    if case.measure == "sequence":
        result.update(_transitions(truth, case.steps))
        return result
    result["truth"] = _figures(case, truth[:, 0], truth[:, 1], truth[:, 2], truth[:, 6])
    if outcome.film is not None:
        track_film(outcome.film, args.out / f"{slug}.track.csv", VelocityWindow())
        camera = _camera_rows(args.out / f"{slug}.track.csv")
        if len(camera):
            result["camera"] = _figures(case, *camera.T)
    return result


def _walk_window(outcome) -> tuple[float, float]:
    """The walk phase on the simulator's clock, as the sim backend told it to the truth."""
    walk = outcome.summary["sim"]["walk"]
    return walk["start"], walk["end"]


def _camera_rows(path: Path) -> np.ndarray:
    """The tracker's detected rows: t, x, y, yaw (floor frame: any rigid placement of the world's)."""
    with path.open(newline="") as f:
        rows = [(float(r["t"]), float(r["x"]), float(r["y"]), float(r["yaw"])) for r in csv.DictReader(f)
                if r["detected"] in ("1", "True", "true")]
    return np.array(rows).reshape(-1, 4)


def _figures(case: Case, t: np.ndarray, x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> dict:
    """Speed and heading, turn rate, or the arc's radius, over the steady part of a walk."""
    steady = t >= STEADY_AFTER
    t, x, y, yaw = t[steady], x[steady], y[steady], np.unwrap(yaw[steady])
    turn = float(np.polyfit(t, yaw, 1)[0])  # rad/s, the slope of the heading
    if case.measure == "speed":
        dx, dy = x[-1] - x[0], y[-1] - y[0]
        heading = math.degrees(math.remainder(math.atan2(dy, dx) - yaw[0], math.tau))
        return {"speed": math.hypot(dx, dy) / (t[-1] - t[0]), "heading_deg": heading, "turn": turn}
    if case.measure == "turn":
        return {"turn": turn, "drift_m": float(math.hypot(x[-1] - x[0], y[-1] - y[0]))}
    centre, radius = _circle(x, y)
    return {"radius": radius, "turn": turn, "speed": radius * abs(turn)}


def _circle(x: np.ndarray, y: np.ndarray) -> tuple[tuple[float, float], float]:
    """The least-squares circle through the points (Kasa's algebraic fit)."""
    a = np.stack([x, y, np.ones_like(x)], axis=1)
    (cx2, cy2, c), *_ = np.linalg.lstsq(a, x * x + y * y, rcond=None)
    cx, cy = cx2 / 2, cy2 / 2
    return (float(cx), float(cy)), float(math.sqrt(c + cx * cx + cy * cy))


def _transitions(truth: np.ndarray, steps) -> dict:
    """At each change of command: the trunk's drop below its height over the second before, and
    its tilt from level over the TRANSITION after."""
    t, z, roll, pitch = truth[:, 0], truth[:, 3], truth[:, 4], truth[:, 5]
    tilt = np.degrees(np.arccos(np.clip(np.cos(roll) * np.cos(pitch), -1.0, 1.0)))
    changes = np.cumsum([seconds for _, seconds in steps])[:-1]
    worst = []
    for at in changes:
        before = (t >= at - TRANSITION) & (t < at)
        after = (t >= at) & (t <= at + TRANSITION)
        level = float(np.mean(z[before]))
        worst.append({"at_s": float(at), "drop_mm": 1e3 * max(0.0, level - float(z[after].min())),
                      "tilt_deg": float(tilt[after].max())})
    return {"transitions": worst, "drop_mm": max(w["drop_mm"] for w in worst),
            "tilt_deg": max(w["tilt_deg"] for w in worst)}


def table(results: list[dict]) -> str:
    """The results as a markdown table: commanded, truth, camera and their errors."""
    lines = ["| walk | commanded | simulator truth | camera tracker |", "|---|---|---|---|"]
    for r in results:
        if r["measure"] == "sequence":
            lines.append(f"| {r['case']} (stand, forward 0.10, turn 0.3, sideways 0.05, stand) | at each change: drop "
                         f"< 10 mm, tilt < 5 deg | worst drop {r['drop_mm']:.1f} mm, worst tilt {r['tilt_deg']:.1f} deg "
                         f"| - |")
            continue
        wanted = r["wanted"]
        key, unit = {"speed": ("speed", "m/s"), "turn": ("turn", "rad/s"), "arc": ("radius", "m")}[r["measure"]]
        cells = []
        for source in ("truth", "camera"):
            if source not in r:
                cells.append("not measured")
                continue
            value = abs(r[source][key])
            cells.append(f"{value:.3f} {unit} ({100 * (value - wanted) / wanted:+.1f} %)")
        lines.append(f"| {r['case']} | {wanted:.3f} {unit} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
