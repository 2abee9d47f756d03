"""Judging a batch of networks by their free run: its period (`measured_period`), the time
scaling that puts it on the gait's (`calibrate_frequency`), its figures (`judge`) and the member
kept (`best`).

A network is judged only on what it does freely from the initial state, never on its training
windows: a network can fit its windows and still settle on a worse cycle when run for long.
After each phase the period of that free run is measured and the time constants scaled to put
it exactly on the target (`calibrate_frequency`): scaling Ta and Tr together changes the
frequency and nothing else (see CPGNetwork.scale_time).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from hexbot.gaits.cpg import PERIOD, STEPS_PER_PERIOD, CPGNetwork, oscillation_period
from hexbot.training.evaluation import Evaluation, PeriodicTarget, evaluate, free_run, scripted
from hexbot.training.loop import trajectory
from hexbot.training.settings import TrainConfig


@torch.no_grad()
def measured_period(net: CPGNetwork, first_period: float = 5.0, periods: float = 30.0) -> Tensor:
    """The free-run period (B,) in model units: median over units of u_e - u_f's period.

    By default from period 5 (where the evaluation starts) over 30 periods: a network that
    settles slowly has its cycle's period only after its transient.
    """
    start = round(first_period * STEPS_PER_PERIOD)
    states = trajectory(net, net.initial_state(), start + round(periods * STEPS_PER_PERIOD))[:, start:]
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
    run = free_run(scripted(net.freeze()), net.initial_state(), config.eval_periods, net.n_units)
    return evaluate(run, target, config.eval_windows, joint_names)


def best(evaluations: list[Evaluation], limits: dict | None = None) -> int:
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
