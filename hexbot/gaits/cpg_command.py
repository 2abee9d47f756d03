"""How a command steers the CPG: through its tonic inputs and its readout, never its rhythm's guarantee.

The command is the twist (vx, vy, wz), normalized axis by axis by the range the model was trained
on (`scale`: the IK gait's limit on each axis), so each lies in [-1, 1]. Inside the network it is
not followed at once: a drive d (3 values, part of the state) approaches it by at most one full
range per stance (1 / 235 of the range per Euler step), the rate at which the IK gait's twist
approaches its command, and a gate gamma in [0, 1] (part of the state too) goes to 1 while the
robot walks (the command or the drive not zero) and to 0 once it stands, at the same rate.

The tonic inputs
    c = c_min + (c_max - c_min) sigmoid(c_hat + K (d, gamma))
always lie in [c_min, c_max], which is all the normalization layer's proof asks of them
(hexbot.gaits.cpg): for every command, moving or not, the network has no stable fixed point. The
unit parameters and the coupling do not depend on the command. The learned gains K let each
unit's amplitude and waveform follow the command; as the Matsuoka equations with ReLU are
homogeneous of degree one in (u, v, c), a unit whose two tonic inputs scale together keeps its
frequency exactly and scales its amplitude, so the rhythm of the whole body is kept while the
legs' shapes change (the IK gait's cadence does not change with the command either).

The readout is a polynomial in the drive,
    y_walk = sum_p phi_p(d) (W_p u + b_p),   phi_p(d) = d_x^i d_y^j d_w^k  (i + j + k <= degree)
and the gate blends it with the standing pose: y = stand + gamma (y_walk - stand). A stop command
thus settles the readout to the IK gait's standing pose, exactly, while the units keep running on
their cycle: the next walking command finds the rhythm where it left it, with no restart.

`SteerableStep` is the frozen form the exported file runs (TorchScript); training makes one
(hexbot.training.steering's CommandPathway.freeze).
"""

from __future__ import annotations

import itertools

import torch
from torch import Tensor, nn

from hexbot.gaits.cpg import STEPS_PER_PERIOD, CPGConfig, CPGNetwork, CPGParams, initial_state

COMMAND_AXES = ("vx", "vy", "wz")
TONIC_INPUTS = 4
"""What the tonic inputs read: the drive's three axes and the gate."""


def exponents(degree: int) -> Tensor:
    """The monomials of the readout's polynomial, (P, 3) float: every (i, j, k) with i + j + k <= degree."""
    rows = [e for total in range(degree + 1) for e in _of_total(total)]
    return torch.tensor(rows, dtype=torch.float32)


def _of_total(total: int) -> list[tuple[int, int, int]]:
    return sorted((i, j, total - i - j) for i, j in itertools.product(range(total + 1), repeat=2) if i + j <= total)[::-1]


def features(drive: Tensor, powers: Tensor) -> Tensor:
    """phi(d) (B, P) for drives (B, 3): the product of each axis to its power (0 ** 0 = 1)."""
    return torch.prod(drive.unsqueeze(1) ** powers, dim=2)


def tonic_inputs(c_hat: Tensor, gains: Tensor, c_min: Tensor, c_span: Tensor, drive: Tensor, gate: Tensor) -> Tensor:
    """c (B, 2N) = c_min + c_span sigmoid(c_hat + (drive, gate) K) for drives (B, 3), gates (B, 1)."""
    return c_min + c_span * torch.sigmoid(c_hat + torch.cat([drive, gate], 1) @ gains)


def readout_weights(phi: Tensor, w_out: Tensor) -> Tensor:
    """The readout's weights (B, 2N, n_out) at features phi (B, P): sum_p phi_p W_p."""
    return torch.einsum("bp,pio->bio", phi, w_out)


def drive_rate(duty: float) -> float:
    """The drive's largest change per Euler step: a full range per stance (duty of a period)."""
    return 1.0 / (duty * STEPS_PER_PERIOD)


class SteerableStep(nn.Module):
    """A frozen steerable CPG: forward(state, command, steps) -> (state, y), batched.

    state (B, 4N + 4): [u_e, u_f, v_e, v_f (N each), drive (3), gate]; command (B, 3), the twist
    already normalized (each axis in [-1, 1]; clamped there); y (B, n_out) in the [0, 1] units of
    training. Each of `steps` Euler steps moves the drive and the gate, then the units; the
    readout is computed once, at the end (the module docstring gives the equations).
    """

    def __init__(self, params: CPGParams, config: CPGConfig, c_hat: Tensor, tonic_gain: Tensor, w_out: Tensor,
                 b_out: Tensor, powers: Tensor, stand: Tensor, rate: float, takes_command: bool = True):
        super().__init__()
        p = CPGParams(*(x.detach()[0] for x in params))  # one network
        n = int(p.w.shape[-1])
        self.n_units = n
        self.n_out = int(w_out.shape[-1])
        self.dt = float(config.dt)
        self.rate = float(rate)
        eye = torch.eye(n, dtype=p.w.dtype) * p.w_fe
        column = (lambda x: x.reshape(1).clone())
        self.register_buffer("a", column(self.dt / p.tr))
        self.register_buffer("b", column(self.dt / p.ta))
        self.register_buffer("beta", column(p.beta))
        self.register_buffer("inhibition", torch.cat([torch.cat([p.w, eye], 1), torch.cat([eye, p.w], 1)], 0).clone())
        self.register_buffer("c_min", torch.tensor([float(config.c_min)]))
        self.register_buffer("c_span", torch.tensor([float(config.c_max - config.c_min)]))
        self.register_buffer("c_hat", c_hat.detach().reshape(1, 2 * n).clone())
        self.register_buffer("tonic_gain", tonic_gain.detach().reshape(TONIC_INPUTS, 2 * n).clone())
        self.register_buffer("w_out", w_out.detach().clone())  # (P, 2N, n_out)
        self.register_buffer("b_out", b_out.detach().clone())  # (P, n_out)
        self.register_buffer("powers", powers.detach().clone())  # (P, 3)
        self.register_buffer("stand", stand.detach().reshape(1, -1).clone())
        self.takes_command = bool(takes_command)
        drive_and_gate = torch.tensor([[0.0, 0.0, 0.0, 0.0 if takes_command else 1.0]])
        self.register_buffer("start", torch.cat([initial_state(1, n), drive_and_gate], dim=1))

    @classmethod
    def fixed(cls, network: CPGNetwork, member: int = 0) -> "SteerableStep":
        """A network that takes no command, as a step: its one readout, its drive and gate never
        moved (the gate stays 1: it never stands)."""
        net = network.select(member)
        p = net.params()
        n2 = 2 * net.n_units
        return cls(p, net.config, net.c_hat, torch.zeros(TONIC_INPUTS, n2), p.w_out[0].T[None], p.b_out,
                   exponents(0), torch.zeros(net.n_out), drive_rate(0.5), takes_command=False)

    def forward(self, state: Tensor, command: Tensor, steps: int = 1) -> tuple[Tensor, Tensor]:
        n2 = 2 * self.n_units
        u, v = state[:, :n2], state[:, n2:2 * n2]
        drive, gate = state[:, 2 * n2:2 * n2 + 3], state[:, 2 * n2 + 3:2 * n2 + 4]
        target = command.clamp(-1.0, 1.0)
        asked = (target != 0).any(dim=1, keepdim=True)
        c = self._tonic(drive, gate)
        # Under a command it has reached (the drive on it, the gate open or shut for good) the
        # tonic inputs stay as they are: only the units move, and the step costs what an
        # unsteered one does.
        settled = not self.takes_command or self._settled(drive, gate, target, asked)
        for _ in range(steps):
            if not settled:
                drive = _toward(drive, target, self.rate)
                moving = (asked | (drive != 0).any(dim=1, keepdim=True)).to(gate.dtype)
                gate = _toward(gate, moving, self.rate)
                c = self._tonic(drive, gate)
                settled = self._settled(drive, gate, target, asked)
            g = torch.relu(u)
            u, v = torch.lerp(u, c - self.beta * v - g @ self.inhibition, self.a), torch.lerp(v, g, self.b)
        phi = features(drive, self.powers)
        walking = torch.bmm(u.unsqueeze(1), readout_weights(phi, self.w_out)).squeeze(1) + phi @ self.b_out
        y = self.stand + gate * (walking - self.stand)
        return torch.cat([u, v, drive, gate], dim=1), y

    def _settled(self, drive: Tensor, gate: Tensor, target: Tensor, asked: Tensor) -> bool:
        """Whether the drive is on the command and the gate where the command leaves it."""
        return bool(torch.equal(drive, target)) and bool(torch.equal(gate, asked.to(gate.dtype)))

    def _tonic(self, drive: Tensor, gate: Tensor) -> Tensor:
        return tonic_inputs(self.c_hat, self.tonic_gain, self.c_min, self.c_span, drive, gate)

    @torch.jit.export
    def initial_state(self, batch: int = 1) -> Tensor:
        """The restart state: u_e = 0.1, u_f = -0.1, v = 0, drive 0, gate 0 (standing), or 1 for
        a network that takes no command."""
        return self.start.expand(batch, -1).clone()


def _toward(x: Tensor, target: Tensor, rate: float) -> Tensor:
    """x moved toward target by at most rate, landing on it exactly when within reach."""
    return torch.where((target - x).abs() <= rate, target, x + rate * torch.sign(target - x))
