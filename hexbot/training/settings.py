"""What a training run is asked to do, and what its result is held to.

PhaseConfig: how one phase trains; TrainConfig: the whole pipeline, its defaults make the shipped
model; TARGETS: the figures a trained model must meet, which the pipeline checks its result
against (pipeline.check_targets) and the body phase picks its member by (selection.best).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PhaseConfig:
    """How one phase trains.

    inits: random initializations trained at once (not read in (c): each of (b)'s becomes one body);
    iterations: RMSprop steps, one window each; lr: RMSprop learning rate; window_periods: length of
    a window (<= 2); skip_periods: transient run without gradient after each restart;
    windows_per_restart: windows before the next restart from the initial state; grad_clip: largest
    gradient norm of one batch member (its spikes would otherwise throw RMSprop off);
    frequency_threshold: relative frequency error above which the frequency regularizer |omega -
    target| / target applies, None for off; settled_periods: if set, every iteration also trains one
    window of a second run that started settled_periods after the initial state and is never
    restarted (each window at its own best shift): the limit cycle the network settles on, which the
    windows after a restart do not reach when the network locks slowly. None: off.
    """

    inits: int
    iterations: int
    lr: float
    window_periods: float = 2.0
    skip_periods: float = 1.0
    windows_per_restart: int = 4
    grad_clip: float = 1.0
    frequency_threshold: float | None = None
    settled_periods: float | None = None

    def __post_init__(self):
        if not 0 < self.window_periods <= 2:
            raise ValueError(f"window_periods must be in (0, 2] (the paper's lesson), got {self.window_periods}")
        if self.inits < 1 or self.iterations < 0 or self.windows_per_restart < 1 or self.skip_periods < 0:
            raise ValueError("PhaseConfig: need inits >= 1, iterations >= 0, windows_per_restart >= 1, "
                             "skip_periods >= 0")


@dataclass(frozen=True)
class SteeringConfig:
    """How phase (d) fits and judges.

    degree: of the readout's polynomial in the command; lift_degree: in the swings' lift deficit
    (on a grid with lifts; hexbot.gaits.cpg_command); fit_windows: the periods of the free runs
    the readout is fitted on by least squares (the early cycle and the settled one); eval_windows:
    the periods the free runs are judged on; chunk: commands run at once in a judgement (its
    memory grows with it).
    """

    degree: int = 2
    lift_degree: int = 2
    fit_windows: tuple[tuple[float, float], ...] = ((5.0, 10.0), (100.0, 105.0))
    eval_windows: tuple[tuple[float, float], ...] = ((5.0, 10.0), (145.0, 150.0))
    chunk: int = 16


@dataclass(frozen=True)
class TrainConfig:
    """The whole pipeline's settings; the defaults make the shipped model.

    coupling_fraction: the initial coxa coupling as a fraction of what the fixed-point condition
    leaves free; eval_windows: the free-run windows (periods) the networks are judged on;
    warmup_periods: the transient the exported model skips before its output is used (the
    first evaluation window starts there, so what is judged is what the robot gets);
    refit_periods: the periods of the free run the readout is refitted on by least squares at the
    merge (c); refit_windows: the windows of one free run it is refitted on after (b) and (c).
    """

    unit: PhaseConfig = PhaseConfig(inits=8, iterations=600, lr=0.02, frequency_threshold=0.02)
    legs: PhaseConfig = PhaseConfig(inits=24, iterations=600, lr=0.005, skip_periods=3.0, settled_periods=10.0)
    body: PhaseConfig = PhaseConfig(inits=6, iterations=100, lr=0.0003, skip_periods=3.0, settled_periods=10.0)
    coupling_fraction: float = 0.1
    refit_periods: tuple[float, float] = (5.0, 10.0)
    refit_windows: tuple[tuple[float, float], ...] = ((5.0, 10.0), (100.0, 105.0))
    eval_windows: tuple[tuple[float, float], ...] = ((5.0, 10.0), (145.0, 150.0))
    warmup_periods: float = 5.0
    steering: SteeringConfig = SteeringConfig()

    @property
    def eval_periods(self) -> float:
        return self.eval_windows[-1][1]


UNIT_LOCK = 0.01
"""A unit whose own period is more than this fraction off the gait's runs free of the others."""

TARGETS = {
    "unit": {"rmse": 0.02, "frequency_error": 0.005, "amplitude_drift": 0.01},
    "legs": {"leg_rmse": 0.05, "unit_period_spread": UNIT_LOCK},
    "body": {"rmse_early": 0.08, "rmse_late": 0.10, "frequency_error": 0.01, "amplitude_drift": 0.05,
             "tripod_phase_error": 0.05, "unit_period_spread": UNIT_LOCK},
    "command": {"rmse": 0.05, "frequency_error": 0.01, "unit_period_spread": UNIT_LOCK},
    "pipeline_seconds": 15 * 60,
}
"""The limits a trained model is held to, the shipped one included: per phase, figures of its free
run from the initial state (hexbot.training.evaluation.Evaluation), so that a model is judged on what
the robot will get, and the pipeline's time, so that retraining stays a matter of minutes.
tripod_phase_error (periods): "antiphase kept" means the second tripod lags the first by the
target's half period within 5 % of a period.
unit_period_spread: every unit of the leg network and of the body keeps the gait's rhythm
(Evaluation.unit_period_spread), so the network is on a true limit cycle, the one the paper's
perturbation test kicks it off and expects it back on; a unit running free of the others makes
the output differ from one period to the next.
command: phase (d)'s figures, the worst over the held-out commands of the grid (never trained on):
the worst window's RMSE, the frequency error and the unit period spread of each free run."""
