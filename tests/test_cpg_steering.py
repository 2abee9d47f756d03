"""The steerable CPG: how the command enters the network (hexbot.gaits.cpg_command), the command
grid it learns from (hexbot.training.ik_grid) and phase (d) (hexbot.training.steering).

Small networks and small grids throughout: these check that each piece does what it claims; the
shipped model's figures are checked against its training report in test_cpg_train.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hexbot.gaits.cpg import STEPS_PER_PERIOD, TARGET_OMEGA, CPGConfig, oscillation_period, random_init
from hexbot.gaits.cpg_command import SteerableStep, exponents, features, stance_steps
from hexbot.command import Command
from hexbot.gaits.ik import IkGait
from hexbot.robot import load_robot
from hexbot.training.evaluation import PeriodicTarget, scripted
from hexbot.training.ik_grid import CommandGrid, GridSpec, grid_commands, record_grid, record_lifts
from hexbot.training.steering import CommandPathway, _samples, fit_readout, run_at

from cpg_helpers import generator, one_thread  # noqa: F401  (one_thread: autouse fixture)

ROBOT = load_robot()
R = stance_steps(0.5)  # the tripod's: 235 Euler steps a stance
RATE = 1.0 / R


def body(units: int = 6, seed: int = 0):
    return random_init(1, units, generator(seed), n_out=units, target_omega=TARGET_OMEGA)


def pathway(units: int = 6, degree: int = 2, seed: int = 0, lift_degree: int = 0) -> CommandPathway:
    path = CommandPathway.of_body(body(units, seed), degree, torch.linspace(0.2, 0.8, units), lift_degree=lift_degree)
    path.w_out.copy_(0.3 * torch.randn(path.w_out.shape, generator=generator(seed + 2)))
    path.b_out.copy_(0.1 * torch.randn(path.b_out.shape, generator=generator(seed + 3)))
    return path


def unit_swings(states: torch.Tensor, n: int) -> torch.Tensor:
    """Peak-to-peak of each unit's u_e - u_f over the states (B, T, 4N + 4): (B, N)."""
    difference = states[..., :n] - states[..., n:2 * n]
    return difference.amax(dim=1) - difference.amin(dim=1)


# --- the command's way in -------------------------------------------------------------------------


def test_the_polynomial_has_every_monomial_up_to_its_degree_once():
    powers = exponents(3)
    assert len(powers) == 20 and len({tuple(p.tolist()) for p in powers}) == 20
    assert powers.sum(1).max() == 3 and powers[0].tolist() == [0, 0, 0, 0] and not powers[:, 3].any()
    # In the lift deficit: every monomial of the drive, then each times lambda, then lambda^2.
    lifted = exponents(2, lift_degree=2)
    assert torch.equal(lifted[:10], exponents(2)) and lifted[:, 3].tolist() == [0.0] * 10 + [1.0] * 10 + [2.0] * 10
    assert torch.equal(lifted[10:20, :3], lifted[:10, :3]) and torch.equal(lifted[20:, :3], lifted[:10, :3])
    d = torch.tensor([[0.5, -2.0, 3.0, 0.25]])
    phi = features(d, exponents(1, lift_degree=1))
    assert phi.tolist() == [[1.0, 0.5, -2.0, 3.0, 0.25, 0.125, -0.5, 0.75]]  # the constant, vx, vy, wz; times lambda
    assert features(torch.zeros(1, 4), exponents(2, lift_degree=1))[0].tolist() == [1.0] + [0.0] * 19


def test_the_drive_approaches_the_command_at_its_rate_and_the_gate_follows_walking():
    step = pathway().freeze()
    state = step.initial_state()
    command = torch.tensor([[1.0, -0.25, 0.0]])
    drives, gates = [], []
    for _ in range(300):
        state, _ = step(state, command)
        drives.append(state[0, -4:-1].clone())
        gates.append(float(state[0, -1]))
    drives = torch.stack(drives)
    # The command's target rounded to whole steps of the rate: -0.25 is -58.75 steps, so -59.
    target = torch.tensor([[R, -59.0, 0.0]])
    k = torch.arange(1, 301, dtype=torch.float32)[:, None]
    expected = torch.minimum(k, target.abs()) * target.sign() / R
    assert torch.equal(drives, expected)  # a step of the rate at a time, exactly
    assert torch.equal(drives[-1], target[0] / R) and drives[-1, 0] == 1.0  # exactly on it once within reach
    assert gates[0] == pytest.approx(RATE) and gates[-1] == 1.0
    # Stop: the drive runs down first; the gate only once the drive is zero.
    stop = torch.zeros(1, 3)
    trace = []
    for _ in range(600):
        state, y = step(state, stop)
        trace.append((float(state[0, -4:-1].abs().max()), float(state[0, -1]), y))
    first_still = next(i for i, (d, _, _) in enumerate(trace) if d == 0.0)
    assert all(g == 1.0 for _, g, _ in trace[:first_still])
    assert trace[-1][1] == 0.0 and torch.equal(trace[-1][2], step.stand)  # standing, exactly


def test_the_units_keep_their_rhythm_while_the_robot_stands():
    step = pathway().freeze()
    states = run_at(step, torch.zeros(1, 3), list(range(5 * STEPS_PER_PERIOD // 3, 20 * STEPS_PER_PERIOD // 3)))
    assert (states[0, :, -1] == 0).all()  # the gate never opened
    assert (unit_swings(states, step.n_units) > 0.01).all()


def test_one_call_of_ten_steps_is_ten_calls_of_one_during_a_change_of_command():
    step = pathway().freeze()
    state = step.initial_state()
    command = torch.tensor([[0.3, 0.2, -0.8]])
    one, y_one = step(state, command, 10)
    for _ in range(10):
        state, y = step(state, command)
    assert torch.equal(one, state) and torch.equal(y_one, y)


def test_a_settled_drive_is_read_through_the_readout_kept_as_a_step_that_keeps_none_reads_it():
    """Once the drive and the gate settle on a command the step keeps the readout's matrix there
    (settled_*) and reads through it while they stay: the output is the one a step that kept
    nothing computes, to the bit, and a command changed in place (as CpgGait changes its lift
    share) is not taken for the one kept."""
    path = pathway(lift_degree=2)
    keeping, computing = scripted(path.freeze()), scripted(path.freeze())
    command = torch.tensor([[0.4, -0.2, 0.1, 0.7]])
    with torch.no_grad():
        state, _ = keeping(keeping.initial_state(), command, 2 * R)  # the drive on the command, the gate open
        for lift in (0.7, 0.7, 0.5, 0.5):
            command[0, 3] = lift
            computing.forget()
            expected_state, expected_y = computing(state, command, 10)
            state, y = keeping(state, command, 10)
            assert torch.equal(state, expected_state) and torch.equal(y, expected_y)
        assert torch.equal(keeping.settled_held, state[:, -4:]) and torch.equal(keeping.settled_command, command)
        keeping.settled_weights = torch.zeros_like(keeping.settled_weights)
        assert not keeping(state, command, 10)[1].any()  # it is the matrix read through


def test_calls_of_any_length_step_as_calls_of_one_through_starts_changes_and_stops():
    """The drive and the gate move in closed form over a call: cut anyhow into calls, a walk
    through starts, changes of command and stops (where the gate begins to close within a call,
    once the drive is zero) gives the same states and outputs, bit for bit, for each of a batch."""
    step = scripted(pathway().freeze())
    commands = [[1.0, 0.0, 0.0], [0.3, -0.7, 0.2], [0.0, 0.0, 0.0], [-0.5, 0.0, 1.0], [0.0, 0.0, 0.0]]
    sizes = np.random.default_rng(0).integers(1, 80, (len(commands), 12))
    one = cut = step.initial_state(2)
    closed_within_a_call = False
    with torch.no_grad():
        for command, other, chunk in zip(commands, commands[::-1], sizes):
            both = torch.tensor([command, other])  # the second row of the batch walks them backwards
            for size in chunk.tolist():
                before = cut
                cut, y_cut = step(cut, both, size)
                for _ in range(size):
                    one, y_one = step(one, both)
                assert torch.equal(cut, one) and torch.equal(y_cut, y_one)
                ran_down = (before[:, -4:-1] != 0).any(1) & (cut[:, -4:-1] == 0).all(1) & (cut[:, -1] < before[:, -1])
                closed_within_a_call |= bool(ran_down.any())
    assert closed_within_a_call  # the case the closed form splits in two: the drive zeroed, then the gate closing


def test_the_step_is_the_matsuoka_euler_step_read_out_by_the_gated_polynomial():
    """What the two matrices of the step compute, against the equations written out
    (hexbot.gaits.cpg.euler_step, and the readout polynomial blended by the gate)."""
    from hexbot.gaits.cpg import euler_step

    path = pathway(lift_degree=2)
    step = path.freeze()
    p = path.units
    gen = generator(7)
    n = step.n_units
    units = torch.cat([torch.rand(5, 2 * n, generator=gen) - 0.5, 0.5 * torch.rand(5, 2 * n, generator=gen)], 1)
    held = torch.cat([torch.randint(-R, R + 1, (5, 3), generator=gen), torch.randint(0, R + 1, (5, 1), generator=gen)], 1)
    state = torch.cat([units, held / R], 1)
    lift = torch.tensor([[1.0], [0.5], [0.8], [2.0], [-1.0]])  # the last two clamped to 1 and 0
    after, y = step(state, torch.cat([state[:, -4:-1], lift], 1), 1)  # the command the drive is on: the drive stays
    expected = euler_step(units, *(x.reshape(-1, 1, 1) for x in (p.ta, p.tr, p.w_fe, p.beta)), p.w, p.c, step.dt)
    torch.testing.assert_close(after[:, :4 * n], expected, rtol=0, atol=1e-6)
    drive, gate = after[:, -4:-1].double(), after[:, -1:].double()
    variables = torch.cat([drive, 1.0 - lift.clamp(0.0, 1.0).double()], 1)
    u = after[:, :2 * n].double()
    walking = torch.einsum("bp,bi,pio->bo", features(variables, path.powers.double()), u, (path.w_out * path.mask).double())
    walking = walking + features(variables, path.powers.double()) @ path.b_out.double()
    stand = path.stand.double()
    torch.testing.assert_close(y.double(), stand + gate * (walking - stand), rtol=0, atol=1e-6)


def test_scaling_both_tonic_inputs_of_a_unit_keeps_its_period_and_scales_its_swing():
    """The Matsuoka equations with ReLU are homogeneous of degree one in (u, v, c)."""
    net = body(units=1)
    config = net.config
    states = {}
    for scale in (1.0, 1.4):
        cfg = CPGConfig(c_min=config.c_min * scale, c_max=config.c_max * scale)
        scaled = random_init(1, 1, generator(0), n_out=1, config=cfg, target_omega=TARGET_OMEGA)
        with torch.no_grad():
            for a, b in zip(scaled.parameters(), net.parameters()):
                a.copy_(b)
        with torch.no_grad():
            run = scaled.trajectory(scaled.initial_state() * scale, 30 * STEPS_PER_PERIOD)
        states[scale] = run[0, 10 * STEPS_PER_PERIOD:]
    swing = {k: float((s[:, 0] - s[:, 1]).max() - (s[:, 0] - s[:, 1]).min()) for k, s in states.items()}
    period = {k: oscillation_period((s[:, 0] - s[:, 1]).numpy(), 1.0) for k, s in states.items()}
    assert swing[1.4] / swing[1.0] == pytest.approx(1.4, rel=1e-4)
    assert period[1.4] == pytest.approx(period[1.0], rel=1e-4)


def test_a_network_that_takes_no_command_ignores_it_and_never_stands():
    net = body(units=6)
    fixed = SteerableStep.fixed(net)
    state = fixed.initial_state()
    assert float(state[0, -1]) == 1.0
    a, ya = fixed(state, torch.zeros(1, 3), 50)
    b, yb = fixed(state, torch.tensor([[1.0, 1.0, 1.0]]), 50)
    assert torch.equal(ya, yb) and torch.equal(a[:, :-4], b[:, :-4])
    reference, y = net.freeze(0)(net.initial_state(), 50)
    torch.testing.assert_close(ya, y, rtol=0, atol=1e-5)


# --- the least-squares readout ---------------------------------------------------------------------


def test_least_squares_readout_is_the_best_in_its_span_and_keeps_each_leg_to_its_units():
    """Against any periodic target, the fitted readout errs less than the one it replaced or any
    nudge of it, reports the error it leaves, and keeps the structural zeros of the body's mask."""
    path = pathway(units=6, degree=2)
    path.mask[:, :] = 0.0
    for j in range(6):  # output j reads unit j alone (both channels), as a leg reads its own
        path.mask[j, j] = path.mask[6 + j, j] = 1.0
    phase = torch.arange(STEPS_PER_PERIOD) * 2 * np.pi / STEPS_PER_PERIOD
    table = torch.stack([0.5 + 0.3 * torch.sin(phase * (1 + j % 2) + j) for j in range(6)], dim=1)
    drives = torch.tensor([[x, y, 0.5] for x in (-1, 0, 1) for y in (-1, 1)], dtype=torch.float32)
    target = PeriodicTarget(table.unsqueeze(0).expand(len(drives), -1, -1) * (1 + drives[:, :1, None].double()) / 2)
    windows = ((2.0, 4.0),)
    samples = _samples(windows)
    states = run_at(path.freeze(), drives, samples)
    y = target.at(3 * torch.tensor(samples), torch.zeros(len(drives)))

    def error() -> float:
        with torch.no_grad():
            return float((path.readout(states, drives).double() - y).pow(2).mean().sqrt())

    before = error()
    rmse = fit_readout(path, drives, target, 0, windows)
    assert rmse == pytest.approx(error(), rel=1e-4) and rmse < before
    fitted = path.w_out.detach().clone()
    with torch.no_grad():
        path.w_out.add_(0.01 * torch.randn(fitted.shape, generator=generator(9)))
    assert error() > rmse
    assert (fitted * (1 - path.mask) == 0).all()


def test_the_lift_terms_are_fitted_on_what_the_drive_terms_leave_and_leave_those_as_they_are():
    """Fitted on targets with lower swings (here: the target scaled with the lift share), the terms
    in the lift deficit take the readout's error there down, and the walk at the own lift (the
    deficit 0) is the first fit's, bit for bit."""
    path = pathway(units=6, degree=1, lift_degree=2)
    phase = torch.arange(STEPS_PER_PERIOD) * 2 * np.pi / STEPS_PER_PERIOD
    table = torch.stack([0.5 + 0.3 * torch.sin(phase * (1 + j % 2) + j) for j in range(6)], dim=1).double()
    drives = torch.tensor([[x, y, 0.5] for x in (-1, 0, 1) for y in (-1, 1)], dtype=torch.float32)
    windows = ((2.0, 4.0),)
    fit_readout(path, drives, PeriodicTarget(table.expand(len(drives), -1, -1)), 0, windows)
    own = path.freeze()(path.freeze().initial_state(len(drives)), drives, 500)
    shares = torch.tensor([0.5, 0.75]).repeat_interleave(len(drives))[:, None]
    lifted = torch.cat([drives.repeat(2, 1), shares], 1)
    target = PeriodicTarget(0.5 + (table - 0.5) * shares[:, :, None].double())
    samples = _samples(windows)
    states = run_at(path.freeze(), lifted[:, :3], samples)
    y = target.at(3 * torch.tensor(samples), torch.zeros(len(lifted)))
    before = float((path.readout(states, lifted).double() - y).pow(2).mean().sqrt())
    rmse = fit_readout(path, lifted, target, 0, windows)
    assert rmse < 0.2 * before
    assert rmse == pytest.approx(float((path.readout(states, lifted).double() - y).pow(2).mean().sqrt()), rel=1e-4)
    step = path.freeze()
    again = step(step.initial_state(len(drives)), drives, 500)
    assert torch.equal(own[1], again[1])
    with_share_one = step(step.initial_state(len(drives)), torch.cat([drives, torch.ones(len(drives), 1)], 1), 500)
    assert torch.equal(own[1], with_share_one[1])


# --- the grid ----------------------------------------------------------------------------------------


SMALL = GridSpec(trained_levels=(-1.0, 0.0, 1.0), held_out_levels=(0.0, 0.5), transition_cycles=1,
                 lift_shares=(0.5,))  # 26 and 7, the lifts too


def test_the_grid_lies_within_the_gait_limits_and_holds_out_no_trained_command():
    gait = IkGait(ROBOT)
    commands, held_out = grid_commands(gait)
    stride_limit = gait.limits.one_cadence()  # the grid's: beyond it the CPG's tempo takes over
    scale = np.array(stride_limit.twist_scale)
    points = np.array([[c.vx, c.vy, c.wz] for c in commands]) / scale
    held = np.array(held_out)
    assert all(stride_limit.load(c) <= 1 + 1e-9 for c in commands)
    assert not any(not c.walking for c in commands)  # the stop is its own case
    gaps = np.abs(points[held][:, None] - points[~held][None]).max(-1).min(1)
    assert (gaps > GridSpec().held_out_gap).all()
    assert held.sum() > 40 and (~held).sum() > 100  # the defaults: 120 trained, 56 held out


@pytest.fixture(scope="module")
def small_grid():
    return record_grid(ROBOT, SMALL)


def test_a_recorded_grid_is_one_normalized_set_with_the_command_beside_every_sample(small_grid, tmp_path):
    grid = small_grid
    assert grid.signals.shape[1:] == (784, 18) and 0 <= grid.signals.min() and grid.signals.max() <= 1
    assert len(grid.transition_signals) == len(grid.transition_commands)
    stops = ~grid.transition_commands.any(axis=1)
    assert stops.any() and not stops.all()
    walked = {tuple(c) for c in grid.transition_commands[~stops].round(9)}
    assert walked == {tuple(c) for c in grid.commands[grid.trained].round(9)}
    path = tmp_path / "grid.npz"
    grid.save(path)
    loaded = CommandGrid.load(path)
    np.testing.assert_array_equal(loaded.signals, grid.signals)
    assert loaded.limits == grid.limits and loaded.spec == grid.spec and loaded.gait == grid.gait
    # The lifts: on the stride limit, at the trained shares and the held-out one, normalized as the grid.
    lifts = grid.lifts
    stride_limit = IkGait(ROBOT).limits.one_cadence()
    assert all(stride_limit.stride_load(Command(*c)) == pytest.approx(1.0) for c in lifts.commands)
    assert set(lifts.shares[~lifts.held_out]) == set(SMALL.lift_shares) and lifts.held_out.any()
    assert set(lifts.shares[lifts.held_out]) == {SMALL.held_out_lift_share}
    assert lifts.signals.shape[1:] == grid.signals.shape[1:] and 0 <= lifts.signals.min() and lifts.signals.max() <= 1
    for name in ("commands", "shares", "held_out", "signals"):
        np.testing.assert_array_equal(getattr(loaded.lifts, name), getattr(lifts, name))
    # Recorded alone with the grid's range (as a model's lifts are, tools/cpg_upgrade.py): the same.
    again = record_lifts(ROBOT, grid.lower, grid.upper, SMALL)
    for name in ("commands", "shares", "held_out", "signals"):
        np.testing.assert_array_equal(getattr(again, name), getattr(lifts, name))


def test_a_grid_file_that_is_not_one_is_refused(tmp_path):
    from hexbot.errors import HexbotError

    # every held-out point on a diagonal clips onto the trained corner of its direction
    with pytest.raises(HexbotError, match="holds out no command"):
        grid_commands(IkGait(ROBOT), GridSpec(trained_levels=(-1.0, 1.0), held_out_levels=(-0.5, 0.5)))

    with pytest.raises(HexbotError, match="no such command grid file"):
        CommandGrid.load(tmp_path / "absent.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(HexbotError, match="not a hexbot command grid"):
        CommandGrid.load(tmp_path / "other.npz")


# --- phase (d) end to end ------------------------------------------------------------------------


def small_body():
    from hexbot.gaits.cpg import merge_legs
    from hexbot.training.phases import initial_coupling, leg_copies

    legs = random_init(1, 3, generator(5), n_out=18, target_omega=TARGET_OMEGA)
    mask = torch.zeros(18, 6, dtype=torch.bool)
    for leg in range(6):  # one leg network with every leg's readout, as phase (b) makes it
        mask[3 * leg:3 * leg + 3] = True
    return merge_legs(leg_copies(legs), initial_coupling(legs, 0.5), keep_beta=True)


def test_phase_d_fits_the_readout_to_the_grid_keeps_the_rhythm_and_judges_what_it_held_out(small_grid):
    from hexbot.training.reports import Progress
    from hexbot.training.settings import SteeringConfig
    from hexbot.training.steering import train_steering

    config = SteeringConfig(fit_windows=((2.0, 3.0),), eval_windows=((2.0, 3.0), (4.0, 5.0)))
    body = small_body()
    pathway, report = train_steering(body, small_grid, 0, config, Progress(enabled=False))
    notes, evaluation = report.notes, report.evaluation
    assert report.iterations == 0 and report.window_rmse_end == notes["fit_rmse"] and np.isfinite(notes["fit_rmse"])
    assert notes["commands_trained"] == int(small_grid.trained.sum())
    held_out = evaluation["held_out"]["commands"]
    assert len(held_out) == notes["commands_held_out"] == int(small_grid.held_out.sum())
    expected = small_grid.normalized[small_grid.held_out]
    np.testing.assert_allclose([c["command"] for c in held_out], expected, rtol=0, atol=1e-6)
    lifted = evaluation["lifts"]["commands"]
    assert notes["lifts_trained"] == int((~small_grid.lifts.held_out).sum()) and len(lifted) == notes["lifts_held_out"] > 0
    assert evaluation["rmse"] == max(c["rmse"] for c in held_out + lifted) and np.isfinite(evaluation["rmse"])
    assert evaluation["stop"]["steps_to_standing"] is not None and evaluation["stop"]["unit_swing_after"] > 0.01
    assert np.isfinite(evaluation["transitions"]["rmse"])
    # The command reaches the readout only: under every command the units run the body's own cycle.
    drives = torch.as_tensor(small_grid.normalized[:5], dtype=torch.float32)
    samples = list(range(1, 2 * STEPS_PER_PERIOD // 3))
    units = run_at(pathway.freeze(), drives, samples)[..., :4 * body.n_units]
    with torch.no_grad():
        alone = body.trajectory(body.initial_state(), len(samples), stride=3)
    torch.testing.assert_close(units, alone.expand_as(units), rtol=0, atol=1e-5)


def test_check_targets_holds_phase_d_to_its_held_out_worst():
    from hexbot.training.pipeline import check_targets
    from hexbot.training.reports import PhaseReport

    def phase(name, evaluation):
        return PhaseReport(name, 1.0, 1, 1, 0.1, 0.1, 0, evaluation)

    unit = {"rmse": 0.01, "frequency_error": 0.0, "amplitude_drift": 0.0}
    legs = {"leg_rmse": [0.01], "legs": [{"unit_period_spread": 0.0}]}
    body = {"windows": [{"rmse": 0.01}, {"rmse": 0.01}], "frequency_error": 0.0, "amplitude_drift": 0.0,
            "tripod_phase_error": 0.0, "unit_period_spread": 0.0}
    worst = {"rmse": 0.06, "frequency_error": -0.002, "unit_period_spread": 0.001}
    command = {"held_out": {"worst": worst}}
    targets = check_targets([phase("unit", unit), phase("legs", legs), phase("body", body),
                             phase("command", command)], 10.0)
    assert not targets["command.rmse"]["met"] and targets["command.rmse"]["value"] == 0.06
    assert targets["command.unit_period_spread"]["met"]
    assert "command.rmse" not in check_targets([phase("unit", unit), phase("legs", legs), phase("body", body)], 1.0)
