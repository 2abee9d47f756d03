"""The CPG network: the normalization layer's guarantee, masks, batches, dynamics, export, helpers."""

from __future__ import annotations

import dataclasses
import io
import math

import numpy as np
import pytest
import torch

from hexbot.gaits.cpg import (DT, PERIOD, STEPS_PER_PERIOD, TARGET_OMEGA, CPGConfig, CPGNetwork, InitDistribution,
                              UnitParams, fixed_point_margins, fixed_points, frequency_estimate, frequency_penalty,
                              initial_state, max_coupling, merge_legs, oscillation_period, random_init,
                              refit_readout, smooth_max)

from cpg_helpers import generator, one_thread  # noqa: F401  (one_thread: autouse fixture)

LEGS = 6
COXA_PAIRS = ((0, 1), (1, 2), (3, 4), (4, 5), (0, 3), (1, 4), (2, 5))


def run(net: CPGNetwork, periods: float, dt: float = DT) -> torch.Tensor:
    """States (B, T, 4N) after every Euler step for `periods` gait periods from the initial state."""
    with torch.no_grad():
        return net.trajectory(net.initial_state(), int(round(periods * PERIOD / dt)))


def measured_periods(states: torch.Tensor, n_units: int, dt: float = DT) -> np.ndarray:
    """The period of u_e - u_f of unit 0 over the second half of each run (B,)."""
    tail = states[:, states.shape[1] // 2:]
    return np.array([oscillation_period((x[:, 0] - x[:, n_units]).numpy(), dt) for x in tail])


def shared_legs(seed: int, batch: int = 1) -> list[CPGNetwork]:
    """Six random 3-unit legs sharing the first leg's unit parameters, as phase (b) leaves them."""
    legs = [random_init(batch, 3, generator(seed + k), target_omega=TARGET_OMEGA) for k in range(LEGS)]
    with torch.no_grad():
        for leg in legs[1:]:
            for hat, first in zip(leg.unit_parameters(), legs[0].unit_parameters()):
                hat.copy_(first)
    return legs


def coxa_coupling(weight: float) -> torch.Tensor:
    coupling = torch.zeros(LEGS, LEGS)
    for a, b in COXA_PAIRS:
        coupling[a, b] = coupling[b, a] = weight
    return coupling


# --- the normalization layer ----------------------------------------------------------------------


@pytest.mark.parametrize("n_units", [1, 2, 3, 6, 18])
def test_the_log_sum_exp_bound_meets_both_conditions_for_any_random_hats(n_units):
    for init in (InitDistribution(), InitDistribution.standard()):
        net = random_init(500, n_units, generator(n_units), init=init)
        margins = fixed_point_margins(net.params(), net.config)
        assert (margins.oscillation > 0).all()
        assert (margins.stationary > 0).all()


@pytest.mark.parametrize("n_units", [1, 2, 3])
def test_a_normalized_network_has_no_stable_fixed_point(n_units):
    """Enumerate every fixed point (all 4^N regions) of many random networks: none is stable."""
    net = random_init(60, n_units, generator(10 + n_units), init=InitDistribution.standard())
    params = net.params()
    for member in range(net.batch):
        points = fixed_points(params, member)
        assert points, "a network always has its all-active fixed point"
        assert not any(point.stable for point in points)


def test_raw_networks_settle_on_the_stable_fixed_points_the_enumeration_finds():
    """Without the layer most random networks stop; where they stop is a stable fixed point."""
    net = random_init(32, 3, generator(4), config=CPGConfig(parametrization="raw"),
                      init=InitDistribution.standard()).double()
    with torch.no_grad():
        final = net.trajectory(net.initial_state(), 2000, stride=3)[:, -1].numpy()  # 160 time units
    params = net.params()
    stopped = 0
    for member in range(net.batch):
        stable = [point.state for point in fixed_points(params, member) if point.stable]
        at_rest = [np.abs(final[member] - state).max() < 1e-6 for state in stable]
        stopped += any(at_rest)
    assert stopped >= 16  # measured: 25 of these 32 end at one of their stable fixed points (29 have one)


def test_smooth_maxima_bracket_the_true_max():
    x = torch.randn(1000, 18, generator=generator(0), dtype=torch.float64) * 2
    true_max = x.amax(-1)
    for k in (1.0, 10.0):
        upper, average = smooth_max(x, "logsumexp", k), smooth_max(x, "softmax", k)
        # (k x)/k can round one ulp below x where one entry dominates: hence the 1e-12
        assert (upper >= true_max - 1e-12).all() and (upper <= true_max + math.log(18) / k).all()
        assert (average <= true_max).all()
        if k == 1.0:  # strictly below whenever the entries differ (at k = 10 one entry can dominate)
            assert (average < true_max).all()


def paper_counterexample(smoothmax: str) -> CPGNetwork:
    """Units 0 and 1 coupled, unit 2 alone: row sums (1, 1, 0), so softmax . x = 0.84 < max = 1.

    Unit 0's extensor and unit 1's flexor get the largest tonic input, the others the smallest,
    and beta_hat is small, so beta sits just where w* puts it.
    """
    mask = torch.zeros(3, 3)
    mask[0, 1] = mask[1, 0] = 1
    net = CPGNetwork(3, 3, 1, CPGConfig(smoothmax=smoothmax, sharpness=1.0), coupling_mask=mask)
    with torch.no_grad():
        net.tr_hat.fill_(math.log(0.5))
        net.beta_hat.fill_(-6.0)
        net.c_hat.copy_(torch.tensor([[[10.0, -10.0, 0.0], [-10.0, 10.0, 0.0]]]))
    return net


def test_the_papers_smoothmax_can_let_units_stop():
    paper = paper_counterexample("softmax")
    params = paper.params()
    assert paper.w_star(params.w).item() == pytest.approx(2 * math.e / (2 * math.e + 1), abs=1e-6)  # < 1
    assert fixed_point_margins(params, paper.config).stationary.item() < 0
    moving = run(paper, 10)[0, -2 * STEPS_PER_PERIOD:, :6]
    ptp = (moving.amax(0) - moving.amin(0)).reshape(2, 3)
    assert (ptp[:, :2] < 1e-6).all(), "units 0 and 1 stop: one-sided, each holding the other down"
    assert (ptp[:, 2] > 0.1).all(), "unit 2, uncoupled, still oscillates"

    # The same hats through the log-sum-exp bound: every unit oscillates.
    bound = paper_counterexample("logsumexp")
    assert fixed_point_margins(bound.params(), bound.config).stationary.item() > 0
    moving = run(bound, 10)[0, -2 * STEPS_PER_PERIOD:, :6]
    assert ((moving.amax(0) - moving.amin(0)) > 0.1).all()


def test_load_unit_params_inverts_the_layer_and_refuses_what_it_cannot_express():
    net = random_init(3, 3, generator(1))
    target = random_init(3, 3, generator(2)).unit_params()
    net.load_unit_params(target)
    for got, want in zip(net.unit_params(), target):
        torch.testing.assert_close(got, want)
    ta, tr, w_fe, beta = target
    with pytest.raises(ValueError, match="w_fe must exceed"):
        net.load_unit_params(UnitParams(ta, tr, 1 + tr / ta - 0.01, beta))
    with pytest.raises(ValueError, match="beta is too small"):
        net.load_unit_params(UnitParams(ta, tr, w_fe, w_fe - 1.0))


def test_config_rejects_unknown_choices():
    with pytest.raises(ValueError, match="parametrization"):
        CPGConfig(parametrization="free")
    with pytest.raises(ValueError, match="smoothmax"):
        CPGConfig(smoothmax="max")
    with pytest.raises(ValueError, match="c_min"):
        CPGConfig(c_min=2.0, c_max=1.0)


# --- masks and batches ----------------------------------------------------------------------------


def test_structural_zeros_stay_zero_through_training():
    legs = shared_legs(0)
    body = merge_legs(legs, coxa_coupling(0.05))
    with torch.no_grad():  # make the never-read hats large: they must still not leak through
        body.w_hat.add_(5.0 * ~body.coupling_upper)
        body.w_out.add_(5.0 * ~body.output_mask)
    optimizer = torch.optim.RMSprop(body.parameters(), lr=0.01)
    target = torch.rand(1, 40, 18, generator=generator(1))
    for _ in range(2):
        optimizer.zero_grad()
        outputs, _ = body.rollout(body.initial_state(), 40, stride=3)
        ((outputs - target) ** 2).mean().backward()
        assert (body.w_hat.grad[0][~body.coupling_upper] == 0).all()
        assert (body.w_out.grad[0][~body.output_mask] == 0).all()
        optimizer.step()
    params = body.params()
    allowed = body.coupling_mask.bool()
    assert (params.w[0][~allowed] == 0).all()
    assert (params.w[0][allowed] > 0).all()
    assert torch.equal(params.w, params.w.transpose(1, 2))
    assert (params.w_out[0][~body.output_mask] == 0).all()


def test_batch_members_are_independent():
    net = random_init(3, 3, generator(2), target_omega=TARGET_OMEGA)
    before, _ = net.rollout(net.initial_state(), 200)
    with torch.no_grad():
        for param in net.parameters():
            param[1] += 0.3  # change member 1 only
    after, _ = net.rollout(net.initial_state(), 200)
    assert torch.equal(before[0], after[0]) and torch.equal(before[2], after[2])
    assert not torch.allclose(before[1], after[1])

    after[0].pow(2).mean().backward()  # a loss on member 0 trains member 0 only
    for param in net.parameters():
        assert (param.grad[1:] == 0).all()
        assert param.grad[0].abs().sum() > 0


def test_select_copies_the_chosen_members():
    net = random_init(4, 3, generator(3))
    outputs, _ = net.rollout(net.initial_state(), 50)
    chosen = net.select([3, 1])
    picked, _ = chosen.rollout(chosen.initial_state(), 50)
    assert chosen.batch == 2
    assert torch.equal(picked, outputs[[3, 1]])
    assert net.select(2).batch == 1


# --- dynamics -------------------------------------------------------------------------------------


def test_initial_state_is_the_papers_restart_state():
    state = initial_state(2, 3)
    assert state.shape == (2, 12)
    assert torch.equal(state[0], torch.tensor([0.1] * 3 + [-0.1] * 3 + [0.0] * 6))


def test_rollout_shapes_and_strides():
    net = random_init(2, 3, generator(4), n_out=5)
    state = net.initial_state()
    outputs, final = net.rollout(state, 7, stride=3)
    assert outputs.shape == (2, 7, 5) and final.shape == (2, 12)
    stepped = state
    for _ in range(21):
        stepped, y = net.step(stepped)
    torch.testing.assert_close(final, stepped)
    torch.testing.assert_close(outputs[:, -1], y)
    assert net.trajectory(state, 7, stride=3).shape == (2, 7, 12)


def test_a_normalized_unit_settles_on_a_non_constant_cycle():
    net = random_init(8, 1, generator(5), target_omega=TARGET_OMEGA)
    outputs, _ = net.rollout(net.initial_state(), 15 * STEPS_PER_PERIOD)
    outputs = outputs[..., 0].detach()
    for y in outputs:
        tail = y[-4 * STEPS_PER_PERIOD:]
        assert tail.max() - tail.min() > 0.05  # moving
        period = oscillation_period(tail, DT)
        assert 0.8 * PERIOD < period < 1.25 * PERIOD
        lag = round(period / DT)  # and repeating: one period later it is where it was
        scale = tail.max() - tail.min()
        assert (tail[lag:] - tail[:-lag]).abs().max() < 0.03 * scale


def test_the_frequency_estimate_against_the_measured_frequency_of_one_unit():
    """Matsuoka's estimate linearizes the unit: close near the oscillation threshold, off by
    tens of percent for sharply relaxing units. Measured over 200 default draws: median error
    2.8 %, 95th percentile 9 %, largest 28 %; with w_fe_hat = -2 (just above threshold): median
    0.4 %, largest 3.6 %."""
    net = random_init(64, 1, generator(6), target_omega=TARGET_OMEGA).double()
    error = 2 * math.pi / measured_periods(run(net, 16), 1) / net.omega().detach().numpy() - 1
    assert np.median(np.abs(error)) < 0.05
    assert np.abs(error).max() < 0.35

    with torch.no_grad():
        net.w_fe_hat.fill_(-2.0)
    net.scale_time(net.omega() / TARGET_OMEGA)
    error = 2 * math.pi / measured_periods(run(net, 16), 1) / TARGET_OMEGA - 1
    assert np.median(np.abs(error)) < 0.01 and np.abs(error).max() < 0.05


def test_scale_time_scales_the_measured_period_exactly():
    net = random_init(4, 3, generator(7), target_omega=TARGET_OMEGA).double()
    periods = measured_periods(run(net, 10), 3)
    net.scale_time(2.0)
    slower = measured_periods(run(net, 20), 3)
    np.testing.assert_allclose(slower, 2 * periods, rtol=0.01)  # Euler's error halves; the rest is exact


def test_the_integration_step_is_fine_enough():
    """The period at DT against DT/8: the step's bias on the frequency (see the module docstring)."""
    net = random_init(24, 1, generator(8), target_omega=TARGET_OMEGA).double()
    coarse = measured_periods(run(net, 6), 1)
    net.config = dataclasses.replace(net.config, dt=DT / 8)
    fine = measured_periods(run(net, 6, DT / 8), 1, DT / 8)
    assert np.abs(coarse / fine - 1).max() < 0.015


def test_frequency_penalty_is_switched_off_below_its_threshold():
    omega = torch.tensor([0.5, 0.51, 0.6, 0.3])
    torch.testing.assert_close(frequency_penalty(omega, 0.5, 0.05), torch.tensor([0.0, 0.0, 0.1, 0.2]))
    unit = random_init(2, 1, generator(9)).unit_params()
    torch.testing.assert_close(frequency_estimate(*unit),
                               torch.sqrt(((unit.tr + unit.ta) * unit.beta - unit.tr * unit.w_fe)
                                          / (unit.tr * unit.w_fe)) / unit.ta)


def test_gradients_reach_every_hat():
    net = random_init(2, 3, generator(10), target_omega=TARGET_OMEGA)
    outputs, _ = net.rollout(net.initial_state(), 100, stride=3)
    (outputs.pow(2).mean() + frequency_penalty(net.omega(), 0.3, 0.0).sum()).backward()
    for name, param in net.named_parameters():
        assert torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, name


# --- legs, body, readout --------------------------------------------------------------------------


def test_merge_legs_builds_the_block_structure():
    legs = shared_legs(1)
    body = merge_legs(legs, coxa_coupling(0.05))
    assert (body.n_units, body.n_out) == (18, 18)
    coxae = [3 * leg for leg in range(LEGS)]
    expected = torch.zeros(18, 18)
    for leg in range(LEGS):
        expected[3 * leg:3 * leg + 3, 3 * leg:3 * leg + 3] = 1 - torch.eye(3)
    for a, b in COXA_PAIRS:
        expected[coxae[a], coxae[b]] = expected[coxae[b], coxae[a]] = 1
    assert torch.equal(body.coupling_mask, expected)
    params = body.params()
    for a, b in COXA_PAIRS:
        assert params.w[0, coxae[a], coxae[b]].item() == pytest.approx(0.05)
    for leg, net in enumerate(legs):
        units, joints = slice(3 * leg, 3 * leg + 3), slice(3 * leg, 3 * leg + 3)
        torch.testing.assert_close(params.w[0, units, units], net.params().w[0])
        torch.testing.assert_close(params.w_out[0, joints, units], net.params().w_out[0, :, :3])
        torch.testing.assert_close(params.w_out[0, joints, 18 + 3 * leg:18 + 3 * leg + 3], net.params().w_out[0, :, 3:])
        torch.testing.assert_close(params.c[0, :, units], net.params().c[0])
    rows, cols = torch.nonzero(body.output_mask[:, :18], as_tuple=True)
    assert torch.equal(rows // 3, cols // 3)  # W_out block-diagonal per leg, for u_e ...
    assert torch.equal(body.output_mask[:, :18], body.output_mask[:, 18:])  # ... and u_f alike
    beta = max(leg.unit_params().beta.item() for leg in legs)
    for got, want in zip(body.unit_params(), legs[0].unit_params()._replace(beta=torch.tensor([beta]))):
        torch.testing.assert_close(got, want)


def test_uncoupled_merged_legs_move_exactly_as_the_legs():
    """Legs with the same coupling (hence beta) and different tonic inputs and readouts: with no
    coxa coupling the body is the six legs side by side."""
    legs = shared_legs(2)
    with torch.no_grad():
        for leg in legs[1:]:
            leg.w_hat.copy_(legs[0].w_hat)
    body = merge_legs(legs, torch.zeros(LEGS, LEGS))
    together, _ = body.rollout(body.initial_state(), 300)
    apart = torch.cat([leg.rollout(leg.initial_state(), 300)[0] for leg in legs], dim=2)
    torch.testing.assert_close(together, apart, rtol=1e-5, atol=1e-6)


def test_merge_legs_refuses_what_would_break_the_legs():
    legs = shared_legs(3)
    room = max_coupling(legs[0].unit_params()._replace(beta=max(leg.unit_params().beta for leg in legs)),
                        legs[0].config, n_units=18)
    row = max(leg.coupling().sum(-1).amax().item() for leg in legs)
    merge_legs(legs, coxa_coupling(0.9 * (room.item() - row) / 3))  # within the room: accepted
    with pytest.raises(ValueError, match="beta is too small"):
        merge_legs(legs, coxa_coupling(1.5 * (room.item() - row + 0.5)))
    stronger = merge_legs(legs, coxa_coupling(1.0), keep_beta=False)  # beta rises instead
    assert fixed_point_margins(stronger.params(), stronger.config).stationary.item() > 0
    with torch.no_grad():
        legs[4].ta_hat.add_(0.1)
    with pytest.raises(ValueError, match="share their unit parameters"):
        merge_legs(legs, coxa_coupling(0.01))


def test_refit_readout_fits_a_target_by_least_squares_within_the_mask():
    legs = shared_legs(4, batch=2)
    body = merge_legs(legs, coxa_coupling(0.02))
    with torch.no_grad():
        states = body.trajectory(body.initial_state(), 300, stride=3)[:, 100:]
    # A target the readout can express exactly, from another readout within the same mask ...
    truth = body.select([0, 1])
    with torch.no_grad():
        truth.w_out.copy_(torch.randn(truth.w_out.shape, generator=generator(5)) * body.output_mask)
        truth.b_out.uniform_(0.2, 0.8, generator=generator(6))
        target = truth.output(states)
    before = (body.output(states) - target).pow(2).mean(dim=(1, 2)).sqrt()
    after = refit_readout(body, states, target)
    assert (after < 1e-4).all() and (before > 0.1).all()
    assert (body.w_out[~body.output_mask.expand_as(body.w_out)] == 0).all()
    torch.testing.assert_close(body.params().w_out, truth.params().w_out, rtol=1e-3, atol=1e-3)
    # ... and a sinusoid target it can only approximate: the refit is the best fit, never worse.
    times = torch.arange(states.shape[1]) * 3 * DT
    sine = 0.5 + 0.4 * torch.sin(times[:, None] / 2 + torch.arange(18) * 0.3)
    before = (body.output(states) - sine).pow(2).mean(dim=(1, 2)).sqrt()
    after = refit_readout(body, states, sine)
    assert (after < before).all()
    with torch.no_grad():
        body.w_out.add_(0.01 * body.output_mask)  # any change from the least-squares fit is worse
    assert ((body.output(states) - sine).pow(2).mean(dim=(1, 2)).sqrt() > after).all()


# --- export ---------------------------------------------------------------------------------------


# torch 2.13 marks torch.jit deprecated (in favour of torch.export); it still works, and a model
# file must load with torch.jit.load alone, without hexbot's Python code.
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_the_step_compiles_with_torchscript_and_computes_the_same():
    """Scripted and reloaded: the frozen step bit for bit; the training step up to rounding."""
    net = random_init(3, 3, generator(11), target_omega=TARGET_OMEGA)
    frozen = net.freeze()
    scripted = torch.jit.script(frozen)
    buffer = io.BytesIO()
    torch.jit.save(scripted, buffer)
    buffer.seek(0)
    loaded = torch.jit.load(buffer)
    train_state = eager_state = scripted_state = loaded_state = net.initial_state()
    with torch.no_grad():
        for _ in range(200):
            train_state, train_y = net.step(train_state)
            eager_state, eager_y = frozen(eager_state)
            scripted_state, scripted_y = scripted(scripted_state)
            loaded_state, loaded_y = loaded(loaded_state)
            assert torch.equal(eager_state, scripted_state) and torch.equal(eager_y, scripted_y)
            assert torch.equal(eager_state, loaded_state) and torch.equal(eager_y, loaded_y)
            torch.testing.assert_close(eager_state, train_state, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(eager_y, train_y, rtol=1e-5, atol=1e-5)
        fused_state, fused_y = loaded(net.initial_state(), 200)  # the 200 steps in one call
    assert torch.equal(fused_state, loaded_state) and torch.equal(fused_y, loaded_y)
    one = torch.jit.script(net.freeze(index=1))
    state, y = one(net.initial_state(1))
    assert state.shape == (1, 12) and y.shape == (1, 3)
