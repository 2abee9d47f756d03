"""The three phases (the package docstring gives the plan): (a) `train_unit`, (b) `train_legs`,
(c) `train_body`.

With them what they share and what the merge into a body needs: the least-squares refits of the
readout (`fit_readout`, `fit_readout_to_run`), the six leg copies and their coxa coupling
(`leg_copies`, `coupling_room`, `initial_coupling`), and `tie_leg_copies`, which keeps the copies
copies while the body trains.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from hexbot.errors import HexbotError
from hexbot.gaits.cpg import (STEPS_PER_PERIOD, STEPS_PER_SAMPLE, TARGET_OMEGA, CPGNetwork, UnitParams, max_coupling,
                              merge_legs, random_init, refit_readout)
from hexbot.training.evaluation import JOINTS_PER_LEG, LEGS, FreeRun, PeriodicTarget, evaluate, free_run, scripted
from hexbot.training.loop import fit, restart, trajectory
from hexbot.training.reports import PhaseReport, Progress, Stopwatch
from hexbot.training.selection import best, calibrate_frequency, judge
from hexbot.training.settings import TARGETS, TrainConfig


def train_unit(config: TrainConfig, generator: torch.Generator, progress: Progress) -> tuple[CPGNetwork, PhaseReport]:
    """Phase (a): the best of a batch of single units trained on the gait-frequency sinusoid."""
    watch = Stopwatch()
    phase = config.unit
    target = PeriodicTarget.sinusoid()
    net = random_init(phase.inits, 1, generator, target_omega=TARGET_OMEGA)
    start_rmse, end_rmse = fit(net, target, phase, progress, "unit")
    factors = calibrate_frequency(net)
    evaluations = judge(net, target, config)
    kept = best(evaluations)
    report = PhaseReport("unit", watch.seconds, phase.iterations, phase.inits, start_rmse, end_rmse,
                         kept, evaluations[kept].to_dict(),
                         notes={"time_scale": float(factors[kept]), **_unit_values(net.select(kept))},
                         cpu_seconds=watch.cpu_seconds)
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
    watch = Stopwatch()
    phase = config.legs
    legs = random_init(phase.inits, JOINTS_PER_LEG, generator, n_out=len(LEGS) * JOINTS_PER_LEG)
    _share_unit(legs, unit)
    calibrate_frequency(legs)
    fit_readout(legs, target, phase.skip_periods)
    start_rmse, end_rmse = fit(legs, target, phase, progress, "legs")
    factors = calibrate_frequency(legs)
    fit_readout_to_run(legs, target, config.refit_windows)
    run = free_run(scripted(legs.freeze()), legs.initial_state(), config.eval_periods, legs.n_units)
    per_leg = [evaluate(FreeRun(run.outputs[:, :, l * JOINTS_PER_LEG:(l + 1) * JOINTS_PER_LEG], run.units),
                        PeriodicTarget(_leg_table(target, l)), config.eval_windows) for l in range(len(LEGS))]
    worst = np.array([[e.rmse for e in leg] for leg in per_leg]).T  # (inits, legs)
    members = [{"rmse": float(worst[m].max()), "leg_rmse": [leg[m].rmse for leg in per_leg],
                "legs": [leg[m].to_dict() for leg in per_leg], "time_scale": float(factors[m])}
               for m in range(phase.inits)]
    kept = int(np.argmin(np.where(np.isfinite(worst), worst, np.inf).max(axis=1)))
    report = PhaseReport("legs", watch.seconds, phase.iterations, phase.inits, start_rmse, end_rmse,
                         kept, members[kept], notes={"members": members}, cpu_seconds=watch.cpu_seconds)
    progress.done(f"legs: worst leg rmse {members[kept]['rmse']:.4f}, {report.seconds:.0f} s")
    return legs, report


def report_member(report: PhaseReport, member: int) -> None:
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


def joint_names() -> tuple[str, ...]:
    return tuple(f"{leg}.{joint}" for leg in LEGS for joint in ("coxa", "femur", "tibia"))


@torch.no_grad()
def fit_readout(net: CPGNetwork, target: PeriodicTarget, skip_periods: float,
                window_periods: float = 2.0) -> Tensor:
    """Refit W_out, b_out by least squares at the best phase shift; returns the RMSE (B,).

    The states are a window after skip_periods from the initial state. Each candidate shift (every
    tenth step of the period) is refitted and scored; each member keeps its best common shift. The
    masks are respected (refit_readout), so a block-diagonal readout stays block-diagonal.
    """
    state, step = restart(net, skip_periods)
    window = round(window_periods * STEPS_PER_PERIOD / STEPS_PER_SAMPLE)
    states = trajectory(net, state, window, stride=STEPS_PER_SAMPLE)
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
    states = trajectory(net, net.initial_state(), end, stride=STEPS_PER_SAMPLE)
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
    watch = Stopwatch()
    phase = config.body
    mergeable = torch.nonzero(coupling_room(legs) > 3 * MIN_COUPLING).squeeze(1).tolist()
    if not mergeable:
        raise HexbotError("no leg network of phase (b) leaves the fixed-point condition room for coxa coupling")
    legs = legs.select(mergeable)
    coupling = initial_coupling(legs, config.coupling_fraction)
    body = merge_legs(leg_copies(legs), coupling, keep_beta=True)
    first, last = config.refit_periods
    state, step = restart(body, first)
    before = _window_rmse(body, target, state, step, window_periods=last - first)
    after = fit_readout(body, target, first, window_periods=last - first)
    merged = body.select(list(range(body.batch)))
    start_rmse, end_rmse = fit(body, target, phase, progress, "body", tie=tie_leg_copies)
    candidates = {}
    for name, net in (("trained", body), ("merged", merged)):
        factors = calibrate_frequency(net)
        fit_readout_to_run(net, target, config.refit_windows)
        evaluations = judge(net, target, config, joint_names())
        kept = best(evaluations, TARGETS["body"])
        candidates[name] = (net, kept, evaluations[kept], float(factors[kept]))
    choice = best([candidates[name][2] for name in candidates], TARGETS["body"])
    name = list(candidates)[choice]
    net, kept, evaluation, factor = candidates[name]
    notes = {"kept": name, "coxa_coupling_row": float(coupling[kept].sum(-1)[0]),
             "merge_rmse_before_refit": float(before[kept]), "merge_rmse_after_refit": float(after[kept]),
             "time_scale": factor, **{f"{other}_rmse": candidates[other][2].rmse for other in candidates}}
    report = PhaseReport("body", watch.seconds, phase.iterations, body.batch, start_rmse, end_rmse,
                         mergeable[kept], evaluation.to_dict(), notes, cpu_seconds=watch.cpu_seconds)
    progress.done(f"body: free-run rmse {evaluation.rmse:.4f} ({name}), {report.seconds:.0f} s")
    return net.select(kept), report


@torch.no_grad()
def _window_rmse(net: CPGNetwork, target: PeriodicTarget, state: Tensor, step: int,
                 window_periods: float = 2.0) -> Tensor:
    """RMSE (B,) of one window from state (at step), with each member's best common shift."""
    window = round(window_periods * STEPS_PER_PERIOD / STEPS_PER_SAMPLE)
    y = net.output(trajectory(net, state, window, stride=STEPS_PER_SAMPLE))
    steps = step + STEPS_PER_SAMPLE * torch.arange(1, window + 1)
    return target.rmse(y, steps)[0]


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
