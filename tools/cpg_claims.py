"""The paper's claims about its CPG network, as experiments.

(a) Random parametrizations. The same random hats of 3-unit networks (all three units coupled),
    every hat from N(0, 1) (InitDistribution.standard(); without the layer Ta, Tr, w_fe, beta,
    w_ij = exp(hat)), are read three ways: through the normalization layer (log-sum-exp bound,
    the default), through the layer with the paper's softmax smoothmax (sharpness 1), and raw.
    Each network runs from the initial state (u_e = 0.1, u_f = -0.1, v = 0) for RUN_UNITS model
    time units; the last two windows of WINDOW_FRACTION of the run are classified on the
    activations u (the output layer is random and would only hide things):

      divergent   a non-finite value or |u| > 1e3 (positive parameters keep the true dynamics
                  bounded, so only the Euler integration could do this);
      stationary  no unit moves (peak-to-peak of every channel in the last window under
                  STILL), or the run ends at a stable fixed point (enumerated with
                  cpg.fixed_points): within AT_REST of it over the last window, or approaching
                  it (its largest distance in the last window under DYING of the one before);
      partial     not stationary, but some unit does not move (both channels' peak-to-peak in
                  the last window under STILL): a joint that would stand still;
      oscillating every unit moves; "periodic" counts those that repeat themselves (every state
                  of the last window within PERIODIC of the state one period earlier, trying 1 to
                  4 times the mean-crossing period), the others oscillate irregularly
                  (quasi-periodic or chaotic).

    The runs are repeated at DT/2, to show the fractions are the model's, not the integrator's.

(b) The perturbation test of the paper's Fig. 4, for 3-unit legs and 18-unit bodies: normalized
    networks from random_init (default distribution, time-scaled to the gait's frequency); a
    body is merged (merge_legs) from six random legs that share their unit parameters, or from
    six copies of one random leg, coxae coupled between neighbouring legs (front-middle and
    middle-rear on each side, left-right for each pair) at half the coupling the fixed-point
    condition leaves room for. Only networks that settle on a limit cycle are kicked: after
    TRANSIENT_PERIODS gait periods they repeat themselves, and AFTER_PERIODS later they are still
    within RETURNED/2 of that cycle. Then +delta is added to every state variable (u and v). A
    network is back on its cycle when, over the last period of AFTER_PERIODS, its state is within
    RETURNED (relative to the cycle's size) of the nearest point of the unperturbed cycle; "on
    another cycle" means it repeats itself there but elsewhere. For the first network the table
    also gives the periods the return took, the distance just after the kick and at the end, the
    output RMSE against the unperturbed run after the best phase shift (relative to the output's
    peak-to-peak) and that phase shift (in periods).

    With --model FILE.pt (a trained hexbot CPG file, e.g. the shipped default), the perturbation
    test also runs on that trained body and on its first leg alone (its three units, the coxa's
    coupling to the other legs left out). A steerable file (version 3 or 4) is kicked at each of
    several steady commands (--commands; default: stop, the fastest forward, backward, sideways
    and turn, and an arc at half speed and half turn, from its command limits), each with the
    tonic inputs and readout the network has once its drive has settled on that command
    (file_params; a version 4 file's tonic inputs are the same under every command, so its units
    are one network kicked at each, read out differently); a version 2 file has one network,
    kicked once.

    python tools/cpg_claims.py [--networks 1000] [--kicked 20] [--seed 0] [--model FILE.pt]
                               [--commands VX,VY,WZ ...] [--model-only]

Prints the figures; run by hand, not a test. About four minutes on 2 cores, and about half a
minute more for each table of --model (two a command).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import numpy as np
import torch

from hexbot.command import Command
from hexbot.gaits.cpg_command import features, readout_weights
from hexbot.gaits.cpg_model import command_limits, with_command
from hexbot.gaits.cpg import (DT, STEPS_PER_PERIOD, TARGET_OMEGA, CPGConfig, CPGNetwork, CPGParams,
                              InitDistribution, euler_step, fixed_point_margins, fixed_points, max_coupling,
                              merge_legs, oscillation_period, random_init)

RUN_UNITS = 600.0  # model time units per classification run; the slowest random units have periods ~ 60
WINDOW_FRACTION = 0.1  # each of the last two windows is this fraction of the run
AT_REST = 1e-6  # distance (max norm of u) to a stable fixed point counted as being at it
DYING = 0.9  # ratio of the largest distances to a stable fixed point, last window to the one before
STILL = 1e-4  # peak-to-peak of u below which a unit's channel does not move
PERIODIC = 0.02  # recurrence tolerance, relative to the largest peak-to-peak, for "periodic"

TRANSIENT_PERIODS = 100  # weakly coupled legs take ~100 periods to lock their phases
AFTER_PERIODS = 80  # a trained body kicked by +0.5 or more takes ~60 periods to come back
RETURNED = 0.01  # distance to the cycle, relative to its size, below which the state is back on it
DELTAS = (0.3, 0.5, 0.7, 0.9)
LEG_PAIRS = ((0, 1), (1, 2), (3, 4), (4, 5), (0, 3), (1, 4), (2, 5))  # FL-ML, ML-RL, FR-MR, MR-RR, FL-FR, ...


# --- (a) random parametrizations ------------------------------------------------------------------


@dataclasses.dataclass
class Census:
    """How many networks fell in each class."""

    divergent: int = 0
    stationary: int = 0
    partial: int = 0
    oscillating: int = 0
    periodic: int = 0  # a subset of oscillating

    def row(self, name: str, total: int) -> str:
        pct = [100.0 * x / total for x in (self.oscillating, self.periodic, self.stationary, self.partial,
                                             self.divergent)]
        return f"  {name:<30} " + "  ".join(f"{p:10.1f}" for p in pct)


def concat(params: list[CPGParams]) -> CPGParams:
    """Several batches of networks as one batch: one integration loop instead of several."""
    return CPGParams(*(torch.cat(fields) for fields in zip(*params)))


def run_tail(params: CPGParams, dt: float, units: float) -> torch.Tensor:
    """The activations u (B, 2W, 2N) over the last two windows of a run from the initial state."""
    n = params.w.shape[-1]
    unit = tuple(x.detach().reshape(-1, 1, 1) for x in params.unit)
    w, c = params.w.detach(), params.c.detach()
    steps = int(round(units / dt))
    keep = 2 * int(WINDOW_FRACTION * steps)
    state = torch.zeros(len(w), 4 * n, dtype=w.dtype)
    state[:, :n], state[:, n:2 * n] = 0.1, -0.1  # cpg.initial_state
    tail = []
    for i in range(steps):
        state = euler_step(state, *unit, w, c, dt)
        if i >= steps - keep:
            tail.append(state[:, :2 * n])
    return torch.stack(tail, dim=1)


def classify(tail: torch.Tensor, params: CPGParams, dt: float) -> Census:
    """Sort the runs (their tails (B, 2W, 2N)) into the classes of the module docstring."""
    n = params.w.shape[-1]
    half = tail.shape[1] // 2
    finite = torch.isfinite(tail).all(dim=2).all(dim=1) & (tail.abs().amax(dim=(1, 2)) < 1e3)
    tail = torch.where(torch.isfinite(tail), tail, torch.zeros_like(tail)).numpy()
    census = Census(divergent=int((~finite).sum()))
    for b in torch.nonzero(finite).squeeze(1).tolist():
        before, last = tail[b, :half], tail[b, half:]
        still = (np.ptp(last, axis=0).reshape(2, n) < STILL).all(axis=0)  # per unit
        if still.all() or any(ends_at(before, last, point.state[:2 * n])
                              for point in fixed_points(params, b) if point.stable):
            census.stationary += 1
        elif still.any():
            census.partial += 1
        else:
            census.oscillating += 1
            census.periodic += is_periodic(tail[b], n, dt)
    return census


def ends_at(before: np.ndarray, last: np.ndarray, point: np.ndarray) -> bool:
    """Whether a run whose last two windows are before, last (W, 2N) ends at, or heads into, point."""
    far_before = np.abs(before - point).max()
    far_last = np.abs(last - point).max()
    return bool(far_last < AT_REST or far_last < DYING * far_before)


def cycle_steps(tail: np.ndarray, n_units: int, dt: float) -> int | None:
    """The period in Euler steps of a run's tail (T, 2N or 4N) if it repeats itself, else None.

    Candidate periods are 1 to 4 times the mean spacing of upward mean crossings of u_e - u_f of
    unit 0 (a cycle may cross more than once); one repeats if every state of the last half of
    the tail is within PERIODIC (of the largest peak-to-peak) of the state that candidate period
    earlier, give or take two steps (the true period is not a whole number of steps).
    """
    half = len(tail) // 2
    crossing = oscillation_period(tail[:, 0] - tail[:, n_units], dt)
    if not math.isfinite(crossing):
        return None
    scale = np.ptp(tail[half:], axis=0).max()
    for k in range(1, 5):
        lag = int(round(k * crossing / dt))
        if lag + 2 >= half:
            return None
        error = np.stack([np.abs(tail[half:] - tail[half - s:len(tail) - s]).max(axis=1)
                          for s in range(lag - 2, lag + 3)]).min(axis=0).max()
        if error < PERIODIC * scale:
            return lag
    return None


def is_periodic(tail: np.ndarray, n_units: int, dt: float) -> bool:
    """Whether the run repeats itself (see cycle_steps)."""
    return cycle_steps(tail, n_units, dt) is not None


def random_parametrizations(networks: int, seed: int) -> None:
    variants = [
        ("normalized (log-sum-exp)", CPGConfig()),
        ("normalized (paper's softmax)", CPGConfig(smoothmax="softmax", sharpness=1.0)),
        ("raw (exp of the hats)", CPGConfig(parametrization="raw")),
    ]
    print(f"(a) {networks} random 3-unit networks, every hat ~ N(0, 1), the same draws for every row; "
          f"{RUN_UNITS:g} units from the initial state")
    draws = [random_init(networks, 3, torch.Generator().manual_seed(seed), config=config,
                         init=InitDistribution.standard()).double() for _, config in variants]
    params = [net.params() for net in draws]
    for dt in (DT, DT / 2):
        start = time.perf_counter()
        tails = run_tail(concat(params), dt, RUN_UNITS).split(networks)
        print(f"\n  dt = {dt:.4f}" + (" (the model's step)" if dt == DT else " (a finer check)")
              + f", {time.perf_counter() - start:.0f} s")
        print(f"  {'parametrization':<30} {'oscillating':>10}  {'periodic':>10}  {'stationary':>10}  "
              f"{'partial':>10}  {'divergent':>10}   (% of networks)")
        for (name, _), tail, p in zip(variants, tails, params):
            print(classify(tail, p, dt).row(name, networks))
    margins = fixed_point_margins(params[2], draws[2].config)
    both = ((margins.oscillation > 0) & (margins.stationary > 0)).float().mean()
    print(f"\n  raw draws that happen to meet the conditions: w_fe > 1 + Tr/Ta "
          f"{100 * (margins.oscillation > 0).float().mean():.1f} %, (1 + beta) c_min/c_max > w_fe + max row sum "
          f"{100 * (margins.stationary > 0).float().mean():.1f} %, both {100 * both:.1f} %")
    softmax = fixed_point_margins(params[1], draws[1].config).stationary
    print(f"  paper's softmax: w* below the true max row sum, breaking the condition, in "
          f"{100 * (softmax <= 0).float().mean():.1f} % of the draws")


# --- (b) perturbation test ------------------------------------------------------------------------


def random_legs(batch: int, seed: int) -> CPGNetwork:
    """A batch of random normalized 3-unit legs at the gait's frequency."""
    return random_init(batch, 3, torch.Generator().manual_seed(seed), target_omega=TARGET_OMEGA)


def random_bodies(batch: int, seed: int, copies: bool) -> CPGNetwork:
    """A batch of 18-unit bodies, each merged from six random legs that share its unit parameters
    (copies: six copies of one random leg), coxae coupled between neighbours at half the room."""
    generator = torch.Generator().manual_seed(seed)
    legs = [random_init(batch, 3, generator, target_omega=TARGET_OMEGA) for _ in range(6)]
    with torch.no_grad():  # phases (b), (c) share one set of unit parameters: the first leg's
        for leg in legs[1:]:
            shared = zip(leg.parameters(), legs[0].parameters()) if copies else \
                zip(leg.unit_parameters(), legs[0].unit_parameters())
            for hat, first in shared:
                hat.copy_(first)
    unit = legs[0].unit_params()._replace(beta=torch.stack([leg.unit_params().beta for leg in legs]).amax(0))
    row_sum = torch.stack([leg.coupling().sum(-1).amax(-1) for leg in legs]).amax(0)
    room = (max_coupling(unit, legs[0].config, n_units=18) - row_sum).detach()  # (B,) row sum the coxae may add
    # Legs already coupled to their limit leave no room for the coxae; leave those bodies out.
    keep = torch.nonzero(room > 0.01).squeeze(1)
    legs, room = [leg.select(keep) for leg in legs], room[keep]
    coupling = torch.zeros(len(keep), 6, 6)
    for a, b in LEG_PAIRS:  # a coxa has at most three neighbours: half the room over three
        coupling[:, a, b] = coupling[:, b, a] = 0.5 * room / 3
    return merge_legs(legs, coupling)


def tonic_inputs(model, states: torch.Tensor) -> torch.Tensor:
    """The tonic inputs c (B, 2N) a loaded hexbot CPG file's network runs with in states (B, 4N + 4).

    A version 3 file's follow the drive and the gate of the state through its gains K, c = c_min
    + c_span sigmoid(c_hat + (drive, gate) K); the other versions' are their step's c, the same in
    every state."""
    step = model.step
    if int(model.version) == 3:
        held = states[:, 4 * int(step.n_units):]
        return step.c_min + step.c_span * torch.sigmoid(step.c_hat + held @ step.tonic_gain)
    return step.c.reshape(1, -1).expand(len(states), -1)


def file_params(model, command: torch.Tensor | None = None) -> tuple[CPGParams, CPGConfig]:
    """The effective parameters of a loaded hexbot CPG file's network (batch of one) and its
    config (raw parametrization, the file's dt and tonic-input range).

    A steerable file (version 3 or 4) is read at a steady command (1, 3) in SI (default: stop):
    the drive it settles on (command / command_scale, clamped to [-1, 1], and for version 4
    rounded to its grid of 1/R) and the gate (1 if the drive walks, else 0) give the tonic inputs
    the network runs with once the drive has settled (`tonic_inputs`), and the readout at that
    drive. At stop the gated output is the standing pose alone; the readout returned is then the
    walking one at zero drive, ungated, so that the units' motion still shows in it. A version 2
    file has one c and one readout, and the tonic range of CPGConfig's defaults.
    """
    step = model.step
    n = step.inhibition.shape[-1] // 2
    inhibition = step.inhibition.reshape(2 * n, 2 * n)
    dt = float(model.dt)
    unit = [x.reshape(1) for x in (dt / step.b, dt / step.a, inhibition[0, n:n + 1], step.beta)]
    if int(model.version) == 2:
        config = CPGConfig(parametrization="raw", dt=dt)
        c, w_out, b_out = step.c.reshape(1, 2, n), step.w_out_t[0].T[None], step.b_out.reshape(1, -1)
    else:
        c_min, c_span = float(step.c_min), float(step.c_span)
        config = CPGConfig(parametrization="raw", dt=dt, c_min=c_min, c_max=c_min + c_span)
        command = torch.zeros(1, 3) if command is None else command.reshape(1, 3)
        drive = (command / model.command_scale).clamp(-1.0, 1.0)
        if int(model.version) > 3:
            drive = torch.round(drive * step.stance_steps) / step.stance_steps
        gate = (drive != 0).any(dim=1, keepdim=True).float()
        c = tonic_inputs(model, torch.cat([torch.zeros(1, 4 * n), drive, gate], 1)).reshape(1, 2, n)
        at_own_lift = torch.zeros(1, step.powers.shape[1] - 3)  # a version 5 file's lift deficit: none
        phi = features(torch.cat([drive, at_own_lift], 1), step.powers)
        w_out = readout_weights(phi, step.w_out).transpose(1, 2)  # (1, n_out, 2N)
        b_out = phi @ step.b_out
    return CPGParams(*unit, inhibition[:n, :n][None], c, w_out, b_out), config


def trained_network(path: str, units: slice | None = None, command: torch.Tensor | None = None) -> CPGNetwork:
    """The network of a hexbot CPG file as a CPGNetwork (raw parametrization: the effective
    parameters as they are), or the sub-network of `units` alone (e.g. slice(0, 3), a leg); a
    steerable file at a steady `command` (see file_params)."""
    model = torch.jit.load(path, map_location="cpu")
    p, config = file_params(model, command)
    n = p.w.shape[-1]
    units = units if units is not None else slice(0, n)
    k = units.stop - units.start
    w = p.w[0][units, units]
    c = p.c[0][:, units]
    w_out = p.w_out[0].reshape(-1, 2, n)[:, :, units].reshape(-1, 2 * k)
    rows = (w_out != 0).any(dim=1)
    net = CPGNetwork(k, int(rows.sum()), 1, config, coupling_mask=(w != 0).float())
    with torch.no_grad():
        net.load_unit_params(p.unit)
        net.w_hat[0] = torch.where(w > 0, w.clamp_min(1e-30).log(), torch.zeros_like(w))
        fraction = ((c - config.c_min) / (config.c_max - config.c_min)).clamp(1e-6, 1 - 1e-6)
        net.c_hat[0] = torch.log(fraction / (1 - fraction))
        net.w_out[0] = w_out[rows]
        net.b_out[0] = p.b_out[0][rows]
    return net


def distance_to_cycle(states: np.ndarray, cycle: np.ndarray) -> np.ndarray:
    """For each state (T, 4N), the distance to the nearest point of cycle (L, 4N), relative to its size."""
    size = np.linalg.norm(np.ptp(cycle, axis=0))
    chunks = np.array_split(states, max(1, len(states) // 200))
    return np.concatenate([np.sqrt(((c[:, None, :] - cycle[None]) ** 2).sum(-1)).min(axis=1) for c in chunks]) / size


@dataclasses.dataclass
class Recovery:
    """What one kick did to one network."""

    returned: bool  # back on its own cycle
    other_cycle: bool  # settled on a different periodic motion instead
    periods: float  # periods until it stayed within RETURNED of its cycle
    kick: float  # distance to the cycle just after the kick
    final: float  # largest distance over the last period
    output: float  # output RMSE after the best phase shift, relative to the mean peak-to-peak
    shift: float  # that phase shift, in periods


@dataclasses.dataclass
class Settled:
    """Networks on a limit cycle: the state where each is on it, its period in steps, one cycle."""

    net: CPGNetwork
    states: torch.Tensor  # (B, 4N)
    periods: list[int]
    cycles: list[np.ndarray]  # (period, 4N) each
    looked: int  # how many random networks it took to find them


def settle(net: CPGNetwork, wanted: int, chunk: int = 40) -> Settled:
    """The first `wanted` members that settle on a limit cycle from the initial state.

    After TRANSIENT_PERIODS gait periods, a member must repeat itself (cycle_steps over the next
    8 periods) with every channel moving, and AFTER_PERIODS later still be within RETURNED/2 of
    the cycle it started: networks whose motion drifts slowly would make the kick test meaningless.
    """
    chosen, states, periods, cycles = [], [], [], []
    for start in range(0, net.batch, chunk):
        part = net.select(list(range(start, min(start + chunk, net.batch))))
        with torch.no_grad():
            settled = part.trajectory(part.initial_state(), TRANSIENT_PERIODS * STEPS_PER_PERIOD // 10, 10)[:, -1]
            early = part.trajectory(settled, 8 * STEPS_PER_PERIOD)
            later = part.trajectory(early[:, -1], (AFTER_PERIODS - 10) * STEPS_PER_PERIOD // 10, 10)[:, -1]
            late = part.trajectory(later, 2 * STEPS_PER_PERIOD).numpy()
        early = early.numpy()
        for b in range(part.batch):
            steps = cycle_steps(early[b], part.n_units, DT)
            if steps is None or not (np.ptp(early[b], axis=0) > 1e-3).all():
                continue
            if distance_to_cycle(late[b], early[b, :steps]).max() > RETURNED / 2:
                continue
            chosen.append(start + b)
            states.append(settled[b])
            periods.append(steps)
            cycles.append(early[b, :steps])
            if len(chosen) == wanted:
                return Settled(net.select(chosen), torch.stack(states), periods, cycles, start + b + 1)
    return Settled(net.select(chosen) if chosen else net, torch.stack(states) if states else torch.empty(0), periods,
                   cycles, net.batch)


def kick_all(settled: Settled) -> dict[float, list[Recovery]]:
    """Kick every settled network by each delta on every state variable; does it come back?"""
    batch, rows = settled.net.batch, len(DELTAS) + 1  # row 0 of each network runs unperturbed
    repeated = settled.net.select([b for b in range(batch) for _ in range(rows)])
    longest = max(settled.periods)
    coarse_steps = (AFTER_PERIODS - 3) * longest // 5
    with torch.no_grad():
        kicks = torch.tensor((0.0,) + DELTAS, dtype=settled.states.dtype).repeat(batch)
        start = settled.states.repeat_interleave(rows, dim=0) + kicks[:, None]
        coarse = repeated.trajectory(start, coarse_steps, stride=5)  # every 5th step shows the return
        fine = repeated.trajectory(coarse[:, -1], 3 * longest)  # the last stretch, every step
        outputs = repeated.output(fine).numpy()
    start, coarse, fine = start.numpy(), coarse.numpy(), fine.numpy()
    results: dict[float, list[Recovery]] = {delta: [] for delta in DELTAS}
    for b, (steps, cycle) in enumerate(zip(settled.periods, settled.cycles)):
        y_ref = outputs[b * rows, -steps:]
        for k, delta in enumerate(DELTAS, start=1):
            row = b * rows + k
            distance = distance_to_cycle(np.concatenate([start[row:row + 1], coarse[row]]), cycle)
            off = np.nonzero(distance > RETURNED)[0]
            final = distance_to_cycle(fine[row, -steps:], cycle).max()
            last = outputs[row, -steps:]
            errors = [np.sqrt(((last - np.roll(y_ref, s, axis=0)) ** 2).mean()) for s in range(steps)]
            shift = int(np.argmin(errors))
            returned = bool(final < RETURNED)
            results[delta].append(Recovery(
                returned=returned,
                other_cycle=not returned and is_periodic(fine[row], settled.net.n_units, DT),
                periods=5 * (off[-1] + 1) / steps if len(off) else 0.0,
                kick=float(distance[0]), final=float(final),
                output=float(errors[shift] / np.ptp(y_ref, axis=0).mean()), shift=shift / steps))
    return results


def perturbation_table(name: str, net: CPGNetwork, networks: int, what: str = "random networks") -> None:
    settled = settle(net, networks)
    if not settled.periods:
        print(f"\n  {name}: none of {settled.looked} {what} settles on a limit cycle (their motion "
              f"still drifts {AFTER_PERIODS} periods after a {TRANSIENT_PERIODS}-period transient)")
        return
    results = kick_all(settled)
    periods = np.array(settled.periods) / STEPS_PER_PERIOD
    found = len(settled.periods)
    which = f"the first {found}" if found == networks else f"only {found}"
    print(f"\n  {name}: {which} of {settled.looked} {what} settle on a limit cycle (periods "
          f"{periods.min():.2f}-{periods.max():.2f} gait periods)")
    print(f"  {'delta':>6} {'back on its cycle':>18} {'on another cycle':>17} {'neither':>8} "
          f"{'median periods':>15} {'| first:':>9} {'back':>5} {'periods':>8} {'kick':>6} {'end':>9} "
          f"{'out RMSE':>9} {'shift':>6}")
    for delta, runs in results.items():
        back = [r for r in runs if r.returned]
        other = sum(r.other_cycle for r in runs)
        median = f"{np.median([r.periods for r in back]):.1f}" if back else "-"
        e = runs[0]
        print(f"  {delta:>6.1f} {len(back):>12}/{len(runs):<5} {other:>11}/{len(runs):<5} "
              f"{len(runs) - len(back) - other:>8} {median:>15} {'':>9} {'yes' if e.returned else 'no':>5} "
              f"{f'{e.periods:.2f}' if e.returned else '-':>8} {e.kick:>6.2f} {e.final:>9.1e} {e.output:>9.1e} "
              f"{e.shift:>6.2f}")


def model_commands(path: str, given: list[str] | None) -> list[tuple[str, torch.Tensor | None]]:
    """The steady commands a file's network is kicked at, each named: given ones ("vx,vy,wz"),
    or the defaults of --commands within the file's command limits; one unnamed entry (None)
    for a model that takes no command. A command beyond the limits is refused."""
    model = torch.jit.load(path, map_location="cpu")
    limits = command_limits(with_command(model))
    if limits is None:
        if given:
            raise SystemExit(f"{path} takes no command: --commands does not apply")
        return [("", None)]
    if given:
        chosen = [("command", Command(*(float(x) for x in text.split(",")))) for text in given]
    else:
        chosen = [("stop", Command()),
                  ("the fastest forward", Command(vx=limits.max_speed)),
                  ("the fastest backward", Command(vx=-limits.max_speed)),
                  ("the fastest sideways", Command(vy=limits.max_sideways)),
                  ("the fastest turn", Command(wz=limits.max_turn)),
                  ("an arc at half speed and half turn", Command(vx=limits.max_speed / 2, wz=limits.max_turn / 2))]
    named = []
    for name, command in chosen:
        if limits.beyond(command):
            raise SystemExit(f"{path}: {name} {command.vx:+.3f} m/s, {command.vy:+.3f} m/s, {command.wz:+.3f} rad/s "
                             f"is beyond its limits ({'; '.join(limits.beyond(command))})")
        named.append((f"{name} (vx {command.vx:+.3f} m/s, vy {command.vy:+.3f} m/s, wz {command.wz:+.3f} rad/s)",
                      torch.tensor([[command.vx, command.vy, command.wz]])))
    return named


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--networks", type=int, default=1000, help="random networks per parametrization")
    parser.add_argument("--kicked", type=int, default=20, help="periodic networks perturbed, for leg and body")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model", help="also kick this trained CPG file's body and its first leg")
    parser.add_argument("--commands", nargs="+", metavar="VX,VY,WZ",
                        help="steady commands (m/s, m/s, rad/s) a steerable --model is kicked at (default: stop, "
                             "the fastest forward, backward, sideways, turn, and an arc at half speed and half turn)")
    parser.add_argument("--model-only", action="store_true", help="with --model: its tables alone, no random networks")
    args = parser.parse_args()
    if args.model_only and not args.model:
        parser.error("--model-only needs --model")
    torch.set_num_threads(1)  # the batches are small: threads only add overhead
    start = time.perf_counter()
    if not args.model_only:
        random_parametrizations(args.networks, args.seed)
    print(f"\n(b) perturbation test (Fig. 4): +delta on every state variable after {TRANSIENT_PERIODS} periods; "
          f"returned = within {RETURNED:.0%} of the cycle over the last of {AFTER_PERIODS} periods; distances "
          f"relative to the cycle's size, output RMSE relative to its peak-to-peak, phase shift in periods")
    if not args.model_only:
        perturbation_table("leg, 3 units", random_legs(4 * args.kicked, args.seed), args.kicked)
        perturbation_table("body, 18 units, six random legs (merge_legs, coxa coupling)",
                           random_bodies(12 * args.kicked, args.seed, copies=False), args.kicked)
        perturbation_table("body, 18 units, six copies of a random leg",
                           random_bodies(4 * args.kicked, args.seed, copies=True), args.kicked)
    if args.model:
        for name, command in model_commands(args.model, args.commands):
            where = "" if command is None else f" at {name}"
            perturbation_table(f"trained body, 18 units ({args.model}){where}",
                               trained_network(args.model, command=command), 1, "networks")
            perturbation_table(f"its first leg alone, 3 units{where}",
                               trained_network(args.model, slice(0, 3), command), 1, "networks")
    print(f"\ntotal {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
