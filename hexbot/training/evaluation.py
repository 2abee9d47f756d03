"""Judging a CPG against its target: the periodic target, the common phase shift, free runs, figures.

Everything here judges a network the way it will be used: run freely from the initial state
(u_e = 0.1, u_f = -0.1, v = 0), never from a state borrowed from the target.

The target as one period
------------------------
The IK recording is 5 gait periods of 470 points downsampled by 3, and one Euler step is one of
those 470 points (see hexbot.gaits.cpg). Sample k lies at Euler step 3k, so its phase in the
period is step 3k mod 470; as gcd(3, 470) = 1 the 784 samples visit every one of the 470 phases
(a few twice, identically: the recording is periodic). Folding them gives the target exactly on
the Euler-step grid, one row per step of a period, with no interpolation: `PeriodicTarget`.

The phase shift
---------------
A network started from the initial state reaches its cycle at some phase of its own, so the
target is shifted to the output (the paper's "phase-shift the target to the output"): the output
after Euler step n is compared with target row (n + s) mod 470, with one shift s chosen for all
joints compared together (`best_shift`). A shift per joint would hide a broken phase relation
between the legs; one common shift does not.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from hexbot.errors import HexbotError
from hexbot.gaits.cpg import PERIOD, STEPS_PER_PERIOD, STEPS_PER_SAMPLE, oscillation_period
from hexbot.gaits.ik import TRIPODS

StepFunction = Callable[[Tensor], tuple[Tensor, Tensor]]
"""One Euler step of a batch of networks: state (B, 4N) -> (next state, [0, 1] outputs (B, J))."""

LEGS = ("front_left", "middle_left", "rear_left", "front_right", "middle_right", "rear_right")
JOINTS_PER_LEG = 3


class PeriodicTarget:
    """One period of target signals on the Euler-step grid: table (B or 1, STEPS_PER_PERIOD, J).

    A leading dimension B gives each batch member its own target (e.g. each leg its joints).
    """

    def __init__(self, table: Tensor | np.ndarray):
        table = torch.as_tensor(table, dtype=torch.float64)
        table = table.unsqueeze(0) if table.dim() == 2 else table
        if table.dim() != 3 or table.shape[1] != STEPS_PER_PERIOD:
            raise ValueError(f"a periodic target is (B, {STEPS_PER_PERIOD}, J), got {tuple(table.shape)}")
        self.table = table

    @classmethod
    def from_signals(cls, signals: np.ndarray, steps_per_sample: int = STEPS_PER_SAMPLE) -> "PeriodicTarget":
        """Fold a recording (samples, J), one sample every steps_per_sample Euler steps, into one period."""
        phase = (steps_per_sample * np.arange(len(signals))) % STEPS_PER_PERIOD
        counts = np.bincount(phase, minlength=STEPS_PER_PERIOD)
        if (counts == 0).any():
            raise ValueError("the recording does not visit every phase of the period; it is too short")
        table = np.zeros((STEPS_PER_PERIOD, signals.shape[1]))
        np.add.at(table, phase, signals)
        return cls(table / counts[:, None])

    @classmethod
    def from_signals_batch(cls, signals: np.ndarray, steps_per_sample: int = STEPS_PER_SAMPLE) -> "PeriodicTarget":
        """One target per recording of (B, samples, J) (e.g. one per command), each folded as above."""
        return cls(torch.cat([cls.from_signals(s, steps_per_sample).table for s in signals]))

    def select(self, index) -> "PeriodicTarget":
        """The targets of the chosen batch members."""
        return PeriodicTarget(self.table[torch.as_tensor(index, dtype=torch.long)])

    @classmethod
    def sinusoid(cls) -> "PeriodicTarget":
        """Phase (a)'s target: 0.5 + 0.5 sin(t/2), the gait frequency on the [0, 1] scale."""
        t = np.arange(STEPS_PER_PERIOD) * PERIOD / STEPS_PER_PERIOD
        return cls((0.5 + 0.5 * np.sin(t / 2))[:, None])

    @property
    def n_joints(self) -> int:
        return self.table.shape[-1]

    def at(self, steps: Tensor, shift: Tensor) -> Tensor:
        """Target rows (B, L, J) for outputs after Euler steps `steps`, (L,) for every member or
        (B, L) each its own, shifted by `shift` (B,)."""
        rows = (torch.atleast_2d(steps.long()) + shift.long().unsqueeze(1)) % STEPS_PER_PERIOD  # (B, L)
        table = self.table.expand(len(shift), -1, -1)
        return torch.gather(table, 1, rows.unsqueeze(-1).expand(-1, -1, self.n_joints))

    def shift_errors(self, y: Tensor, steps: Tensor) -> Tensor:
        """Sum of squared errors (B, STEPS_PER_PERIOD) of outputs y (B, L, J) for every shift s.

        sum_t |y_t - T[n_t + s]|^2 = sum |y|^2 - 2 sum_p Y_p . T[p + s] + sum_p count_p |T[p + s]|^2
        with Y_p the sum of the outputs at phase p: two circular correlations, done with the FFT.
        """
        y = y.detach().double()
        batch = y.shape[0]
        phase = steps.long() % STEPS_PER_PERIOD
        folded = torch.zeros(batch, STEPS_PER_PERIOD, y.shape[-1], dtype=torch.float64)
        folded.index_add_(1, phase, y)
        counts = torch.bincount(phase, minlength=STEPS_PER_PERIOD).double()
        table = self.table.expand(batch, -1, -1)
        cross = _circular_correlation(folded, table).sum(-1)
        energy = _circular_correlation(counts.expand(batch, -1).unsqueeze(-1), table.pow(2)).sum(-1)
        return y.pow(2).sum(dim=(1, 2)).unsqueeze(1) - 2 * cross + energy

    def best_shift(self, y: Tensor, steps: Tensor) -> Tensor:
        """The shift (B,) that minimizes the squared error of y (B, L, J) over all joints together."""
        return self.shift_errors(y, steps).argmin(dim=1)

    def rmse(self, y: Tensor, steps: Tensor) -> tuple[Tensor, Tensor]:
        """(RMSE (B,), shift (B,)) of y (B, L, J) with its best common shift."""
        shift = self.best_shift(y, steps)
        error = y.detach().double() - self.at(steps, shift)
        return error.pow(2).mean(dim=(1, 2)).sqrt(), shift


def _circular_correlation(a: Tensor, b: Tensor) -> Tensor:
    """c[s] = sum_p a[p] b[p + s] along dim 1 (circular), per last-dim channel."""
    n = a.shape[1]
    return torch.fft.irfft(torch.conj(torch.fft.rfft(a, dim=1)) * torch.fft.rfft(b, dim=1), n=n, dim=1)


# --- free runs -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class FreeRun:
    """A batch run freely from the initial state: outputs (B, T, J) and each unit's u_e - u_f
    (B, T, N) after Euler steps 1..T (every step; T = periods * STEPS_PER_PERIOD), in float64.
    Of the state the figures read only u_e - u_f (a unit's period, from its crossings), so the
    rest is not kept."""

    outputs: Tensor
    units: Tensor

    def steps(self, first_period: float, last_period: float) -> Tensor:
        """The step numbers (1-based, as in PeriodicTarget.at) of periods [first, last)."""
        return torch.arange(round(first_period * STEPS_PER_PERIOD), round(last_period * STEPS_PER_PERIOD)) + 1

    def window(self, first_period: float, last_period: float) -> tuple[Tensor, Tensor]:
        """(outputs (B, L, J), their step numbers (L,)) over periods [first, last)."""
        steps = self.steps(first_period, last_period)
        return self.outputs[:, steps - 1], steps


@torch.no_grad()
def free_run(step: StepFunction, state: Tensor, periods: float, n_units: int) -> FreeRun:
    """Run `step` from `state` (B, 4N...: u_e (N), u_f (N) first) for `periods` gait periods,
    recording every step's outputs and units' u_e - u_f into tensors filled as it runs (a list of
    one small tensor a step would cost several times what it holds)."""
    steps = round(periods * STEPS_PER_PERIOD)
    outputs = units = None
    for k in range(steps):
        state, y = step(state)
        if outputs is None:
            outputs = torch.empty(len(y), steps, y.shape[-1], dtype=torch.float64)
            units = torch.empty(len(y), steps, n_units, dtype=torch.float64)
        outputs[:, k] = y
        torch.sub(state[:, :n_units].double(), state[:, n_units:2 * n_units], out=units[:, k])
    return FreeRun(outputs, units)


def scripted(code):
    """A module or function compiled with TorchScript: the same operations, bit for bit, without
    Python between them (several times faster on networks this small)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch 2.13 deprecates torch.jit; it works
        return torch.jit.script(code)


def policy_step(model, command: Tensor) -> tuple[StepFunction, Tensor]:
    """A loaded CPG file (radians out) under a constant command (1, 3) (vx, vy, wz), or (1, 4) with
    the lift share, as a [0, 1] step function, and its initial state."""
    lower, span = model.lower.double(), model.span.double()

    def step(state: Tensor) -> tuple[Tensor, Tensor]:
        state, angles = model(state, command)
        return state, (angles.double() - lower) / span

    return step, model.initial_state()


# --- the figures of merit ------------------------------------------------------------------------


@dataclass(frozen=True)
class WindowFit:
    """The RMSE over periods [first_period, last_period) of a free run, with one common shift.

    shift is in periods (0..1): where in the target's cycle the run's output is.
    """

    first_period: float
    last_period: float
    rmse: float
    shift: float


@dataclass(frozen=True)
class Evaluation:
    """How a network run freely from the initial state matches its target.

    windows: the RMSE windows (one shift common to all joints, chosen per window).
    frequency_error: (measured period - target period) / target period, from the units' own
        oscillation (u_e - u_f, median over units) after the first window's start.
    amplitude_drift: the largest relative change of a joint's peak-to-peak from the first window
        to the last.
    unit_period_spread: the largest |unit period / target period - 1| over the units (inf if one
        does not oscillate): 0 when every unit keeps the gait's rhythm, larger when one runs free
        (the network is then not on a strict limit cycle, whatever the median says).
    tripod_phase: the phase (periods) of the second tripod's femurs behind the first's in the
        run, and target_tripod_phase the same in the target (0.5: antiphase); None for networks
        that are not the whole body.
    leg_rmse: each leg's RMSE in the first window, with the window's common shift.
    """

    periods: float
    windows: tuple[WindowFit, ...]
    frequency_error: float
    amplitude_drift: float
    unit_period_spread: float
    tripod_phase: float | None = None
    target_tripod_phase: float | None = None
    leg_rmse: tuple[float, ...] | None = None

    @property
    def rmse(self) -> float:
        """The worst window's RMSE."""
        return max(w.rmse for w in self.windows)

    @property
    def tripod_phase_error(self) -> float | None:
        """How far the run's tripod relation is from the target's, in periods (0..0.5)."""
        if self.tripod_phase is None:
            return None
        return abs((self.tripod_phase - self.target_tripod_phase + 0.5) % 1.0 - 0.5)

    def to_dict(self) -> dict:
        out = asdict(self)
        out["rmse"] = self.rmse
        out["tripod_phase_error"] = self.tripod_phase_error
        return out


def evaluate(run: FreeRun, target: PeriodicTarget, windows: Sequence[tuple[float, float]],
             joint_names: Sequence[str] | None = None) -> list[Evaluation]:
    """The Evaluation of every batch member of a free run (one list entry per member).

    windows: (first, last) periods to judge, e.g. ((5, 10), (145, 150)); the first and last also
    give the amplitude drift. joint_names: the canonical 18 names, for the legs and tripods.
    """
    fits = [_window_fits(run, target, first, last) for first, last in windows]
    drift = _amplitude_drift(run, windows[0], windows[-1])
    frequency, spread = _frequency_error(run, windows[0][0])
    body = joint_names is not None and len(joint_names) == len(LEGS) * JOINTS_PER_LEG
    tripods = _tripod_phases(run, target, windows[0], joint_names) if body else None
    legs = _leg_rmse(run, target, windows[0]) if body else None
    evaluations = []
    for b in range(run.outputs.shape[0]):
        evaluations.append(Evaluation(
            periods=run.outputs.shape[1] / STEPS_PER_PERIOD,
            windows=tuple(WindowFit(first, last, float(rmse[b]), float(shift[b]) / STEPS_PER_PERIOD)
                          for (first, last), (rmse, shift) in zip(windows, fits)),
            frequency_error=float(frequency[b]),
            unit_period_spread=float(spread[b]),
            amplitude_drift=float(drift[b]),
            tripod_phase=None if tripods is None else float(tripods[0][b]),
            target_tripod_phase=None if tripods is None else float(tripods[1]),
            leg_rmse=None if legs is None else tuple(float(x) for x in legs[b]),
        ))
    return evaluations


def _window_fits(run: FreeRun, target: PeriodicTarget, first: float, last: float) -> tuple[Tensor, Tensor]:
    y, steps = run.window(first, last)
    return target.rmse(y, steps)


def _amplitude_drift(run: FreeRun, early: tuple[float, float], late: tuple[float, float]) -> Tensor:
    """max over joints |ptp(late) / ptp(early) - 1| (B,)."""
    def peak_to_peak(window):
        y, _ = run.window(*window)
        return y.amax(dim=1) - y.amin(dim=1)

    first, last = peak_to_peak(early), peak_to_peak(late)
    return (last / first.clamp_min(1e-12) - 1).abs().amax(dim=1)


def _frequency_error(run: FreeRun, from_period: float) -> tuple[np.ndarray, np.ndarray]:
    """(measured - target) / target period (B,), median over the units' u_e - u_f, and the largest
    |unit period / target - 1| (B,): how far the unit furthest from the gait's rhythm is.

    The units, not the outputs: a joint's signal may cross its mean more than twice a period,
    a Matsuoka unit's u_e - u_f crosses it twice.
    """
    start = round(from_period * STEPS_PER_PERIOD)
    dt = PERIOD / STEPS_PER_PERIOD
    errors, spreads = [], []
    for units in run.units[:, start:]:
        periods = np.array([oscillation_period(units[:, i].contiguous().numpy(), dt) for i in range(units.shape[-1])])
        errors.append(np.nanmedian(periods) / PERIOD - 1 if not np.isnan(periods).all() else math.inf)
        spreads.append(np.abs(periods / PERIOD - 1).max() if not np.isnan(periods).any() else math.inf)
    return np.array(errors), np.array(spreads)


def _first_harmonic_phase(y: Tensor, steps: Tensor) -> Tensor:
    """Phase (periods, 0..1) of each signal's component at the gait frequency, (B, J) for y (B, L, J)."""
    angle = 2 * math.pi * steps.double() / STEPS_PER_PERIOD
    centred = (y - y.mean(dim=1, keepdim=True)).to(torch.complex128)
    z = torch.einsum("blj,l->bj", centred, torch.exp(-1j * angle))
    return (torch.angle(z) / (2 * math.pi)) % 1.0


def _tripod_phases(run: FreeRun, target: PeriodicTarget, window: tuple[float, float],
                   joint_names: Sequence[str]) -> tuple[np.ndarray, float]:
    """How far (periods) the second tripod's femurs lag the first's: per member, and in the target.

    The femur lifts the leg, so its phase says when a leg swings; the coxa is no good here, as its
    sign flips between the sides. Circular means over each tripod's three femurs.
    """
    femur = {name.split(".")[0]: i for i, name in enumerate(joint_names) if name.endswith(".femur")}
    y, steps = run.window(*window)
    run_phase = _first_harmonic_phase(y, steps).numpy()
    target_steps = torch.arange(STEPS_PER_PERIOD)
    target_phase = _first_harmonic_phase(target.table[:1], target_steps).numpy()

    def lag(phase):
        means = [np.angle(np.exp(2j * np.pi * phase[..., [femur[leg] for leg in tripod]]).mean(-1)) for tripod in TRIPODS]
        return ((means[1] - means[0]) / (2 * np.pi)) % 1.0

    return lag(run_phase), float(lag(target_phase)[0])


def _leg_rmse(run: FreeRun, target: PeriodicTarget, window: tuple[float, float]) -> np.ndarray:
    """Each leg's RMSE (B, 6) over the window, with the whole body's common shift."""
    y, steps = run.window(*window)
    _, shift = target.rmse(y, steps)
    error = (y - target.at(steps, shift)).pow(2).mean(dim=1)  # (B, J)
    return error.reshape(error.shape[0], len(LEGS), JOINTS_PER_LEG).mean(-1).sqrt().numpy()


# --- figures like the paper's --------------------------------------------------------------------


def write_figures(run: FreeRun, target: PeriodicTarget, joint_names: Sequence[str], folder: str | Path,
                  window: tuple[float, float] = (5.0, 7.0)) -> list[Path]:
    """PNGs of one network's free run (batch member 0) against its shifted target; returns the paths.

    signals.png: desired vs generated per joint; portraits.png: phase portraits of the joint pairs
    of each leg (coxa-femur, femur-tibia); triplets.png: each leg's (coxa, femur, tibia) path.
    """
    plt = _pyplot()
    folder = Path(folder)
    if not folder.is_dir():
        raise HexbotError(f"--figures {folder}: no such directory")
    y, steps = run.window(*window)
    _, shift = target.rmse(y[:1], steps)
    desired = target.at(steps, shift)[0].numpy()
    generated = y[0].numpy()
    periods = steps.numpy() / STEPS_PER_PERIOD
    paths = [
        _plot_signals(plt, periods, desired, generated, joint_names, folder / "signals.png"),
        _plot_portraits(plt, desired, generated, joint_names, folder / "portraits.png"),
        _plot_triplets(plt, desired, generated, joint_names, folder / "triplets.png"),
    ]
    return paths


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise HexbotError("the training figures need matplotlib: pip install matplotlib") from None
    matplotlib.use("Agg")  # files only; never open a window on the robot computer
    import matplotlib.pyplot as plt

    return plt


def _plot_signals(plt, periods, desired, generated, joint_names, path: Path) -> Path:
    fig, axes = plt.subplots(len(LEGS), JOINTS_PER_LEG, figsize=(12, 14), sharex=True, sharey=True)
    for j, ax in enumerate(axes.flat):
        ax.plot(periods, desired[:, j], "k--", lw=1.2, label="desired (IK)")
        ax.plot(periods, generated[:, j], "C3", lw=1.2, label="generated (CPG)")
        ax.set_title(joint_names[j], fontsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("gait periods from the initial state")
    axes[0, 0].legend(fontsize=8, loc="lower left")
    fig.suptitle("Desired vs generated joint signals ([0, 1]), run freely from the initial state")
    return _save(plt, fig, path)


def _plot_portraits(plt, desired, generated, joint_names, path: Path) -> Path:
    pairs = ((0, 1, "coxa", "femur"), (1, 2, "femur", "tibia"))
    fig, axes = plt.subplots(len(pairs), len(LEGS), figsize=(18, 6.5))
    for leg, name in enumerate(LEGS):
        for row, (a, b, label_a, label_b) in enumerate(pairs):
            ax = axes[row, leg]
            i, j = leg * JOINTS_PER_LEG + a, leg * JOINTS_PER_LEG + b
            ax.plot(desired[:, i], desired[:, j], "k--", lw=1.2)
            ax.plot(generated[:, i], generated[:, j], "C3", lw=1.2)
            ax.set_title(name, fontsize=9)
            ax.set_xlabel(label_a, fontsize=8)
            ax.set_ylabel(label_b, fontsize=8)
    fig.suptitle("Phase portraits of joint pairs: desired (dashed) vs generated")
    return _save(plt, fig, path)


def _plot_triplets(plt, desired, generated, joint_names, path: Path) -> Path:
    fig = plt.figure(figsize=(15, 9))
    for leg, name in enumerate(LEGS):
        ax = fig.add_subplot(2, 3, leg + 1, projection="3d")
        cols = slice(leg * JOINTS_PER_LEG, (leg + 1) * JOINTS_PER_LEG)
        ax.plot(*desired[:, cols].T, "k--", lw=1.2)
        ax.plot(*generated[:, cols].T, "C3", lw=1.2)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("coxa", fontsize=8)
        ax.set_ylabel("femur", fontsize=8)
        ax.set_zlabel("tibia", fontsize=8)
    fig.suptitle("Leg triplets (coxa, femur, tibia): desired (dashed) vs generated")
    return _save(plt, fig, path)


def _save(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path
