"""The training loop: RMSprop on short windows of a run, through a hand-written backward pass.

`fit` trains a batch of networks on a periodic target; `window_states` runs a window's Euler
steps with `_Window`, whose backward pass is the adjoint of those steps written out;
`trajectory` runs them without gradient; `restart` gives the state a run restarts from. The
steps and the backward pass run compiled (TorchScript), bit for bit the network's own arithmetic.

How a training window is made, and why
--------------------------------------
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
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from hexbot.gaits.cpg import STEPS_PER_PERIOD, STEPS_PER_SAMPLE, TARGET_OMEGA, CPGNetwork, euler_step, frequency_penalty
from hexbot.training.evaluation import PeriodicTarget, scripted
from hexbot.training.reports import Progress
from hexbot.training.settings import PhaseConfig


RMSPROP_ALPHA = 0.99
"""RMSprop's smoothing constant (torch's default)."""


def fit(net: CPGNetwork, target: PeriodicTarget, config: PhaseConfig, progress: Progress,
        phase: str, tie: Callable[[CPGNetwork], None] | None = None) -> tuple[float, float]:
    """Train net's trainable parameters on windows from the initial state (module docstring).

    tie: called after each backward pass to make the gradients of parameters that must stay
    equal equal (e.g. phases.tie_leg_copies): equal hats then get equal RMSprop steps and stay equal.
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
    settled = None if config.settled_periods is None else restart(net, config.settled_periods)
    for iteration in range(config.iterations):
        if iteration % config.windows_per_restart == 0:
            state, step = restart(net, config.skip_periods)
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
    adjoint of those steps, written out (`_adjoint`): on networks this small autograd's bookkeeping
    of ~15 tiny operations a step, not the arithmetic, is the cost, and the written-out pass is
    several times faster (checked against autograd in tests/test_cpg_train.py). Both loops run
    compiled (TorchScript, `evaluation.scripted`): the same operations without Python between them.
    """

    @staticmethod
    def forward(ctx, state, ta, tr, w_fe, beta, w, c, dt, steps, stride):
        trace = torch.cat([state.unsqueeze(1), _euler_steps(state, ta, tr, w_fe, beta, w, c, dt, steps * stride, 1)],
                          dim=1)  # (B, 1 + steps * stride, 4N)
        ctx.save_for_backward(trace, ta, tr, w_fe, beta, w, c)
        ctx.dt, ctx.stride = dt, stride
        return trace[:, stride::stride].clone()

    @staticmethod
    def backward(ctx, grad_states):
        trace, ta, tr, w_fe, beta, w, c = ctx.saved_tensors
        return (*_adjoint(trace, grad_states, ta, tr, w_fe, beta, w, c, ctx.dt, ctx.stride), None, None, None)


def _steps(state: Tensor, ta: Tensor, tr: Tensor, w_fe: Tensor, beta: Tensor, w: Tensor, c: Tensor, dt: float,
           steps: int, stride: int) -> Tensor:
    """The states (B, steps, 4N) after every stride-th of steps * stride Euler steps (euler_step)."""
    states: list[Tensor] = []
    for _ in range(steps):
        for _ in range(stride):
            state = euler_step(state, ta, tr, w_fe, beta, w, c, dt)
        states.append(state)
    return torch.stack(states, dim=1)


def _backward(trace: Tensor, grad_states: Tensor, ta: Tensor, tr: Tensor, w_fe: Tensor, beta: Tensor, w: Tensor,
              c: Tensor, dt: float, stride: int) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The adjoint of the Euler steps of trace (B, 1 + K, 4N) under the loss gradients grad_states
    (B, K / stride, 4N) of every stride-th state: the gradients of the start state, ta, tr, w_fe,
    beta, w and c.

    What does not depend on the adjoint (each step's activity, its drive, ...) is computed for all
    steps at once before the loop back through them: the same arithmetic, element by element, in
    a third fewer operations a step."""
    batch, n = w.shape[0], w.shape[-1]
    x = trace.reshape(batch, trace.shape[1], 4, n)
    grad_states = grad_states.reshape(batch, -1, 4, n)
    a, b = dt / tr, dt / ta
    # step k maps the state before it, x[:, k - 1], to x[:, k]: these are (B, K, 2, N), row k - 1
    us, vs = x[:, :-1, :2], x[:, :-1, 2:]
    actives = (us > 0).to(us.dtype)
    gs = us * actives
    flipped = torch.flip(gs, [2])
    coupled = torch.matmul(gs, w.unsqueeze(1))
    drives = c.unsqueeze(1) - us - w_fe.unsqueeze(1) * flipped - beta.unsqueeze(1) * vs - coupled
    relaxing = gs - vs
    gs_t, w_t = gs.transpose(2, 3), w.transpose(1, 2)
    lam_u = torch.zeros(batch, 2, n, dtype=trace.dtype)
    lam_v = torch.zeros_like(lam_u)
    grad_w_fe, grad_beta = torch.zeros_like(w_fe), torch.zeros_like(beta)
    grad_w, grad_c = torch.zeros_like(w), torch.zeros_like(c)
    sum_a = torch.zeros_like(tr)  # d loss / d a, summed over steps
    sum_b = torch.zeros_like(ta)
    for k in range(trace.shape[1] - 1, 0, -1):
        if k % stride == 0:  # the loss reads the state after step k
            lam_u = lam_u + grad_states[:, k // stride - 1, :2]
            lam_v = lam_v + grad_states[:, k // stride - 1, 2:]
        j = k - 1
        sum_a += (lam_u * drives[:, j]).sum(dim=(1, 2), keepdim=True)
        sum_b += (lam_v * relaxing[:, j]).sum(dim=(1, 2), keepdim=True)
        a_lam = a * lam_u
        grad_c += a_lam
        grad_w_fe -= (a_lam * flipped[:, j]).sum(dim=(1, 2), keepdim=True)
        grad_beta -= (a_lam * vs[:, j]).sum(dim=(1, 2), keepdim=True)
        grad_w -= torch.matmul(gs_t[:, j], a_lam)
        # through g = relu(u): the other channel (w_fe), the coupled units (W), v's drive
        through_g = -(w_fe * torch.flip(a_lam, [1]) + torch.matmul(a_lam, w_t)) + b * lam_v
        lam_u, lam_v = lam_u - a_lam + actives[:, j] * through_g, lam_v - b * lam_v - beta * a_lam
    grad_tr = -sum_a * dt / tr.pow(2)
    grad_ta = -sum_b * dt / ta.pow(2)
    grad_state = torch.cat([lam_u, lam_v], dim=1).reshape(batch, 4 * n)
    return grad_state, grad_ta, grad_tr, grad_w_fe, grad_beta, grad_w, grad_c


_euler_steps = scripted(_steps)
_adjoint = scripted(_backward)


def window_states(net: CPGNetwork, state: Tensor, steps: int, stride: int = STEPS_PER_SAMPLE) -> Tensor:
    """net.trajectory(state, steps, stride), differentiable through `_Window`'s backward pass."""
    p = net.params()
    ta, tr, w_fe, beta = (x.reshape(-1, 1, 1) for x in p.unit)
    return _Window.apply(state, ta, tr, w_fe, beta, p.w, p.c, net.config.dt, steps, stride)


@torch.no_grad()
def trajectory(net: CPGNetwork, state: Tensor, steps: int, stride: int = 1) -> Tensor:
    """net.trajectory(state, steps, stride) compiled, without gradient: the same states, bit for bit."""
    p = net.params()
    ta, tr, w_fe, beta = (x.reshape(-1, 1, 1) for x in p.unit)
    return _euler_steps(state, ta, tr, w_fe, beta, p.w, p.c, net.config.dt, steps, stride)


def restart(net: CPGNetwork, skip_periods: float) -> tuple[Tensor, int]:
    """The state skip_periods after the initial state (no gradient), and its step number."""
    steps = round(skip_periods * STEPS_PER_PERIOD)
    state = net.initial_state()
    if steps:
        state = trajectory(net, state, 1, stride=steps)[:, -1]
    return state, steps


def _frequency_loss(net: CPGNetwork, threshold: float | None) -> Tensor | float:
    """The paper's frequency regularizer, relative to the target frequency, or 0 when off."""
    if threshold is None:
        return 0.0
    return frequency_penalty(net.omega() / TARGET_OMEGA, 1.0, threshold).sum()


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
