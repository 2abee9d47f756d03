"""Phase (d), the command: the body of phase (c) learns to follow the IK gait at every command of
the grid (hexbot.training.ik_grid) through its readout (hexbot.gaits.cpg_command), and on the
stride limit with the lower swings the IK gait lifts when it steps faster.

The body's rhythm (its unit parameters, its coupling, its tonic inputs) is kept as (c) left it:
the IK gait walks every command at one cadence, and the no-fixed-point guarantee rests on those
parameters alone. What is learned is the readout's polynomial in the command (`CommandPathway`),
by least squares on free runs at every trained command (each leg's outputs from its own units, as
in (c)), with the target at the phase shift the body settled on at the default command: one shift
for every command, so that the phase of the legs does not jump when the command changes
(`fit_readout`). Then, the same way, its terms in the lift deficit on the grid's lifts, on what
the first fit leaves (so the walk at the own lift is the first fit's, exactly). The model is then
judged on the held-out commands and lifts (never looked at while fitting), the stop, and the
transition walk, by free runs from the initial state.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from hexbot.gaits.cpg import STEPS_PER_PERIOD, STEPS_PER_SAMPLE, CPGConfig, CPGNetwork, CPGParams
from hexbot.gaits.cpg_command import SteerableStep, exponents, features, lift_deficit, readout_weights, stance_steps
from hexbot.gaits.ik import PATTERNS
from hexbot.training.evaluation import PeriodicTarget, evaluate, free_run, scripted
from hexbot.training.ik_grid import CommandGrid, Lifts
from hexbot.training.reports import PhaseReport, Progress, Stopwatch
from hexbot.training.settings import SteeringConfig


def train_steering(body: CPGNetwork, grid: CommandGrid, shift: int, config: SteeringConfig,
                   progress: Progress) -> tuple[CommandPathway, PhaseReport]:
    """Phase (d) (module docstring): the fitted pathway and its report. shift: the body's phase
    shift at the default command, in Euler steps (its evaluation's first window)."""
    watch = Stopwatch()
    trained = np.flatnonzero(grid.trained)
    targets = PeriodicTarget.from_signals_batch(grid.signals)
    drives = torch.as_tensor(grid.normalized, dtype=torch.float32)

    pathway = CommandPathway.of_body(body, config.degree, torch.as_tensor(grid.stand),
                                     duty=PATTERNS[grid.gait.pattern].duty,
                                     lift_degree=config.lift_degree if grid.lifts is not None else 0)
    fit_rmse = fit_readout(pathway, drives[trained], targets.select(trained), shift, config.fit_windows)
    notes = {"fit_rmse": fit_rmse, "shift_steps": shift, "commands_trained": len(trained)}
    if grid.lifts is not None:
        notes.update(fit_lifts(pathway, grid.lifts, grid.scale, shift, config))
    step = scripted(pathway.freeze())
    held_out = np.flatnonzero(grid.held_out)
    notes["commands_held_out"] = len(held_out)
    evaluation = {
        "held_out": judge_commands(step, drives[held_out], targets.select(held_out), config),
        "stop": judge_stop(step, grid),
        "transitions": judge_transitions(step, grid, shift),
    }
    if grid.lifts is not None:
        evaluation["lifts"] = judge_lifts(step, grid.lifts, grid.scale, config)
    evaluation["rmse"] = max(evaluation[name]["worst"]["rmse"] for name in ("held_out", "lifts") if name in evaluation)
    report = PhaseReport("command", watch.seconds, 0, 1, fit_rmse, fit_rmse, 0, evaluation, notes, watch.cpu_seconds)
    progress.done(f"command: held-out free-run rmse up to {evaluation['rmse']:.4f}, {report.seconds:.0f} s")
    return pathway, report


class CommandPathway:
    """The command's part of a steerable CPG around trained units, whose parameters it leaves as
    they are: the readout's W_p (P, 2N, n_out), b_p (P, n_out) (`fit_readout` fits them), W_p
    masked to the readout structure (output_mask (n_out, 2N): each leg reads its own units), its
    monomials in the drive and, up to lift_degree, the lift deficit."""

    def __init__(self, units: CPGParams, config: CPGConfig, output_mask: Tensor, degree: int, stand: Tensor,
                 duty: float = 0.5, lift_degree: int = 0):
        self.units, self.config = units, config
        self.n_units = int(units.w.shape[-1])
        self.powers = exponents(degree, lift_degree)
        self.stand = torch.as_tensor(stand, dtype=torch.float32).reshape(-1)
        self.stance_steps = stance_steps(duty)
        n2, n_out, p = 2 * self.n_units, int(output_mask.shape[0]), len(self.powers)
        self.w_out = torch.zeros(p, n2, n_out)
        self.b_out = torch.zeros(p, n_out)
        self.mask = output_mask.T.float()  # (2N, n_out)

    @classmethod
    def of_body(cls, body: CPGNetwork, degree: int, stand: Tensor, duty: float = 0.5,
                lift_degree: int = 0) -> CommandPathway:
        """The pathway of a trained body (one network), its readout to be fitted."""
        if body.batch != 1:
            raise ValueError("a command pathway steers one body network")
        return cls(body.params(), body.config, body.output_mask, degree, stand, duty, lift_degree)

    @classmethod
    def of_step(cls, step, lift_degree: int) -> CommandPathway:
        """The pathway of a frozen step (a loaded file's, version 4 or 5) with its units and every
        term of its readout as they are, bit for bit, and room for terms in the lift deficit up to
        lift_degree (a version 4 file has none); each output reads the units its readout reads."""
        n, dt = int(step.n_units), float(step.dt)
        inhibition = step.inhibition
        units = CPGParams(ta=(dt / step.b)[None], tr=(dt / step.a)[None], w_fe=inhibition[0, n].reshape(1, 1),
                          beta=step.beta[None], w=inhibition[:n, :n][None], c=step.c.reshape(1, 2, n),
                          w_out=step.w_out[None], b_out=step.b_out[None])
        config = CPGConfig(parametrization="raw", dt=dt, c_min=float(step.c_min), c_max=float(step.c_min + step.c_span))
        powers = step.powers if step.powers.shape[1] > 3 else nn.functional.pad(step.powers, (0, 1))
        degree = int(powers[powers[:, 3] == 0].sum(1).max())
        path = cls(units, config, (step.w_out != 0).any(0).T, degree, step.stand, lift_degree=lift_degree)
        if not torch.equal(path.powers[:len(powers)], powers):
            raise ValueError(f"its readout's monomials are not the first of a polynomial of degree {degree} "
                             f"and lift degree {lift_degree}, in order")
        path.w_out[:len(powers)], path.b_out[:len(powers)] = step.w_out, step.b_out
        frozen = path.freeze()
        kept = {name: getattr(frozen, name) for name in ("a", "b", "beta", "inhibition", "c", "c_min", "c_span")}
        kept.update(w_out=frozen.w_out[:len(powers)], b_out=frozen.b_out[:len(powers)])
        for name, value in kept.items():
            if not torch.equal(value, getattr(step, name)):
                raise ValueError(f"its {name} did not come through bit for bit")
        return path

    def readout(self, states: Tensor, command: Tensor) -> Tensor:
        """y_walk (B, T, n_out) of states (B, T, 4N...) at constant commands (B, 3), drives (gate 1),
        or (B, 4), drives and lift shares."""
        phi = features(_variables(command), self.powers)
        weights = readout_weights(phi, self.w_out * self.mask)
        u = states[..., :2 * self.n_units]
        return torch.matmul(u, weights) + (phi @ self.b_out).unsqueeze(1)

    def freeze(self) -> SteerableStep:
        """The steerable step of the body and this readout, the one place a trained model's step is
        built: the command reaches the readout and the gate, never the units."""
        return SteerableStep(self.units, self.config, self.w_out * self.mask, self.b_out, self.powers,
                             self.stand, self.stance_steps)


# --- free runs of the frozen step ---------------------------------------------------------------


@torch.no_grad()
def run_at(step: SteerableStep, drives: Tensor, samples: list[int], stride: int = STEPS_PER_SAMPLE) -> Tensor:
    """The states (C, len(samples), 4N + 4) of free runs from the initial state at constant
    drives (C, 3), after the Euler steps stride * sample for each of the (increasing) samples."""
    state = step.initial_state(len(drives))
    picked, done = [], 0
    for sample in samples:
        state, _ = step(state, drives, stride * sample - done)
        done = stride * sample
        picked.append(state)
    return torch.stack(picked, dim=1)


def _samples(windows: tuple[tuple[float, float], ...]) -> list[int]:
    per_period = STEPS_PER_PERIOD / STEPS_PER_SAMPLE
    return [k for first, last in windows for k in range(round(first * per_period) + 1, round(last * per_period) + 1)]


def _variables(command: Tensor) -> Tensor:
    """(d, lambda) (B, 4) of commands (B, 3) (lambda 0) or (B, 4) (drive and lift share)."""
    return torch.cat([command[:, :3], lift_deficit(command)], 1)


@torch.no_grad()
def fit_readout(pathway: CommandPathway, commands: Tensor, targets: PeriodicTarget, shift: int,
                windows: tuple[tuple[float, float], ...]) -> float:
    """Refit the readout by least squares on free runs at the commands, target at the common
    shift; returns the RMSE over those samples. Commands (C, 3), drives at the own lift: its terms
    without the lift deficit; (C, 4), drives and lift shares: its terms in the deficit, on what the
    others leave. Each leg's outputs read only the units its mask allows (solved together, as they
    share it)."""
    samples = _samples(windows)
    # The units never see the command (hexbot.gaits.cpg_command): one free run is every command's.
    states = run_at(scripted(pathway.freeze()), commands[:1, :3], samples).expand(len(commands), -1, -1)
    steps = STEPS_PER_SAMPLE * torch.tensor(samples)
    rows = pathway.powers[:, 3] > 0 if commands.shape[1] > 3 else pathway.powers[:, 3] == 0
    pathway.w_out[rows], pathway.b_out[rows] = 0.0, 0.0
    target = targets.at(steps, torch.full((len(commands),), shift))  # (C, T, J)
    y = target - pathway.readout(states, commands).double()  # what the rows fitted are to add
    n2 = 2 * pathway.n_units
    u = states[..., :n2].double()
    phi = features(_variables(commands), pathway.powers[rows]).double()  # (C, P of the rows)
    mask = pathway.mask.bool()  # (2N, J)
    patterns, group = torch.unique(mask.T, dim=0, return_inverse=True)
    w_out = torch.zeros_like(pathway.w_out[rows], dtype=torch.float64)
    b_out = torch.zeros_like(pathway.b_out[rows], dtype=torch.float64)
    for g, pattern in enumerate(patterns):
        joints = torch.nonzero(group == g).squeeze(1)
        cols = torch.nonzero(pattern).squeeze(1)
        basis = torch.cat([u[..., cols], torch.ones(*u.shape[:2], 1, dtype=torch.float64)], dim=-1)  # (C, T, k+1)
        design = (phi[:, None, :, None] * basis[:, :, None, :]).reshape(-1, phi.shape[1] * basis.shape[-1])
        solution = torch.linalg.lstsq(design, y[..., joints].reshape(-1, len(joints)), driver="gelsd").solution
        solution = solution.reshape(phi.shape[1], basis.shape[-1], len(joints))
        w_out[:, cols[:, None], joints] = solution[:, :-1]
        b_out[:, joints] = solution[:, -1]
    pathway.w_out[rows], pathway.b_out[rows] = w_out.float(), b_out.float()
    error = pathway.readout(states, commands).double() - target
    return float(error.pow(2).mean().sqrt())


def step_commands(lifts: Lifts, scale: np.ndarray) -> Tensor:
    """The lifts as a step takes them (L, 4): the twist normalized by `scale`, then the lift share."""
    return torch.as_tensor(np.column_stack([lifts.commands / scale, lifts.shares]), dtype=torch.float32)


def fit_lifts(pathway: CommandPathway, lifts: Lifts, scale: np.ndarray, shift: int, config: SteeringConfig) -> dict:
    """Fit the readout's terms in the lift deficit on the trained lifts (`fit_readout`); notes."""
    trained = np.flatnonzero(~lifts.held_out)
    targets = PeriodicTarget.from_signals_batch(lifts.signals[trained])
    rmse = fit_readout(pathway, step_commands(lifts, scale)[trained], targets, shift, config.fit_windows)
    return {"lift_fit_rmse": rmse, "lifts_trained": len(trained), "lifts_held_out": int(lifts.held_out.sum())}


# --- judging ----------------------------------------------------------------------------------


def judge_lifts(step: SteerableStep, lifts: Lifts, scale: np.ndarray, config: SteeringConfig) -> dict:
    """The held-out lifts judged as the held-out commands are (`judge_commands`)."""
    held = np.flatnonzero(lifts.held_out)
    return judge_commands(step, step_commands(lifts, scale)[held], PeriodicTarget.from_signals_batch(lifts.signals[held]),
                          config)


@torch.no_grad()
def judge_commands(step: SteerableStep, drives: Tensor, targets: PeriodicTarget, config: SteeringConfig) -> dict:
    """Free runs from the initial state at each drive, judged as the body is (evaluation.evaluate):
    each command's figures, and the worst of each over the commands."""
    from hexbot.training.phases import joint_names

    commands = []
    for first in range(0, len(drives), config.chunk):
        chunk = torch.arange(first, min(first + config.chunk, len(drives)))
        run = free_run(lambda state, drive=drives[chunk]: step(state, drive, 1), step.initial_state(len(chunk)),
                       config.eval_windows[-1][1], step.n_units)
        for k, e in zip(chunk.tolist(), evaluate(run, targets.select(chunk), config.eval_windows, joint_names())):
            commands.append({"command": drives[k].tolist(), **e.to_dict()})
    worst = {name: max(abs(c[name]) for c in commands)
             for name in ("rmse", "frequency_error", "unit_period_spread", "tripod_phase_error", "amplitude_drift")}
    return {"commands": commands, "worst": worst}


@torch.no_grad()
def judge_stop(step: SteerableStep, grid: CommandGrid) -> dict:
    """From walking at the fastest forward command, stop: how long until the readout is the
    standing pose, and whether the units go on oscillating (their amplitude after it)."""
    forward = torch.tensor([[1.0, 0.0, 0.0]])
    state, _ = step(step.initial_state(), forward, 5 * STEPS_PER_PERIOD)
    stop = torch.zeros(1, 3)
    settled, y = None, None
    n = step.n_units
    trace = []
    for k in range(1, 4 * STEPS_PER_PERIOD + 1):
        state, y = step(state, stop, 1)
        trace.append(float((state[0, :n] - state[0, n:2 * n]).abs().max()))
        if settled is None and torch.equal(y[0], step.stand[0]):
            settled = k
    return {"steps_to_standing": settled, "periods_to_standing": None if settled is None else settled / STEPS_PER_PERIOD,
            "unit_swing_after": float(np.max(trace[-STEPS_PER_PERIOD:]))}


@torch.no_grad()
def judge_transitions(step: SteerableStep, grid: CommandGrid, shift: int) -> dict:
    """The transition walk (ik_grid): the RMSE of the free run along it against the IK gait's, at
    the common shift, over the whole walk and over the part before its stop (after the stop the
    IK gait restarts its cycle where the first legs lift, the CPG goes on with its own)."""
    commands = torch.as_tensor(grid.transition_commands / grid.scale, dtype=torch.float32)
    # The IK walk's sample k is at phase 3k of its cycle; the CPG's output after Euler step n is
    # compared with phase n + shift. So the run leads by 5 periods less the shift, then takes 3
    # steps a sample.
    lead = 5 * STEPS_PER_PERIOD - shift
    state, y = step(step.initial_state(), commands[:1], lead)
    outputs = [y[0]]
    for command in commands[1:]:
        state, y = step(state, command[None], STEPS_PER_SAMPLE)
        outputs.append(y[0])
    outputs = torch.stack(outputs).double()
    target = torch.as_tensor(grid.transition_signals)
    error = (outputs - target).pow(2).mean(dim=1)
    stopped = int(np.flatnonzero(~grid.transition_commands.any(axis=1))[0])
    return {"rmse": float(error.mean().sqrt()), "rmse_before_stop": float(error[:stopped].mean().sqrt()),
            "lead_steps": lead}
