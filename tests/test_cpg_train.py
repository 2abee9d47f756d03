"""Training the CPG (phases (a)-(c)), the free-run evaluation, and the shipped model.

Tiny budgets throughout: these check that each piece does what it claims, not the final figures
(the shipped model's test checks those against what its training report measured).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from hexbot.command import Command
from hexbot.errors import HexbotError
from hexbot.gaits.cpg import PERIOD, STEPS_PER_PERIOD, TARGET_OMEGA, fixed_point_margins, merge_legs, random_init
from hexbot.gaits.cpg_model import DEFAULT_MODEL, load_cpg
from hexbot.gaits.ik import IkParams
from hexbot.robot import load_robot
from hexbot.training.evaluation import LEGS, FreeRun, PeriodicTarget, evaluate, free_run, policy_step, scripted
from hexbot.training.ik_grid import record_at
from hexbot.training.loop import fit, restart, trajectory, window_states
from hexbot.training.phases import (_share_unit, _window_rmse, fit_readout, initial_coupling, leg_copies,
                                    tie_leg_copies, train_unit)
from hexbot.training.reports import Progress
from hexbot.training.selection import calibrate_frequency, measured_period
from hexbot.training.settings import PhaseConfig, TrainConfig

from cpg_helpers import generator, one_thread  # noqa: F401  (one_thread: autouse fixture)

ROBOT = load_robot()
QUIET = Progress(enabled=False)
SHORT = ((2.0, 3.0), (4.0, 5.0))  # evaluation windows of the tiny runs, periods


@pytest.fixture(scope="module")
def target(dataset):
    return PeriodicTarget.from_signals(dataset.signals)


def legs_of(unit, inits: int, seed: int = 1):
    """Phase (b)'s networks: one 3-unit leg per initialization, with all six legs' readouts."""
    legs = random_init(inits, 3, generator(seed), n_out=3 * len(LEGS))
    _share_unit(legs, unit)
    return legs


def body_of(legs, fraction: float = 0.9):
    return merge_legs(leg_copies(legs), initial_coupling(legs, fraction), keep_beta=True)


# --- the target and the evaluation -------------------------------------------------------------


def test_folding_the_recording_reproduces_every_sample(dataset, target):
    steps = 3 * torch.arange(len(dataset.signals))
    rows = target.at(steps, torch.zeros(1, dtype=torch.long))[0].numpy()
    assert np.abs(rows - dataset.signals).max() < 1e-12


def test_a_shifted_copy_of_the_target_scores_zero_with_one_common_shift(target):
    steps = torch.arange(1, 3 * STEPS_PER_PERIOD + 1)
    shift = torch.tensor([0, 117, 301])
    copies = target.at(steps, shift)  # three outputs: the target at three phases
    rmse, found = target.rmse(copies, steps)
    assert torch.equal(found, shift)
    assert rmse.max() < 1e-12


def test_the_common_shift_does_not_hide_a_broken_phase_relation(target):
    """One leg half a period off: a shift per joint would score 0, the common shift must not."""
    steps = torch.arange(1, 2 * STEPS_PER_PERIOD + 1)
    y = target.at(steps, torch.tensor([50])).clone()
    y[0, :, :3] = target.at(steps, torch.tensor([50 + STEPS_PER_PERIOD // 2]))[0, :, :3]
    rmse, _ = target.rmse(y, steps)
    assert rmse.item() > 0.05


def test_evaluate_reads_frequency_drift_and_tripods_of_an_exact_copy(target):
    """A 'network' that plays the target back exactly at a fixed phase: every figure is ideal."""
    periods = 6
    steps = torch.arange(1, periods * STEPS_PER_PERIOD + 1)
    outputs = target.at(steps, torch.tensor([40]))
    t = steps.double() * PERIOD / STEPS_PER_PERIOD
    units = torch.stack([torch.sin(t / 2 + k) for k in range(18)], dim=-1)
    run = FreeRun(outputs, (units - (-units)).unsqueeze(0))  # u_e = sin, u_f = -sin: u_e - u_f kept
    (e,) = evaluate(run, target, SHORT, ROBOT.joint_names)
    assert e.rmse < 1e-12 and abs(e.windows[0].shift - 40 / STEPS_PER_PERIOD) < 1e-12
    assert abs(e.frequency_error) < 1e-3 and e.amplitude_drift < 1e-12
    assert abs(e.target_tripod_phase - 0.5) < 0.02 and e.tripod_phase_error < 1e-9
    assert max(e.leg_rmse) < 1e-12


# --- training ----------------------------------------------------------------------------------


def test_the_written_out_backward_pass_equals_autograd():
    net = random_init(2, 3, generator(4), target_omega=TARGET_OMEGA).double()
    weights = torch.randn(2, 40, 12, dtype=torch.float64, generator=generator(5))

    def gradients(trajectory):
        net.zero_grad()
        states = trajectory(net.initial_state(), 40, 3)
        ((states * weights).sum() + net.output(states).pow(2).sum()).backward()
        return [p.grad.clone() for p in net.parameters()]

    mine = gradients(lambda s, n, k: window_states(net, s, n, k))
    reference = gradients(lambda s, n, k: net.trajectory(s, n, stride=k))
    for a, b in zip(mine, reference):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-12)


def test_the_compiled_runs_are_the_networks_own_bit_for_bit():
    """Training runs its Euler steps and free runs compiled (TorchScript) for speed: the same
    states and outputs as the network's own Python code, to the last bit."""
    net = random_init(4, 3, generator(7), n_out=18)
    with torch.no_grad():
        reference = net.trajectory(net.initial_state(), 50, stride=3)
    assert torch.equal(trajectory(net, net.initial_state(), 50, stride=3), reference)
    assert torch.equal(window_states(net, net.initial_state(), 50, 3).detach(), reference)
    assert torch.equal(restart(net, 0.5)[0], net.trajectory(net.initial_state(), 1, stride=235)[:, -1].detach())
    step = net.freeze()
    eager, compiled = (free_run(f, net.initial_state(), 2.0, net.n_units) for f in (step, scripted(step)))
    assert torch.equal(eager.outputs, compiled.outputs) and torch.equal(eager.units, compiled.units)
    state, outputs, units = net.initial_state(), [], []
    for _ in range(2 * STEPS_PER_PERIOD):
        state, y = step(state)
        outputs.append(y.double())
        units.append(state[:, :3].double() - state[:, 3:6].double())  # u_e - u_f of each unit
    assert torch.equal(compiled.outputs, torch.stack(outputs, 1)) and torch.equal(compiled.units, torch.stack(units, 1))


def test_phase_a_reduces_the_error_and_lands_on_the_target_frequency():
    config = TrainConfig(unit=PhaseConfig(inits=3, iterations=16, lr=0.02, window_periods=1.0,
                                          frequency_threshold=0.02), eval_windows=SHORT)
    unit, report = train_unit(config, generator(0), QUIET)
    assert report.window_rmse_end < report.window_rmse_start
    assert report.evaluation["rmse"] < 0.06
    assert abs(report.evaluation["frequency_error"]) < 0.005  # calibrate_frequency
    assert unit.batch == 1


def test_phase_b_on_a_leg_reduces_its_error(target):
    unit = random_init(1, 1, generator(0), target_omega=TARGET_OMEGA)
    legs = legs_of(unit, inits=1)
    calibrate_frequency(legs)
    fit_readout(legs, target, skip_periods=1.0)
    config = PhaseConfig(inits=1, iterations=40, lr=0.003, window_periods=1.0, settled_periods=2.0)
    state, step = restart(legs, config.skip_periods)
    span = config.windows_per_restart * config.window_periods  # what the training windows cover
    before = _window_rmse(legs, target, state, step, window_periods=span)
    fit(legs, target, config, QUIET, "legs")
    after = _window_rmse(legs, target, state, step, window_periods=span)
    assert after.mean() < before.mean()


def test_merge_and_least_squares_refit_do_not_increase_the_error(target):
    unit = random_init(1, 1, generator(0), target_omega=TARGET_OMEGA)
    body = body_of(legs_of(unit, inits=2))
    state, step = restart(body, 3.0)
    before = _window_rmse(body, target, state, step, window_periods=2.0)
    after = fit_readout(body, target, skip_periods=3.0, window_periods=2.0)
    assert (after <= before + 1e-6).all()


def test_the_initial_coupling_keeps_the_fixed_point_condition_and_gives_every_coxa_the_same():
    unit = random_init(1, 1, generator(2), target_omega=TARGET_OMEGA)
    legs = legs_of(unit, inits=2, seed=3)
    coupling = initial_coupling(legs, fraction=0.9)
    body = merge_legs(leg_copies(legs), coupling, keep_beta=True)  # raises if beta had no room
    assert torch.allclose(coupling.sum(-1), coupling.sum(-1)[:, :1].expand(-1, len(LEGS)))
    with torch.no_grad():
        margins = fixed_point_margins(body.params(), body.config)
    assert (margins.oscillation > 0).all() and (margins.stationary > 0).all()


def test_the_leg_copies_move_in_step_and_stay_copies_while_the_body_trains(target):
    unit = random_init(1, 1, generator(0), target_omega=TARGET_OMEGA)
    body = body_of(legs_of(unit, inits=1))
    fit(body, target, PhaseConfig(inits=1, iterations=3, lr=0.01, window_periods=0.5), QUIET, "body",
        tie=tie_leg_copies)
    with torch.no_grad():
        p = body.params()
        blocks = [p.w[0, 3 * l:3 * l + 3, 3 * l:3 * l + 3] for l in range(len(LEGS))]
        states = body.trajectory(body.initial_state(), 2 * STEPS_PER_PERIOD)[0].reshape(-1, 4, len(LEGS), 3)
    assert all(torch.equal(block, blocks[0]) for block in blocks)
    c = p.c[0].reshape(2, len(LEGS), 3)
    assert torch.equal(c, c[:, :1].expand_as(c))
    coxa = p.w[0].sum(-1)[0::3]  # each coxa's row sum: its leg's and the other coxae's
    assert torch.allclose(coxa, coxa[:1].expand_as(coxa))
    assert (states - states[:, :, :1]).abs().max() < 1e-3  # the six legs in step (up to rounding)


def test_structural_zeros_stay_zero_after_training(target):
    unit = random_init(1, 1, generator(0), target_omega=TARGET_OMEGA)
    body = body_of(legs_of(unit, inits=1))
    fit(body, target, PhaseConfig(inits=1, iterations=3, lr=0.01, window_periods=0.5), QUIET, "body")
    with torch.no_grad():
        p = body.params()
    assert torch.equal(p.w[0] != 0, body.coupling_mask.bool())  # coxa-to-coxa and within legs only
    assert torch.equal(p.w_out[0] != 0, body.output_mask)  # block-diagonal per leg
    assert (p.w_out[0][~body.output_mask] == 0).all()


def test_measured_period_of_a_unit_scaled_to_the_gait_frequency():
    unit = random_init(2, 1, generator(6), target_omega=TARGET_OMEGA)
    period = measured_period(unit, first_period=2.0, periods=4.0)
    # the frequency estimate is Matsuoka's linearization: close, not exact, for one unit
    assert torch.all((period / PERIOD - 1).abs() < 0.2)


# --- the command -------------------------------------------------------------------------------


def test_cmd_train_refuses_a_missing_dataset_or_grid_and_a_bad_out_directory(tmp_path, dataset):
    from hexbot.cli.train import cmd_train

    def args(**kw):
        base = dict(dataset=tmp_path / "missing.npz", grid=None, out=tmp_path / "m.pt", seed=0, figures=None,
                    quiet=True)
        return argparse.Namespace(**{**base, **kw})

    with pytest.raises(HexbotError, match="no such dataset"):
        cmd_train(args())
    with pytest.raises(HexbotError, match="no such directory"):
        cmd_train(args(out=tmp_path / "nowhere" / "m.pt"))
    with pytest.raises(HexbotError, match="--figures"):
        cmd_train(args(figures=tmp_path / "nowhere"))
    dataset.save(tmp_path / "ik.npz")
    with pytest.raises(HexbotError, match="no such command grid file"):
        cmd_train(args(dataset=tmp_path / "ik.npz", grid=tmp_path / "grid.npz"))
    with pytest.raises(HexbotError, match="not a hexbot command grid"):
        cmd_train(args(dataset=tmp_path / "ik.npz", grid=tmp_path / "ik.npz"))  # a dataset, not a grid


# --- the shipped model -------------------------------------------------------------------------


def test_the_shipped_model_does_what_its_training_report_claims():
    """Loaded as the robot loads it, at three held-out commands of its report (the first, a middle
    one and the worst) and its worst held-out lift (the IK gait's swings lower, on the stride
    limit), run 10 periods: the early-window RMSE the report claims, within target."""
    model = load_cpg(DEFAULT_MODEL, ROBOT)
    report = json.loads(model.training_report)
    (command,) = [phase for phase in report["phases"] if phase["name"] == "command"]
    held_out = command["evaluation"]["held_out"]["commands"]
    picked = [held_out[0], held_out[len(held_out) // 2], max(held_out, key=lambda c: c["rmse"])]
    lift = max(command["evaluation"]["lifts"]["commands"], key=lambda c: c["rmse"])
    scale = model.command_scale[0].double().numpy()
    twists = [np.array(c["command"]) * scale for c in picked]
    lower = model.lower[0].double().numpy()
    upper = lower + model.span[0].double().numpy()
    signals = list(record_at(ROBOT, [Command(*twist) for twist in twists], lower, upper))
    share = lift["command"][3]
    picked.append(lift)
    twists.append(np.array(lift["command"][:3]) * scale)
    signals.append(record_at(ROBOT, [Command(*twists[-1])], lower, upper, IkParams(step_height=IkParams().step_height * share))[0])
    limit = report["targets"]["command.rmse"]["limit"]
    assert report["targets"]["command.rmse"]["met"] and limit <= 0.05 and share < 0.7
    for claimed, twist, signal in zip(picked, twists, signals):
        given = list(twist) + ([share] if claimed is lift else [])
        step, state = policy_step(model, torch.tensor([given], dtype=torch.float32))
        (e,) = evaluate(free_run(step, state, 10, model.step.n_units), PeriodicTarget.from_signals(signal), ((5.0, 10.0),),
                        ROBOT.joint_names)
        assert e.windows[0].rmse == pytest.approx(claimed["windows"][0]["rmse"], abs=1e-3)
        assert e.windows[0].rmse <= limit and abs(e.frequency_error) <= report["targets"]["command.frequency_error"]["limit"]
    assert model.warmup_steps >= 5 * STEPS_PER_PERIOD  # the transient the evaluation skips


def test_walking_a_trained_model_needs_nothing_of_the_training_package():
    """hexbot.gaits runs a model; hexbot.training only makes one (the robot need not import it)."""
    code = ("import sys; from hexbot.gaits import make_gait; from hexbot.robot import load_robot; "
            "robot = load_robot()\n"
            "for adaptive in (False, True):\n"
            "    gait = make_gait('cpg', robot, adaptive=adaptive); gait.start(gait.default_command)\n"
            "    gait.step(0.02, gait.default_command)\n"
            "print(sorted(m for m in sys.modules if m.startswith('hexbot.training')))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


def test_the_body_kept_meets_every_target_and_keeps_every_unit_in_the_rhythm():
    from hexbot.training.evaluation import Evaluation, WindowFit
    from hexbot.training.selection import best
    from hexbot.training.settings import TARGETS, UNIT_LOCK

    def body(rmse, spread):
        return Evaluation(periods=150.0, windows=(WindowFit(5, 10, rmse, 0.0), WindowFit(145, 150, rmse, 0.0)),
                          frequency_error=0.0, amplitude_drift=0.0, unit_period_spread=spread,
                          tripod_phase=0.5, target_tripod_phase=0.5)

    free_unit, in_step, missed = body(0.02, 0.1), body(0.05, 0.0), body(0.09, 0.0)
    assert TARGETS["body"]["unit_period_spread"] == TARGETS["legs"]["unit_period_spread"] == UNIT_LOCK
    assert best([free_unit, in_step, missed], TARGETS["body"]) == 1
    assert best([missed, free_unit]) == 1  # without limits: the lowest RMSE
    # a unit running free is a missed target like any other: 10 times its limit is further off
    # than an RMSE 1.1 times its own
    assert best([free_unit, missed], TARGETS["body"]) == 1
    assert best([free_unit, body(0.02, math.inf)], TARGETS["body"]) == 0  # a unit at rest is worst


def test_check_targets_requires_every_unit_of_the_leg_and_the_body_in_the_rhythm():
    from hexbot.training.pipeline import check_targets
    from hexbot.training.reports import PhaseReport

    def phase(name, evaluation):
        return PhaseReport(name, 1.0, 1, 1, 0.1, 0.05, 0, evaluation)

    unit = {"rmse": 0.01, "frequency_error": 0.001, "amplitude_drift": 0.001}
    legs = {"leg_rmse": [0.04] * 6, "legs": [{"unit_period_spread": 0.1}] * 6}
    body = {"windows": [{"rmse": 0.04}, {"rmse": 0.05}], "frequency_error": 0.001, "amplitude_drift": 0.01,
            "tripod_phase_error": 0.0, "unit_period_spread": 0.002}
    targets = check_targets([phase("unit", unit), phase("legs", legs), phase("body", body)], 100.0)
    missed = sorted(name for name, t in targets.items() if not t["met"])
    assert missed == ["legs.unit_period_spread"]
    assert targets["body.unit_period_spread"] == {"value": 0.002, "limit": 0.01, "met": True}


def test_a_leg_network_whose_own_coupling_leaves_no_room_is_not_merged(target):
    from hexbot.training.phases import coupling_room, initial_coupling, leg_copies, train_body

    unit = random_init(1, 1, generator(0), target_omega=TARGET_OMEGA)
    legs = legs_of(unit, inits=3)
    with torch.no_grad():
        legs.beta_hat[1] = -10.0  # beta at the bound of the leg's own coupling: no room above it
    room = coupling_room(legs)
    assert room[1] < 0 < room[0] and room[2] > 0
    femur_tibia = random_init(1, 3, generator(2), n_out=3 * len(LEGS))
    with torch.no_grad():  # the coxa barely coupled, beta at the bound of the femur-tibia pair:
        femur_tibia.w_hat[0] = -10.0  # that row alone exceeds what 18 units allow
        femur_tibia.w_hat[0, 1, 2] = 0.0
        femur_tibia.beta_hat[0] = -10.0
    assert coupling_room(femur_tibia)[0] < 0
    with pytest.raises(ValueError):
        merge_legs(leg_copies(femur_tibia), initial_coupling(femur_tibia, 0.1), keep_beta=True)
    config = TrainConfig(body=PhaseConfig(inits=1, iterations=0, lr=0.0003), eval_windows=SHORT,
                         refit_periods=(1.0, 2.0), refit_windows=((1.0, 2.0),))
    body, report = train_body(legs, target, config, QUIET)  # merging member 1 would raise
    assert report.inits == 2 and report.kept in (0, 2)
    assert body.batch == 1 and body.n_units == 18
