"""The steering table: does the simulated robot walk what it is commanded?

Runs a gait (the IK gait, or with --gait cpg the steerable CPG) on the simulated robot (`hexbot run
--backend sim --fast --video`) under commands: forward at 0.05, 0.10 and 0.15 m/s (within the
tripod's stride limit, 0.155 m/s) and at 0.20 and 0.25 m/s (beyond it: stepping faster),
sideways at 0.05 and 0.15 m/s, turning on the spot at 0.3 and 1.2 rad/s, an arc of 0.10 m/s and
0.3 rad/s, and two scripted sequences (stand, forward, turn, sideways, stop; and one through the
cadence: stand, forward 0.10, 0.25, turn 1.2, forward 0.10, stop). Each walk is measured by the
simulator's truth of the trunk and, on the nominal world (or with --camera), by the camera
tracker on the rendered video (as `hexbot track` measures a real robot's). Speeds, turn rates and
the arc's radius are taken over the walk after its first STEADY_AFTER seconds (the body settling
onto the gait); a sequence is judged at every change of command: how far the trunk dropped below
its height just before the change, and how far it tipped from level.

The robot file's stride gain was fitted on the nominal world (seed 0); `--seeds 0-10` judges the
table on the drawn worlds 1-10 as well, which no gain was fitted on (hexbot.sim: floor friction,
supply voltage, servo strength and speed, backlash drawn per seed), and prints beside the
nominal world's figures the median and the worst of the drawn ones.

    python tools/steering.py --out /tmp/steering        # prints the table, writes steering.json
    python tools/steering.py --gait cpg --out /tmp/steering-cpg [--model FILE.pt]
    python tools/steering.py --seeds 0-10 --out /tmp/steering-worlds [--gait cpg]

Prints a markdown table (docs/simulation.md, "Steering", holds them); a few minutes a world.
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
    Case("forward 0.20 m/s", ((Command(vx=0.20), 10.0),), "speed", 0.20),
    Case("forward 0.25 m/s", ((Command(vx=0.25), 10.0),), "speed", 0.25),
    Case("sideways 0.15 m/s", ((Command(vy=0.15), 10.0),), "speed", 0.15),
    Case("turn 1.2 rad/s", ((Command(wz=1.2), 10.0),), "turn", 1.2),
    Case("sequence", ((STAND, 2.0), (Command(vx=0.10), 4.0), (Command(wz=0.3), 4.0), (Command(vy=0.05), 4.0),
                      (STAND, 3.0)), "sequence"),
    Case("cadence sequence", ((STAND, 2.0), (Command(vx=0.10), 3.0), (Command(vx=0.25), 4.0), (Command(wz=1.2), 4.0),
                              (Command(vx=0.10), 3.0), (STAND, 3.0)), "sequence"),
)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("steering"), help="folder for the videos and the JSON")
    parser.add_argument("--seed", type=int, default=0, help="the simulated world's draw (default 0, nominal)")
    parser.add_argument("--seeds", help="several worlds, FIRST-LAST (e.g. 0-10): the table over them")
    parser.add_argument("--camera", action="store_true", help="track the video on every world, not the nominal alone")
    parser.add_argument("--gait", default="ik", choices=("ik", "cpg"), help="the gait to steer (default ik)")
    parser.add_argument("--model", type=Path, help="--gait cpg: the CPG file (default: the shipped model)")
    parser.add_argument("--pattern", default="tripod", help="the IK gait's pattern (default tripod)")
    parser.add_argument("--only", help="run only the cases whose name contains this")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    seeds = [args.seed]
    if args.seeds:
        first, _, last = args.seeds.partition("-")
        seeds = list(range(int(first), int(last or first) + 1))
    worlds = {}
    for seed in seeds:
        results = []
        for case in CASES:
            if args.only and args.only not in case.name:
                continue
            began = time.perf_counter()
            result = measure(case, args, seed, camera=args.camera or seed == 0)
            result["wall_s"] = round(time.perf_counter() - began, 1)
            results.append(result)
            print(f"seed {seed}, {case.name}: {json.dumps(result)}", file=sys.stderr)
        worlds[seed] = results
    (args.out / "steering.json").write_text(json.dumps(worlds if args.seeds else worlds[seeds[0]], indent=2) + "\n")
    print(table(worlds[seeds[0]]) if len(seeds) == 1 else worlds_table(worlds))
    return 0


def measure(case: Case, args, seed: int, camera: bool) -> dict:
    """Run one case on the simulator and measure it by the truth and (camera) by the camera."""
    from hexbot.experiment.filmed import track_film
    from hexbot.vision.velocity import VelocityWindow

    slug = case.name.replace(" ", "-").replace(".", "").replace("/", "")
    video = args.out / f"seed{seed}" / f"{slug}.mp4"
    records = video.with_name(video.name + ".sim")
    video.parent.mkdir(parents=True, exist_ok=True)
    duration = sum(seconds for _, seconds in case.steps)
    source = Script(tuple(ScriptStep(command, seconds) for command, seconds in case.steps), case.name)
    spec = RunSpec(gait=args.gait, model=args.model, backend="sim", fast=True, duration=duration,
                   video=video if camera else None, records=records, seed=seed,
                   pattern=args.pattern if args.gait == "ik" else None)
    outcome = run(spec, warn=lambda line: print(f"warning: {line}", file=sys.stderr), commands=lambda gait: source)
    rows = read_truth_rows(records / "truth.csv")
    start, end = _walk_window(outcome)
    truth = np.array([(r.t - start, r.x, r.y, r.z, r.roll, r.pitch, r.yaw) for r in rows if start <= r.t <= end])
    result = {"case": case.name, "gait": args.gait, "measure": case.measure, "wanted": case.wanted,
              "command": [c.line() for c, _ in case.steps],
              "ended": outcome.report.ended, "falls": outcome.summary["sim"]["truth"]["falls"]}
    if case.measure == "sequence":
        result.update(_transitions(truth, case.steps))
        return result
    result["truth"] = _figures(case, truth[:, 0], truth[:, 1], truth[:, 2], truth[:, 6])
    if camera and outcome.film is not None:
        track = video.with_suffix(".track.csv")
        track_film(outcome.film, track, VelocityWindow())
        rows = _camera_rows(track)
        if len(rows):
            result["camera"] = _figures(case, *rows.T)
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


UNITS = {"speed": ("speed", "m/s"), "turn": ("turn", "rad/s"), "arc": ("radius", "m")}


def table(results: list[dict]) -> str:
    """The results as a markdown table: commanded, truth, camera and their errors."""
    lines = ["| walk | commanded | simulator truth | camera tracker |", "|---|---|---|---|"]
    for r in results:
        if r["measure"] == "sequence":
            lines.append(f"| {_sequence_name(r)} | at each change: drop < 10 mm, tilt < 5 deg | worst drop "
                         f"{r['drop_mm']:.1f} mm, worst tilt {r['tilt_deg']:.1f} deg | - |")
            continue
        wanted = r["wanted"]
        key, unit = UNITS[r["measure"]]
        cells = []
        for source in ("truth", "camera"):
            if source not in r:
                cells.append("not measured")
                continue
            value = abs(r[source][key])
            cells.append(f"{value:.3f} {unit} ({100 * (value - wanted) / wanted:+.1f} %)")
        lines.append(f"| {r['case']} | {wanted:.3f} {unit} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def worlds_table(worlds: dict[int, list[dict]]) -> str:
    """By the simulator's truth: the nominal world's figure (if run) beside the drawn worlds' median and worst."""
    drawn = [seed for seed in worlds if seed != 0]
    lines = [f"| walk | commanded | nominal world | drawn worlds {min(drawn)}-{max(drawn)}: median | worst | falls |",
             "|---|---|---|---|---|---|"]
    for row, first in enumerate(next(iter(worlds.values()))):
        runs = {seed: results[row] for seed, results in worlds.items()}
        falls = sum(r["falls"] for seed, r in runs.items() if seed != 0)
        nominal = runs.get(0)
        if first["measure"] == "sequence":
            drop = [runs[s]["drop_mm"] for s in drawn]
            tilt = [runs[s]["tilt_deg"] for s in drawn]
            home = f"drop {nominal['drop_mm']:.1f} mm, tilt {nominal['tilt_deg']:.1f} deg" if nominal else "-"
            lines.append(f"| {_sequence_name(first)} | drop < 10 mm, tilt < 5 deg | {home} | drop {np.median(drop):.1f} "
                         f"mm, tilt {np.median(tilt):.1f} deg | drop {max(drop):.1f} mm, tilt {max(tilt):.1f} deg | "
                         f"{falls} |")
            continue
        wanted = first["wanted"]
        key, unit = UNITS[first["measure"]]
        errors = {seed: 100 * (abs(r["truth"][key]) - wanted) / wanted for seed, r in runs.items()}
        spread = [errors[s] for s in drawn]
        worst = max(spread, key=abs)
        home = f"{abs(nominal['truth'][key]):.3f} {unit} ({errors[0]:+.1f} %)" if nominal else "-"
        lines.append(f"| {first['case']} | {wanted:.3f} {unit} | {home} | {np.median(spread):+.1f} % | {worst:+.1f} % | "
                     f"{falls} |")
    return "\n".join(lines)


def _sequence_name(result: dict) -> str:
    """The sequence's name and its commands, short: (stand, vx 0.1, wz 1.2, ...)."""
    parts = []
    for line in result["command"]:
        values = dict(zip(("vx", "vy", "wz"), (float(p.split()[1]) for p in line.split(",")[:3])))
        moving = [f"{axis} {value:g}" for axis, value in values.items() if value]
        parts.append(" ".join(moving) if moving else "stand")
    return f"{result['case']} ({', '.join(parts)})"


if __name__ == "__main__":
    sys.exit(main())
