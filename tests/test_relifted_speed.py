"""The re-lifted prediction's fast paths (koopoc.mpc.prediction, its C kernel koopoc.mpc.kernel,
koopoc.koopman.network): the read-out folded into the network, its layers on their dense blocks,
the compiled C kernel and its numpy fallback give the reference's numbers (CasADi's lift and
Jacobians, step-by-step Python), and Koopman MPC the same inputs on every path. Tests that need
the kernel skip where no C compiler builds it; the fallback is tested by taking the compiler
away."""
import collections
import itertools
import os
import shutil

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import block_diag

import koopoc as kp
from koopoc.errors import KoopocError
from koopoc.koopman.ensemble import average
from koopoc.koopman.network import DenseLift, ReadOutLift, dense_blocks
from koopoc.mpc import casadi_algebra, fallback, kernel, prediction
from koopoc.mpc.prediction import NetworkReliftedPrediction, ReliftedPrediction, tracked_rollout
from koopoc.mpc.sqp import _least_squares

ATOL = 1e-10


def _network(rng, activation="elu", widths=(12, 10), n_out=6, x_mean=None, x_std=None):
    """A random state-inclusive lift of a 4-state plant that sees states 1 and 3 and the angle 2
    through its sin and cos (as the cart-pole's lifts do)."""
    sizes = [4, *widths, n_out]
    weights = [rng.normal(scale=1.0 / np.sqrt(a), size=(b, a)) for a, b in zip(sizes[:-1], sizes[1:])]
    biases = [rng.normal(scale=0.3, size=b) for b in sizes[1:]]
    x_mean = rng.normal(scale=0.2, size=4) if x_mean is None else x_mean
    x_std = rng.uniform(0.5, 3.0, size=4) if x_std is None else x_std
    return DenseLift(weights, biases, activation, x_mean, x_std, [1, 3], [2], True)


def _model(network, rng, nu=1, bilinear=True, dt=0.05):
    """A lifted model on ``network`` with random, mildly contracting A, B and N."""
    k, nx = network.k, network.nx
    A = rng.normal(size=(k, k))
    A *= 0.9 / max(abs(np.linalg.eigvals(A)))
    B, C = rng.normal(scale=0.3, size=(k, nu)), np.hstack([np.diag(network.x_std), np.zeros((nx, k - nx))])
    N = rng.normal(scale=0.05, size=(nu, k, k)) if bilinear else None
    y = ca.SX.sym("y", k)
    decode = ca.Function("decode", [y], [ca.mtimes(ca.DM(C), y)])
    return kp.LiftedModel(network.function(), decode, A, B, C, dt=dt, N=N, angles=(2,), x_mean=network.x_mean,
                          x_std=network.x_std, lift_network=network)


def _without_network(model):
    return kp.LiftedModel(model.lift_function, model.decode_function, model.A, model.B, model.C, dt=model.dt,
                          N=model.N, angles=model.angles)


def _models():
    """A one-input and a two-input model for each activation, an average of two (block-diagonal
    later layers), and layers of widths above 32 (with the others, each of the C kernel's tiles
    and runs of rows)."""
    rng = np.random.default_rng(7)
    out = {f"{act}, nu={nu}": _model(_network(rng, act), rng, nu=nu) for act in ("elu", "relu", "tanh")
           for nu in (1, 2)}
    scaling = dict(x_mean=np.zeros(4), x_std=np.array([0.6, 0.6, 2.4, 4.8]))
    out["average of two"] = average([_model(_network(rng, **scaling), rng), _model(_network(rng, **scaling), rng)])
    out["linear"] = _model(_network(rng), rng, bilinear=False)
    other = np.random.default_rng(8)        # layers the numpy fallback runs block by block, or none hidden
    out["average, unequal widths"] = average([_model(_network(other, widths=(8, 6), **scaling), other),
                                              _model(_network(other, **scaling), other)])
    out["one layer"] = _model(_network(other, widths=()), other)
    out["odd widths"] = _model(_network(other, widths=(46, 53)), other)    # with the others, each kernel tile and run
    return out


MODELS = _models()
needs_kernel = pytest.mark.skipif(kernel.kernel_library()[0] is None,
                                  reason=f"the C kernel does not build here: {kernel.kernel_library()[1]}")


def _plan(model, n=12, seed=3):
    rng = np.random.default_rng(seed)
    return np.array([0.2, -0.3, 2.5, 1.0]), rng.uniform(-1.5, 1.5, (n, model.nu))


def test_dense_blocks_cover_every_nonzero_and_find_a_stack_s_diagonal():
    rng = np.random.default_rng(0)
    stacked = block_diag(rng.normal(size=(3, 2)), rng.normal(size=(4, 5)), rng.normal(size=(2, 2)))
    assert dense_blocks(stacked) == [(0, 3, 0, 2), (3, 4, 2, 5), (7, 2, 7, 2)]
    dense = rng.normal(size=(5, 4))
    assert dense_blocks(dense) == [(0, 5, 0, 4)]
    assert dense_blocks(np.zeros((3, 2))) == [(0, 3, 0, 0)]
    overlapping = np.array([[1.0, 0, 0], [0, 0, 0], [0, 2, 0], [0, 3, 4], [0, 0, 0]])
    for W in (stacked, dense, overlapping, np.eye(4)):
        rebuilt = np.zeros_like(W)
        for r0, nr, c0, nc in dense_blocks(W):
            rebuilt[r0:r0 + nr, c0:c0 + nc] = W[r0:r0 + nr, c0:c0 + nc]
        np.testing.assert_array_equal(rebuilt, W)


@pytest.mark.parametrize("name", ["elu, nu=2", "tanh, nu=1", "average of two"])
def test_the_read_out_lift_is_s_times_the_lift_and_its_jacobian(name):
    model = MODELS[name]
    network, rng = model.lift_network, np.random.default_rng(1)
    S = rng.normal(size=(6, network.k))
    readout = ReadOutLift(network, S)
    X = rng.uniform(-3, 3, size=(9, 4))
    Y, J = network.jacobian(X)
    z, dz = readout.jacobian(X)
    np.testing.assert_allclose(z, Y @ S.T, rtol=0, atol=ATOL)
    np.testing.assert_allclose(dz, S @ J, rtol=0, atol=ATOL)
    np.testing.assert_allclose(readout.value(X), Y @ S.T, rtol=0, atol=ATOL)
    np.testing.assert_allclose(readout.value_one(X[4]), S @ Y[4], rtol=0, atol=ATOL)
    if name == "average of two":       # the stacked network's later layers run on their blocks
        assert [len(layer.blocks) for layer in readout.layers] == [1, 2, 1]
        assert readout.layers[1].stacked is not None
    assert readout.tangent_states == [1, 2, 3]


def test_a_read_out_of_a_lift_without_the_state_folds_s_into_the_last_layer():
    rng = np.random.default_rng(2)
    full = _network(rng)
    phi_only = DenseLift(full.weights, full.biases, full.activation, full.x_mean, full.x_std, [1, 3], [2], False)
    S = rng.normal(size=(3, phi_only.k))
    X = rng.uniform(-2, 2, size=(5, 4))
    Y, J = phi_only.jacobian(X)
    z, dz = ReadOutLift(phi_only, S).jacobian(X)
    np.testing.assert_allclose(z, Y @ S.T, rtol=0, atol=ATOL)
    np.testing.assert_allclose(dz, S @ J, rtol=0, atol=ATOL)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_the_numpy_prediction_equals_casadi_s(name):
    model = MODELS[name]
    fast, reference = NetworkReliftedPrediction(model, compiled=False), ReliftedPrediction(model, 12)
    assert not fast.compiled
    _check_against_reference(fast, reference, model)


@needs_kernel
@pytest.mark.parametrize("name", sorted(MODELS))
def test_the_compiled_prediction_equals_casadi_s(name):
    model = MODELS[name]
    fast, reference = NetworkReliftedPrediction(model, compiled=True), ReliftedPrediction(model, 12)
    assert fast.compiled
    _check_against_reference(fast, reference, model)


@needs_kernel
@pytest.mark.parametrize("name", sorted(MODELS))
def test_the_compiled_jacobians_hold_over_a_horizon_past_the_layers_width(name):
    """The kernel's slope buffer is one value per horizon step (and input), not one per layer
    unit: a re-lifted MPC at horizons above ~64 wrote past it and crashed (found at N = 80 on the
    mountain car)."""
    model = MODELS[name]
    fast, reference = NetworkReliftedPrediction(model, compiled=True), ReliftedPrediction(model, 150)
    x0, U = _plan(model, n=150, seed=5)
    U = 0.2 * U                                     # a bounded 150-step plan
    X = reference.rollout(x0, U)
    assert np.all(np.isfinite(X))
    for (A_f, B_f), (A_r, B_r) in zip(fast.jacobians_along(X, U), reference.jacobians_along(X, U)):
        np.testing.assert_allclose(A_f, A_r, rtol=0, atol=ATOL)
        np.testing.assert_allclose(B_f, B_r, rtol=0, atol=ATOL)


def _check_against_reference(fast, reference, model):
    x0, U = _plan(model)
    X = reference.rollout(x0, U)
    np.testing.assert_allclose(fast.rollout(x0, U), X, rtol=0, atol=ATOL)
    np.testing.assert_allclose(fast.step(x0, U[0]), X[1], rtol=0, atol=ATOL)
    for (A_f, B_f), (A_r, B_r) in zip(fast.jacobians_along(X, U), reference.jacobians_along(X, U)):
        np.testing.assert_allclose(A_f, A_r, rtol=0, atol=ATOL)
        np.testing.assert_allclose(B_f, B_r, rtol=0, atol=ATOL)
    rng = np.random.default_rng(4)
    gains, targets = rng.normal(scale=0.5, size=(len(U), model.nu, 4)), X[1:] + rng.normal(scale=0.05, size=X[1:].shape)
    u_min, u_max, u_prev = np.full(model.nu, -1.0), np.full(model.nu, 1.2), np.full(model.nu, 0.3)
    for du_max in (None, np.full(model.nu, 0.4)):       # clipped to the bounds, and to the rate limit
        tracked, X_t = fast.tracked_rollout(x0, U, gains, targets, u_min, u_max, du_max, u_prev)
        tracked_ref, X_ref = tracked_rollout(reference.step, x0, U, gains, targets, u_min, u_max, du_max, u_prev)
        np.testing.assert_allclose(tracked, tracked_ref, rtol=0, atol=ATOL)
        np.testing.assert_allclose(X_t, X_ref, rtol=0, atol=ATOL)
        assert np.all(tracked >= u_min) and np.all(tracked <= u_max)
        rates = np.abs(np.diff(np.vstack([u_prev, tracked]), axis=0))
        if du_max is None:      # the clipping was exercised: some inputs on their bounds, or rates at the limit
            assert np.any(tracked == u_max) or np.any(tracked == u_min)
        else:
            assert np.all(rates <= du_max + 1e-12) and np.any(rates >= du_max - 1e-12)


@needs_kernel
def test_the_compiled_rollout_overflows_to_non_finite_states_as_numpy_does():
    model = MODELS["tanh, nu=1"]
    huge = kp.LiftedModel(model.lift_function, model.decode_function, model.A * 1e80, model.B, model.C,
                          dt=model.dt, N=model.N, angles=model.angles, lift_network=model.lift_network)
    x0, U = _plan(model, n=8)
    with np.errstate(over="ignore", invalid="ignore"):
        compiled = NetworkReliftedPrediction(huge, compiled=True).rollout(x0, U)
        numpy = NetworkReliftedPrediction(huge, compiled=False).rollout(x0, U)
    assert not np.all(np.isfinite(compiled)) and not np.all(np.isfinite(numpy))
    np.testing.assert_array_equal(np.isfinite(compiled), np.isfinite(numpy))


def _mpc(model, horizon=10):
    return kp.KoopmanMPC(model, horizon, Q=[10.0, 1.0, 10.0, 1.0], R=0.01 * np.eye(model.nu),
                         u_min=np.full(model.nu, -0.5), u_max=np.full(model.nu, 0.5),
                         du_max=np.full(model.nu, 0.3), x_min=[-0.3, -np.inf, -np.inf, -np.inf],
                         x_max=[0.3, np.inf, np.inf, np.inf], prediction="relifted", sqp_iterations=2)


@pytest.mark.parametrize("name", ["elu, nu=1", "relu, nu=2", "average of two"])
def test_koopman_mpc_gives_the_same_inputs_on_the_compiled_numpy_and_casadi_paths(name, monkeypatch):
    """Ten closed-loop steps on the model's own re-lifted step, the cart's bound and the rate limit
    in play: every path's input the reference path's (CasADi's lift and Jacobians) to 1e-7."""
    monkeypatch.delenv("KOOPOC_COMPILE", raising=False)     # "compiled" wherever a compiler is found
    model = MODELS[name]
    reference = _mpc(_without_network(model))
    paths = {"compiled": _mpc(model)}
    monkeypatch.setenv("KOOPOC_COMPILE", "0")
    paths["numpy"] = _mpc(model)
    monkeypatch.delenv("KOOPOC_COMPILE")
    assert not paths["numpy"].engine.sqp.dynamics.compiled and paths["numpy"].engine.sqp.algebra == "CasADi"
    assert paths["compiled"].engine.sqp.dynamics.compiled == (kernel.kernel_library()[0] is not None)
    plant = ReliftedPrediction(model, 1)
    x, ref = np.array([0.25, 0.0, 2.6, 0.5]), np.tile([0.0, 0.0, np.pi, 0.0], (11, 1))
    bounded, u_last = 0, np.zeros(model.nu)
    for _ in range(10):
        u = reference(x, ref)
        assert reference.stats.success
        for controller in paths.values():
            np.testing.assert_allclose(controller(x, ref), u, rtol=0, atol=1e-7)
            assert controller.stats.success and controller.stats.iterations == reference.stats.iterations
        bounded += int(np.any(np.abs(u) >= 0.5 - 1e-9) or np.any(np.abs(u - u_last) >= 0.3 - 1e-9))
        x, u_last = plant.step(x, u), u
    assert bounded      # an input bound or the rate limit was active on some step


def test_without_a_compiler_the_prediction_runs_in_numpy_and_says_why(monkeypatch, caplog):
    monkeypatch.delenv("KOOPOC_COMPILE", raising=False)     # the compiler's absence, not the variable, says why
    model = MODELS["elu, nu=1"]
    monkeypatch.setattr(kernel, "_library", None)       # build again, with no compiler to be found
    monkeypatch.setenv("CC", "koopoc-no-such-compiler")
    before = sum(prediction.COMPILE_FALLBACKS.values())
    with caplog.at_level("WARNING", logger="koopoc.mpc.prediction"):
        fast = NetworkReliftedPrediction(model)
    assert not fast.compiled and fast.kernel is None
    reason = kernel.kernel_library()[1]
    assert "no C compiler" in reason and "koopoc-no-such-compiler" in reason
    assert reason in caplog.text
    assert sum(prediction.COMPILE_FALLBACKS.values()) == before + 1 and prediction.COMPILE_FALLBACKS[reason] >= 1
    _check_against_reference(fast, ReliftedPrediction(model, 12), model)
    with pytest.raises(KoopocError, match="did not build"):
        NetworkReliftedPrediction(model, compiled=True)


def test_a_compiler_that_fails_is_a_fallback_with_its_message(monkeypatch):
    false = __import__("shutil").which("false")
    if false is None:
        pytest.skip("no 'false' program to stand in for a failing compiler")
    monkeypatch.setattr(kernel, "_library", None)
    monkeypatch.delenv("KOOPOC_COMPILE", raising=False)
    monkeypatch.setenv("CC", false)
    library, reason = kernel.kernel_library()
    assert library is None and "failed" in reason
    monkeypatch.setenv("KOOPOC_COMPILE", "0")
    assert kernel.kernel_library() == (None, "turned off by KOOPOC_COMPILE=0")


def test_numpy_prediction_refuses_an_unknown_compiled_option():
    with pytest.raises(KoopocError, match="compiled"):
        NetworkReliftedPrediction(MODELS["elu, nu=1"], compiled="yes")


def test_least_squares_is_numpy_s_minimum_norm_solution():
    rng = np.random.default_rng(5)
    b = rng.normal(size=(1, 4))
    for S in (np.array([[2.5]]), np.array([[-1e-300]]), np.array([[0.0]])):
        np.testing.assert_allclose(_least_squares(S, b), np.linalg.lstsq(S, b, rcond=None)[0], rtol=1e-14, atol=0)
    singular = np.array([[1.0, 2.0], [2.0, 4.0]])
    b2 = rng.normal(size=(2, 4))
    np.testing.assert_allclose(_least_squares(singular, b2), np.linalg.lstsq(singular, b2, rcond=None)[0],
                               rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("route", ["C", "CasADi"])
@pytest.mark.parametrize("nu", [1, 2])
def test_the_condensing_and_riccati_recursion_in_c_and_in_casadi_equal_numpy_s(route, nu, monkeypatch):
    """The sequence of QPs' sensitivities and warm-start gains, in the C kernel and, without it, in
    CasADi, against its numpy code (SMALL_STATE = 0)."""
    from koopoc.mpc.sqp import SequentialQP

    if route == "C" and kernel.kernel_library()[0] is None:
        pytest.skip(f"the C kernel does not build here: {kernel.kernel_library()[1]}")
    if route == "CasADi":
        monkeypatch.setenv("KOOPOC_COMPILE", "0")
    rng = np.random.default_rng(11)
    N, k = 9, 4
    A, B = rng.normal(scale=0.6, size=(N, k, k)), rng.normal(size=(N, k, nu))
    weights = np.stack([np.diag(rng.uniform(0.5, 2.0, k)) for _ in range(N)])

    class Fixed:            # dynamics whose linearisation along any plan is (A, B)
        k, C = 4, np.eye(4)

        def __init__(self):
            self.nu = nu

        def jacobians_along(self, Y, U):
            return list(zip(A, B))

    def sqp():
        return SequentialQP(Fixed(), N, np.eye(k), weights, (), 0.1 * np.eye(nu), None, np.full(nu, -1.0),
                            np.full(nu, 1.0), None, np.array([], dtype=int), np.full(k, -np.inf),
                            np.full(k, np.inf), True, 1e4, "daqp", {})
    fast = sqp()
    assert fast.algebra == route
    M = fast.sensitivities(np.zeros((N + 1, k)), np.zeros((N, nu)))
    K = fast.feedback_gains()
    monkeypatch.setattr(kernel, "SMALL_STATE", 0)      # the numpy route
    reference = sqp()
    assert reference.algebra == "numpy"
    np.testing.assert_allclose(M, reference.sensitivities(np.zeros((N + 1, k)), np.zeros((N, nu))), rtol=0,
                               atol=1e-12)
    for K_c, K_r in zip(K, reference.feedback_gains()):
        np.testing.assert_allclose(K_c, K_r, rtol=0, atol=1e-10)


@needs_kernel
def test_the_compiled_riccati_recursion_leaves_a_semi_definite_problem_to_least_squares():
    N, k = 4, 4
    A, B = np.tile(np.eye(k), (N, 1, 1)), np.zeros((N, k, 1))       # R + B'PB = 0 with R = 0
    assert kernel.riccati_gains(A, B, np.tile(np.eye(k), (N, 1, 1)), np.zeros((1, 1))) is None
    assert kernel.riccati_gains(A, B + 1.0, np.tile(np.eye(k), (N, 1, 1)), np.zeros((1, 1))) is not None


class _Integrator:
    """y+ = y + u, one state and one input: its linearisation along any plan is exact."""
    k, nu, C = 1, 1, np.eye(1)

    def rollout(self, y0, U):
        return np.concatenate([y0, y0[0] + np.cumsum(U[:, 0])])[:, None]

    def jacobians_along(self, Y, U):
        return [(np.eye(1), np.eye(1))] * len(U)


@pytest.mark.parametrize("rate_limit", [None, 0.05])
def test_the_early_slack_qp_is_taken_exactly_where_the_soft_qp_needs_no_later_slack(rate_limit):
    """An integrator 0.25 past its bound, pulled further out by its reference (at every step, or
    at the first after the early ones alone), |u| <= 0.1: the first two steps cannot meet the
    bound, and the later ones can where the slack weight outweighs the pull. Over a sweep of slack
    weights, past the upper and the lower bound, the QP with slacks on the first three steps alone
    gives a step exactly where the soft QP (solved in full) has no slack after them, and that step
    is the soft QP's."""
    from koopoc.mpc.sqp import EARLY_SOFT_STEPS, SequentialQP

    N, used = 8, collections.Counter()
    du_max = None if rate_limit is None else np.full(1, rate_limit)

    def sqp(bounds, slack_weight):
        return SequentialQP(_Integrator(), N, np.eye(1), np.ones((N, 1, 1)), (), 0.01 * np.eye(1), None,
                            np.full(1, -0.1), np.full(1, 0.1), du_max, np.array([0]), *bounds, True, slack_weight,
                            "daqp", {})
    pull_at_first_later_step = np.zeros((N, 1))
    pull_at_first_later_step[EARLY_SOFT_STEPS] = 1.0
    for side, pull, slack_weight in itertools.product((1.0, -1.0), (np.ones((N, 1)), pull_at_first_later_step),
                                                      np.geomspace(0.5, 200.0, 30)):
        bounds = (np.array([-10.0]), np.array([0.0])) if side > 0 else (np.array([0.0]), np.array([10.0]))
        fast, full = sqp(bounds, slack_weight), sqp(bounds, slack_weight)
        full._free = full._hard = full._early = None
        fast._try_free = fast._try_hard = False         # straight to the early QP
        solve_early, early = fast._solve_early, []
        fast._solve_early = lambda *a: early.append(solve_early(*a)[0]) or (early[-1], {"success": True})
        args = (np.array([0.25 * side]), np.zeros((N, 1)), side * pull, np.zeros((N, 1)), np.zeros(1))
        U_full, _ = full.iterate(*args)
        later_slacks = full._full._res[0][N + EARLY_SOFT_STEPS:2 * N]
        U_fast, _ = fast.iterate(*args)
        taken = early[0] is not None
        assert taken == (not np.any(later_slacks > 1e-9)), (side, slack_weight, later_slacks)
        np.testing.assert_allclose(U_fast, U_full, rtol=0, atol=1e-9)
        used["taken" if taken else "refused"] += 1
    assert used["taken"] and used["refused"], used      # the sweep crosses the weight the later rows need


@pytest.mark.parametrize("state_constraints, slack_weight, du_max, cart_bounds, speed_bound",
                         [("soft", 1e4, None, (-0.6, 0.6), np.inf), ("soft", 10.0, None, (-0.6, 0.6), np.inf),
                          ("soft", 10.0, 0.1, (-0.6, 0.6), np.inf), ("hard", 1e4, None, (-0.6, 0.6), np.inf),
                          ("soft", 1e4, None, (-2.0, -0.6), np.inf), ("soft", 1e4, None, (-0.6, 0.6), 0.5),
                          ("soft", 10.0, 0.1, (-0.6, 0.6), 0.5)])
def test_the_smaller_qps_are_taken_only_where_they_give_the_full_qp_s_solution(state_constraints, slack_weight,
                                                                                du_max, cart_bounds, speed_bound):
    """Where the QP without the state rows keeps them all, its step is the full QP's; with soft
    constraints, where the QP with hard state rows is feasible and no multiplier exceeds the
    slack weight, its step is too, and so is the step of the QP with slacks on the first steps'
    rows alone where no later row's multiplier exceeds it; elsewhere the full QP is solved. Against a controller that
    always solves the full QP, over steps where the cart's bound binds, where the start lies past
    it (the slacks needed) and where no bound binds, also with the speed bounded too (two
    constrained states); at a low slack weight the hard QP's multipliers exceed it, and with a
    rate limit its rate rows bind."""
    model = MODELS["elu, nu=1"]
    settings = dict(Q=[10.0, 1.0, 10.0, 1.0], R=0.01, u_min=-0.5, u_max=0.5,
                    x_min=[cart_bounds[0], -speed_bound, -np.inf, -np.inf],
                    x_max=[cart_bounds[1], speed_bound, np.inf, np.inf], prediction="relifted", sqp_iterations=2,
                    state_constraints=state_constraints, slack_weight=slack_weight, du_max=du_max)
    fast, always_full = kp.KoopmanMPC(model, 10, **settings), kp.KoopmanMPC(model, 10, **settings)
    always_full.engine.sqp._free = always_full.engine.sqp._hard = always_full.engine.sqp._early = None
    assert (fast.engine.sqp._hard is None) == (fast.engine.sqp._early is None) == (state_constraints == "hard")
    used = collections.Counter()
    sqp = fast.engine.sqp
    solve_full = sqp._full.solve

    def solved(qp):         # the last solve succeeded (a solve that raised has no stats)
        try:
            return qp._buffer.stats().get("success", False)
        except RuntimeError:
            return False

    def counted(name):
        solve = getattr(sqp, f"_solve_{name}")

        def smaller(*args):
            step, stats = solve(*args)
            used[name] += step is not None        # a step taken from the smaller QP
            used[f"{name} refused"] += step is None
            if name == "early" and step is not None:    # a step from a plan whose first states lie past a bound
                lo, hi = (b[:sqp._n_early] for b in args[:2])
                used["early, first steps past the lower bound"] += bool(np.any(lo > 0))
                used["early, first steps past the upper bound"] += bool(np.any(hi < 0))
            if name != "free" and step is None and solved(getattr(sqp, f"_{name}")):
                used[f"{name} refused for its multipliers"] += 1
            return step, stats
        setattr(sqp, f"_solve_{name}", smaller)

    def full():
        used["full"] += 1
        return solve_full()
    for name in ("free", "hard", "early"):
        counted(name)
    sqp._full.solve = full
    plant, applied = ReliftedPrediction(model, 1), []
    for x, target in (([0.0, 0.0, 2.6, 0.5], 0.0), ([0.3, 0.0, np.pi, 0.0], 0.6), ([0.9, 1.0, np.pi, 0.0], 0.6)):
        x, ref = np.array(x), np.tile([target, 0.0, np.pi, 0.0], (11, 1))
        for _ in range(12):
            u = always_full(x, ref)
            np.testing.assert_allclose(fast(x, ref), u, rtol=0, atol=1e-9)
            assert fast.stats.success == always_full.stats.success
            x = plant.step(x, u)
            applied.append(u[0])
    if du_max is not None:                      # the rate rows bound some applied step
        assert np.max(np.abs(np.diff(applied))) == pytest.approx(du_max, abs=1e-9)
    if state_constraints == "hard":
        assert used["free"] and used["full"] and not used["hard"] and not used["early"]
    elif cart_bounds[1] < 0:        # no rest meets the bound: the later rows need slacks too, but not at first
        assert used["early, first steps past the upper bound"] and used["early refused"] and used["full"]
    elif slack_weight < 1e3:        # the binding rows' multipliers exceed it: the soft QP solved instead
        assert used["hard refused for its multipliers"] and used["early refused for its multipliers"]
    else:
        assert used["free"] and used["hard"] and used["early, first steps past the lower bound"]


@pytest.mark.parametrize("route", ["C", "CasADi"])
@pytest.mark.parametrize("case", ["state output, soft", "lifted output, rate weight, hard"])
def test_the_compiled_and_the_casadi_cost_equal_numpy_s(case, route, monkeypatch):
    """SequentialQP's nonlinear cost in C and, without the kernel, in CasADi, against its numpy
    code: wrapped angles, the input, rate and soft-constraint terms, an output other than the
    identity, a rollout that overflowed."""
    from koopoc.mpc.sqp import SequentialQP

    if route == "C" and kernel.kernel_library()[0] is None:
        pytest.skip(f"the C kernel does not build here: {kernel.kernel_library()[1]}")
    if route == "CasADi":
        monkeypatch.setenv("KOOPOC_COMPILE", "0")
    rng = np.random.default_rng(13)
    N, k, nu = 7, 5, 2
    output = np.eye(k)[:4] if case.startswith("lifted") else np.eye(k)
    nz = output.shape[0]
    weights = np.stack([np.diag(rng.uniform(0.5, 2.0, nz)) for _ in range(N)])
    R, R_delta = np.diag([0.1, 0.2]), (np.diag([0.3, 0.05]) if "rate" in case else None)

    class Dynamics:
        C = np.eye(k)

        def __init__(self):
            self.k, self.nu = k, nu

    sqp = SequentialQP(Dynamics(), N, output, weights, (2,), R, R_delta, np.full(nu, -1.0), np.full(nu, 1.0), None,
                       np.array([0, 3]), np.array([-0.2, 0, 0, -1.0, 0]), np.array([0.3, 0, 0, 0.5, 0]),
                       "hard" not in case, 1e3, "daqp", {})
    assert isinstance(sqp._compiled_cost, kernel.CompiledCost if route == "C" else casadi_algebra.CasadiCost)
    Y, U = rng.normal(scale=2.0, size=(N + 1, k)), rng.normal(size=(N, nu))
    reference, u_reference, u_prev = rng.normal(size=(N, nz)), rng.normal(size=(N, nu)), rng.normal(size=nu)
    expected = sqp._numpy_cost(Y, U, reference, u_reference, u_prev)
    assert sqp._cost(Y, U, reference, u_reference, u_prev) == pytest.approx(expected, rel=1e-13)
    Y[3, 1] = np.inf
    assert sqp._cost(Y, U, reference, u_reference, u_prev) == np.inf == sqp._numpy_cost(Y, U, reference,
                                                                                        u_reference, u_prev)


@needs_kernel
@pytest.mark.parametrize("nu", [1, 2])
def test_the_compiled_gauss_newton_terms_equal_numpy_s(nu):
    """H = R2 + 2 sum G_t' W_t G_t and g = 2 sum G_t' W_t e_t in C, into a column-major view of
    a larger QP's Hessian, against numpy; causal G (zero for the inputs after t), as condensing
    makes it."""
    rng = np.random.default_rng(17)
    N, nz = 6, 3
    n = N * nu
    G = rng.normal(size=(N, nz, n))
    for t in range(N):
        G[t, :, (t + 1) * nu:] = 0.0
    W = np.stack([(lambda a: a @ a.T)(rng.normal(size=(nz, nz))) for _ in range(N)])
    e, R2 = rng.normal(size=(N, nz)), np.diag(rng.uniform(0.1, 1.0, n))
    side = n + 2                    # the QP's Hessian has the slacks' rows and columns too
    H, g = np.full(side * side, np.nan).reshape(side, side, order="F"), np.full(side, np.nan)
    assert kernel.gauss_newton_terms(G, W, e, nu, R2, H, g)
    WG = W @ G
    np.testing.assert_allclose(H[:n, :n], R2 + 2 * G.reshape(-1, n).T @ WG.reshape(-1, n), rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(g[:n], 2 * WG.reshape(-1, n).T @ e.ravel(), rtol=1e-13, atol=1e-12)
    assert np.all(np.isnan(H[n:, :])) and np.all(np.isnan(H[:, n:])) and np.all(np.isnan(g[n:]))   # nothing else


@needs_kernel
def test_the_kernel_built_portable_gives_the_vectorised_kernel_s_numbers(tmp_path):
    """The kernel's code for compilers without GCC's vector types (KOOPOC_PORTABLE defined, the
    arrays' loops of the row tiles and runs) against the vectorised build, on every test model:
    rollouts, tracked rollouts and Jacobians (each entry adds in the same order on both)."""
    from koopoc.mpc.kernel import Kernel

    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    portable, reason, _ = kernel._compile_in(cc, str(tmp_path), defines=("KOOPOC_PORTABLE",))
    assert portable is not None, reason
    for name, model in MODELS.items():
        fast = NetworkReliftedPrediction(model)
        ours = Kernel(portable, fast.readout, fast.CB)
        x0, U = _plan(model)
        gains = np.random.default_rng(3).normal(scale=0.5, size=(len(U), model.nu, 4))
        X = fast.rollout(x0, U)
        np.testing.assert_allclose(ours.rollout(x0, U), X, rtol=0, atol=1e-12, err_msg=name)
        bounds = (np.full(model.nu, -1.0), np.full(model.nu, 1.0), None, np.zeros(model.nu))
        for a, b in zip(ours.tracked(x0, U, gains, X[1:], *bounds), fast.tracked_rollout(x0, U, gains, X[1:], *bounds)):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg=name)
        for a, b in zip(ours.jacobians(X, U), fast.jacobian_arrays(X, U)):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg=name)


# -- the fallback without a C compiler (koopoc.mpc.fallback) ---------------------------------------
def test_the_numpy_fallback_runs_each_kind_of_layer():
    """Dense layers, a stacked ensemble's equal diagonal blocks (one batched product), unequal
    blocks (one product each) and a network without a hidden layer: each kind the fallback runs
    is among the models that every test above checks against the reference."""
    kinds = {name: [layer[0] for layer in NetworkReliftedPrediction(model, compiled=False).fallback._layers]
             for name, model in MODELS.items()}
    assert kinds["elu, nu=1"] == ["dense", "dense", "dense"]
    assert kinds["average of two"] == ["dense", "stacked", "dense"]
    assert kinds["average, unequal widths"] == ["dense", "blocks", "dense"]
    assert kinds["one layer"] == ["dense"]


def _wrongly_shaped_calls(model):
    """(what is wrong, a call of a prediction with that argument misshaped): each one a shape
    numpy would broadcast into the fallback's buffers (a (1, 4) state, a scalar bound)."""
    x0, U = _plan(model, n=5)
    nu, X = model.nu, np.zeros((6, 4))
    gains, targets, bounds = np.zeros((5, nu, 4)), np.zeros((5, 4)), (np.full(nu, -1.0), np.full(nu, 1.0))

    def tracked(**change):
        args = dict(x0=x0, U=U, gains=gains, targets=targets, u_min=bounds[0], u_max=bounds[1], du_max=None,
                    u_prev=np.zeros(nu))
        args.update(change)
        return lambda p: p.tracked_rollout(**args)
    return [
        ("x0: expected shape (4,), got (1, 4)", lambda p: p.rollout(x0[None], U)),
        ("x0: expected shape (4,), got (3,)", lambda p: p.rollout(x0[:3], U)),
        ("x0: expected shape (4,), got (1, 4)", lambda p: p.step(x0[None], U[0])),
        (f"U: expected shape (5, {nu}), got (5,)", lambda p: p.rollout(x0, U[:, 0])),
        ("x0: expected shape (4,), got (1, 4)", tracked(x0=x0[None])),
        (f"gains: expected shape (5, {nu}, 4), got (5, {nu}, 3)", tracked(gains=gains[:, :, :3])),
        ("targets: expected shape (5, 4), got (4, 4)", tracked(targets=targets[:4])),
        (f"u_min: expected shape ({nu},), got ()", tracked(u_min=-1.0)),
        (f"du_max: expected shape ({nu},), got ()", tracked(du_max=0.5)),
        (f"u_prev: expected shape ({nu},), got (1, {nu})", tracked(u_prev=np.zeros((1, nu)))),
        ("X: expected shape (5, 4), got (5, 3)", lambda p: p.jacobian_arrays(X[:, :3], U)),
        ("X: expected shape (5, 4), got (4, 4)", lambda p: p.jacobian_arrays(X[:4], U)),
    ]


@pytest.mark.parametrize("route", ["numpy", pytest.param("compiled", marks=needs_kernel)])
def test_a_wrongly_shaped_argument_is_refused_on_both_paths_alike(route):
    """The C kernel copies each argument into a buffer of its shape and refuses any other; the
    fallback refuses the same shapes with the same message, where numpy would broadcast them."""
    model = MODELS["elu, nu=2"]
    fast = NetworkReliftedPrediction(model, compiled=route == "compiled")
    assert fast.compiled == (route == "compiled")
    for message, call in _wrongly_shaped_calls(model):
        with pytest.raises(kp.errors.ArgumentError) as raised:
            call(fast)
        assert str(raised.value) == message


@pytest.mark.parametrize("name", ["elu, nu=2", "tanh, nu=1", "average of two", "average, unequal widths"])
def test_the_numpy_jacobians_hold_over_a_long_horizon(name):
    model = MODELS[name]
    fast, reference = NetworkReliftedPrediction(model, compiled=False), ReliftedPrediction(model, 150)
    x0, U = _plan(model, n=150, seed=5)
    U = 0.2 * U
    X = reference.rollout(x0, U)
    assert np.all(np.isfinite(X))
    np.testing.assert_allclose(fast.rollout(x0, U), X, rtol=0, atol=ATOL)
    for (A_f, B_f), (A_r, B_r) in zip(fast.jacobians_along(X, U), reference.jacobians_along(X, U)):
        np.testing.assert_allclose(A_f, A_r, rtol=0, atol=ATOL)
        np.testing.assert_allclose(B_f, B_r, rtol=0, atol=ATOL)


def test_the_numpy_rollout_overflows_to_non_finite_states_without_an_error():
    """An overflowing state reaches the angle's sin and cos as inf (math.sin raises on it): the
    rollout and the tracked rollout go on non-finite, as the C kernel's do."""
    model = MODELS["tanh, nu=1"]
    huge = kp.LiftedModel(model.lift_function, model.decode_function, model.A * 1e80, model.B, model.C,
                          dt=model.dt, N=model.N, angles=model.angles, lift_network=model.lift_network)
    fast = NetworkReliftedPrediction(huge, compiled=False)
    x0, U = _plan(model, n=8)
    with np.errstate(over="ignore", invalid="ignore"):
        X = fast.rollout(x0, U)
        tracked, X_t = fast.tracked_rollout(x0, U, np.zeros((8, 1, 4)), X[1:], np.full(1, -1.0), np.full(1, 1.0),
                                            None, np.zeros(1))
    assert np.isfinite(X[1]).all() and not np.isfinite(X).all() and not np.isfinite(X_t).all()


def test_the_casadi_riccati_recursion_leaves_a_semi_definite_problem_to_least_squares():
    N, k = 4, 4
    A, B, Q = np.tile(np.eye(k), (N, 1, 1)), np.zeros((N, k, 1)), np.tile(np.eye(k), (N, 1, 1))
    assert casadi_algebra.riccati_gains(A, B, Q, np.zeros((1, 1))) is None      # R + B'PB = 0
    assert casadi_algebra.riccati_gains(A, B + 1.0, Q, np.zeros((1, 1))) is not None


@needs_kernel
def test_a_controller_built_without_the_kernel_stays_on_its_fallback(monkeypatch):
    """Where the small algebra runs is chosen when the controller is built: one built under
    KOOPOC_COMPILE=0 keeps CasADi's routines after the variable is gone, and the compiled
    controller keeps C's."""
    model = MODELS["elu, nu=1"]
    monkeypatch.setenv("KOOPOC_COMPILE", "0")
    without = _mpc(model)
    monkeypatch.delenv("KOOPOC_COMPILE")
    with_kernel = _mpc(model)
    calls = []
    for name in ("condense", "riccati_gains"):
        counted = (lambda f, n: lambda *a: calls.append(n) or f(*a))(getattr(casadi_algebra, name), name)
        monkeypatch.setattr(casadi_algebra, name, counted)
    x, ref = np.array([0.25, 0.0, 2.6, 0.5]), np.tile([0.0, 0.0, np.pi, 0.0], (11, 1))
    for _ in range(2):
        np.testing.assert_allclose(without(x, ref), with_kernel(x, ref), rtol=0, atol=1e-7)
    assert without.engine.sqp.algebra == "CasADi" and with_kernel.engine.sqp.algebra == "C"
    assert isinstance(without.engine.sqp._compiled_cost, casadi_algebra.CasadiCost)
    assert isinstance(with_kernel.engine.sqp._compiled_cost, kernel.CompiledCost)
    assert {"condense", "riccati_gains"} <= set(calls)
    n_calls = len(calls)
    with_kernel(x, ref)
    assert len(calls) == n_calls        # the compiled controller called none of them


@pytest.mark.parametrize("name", ["elu, nu=2", "relu, nu=1", "tanh, nu=1", "average, unequal widths", "one layer"])
def test_the_numpy_jacobians_along_its_own_rollouts_reuse_them_and_stay_right(name, monkeypatch):
    """Along one of its last rollouts (plain or tracked) the fallback pushes only the tangents,
    with that rollout's activations; along a plan whose record is gone, the whole batch: the
    reference's Jacobians either way."""
    model = MODELS[name]
    fast, reference = NetworkReliftedPrediction(model, compiled=False), ReliftedPrediction(model, 12)
    numpy_kernel, routes = fast.fallback, []
    for route in ("_tangents_along", "_full_batch"):
        monkeypatch.setattr(numpy_kernel, route, (lambda f, r: lambda *a: routes.append(r) or f(*a))(
            getattr(numpy_kernel, route), route))
    x0, U = _plan(model)
    rng = np.random.default_rng(6)
    gains = rng.normal(scale=0.5, size=(len(U), model.nu, 4))

    def check(X, route):
        del routes[:]
        for (A_f, B_f), (A_r, B_r) in zip(fast.jacobians_along(X, U), reference.jacobians_along(X, U)):
            np.testing.assert_allclose(A_f, A_r, rtol=0, atol=ATOL)
            np.testing.assert_allclose(B_f, B_r, rtol=0, atol=ATOL)
        assert routes == [route]
    X = fast.rollout(x0, U)
    X_t = fast.tracked_rollout(x0, U, gains, X[1:], np.full(model.nu, -1.0), np.full(model.nu, 1.2), None,
                               np.zeros(model.nu))[1]
    check(X, "_tangents_along")
    check(X_t, "_tangents_along")
    for i in range(fallback.RECORDS):       # X's record is overwritten
        fast.rollout(x0, 0.5 * U + 0.1 * i)
    check(X, "_full_batch")


def test_the_casadi_condensing_and_riccati_recursion_leave_large_problems_to_numpy():
    """Past ``CONDENSE_MAX`` and ``RICCATI_MAX_STATES`` numpy's loops are the faster: None, and
    the sequence of QPs runs its own code."""
    k = casadi_algebra.RICCATI_MAX_STATES + 1
    N = casadi_algebra.CONDENSE_MAX // (k * k) + 1
    A, B = np.zeros((N, k, k)), np.zeros((N, k, 1))
    assert casadi_algebra.condense(A, B) is None
    assert casadi_algebra.riccati_gains(A, B + 1.0, np.tile(np.eye(k), (N, 1, 1)), np.eye(1)) is None
    assert casadi_algebra.condense(A[:1, :2, :2], B[:1, :2]) is not None


def test_a_copy_of_the_numpy_fallback_rolls_out_on_its_own_buffers():
    """The fallback's step function holds only what it reads (weights, zeros); a deep copy of
    the prediction writes into the copy's buffers, and the original's rollouts stay its own."""
    import copy

    model = MODELS["average of two"]
    fast = NetworkReliftedPrediction(model, compiled=False)
    x0, U = _plan(model)
    X = fast.rollout(x0, U)
    twin = copy.deepcopy(fast)
    for scale in np.linspace(0.2, 0.9, fallback.RECORDS + 2):     # past the records made before the copy
        np.testing.assert_array_equal(twin.rollout(x0, scale * U), fast.rollout(x0, scale * U))
    np.testing.assert_array_equal(twin.rollout(x0, U), X)
    assert not np.shares_memory(twin.fallback._g, fast.fallback._g)


@needs_kernel
def test_the_kernel_builds_under_the_cache_where_the_temporary_folder_cannot_load_it(monkeypatch, tmp_path):
    """A /tmp mounted noexec: the library compiles there but does not load; the build tries a
    private folder under koopoc's cache, loads from it, and leaves no folder behind."""
    import ctypes

    real, tried = ctypes.CDLL, []

    def noexec_tmp(path, *args, **kwargs):
        tried.append(path)
        if not str(path).startswith(str(tmp_path)):
            raise OSError(f"{path}: failed to map segment from shared object")
        return real(path, *args, **kwargs)

    monkeypatch.setenv("KOOPOC_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(kernel.ctypes, "CDLL", noexec_tmp)
    library, reason = kernel._build_library()
    assert library is not None and reason == "" and len(tried) == 2
    assert not str(tried[0]).startswith(str(tmp_path)) and str(tried[1]).startswith(str(tmp_path / "cache"))
    assert list((tmp_path / "cache").iterdir()) == []         # the private folder removed once loaded
    monkeypatch.setattr(kernel.ctypes, "CDLL", lambda path, *a, **k: (_ for _ in ()).throw(OSError("noexec")))
    library, reason = kernel._build_library()
    assert library is None and reason.count("did not load") == 2
