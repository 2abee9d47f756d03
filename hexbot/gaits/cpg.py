"""The learnable central pattern generator (CPG): a network of Matsuoka oscillators in torch.

This is the network of "Learning Central Pattern Generator Network with Back-Propagation
Algorithm" (Szadkowski, Čížek, Faigl). Unit i is an extensor/flexor pair with activations
u_e, u_f and adaptations v_e, v_f; g = ReLU:

    Tr du_e_i = -u_e_i - w_fe g(u_f_i) - beta v_e_i - sum_j w_ij g(u_e_j) + c_e_i
    Tr du_f_i = -u_f_i - w_fe g(u_e_i) - beta v_f_i - sum_j w_ij g(u_f_j) + c_f_i
    Ta dv_e_i = g(u_e_i) - v_e_i
    Ta dv_f_i = g(u_f_i) - v_f_i

W = (w_ij) is symmetric, non-negative, zero on the diagonal; the tonic inputs c lie in
[c_min, c_max]; the output is y = W_out (u_e, u_f) + b_out (v stays hidden). Ta, Tr, w_fe and
beta are one value per network ("shared parameters"), as in the paper: the guarantee below needs it.

The normalization layer
-----------------------
Training works on unconstrained "hats"; the layer maps them to parameters that cannot have a
stable fixed point:

    Ta = exp(Ta_hat), Tr = exp(Tr_hat), w_ij = exp(w_ij_hat)
    w_fe = 1 + Tr/Ta + exp(w_fe_hat)
    beta = (w_fe + w*) c_max/c_min + exp(beta_hat) - 1,   w* = smooth max_i sum_j w_ij

Why this works (a sketch a student can check): at a fixed point v = g(u), so an active channel
has u <= c_max/(1 + beta). If some channel of unit i were inactive (u <= 0) its input would be
at least c_min - (w_fe + sum_j w_ij) c_max/(1 + beta) > 0 once 1 + beta > (w_fe + w*) c_max/c_min,
a contradiction: every fixed point has all 2N channels active, where the system is linear and
symmetric in e <-> f. On the difference modes u_e - u_f its Jacobian has trace
N ((w_fe - 1)/Tr - 1/Ta) > 0 once w_fe > 1 + Tr/Ta, so some eigenvalue has a positive real part:
no fixed point is stable. The argument needs w* >= the true max row sum. The paper's smoothmax,
softmax(x) . x, is an average and falls below the max whenever the row sums differ, so it can
break the guarantee; log-sum-exp is always >= the max and is the default (see `smooth_max`).
`fixed_point_margins` measures both conditions; `fixed_points` finds fixed points outright.

Time, and the integration step
------------------------------
The target of phase (a) is sin(t/2), which fixes the model's time unit: one gait period is 4 pi
units (omega = 0.5 rad/unit). The training set is 2350 points over 5 periods (470 per period),
downsampled by 3. The integration step is one of those 470 points, DT = 4 pi / 470 ~ 0.0267
units, so one training sample is exactly STEPS_PER_SAMPLE = 3 Euler steps, and a 50 Hz tick of
the default 0.94 s gait (47 ticks per period) is exactly 10 steps. DT is also small next to the
time constants a 0.5 rad/unit oscillator needs (Tr ~ 1-3, Ta ~ 3-5 units): over 200 random units
of `random_init` the period at DT differs from the period at DT/8 by -0.1 % on average and by at
most 1.3 % (the most sharply relaxing units), see tests/test_cpg.py. Training and the exported
step use the same DT, so that small bias is learned away rather than an error on the robot; a
finer step would cost training time in direct proportion.

State layout
------------
A state is a tensor (B, 4N): [u_e (N), u_f (N), v_e (N), v_f (N)]. Every parameter carries a
leading batch dimension B: B independent networks (e.g. random initializations trained at
once) share one forward pass; `select` keeps the best.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

PERIOD = 4 * math.pi
"""One gait period in model time units: the period of sin(t/2)."""

TARGET_OMEGA = 2 * math.pi / PERIOD
"""The gait's angular frequency in model units (0.5 rad/unit)."""

STEPS_PER_PERIOD = 470
"""Euler steps per gait period: one step per point of the 2350-point, 5-period recording."""

DT = PERIOD / STEPS_PER_PERIOD
"""The integration step, model time units (~0.0267)."""

STEPS_PER_SAMPLE = 3
"""Euler steps per training sample (the recording is downsampled by 3)."""

INITIAL_U = 0.1
"""The initial state: u_e = INITIAL_U, u_f = -INITIAL_U, v = 0 (the paper's restart state)."""

PARAMETRIZATIONS = ("normalized", "raw")
SMOOTH_MAXIMA = ("logsumexp", "softmax")


@dataclass(frozen=True)
class CPGConfig:
    """Settings of a CPG network that are not learned.

    parametrization: "normalized" (the normalization layer, no stable fixed point by
        construction) or "raw" (Ta, Tr, w_fe, beta, w_ij = exp(hat): positive, otherwise free, a
        network without the layer, for the comparison experiment; c is read the same way in both).
    smoothmax: how w* = max_i sum_j w_ij is smoothed: "logsumexp" (an upper bound, keeps the
        guarantee; the default) or "softmax" (the paper's softmax(x) . x, can fall below the max).
    sharpness: k in logsumexp(k x)/k and softmax(k x) . x. Larger is closer to the true max;
        logsumexp overshoots it by at most log(N)/k, which only makes beta a little larger.
    c_min, c_max: range of the tonic inputs c = c_min + (c_max - c_min) sigmoid(c_hat). Their
        ratio enters beta; equal values fix c.
    dt: Euler step in model time units; steps_per_sample: steps per training sample.
    """

    parametrization: str = "normalized"
    smoothmax: str = "logsumexp"
    sharpness: float = 10.0
    c_min: float = 1.0
    c_max: float = 1.5
    dt: float = DT
    steps_per_sample: int = STEPS_PER_SAMPLE

    def __post_init__(self):
        if self.parametrization not in PARAMETRIZATIONS:
            raise ValueError(f"CPGConfig.parametrization must be one of {PARAMETRIZATIONS}, "
                             f"got {self.parametrization!r}")
        if self.smoothmax not in SMOOTH_MAXIMA:
            raise ValueError(f"CPGConfig.smoothmax must be one of {SMOOTH_MAXIMA}, got {self.smoothmax!r}")
        if not (self.sharpness > 0 and self.dt > 0 and self.steps_per_sample >= 1):
            raise ValueError("CPGConfig: sharpness and dt must be positive and steps_per_sample >= 1")
        if not 0 < self.c_min <= self.c_max:
            raise ValueError(f"CPGConfig: need 0 < c_min <= c_max, got c_min={self.c_min}, c_max={self.c_max}")

    @property
    def c_ratio(self) -> float:
        """c_max / c_min, the factor the tonic-input range puts on beta's lower bound."""
        return self.c_max / self.c_min


class UnitParams(NamedTuple):
    """The shared parameters of a network's units, effective values, each (B,)."""

    ta: Tensor
    tr: Tensor
    w_fe: Tensor
    beta: Tensor


class CPGParams(NamedTuple):
    """Every effective parameter of a batch of networks (after the normalization layer).

    ta, tr, w_fe, beta: (B,); w: (B, N, N) coupling; c: (B, 2, N) tonic inputs, row 0 for the
    extensors, row 1 for the flexors; w_out: (B, n_out, 2N) over (u_e, u_f); b_out: (B, n_out).
    """

    ta: Tensor
    tr: Tensor
    w_fe: Tensor
    beta: Tensor
    w: Tensor
    c: Tensor
    w_out: Tensor
    b_out: Tensor

    @property
    def unit(self) -> UnitParams:
        return UnitParams(self.ta, self.tr, self.w_fe, self.beta)


class FixedPointMargins(NamedTuple):
    """How far a batch of networks is inside the no-stable-fixed-point conditions, each (B,).

    oscillation = w_fe - 1 - Tr/Ta; stationary = (1 + beta) c_min/c_max - w_fe - max_i sum_j w_ij
    with the true max. Both > 0 means no fixed point is stable (see the module docstring).
    """

    oscillation: Tensor
    stationary: Tensor


@dataclass(frozen=True)
class InitDistribution:
    """The normal distributions, each (mean, std), that `random_init` draws the hats from.

    The hats are what the normalization layer (or the raw parametrization) reads, so one draw can
    be read both ways. w_out is drawn directly (no exp); b_out is a constant. The defaults give
    units near the gait's frequency with weak coupling; `standard()` draws every hat from
    N(0, 1), the distribution of tools/cpg_claims.py.
    """

    ta: tuple[float, float] = (0.0, 0.3)
    tr: tuple[float, float] = (math.log(0.5), 0.3)
    w_fe: tuple[float, float] = (0.0, 0.5)
    beta: tuple[float, float] = (0.0, 0.5)
    w: tuple[float, float] = (math.log(0.2), 0.5)
    c: tuple[float, float] = (0.0, 1.0)
    w_out: tuple[float, float] = (0.0, 0.5)
    b_out: float = 0.5

    @classmethod
    def standard(cls) -> "InitDistribution":
        """Every hat (and w_out) from N(0, 1), b_out = 0."""
        unit = (0.0, 1.0)
        return cls(ta=unit, tr=unit, w_fe=unit, beta=unit, w=unit, c=unit, w_out=unit, b_out=0.0)


# --- pieces a TorchScript export can call --------------------------------------------------------


def euler_step(state: Tensor, ta: Tensor, tr: Tensor, w_fe: Tensor, beta: Tensor, w: Tensor, c: Tensor,
               dt: float) -> Tensor:
    """One explicit Euler step of the Matsuoka equations for a batch; returns the new state (B, 4N).

    ta, tr, w_fe, beta are (B, 1, 1); w is (B, N, N); c is (B, 2, N). Plain tensors only, so that
    torch.jit.script compiles it.
    """
    batch = state.shape[0]
    n = w.shape[-1]
    x = state.reshape(batch, 4, n)
    u = x[:, :2]  # (B, 2, N): row 0 extensors, row 1 flexors
    v = x[:, 2:]
    g = torch.relu(u)
    # Each channel is inhibited by the other channel of its own unit (w_fe), by its adaptation
    # (beta) and by the same channel of the coupled units (W; g @ W works because W is symmetric).
    inhibition = w_fe * torch.flip(g, [1]) + beta * v + torch.matmul(g, w)
    du = (c - u - inhibition) / tr
    dv = (g - v) / ta
    return torch.cat([u + dt * du, v + dt * dv], dim=1).reshape(batch, 4 * n)


def readout(states: Tensor, w_out: Tensor, b_out: Tensor) -> Tensor:
    """y = W_out (u_e, u_f) + b_out for states (B, 4N) -> (B, n_out) or (B, T, 4N) -> (B, T, n_out)."""
    n2 = w_out.shape[-1]
    u = states[..., :n2]
    if states.dim() == 2:
        return torch.matmul(w_out, u.unsqueeze(-1)).squeeze(-1) + b_out
    return torch.matmul(u, w_out.transpose(1, 2)) + b_out.unsqueeze(1)


class CPGStep(nn.Module):
    """A frozen batch of CPG networks as fused Euler steps: forward(state, steps) -> (state, y).

    forward runs `steps` Euler steps of dt from state (B, 4N) and returns the state after the last
    one and its output y (B, n_out); the readout is computed once, at the end. The effective
    parameters are buffers (no normalization layer left to evaluate), precomputed into the form
    the loop needs, so it compiles with torch.jit.script and one call runs a whole 50 Hz tick.

    The loop evaluates the same equations as `euler_step` in fewer operations: with u = (u_e, u_f)
    and v = (v_e, v_f) as rows of 2N, a = dt/Tr, b = dt/Ta and K = [[W, w_fe I], [w_fe I, W]]
    (every inhibition of a channel by the activity of another),

        u <- lerp(u, c - beta v - g(u) K, a),   v <- lerp(v, g(u), b)

    which differs from euler_step in the last bits only. What the trainer judges (`freeze`, then
    a free run) is this exported form.
    """

    def __init__(self, params: CPGParams, dt: float):
        super().__init__()
        self.dt = float(dt)
        self.n_units = int(params.w.shape[-1])
        self.n_out = int(params.w_out.shape[1])
        p = CPGParams(*(x.detach() for x in params))
        batch, n = p.w.shape[0], self.n_units
        eye = torch.eye(n, dtype=p.w.dtype).expand(batch, n, n) * p.w_fe.reshape(-1, 1, 1)
        inhibition = torch.cat([torch.cat([p.w, eye], dim=2), torch.cat([eye, p.w], dim=2)], dim=1)
        column = (lambda x: x.reshape(-1, 1, 1).clone())
        self.register_buffer("a", column(self.dt / p.tr))
        self.register_buffer("b", column(self.dt / p.ta))
        self.register_buffer("beta", column(p.beta))
        self.register_buffer("inhibition", inhibition.clone())  # K, (B, 2N, 2N)
        self.register_buffer("c", p.c.reshape(batch, 1, 2 * n).clone())
        self.register_buffer("w_out_t", p.w_out.transpose(1, 2).clone())  # (B, 2N, n_out)
        self.register_buffer("b_out", p.b_out.reshape(batch, 1, -1).clone())

    def forward(self, state: Tensor, steps: int = 1) -> tuple[Tensor, Tensor]:
        batch, n2 = state.shape[0], 2 * self.n_units
        x = state.reshape(batch, 1, 2 * n2)
        u, v = x[:, :, :n2], x[:, :, n2:]
        for _ in range(steps):
            g = torch.relu(u)
            drive = torch.baddbmm(self.c - self.beta * v, g, self.inhibition, alpha=-1.0)
            u, v = torch.lerp(u, drive, self.a), torch.lerp(v, g, self.b)
        y = torch.baddbmm(self.b_out, u, self.w_out_t)
        return torch.cat([u, v], dim=2).reshape(batch, 2 * n2), y.reshape(batch, self.n_out)


# --- the normalization layer ----------------------------------------------------------------------


def smooth_max(x: Tensor, kind: str = "logsumexp", sharpness: float = 10.0) -> Tensor:
    """A differentiable max over the last dimension.

    "logsumexp": logsumexp(k x)/k, always >= max(x) (by at most log(n)/k, and up to one rounding
    where one entry dominates): keeps the guarantee.
    "softmax": the paper's softmax(k x) . x, a weighted average, so <= max(x) and strictly below
    it when the entries differ: as w* it can let a stable fixed point in.
    """
    if kind == "logsumexp":
        return torch.logsumexp(sharpness * x, dim=-1) / sharpness
    if kind == "softmax":
        return (torch.softmax(sharpness * x, dim=-1) * x).sum(dim=-1)
    raise ValueError(f"smooth_max kind must be one of {SMOOTH_MAXIMA}, got {kind!r}")


def frequency_estimate(ta: Tensor, tr: Tensor, w_fe: Tensor, beta: Tensor) -> Tensor:
    """Matsuoka's estimate of a unit's angular frequency, rad per model time unit:

        omega = (1/Ta) sqrt(((Tr + Ta) beta - Tr w_fe) / (Tr w_fe))

    An approximation from linearizing the unit: within a few % of the measured frequency of a
    unit just above the oscillation threshold, up to ~30 % off for sharply relaxing ones (large
    w_fe - 1 - Tr/Ta; tests/test_cpg.py measures it), and biased further by coupling. Where the
    root's argument is negative (possible only without the normalization layer) it returns ~0.
    """
    radicand = ((tr + ta) * beta - tr * w_fe) / (tr * w_fe)
    # clamp before sqrt: a zero would give an infinite gradient
    return torch.sqrt(radicand.clamp_min(1e-12)) / ta


def frequency_penalty(omega: Tensor, target: float, threshold: float) -> Tensor:
    """The frequency regularizer |target - omega|, switched off (0) where it is below threshold.

    Per network (same shape as omega). A trainer adds it to the loss while the estimate is far
    from the target and stops paying for it once close; with coupling (phase (c)) the estimate is
    biased, so do not call it there.
    """
    error = (omega - target).abs()
    return torch.where(error > threshold, error, torch.zeros_like(error))


def fixed_point_margins(params: CPGParams, config: CPGConfig) -> FixedPointMargins:
    """How far each network is inside the two conditions that rule out a stable fixed point."""
    row_max = params.w.sum(dim=-1).amax(dim=-1)
    return FixedPointMargins(
        oscillation=params.w_fe - 1 - params.tr / params.ta,
        stationary=(1 + params.beta) / config.c_ratio - params.w_fe - row_max,
    )


def max_coupling(unit: UnitParams, config: CPGConfig, n_units: int | None = None) -> Tensor:
    """The largest row sum max_i sum_j w_ij these unit parameters allow without a stable fixed point.

    (1 + beta) c_min/c_max - w_fe, (B,): how a trainer chooses an initial coupling that keeps beta.
    Given n_units, it also leaves room for the log-sum-exp w* of the normalization layer, which
    exceeds the true max by up to log(n_units)/sharpness, so a coupling below it is always
    accepted by `load_unit_params` and `merge_legs`.
    """
    limit = (1 + unit.beta) / config.c_ratio - unit.w_fe
    if n_units is not None and config.smoothmax == "logsumexp":
        limit = limit - math.log(n_units) / config.sharpness
    return limit


# --- the network ----------------------------------------------------------------------------------


def initial_state(batch: int, n_units: int, dtype: torch.dtype = torch.float32) -> Tensor:
    """The restart state (B, 4N): u_e = 0.1, u_f = -0.1, v_e = v_f = 0."""
    state = torch.zeros(batch, 4 * n_units, dtype=dtype)
    state[:, :n_units] = INITIAL_U
    state[:, n_units:2 * n_units] = -INITIAL_U
    return state


def full_coupling_mask(n_units: int) -> Tensor:
    """Every pair of distinct units may be coupled."""
    return torch.ones(n_units, n_units) - torch.eye(n_units)


class CPGNetwork(nn.Module):
    """A batch of B Matsuoka CPG networks of N units with n_out outputs, learnable by backprop.

    coupling_mask (N, N): 1 where w_ij may be non-zero (symmetric, zero diagonal; default: all
    pairs). output_mask (n_out, 2N): 1 where W_out may be non-zero (default: all). Masked entries
    are structural zeros: the masks are applied in the forward pass, so those entries are exactly
    zero and their hats get exactly zero gradient, whatever the optimizer.

    Learned parameters (each with leading batch dimension B): ta_hat, tr_hat, w_fe_hat, beta_hat
    (B,) — the shared unit parameters, see `unit_parameters`; w_hat (B, N, N), only its upper
    triangle is read; c_hat (B, 2, N); w_out (B, n_out, 2N); b_out (B, n_out). A new network has
    all hats 0; use `random_init` for a random one.
    """

    def __init__(self, n_units: int, n_out: int | None = None, batch: int = 1, config: CPGConfig = CPGConfig(),
                 coupling_mask: Tensor | None = None, output_mask: Tensor | None = None):
        super().__init__()
        n_out = n_units if n_out is None else n_out
        if n_units < 1 or n_out < 1 or batch < 1:
            raise ValueError(f"a CPG network needs n_units, n_out, batch >= 1, got {n_units}, {n_out}, {batch}")
        self.config = config
        self.n_units = n_units
        self.n_out = n_out
        self.batch = batch
        coupling_mask = full_coupling_mask(n_units) if coupling_mask is None else torch.as_tensor(coupling_mask)
        output_mask = torch.ones(n_out, 2 * n_units) if output_mask is None else torch.as_tensor(output_mask)
        _check_coupling_mask(coupling_mask, n_units)
        if output_mask.shape != (n_out, 2 * n_units):
            raise ValueError(f"output_mask must be (n_out, 2N) = ({n_out}, {2 * n_units}), "
                             f"got {tuple(output_mask.shape)}")
        # Only the upper triangle of w_hat is read (w_ij = w_ji): the buffer holds that triangle.
        self.register_buffer("coupling_upper", torch.triu(coupling_mask.to(torch.bool), diagonal=1))
        self.register_buffer("output_mask", output_mask.to(torch.bool))
        zeros = torch.zeros
        self.ta_hat = nn.Parameter(zeros(batch))
        self.tr_hat = nn.Parameter(zeros(batch))
        self.w_fe_hat = nn.Parameter(zeros(batch))
        self.beta_hat = nn.Parameter(zeros(batch))
        self.w_hat = nn.Parameter(zeros(batch, n_units, n_units))
        self.c_hat = nn.Parameter(zeros(batch, 2, n_units))
        self.w_out = nn.Parameter(zeros(batch, n_out, 2 * n_units))
        self.b_out = nn.Parameter(zeros(batch, n_out))

    # -- parameters

    def unit_parameters(self) -> list[nn.Parameter]:
        """The hats of the shared unit parameters (Ta, Tr, w_fe, beta): freeze these to reuse phase (a)'s."""
        return [self.ta_hat, self.tr_hat, self.w_fe_hat, self.beta_hat]

    def coupling(self) -> Tensor:
        """The effective coupling W (B, N, N): exp(w_hat) where the mask allows, symmetric, zero diagonal."""
        # exp of -inf rather than exp(hat) * 0: a large masked hat cannot turn into inf * 0 = nan.
        masked = torch.where(self.coupling_upper, self.w_hat, torch.full_like(self.w_hat, -math.inf))
        upper = torch.exp(masked)
        return upper + upper.transpose(1, 2)

    def w_star(self, w: Tensor) -> Tensor:
        """The smoothed largest row sum of W (B,), as the normalization layer uses it."""
        return smooth_max(w.sum(dim=-1), self.config.smoothmax, self.config.sharpness)

    def tonic_input(self) -> Tensor:
        """The tonic inputs c (B, 2, N), in [c_min, c_max]."""
        cfg = self.config
        return cfg.c_min + (cfg.c_max - cfg.c_min) * torch.sigmoid(self.c_hat)

    def params(self) -> CPGParams:
        """The effective parameters, through the normalization layer (or the raw parametrization)."""
        w = self.coupling()
        ta, tr = torch.exp(self.ta_hat), torch.exp(self.tr_hat)
        if self.config.parametrization == "normalized":
            w_fe = 1 + tr / ta + torch.exp(self.w_fe_hat)
            beta = (w_fe + self.w_star(w)) * self.config.c_ratio + torch.exp(self.beta_hat) - 1
        else:
            w_fe, beta = torch.exp(self.w_fe_hat), torch.exp(self.beta_hat)
        w_out = torch.where(self.output_mask, self.w_out, torch.zeros_like(self.w_out))
        return CPGParams(ta, tr, w_fe, beta, w, self.tonic_input(), w_out, self.b_out)

    def unit_params(self) -> UnitParams:
        """The effective shared unit parameters (Ta, Tr, w_fe, beta), each (B,)."""
        return self.params().unit

    def omega(self) -> Tensor:
        """Matsuoka's frequency estimate of each network's units (B,), rad per model time unit."""
        return frequency_estimate(*self.unit_params())

    @torch.no_grad()
    def load_unit_params(self, unit: UnitParams) -> None:
        """Set the hats so that the effective Ta, Tr, w_fe, beta equal `unit` (each (B,) or (1,)).

        With the normalization layer beta depends on the current coupling, so set W first. Raises
        ValueError if a value is outside what the layer can express (the conditions would fail).
        """
        ta, tr, w_fe, beta = (torch.as_tensor(x, dtype=self.ta_hat.dtype).expand(self.batch) for x in unit)
        if self.config.parametrization == "raw":
            w_fe_hat, beta_hat = w_fe.log(), beta.log()
        else:
            w_fe_room = w_fe - 1 - tr / ta
            beta_room = beta + 1 - (w_fe + self.w_star(self.coupling())) * self.config.c_ratio
            if (w_fe_room <= 0).any():
                raise ValueError(f"w_fe must exceed 1 + Tr/Ta; short by {(-w_fe_room).max().item():.3g}")
            if (beta_room <= 0).any():
                raise ValueError(f"beta is too small for this coupling: it must exceed (w_fe + w*) c_max/c_min - 1, "
                                 f"short by {(-beta_room).max().item():.3g}; weaken the coupling or raise beta")
            w_fe_hat, beta_hat = w_fe_room.log(), beta_room.log()
        for hat, value in zip(self.unit_parameters(), (ta.log(), tr.log(), w_fe_hat, beta_hat)):
            hat.copy_(value)

    @torch.no_grad()
    def scale_time(self, factor: Tensor | float) -> None:
        """Slow every network down by `factor` (B,) or scalar: Ta and Tr times factor, rest unchanged.

        The equations are then exactly the same in time t/factor, so every frequency (measured or
        estimated) divides by factor and the cycle's shape is kept; w_fe, beta depend on Tr/Ta only.
        """
        log_factor = torch.as_tensor(factor, dtype=self.ta_hat.dtype).log()
        self.ta_hat.add_(log_factor)
        self.tr_hat.add_(log_factor)

    # -- dynamics

    def initial_state(self, batch: int | None = None) -> Tensor:
        """The restart state (B, 4N) (u_e = 0.1, u_f = -0.1, v = 0), for batch (default: self.batch)."""
        return initial_state(self.batch if batch is None else batch, self.n_units, self.w_hat.dtype)

    def step(self, state: Tensor) -> tuple[Tensor, Tensor]:
        """One Euler step of dt: (state (B, 4N)) -> (new state, its output y (B, n_out))."""
        p = self.params()
        state = euler_step(state, *_unit_columns(p), p.w, p.c, self.config.dt)
        return state, readout(state, p.w_out, p.b_out)

    def trajectory(self, state: Tensor, steps: int, stride: int = 1) -> Tensor:
        """The states (B, steps, 4N) after every stride-th of steps * stride Euler steps from state.

        With stride = config.steps_per_sample there is one state per training sample. The start
        state itself is not included; the last row is the final state.
        """
        if steps < 1 or stride < 1:
            raise ValueError(f"trajectory needs steps >= 1 and stride >= 1, got {steps}, {stride}")
        p = self.params()
        unit = _unit_columns(p)
        dt = self.config.dt
        states = []
        for _ in range(steps):
            for _ in range(stride):
                state = euler_step(state, *unit, p.w, p.c, dt)
            states.append(state)
        return torch.stack(states, dim=1)

    def rollout(self, state: Tensor, steps: int, stride: int = 1) -> tuple[Tensor, Tensor]:
        """Run from state: (outputs (B, steps, n_out) after every stride-th Euler step, final state (B, 4N))."""
        states = self.trajectory(state, steps, stride)
        return self.output(states), states[:, -1]

    forward = rollout

    def output(self, states: Tensor) -> Tensor:
        """The outputs y of states (B, 4N) or (B, T, 4N)."""
        p = self.params()
        return readout(states, p.w_out, p.b_out)

    # -- batches and export

    def select(self, index: int | Sequence[int] | Tensor) -> "CPGNetwork":
        """A new network of the chosen batch members (an int keeps one, as batch 1), copied."""
        index = torch.as_tensor([index] if isinstance(index, int) else index, dtype=torch.long)
        chosen = CPGNetwork(self.n_units, self.n_out, len(index), self.config, self.coupling_mask,
                            self.output_mask).to(self.w_hat.dtype)
        with torch.no_grad():
            for name, param in self.named_parameters():
                target = getattr(chosen, name)
                target.copy_(param[index])
                target.requires_grad_(param.requires_grad)
        return chosen

    def freeze(self, index: int | None = None) -> CPGStep:
        """The step of these networks (or of member index only) as a TorchScript-ready CPGStep."""
        network = self if index is None else self.select(index)
        return CPGStep(network.params(), network.config.dt)

    @property
    def coupling_mask(self) -> Tensor:
        """The coupling structure (N, N), 1.0 where w_ij may be non-zero (symmetric)."""
        upper = self.coupling_upper.float()
        return upper + upper.T


def _unit_columns(p: CPGParams) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """ta, tr, w_fe, beta shaped (B, 1, 1) to broadcast over (B, 2, N)."""
    return tuple(x.reshape(-1, 1, 1) for x in p.unit)  # type: ignore[return-value]


def _check_coupling_mask(mask: Tensor, n_units: int) -> None:
    if mask.shape != (n_units, n_units):
        raise ValueError(f"coupling_mask must be (N, N) = ({n_units}, {n_units}), got {tuple(mask.shape)}")
    if not torch.equal(mask.bool(), mask.bool().T) or mask.diagonal().bool().any():
        raise ValueError("coupling_mask must be symmetric with a zero diagonal (W is symmetric, no self-coupling)")


def random_init(batch: int, n_units: int, generator: torch.Generator | None = None, *, n_out: int | None = None,
                config: CPGConfig = CPGConfig(), coupling_mask: Tensor | None = None,
                output_mask: Tensor | None = None, init: InitDistribution = InitDistribution(),
                target_omega: float | None = None) -> CPGNetwork:
    """A batch of independent random networks, hats drawn from `init`.

    target_omega (rad/unit), if given, rescales each network's time (`scale_time`) so that its
    frequency estimate equals it: e.g. TARGET_OMEGA for the gait.
    """
    net = CPGNetwork(n_units, n_out, batch, config, coupling_mask, output_mask)

    def normal(shape, mean_std):
        mean, std = mean_std
        return mean + std * torch.randn(shape, generator=generator)

    with torch.no_grad():
        net.ta_hat.copy_(normal((batch,), init.ta))
        net.tr_hat.copy_(normal((batch,), init.tr))
        net.w_fe_hat.copy_(normal((batch,), init.w_fe))
        net.beta_hat.copy_(normal((batch,), init.beta))
        # Masked hats stay 0: they are never read, and a 0 there reads clearly in a saved model.
        net.w_hat.copy_(normal(net.w_hat.shape, init.w) * net.coupling_upper)
        net.c_hat.copy_(normal(net.c_hat.shape, init.c))
        net.w_out.copy_(normal(net.w_out.shape, init.w_out) * net.output_mask)
        net.b_out.fill_(init.b_out)
        if target_omega is not None:
            net.scale_time(net.omega() / target_omega)
    return net


# --- building the body from legs, refitting the readout -------------------------------------------


def merge_legs(legs: Sequence[CPGNetwork], coupling: Tensor, *, coupled_unit: int = 0,
               keep_beta: bool = True) -> CPGNetwork:
    """One network of all legs: leg l's units and outputs become block l, in order.

    legs: networks of equal size (e.g. six 3-unit legs, units and outputs coxa, femur, tibia),
        equal batch B, equal config and shared Ta, Tr, w_fe (phases (b), (c) reuse phase (a)'s).
    coupling: (L, L) or (B, L, L), symmetric, >= 0, zero diagonal: the initial weight between
        unit `coupled_unit` (the coxa) of leg a and of leg b; its non-zero pattern becomes the
        only coupling allowed between legs (the same pattern for every batch member).
    keep_beta: keep beta at the legs' value (the largest if they differ) so the legs' own
        oscillation is unchanged at the merge; raises ValueError if that beta is too small for
        the added coupling (choose it with `max_coupling`). False copies legs[0]'s beta_hat
        instead, so the normalized beta rises with the coupling.

    W_out is block-diagonal per leg (each leg's outputs read only its own units), and the
    within-leg coupling and readout masks of the legs carry over, so structural zeros stay zeros.
    """
    first = legs[0]
    k, m, batch = first.n_units, first.n_out, first.batch
    for leg in legs:
        if (leg.n_units, leg.n_out, leg.batch, leg.config) != (k, m, batch, first.config):
            raise ValueError("merge_legs: all legs need the same n_units, n_out, batch and config")
    _check_shared_units(legs, check_beta=not keep_beta)
    n_legs, n = len(legs), len(legs) * k
    coupling = torch.as_tensor(coupling, dtype=first.w_hat.dtype)
    coupling = coupling.expand(batch, n_legs, n_legs) if coupling.dim() == 2 else coupling
    pattern = _check_leg_coupling(coupling, n_legs, batch)

    coupling_mask = torch.zeros(n, n)
    output_mask = torch.zeros(n_legs * m, 2 * n, dtype=torch.bool)
    for l, leg in enumerate(legs):
        units, outs = slice(l * k, (l + 1) * k), slice(l * m, (l + 1) * m)
        coupling_mask[units, units] = leg.coupling_mask
        output_mask[outs, units] = leg.output_mask[:, :k]
        output_mask[outs, n + l * k:n + (l + 1) * k] = leg.output_mask[:, k:]
    coxa = [l * k + coupled_unit for l in range(n_legs)]
    coxa_index = torch.tensor(coxa)
    coupling_mask[coxa_index[:, None], coxa_index] = pattern.float()

    merged = CPGNetwork(n, n_legs * m, batch, first.config, coupling_mask, output_mask).to(first.w_hat.dtype)
    with torch.no_grad():
        for name in ("ta_hat", "tr_hat", "w_fe_hat", "beta_hat"):
            getattr(merged, name).copy_(getattr(first, name))
        for l, leg in enumerate(legs):
            units, outs = slice(l * k, (l + 1) * k), slice(l * m, (l + 1) * m)
            merged.w_hat[:, units, units] = leg.w_hat * leg.coupling_upper
            merged.c_hat[:, :, units] = leg.c_hat
            merged.w_out[:, outs, units] = leg.w_out[:, :, :k]
            merged.w_out[:, outs, n + l * k:n + (l + 1) * k] = leg.w_out[:, :, k:]
            merged.b_out[:, outs] = leg.b_out
        for a, b in zip(*np.nonzero(np.triu(pattern.numpy(), 1))):
            merged.w_hat[:, coxa[a], coxa[b]] = coupling[:, a, b].log()
        if keep_beta:
            unit = first.unit_params()
            beta = torch.stack([leg.unit_params().beta for leg in legs]).amax(dim=0)
            merged.load_unit_params(UnitParams(unit.ta, unit.tr, unit.w_fe, beta))
    return merged


def _check_shared_units(legs: Sequence[CPGNetwork], check_beta: bool) -> None:
    names = ["ta_hat", "tr_hat", "w_fe_hat"] + (["beta_hat"] if check_beta else [])
    for leg in legs[1:]:
        for name in names:
            if not torch.allclose(getattr(leg, name), getattr(legs[0], name), rtol=1e-5, atol=1e-6):
                raise ValueError(f"merge_legs: the legs must share their unit parameters ({name} differs); "
                                 f"train them from one phase (a) unit")


def _check_leg_coupling(coupling: Tensor, n_legs: int, batch: int) -> Tensor:
    """The non-zero pattern (L, L) of a valid leg coupling, the same for every batch member."""
    if coupling.shape != (batch, n_legs, n_legs):
        raise ValueError(f"merge_legs: coupling must be ({n_legs}, {n_legs}) or ({batch}, {n_legs}, {n_legs}), "
                         f"got {tuple(coupling.shape)}")
    if (coupling < 0).any() or not torch.allclose(coupling, coupling.transpose(1, 2)) \
            or coupling.diagonal(dim1=1, dim2=2).ne(0).any():
        raise ValueError("merge_legs: coupling must be symmetric, non-negative, with a zero diagonal")
    pattern = coupling > 0
    if not (pattern == pattern[0]).all():
        raise ValueError("merge_legs: every batch member needs the same pattern of coupled legs")
    return pattern[0]


@torch.no_grad()
def refit_readout(net: CPGNetwork, states: Tensor, targets: Tensor, rcond: float = 1e-9) -> Tensor:
    """Refit W_out and b_out by least squares to map recorded states to targets; returns RMSE (B,).

    states: (B, T, 4N) from `trajectory` (only u_e, u_f are read); targets: (T, n_out) or
    (B, T, n_out). Each output is fitted on the (u_e, u_f) columns its mask allows plus a bias,
    every batch member on its own, so structural zeros stay zero (outputs that share a mask
    pattern, e.g. the three joints of a leg, are solved together). The dynamics are untouched.
    """
    batch, n = net.batch, net.n_units
    u = states[..., :2 * n].double()
    targets = torch.as_tensor(targets, dtype=torch.float64).expand(batch, *targets.shape[-2:])
    ones = torch.ones(*u.shape[:2], 1, dtype=torch.float64)
    patterns, group = torch.unique(net.output_mask, dim=0, return_inverse=True)
    for g, pattern in enumerate(patterns):
        rows = torch.nonzero(group == g).squeeze(1)
        cols = torch.nonzero(pattern).squeeze(1)
        features = torch.cat([u[..., cols], ones], dim=-1)  # (B, T, k + 1)
        # gelsd: a unit that does not oscillate gives collinear columns; take the min-norm solution.
        solution = torch.linalg.lstsq(features, targets[..., rows], rcond=rcond, driver="gelsd").solution
        for j, row in enumerate(rows.tolist()):
            net.w_out[:, row, cols] = solution[:, :-1, j].to(net.w_out.dtype)
            net.b_out[:, row] = solution[:, -1, j].to(net.b_out.dtype)
    error = net.output(states) - targets.to(net.w_out.dtype)
    return error.pow(2).mean(dim=(1, 2)).sqrt()


# --- analysis -------------------------------------------------------------------------------------


class FixedPoint(NamedTuple):
    """A fixed point of one network: state (4N,), whether it is stable, its largest Re(eigenvalue)."""

    state: np.ndarray
    stable: bool
    max_real: float


def fixed_points(params: CPGParams, member: int = 0, tol: float = 1e-9) -> list[FixedPoint]:
    """Every fixed point of batch member `member`, with its linear stability (small N only).

    The equations are linear in each region of active channels (u > 0), so this solves the 2^(2N)
    linear systems and keeps the solutions that lie in their own region. At a fixed point v = g(u).
    """
    p = [x[member].detach().double().numpy() for x in params]
    ta, tr, w_fe, beta, w, c = (float(p[0]), float(p[1]), float(p[2]), float(p[3]), p[4], p[5].reshape(-1))
    n = w.shape[0]
    if n > 6:
        raise ValueError(f"fixed_points enumerates 4^N regions; N = {n} is too many")
    eye = np.eye(2 * n)
    # inhibition of channel a by the activity g of channel b: same channel of other units (W),
    # other channel of the same unit (w_fe)
    k = np.block([[w, w_fe * np.eye(n)], [w_fe * np.eye(n), w]])
    found = []
    for active in itertools.product((0.0, 1.0), repeat=2 * n):
        d = np.diag(active)
        try:
            u = np.linalg.solve(eye + (k + beta * eye) @ d, c)
        except np.linalg.LinAlgError:
            continue
        on = np.array(active, dtype=bool)
        if not ((u[on] > tol).all() and (u[~on] <= tol).all()):
            continue
        jacobian = np.block([[(-eye - k @ d) / tr, -beta * eye / tr], [d / ta, -eye / ta]])
        max_real = float(np.linalg.eigvals(jacobian).real.max())
        found.append(FixedPoint(np.concatenate([u, np.maximum(u, 0)]), max_real < 0, max_real))
    return found


def oscillation_period(signal: Tensor | np.ndarray, dt: float) -> float:
    """The mean period of a signal (T,) sampled every dt, from its upward crossings of its mean.

    Crossing times are interpolated linearly between samples; nan with fewer than two crossings.
    """
    x = np.asarray(signal, dtype=np.float64)
    x = x - x.mean()
    up = np.nonzero((x[:-1] < 0) & (x[1:] >= 0))[0]
    if len(up) < 2:
        return math.nan
    times = (up + x[up] / (x[up] - x[up + 1])) * dt
    return float((times[-1] - times[0]) / (len(times) - 1))
