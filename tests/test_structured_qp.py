"""The structured (multistage) QP of the lifted linear MPC: long horizons on an unstable model,
agreement with the condensed QP where that one is well conditioned, the automatic choice, refusals."""
import logging

import casadi as ca
import numpy as np
import pytest

import koopoc as kp
from koopoc.mpc.base import shift_one_step
from koopoc.mpc.structured import CONDITION_LIMIT, choose_qp_form


def identity_model(A, B, dt):
    n = np.shape(A)[0]
    x = ca.SX.sym("x", n)
    identity = ca.Function("lift", [x], [x])
    return kp.LiftedModel(identity, identity, A=A, B=B, C=np.eye(n), dt=dt)


def upright_cartpole():
    """The cart-pole's exact discrete linearisation at the upright rest, in deviations from it
    (|lambda| = 1.32 at dt = 0.05), and the plant."""
    plant = kp.plants.CartPole()
    lin = plant.linearize([0.0, 0.0, np.pi, 0.0], [0.0])
    return identity_model(lin.Ad, lin.Bd, plant.dt), plant


CARTPOLE = dict(Q=[10.0, 1.0, 10.0, 1.0], R=0.1, u_min=-2.0, u_max=2.0, x_min=[-1.0, -np.inf, -np.inf, -np.inf],
                x_max=[1.0, np.inf, np.inf, np.inf])


def multiple_shooting_reference(model, N, Q, R, u_max, x_max, slack_weight, y0):
    """The same problem written independently, lifted states as variables, solved by IPOPT to
    1e-12 (no bound relaxation): regulation to 0, |u| <= u_max, |x_0| <= x_max soft (one slack a
    step, weight slack_weight (s^2 + s))."""
    A, B, C = model.A, model.B, model.C
    opti = ca.Opti()
    Y, U, S = opti.variable(model.k, N + 1), opti.variable(model.nu, N), opti.variable(1, N)
    opti.subject_to(Y[:, 0] == y0)
    J = 0
    for t in range(N):
        opti.subject_to(Y[:, t + 1] == A @ Y[:, t] + B @ U[:, t])
        x = C @ Y[:, t + 1]
        J += ca.bilin(Q, x, x) + ca.bilin(R, U[:, t], U[:, t])
        opti.subject_to(x[0] - S[t] <= x_max)
        opti.subject_to(x[0] + S[t] >= -x_max)
    opti.subject_to(opti.bounded(-u_max, U, u_max))
    opti.subject_to(ca.vec(S) >= 0)
    opti.minimize(J + slack_weight * (ca.sumsqr(S) + ca.sum2(S)))
    opti.solver("ipopt", {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-12, "ipopt.sb": "yes",
                          "ipopt.bound_relax_factor": 0.0})
    return np.asarray(opti.solve().value(U)).reshape(model.nu, N).T


STARTS = ([0.0, 0.0, 0.2, 0.0], [0.8, 0.0, 0.1, 0.0])      # the force saturates; the cart nears its bound


def reference_plans(model, N):
    return [multiple_shooting_reference(model, N, np.diag(CARTPOLE["Q"]), 0.1 * np.eye(1), 2.0, 1.0, 1e4,
                                        np.array(x0)) for x0 in STARTS]


def test_auto_solves_the_upright_cartpole_at_n60_structured(monkeypatch):
    model, plant = upright_cartpole()
    N, ref = 60, np.zeros((61, 4))
    from koopoc.mpc.engines import CondensedMPC

    def never(*args):
        raise AssertionError("the condensed QP was compiled, though 'auto' did not choose it")

    monkeypatch.setattr(CondensedMPC, "_compile", never)      # decided on the matrices alone
    mpc = kp.KoopmanMPC(model, N, **CARTPOLE)
    assert mpc.qp_form == "structured" and mpc.hessian_condition > CONDITION_LIMIT
    for x0, expected in zip(STARTS, reference_plans(model, N)):
        mpc.reset()
        mpc(x0, ref)
        assert mpc.stats.success
        np.testing.assert_allclose(mpc.plan, expected, atol=1e-6)
    # and it holds the pole up on the nonlinear plant, every QP solved, the force within its bound
    mpc.reset()
    upright = np.array([0.0, 0.0, np.pi, 0.0])
    x = upright + [0.0, 0.0, 0.15, 0.0]
    for _ in range(60):
        u = mpc(x - upright, ref)
        assert mpc.stats.success and abs(u[0]) <= 2.0 + 1e-9
        x = plant.step(x, u)
    assert np.max(np.abs(x - upright)) < 0.05


def test_the_condensed_qp_of_the_upright_cartpole_at_n60_is_flagged_and_wrong():
    """Its Hessian's condition number is above the limit (about 1e14), and daqp's plans fail or
    are far from the solution (seen: 0.06 to 0.13 off, reported as solved)."""
    model, _ = upright_cartpole()
    mpc = kp.KoopmanMPC(model, 60, qp_form="condensed", **CARTPOLE)
    assert mpc.qp_form == "condensed" and mpc.hessian_condition > CONDITION_LIMIT
    errors = []
    for x0, expected in zip(STARTS, reference_plans(model, 60)):
        mpc.reset()
        mpc(x0, np.zeros((61, 4)))
        errors.append(np.max(np.abs(mpc.plan - expected)) if mpc.stats.success else np.inf)
    assert min(errors) > 1e-3


def stable_model(N=None):
    """A damped oscillator with a lifted feature x1^2 that decays on its own (all |lambda| < 1);
    input-bilinear with ``N``."""
    x, y = ca.SX.sym("x", 2), ca.SX.sym("y", 3)
    lift = ca.Function("lift", [x], [ca.vertcat(x, x[0] ** 2)])
    decode = ca.Function("decode", [y], [y[:2]])
    A = np.array([[0.99, 0.1, 0.0], [-0.1, 0.98, 0.01], [0.0, 0.0, 0.95]])
    B = np.array([[0.0], [0.1], [0.0]])
    return kp.LiftedModel(lift, decode, A, B, C=np.hstack([np.eye(2), np.zeros((2, 1))]), dt=0.1, N=N)


REF = np.column_stack([0.6 * np.sin(0.3 * np.arange(40)), np.zeros(40)])
SOFT = dict(u_min=-0.4, u_max=0.4, x_min=[-0.45, -0.25], x_max=[0.45, 0.25])


@pytest.mark.parametrize("options", [
    SOFT,
    dict(SOFT, R_delta=0.1, du_max=0.15),
    dict(SOFT, state_constraints="hard", x_min=[-2.0, -0.5], x_max=[2.0, 0.5]),
    dict(SOFT, slack="per_bound", move_blocks=[2, 3, 5, 10], R_delta=0.1),
    dict(SOFT, cost="lifted", Q_lifted=np.diag([100.0, 10.0, 1.0])),
], ids=["soft", "rates", "hard", "blocks+per_bound", "lifted"])
def test_both_forms_give_the_same_inputs_on_a_stable_model(options):
    """Tolerance 1e-6 on every planned input (seen: below 1e-7), along a closed loop whose inputs
    saturate in some steps and whose predictions cross the soft state bounds (it starts beyond
    one: the slacks must be used)."""
    kw = dict(Q=[10.0, 1.0], R=0.05, **options)
    condensed = kp.KoopmanMPC(stable_model(), 20, qp_form="condensed", **kw)
    structured = kp.KoopmanMPC(stable_model(), 20, qp_form="structured", **kw)
    assert condensed.hessian_condition < CONDITION_LIMIT
    model, x, saturated, beyond = stable_model(), np.array([0.55, -0.1]), 0, 0
    u_ref = 0.02 * np.ones((20, 1))
    for k in range(15):
        offset = np.array([0.01, -0.005]) if options.get("cost") != "lifted" else None
        u_c = condensed(x, REF[k: k + 21], u_ref, offset=offset)
        u_s = structured(x, REF[k: k + 21], u_ref, offset=offset)
        assert condensed.stats.success and structured.stats.success
        np.testing.assert_allclose(structured.plan, condensed.plan, atol=1e-6)
        np.testing.assert_allclose(u_s, u_c, atol=1e-6)
        saturated += np.any(np.isclose(np.abs(condensed.plan), 0.4, atol=1e-7))
        predicted = model.predict(x, condensed.plan)[1:] + (0 if offset is None else offset)
        beyond += np.any(np.abs(predicted) > np.array(kw["x_max"]) + 1e-6)
        x = (model.A @ model.lift(x) + model.B @ u_c)[:2]
    assert 0 < saturated
    if options.get("state_constraints") != "hard":
        assert 0 < beyond           # the slacks are used: the soft bounds are crossed in the predictions


def test_the_warm_start_is_the_solution_shifted_and_a_failure_applies_the_shifted_plan():
    model = stable_model()
    mpc = kp.KoopmanMPC(model, 5, Q=1.0, R=0.1, u_min=-0.01, u_max=0.01, x_min=[-0.05, -np.inf],
                        x_max=[0.05, np.inf], state_constraints="hard", R_delta=0.1, qp_form="structured")
    mpc(np.zeros(2), np.zeros((6, 2)))
    assert mpc.stats.success
    plan = mpc.plan.copy()
    np.testing.assert_allclose(mpc.engine.qp.plan(mpc.engine.z), shift_one_step(plan))
    u = mpc(np.array([0.5, 0.5]), np.zeros((6, 2)))     # no input this small keeps |x1| <= 0.05
    assert not mpc.stats.success
    np.testing.assert_allclose(u, plan[1])
    np.testing.assert_allclose(mpc.plan, shift_one_step(plan))


def test_predictions_far_larger_than_their_data():
    """y+ = 1.5 y + 0.1 u from y = 1 with |u| <= 0.01: whatever the inputs, y_N is about 1.5^N,
    and the optimum pushes back all the way (u = -0.01). The first try, scaled by the data (about
    2), stops at HPIPM's iteration limit for 1.5^20 = 3325 (its absolute tolerances) and on its
    minimum step for 1.5^25 = 25251 (cut off by the stand-in for infinity): both are solved again
    at the iterate's size, and say so. At 1.5^30 = 191751 the second try does not converge
    either: a counted failure, the fallback applied."""
    x = ca.SX.sym("x", 1)
    identity = ca.Function("lift", [x], [x])
    model = kp.LiftedModel(identity, identity, A=[[1.5]], B=[[0.1]], C=[[1.0]], dt=0.1)

    def solve(N):
        mpc = kp.KoopmanMPC(model, N, Q=1.0, R=1.0, u_min=-0.01, u_max=0.01, qp_form="structured")
        return mpc, mpc([1.0], np.zeros((N + 1, 1)))

    for N, first in ((20, "ended with 1)"), (25, "ended with 2)")):
        mpc, _ = solve(N)
        assert mpc.stats.success and "second try" in mpc.stats.status and first in mpc.stats.status
        np.testing.assert_allclose(mpc.plan, -0.01, atol=1e-6)
    mpc, u = solve(30)
    assert not mpc.stats.success and "second try" in mpc.stats.status
    np.testing.assert_array_equal(u, [0.0])


@pytest.mark.parametrize("units", [1e-3, 1e2])
def test_the_structured_solution_does_not_depend_on_the_units(units):
    """States in other units (values ``units`` times larger), weights converted: the same plan, to
    1e-6 (seen: 3e-11). The QP is equilibrated once and scaled by each step's data, so HPIPM's
    absolute tolerances and its stand-in for infinity follow the units. (At 1e3 the plan's last
    inputs were 4e-6 off: a limit of the scaling, stated in docs/structured-qp.rst.)"""
    model, s = stable_model(), units
    x, y = ca.SX.sym("x", 2), ca.SX.sym("y", 3)
    lift = ca.Function("lift", [x], [ca.vertcat(x, x[0] ** 2 / s)])
    decode = ca.Function("decode", [y], [y[:2]])
    scaled = kp.LiftedModel(lift, decode, model.A, s * model.B, C=model.C, dt=0.1)     # y' = s y, same u
    kw = dict(R=0.05, u_min=-0.4, u_max=0.4, R_delta=0.1, qp_form="structured")
    plain = kp.KoopmanMPC(model, 20, Q=[10.0, 1.0], **kw)
    converted = kp.KoopmanMPC(scaled, 20, Q=np.array([10.0, 1.0]) / s**2, **kw)
    x0 = np.array([0.3, -0.1])
    plain(x0, REF[:21])
    converted(s * x0, s * REF[:21])
    assert plain.stats.success and converted.stats.success
    assert np.any(np.isclose(np.abs(plain.plan), 0.4))          # the input bounds are reached
    np.testing.assert_allclose(converted.plan, plain.plan, atol=1e-6)


def test_auto_chooses_by_the_condition_number(caplog):
    well = kp.KoopmanMPC(stable_model(), 20, Q=[10.0, 1.0], R=0.05, **SOFT)
    assert well.qp_form == "condensed" and well.hessian_condition < CONDITION_LIMIT
    assert choose_qp_form("auto", 10 * CONDITION_LIMIT) == "structured"
    assert choose_qp_form("auto", np.inf) == "structured"
    assert choose_qp_form("auto", CONDITION_LIMIT / 10) == "condensed"
    assert choose_qp_form("structured", 1.0) == "structured"
    with caplog.at_level(logging.WARNING, logger="koopoc.mpc.structured"):
        assert choose_qp_form("condensed", 10 * CONDITION_LIMIT) == "condensed"
    assert "condition number" in caplog.text
    # a bilinear model solves its condensed sequence of QPs whatever "auto" would say
    bilinear = stable_model(N=0.01 * np.ones((1, 3, 3)))
    assert kp.KoopmanMPC(bilinear, 10, Q=1.0, R=0.1).qp_form == "condensed"


def test_bad_qp_form_values_raise():
    expected = r"qp_form: expected one of \['auto', 'condensed', 'structured'\], got 'sparse'"
    with pytest.raises(kp.KoopocError, match=expected):
        kp.KoopmanMPC(stable_model(), 5, Q=1.0, R=1.0, qp_form="sparse")
    with pytest.raises(kp.KoopocError, match=r"qp_form: expected one of .*, got None"):
        kp.KoopmanMPC(stable_model(), 5, Q=1.0, R=1.0, qp_form=None)
    bilinear = stable_model(N=0.01 * np.ones((1, 3, 3)))
    with pytest.raises(kp.KoopocError, match="qp_form: 'structured' is available on linear models"):
        kp.KoopmanMPC(bilinear, 5, Q=1.0, R=1.0, qp_form="structured")
    with pytest.raises(kp.KoopocError, match="qp_form: 'structured' is available on linear models"):
        kp.KoopmanMPC(stable_model(), 5, Q=1.0, R=1.0, qp_form="structured", prediction="relifted")
