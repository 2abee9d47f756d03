"""MuJoCo's filming of the simulated robot: frames per second, and what the tracker measures on it.

Builds the shipped robot's model (calibration/phantomx.toml), carries it along +x at a constant
speed (qpos set directly: no physics, so the truth is exact) and prints:

- rendering frames per second at the default camera (1280x720) and at 640x480, over --frames
  frames each (MuJoCo's offscreen renderer, video writing included);
- the tracker's speed and distance (hexbot.vision.tracker in floor mode, the film's tag height)
  on a --duration s walk at --speed from the default camera, against the speed it was carried at;
- the same walk filmed by the fallback (the synthetic camera, as where there is no OpenGL).

    python tools/sim_render.py [--frames 50] [--duration 10] [--speed 0.22] [--keep DIR]

Run by hand; not a test.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import hexbot.sim  # noqa: F401  (before mujoco: it sets MUJOCO_GL=egl)
from hexbot.robot import load_robot
from hexbot.sim.model import build_model
from hexbot.sim.render import CameraPlacement, render_walk
from hexbot.vision.intrinsics import load_calibration
from hexbot.vision.sources import open_source
from hexbot.vision.tracker import TrackerConfig, track

ROOT = Path(__file__).resolve().parents[1]
FPS = 25.0
TRUNK_Z = 0.10  # m, the body origin's height while carried
SMALL = CameraPlacement(position=(0.3, -0.6, 1.1), look_at=(0.3, 0.0, 0.1), fovy=math.radians(50), width=640,
                        height=480)


def carried(model, frames: int, speed: float, start=(-0.05, 0.03)):
    """(t, qpos) every 1/FPS s: the robot carried along +x at `speed` m/s, facing +x."""
    out = []
    for i in range(frames):
        q = model.qpos0.copy()
        q[:3] = (start[0] + speed * i / FPS, start[1], TRUNK_Z)
        out.append((i / FPS, q))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=50, help="frames rendered for each frame rate (default 50)")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of the tracked walk (default 10)")
    parser.add_argument("--speed", type=float, default=0.22, help="m/s of the tracked walk (default 0.22)")
    parser.add_argument("--keep", type=Path, help="write the videos here instead of a temporary folder")
    parser.add_argument("--fallback-only", action="store_true", help=argparse.SUPPRESS)  # the subprocess below
    args = parser.parse_args()
    folder = args.keep or Path(tempfile.mkdtemp(prefix="hexbot-sim-render-"))
    folder.mkdir(parents=True, exist_ok=True)
    model = build_model(load_robot(ROOT / "calibration" / "phantomx.toml"))
    walk = carried(model, int(round(args.duration * FPS)), args.speed)
    if args.fallback_only:
        print_tracked(render_walk(model, walk, folder / "fallback.avi", fps=FPS), args.speed)
        return

    print("| camera | frames | fps (render + write) | rendered by |\n|---|---|---|---|")
    for name, placement in (("default 1280x720", CameraPlacement()), ("640x480, closer", SMALL)):
        start = time.perf_counter()
        film = render_walk(model, carried(model, args.frames, 0.1), folder / f"fps_{placement.width}.avi", placement,
                           FPS)
        elapsed = time.perf_counter() - start
        print(f"| {name} | {film.frames} | {film.frames / elapsed:.1f} | {film.rendered_by} |")

    print(f"\n{args.duration:g} s walk at {args.speed} m/s from the default camera:")
    print_tracked(render_walk(model, walk, folder / "walk.avi", fps=FPS), args.speed)
    # The fallback, as on a machine without OpenGL: MUJOCO_GL is read when mujoco is imported.
    print("the same walk without OpenGL (MUJOCO_GL=disable):", flush=True)
    subprocess.run([sys.executable, __file__, "--fallback-only", "--keep", str(folder), "--duration",
                    str(args.duration), "--speed", str(args.speed)], env={**os.environ, "MUJOCO_GL": "disable"},
                   check=True)
    print(f"load average {os.getloadavg()[0]:.2f}; files in {folder}")


def print_tracked(film, speed: float) -> None:
    config = TrackerConfig(film.tag_id, film.tag_size, tag_height=film.tag_height)
    with open_source(str(film.video)) as source:
        summary = track(source, load_calibration(film.camera_file), config).summary
    true_distance = speed * (film.frames - 1) / film.fps
    print(f"  {film.rendered_by}: tag in view in {film.frames_in_view}/{film.frames} frames, detected "
          f"{100 * summary.detection_rate:.1f} %")
    print(f"  tracker {summary.mean_speed:.4f} m/s ({100 * (summary.mean_speed / speed - 1):+.2f} %), distance "
          f"{summary.distance:.4f} m ({100 * (summary.distance / true_distance - 1):+.2f} %)")


if __name__ == "__main__":
    main()
