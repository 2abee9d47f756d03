"""Training the CPG network on the IK gait: the paper's inductive learning, phases (a) to (c).

    (a) unit   one Matsuoka unit learns 0.5 + 0.5 sin(t/2), the gait frequency in model units; its
               Ta, Tr, w_fe, beta become the shared unit parameters of every later network.
    (b) legs   a 3-unit leg network (coxa, femur, tibia) learns the joint signals of all six legs,
               one readout per leg, starting from (a)'s unit parameters: the six legs of the
               body are copies of it, so they share its period exactly (see train_legs).
    (c) body   six copies are merged into one 18-unit network, coupled coxa to coxa only, with an
               initial coupling the fixed-point condition allows (`max_coupling`), the same on
               every coxa, the block-diagonal W_out refitted by least squares, then everything is
               trained, with the frequency regularizer off (coupling biases the frequency
               estimate), and the readout refitted once more.

Each phase trains a batch of random initializations at once (one forward pass) with RMSprop and
keeps the best, judged by a free run from the initial state (hexbot.gaits.cpg_eval).

How a training window is made (the paper's lessons, and the issue's)
--------------------------------------------------------------------
Every `windows_per_restart` windows the run restarts from the initial state (u_e = 0.1,
u_f = -0.1, v = 0), the state the robot starts from, and its first `skip_periods` are run
without gradient (the transient is not the cycle). Then windows of at most two periods follow
one another, the state carried across them but cut from the graph: back-propagating through
longer runs of an oscillator only adds exploding gradients. Each window's target is shifted to
its first window's output, one shift for all joints the network drives, and kept for the other
windows until the next restart: a network whose frequency is off then drifts away from its
target as it would on the robot, and pays for it, whereas a shift chosen anew for every window
would forgive most of a frequency error. Phases (b) and (c) also train, every iteration, one window
of a run that is never restarted (`PhaseConfig.settled_periods`): the cycle the network settles
on, which it must keep for 150 periods.

A network is judged only on what it does freely from the initial state, never on its training
windows: a network can fit its windows and still settle on a worse cycle when run for long.
After each phase the period of that free run is measured and the time constants scaled to put
it exactly on the target (`calibrate_frequency`): scaling Ta and Tr together changes the
frequency and nothing else (see CPGNetwork.scale_time).
"""

from __future__ import annotations

import hashlib
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from hexbot.errors import HexbotError
from hexbot.gaits.cpg import (PERIOD, STEPS_PER_PERIOD, STEPS_PER_SAMPLE, TARGET_OMEGA, CPGNetwork, UnitParams,
                              euler_step, frequency_penalty, max_coupling, merge_legs, oscillation_period, random_init,
                              refit_readout)
from hexbot.gaits.cpg_eval import JOINTS_PER_LEG, LEGS, Evaluation, FreeRun, PeriodicTarget, evaluate, free_run
from hexbot.gaits.ik_dataset import IkDataset

RMSPROP_ALPHA = 0.99
"""RMSprop's smoothing constant (torch's default)."""

COXA_PAIRS = ((0, 1), (1, 2), (3, 4), (4, 5), (0, 3), (1, 4), (2, 5))
"""The coxa couplings of the body (leg indices in LEGS order): front-middle and middle-rear on
each side, and left-right for each pair of legs, the neighbours that walk in antiphase."""


# --- settings ------------------------------------------------------------------------------------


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
    "pipeline_seconds": 15 * 60,
}
"""The issue's targets, and two of ours. tripod_phase_error (periods): "antiphase kept" means the
second tripod lags the first by the target's half period within 5 % of a period.
unit_period_spread: every unit of the leg network and of the body keeps the gait's rhythm
(Evaluation.unit_period_spread), so the network is on a true limit cycle, the one the paper's
perturbation test kicks it off and expects it back on; a unit running free of the others makes
the output differ from one period to the next."""


# --- reports -------------------------------------------------------------------------------------


@dataclass
class PhaseReport:
    """What one phase did: its time, the training-window error before and after, and the free-run
    evaluation of the member it kept (its index in the batch as `kept`)."""

    name: str
    seconds: float
    iterations: int
    inits: int
    window_rmse_start: float
    window_rmse_end: float
    kept: int
    evaluation: dict
    notes: dict = field(default_factory=dict)


@dataclass
class TrainingReport:
    """The whole pipeline: per-phase reports, the final evaluation, and which targets are met."""

    seed: int
    config: dict
    phases: list[PhaseReport]
    evaluation: dict
    targets: dict
    seconds: float

    def to_dict(self) -> dict:
        return asdict(self)


# --- progress ------------------------------------------------------------------------------------


class Progress:
    """A one-line progress display on stderr, redrawn at most once a second."""

    def __init__(self, enabled: bool = True, stream=None):
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        self._last = 0.0
        self._start = time.monotonic()

    def update(self, phase: str, done: int, total: int, rmse: float, force: bool = False) -> None:
        now = time.monotonic()
        if not self.enabled or (now - self._last < 1.0 and not force):
            return
        self._last = now
        width = 24
        filled = int(width * done / max(total, 1))
        line = (f"{phase:<5} [{'#' * filled}{'.' * (width - filled)}] {done}/{total}  "
                f"window rmse {rmse:.4f}  {now - self._start:5.0f} s")
        interactive = getattr(self.stream, "isatty", lambda: False)()
        self.stream.write(("\r" + line) if interactive else line + "\n")
        self.stream.flush()

    def done(self, message: str) -> None:
        if self.enabled:
            interactive = getattr(self.stream, "isatty", lambda: False)()
            self.stream.write(("\r" if interactive else "") + message + " " * 20 + "\n")
            self.stream.flush()


# --- the training loop ---------------------------------------------------------------------------


def fit(net: CPGNetwork, target: PeriodicTarget, config: PhaseConfig, progress: Progress,
        phase: str, tie: Callable[[CPGNetwork], None] | None = None) -> tuple[float, float]:
    """Train net's trainable parameters on windows from the initial state (module docstring).

    tie: called after each backward pass to make the gradients of parameters that must stay
    equal equal (e.g. `tie_leg_copies`): equal hats then get equal RMSprop steps and stay equal.
    Returns the window RMSE of the median member, averaged over the first and over the last
    restart's windows.
    """
    params = [p for p in net.parameters() if p.requires_grad]
    optimizer = torch.optim.RMSprop(params, lr=config.lr, alpha=RMSPROP_ALPHA)
    # RMSprop's running average of squared gradients starts at 0, so its first steps are about
    # 1/sqrt(1 - alpha) = 10 times the learning rate: enough to throw a least-squares readout far
    # off. Scaling the rate by sqrt(1 - alpha^t) is the bias correction Adam makes.
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda t: math.sqrt(1 - RMSPROP_ALPHA ** (t + 1)))
    window = round(config.window_periods * STEPS_PER_PERIOD / STEPS_PER_SAMPLE)
    history = []
    state, step = None, 0
    settled = None if config.settled_periods is None else _restart(net, config.settled_periods)
    for iteration in range(config.iterations):
        if iteration % config.windows_per_restart == 0:
            state, step = _restart(net, config.skip_periods)
            shift = None  # one shift for the whole run since the restart, as the evaluation has
        mse, state, step, shift = _window_mse(net, target, state, step, window, shift)
        loss = mse.sum() + _frequency_loss(net, config.frequency_threshold)
        if settled is not None:  # the cycle itself, at whatever phase it is now
            settled_mse, *settled, _ = _window_mse(net, target, *settled, window, None)
            loss = loss + settled_mse.sum()
        optimizer.zero_grad()
        loss.backward()
        _clip_per_member(params, config.grad_clip)
        if tie is not None:
            tie(net)
        optimizer.step()
        schedule.step()
        # the median member: one diverging initialization must not hide how the others do
        history.append(mse.detach().sqrt().median().item())
        progress.update(phase, iteration + 1, config.iterations, history[-1])
    if not history:
        return math.nan, math.nan
    per_restart = config.windows_per_restart
    return float(np.mean(history[:per_restart])), float(np.mean(history[-per_restart:]))


def _window_mse(net: CPGNetwork, target: PeriodicTarget, state: Tensor, step: int, window: int,
                shift: Tensor | None) -> tuple[Tensor, Tensor, int, Tensor]:
    """One training window of `window` samples from state (at Euler step `step`).

    Returns (MSE (B,) against the target at `shift`, or at the window's best shift if None; the
    last state, cut from the graph; its step; the shift used).
    """
    states = window_states(net, state, window)
    steps = step + STEPS_PER_SAMPLE * torch.arange(1, window + 1)
    y = net.output(states)
    if shift is None:
        shift = target.best_shift(y, steps)
    mse = (y - target.at(steps, shift).to(y.dtype)).pow(2).mean(dim=(1, 2))
    return mse, states[:, -1].detach(), int(steps[-1]), shift


class _Window(torch.autograd.Function):
    """Euler steps from a state with a hand-written backward pass through time.

    forward(state (B, 4N), ta, tr, w_fe, beta (B, 1, 1), w (B, N, N), c (B, 2, N), dt, steps, stride)
    -> the states (B, steps, 4N) after every stride-th step. The arithmetic of euler_step (it
    calls it): the exported CPGStep's equations, which it evaluates in a fused form that differs
    in the last bits only (the free-run judgement runs the exported form). The backward pass is the
    adjoint of those steps, written out: on networks this small autograd's bookkeeping of ~15
    tiny operations a step, not the arithmetic, is the cost, and the written-out pass is several
    times faster (checked against autograd in tests/test_cpg_train.py).
    """

    @staticmethod
    def forward(ctx, state, ta, tr, w_fe, beta, w, c, dt, steps, stride):
        trace = [state]
        for _ in range(steps * stride):
            state = euler_step(state, ta, tr, w_fe, beta, w, c, dt)
            trace.append(state)
        trace = torch.stack(trace, dim=1)  # (B, 1 + steps * stride, 4N)
        ctx.save_for_backward(trace, ta, tr, w_fe, beta, w, c)
        ctx.dt, ctx.stride = dt, stride
        return trace[:, stride::stride].clone()

    @staticmethod
    def backward(ctx, grad_states):
        trace, ta, tr, w_fe, beta, w, c = ctx.saved_tensors
        dt, stride = ctx.dt, ctx.stride
        batch, n = w.shape[0], w.shape[-1]
        x = trace.reshape(batch, trace.shape[1], 4, n)
        grad_states = grad_states.reshape(batch, -1, 4, n)
        a, b = dt / tr, dt / ta
        lam_u = torch.zeros(batch, 2, n, dtype=trace.dtype)
        lam_v = torch.zeros_like(lam_u)
        grads = {name: torch.zeros_like(t) for name, t in (("ta", ta), ("tr", tr), ("w_fe", w_fe),
                                                            ("beta", beta), ("w", w), ("c", c))}
        sum_a = torch.zeros_like(tr)  # d loss / d a, summed over steps
        sum_b = torch.zeros_like(ta)
        for k in range(trace.shape[1] - 1, 0, -1):
            if k % stride == 0:  # the loss reads the state after step k
                lam_u = lam_u + grad_states[:, k // stride - 1, :2]
                lam_v = lam_v + grad_states[:, k // stride - 1, 2:]
            # step k maps the state before it, x[:, k - 1], to x[:, k]
            u, v = x[:, k - 1, :2], x[:, k - 1, 2:]
            active = (u > 0).to(u.dtype)
            g = u * active
            flipped = torch.flip(g, [1])
            drive = c - u - w_fe * flipped - beta * v - torch.matmul(g, w)
            sum_a += (lam_u * drive).sum(dim=(1, 2), keepdim=True)
            sum_b += (lam_v * (g - v)).sum(dim=(1, 2), keepdim=True)
            a_lam = a * lam_u
            grads["c"] += a_lam
            grads["w_fe"] -= (a_lam * flipped).sum(dim=(1, 2), keepdim=True)
            grads["beta"] -= (a_lam * v).sum(dim=(1, 2), keepdim=True)
            grads["w"] -= torch.matmul(g.transpose(1, 2), a_lam)
            # through g = relu(u): the other channel (w_fe), the coupled units (W), v's drive
            through_g = -(w_fe * torch.flip(a_lam, [1]) + torch.matmul(a_lam, w.transpose(1, 2))) + b * lam_v
            lam_u, lam_v = lam_u - a_lam + active * through_g, lam_v - b * lam_v - beta * a_lam
        grads["tr"] = -sum_a * dt / tr.pow(2)
        grads["ta"] = -sum_b * dt / ta.pow(2)
        grad_state = torch.cat([lam_u, lam_v], dim=1).reshape(batch, 4 * n)
        return (grad_state, grads["ta"], grads["tr"], grads["w_fe"], grads["beta"], grads["w"], grads["c"],
                None, None, None)


def window_states(net: CPGNetwork, state: Tensor, steps: int, stride: int = STEPS_PER_SAMPLE) -> Tensor:
    """net.trajectory(state, steps, stride), differentiable through `_Window`'s backward pass."""
    p = net.params()
    ta, tr, w_fe, beta = (x.reshape(-1, 1, 1) for x in p.unit)
    return _Window.apply(state, ta, tr, w_fe, beta, p.w, p.c, net.config.dt, steps, stride)


def _restart(net: CPGNetwork, skip_periods: float) -> tuple[Tensor, int]:
    """The state skip_periods after the initial state (no gradient), and its step number."""
    steps = round(skip_periods * STEPS_PER_PERIOD)
    state = net.initial_state()
    if steps:
        with torch.no_grad():
            state = net.trajectory(state, 1, stride=steps)[:, -1]
    return state, steps


def _frequency_loss(net: CPGNetwork, threshold: float | None) -> Tensor | float:
    """The paper's frequency regularizer, relative to the target frequency, or 0 when off."""
    if threshold is None:
        return 0.0
    return frequency_penalty(net.omega() / TARGET_OMEGA, 1.0, threshold).sum()


@torch.no_grad()
def tie_leg_copies(body: CPGNetwork) -> None:
    """Keep a body of six leg copies (train_body) six copies while it trains.

    Each leg's coupling and tonic-input gradients are replaced by their mean over the six legs,
    and every coxa-to-coxa coupling hat gets the mean of theirs (so the couplings keep their
    ratios, and every coxa its equal share). The readouts stay each leg's own.
    """
    k, legs = JOINTS_PER_LEG, len(LEGS)
    c = body.c_hat.grad
    if c is not None:
        c.copy_(c.reshape(body.batch, 2, legs, k).mean(2, keepdim=True).expand(-1, -1, legs, -1).reshape(c.shape))
    w = body.w_hat.grad
    if w is not None:
        blocks = [w[:, l * k:(l + 1) * k, l * k:(l + 1) * k] for l in range(legs)]
        mean = torch.stack(blocks).mean(0)
        for block in blocks:
            block.copy_(mean)
        between = body.coupling_upper.clone()
        for l in range(legs):
            between[l * k:(l + 1) * k, l * k:(l + 1) * k] = False
        w[:, between] = w[:, between].mean(-1, keepdim=True)


def _clip_per_member(params: list[Tensor], max_norm: float) -> None:
    """Scale each batch member's gradient (over all parameters) to norm <= max_norm.

    Members are independent networks: one member's spike must not shrink the others' steps.
    """
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    norms = torch.stack([g.reshape(g.shape[0], -1).pow(2).sum(1) for g in grads]).sum(0).sqrt()
    scale = (max_norm / norms.clamp_min(1e-12)).clamp(max=1.0)
    for g in grads:
        g.mul_(scale.reshape(-1, *([1] * (g.dim() - 1))))


# --- frequency and selection ---------------------------------------------------------------------


@torch.no_grad()
def measured_period(net: CPGNetwork, first_period: float = 5.0, periods: float = 30.0) -> Tensor:
    """The free-run period (B,) in model units: median over units of u_e - u_f's period.

    By default from period 5 (where the evaluation starts) over 30 periods: a network that
    settles slowly has its cycle's period only after its transient.
    """
    start = round(first_period * STEPS_PER_PERIOD)
    states = net.trajectory(net.initial_state(), start + round(periods * STEPS_PER_PERIOD))[:, start:]
    n, dt = net.n_units, PERIOD / STEPS_PER_PERIOD
    result = []
    for member in states:
        found = [oscillation_period((member[:, i] - member[:, n + i]).numpy(), dt) for i in range(n)]
        result.append(np.nanmedian(found) if not np.isnan(found).all() else math.nan)
    return torch.tensor(result, dtype=net.ta_hat.dtype)


def calibrate_frequency(net: CPGNetwork, rounds: int = 2) -> Tensor:
    """Scale each member's time so its free run has the gait period; returns the total factors (B,).

    Two rounds, because the Euler step does not scale with the time constants: after the first
    the remaining error is that small discretization effect (well under 0.1 %).
    """
    total = torch.ones(net.batch, dtype=net.ta_hat.dtype)
    for _ in range(rounds):
        period = measured_period(net)
        factor = torch.where(torch.isfinite(period), PERIOD / period, torch.ones_like(period))
        net.scale_time(factor)
        total = total * factor
    return total


def judge(net: CPGNetwork, target: PeriodicTarget, config: TrainConfig,
          joint_names: tuple[str, ...] | None = None) -> list[Evaluation]:
    """The Evaluation of every member, run freely from the initial state."""
    run = free_run(net.freeze(), net.initial_state(), config.eval_periods)
    return evaluate(run, target, config.eval_windows, joint_names)


def _best(evaluations: list[Evaluation], limits: dict | None = None) -> int:
    """The member with the lowest worst-window RMSE (non-finite counts as worst).

    With limits (TARGETS["body"]): members meeting every limit first, then the one furthest inside
    the limits, i.e. with the lowest worst ratio of a figure (early and late RMSE, frequency error,
    amplitude drift, tripod phase error, unit period spread) to its limit.
    """
    def score(e: Evaluation) -> tuple:
        if limits is None:
            value = e.rmse
            return (value if math.isfinite(value) else math.inf,)
        figures = {"rmse_early": e.windows[0].rmse, "rmse_late": e.windows[-1].rmse,
                   "frequency_error": abs(e.frequency_error), "amplitude_drift": e.amplitude_drift,
                   "tripod_phase_error": e.tripod_phase_error, "unit_period_spread": e.unit_period_spread}
        value = max(figures[name] / limit for name, limit in limits.items())
        value = value if math.isfinite(value) else math.inf
        return (value > 1, value)

    scores = [score(e) for e in evaluations]
    return min(range(len(scores)), key=scores.__getitem__)


# --- the phases ----------------------------------------------------------------------------------


def train_unit(config: TrainConfig, generator: torch.Generator, progress: Progress) -> tuple[CPGNetwork, PhaseReport]:
    """Phase (a): the best of a batch of single units trained on the gait-frequency sinusoid."""
    started = time.monotonic()
    phase = config.unit
    target = PeriodicTarget.sinusoid()
    net = random_init(phase.inits, 1, generator, target_omega=TARGET_OMEGA)
    start_rmse, end_rmse = fit(net, target, phase, progress, "unit")
    factors = calibrate_frequency(net)
    evaluations = judge(net, target, config)
    kept = _best(evaluations)
    report = PhaseReport("unit", time.monotonic() - started, phase.iterations, phase.inits, start_rmse, end_rmse,
                         kept, evaluations[kept].to_dict(),
                         notes={"time_scale": float(factors[kept]), **_unit_values(net.select(kept))})
    progress.done(f"unit: free-run rmse {evaluations[kept].rmse:.4f}, frequency error "
                  f"{100 * evaluations[kept].frequency_error:+.3f} %, {report.seconds:.0f} s")
    return net.select(kept), report


def _unit_values(net: CPGNetwork) -> dict:
    with torch.no_grad():
        unit = net.unit_params()
    return {name: float(getattr(unit, name)[0]) for name in UnitParams._fields}


def train_legs(unit: CPGNetwork, target: PeriodicTarget, config: TrainConfig, generator: torch.Generator,
               progress: Progress) -> tuple[CPGNetwork, PhaseReport]:
    """Phase (b): one leg CPG (3 units) per initialization, with the readouts of all six legs.

    The six legs of the body are copies of one leg network, each with its own readout: a batch
    member is a 3-unit network with 18 outputs, leg l's three joints in outputs 3l..3l+2. Why one
    network: the legs must keep one period to the cycle for 150 periods, and six separately
    trained legs do not (their own coupling and tonic inputs move each one's frequency by several
    %, more than coxa coupling weak enough for the fixed-point condition can lock). Copies of one
    network have its period exactly and, started from the same initial state, move in step; the
    tripod gait's phases are in the readouts (a unit's u_e and u_f are half a period apart, so a
    linear readout of them has both tripods' phases). Each leg is still judged on its own joints.

    The unit parameters start as (a)'s and are trained with the rest (a leg's coupling and tonic
    inputs move its frequency; its time scale is set from its measured period first, and again
    after training). Windows after each restart teach the transient into the cycle, the settled
    run (PhaseConfig.settled_periods) the cycle itself.
    """
    started = time.monotonic()
    phase = config.legs
    legs = random_init(phase.inits, JOINTS_PER_LEG, generator, n_out=len(LEGS) * JOINTS_PER_LEG)
    _share_unit(legs, unit)
    calibrate_frequency(legs)
    fit_readout(legs, target, phase.skip_periods)
    start_rmse, end_rmse = fit(legs, target, phase, progress, "legs")
    factors = calibrate_frequency(legs)
    fit_readout_to_run(legs, target, config.refit_windows)
    run = free_run(legs.freeze(), legs.initial_state(), config.eval_periods)
    per_leg = [evaluate(FreeRun(run.outputs[:, :, l * JOINTS_PER_LEG:(l + 1) * JOINTS_PER_LEG], run.states),
                        PeriodicTarget(_leg_table(target, l)), config.eval_windows) for l in range(len(LEGS))]
    worst = np.array([[e.rmse for e in leg] for leg in per_leg]).T  # (inits, legs)
    members = [{"rmse": float(worst[m].max()), "leg_rmse": [leg[m].rmse for leg in per_leg],
                "legs": [leg[m].to_dict() for leg in per_leg], "time_scale": float(factors[m])}
               for m in range(phase.inits)]
    kept = int(np.argmin(np.where(np.isfinite(worst), worst, np.inf).max(axis=1)))
    report = PhaseReport("legs", time.monotonic() - started, phase.iterations, phase.inits, start_rmse, end_rmse,
                         kept, members[kept], notes={"members": members})
    progress.done(f"legs: worst leg rmse {members[kept]['rmse']:.4f}, {report.seconds:.0f} s")
    return legs, report


def _report_member(report: PhaseReport, member: int) -> None:
    """Make phase (b)'s report describe `member`, the leg network the kept body is made of."""
    report.kept = member
    report.evaluation = report.notes["members"][member]


def _share_unit(net: CPGNetwork, unit: CPGNetwork) -> None:
    """Copy the unit parameters' hats of a 1-member network to every member of net.

    The hats, not the effective values: beta's hat is its room above the fixed-point bound, so a
    leg keeps (a)'s margin whatever coupling it learns.
    """
    with torch.no_grad():
        for mine, theirs in zip(net.unit_parameters(), unit.unit_parameters()):
            mine.copy_(theirs.expand_as(mine))


def _leg_table(target: PeriodicTarget, leg: int) -> Tensor:
    return target.table[:, :, leg * JOINTS_PER_LEG:(leg + 1) * JOINTS_PER_LEG]


def _joint_names() -> tuple[str, ...]:
    return tuple(f"{leg}.{joint}" for leg in LEGS for joint in ("coxa", "femur", "tibia"))


@torch.no_grad()
def fit_readout(net: CPGNetwork, target: PeriodicTarget, skip_periods: float,
                window_periods: float = 2.0) -> Tensor:
    """Refit W_out, b_out by least squares at the best phase shift; returns the RMSE (B,).

    The states are a window after skip_periods from the initial state. Each candidate shift (every
    tenth step of the period) is refitted and scored; each member keeps its best common shift. The
    masks are respected (refit_readout), so a block-diagonal readout stays block-diagonal.
    """
    state, step = _restart(net, skip_periods)
    window = round(window_periods * STEPS_PER_PERIOD / STEPS_PER_SAMPLE)
    states = net.trajectory(state, window, stride=STEPS_PER_SAMPLE)
    steps = step + STEPS_PER_SAMPLE * torch.arange(1, window + 1)
    candidates = torch.arange(0, STEPS_PER_PERIOD, 10)
    scores = []
    for s in candidates:
        shift = torch.full((net.batch,), int(s))
        rmse = refit_readout(net, states, target.at(steps, shift))
        scores.append(rmse.double().pow(2))
    scores = torch.stack(scores, dim=1)  # (B, candidates)
    shift = candidates[scores.argmin(dim=1)]
    return refit_readout(net, states, target.at(steps, shift))


@torch.no_grad()
def fit_readout_to_run(net: CPGNetwork, target: PeriodicTarget,
                       windows: tuple[tuple[float, float], ...]) -> Tensor:
    """Refit W_out, b_out by least squares on several windows (periods) of one free run from the
    initial state; returns the RMSE (B,) over them.

    Each window's target is at that window's best common shift for the current readout (a
    network whose phase creeps by a fraction of a % a period is at another phase 100 periods
    on); the readout then serves the early cycle and the settled one alike.
    """
    def sample(period: float) -> int:
        return round(period * STEPS_PER_PERIOD / STEPS_PER_SAMPLE)

    end = sample(max(last for _, last in windows))
    states = net.trajectory(net.initial_state(), end, stride=STEPS_PER_SAMPLE)
    steps = STEPS_PER_SAMPLE * torch.arange(1, end + 1)
    picked, targets = [], []
    for first, last in windows:
        rows = slice(sample(first), sample(last))
        shift = target.best_shift(net.output(states[:, rows]), steps[rows])
        picked.append(states[:, rows])
        targets.append(target.at(steps[rows], shift))
    return refit_readout(net, torch.cat(picked, dim=1), torch.cat(targets, dim=1))


def leg_copies(legs: CPGNetwork) -> list[CPGNetwork]:
    """The six legs of phase (b)'s networks for merge_legs: leg l is a copy of each member with
    only leg l's readout rows (batch as legs)."""
    copies = []
    for l in range(len(LEGS)):
        rows = slice(l * JOINTS_PER_LEG, (l + 1) * JOINTS_PER_LEG)
        leg = CPGNetwork(JOINTS_PER_LEG, JOINTS_PER_LEG, legs.batch, legs.config, legs.coupling_mask,
                         legs.output_mask[rows]).to(legs.w_hat.dtype)
        with torch.no_grad():
            for name in ("ta_hat", "tr_hat", "w_fe_hat", "beta_hat", "w_hat", "c_hat"):
                getattr(leg, name).copy_(getattr(legs, name))
            leg.w_out.copy_(legs.w_out[:, rows])
            leg.b_out.copy_(legs.b_out[:, rows])
        copies.append(leg)
    return copies


MIN_COUPLING = 1e-4
"""The weakest initial coxa coupling (a third of a coxa's row): a leg network needs 3 times this
room (coupling_room) to be merged."""


@torch.no_grad()
def coupling_room(legs: CPGNetwork) -> Tensor:
    """What the fixed-point condition leaves (B,) for a coxa's coupling to the other legs' coxae:
    max_coupling (with the log-sum-exp margin for 18 units) less the coxa's own row sum in its leg.
    If another unit's row already exceeds what 18 units allow, there is none (the negative excess).
    A leg network whose own coupling leaves (next to) none cannot be merged into a body."""
    limit = max_coupling(legs.unit_params(), legs.config, n_units=len(LEGS) * JOINTS_PER_LEG)
    rows = legs.coupling().sum(-1)  # (B, 3)
    over = (rows > limit.unsqueeze(-1)).any(-1)
    return torch.where(over, limit - rows.amax(-1), limit - rows[:, 0])


def initial_coupling(legs: CPGNetwork, fraction: float) -> Tensor:
    """The coxa coupling (B, 6, 6) of phase (b)'s networks: `fraction` of the fixed-point room,
    the same total on every coxa.

    The room: max_coupling (with the log-sum-exp margin for 18 units) less the coxa's own row sum
    in its leg. The side pairs (front-middle, middle-rear) and the middle legs' left-right pair
    get a third of it each, the front and rear left-right pairs two thirds, so every coxa's
    row sums to the same value: six legs in step then feel the same inhibition, and stay in step.
    """
    third = (fraction * coupling_room(legs) / 3).clamp_min(MIN_COUPLING)
    weights = {(0, 1): 1, (1, 2): 1, (3, 4): 1, (4, 5): 1, (1, 4): 1, (0, 3): 2, (2, 5): 2}
    coupling = torch.zeros(legs.batch, len(LEGS), len(LEGS), dtype=legs.w_hat.dtype)
    for (a, b), share in weights.items():
        coupling[:, a, b] = coupling[:, b, a] = share * third
    return coupling


def train_body(legs: CPGNetwork, target: PeriodicTarget, config: TrainConfig,
               progress: Progress) -> tuple[CPGNetwork, PhaseReport]:
    """Phase (c): six copies of each leg network merged into a body, coxae coupled, trained whole.

    Every member of (b) whose own coupling leaves room for the coxa coupling (`coupling_room`)
    becomes one body; the readout is refitted by least squares at the merge.
    The bodies are trained with the copies tied (`tie_leg_copies`), then the frequency is
    calibrated and the readout refitted on the free run, and the same is done to the bodies as
    merged, untrained: the best of both sets is kept (training the whole body does not always
    improve on the merge; the report says which was kept and how both did).
    """
    started = time.monotonic()
    phase = config.body
    mergeable = torch.nonzero(coupling_room(legs) > 3 * MIN_COUPLING).squeeze(1).tolist()
    if not mergeable:
        raise HexbotError("no leg network of phase (b) leaves the fixed-point condition room for coxa coupling")
    legs = legs.select(mergeable)
    coupling = initial_coupling(legs, config.coupling_fraction)
    body = merge_legs(leg_copies(legs), coupling, keep_beta=True)
    first, last = config.refit_periods
    state, step = _restart(body, first)
    before = _window_rmse(body, target, state, step, window_periods=last - first)
    after = fit_readout(body, target, first, window_periods=last - first)
    merged = body.select(list(range(body.batch)))
    start_rmse, end_rmse = fit(body, target, phase, progress, "body", tie=tie_leg_copies)
    candidates = {}
    for name, net in (("trained", body), ("merged", merged)):
        factors = calibrate_frequency(net)
        fit_readout_to_run(net, target, config.refit_windows)
        evaluations = judge(net, target, config, _joint_names())
        kept = _best(evaluations, TARGETS["body"])
        candidates[name] = (net, kept, evaluations[kept], float(factors[kept]))
    choice = _best([candidates[name][2] for name in candidates], TARGETS["body"])
    name = list(candidates)[choice]
    net, kept, evaluation, factor = candidates[name]
    notes = {"kept": name, "coxa_coupling_row": float(coupling[kept].sum(-1)[0]),
             "merge_rmse_before_refit": float(before[kept]), "merge_rmse_after_refit": float(after[kept]),
             "time_scale": factor, **{f"{other}_rmse": candidates[other][2].rmse for other in candidates}}
    report = PhaseReport("body", time.monotonic() - started, phase.iterations, body.batch, start_rmse, end_rmse,
                         mergeable[kept], evaluation.to_dict(), notes)
    progress.done(f"body: free-run rmse {evaluation.rmse:.4f} ({name}), {report.seconds:.0f} s")
    return net.select(kept), report


@torch.no_grad()
def _window_rmse(net: CPGNetwork, target: PeriodicTarget, state: Tensor, step: int,
                 window_periods: float = 2.0) -> Tensor:
    """RMSE (B,) of one window from state (at step), with each member's best common shift."""
    window = round(window_periods * STEPS_PER_PERIOD / STEPS_PER_SAMPLE)
    y = net.output(net.trajectory(state, window, stride=STEPS_PER_SAMPLE))
    steps = step + STEPS_PER_SAMPLE * torch.arange(1, window + 1)
    return target.rmse(y, steps)[0]


# --- the pipeline --------------------------------------------------------------------------------


def train(dataset: IkDataset, seed: int = 0, config: TrainConfig = TrainConfig(),
          progress: bool = True) -> tuple[CPGNetwork, TrainingReport]:
    """Phases (a) to (c) on an IK dataset: (the kept 18-unit network, its report). Seeded."""
    if tuple(dataset.joint_names) != _joint_names():
        raise HexbotError(f"the dataset's joints {dataset.joint_names[:3]}... are not the canonical 18 "
                          f"(legs {', '.join(LEGS)}; coxa, femur, tibia)")
    started = time.monotonic()
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    display = Progress(progress)
    target = PeriodicTarget.from_signals(dataset.signals)
    with _single_thread():
        unit, unit_report = train_unit(config, generator, display)
        legs, legs_report = train_legs(unit, target, config, generator, display)
        body, body_report = train_body(legs, target, config, display)
        _report_member(legs_report, body_report.kept)  # (b)'s figures are those of the body's legs
    seconds = time.monotonic() - started
    phases = [unit_report, legs_report, body_report]
    report = TrainingReport(seed, asdict(config), phases, body_report.evaluation,
                            check_targets(phases, seconds), seconds)
    return body, report


class _single_thread:
    """Run with one torch thread: the networks are small, so threads only add synchronization
    (and the machine is shared); restores the previous setting."""

    def __enter__(self):
        self.previous = torch.get_num_threads()
        torch.set_num_threads(1)

    def __exit__(self, *exc):
        torch.set_num_threads(self.previous)


def check_targets(phases: list[PhaseReport], seconds: float) -> dict:
    """Each of the issue's targets: {"value", "limit", "met"}; the values are the measured ones."""
    unit, legs, body = (p.evaluation for p in phases)
    values = {
        "unit.rmse": unit["rmse"],
        "unit.frequency_error": abs(unit["frequency_error"]),
        "unit.amplitude_drift": unit["amplitude_drift"],
        "legs.leg_rmse": max(legs["leg_rmse"]),
        "legs.unit_period_spread": legs["legs"][0]["unit_period_spread"],
        "body.rmse_early": body["windows"][0]["rmse"],
        "body.rmse_late": body["windows"][-1]["rmse"],
        "body.frequency_error": abs(body["frequency_error"]),
        "body.amplitude_drift": body["amplitude_drift"],
        "body.tripod_phase_error": body["tripod_phase_error"],
        "body.unit_period_spread": body["unit_period_spread"],
        "pipeline_seconds": seconds,
    }
    result = {}
    for name, value in values.items():
        group, _, key = name.partition(".")
        limit = TARGETS[group][key] if key else TARGETS[group]
        result[name] = {"value": value, "limit": limit, "met": bool(value <= limit)}
    return result


# --- export ----------------------------------------------------------------------------------


DIGEST_STEPS = 2000
"""Steps from initial_state() whose angles the export fingerprints (`output_digest`)."""


def export_model(body: CPGNetwork, dataset: IkDataset, report: TrainingReport, path: str | Path,
                 config: TrainConfig = TrainConfig()) -> None:
    """Write the trained body as a hexbot CPG file, the report as its `training` metadata.

    The metadata also carries the fingerprint of the first DIGEST_STEPS angles this process
    computes, so any later process loading the file can check it reproduces them bit for bit.
    """
    from hexbot.gaits.cpg_model import CpgPolicy, export_cpg

    def policy(training: dict) -> CpgPolicy:
        return CpgPolicy(body.freeze(0), list(dataset.joint_names), dataset.lower, dataset.upper,
                         period=dataset.period, warmup_steps=round(config.warmup_periods * STEPS_PER_PERIOD),
                         training_report=training)

    digest = output_digest(policy({}), DIGEST_STEPS)
    export_cpg(policy({**report.to_dict(), "output_digest": {"steps": DIGEST_STEPS, "sha256": digest}}), path)


@torch.no_grad()
def output_digest(model, steps: int) -> str:
    """SHA-256 of the angles (float32 bytes) of `steps` steps of a CPG model from its initial_state()."""
    digest = hashlib.sha256()
    state = model.initial_state()
    for _ in range(steps):
        state, angles = model(state)
        digest.update(angles.detach().contiguous().numpy().tobytes())
    return digest.hexdigest()
