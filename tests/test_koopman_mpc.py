"""Koopman MPC: the compiled QP against the plain Opti path, constraints, failures, bad input."""
import casadi as ca
import numpy as np
import pytest

import koopoc as kp


def lifted_oscillator(include_c=True):
    """A damped oscillator lifted by y = [x1, x2, x1^2] (the last feature evolves on its own)."""
    x = ca.SX.sym("x", 2)
    y = ca.SX.sym("y", 3)
    lift = ca.Function("lift", [x], [ca.vertcat(x, x[0] ** 2)])
    decode = ca.Function("decode", [y], [y[:2]])
    A = np.array([[0.99, 0.1, 0.0], [-0.1, 0.98, 0.01], [0.0, 0.0, 0.95]])
    B = np.array([[0.0], [0.1], [0.0]])
    return kp.LiftedModel(lift, decode, A, B, C=np.hstack([np.eye(2), np.zeros((2, 1))]) if include_c else None,
                          dt=0.1, angles=[0])


REF = np.column_stack([np.sin(0.3 * np.arange(21)), np.zeros(21)])


@pytest.mark.parametrize("solver", ["daqp", "osqp", "qpoases"])
@pytest.mark.parametrize("options", [
    {},
    {"u_min": -0.3, "u_max": 0.3, "R_delta": 0.1, "du_max": 0.2},
    {"u_min": -1.0, "u_max": 1.0, "x_min": [-0.5, -0.2], "x_max": [0.5, 0.2]},
    {"u_min": -1.0, "u_max": 1.0, "x_min": [-0.5, -0.2], "x_max": [0.5, 0.2], "state_constraints": "hard"},
    {"cost": "lifted", "Q_lifted": np.diag([1.0, 1.0, 0.1])},
    {"u_min": -1.0, "u_max": 1.0, "x_min": [-0.5, -0.2], "x_max": [0.5, 0.2], "move_blocks": 4, "slack": "per_bound",
     "R_delta": 0.1},
    {"u_min": -0.3, "u_max": 0.3, "move_blocks": [2, 3, 5, 10], "du_max": 0.2},
])
def test_compiled_step_matches_the_plain_opti_path(solver, options):
    if solver == "osqp" and options.get("slack") == "per_bound":
        pytest.skip("OSQP (ADMM) does not reach its 1e-10 tolerance on this problem in 200k iterations; "
                    "it reports the failure, which the controller counts")
    mpc = kp.KoopmanMPC(lifted_oscillator(), 20, Q=[10.0, 1.0], R=0.1, solver=solver, **options)
    x0, u_ref = np.array([0.2, -0.1]), 0.05 * np.ones((20, 1))
    expected = mpc.solve_with_opti(x0, REF, u_ref)
    u = mpc(x0, REF, u_ref)
    assert mpc.stats.success
    np.testing.assert_allclose(u, expected, atol=1e-6)


def test_an_output_offset_shifts_cost_and_bounds_alike():
    """With y = x (an identity lift), predicting C y + d against r and bounds b is predicting C y
    against r - d and bounds b - d: the same input, compiled and through Opti."""
    kw = dict(Q=[10.0, 1.0], R=0.1, u_min=-1.0, u_max=1.0, R_delta=0.1)
    d = np.array([0.05, -0.02])
    shifted = kp.KoopmanMPC(lifted_oscillator(), 20, x_min=[-0.5 - d[0], -0.2 - d[1]], x_max=[0.3 - d[0], 0.2 - d[1]], **kw)
    with_offset = kp.KoopmanMPC(lifted_oscillator(), 20, x_min=[-0.5, -0.2], x_max=[0.3, 0.2], **kw)
    x0 = np.array([0.2, -0.1])
    expected = shifted(x0, REF - d)
    np.testing.assert_allclose(with_offset.solve_with_opti(x0, REF, offset=d), expected, atol=1e-6)
    np.testing.assert_allclose(with_offset(x0, REF, offset=d), expected, atol=1e-8)  # after: it moves u_prev
    lifted = kp.KoopmanMPC(lifted_oscillator(), 20, Q=[10.0, 1.0], R=0.1, cost="lifted")
    with pytest.raises(kp.KoopocError, match="offset: available with cost='state' on linear models predicted in the lifted space only"):
        lifted(x0, REF, offset=d)


def test_move_blocks_hold_the_inputs_and_one_block_per_step_is_the_plain_problem():
    kw = dict(Q=[10.0, 1.0], R=0.1, u_min=-1.0, u_max=1.0, x_min=[-0.5, -0.2], x_max=[0.5, 0.2], R_delta=0.1)
    x0 = np.array([0.2, -0.1])
    blocked = kp.KoopmanMPC(lifted_oscillator(), 20, move_blocks=[5, 5, 10], **kw)
    blocked(x0, REF)
    plan = blocked.plan[:, 0]
    assert np.ptp(plan[:5]) == 0 and np.ptp(plan[5:10]) == 0 and np.ptp(plan[10:]) == 0 and np.ptp(plan) > 0
    plain = kp.KoopmanMPC(lifted_oscillator(), 20, **kw)
    np.testing.assert_allclose(kp.KoopmanMPC(lifted_oscillator(), 20, move_blocks=20, **kw)(x0, REF), plain(x0, REF),
                               atol=1e-9)
    # where no bound is reached the slacks stay at zero: per-bound and per-step slacks agree
    wide = dict(kw, x_min=[-5.0, -5.0], x_max=[5.0, 5.0])
    np.testing.assert_allclose(kp.KoopmanMPC(lifted_oscillator(), 20, slack="per_bound", **wide)(x0, REF),
                               kp.KoopmanMPC(lifted_oscillator(), 20, **wide)(x0, REF), atol=1e-8)
    with pytest.raises(kp.KoopocError, match="move_blocks: expected positive block lengths summing to horizon=20"):
        kp.KoopmanMPC(lifted_oscillator(), 20, move_blocks=[5, 5], **kw)
    with pytest.raises(kp.KoopocError, match=r"move_blocks: expected a number of blocks in \[1, horizon=20\]"):
        kp.KoopmanMPC(lifted_oscillator(), 20, move_blocks=0, **kw)


def test_bounds_hold_and_angle_references_are_wrapped():
    mpc = kp.KoopmanMPC(lifted_oscillator(), 10, Q=[10.0, 1.0], R=0.01, u_min=-0.1, u_max=0.1)
    u = mpc(np.zeros(2), np.tile([1.0, 0.0], (11, 1)))
    assert abs(u[0]) == pytest.approx(0.1, abs=1e-9)
    mpc.reset()
    np.testing.assert_allclose(mpc(np.zeros(2), np.tile([1.0 + 2 * np.pi, 0.0], (11, 1))), u, atol=1e-9)


def test_infeasible_qp_is_counted_and_the_shifted_plan_applied():
    mpc = kp.KoopmanMPC(lifted_oscillator(), 5, Q=1.0, R=0.1, u_min=-0.01, u_max=0.01,
                        x_min=[-0.05, -np.inf], x_max=[0.05, np.inf], state_constraints="hard")
    mpc(np.zeros(2), np.zeros((6, 2)))
    assert mpc.stats.success
    plan = mpc.plan.copy()
    u = mpc(np.array([0.5, 0.5]), np.zeros((6, 2)))     # no input this small keeps |x1| <= 0.05
    assert not mpc.stats.success
    np.testing.assert_allclose(u, plan[1])
    soft = kp.KoopmanMPC(lifted_oscillator(), 5, Q=1.0, R=0.1, u_min=-0.01, u_max=0.01,
                         x_min=[-0.05, -np.inf], x_max=[0.05, np.inf])
    soft(np.array([0.5, 0.5]), np.zeros((6, 2)))
    assert soft.stats.success                            # slack absorbs the violation


def test_closed_loop_on_the_true_system_tracks():
    model = lifted_oscillator()

    class TrueSystem:                                    # the model's own dynamics, as a plant
        dt = 0.1

        def step(self, x, u):
            y = model.A @ model.lift(x) + model.B @ u
            return y[:2]

    mpc = kp.KoopmanMPC(model, 15, Q=[10.0, 1.0], R=1e-3)
    ref = np.tile([0.3, 0.0], (60, 1))
    res = kp.simulate(TrueSystem(), mpc, np.zeros(2), ref)
    assert res.metrics["failed_solves"] == 0
    assert abs(res.error[-1, 0]) < 1e-2


def test_bad_input():
    with pytest.raises(kp.KoopocError, match="solver"):
        kp.KoopmanMPC(lifted_oscillator(), 5, Q=1.0, R=1.0, solver="gurobi")
    with pytest.raises(kp.KoopocError, match="cost"):
        kp.KoopmanMPC(lifted_oscillator(), 5, Q=1.0, R=1.0, cost="nonsense")
    with pytest.raises(kp.KoopocError, match="linear read-out"):
        kp.KoopmanMPC(lifted_oscillator(include_c=False), 5, Q=1.0, R=1.0)
    with pytest.raises(kp.KoopocError, match="model"):
        kp.KoopmanMPC(object(), 5, Q=1.0, R=1.0)
    with pytest.raises(kp.KoopocError, match="input bounds"):
        kp.KoopmanMPC(lifted_oscillator(), 5, Q=1.0, R=1.0, u_min=1.0, u_max=0.0)
    mpc = kp.KoopmanMPC(lifted_oscillator(), 5, Q=1.0, R=1.0)
    with pytest.raises(kp.KoopocError, match="reference"):
        mpc(np.zeros(2), np.zeros((6, 3)))
    # an unknown solver option is one line naming it, whatever the QP form (issue 16)
    for form in ("condensed", "structured"):
        with pytest.raises(kp.KoopocError, match=r"solver_options: daqp does not take \['bogus'\]") as err:
            kp.KoopmanMPC(lifted_oscillator(), 5, Q=1.0, R=1.0, qp_form=form,
                          solver_options={"error_on_fail": False, "bogus": 1})     # the known one is not named
        assert "\n" not in str(err.value)
    with pytest.raises(kp.KoopocError, match="solver_options: expected a dict"):
        kp.KoopmanMPC(lifted_oscillator(), 5, Q=1.0, R=1.0, solver_options=[("daqp", {})])


def test_lifted_lqr_gain_matches_the_riccati_solution_and_regulates():
    import scipy.linalg

    from koopoc.mpc import LiftedLQR

    model = lifted_oscillator()
    lqr = LiftedLQR(model, Q=[10.0, 1.0], R=0.1, eps=1e-3)
    Ql = model.C.T @ np.diag([10.0, 1.0]) @ model.C + 1e-3 * np.eye(3)
    P = scipy.linalg.solve_discrete_are(model.A, model.B, Ql, 0.1 * np.eye(1))
    K = np.linalg.solve(0.1 + model.B.T @ P @ model.B, model.B.T @ P @ model.A)
    np.testing.assert_allclose(lqr.K, K, rtol=1e-8)
    y = model.lift([0.3, 0.0])
    for _ in range(200):
        u = lqr(model.C @ y, np.zeros((2, 2)))
        y = model.A @ model.lift(model.C @ y) + model.B @ u
    assert np.linalg.norm(model.C @ y) < 1e-3


def test_a_turning_angle_window_stays_continuous():
    from koopoc.mpc.base import angle_window_near

    ramp = np.linspace(0.0, 4.0, 11)                     # turns more than pi within the window
    np.testing.assert_allclose(angle_window_near(0.0, ramp + 2 * np.pi), ramp, atol=1e-12)
    x = ca.SX.sym("x", 1)
    lift = ca.Function("lift", [x], [x])
    heading = kp.LiftedModel(lift, lift, A=[[1.0]], B=[[0.1]], C=[[1.0]], dt=0.1, angles=[0])
    mpc = kp.KoopmanMPC(heading, 10, Q=1.0, R=1e-4)
    u = mpc([0.0], (ramp + 2 * np.pi)[:, None])
    np.testing.assert_allclose(u, mpc.solve_with_opti([0.0], (ramp + 2 * np.pi)[:, None]), atol=1e-6)
    assert u[0] == pytest.approx(4.0, rel=1e-2)           # follows the turn at 0.4 rad per step


def test_a_horizon_past_the_limit_is_refused_and_a_slow_build_is_announced(caplog):
    from koopoc.mpc.options import MAX_HORIZON

    x = ca.SX.sym("x", 1)
    f = ca.Function("f", [x], [x])
    model = kp.LiftedModel(f, f, A=[[0.9]], B=[[0.1]], C=[[1.0]], dt=0.1)
    with pytest.raises(kp.KoopocError, match=f"horizon: expected at most {MAX_HORIZON}"):
        kp.KoopmanMPC(model, horizon=100_000, Q=1.0, R=1.0)
    with caplog.at_level("WARNING", logger="koopoc.mpc.engines.condensed_step"):
        kp.KoopmanMPC(model, horizon=201, Q=1.0, R=1.0, qp_form="condensed")
    assert "201 input variables" in caplog.text


def test_given_the_plant_koopman_mpc_takes_its_bounds_as_nmpc_does():
    plant = kp.plants.CartPole(dt=0.05)
    model = kp.load("models/cartpole")
    nmpc = kp.NMPC(plant, horizon=5, Q=[1, 1, 1, 1], R=1.0)
    mpc = kp.KoopmanMPC(model, horizon=5, Q=[1, 1, 1, 1], R=1.0, plant=plant)
    for name in ("u_min", "u_max", "x_min", "x_max"):
        np.testing.assert_array_equal(getattr(mpc, name), np.broadcast_to(getattr(plant, name), getattr(mpc, name).shape))
    assert np.isfinite(mpc.u_max).all() and np.array_equal(mpc.u_max, nmpc.u_max)
    mine = kp.KoopmanMPC(model, horizon=5, Q=[1, 1, 1, 1], R=1.0, plant=plant, u_max=[1.0])
    assert mine.u_max.tolist() == [1.0] and mine.u_min.tolist() == plant.u_min.tolist()
    assert np.isinf(kp.KoopmanMPC(model, horizon=5, Q=[1, 1, 1, 1], R=1.0).u_max).all()    # no plant: unbounded
    with pytest.raises(kp.KoopocError, match="dt: expected"):
        kp.KoopmanMPC(model, horizon=5, Q=[1, 1, 1, 1], R=1.0, plant=kp.plants.CartPole(dt=0.01))


def test_the_front_hands_each_model_to_its_engine_and_keeps_its_settings_frozen():
    import dataclasses

    from koopoc.defaults import QP_SOLVERS
    from koopoc.mpc import MPCOptions
    from koopoc.mpc.engines import CondensedMPC, RiccatiMPC, SequentialMPC, StructuredMPC

    x = ca.SX.sym("x", 2)
    f = ca.Function("f", [x], [x])
    bilinear = kp.LiftedModel(f, f, np.eye(2), [[0.0], [0.1]], np.eye(2), dt=0.1, N=np.zeros((1, 2, 2)))
    Q = np.array([10.0, 1.0])
    cases = [(lifted_oscillator(), {}, CondensedMPC, "condensed", None),
             (lifted_oscillator(), {"qp_form": "structured"}, StructuredMPC, "structured", None),
             (bilinear, {"u_max": 1.0}, SequentialMPC, "condensed", "qp"),
             (bilinear, {"prediction": "relifted"}, RiccatiMPC, "condensed", "riccati")]
    for model, kw, engine, form, gauss_newton in cases:
        mpc = kp.KoopmanMPC(model, 5, Q=Q, R=0.1, **kw)
        assert type(mpc.engine) is engine and (mpc.qp_form, mpc.gauss_newton) == (form, gauss_newton)
        assert isinstance(mpc.options, MPCOptions) and mpc.horizon == mpc.options.horizon == 5
        u = mpc(np.array([0.1, 0.0]), np.zeros((6, 2)))
        assert mpc.stats.success and np.array_equal(mpc.u_previous, u) and np.array_equal(mpc.plan[0], u)
        mpc.reset(u_previous=[0.3])
        assert mpc.plan is None and mpc.stats is None and mpc.u_previous.tolist() == [0.3]
    with pytest.raises(AttributeError, match="Q: the settings of a KoopmanMPC are fixed"):
        mpc.Q = np.eye(2)
    with pytest.raises(dataclasses.FrozenInstanceError):
        mpc.options.horizon = 3
    with pytest.raises(ValueError, match="read-only"):
        mpc.options.Q[0, 0] = 5.0
    assert Q.flags.writeable and mpc.Q[0, 0] == 10.0          # the caller's array is copied, not frozen
    osqp = kp.KoopmanMPC(lifted_oscillator(), 5, Q=1.0, R=1.0, solver="osqp", solver_options={"print_problem": False})
    assert osqp.solver_options == {"osqp": dict(QP_SOLVERS["osqp"]["osqp"]), "print_problem": False}
    with pytest.raises(TypeError):
        osqp.solver_options["osqp"] = {}
    assert dict(QP_SOLVERS["qpoases"]) == {"printLevel": "none"}


def test_every_refusal_of_the_front_is_an_argument_error_and_a_failed_reference_solve_a_solver_error():
    x = ca.SX.sym("x", 2)
    f = ca.Function("f", [x], [x])
    bilinear = kp.LiftedModel(f, f, np.eye(2), [[0.0], [0.1]], np.eye(2), dt=0.1, N=np.zeros((1, 2, 2)))
    for model, kw, match in [
            (lifted_oscillator(), {"move_blocks": [5, 5]}, "move_blocks: expected positive block lengths"),
            (lifted_oscillator(), {"du_max": -1.0}, r"du_max: expected values >= 0"),
            (lifted_oscillator(include_c=False), {"cost": "lifted", "x_max": [1.0, 1.0]}, "model: cost='state' and state"),
            (lifted_oscillator(), {"prediction": "relifted", "cost": "lifted"}, "cost: prediction='relifted' tracks"),
            (bilinear, {"move_blocks": 2}, "move_blocks, slack: available on linear models"),
            (bilinear, {"qp_form": "structured"}, "qp_form: 'structured' is available on linear models"),
            (bilinear, {"gauss_newton": "riccati", "prediction": "relifted", "u_max": 1.0},
             "gauss_newton: 'riccati' solves the unconstrained re-lifted problem"),
            (lifted_oscillator(), {"jit": "yes"}, "jit: expected True or False"),
            (lifted_oscillator(), {"horizon": 1001}, "horizon: expected at most 1000 steps")]:
        kw = {"horizon": 20, **kw}
        with pytest.raises(kp.ArgumentError, match=match):
            kp.KoopmanMPC(model, Q=1.0, R=0.1, **kw)
    sqp = kp.KoopmanMPC(bilinear, 5, Q=1.0, R=0.1, u_min=-0.01, u_max=0.01, x_min=[-0.05, -1], x_max=[0.05, 1],
                        state_constraints="hard")
    with pytest.raises(kp.ArgumentError, match="controller: a condensed QP step exists for linear models"):
        sqp.condensed_step()
    with pytest.raises(kp.ArgumentError, match="offset: available with cost='state' on linear models"):
        sqp(np.zeros(2), np.zeros((6, 2)), offset=[0.1, 0.0])
    with pytest.raises(kp.SolverError, match=r"^solve_with_opti: ipopt did not solve the reference problem "
                                             r"\(Infeasible_Problem_Detected\)$"):
        sqp.solve_with_opti([0.5, 0.5], np.zeros((6, 2)))
