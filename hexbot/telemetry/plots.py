"""The figures of `hexbot plot`: what a run log shows, as PNG files ready for a paper.

matplotlib is imported by `plot_log` only (the `plot` extra). Times are seconds from the start
of the walk (the first gait tick); the start and stop ramps, when drawn, are shaded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hexbot.errors import HexbotError
from hexbot.telemetry import schemas
from hexbot.telemetry.messages import yaw_of
from hexbot.telemetry.reader import RunLog

SEGMENTS = ("coxa", "femur", "tibia")
PAIRS = (("coxa", "femur"), ("femur", "tibia"), ("tibia", "coxa"))
RAMP_SHADE = dict(color="0.9", lw=0, zorder=0)


@dataclass
class Joints:
    """Commanded and measured joint angles, joint by joint (rad), on log times in s from the walk's start."""

    names: list[str]
    t_command: np.ndarray  # (n,)
    command: np.ndarray  # (n, joints)
    measured: dict[str, tuple[np.ndarray, np.ndarray]]  # joint -> (t, position)

    def interpolated(self, name: str, t: np.ndarray, max_gap: float = 0.1) -> np.ndarray:
        """The measured angle of `name` at times t: linear between reads, NaN outside them and
        across gaps longer than `max_gap` s (reads that failed), which a line would only invent."""
        tm, pm = self.measured.get(name, (np.empty(0), np.empty(0)))
        if tm.size < 2:
            return np.full_like(t, np.nan)
        values = np.interp(t, tm, pm, left=np.nan, right=np.nan)
        after = np.clip(np.searchsorted(tm, t), 1, tm.size - 1)
        values[tm[after] - tm[after - 1] > max_gap] = np.nan
        return values


def pyplot(missing: str):
    """matplotlib's pyplot drawing to files, in the project's figure style; `missing` is the
    one-line error's start when matplotlib is not installed (e.g. "hexbot plot needs matplotlib")."""
    try:
        import matplotlib

        matplotlib.use("Agg")  # no display on the robot's computer
        import matplotlib.pyplot as plt
    except ImportError:
        raise HexbotError(f"{missing}: pip install 'hexbot[plot]' (or pip install matplotlib)") from None
    plt.rcParams.update({"font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9, "legend.fontsize": 8,
                         "figure.dpi": 150, "axes.spines.top": False, "axes.spines.right": False})
    return plt


def save_figure(plt, fig, path: Path) -> Path:
    """Write the figure and close it; a path that cannot be written is a one-line error."""
    try:
        fig.savefig(path, bbox_inches="tight")
    except OSError as e:
        raise HexbotError(f"{path}: cannot write it ({e.strerror or e})") from None
    finally:
        plt.close(fig)
    return path


def plot_log(log: RunLog, out: Path, window: float = 4.0) -> list[Path]:
    """Write every figure the log has data for into `out`; returns the files written."""
    plt = pyplot("hexbot plot needs matplotlib")
    origin, phases = _walk_origin(log)
    written = []
    joints = _joints(log, origin)
    figures = []
    if joints is not None:
        figures += [("joints.png", lambda: _joint_figure(plt, joints, window)),
                    ("phase_portraits.png", lambda: _phase_figure(plt, joints, phases))]
    if log.topic(schemas.IMU_DATA):
        figures.append(("imu.png", lambda: _imu_figure(plt, log, origin, phases, window)))
    if log.topic(schemas.TRACKED_POSE):
        figures.append(("track.png", lambda: _track_figure(plt, log)))
    if log.topic(schemas.LOOP_TICKS):
        figures.append(("timing.png", lambda: _timing_figure(plt, log)))
    if not figures:
        raise HexbotError(f"{log.path}: no messages to draw (channels: {', '.join(sorted(log.counts)) or 'none'})")
    for name, draw in figures:
        written.append(save_figure(plt, draw(), out / name))
    return written


# ---------------------------------------------------------------------------------------------
# Data from the log


def _walk_origin(log: RunLog) -> tuple[int, dict[str, tuple[float, float]]]:
    """The log time (ns) the walk began, and each phase's span in s from it."""
    ticks = log.topic(schemas.LOOP_TICKS)
    if not ticks:
        first = min((m[0].log_time for m in log.messages.values() if m), default=0)
        return first, {}
    gait = [m.log_time for m in ticks if m.msg.phase == "gait"]
    origin = gait[0] if gait else ticks[0].log_time
    spans: dict[str, tuple[float, float]] = {}
    for m in ticks:
        t = (m.log_time - origin) * 1e-9
        lo, hi = spans.get(m.msg.phase, (t, t))
        spans[m.msg.phase] = (min(lo, t), max(hi, t))
    return origin, spans


def _joints(log: RunLog, origin: int) -> Joints | None:
    commands = log.topic(schemas.JOINT_COMMANDS)
    if not commands:
        return None
    names = list(commands[0].msg.name)
    t = np.array([(m.log_time - origin) * 1e-9 for m in commands])
    command = np.array([m.msg.position for m in commands])
    reads: dict[str, list[tuple[float, float]]] = {n: [] for n in names}
    for m in log.topic(schemas.JOINT_STATES):
        tm = (m.log_time - origin) * 1e-9
        for name, position in zip(m.msg.name, m.msg.position):
            reads.setdefault(name, []).append((tm, position))
    measured = {n: (np.array([r[0] for r in v]), np.array([r[1] for r in v])) for n, v in reads.items() if v}
    return Joints(names, t, command, measured)


def _legs(names: list[str]) -> list[str]:
    legs = []
    for n in names:
        leg = n.rsplit(".", 1)[0]
        if leg not in legs:
            legs.append(leg)
    return legs


def _label(name: str) -> str:
    return name.replace("_", " ")


# ---------------------------------------------------------------------------------------------
# Figures


def _joint_figure(plt, joints: Joints, window: float):
    legs = _legs(joints.names)
    fig, axes = plt.subplots(len(legs), 3, figsize=(10, 1.55 * len(legs) + 0.8), sharex=True, squeeze=False)
    shown = (joints.t_command >= 0) & (joints.t_command <= window)
    if not shown.any():  # no walk logged: the whole log
        shown = np.ones_like(joints.t_command, dtype=bool)
    t = joints.t_command[shown]
    for row, leg in enumerate(legs):
        for col, segment in enumerate(SEGMENTS):
            ax = axes[row, col]
            name = f"{leg}.{segment}"
            if name not in joints.names:
                ax.set_visible(False)
                continue
            j = joints.names.index(name)
            ax.plot(t, joints.command[shown, j], "-", color="C0", lw=1.2, label="command")
            tm, pm = joints.measured.get(name, (np.empty(0), np.empty(0)))
            inside = (tm >= t[0]) & (tm <= t[-1])
            ax.plot(tm[inside], pm[inside], ".", color="C3", ms=3, label="measured")
            error = joints.interpolated(name, t) - joints.command[shown, j]
            if np.isfinite(error).any():
                rms = math.degrees(float(np.sqrt(np.nanmean(error ** 2))))
                ax.text(0.99, 0.97, f"RMS {rms:.1f}°", transform=ax.transAxes, ha="right", va="top", fontsize=7,
                        color="0.25", bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="none", alpha=0.85))
            ax.grid(True, alpha=0.3)
            if row == 0:
                ax.set_title(segment)
            if col == 0:
                ax.set_ylabel(f"{_label(leg)}\nangle (rad)")
            if row == len(legs) - 1:
                ax.set_xlabel("time from walk start (s)")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper right", ncol=2, frameon=False)
    fig.suptitle("Joint commands and measured positions (RMS: measured minus command)", x=0.02, ha="left",
                 fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return fig


def _phase_figure(plt, joints: Joints, phases: dict):
    """Joint pairs of each leg against each other over the walk: the gait's limit cycles."""
    legs = _legs(joints.names)
    start, end = phases.get("gait", (joints.t_command[0], joints.t_command[-1]))
    walk = (joints.t_command >= start) & (joints.t_command <= end)
    t = joints.t_command[walk]
    fig, axes = plt.subplots(len(PAIRS), len(legs), figsize=(2.1 * len(legs) + 0.6, 6.6), squeeze=False)
    for col, leg in enumerate(legs):
        for row, (a, b) in enumerate(PAIRS):
            ax = axes[row, col]
            na, nb = f"{leg}.{a}", f"{leg}.{b}"
            if na not in joints.names or nb not in joints.names:
                ax.set_visible(False)
                continue
            ia, ib = joints.names.index(na), joints.names.index(nb)
            ax.plot(joints.interpolated(na, t), joints.interpolated(nb, t), "-", color="C3", lw=0.6, alpha=0.6,
                    label="measured")
            ax.plot(joints.command[walk, ia], joints.command[walk, ib], "-", color="k", lw=0.8, label="command")
            ax.set_xlabel(f"{a} (rad)", labelpad=1)
            ax.set_ylabel(f"{b} (rad)", labelpad=1)
            ax.tick_params(labelsize=7)
            ax.grid(True, alpha=0.3)
            if row == 0:
                ax.set_title(_label(leg))
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper right", ncol=2, frameon=False)
    span = f" over the walk ({t[-1] - t[0]:.1f} s)" if t.size else ""
    fig.suptitle(f"Phase portraits of the joint pairs{span}: coxa-femur, femur-tibia, tibia-coxa",
                 x=0.01, ha="left", fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return fig


def _imu_figure(plt, log: RunLog, origin: int, phases: dict, window: float):
    """Pitch, roll and vertical acceleration: the whole run, and `window` s of the walk beside it."""
    samples = log.topic(schemas.IMU_DATA)
    t = np.array([(m.log_time - origin) * 1e-9 for m in samples])
    q = np.array([[m.msg.orientation.w, m.msg.orientation.x, m.msg.orientation.y, m.msg.orientation.z]
                  for m in samples])
    w, x, y, z = q.T
    rows = [(t, np.degrees(np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))), "pitch (°)", "C0"),
            (t, np.degrees(np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))), "roll (°)", "C0")]
    free = log.topic(schemas.IMU_FREE_ACCELERATION)
    if free:
        rows.append((np.array([(m.log_time - origin) * 1e-9 for m in free]), np.array([m.msg.vector.z for m in free]),
                     "vertical acc. (m/s²)\ngravity removed", "C2"))
    fig, axes = plt.subplots(len(rows), 2, figsize=(11, 2.1 * len(rows) + 0.4), sharex="col", squeeze=False,
                             gridspec_kw={"width_ratios": [2.2, 1]})
    zoom = (0.0, window) if "gait" in phases else (t[0], t[0] + window)
    for (tr, values, label, colour), (ax_all, ax_zoom) in zip(rows, axes):
        ax_all.plot(tr, values, "-", lw=0.6, color=colour)
        inside = (tr >= zoom[0]) & (tr <= zoom[1])
        ax_zoom.plot(tr[inside], values[inside], "-", lw=1.0, color=colour)
        ax_all.set_ylabel(label)
        ax_zoom.set_ylim(ax_all.get_ylim())
        for ax in (ax_all, ax_zoom):
            ax.grid(True, alpha=0.3)
        for phase in ("start", "stop"):
            if phase in phases:
                ax_all.axvspan(*phases[phase], **RAMP_SHADE)
        ax_all.axvspan(*zoom, color="C1", alpha=0.12, lw=0)
    xlabel = "time from walk start (s)" if "gait" in phases else "time (s)"
    axes[-1, 0].set_xlabel(xlabel)
    axes[-1, 1].set_xlabel(xlabel)
    axes[0, 0].set_title("whole run" + ("; grey: start and stop ramps" if phases else ""))
    axes[0, 1].set_title(f"{window:g} s of the walk (orange in the left column)")
    fig.suptitle("Trunk orientation and vertical acceleration (IMU)", x=0.01, ha="left", fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    return fig


def _track_figure(plt, log: RunLog):
    poses = log.topic(schemas.TRACKED_POSE)
    velocities = log.topic(schemas.TRACKED_VELOCITY)
    t0 = poses[0].log_time
    x = np.array([m.msg.pose.position.x for m in poses])
    y = np.array([m.msg.pose.position.y for m in poses])
    fig, (ax_path, ax_speed) = plt.subplots(1, 2, figsize=(10, 4), gridspec_kw={"width_ratios": [1, 1.3]})
    ax_path.plot(x, y, "-", lw=1.2, color="C0")
    ax_path.plot(x[:1], y[:1], "o", color="C2", ms=5, label="start")
    ax_path.plot(x[-1:], y[-1:], "s", color="C3", ms=5, label="end")
    yaw = yaw_of(poses[-1].msg.pose.orientation)
    ax_path.set(xlabel="x (m)", ylabel="y (m)", title="path on the floor (tag)")
    ax_path.set_aspect("equal", adjustable="datalim")
    ax_path.legend(frameon=False, title=f"final yaw {math.degrees(yaw):.0f}°")
    ax_path.grid(True, alpha=0.3)
    if velocities:
        tv = np.array([(m.log_time - t0) * 1e-9 for m in velocities])
        speed = np.hypot([m.msg.twist.linear.x for m in velocities], [m.msg.twist.linear.y for m in velocities])
        ax_speed.plot(tv, speed, ".-", ms=2, lw=0.6, color="C0")
        ax_speed.axhline(float(np.mean(speed)), color="C3", lw=1, ls="--",
                         label=f"mean {np.mean(speed):.4f} m/s, std {np.std(speed):.4f}")
        ax_speed.set_ylim(0, 1.3 * float(speed.max()))  # from zero: a steady walk must look steady
        ax_speed.legend(frameon=False, loc="lower right")
    ax_speed.set(xlabel="time (s)", ylabel="speed (m/s)", title="speed (windowed fit)")
    ax_speed.grid(True, alpha=0.3)
    fig.tight_layout()
    return fig


def _timing_figure(plt, log: RunLog):
    ticks = [m.msg for m in log.topic(schemas.LOOP_TICKS)]
    jitter = np.array([t.jitter for t in ticks]) * 1e3
    bus = np.array([t.bus for t in ticks if t.ticked]) * 1e3
    missed = sum(t.missed for t in ticks)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, values, what, colour in ((axes[0], jitter, "tick jitter (wake-up - deadline)", "C0"),
                                     (axes[1], bus, "bus time per tick (goals + feedback reads)", "C1")):
        if values.size == 0:
            ax.set_visible(False)
            continue
        ax.hist(values, bins=60, color=colour, alpha=0.85)
        ax.set_yscale("log")
        for q, style in ((50, ":"), (99, "--")):
            v = float(np.percentile(values, q))
            ax.axvline(v, color="k", ls=style, lw=1, label=f"p{q} {v:.3f} ms")
        ax.axvline(float(values.max()), color="C3", ls="-", lw=1, label=f"max {values.max():.3f} ms")
        ax.set(xlabel="ms", ylabel="ticks", title=what)
        ax.legend(frameon=False)
        ax.grid(True, alpha=0.3)
    rate = log.run.get("rate_hz")
    fig.suptitle(f"Loop timing: {len(ticks)} wake-ups{f' at {rate:g} Hz' if rate else ''}, "
                 f"{missed} missed deadline{'' if missed == 1 else 's'}",
                 x=0.02, ha="left", fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    return fig
