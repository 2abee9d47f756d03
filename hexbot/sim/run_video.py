"""A simulated run filmed: MuJoCo renders the walk from the states the simulator recorded.

`hexbot run --backend sim --video FILE` has the simulator record its whole state (qpos) at the
camera's 25 Hz; after the run, never during it, `SimVideo.render` takes the frames of the walk
phase and hands them to hexbot.sim.render, which draws them offscreen with the AprilTag on the
robot's back, from a fixed camera placed like the paper's, and writes the video, its camera_info
YAML and the per-frame truth beside it (or, without GL, draws the tag from the simulated pose
with the synthetic camera, and says so).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from hexbot.errors import HexbotError
from hexbot.fakes.run_video import CODECS
from hexbot.robot import Robot
from hexbot.vision.film import Film


@dataclass(frozen=True)
class SimVideo:
    """What --video asked of a simulated run, checked before the run."""

    path: Path
    camera: Path | None  # intrinsics to render with (None: the renderer's default camera)

    @classmethod
    def prepare(cls, path: Path | None, camera: Path | None) -> SimVideo:
        if path is None:
            raise HexbotError("--camera applies to --video only")
        if path.suffix.lower() not in CODECS:
            raise HexbotError(f"--video {path}: use a .mp4, .avi or .mkv file")
        if not path.parent.is_dir():
            raise HexbotError(f"--video {path}: no such directory {path.parent}")
        if camera is not None:
            from hexbot.vision.intrinsics import load_calibration

            load_calibration(camera)  # a bad file is told now, before anything moves
        return cls(path, camera)

    def render(self, robot: Robot, seed: int, records: Path, walk: dict[str, float]) -> tuple[Film | None, list[str]]:
        """Render the walk phase of the recorded states; the Film and lines for the user."""
        from hexbot.sim.recording import load_frames
        from hexbot.sim.render import CameraPlacement, render_walk
        from hexbot.sim.model import build_model
        from hexbot.sim.world import SimParams

        times, states = load_frames(records / "frames.npz")
        inside = (times >= walk["start"]) & (times <= walk["end"])
        if inside.sum() < 2:
            return None, [f"no video: the walk lasted less than two frames (states in {records})"]
        frames = [(t - walk["start"], q) for t, q in zip(times[inside], states[inside])]
        placement = CameraPlacement()
        if self.camera is not None:
            from hexbot.vision.intrinsics import load_calibration

            placement = placement.with_intrinsics(load_calibration(self.camera))
        model = build_model(robot, SimParams.draw(seed) if seed else SimParams())
        film = render_walk(model, frames, self.path, placement)
        return film, film.lines()
