"""How a command steers the CPG: through its readout and a gate, never its rhythm.

The command is the twist (vx, vy, wz), normalized axis by axis by the range the model was trained
on (`scale`: the IK gait's limit on each axis), so each lies in [-1, 1]. Inside the network it is
not followed at once: a drive d (3 values, part of the state) approaches it by at most one full
range per stance (1 / 235 of the range per Euler step for the tripod), the rate at which the IK
gait's twist approaches its command, and a gate gamma in [0, 1] (part of the state too) goes to 1
while the robot walks (the command or the drive not zero) and to 0 once it stands, at the same
rate.

The units never see the command: their parameters, their coupling and their tonic inputs are
those the body learned, the same under every command, so the rhythm is the same under every
command and the normalization layer's proof (hexbot.gaits.cpg) that the network has no stable
fixed point holds whatever the robot is told. The command enters through what is read from the
units: a polynomial in the drive and the swings' lift deficit lambda,
    y_walk = sum_p phi_p(d, lambda) (W_p u + b_p),
    phi_p(d, lambda) = d_x^i d_y^j d_w^k lambda^m   (i + j + k <= degree, m <= lift_degree)
blended by the gate with the standing pose: y = stand + gamma (y_walk - stand). lambda is one
less the command's fourth value, the lift share (1 when it has three): at k times its cadence
the IK gait lifts its swings 1/k as high (hexbot.gaits.ik), so a gait stepping the network k
times as fast gives it 1/k, lambda = 1 - 1/k, and the terms in lambda (m >= 1) lower its swings
as the IK gait's; at the own cadence lambda is 0 and they are 0 exactly. A stop command
thus settles the readout to the IK gait's standing pose, exactly, while the units keep running on
their cycle: the next walking command finds the rhythm where it left it, with no restart.

The drive and the gate move in whole steps of 1/R (R = `stance_steps`, 235 for the tripod): the
command's target is rounded to that grid (a resolution of 1/235 of each axis's range, 0.7 mm/s
forward for the shipped model), so, counted in those steps, the drive and the gate are integers
and a call of n Euler steps moves them in closed form, exactly as n calls of one would.

`SteerableStep` is the frozen form the exported file runs (TorchScript); training makes one
(hexbot.training.steering's CommandPathway.freeze).
"""

from __future__ import annotations

import itertools

import torch
from torch import Tensor, nn

from hexbot.gaits.cpg import STEPS_PER_PERIOD, CPGConfig, CPGNetwork, CPGParams, initial_state

COMMAND_AXES = ("vx", "vy", "wz")
"""The twist's axes, in the order of a command's first three values; a fourth, if given, is the
swings' lift as a share of the trained one (1, the default: at the own cadence)."""


def exponents(degree: int, lift_degree: int = 0) -> Tensor:
    """The monomials of the readout's polynomial, (P, 4) float, over (d_x, d_y, d_w, lambda): every
    (i, j, k) with i + j + k <= degree, then each of them times lambda, ... lambda ** lift_degree."""
    rows = [e for total in range(degree + 1) for e in _of_total(total)]
    return torch.tensor([row + (power,) for power in range(lift_degree + 1) for row in rows], dtype=torch.float32)


def _of_total(total: int) -> list[tuple[int, int, int]]:
    return sorted((i, j, total - i - j) for i, j in itertools.product(range(total + 1), repeat=2) if i + j <= total)[::-1]


def features(variables: Tensor, powers: Tensor) -> Tensor:
    """phi(d, lambda) (B, P) for drives and lift deficits (B, 4): the product of each to its power
    (0 ** 0 = 1)."""
    return torch.prod(variables.unsqueeze(1) ** powers, dim=2)


def lift_deficit(command: Tensor) -> Tensor:
    """lambda (B, 1) of commands (B, 3): 0, the own lift; or (B, 4): one less the lift share,
    clamped to [0, 1]."""
    if command.shape[1] > 3:
        return 1.0 - command[:, 3:4].clamp(0.0, 1.0)
    return torch.zeros_like(command[:, :1])


def readout_weights(phi: Tensor, w_out: Tensor) -> Tensor:
    """The readout's weights (B, 2N, n_out) at features phi (B, P): sum_p phi_p W_p."""
    return torch.einsum("bp,pio->bio", phi, w_out)


def stance_steps(duty: float) -> int:
    """R, the Euler steps the drive takes across a full range: one stance (duty of a period)."""
    return round(duty * STEPS_PER_PERIOD)


def euler_map(a: Tensor, b: Tensor, beta: Tensor, inhibition: Tensor, c: Tensor) -> Tensor:
    """The Euler step of the units as one matrix E (8N + 1, 4N), x <- [g(x), x, 1] E for the
    units' state x = (u, v) (B, 4N), given a = dt/Tr, b = dt/Ta, beta, the inhibition K (2N, 2N)
    [[W, w_fe I], [w_fe I, W]] and the tonic inputs c (1, 2N):

        u <- u + a (c - beta v - g(u) K - u),   v <- v + b (g(u) - v)

    Built in float64 and rounded once; the rows of g(v) are zero (v is the units' adaptation)."""
    a, b, beta, k, c = (x.double() for x in (a, b, beta, inhibition, c))
    n2 = k.shape[0]
    eye, zero = torch.eye(n2, dtype=torch.float64), torch.zeros(n2, n2, dtype=torch.float64)
    return torch.cat([torch.cat([-a * k, b * eye], 1),  # g(u)
                      torch.cat([zero, zero], 1),  # g(v)
                      torch.cat([(1 - a) * eye, zero], 1),  # u
                      torch.cat([-a * beta * eye, (1 - b) * eye], 1),  # v
                      torch.cat([a * c, torch.zeros(1, n2, dtype=torch.float64)], 1)]).float()  # 1


def gated_readout(w_out: Tensor, b_out: Tensor, stand: Tensor) -> Tensor:
    """The readout and the gate as one matrix G (P + 1, (4N + 1) n_out), term by term, given W_p
    (P, 2N, n_out), b_p (P, n_out) and the standing pose (1, n_out).

    The blend is one more term of the polynomial, in (d, gamma): with phi_0 = 1,

        y = stand + gamma (y_walk - stand)
          = sum_p gamma phi_p(d) (W_p u + b_p - [p = 0] stand) + 1 stand,

    so row p of G is the (4N + 1, n_out) matrix of term p of [x, 1] for the units' state x = (u,
    v): W_p over u, zeros over v, and b_p (the first less the stand) under the 1; the last row
    holds the stand alone. Weighed by the monomials gamma phi_p(d) and 1 and summed, they are the
    readout's matrix at (d, gamma); at gamma = 0 that reads the stand exactly."""
    n2, n_out = w_out.shape[1], w_out.shape[2]
    weights = torch.cat([w_out, torch.zeros(1, n2, n_out)])
    biases = torch.cat([b_out[:1] - stand, b_out[1:], stand]).unsqueeze(1)
    return torch.cat([weights, torch.zeros_like(weights), biases], 1).reshape(len(weights), -1)


class SteerableStep(nn.Module):
    """A frozen steerable CPG: forward(state, command, steps) -> (state, y), batched.

    state (B, 4N + 4): [u_e, u_f, v_e, v_f (N each), drive (3), gate]; command (B, 3) or (B, 4),
    the twist already normalized (each axis in [-1, 1]; clamped there, then rounded to a multiple
    of 1/R), then the lift share (clamped to [0, 1]; 1 if not given); y (B, n_out) in the [0, 1]
    units of training. A call runs `steps` Euler steps of the units
    (one matrix product each, `euler_map`), moves the drive and the gate as far as those steps
    take them (`_follow`), and reads the output once, at the end, through the readout's matrix at
    the drive, the gate and the lift deficit (`_weights`).

    A call costs about a microsecond for each torch operation it runs, whatever their size, so it
    runs few: a ReLU, a concatenation and a product an Euler step, with a 1 appended to the state
    for the constant terms, and one product for the readout. Where the drive and the gate have
    settled on the command (the drive on it, the gate at its end) they stay as they are, and so
    does the readout's matrix: the step keeps the last settled drive and gate, the command they
    settled under and that matrix (`settled_*`), and a call that finds the same ones (two
    comparisons) reads through the kept matrix. That is the matrix the call would compute, so the
    output is the same to the bit whether or not it was kept; a call under a command that changes
    computes it: the drive's and the gate's closed form, the monomials and one product more.
    """

    def __init__(self, params: CPGParams, config: CPGConfig, w_out: Tensor, b_out: Tensor, powers: Tensor,
                 stand: Tensor, stance_steps: int, takes_command: bool = True):
        super().__init__()
        if len(powers) == 0 or bool(powers[0].any()):
            raise ValueError("the readout polynomial's first monomial must be its constant term (exponents)")
        p = CPGParams(*(x.detach()[0] for x in params))  # one network
        n = int(p.w.shape[-1])
        self.n_units = n
        self.n_out = int(w_out.shape[-1])
        self.n_features = int(powers.shape[0])
        self.lift_degree = int(powers[:, 3].max())  # 0: the swings' lift is not a part of it
        self.dt = float(config.dt)
        self.stance_steps = int(stance_steps)
        self.takes_command = bool(takes_command)
        eye = torch.eye(n, dtype=p.w.dtype) * p.w_fe
        column = (lambda x: x.reshape(1).clone())
        # The network and its readout as they are (what tools read) ...
        self.register_buffer("a", column(self.dt / p.tr))
        self.register_buffer("b", column(self.dt / p.ta))
        self.register_buffer("beta", column(p.beta))
        self.register_buffer("inhibition", torch.cat([torch.cat([p.w, eye], 1), torch.cat([eye, p.w], 1)], 0).clone())
        self.register_buffer("c", p.c.reshape(1, 2 * n).clone())
        self.register_buffer("c_min", torch.tensor([float(config.c_min)]))  # the range the guarantee was made for
        self.register_buffer("c_span", torch.tensor([float(config.c_max - config.c_min)]))
        self.register_buffer("w_out", w_out.detach().clone())  # (P, 2N, n_out)
        self.register_buffer("b_out", b_out.detach().clone())  # (P, n_out)
        self.register_buffer("powers", powers.detach().clone())  # (P, 4)
        self.register_buffer("stand", stand.detach().reshape(1, -1).clone())
        # ... and as the loop and the readout multiply by them.
        self.register_buffer("euler", euler_map(self.a, self.b, self.beta, self.inhibition, self.c))
        self.register_buffer("readout", gated_readout(self.w_out, self.b_out, self.stand))
        ones = torch.ones(len(self.powers), 1)
        self.register_buffer("gated_powers", torch.cat([torch.cat([self.powers[:, :3], ones, self.powers[:, 3:]], 1),
                                                        torch.zeros(1, 5)]))  # (P + 1, 5): of (d, gamma, lambda)
        # The last settled drive and gate (B, 4), their command and the readout's matrix there
        # (B, 4N + 1, n_out): none yet (NaN equals nothing).
        self.register_buffer("settled_held", torch.full((1, 4), float("nan")))
        self.register_buffer("settled_command", torch.full((1, 4), float("nan")))
        self.register_buffer("settled_weights", torch.zeros(1, 4 * n + 1, self.n_out))
        self.register_buffer("one", torch.ones(1, 1))
        self.register_buffer("r", torch.tensor([float(self.stance_steps)]))  # R as a tensor: cheaper in a product
        drive_and_gate = torch.tensor([[0.0, 0.0, 0.0, 0.0 if takes_command else 1.0]])
        self.register_buffer("start", torch.cat([initial_state(1, n), drive_and_gate], dim=1))

    @classmethod
    def fixed(cls, network: CPGNetwork, member: int = 0) -> "SteerableStep":
        """A network that takes no command, as a step: its one readout, its drive and gate never
        moved (the gate stays 1: it never stands)."""
        net = network.select(member)
        p = net.params()
        return cls(p, net.config, p.w_out[0].T[None], p.b_out, exponents(0), torch.zeros(net.n_out),
                   stance_steps(0.5), takes_command=False)

    def forward(self, state: Tensor, command: Tensor, steps: int = 1) -> tuple[Tensor, Tensor]:
        x, held = state.split([4 * self.n_units, 4], dim=1)
        one = self.one.expand(x.shape[0], 1)
        for _ in range(steps):
            x = torch.mm(torch.cat([torch.relu(x), x, one], 1), self.euler)
        if torch.equal(held, self.settled_held) and torch.equal(command, self.settled_command):
            weights = self.settled_weights
        else:
            moved = self._follow(held, command[:, :3], steps) if self.takes_command else held
            weights = self._weights(torch.cat([moved, lift_deficit(command)], 1))
            if torch.equal(moved, held):  # settled: kept (copies: a caller may change its tensors in place)
                self.settled_held, self.settled_command, self.settled_weights = held.clone(), command.clone(), weights
            held = moved
        return torch.cat([x, held], 1), torch.bmm(torch.cat([x, one], 1).unsqueeze(1), weights).squeeze(1)

    def _follow(self, held: Tensor, command: Tensor, steps: int) -> Tensor:
        """The drive and the gate (B, 4) after `steps` Euler steps under the command, in one go.

        Counted in steps of 1/R they are integers, which float32 adds exactly: each axis of the
        drive moves a count a step toward the command's count, and the gate a count a step toward
        R while the robot walks, else toward 0. Under a walking command it walks every step;
        under a stop, until the step that brings the drive to zero (its largest axis's count)."""
        target = torch.round(command.clamp(-1.0, 1.0) * self.r)
        walks = _largest(target).clamp(max=1.0)  # 1 under a walking command, else 0
        drive, gate = torch.round(held * self.r).split([3, 1], dim=1)
        s, r = float(max(steps, 0)), float(self.stance_steps)
        walked = torch.maximum(_largest(drive) - 1.0, walks * s).clamp(0.0, s)
        drive = drive + (target - drive).clamp(-s, s)
        gate = ((gate + walked).clamp(max=r) + walked - s).clamp(min=0.0)
        return torch.cat([drive, gate], 1) / self.r

    def _weights(self, variables: Tensor) -> Tensor:
        """The readout's matrices (B, 4N + 1, n_out) of [x, 1] at the drive, the gate and the lift
        deficit (B, 5): every term of `gated_readout` weighed by its monomial of them."""
        monomials = torch.prod(variables.unsqueeze(1) ** self.gated_powers, dim=2)  # (B, P + 1)
        return torch.mm(monomials, self.readout).view(-1, 4 * self.n_units + 1, self.n_out)

    @torch.jit.export
    def forget(self) -> None:
        """Drop the settled readout kept (`settled_*`): what a file is saved without."""
        self.settled_held = torch.full_like(self.settled_held[:1], float("nan"))
        self.settled_command = torch.full_like(self.settled_command[:1], float("nan"))
        self.settled_weights = torch.zeros_like(self.settled_weights[:1])

    @torch.jit.export
    def initial_state(self, batch: int = 1) -> Tensor:
        """The restart state: u_e = 0.1, u_f = -0.1, v = 0, drive 0, gate 0 (standing), or 1 for
        a network that takes no command."""
        return self.start.expand(batch, -1).clone()


def _largest(x: Tensor) -> Tensor:
    """max_i |x_i| of each row (B, 1), in one operation."""
    return torch.linalg.vector_norm(x, float("inf"), dim=1, keepdim=True)
