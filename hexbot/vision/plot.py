"""Drawing a tracked trial: the path on the floor and the speed over time, the gaps shaded.

matplotlib is an optional dependency (hexbot[plot]), imported only when a plot is drawn, so
tracking works without it and a missing matplotlib is a one-line error for `--plot` alone.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hexbot.errors import HexbotError

if TYPE_CHECKING:
    from hexbot.vision.trial import TrackResult


def plot_track(result: TrackResult, path: Path | str) -> None:
    """The path on the floor and the speed over time, as an image file (matplotlib, imported here)."""
    try:
        import matplotlib

        matplotlib.use("Agg")  # no display on the robot's computer
        import matplotlib.pyplot as plt
    except ImportError:
        raise HexbotError("--plot needs matplotlib: pip install 'hexbot[plot]' (or pip install matplotlib)") from None
    rows = result.rows
    t = np.array([r.t for r in rows])
    x, y = np.array([r.x for r in rows]), np.array([r.y for r in rows])
    speed = np.array([r.speed for r in rows])
    fig, (ax_path, ax_speed) = plt.subplots(1, 2, figsize=(11, 4.5))
    ax_path.plot(x, y, "-", lw=1.5)  # NaNs break the line: gaps show as gaps
    ax_path.set(xlabel="x (m)", ylabel="y (m)", title="path on the floor")
    ax_path.set_aspect("equal", adjustable="datalim")
    ax_path.grid(True, alpha=0.3)
    ax_speed.plot(t, speed, "-", lw=1.2)
    for g in result.summary.gaps:
        ax_speed.axvspan(g.start, g.end, color="0.85", lw=0)
    s = result.summary
    title = "speed" + (f": mean {s.mean_speed:.4f} m/s, std {s.speed_std:.4f}" if s.mean_speed is not None else "")
    ax_speed.set(xlabel="t (s)", ylabel="speed (m/s)", title=title)
    ax_speed.grid(True, alpha=0.3)
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=110)
    except OSError as e:
        raise HexbotError(f"--plot {path}: cannot write it ({e.strerror or e})") from None
    finally:
        plt.close(fig)
