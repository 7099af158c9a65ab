"""The bilinear input form y+ = A y + B u + sum_i u_i N_i y: models (LiftedModel, EDMD, DeepKoopman,
refit), their files and analysis, and Koopman MPC's sequence of QPs on them."""
import casadi as ca
import numpy as np
import pytest

import koopoc as kp
from koopoc.errors import KoopocError
from koopoc.koopman.evaluate import one_step_mse
from koopoc.mpc.base import shift_one_step

A = np.array([[1.0, 0.1], [0.0, 0.98]])
B = np.array([[0.0], [0.1]])
N = np.array([[[0.0, 0.0], [0.3, -0.2]]])


UNSTABLE = np.array([[1.1, 0.1], [0.0, 1.05]])             # open-loop unstable: a replayed plan diverges


def _identity_model(N=N, A=A, **kw):
    x = ca.SX.sym("x", 2)
    f = ca.Function("f", [x], [x])
    return kp.LiftedModel(f, f, A, B, np.eye(2), dt=0.1, N=N, **kw)


def _bilinear_data(n=6, T=60, seed=0):
    rng = np.random.default_rng(seed)
    U = rng.uniform(-1, 1, size=(n, T, 1))
    X = np.zeros((n, T + 1, 2))
    X[:, 0] = rng.normal(size=(n, 2))
    for t in range(T):
        X[:, t + 1] = X[:, t] @ A.T + U[:, t] @ B.T + U[:, t, :1] * (X[:, t] @ N[0].T)
    return kp.Trajectories(X, U, dt=0.1)


def test_lifted_model_rolls_the_bilinear_term_and_keeps_it_in_its_folder(tmp_path):
    model = _identity_model()
    x0, U = np.array([0.5, -0.2]), np.array([[1.0], [-0.5], [0.3]])
    x, expected = x0.copy(), [x0]
    for u in U:
        x = A @ x + B @ u + u[0] * (N[0] @ x)
        expected.append(x)
    assert np.allclose(model.predict(x0, U), expected, atol=1e-14)
    Jy, Ju = model.jacobians(x0, U[0])
    assert np.allclose(Jy, A + N[0]) and np.allclose(Ju[:, 0], B[:, 0] + N[0] @ x0)
    loaded = kp.load(model.save(tmp_path / "m"))
    assert loaded.bilinear and np.array_equal(loaded.N, N) and "bilinear=True" in repr(loaded)
    assert not kp.load(_identity_model(N=None).save(tmp_path / "lin")).bilinear
    with pytest.raises(KoopocError, match="N: expected shape"):
        _identity_model(N=np.zeros((1, 3, 3)))


def test_analysis_gives_the_spectrum_under_a_constant_input_and_refuses_single_ab_tools():
    model = _identity_model()
    assert np.allclose(np.sort(kp.analysis.eigenvalues(model, u=[1.0]).real), np.sort(np.linalg.eigvals(A + N[0]).real))
    assert np.allclose(np.sort(kp.analysis.eigenvalues(model).real), np.sort(np.linalg.eigvals(A).real))
    for tool in (kp.analysis.to_statespace, kp.analysis.controllability_rank):
        with pytest.raises(KoopocError, match="bilinear"):
            tool(model)
    with pytest.raises(KoopocError, match="bilinear"):
        kp.mpc.LiftedLQR(model, Q=1.0, R=1.0)


def test_bilinear_edmd_recovers_the_system_exactly():
    model = kp.EDMD(kp.dictionaries.Identity(), input_form="bilinear").fit(_bilinear_data())
    assert np.allclose(model.A, A, atol=1e-12) and np.allclose(model.B, B, atol=1e-12)
    assert np.allclose(model.N, N, atol=1e-12)
    linear = kp.EDMD(kp.dictionaries.Identity()).fit(_bilinear_data())
    assert linear.N is None and one_step_mse(linear, _bilinear_data(seed=1)) > 1e-4
    assert one_step_mse(model, _bilinear_data(seed=1)) < 1e-24


@pytest.mark.slow
def test_deep_bilinear_model_exports_exactly_and_its_refit_fits_at_least_as_well():
    data = kp.data.dubins_bezier(n_traj=4, n_points=60, seed=0)
    deep = kp.DeepKoopman(4, 2, num_real=2, num_complex_pairs=1, widths=(8,), input_form="bilinear").fit(data, epochs=2)
    x0, U = data.x[0, 0], data.u[0, :30]
    assert np.abs(deep.predict(x0, U) - deep.to_lifted().predict(x0, U)).max() < 1e-12
    linear = kp.DeepKoopman(4, 2, num_real=2, num_complex_pairs=1, widths=(8,)).fit(data, epochs=2)
    for eigen_form in (True, False):
        lin = linear.refit(data, keep_eigen_form=eigen_form, ridge=0)
        bil = linear.refit(data, keep_eigen_form=eigen_form, ridge=0, input_form="bilinear")
        assert bil.N is not None and lin.N is None and bil.config["input_form"] == "bilinear"
        # a superset of regressors on the same lift: the one-step fit cannot get worse
        assert one_step_mse(bil.to_lifted(), data) <= one_step_mse(lin.to_lifted(), data) * (1 + 1e-9)
        assert np.abs(bil.predict(x0, U) - bil.to_lifted().predict(x0, U)).max() < 1e-10
    assert linear.N is None                                                  # refit leaves the original alone


@pytest.mark.slow
def test_deep_bilinear_model_round_trips_through_its_folder(tmp_path):
    data = kp.data.dubins_bezier(n_traj=3, n_points=40, seed=0)
    deep = kp.DeepKoopman(4, 2, num_real=2, num_complex_pairs=1, widths=(8,), input_form="bilinear").fit(data, epochs=1)
    deep = deep.refit(data)
    folder = deep.save(tmp_path / "deep")
    again = kp.DeepKoopman.load(folder)
    assert again.config["input_form"] == "bilinear" and np.array_equal(again.N, deep.N)
    assert np.allclose(kp.load(folder).N, deep.N)


def _mpc(model, **kw):
    return kp.KoopmanMPC(model, 15, Q=[1.0, 0.1], R=0.01, u_min=-1, u_max=1, x_min=[-0.5, -np.inf],
                         x_max=[0.5, np.inf], **kw)


def test_sqp_on_a_bilinear_model_with_zero_n_is_the_linear_qp():
    x0, ref = np.array([-0.3, 0.2]), np.tile([0.4, 0.0], (16, 1))
    linear, zero_n = _mpc(_identity_model(N=None)), _mpc(_identity_model(N=np.zeros_like(N)))
    for _ in range(5):                       # a few closed-loop steps: warm starts and u_prev too
        u_lin, u_zero = linear(x0, ref), zero_n(x0, ref)
        assert np.allclose(u_lin, u_zero, atol=1e-6)
        assert zero_n.stats.iterations == 1 and zero_n.stats.success
        x0 = A @ x0 + B @ u_lin


@pytest.mark.parametrize("options", [{}, {"R_delta": 0.5, "du_max": 0.4}, {"state_constraints": "hard"},
                                     {"cost": "lifted"}])
def test_converged_sqp_matches_ipopt_on_the_nonlinear_problem(options):
    mpc = _mpc(_identity_model(), sqp_iterations=50, **options)
    x0, ref = np.array([-0.3, 0.2]), np.tile([0.4, 0.0], (16, 1))
    u_ipopt = mpc.solve_with_opti(x0, ref)
    u_sqp = mpc(x0, ref)
    assert mpc.stats.success and 1 < mpc.stats.iterations < 50          # stopped on convergence
    assert np.allclose(u_sqp, u_ipopt, atol=1e-6)
    x1 = A @ x0 + B @ u_sqp + u_sqp[0] * (N[0] @ x0)
    assert np.allclose(mpc.solve_with_opti(x1, ref), mpc(x1, ref), atol=1e-6)   # and from the warm start


def test_a_failed_sqp_step_is_counted_and_the_shifted_plan_applied():
    mpc = _mpc(_identity_model(), state_constraints="hard")
    ref = np.tile([0.4, 0.0], (16, 1))
    first = mpc(np.array([-0.3, 0.2]), ref)
    plan = mpc.plan.copy()
    u = mpc(np.array([5.0, 3.0]), ref)              # x far outside |x1| <= 0.5: hard bounds infeasible
    assert not mpc.stats.success and mpc.stats.iterations == 0
    assert np.allclose(u, plan[1]) and np.all(np.abs(first) <= 1)


def test_a_plan_along_which_the_model_overflows_is_a_failed_solve_not_a_nan_input():
    model = _identity_model(N=np.array([[[60.0, 0.0], [0.0, 60.0]]]))
    mpc = kp.KoopmanMPC(model, 200, Q=[1.0, 0.1], R=0.01, u_min=-1, u_max=1)
    mpc.engine.plan = np.ones((200, 1))                     # 61^200 overflows along this plan
    u = mpc(np.array([0.3, 0.2]), np.zeros(2))
    assert not mpc.stats.success and "non-finite" in mpc.stats.status
    assert np.allclose(u, 1.0)                        # the shifted previous plan, applied


def test_sqp_wraps_angle_errors_like_nmpc():
    x = ca.SX.sym("x", 1)
    f = ca.Function("f", [x], [x])
    model = kp.LiftedModel(f, f, [[1.0]], [[0.1]], [[1.0]], dt=0.1, N=np.zeros((1, 1, 1)), angles=(0,))
    mpc = kp.KoopmanMPC(model, 10, Q=1.0, R=1e-3, sqp_iterations=5)
    assert abs(mpc([0.0], np.full((11, 1), 2 * np.pi))[0]) < 1e-9         # 2 pi away is on target
    assert mpc([0.0], np.full((11, 1), 2 * np.pi + 0.5))[0] > 0            # the short way round
    assert mpc([0.0], np.full((11, 1), 2 * np.pi - 0.5))[0] < 0


A2 = np.array([[0.95, 0.1, 0.0], [0.0, 0.9, 0.1], [0.05, 0.0, 0.97]])
B2 = np.array([[0.1, 0.0], [0.0, 0.1], [0.05, 0.05]])
N2 = np.array([[[0.0, 0.2, 0.0], [0.1, 0.0, 0.0], [0.0, 0.0, -0.1]],
               [[0.0, 0.0, 0.1], [0.0, -0.2, 0.0], [0.1, 0.0, 0.0]]])


def _two_input_model():
    x = ca.SX.sym("x", 3)
    f = ca.Function("f", [x], [x])
    return kp.LiftedModel(f, f, A2, B2, np.eye(3), dt=0.1, N=N2)


def test_two_inputs_edmd_recovers_each_n_and_the_prediction_agrees():
    model = _two_input_model()
    rng = np.random.default_rng(3)
    X0, U = rng.normal(size=(8, 3)), rng.uniform(-1, 1, size=(8, 40, 2))
    X = model.predict(X0, U)
    fit = kp.EDMD(kp.dictionaries.Identity(), input_form="bilinear").fit(kp.Trajectories(X, U, dt=0.1))
    assert np.allclose(fit.N, N2, atol=1e-10) and np.allclose(fit.B, B2, atol=1e-10)


@pytest.mark.parametrize("options", [{}, {"cost": "lifted"}, {"R_delta": 0.2}])
def test_two_inputs_converged_sqp_matches_ipopt(options):
    mpc = kp.KoopmanMPC(_two_input_model(), 12, Q=[1.0, 1.0, 0.1], R=0.01, u_min=-1, u_max=1,
                        sqp_iterations=300, **options)
    x0, ref = np.array([0.5, -0.4, 0.3]), np.tile([-0.3, 0.4, 0.0], (13, 1))
    u_ipopt = mpc.solve_with_opti(x0, ref)
    u_sqp = mpc(x0, ref)
    assert mpc.stats.success and np.allclose(u_sqp, u_ipopt, atol=1e-5)


def test_dense_bilinear_refit_is_the_least_squares_fit_on_the_learned_lift():
    from koopoc.koopman.edmd import bilinear_terms, least_squares

    data = kp.data.dubins_bezier(n_traj=4, n_points=60, seed=0)
    deep = kp.DeepKoopman(4, 2, num_real=2, num_complex_pairs=1, widths=(8,)).fit(data, epochs=1)
    model = deep.refit(data, keep_eigen_form=False, ridge=0, input_form="bilinear").to_lifted()
    Y = np.concatenate([model.lift(x[:-1]) for x in data.x_list])
    Yn = np.concatenate([model.lift(x[1:]) for x in data.x_list])
    U = np.concatenate(data.u_list)
    W, _ = least_squares(np.hstack([Y, U, bilinear_terms(Y, U)]), Yn)    # physical units
    k = model.k
    assert np.allclose(model.A, W[:k].T, atol=1e-6) and np.allclose(model.B, W[k:k + 2].T, atol=1e-6)
    assert np.allclose(model.N[1], W[k + 2 + k:].T, atol=1e-6)


def test_sqp_feedback_gains_over_a_long_horizon_are_the_infinite_horizon_lqr():
    import control

    Q_N = np.diag([5.0, 2.0])
    mpc = kp.KoopmanMPC(_identity_model(N=np.zeros_like(N)), 300, Q=[1.0, 0.1], Q_terminal=Q_N, R=0.01)
    mpc(np.array([-0.3, 0.2]), np.zeros(2))
    K_lqr, _, _ = control.dlqr(A, B, np.diag([1.0, 0.1]), 0.01)
    K = mpc.engine.sqp.feedback_gains()
    assert np.allclose(K[0], -K_lqr, atol=1e-8)
    # one step from the end only the terminal weight is ahead
    assert np.allclose(K[-1], -np.linalg.solve(0.01 + B.T @ Q_N @ B, B.T @ Q_N @ A), atol=1e-12)


def test_sqp_feedback_gains_solve_the_time_varying_lq_problem_from_every_step():
    rng = np.random.default_rng(3)
    H = 6
    mpc = kp.KoopmanMPC(_two_input_model(), H, Q=[1.0, 0.5, 2.0], Q_terminal=[4.0, 1.0, 3.0], R=[0.1, 0.3])
    sqp = mpc.engine.sqp
    sqp.linearisation = [(A2 + 0.3 * rng.normal(size=(3, 3)), B2 + 0.3 * rng.normal(size=(3, 2))) for _ in range(H)]
    K = sqp.feedback_gains()
    for j in range(H):            # min sum_t |y_t+1|^2_W_t + |u_t|^2_R over t = j..H-1, by batch least squares
        n = H - j
        Phi, Gamma = np.zeros((3 * n, 3)), np.zeros((3 * n, 2 * n))   # y_{t+1} = Phi_t y_j + Gamma_t U
        phi, gamma = np.eye(3), np.zeros((3, 2 * n))
        for t in range(n):
            A_t, B_t = sqp.linearisation[j + t]
            phi, gamma = A_t @ phi, A_t @ gamma
            gamma[:, 2 * t:2 * t + 2] = B_t
            Phi[3 * t:3 * t + 3], Gamma[3 * t:3 * t + 3] = phi, gamma
        W = np.zeros((3 * n, 3 * n))
        for t in range(n):
            W[3 * t:3 * t + 3, 3 * t:3 * t + 3] = sqp.weights[j + t]
        Rb = np.kron(np.eye(n), np.diag([0.1, 0.3]))
        batch = -np.linalg.solve(Gamma.T @ W @ Gamma + Rb, Gamma.T @ W @ Phi)[:2]
        assert np.allclose(K[j], batch, atol=1e-10)


def _warm_starts(model, x_next, **kw):
    """The controller, its tracked warm start, its cost and the state reached after one step of an
    SQP MPC on ``model`` from x0 to x_next(u applied)."""
    mpc = _mpc(model, **kw)
    ref = np.tile([0.4, 0.0], (16, 1))
    mpc(np.array([-0.3, 0.2]), ref)
    x_next = x_next(mpc.plan[0])
    tracked = mpc.engine.initial_plan(x_next, ref[1:], np.zeros((15, 1)))
    cost = lambda U: mpc.engine.sqp.cost(x_next, U, ref[1:], np.zeros((15, 1)), mpc.u_previous)
    return mpc, tracked, cost, x_next


def test_tracked_warm_start_is_the_shifted_plan_where_the_model_was_right():
    x0 = np.array([-0.3, 0.2])
    mpc, tracked, _, _ = _warm_starts(_identity_model(), lambda u: A @ x0 + B @ u + u[0] * (N[0] @ x0))
    assert np.allclose(tracked, shift_one_step(mpc.plan), atol=1e-12)


def test_tracked_warm_start_follows_the_old_plan_where_replaying_it_would_not():
    model = _identity_model(A=UNSTABLE)
    x0 = np.array([-0.3, 0.2])
    mpc, tracked, cost, x_next = _warm_starts(model, lambda u: UNSTABLE @ x0 + B @ u + u[0] * (N[0] @ x0)
                                              + [0.05, -0.05])
    shifted = shift_one_step(mpc.plan)
    assert np.all(np.abs(tracked) <= 1 + 1e-9) and not np.allclose(tracked, shifted)
    assert cost(tracked) < cost(shifted)
    expected = mpc.engine.sqp.predict(mpc.engine.plan_states[1], shifted)     # the old plan, from where it expected to be
    gap = lambda U: np.abs(mpc.engine.sqp.predict(x_next, U)[-1] - expected[-1]).max()
    assert gap(tracked) < 0.2 * gap(shifted)                      # back on the old plan by the horizon's end


def test_tracked_warm_start_keeps_the_rate_limit():
    model = _identity_model(A=UNSTABLE)
    x0 = np.array([-0.3, 0.2])
    mpc, tracked, _, _ = _warm_starts(model, lambda u: UNSTABLE @ x0 + B @ u + u[0] * (N[0] @ x0) + [0.2, -0.2],
                                   du_max=0.15)
    assert not np.allclose(tracked, shift_one_step(mpc.plan))          # the feedback acted
    assert np.all(np.abs(np.diff(np.vstack([mpc.u_previous, tracked]), axis=0)) <= 0.15 + 1e-12)


@pytest.mark.slow
def test_tracked_sqp_swings_up_a_cartpole_on_a_model_five_percent_off():
    """The real-time iteration at N = 30 on the plant's own equations, but with the pole 5 % heavy,
    applied to the true plant (``benchmarks/sqp_true_model.py --mass-error 0.05 --horizon 30``,
    first swing-up case): the tracked start swings up, the replayed plan does not."""
    import importlib.util
    from pathlib import Path

    from koopoc.app.problems import load_problem
    from koopoc.app.run import task_passed

    path = Path(__file__).parents[1] / "benchmarks" / "sqp_true_model.py"
    spec = importlib.util.spec_from_file_location("sqp_true_model", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    problem = load_problem("cartpole")
    plant, m = problem.plant_at(1), problem.mpc
    heavy = kp.plants.CartPole(dt=plant.dt, **dict(plant.params, m=1.05 * plant.params["m"]))
    label, x0, target = next(case for case in problem.task.cases if case[0].startswith("swing-up x*=0"))
    steps = int(round(problem.task.duration / plant.dt))
    passed = {}
    for warm_start in ("tracked", "shifted"):
        mpc = kp.KoopmanMPC(bench.TruePlantModel(heavy), 30, Q=np.diag(m.Q), R=np.diag(m.R), u_min=m.u_min,
                            u_max=m.u_max, x_min=m.x_min, x_max=m.x_max, warm_start=warm_start)
        res = kp.simulate(plant, mpc, np.asarray(x0, float), np.tile(target, (steps + 1, 1)), steps=steps)
        passed[warm_start] = task_passed(problem, res) and bool(np.all(np.abs(res.x[:, 0]) <= 1))
        assert res.metrics["failed_solves"] == 0 and np.all(np.abs(res.u) <= 2 + 1e-9)
    assert passed == {"tracked": True, "shifted": False}


def _polynomial_model(input_form="linear"):
    """A Polynomial(3) EDMD fit of the Van der Pol oscillator: a lift that relifting changes."""
    plant = kp.plants.VanDerPol(dt=0.1)
    data = kp.data.random_excitation(plant, 20, 30, x0_low=-1.5, x0_high=1.5, hold=3, u_low=-1, u_high=1, seed=0)
    return kp.EDMD(kp.dictionaries.Polynomial(3), input_form=input_form, regularization=1e-8).fit(data)


def _relifted_mpc(model, **kw):
    return kp.KoopmanMPC(model, 12, Q=[1.0, 0.1], R=0.05, u_min=-1, u_max=1, prediction="relifted", **kw)


def test_relifted_prediction_reads_out_and_lifts_again_at_every_step():
    from koopoc.mpc.prediction import LiftedPrediction, ReliftedPrediction

    model = _polynomial_model("bilinear")
    x0, U = np.array([0.8, -0.4]), np.random.default_rng(1).uniform(-1, 1, (12, 1))
    expected = [x0]
    for u in U:                                   # the reference: decode(advance(lift(x))), step by step
        expected.append(model.decode(model.advance(model.lift(expected[-1])[None], u[None]))[0])
    relifted = ReliftedPrediction(model, 12)
    assert np.allclose(relifted.rollout(x0, U), expected, atol=1e-12)
    lifted = model.decode(LiftedPrediction(model).rollout(model.lift(x0), U))
    assert np.abs(lifted - np.array(expected)).max() > 1e-3          # the option changes the prediction
    A_t, B_t = relifted.jacobians_along(relifted.rollout(x0, U), U)[3]
    step = lambda x, u: relifted.step(x, u)
    x3, u3, h = np.array(expected[3]), U[3], 1e-6
    A_fd = np.column_stack([(step(x3 + h * e, u3) - step(x3 - h * e, u3)) / (2 * h) for e in np.eye(2)])
    assert np.allclose(A_t, A_fd, atol=1e-6)
    assert np.allclose(B_t[:, 0], (step(x3, u3 + h) - step(x3, u3 - h)) / (2 * h), atol=1e-6)


def test_relifted_on_an_identity_lift_is_the_lifted_prediction():
    x0, ref = np.array([-0.3, 0.2]), np.tile([0.4, 0.0], (16, 1))
    lifted, relifted = _mpc(_identity_model()), _mpc(_identity_model(), prediction="relifted")
    for _ in range(5):
        u, u_re = lifted(x0, ref), relifted(x0, ref)
        assert np.allclose(u, u_re, atol=1e-9)
        x0 = A @ x0 + B @ u + u[0] * (N[0] @ x0)


@pytest.mark.parametrize("input_form", ["linear", "bilinear"])
def test_converged_relifted_sqp_matches_ipopt_on_the_relifted_problem(input_form):
    mpc = _relifted_mpc(_polynomial_model(input_form), sqp_iterations=100)
    x0, ref = np.array([1.0, -0.5]), np.zeros((13, 2))
    u_ipopt = mpc.solve_with_opti(x0, ref)
    u_sqp = mpc(x0, ref)
    assert mpc.stats.success and mpc.stats.iterations > 1
    assert np.allclose(u_sqp, u_ipopt, atol=1e-6)


@pytest.mark.parametrize("input_form", ["linear", "bilinear"])
def test_a_qp_that_keeps_the_first_linearisation_steps_along_its_sensitivities(input_form):
    """While the plan has drifted less than sqp_relinearise_above, a QP keeps the sensitivities: its step
    from the first QP's plan U1 is the unconstrained Gauss-Newton step with sensitivities taken
    by finite differences of the rollout at the first plan and the residual at U1, shortened by
    the line search; the prediction is linearised once."""
    model = _polynomial_model(input_form)
    x0, ref, n = np.array([0.4, -0.2]), np.zeros((13, 2)), 12
    one = _relifted_mpc(model, sqp_iterations=1)
    kept = _relifted_mpc(model, sqp_iterations=2, sqp_relinearise_above=1.0)   # no drift exceeds the range
    sqp, calls = kept.engine.sqp, []
    linearise = sqp.sensitivities
    sqp.sensitivities = lambda Y, U: calls.append(1) or linearise(Y, U)
    one(x0, ref)
    kept(x0, ref)
    assert kept.stats.success and kept.stats.iterations == 2 and len(calls) == 1
    U0, U1, U2 = np.zeros((n, 1)), one.plan, kept.plan      # the first QP starts from u_ref (0)
    assert np.abs(U2).max() < 1 - 1e-3 and np.abs(U1).max() < 1 - 1e-3     # no input bound binds
    rollout, h = (lambda U: sqp.dynamics.rollout(x0, U)[1:]), 1e-6
    M0 = np.stack([(rollout(U0 + h * e[:, None]) - rollout(U0 - h * e[:, None])) / (2 * h) for e in np.eye(n)],
                  axis=-1)     # (N, nx, N nu)
    W, r = sqp.weights, sqp.R[0, 0]
    hessian = 2 * np.einsum("tik,tij,tjl->kl", M0, W, M0) + 2 * r * np.eye(n)
    gradient = 2 * np.einsum("tik,tij,tj->k", M0, W, rollout(U1) - ref[1:]) + 2 * r * U1[:, 0]
    step = -np.linalg.solve(hessian, gradient)
    alpha = np.dot(U2[:, 0] - U1[:, 0], step) / np.dot(step, step)
    assert np.log2(alpha) == pytest.approx(round(np.log2(alpha)), abs=1e-4) and alpha < 1 + 1e-6     # 1, 1/2, ...
    np.testing.assert_allclose(U2[:, 0], U1[:, 0] + alpha * step, rtol=0, atol=1e-6)
    assert not np.allclose(U2, U1, atol=1e-4)       # the second QP moved the plan


def _recorded_qps(mpc):
    """The plans each QP of ``mpc`` starts from, whether it linearised, and its step's largest
    move (before the line search), recorded as they run."""
    sqp, record = mpc.engine.sqp, []
    iterate = sqp.iterate

    def recorded(y0, U, *args, linearise=True):
        new, stats = iterate(y0, U, *args, linearise=linearise)
        record.append((U.copy(), linearise, np.abs(new - U).max()))
        return new, stats
    sqp.iterate = recorded
    return record


@pytest.mark.parametrize("bounded", [True, False])
def test_the_sequence_of_qps_stops_at_the_first_step_below_its_tolerance_of_the_input_range(bounded):
    model = _polynomial_model("bilinear")
    x0, ref = np.array([1.0, -0.5]), np.zeros((13, 2))
    bounds = dict(u_min=-1.5, u_max=2.5) if bounded else {}      # a range of 4, or the input's units
    mpc = lambda **kw: kp.KoopmanMPC(model, 12, Q=[1.0, 0.1], R=0.05, prediction="relifted",  # noqa: E731
                                     sqp_iterations=50, **bounds, **kw)
    tolerance, range_ = 5e-3, (4.0 if bounded else 1.0)
    converged, loose, shortened = mpc(), mpc(sqp_tolerance=tolerance), mpc(sqp_tolerance=tolerance)
    record = _recorded_qps(loose)
    u, u_loose = converged(x0, ref), loose(x0, ref)
    assert loose.stats.success and 1 < loose.stats.iterations < converged.stats.iterations
    steps = [step / range_ for _, _, step in record]
    assert steps[-1] < tolerance <= min(steps[:-1])
    assert np.abs(u_loose - u).max() < tolerance * range_   # near the converged plan
    # the test reads each QP's own step: a line search that takes a thousandth of every step
    # leaves the QPs' steps large, and all fifty run
    line_search = shortened.engine.sqp.line_search
    shortened.engine.sqp.line_search = lambda y0, U, step, *args: line_search(y0, U, step / 1024, *args)
    shortened(x0, ref)
    assert shortened.stats.iterations == 50
    for bad in (0.0, -1e-3, np.nan):
        with pytest.raises(KoopocError, match="sqp_tolerance"):
            _relifted_mpc(model, sqp_tolerance=bad)


def test_sqp_relinearise_above_keeps_the_sensitivities_while_the_plan_drifts_less():
    """A QP linearises where the plan has moved some input by more than the threshold (a fraction
    of its range) since the last linearisation, and keeps that one's sensitivities otherwise."""
    model = _polynomial_model("bilinear")
    x0, ref = np.array([1.0, -0.5]), np.zeros((13, 2))
    threshold = 2e-3
    mpc = _relifted_mpc(model, sqp_iterations=50, sqp_relinearise_above=threshold, sqp_tolerance=1e-8)
    record = _recorded_qps(mpc)
    mpc(x0, ref)
    assert mpc.stats.success and len(record) > 2
    linearised_at = None
    for U, linearised, _ in record:
        expected = linearised_at is None or np.abs(U - linearised_at).max() / 2.0 > threshold   # u in [-1, 1]
        assert linearised == expected
        linearised_at = U if linearised else linearised_at
    flags = [linearised for _, linearised, _ in record]
    assert True in flags[1:] and False in flags       # both after the first
    for bad in (-0.1, True, np.nan, "0.1"):
        with pytest.raises(KoopocError, match="sqp_relinearise_above"):
            _relifted_mpc(model, sqp_relinearise_above=bad)


def test_the_drift_rule_on_a_scripted_sequence():
    """``SequentialQP.solve`` with scripted QPs (each moving every input by a given part of its
    range) and a line search that takes every step: a QP linearises once the plan has drifted
    more than ``relinearise_above`` since the last linearisation (not once the last move alone
    exceeds it), and a QP on kept sensitivities whose step is below the tolerance stops."""
    sqp = _relifted_mpc(_polynomial_model()).engine.sqp
    flags, moves = [], []

    def scripted(y0, U, reference, u_reference, u_prev, linearise=True):
        flags.append(linearise)
        return U + moves[len(flags) - 1] * 2.0, {"return_status": "scripted"}     # u in [-1, 1]
    sqp.iterate, sqp.line_search = scripted, lambda y0, U, step, *args: U + step
    args = (np.zeros(2), np.zeros((12, 1)), np.zeros((12, 2)), np.zeros((12, 1)), np.zeros(1))
    moves[:] = [0.006] * 4      # 0.6 % a QP: the drift passes 1 % at the third
    sqp.solve(*args, iterations=4, relinearise_above=0.01, tolerance=1e-10)
    assert flags == [True, False, True, False]
    flags.clear()
    moves[:] = [0.006, 0.0, 0.0, 0.0]   # the kept QP finds no step
    _, done, _ = sqp.solve(*args, iterations=4, relinearise_above=0.01, tolerance=1e-10)
    assert flags == [True, False] and done == 2


def test_relifted_prediction_refuses_what_it_cannot_do():
    with pytest.raises(KoopocError, match="cost"):
        _relifted_mpc(_polynomial_model(), cost="lifted")
    with pytest.raises(KoopocError, match="move_blocks"):
        _relifted_mpc(_polynomial_model(), move_blocks=3)
    with pytest.raises(KoopocError, match="prediction"):
        _mpc(_identity_model(), prediction="re-lifted")


def test_a_semi_definite_input_weight_does_not_break_the_tracked_start():
    mpc = kp.KoopmanMPC(_two_input_model(), 8, Q=[0.0, 0.0, 0.0], R=[0.01, 0.0], u_min=-1, u_max=1,
                        solver="qpoases")
    x, ref = np.array([0.3, -0.2, 0.1]), np.zeros(3)
    for _ in range(3):          # with Q = 0, R + B'PB = R is singular in the warm start's Riccati
        u = mpc(x, ref)
        assert mpc.stats.success and np.all(np.isfinite(u))
        assert all(np.all(np.isfinite(K)) for K in mpc.engine.sqp.feedback_gains())
        x = A2 @ x + B2 @ u + np.einsum("i,ikl,l->k", u, N2, x)


@pytest.fixture(scope="module")
def deep_bilinear_cartpole():
    """A briefly trained bilinear Deep Koopman cart-pole model whose lift is blind to the cart's
    position and periodic in the pole's angle."""
    plant = kp.plants.CartPole(dt=0.05)
    data = kp.data.random_excitation(plant, 12, 15, x0_low=[-0.8, -1, -np.pi, -5], x0_high=[0.8, 1, np.pi, 5],
                                     seed=3)
    deep = kp.DeepKoopman(4, 1, num_real=3, num_complex_pairs=2, widths=(16, 16), activation="elu",
                          ignorable=("x",), periodic_angles=True, input_form="bilinear").fit(data, epochs=3)
    return deep.refit(data, keep_eigen_form=False).to_lifted()


def test_the_network_relifted_prediction_equals_the_compiled_one(deep_bilinear_cartpole):
    from koopoc.mpc.prediction import (
        NetworkReliftedPrediction,
        ReliftedPrediction,
        relifted_prediction,
    )

    model = deep_bilinear_cartpole
    fast, reference = relifted_prediction(model, 20), ReliftedPrediction(model, 20)
    assert isinstance(fast, NetworkReliftedPrediction)
    x0, U = np.array([0.2, -0.3, 2.5, 1.0]), np.random.default_rng(2).uniform(-2, 2, (20, 1))
    X = reference.rollout(x0, U)
    np.testing.assert_allclose(fast.rollout(x0, U), X, rtol=0, atol=1e-10)
    for (A_f, B_f), (A_r, B_r) in zip(fast.jacobians_along(X, U), reference.jacobians_along(X, U)):
        np.testing.assert_allclose(A_f, A_r, rtol=0, atol=1e-10)
        np.testing.assert_allclose(B_f, B_r, rtol=0, atol=1e-10)


def test_koopman_mpc_gives_the_same_inputs_on_either_relifted_path(deep_bilinear_cartpole):
    model = deep_bilinear_cartpole
    without = kp.LiftedModel(model.lift_function, model.decode_function, model.A, model.B, model.C, dt=model.dt,
                             N=model.N, state_names=model.state_names, angles=model.angles)
    plant = kp.plants.CartPole(dt=0.05)
    settings = dict(Q=[10.0, 1.0, 10.0, 1.0], R=0.01, u_min=-2, u_max=2, x_min=[-1, -np.inf, -np.inf, -np.inf],
                    x_max=[1, np.inf, np.inf, np.inf], prediction="relifted")
    fast, reference = kp.KoopmanMPC(model, 15, **settings), kp.KoopmanMPC(without, 15, **settings)
    x, ref = np.array([0.0, 0.0, 0.2, 0.0]), np.tile([0.0, 0.0, np.pi, 0.0], (16, 1))
    for _ in range(6):
        u = fast(x, ref)
        np.testing.assert_allclose(u, reference(x, ref), rtol=0, atol=1e-7)
        assert fast.stats.success
        x = plant.step(x, u)


def test_the_relifted_cost_to_go_is_the_riccati_solution_of_the_linearisation():
    import control

    from koopoc.mpc.lqr import relifted_cost_to_go

    model = _identity_model()        # x+ = A x + B u + u N x, so at (x_e, u_e): A + u_e N, B + N x_e
    x_e, u_e, Q, R = np.array([0.4, -0.2]), np.array([0.5]), np.diag([2.0, 1.0]), np.array([[0.3]])
    expected = control.dare(A + u_e[0] * N[0], B + (N[0] @ x_e)[:, None], Q, R)[0]
    np.testing.assert_allclose(relifted_cost_to_go(model, x_e, u_e, Q, R), expected, rtol=1e-10)
    with pytest.raises(KoopocError, match="x_e"):
        relifted_cost_to_go(model, [0.0], u_e, Q, R)
