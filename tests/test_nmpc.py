"""NMPC: the compiled path against a plain Opti solve, tracking, swing-up, failures, bad input."""
import casadi as ca
import numpy as np
import pytest

import koopoc as kp
from koopoc.mpc.base import tracking_error


def circle(dt, steps, radius=1.0, rate=0.5):
    t = np.arange(steps + 1) * dt
    x = np.column_stack([radius * np.sin(rate * t), radius * (1 - np.cos(rate * t)), rate * t,
                         np.full_like(t, radius * rate)])
    u = np.column_stack([np.full(steps, rate), np.zeros(steps)])
    return x, u


def plain_opti_solution(plant, N, Q, R, x0, ref, u_ref, u_min, u_max):
    """The same NMPC written directly with Opti and solved once from scratch: the reference."""
    opti = ca.Opti()
    X, U = opti.variable(plant.nx, N + 1), opti.variable(plant.nu, N)
    cost = 0
    for k in range(N):
        opti.subject_to(X[:, k + 1] == plant.F(X[:, k], U[:, k]))
        e = tracking_error(X[:, k + 1], ca.DM(ref[k + 1]), plant.angles)
        cost += ca.bilin(Q, e, e) + ca.bilin(R, U[:, k] - u_ref[k], U[:, k] - u_ref[k])
    opti.subject_to(X[:, 0] == x0)
    opti.subject_to(opti.bounded(u_min, U, u_max))
    opti.minimize(cost)
    opti.solver("ipopt", {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-12}})
    return np.asarray(opti.solve().value(U[:, 0])).reshape(-1)


def test_compiled_nmpc_matches_plain_opti():
    car = kp.plants.DubinsCar(dt=0.05)
    Q, R = np.diag([10.0, 10.0, 1.0, 1.0]), 0.1 * np.eye(2)
    ref, u_ref = circle(0.05, 10, rate=0.8)
    lo, hi = np.array([-0.5, -1.0]), np.array([0.5, 1.0])   # omega bound active: rate 0.8 > 0.5
    nmpc = kp.NMPC(car, 10, Q, R, u_min=lo, u_max=hi, ipopt_options={"tol": 1e-12})
    x0 = np.array([0.05, -0.05, 0.1, 0.3])
    u = nmpc(x0, ref, u_reference=u_ref)
    assert nmpc.stats.success
    expected = plain_opti_solution(car, 10, Q, R, x0, ref, u_ref, lo, hi)
    np.testing.assert_allclose(u, expected, atol=1e-6)
    assert u[0] == pytest.approx(0.5, abs=1e-6)


def test_dubins_tracking_mae_below_1e3():
    car = kp.plants.DubinsCar(dt=0.01)
    data = kp.data.dubins_bezier(car, n_traj=2, n_points=301, seed=3)
    x_ref, u_ref = data[0]
    nmpc = kp.NMPC(car, 20, Q=[100, 100, 10, 10], R=[1e-2, 1e-2])
    res = kp.simulate(car, nmpc, x_ref[0], x_ref, steps=len(u_ref) - 20, u_reference=u_ref)
    assert res.metrics["failed_solves"] == 0
    assert res.metrics["mae"] <= 1e-3


def test_dubins_recovers_from_an_offset_start():
    car = kp.plants.DubinsCar(dt=0.05)
    ref, u_ref = circle(0.05, 120)
    nmpc = kp.NMPC(car, 20, Q=[10, 10, 1, 1], R=[1e-2, 1e-2])
    res = kp.simulate(car, nmpc, ref[0] + [0.2, -0.2, 0.3, 0.0], ref, u_reference=u_ref)
    # judged before the padded end of the reference (a pose held still at v = 0.5 is unreachable)
    assert np.all(np.abs(res.error[80:100]) < 1e-2)


@pytest.mark.parametrize("target", [0.0, 1.0])
@pytest.mark.slow
def test_cartpole_swing_up_from_rest(target):
    pole = kp.plants.CartPole(dt=0.05)
    nmpc = kp.NMPC(pole, 60, Q=[10, 1, 10, 1], R=1e-2)
    ref = np.tile([target, 0.0, np.pi, 0.0], (161, 1))
    res = kp.simulate(pole, nmpc, np.zeros(4), ref)
    tol = [0.05, np.inf, 0.05, np.inf]
    assert res.holds_over_last(tol, 1.0)
    assert res.settling_time(tol) < 7.0
    assert res.metrics["failed_solves"] == 0
    assert np.abs(res.u).max() <= 2.0 + 1e-6
    assert np.abs(res.x[:, 0]).max() <= 1.0 + 1e-6


def test_failed_solve_is_counted_and_the_previous_plan_applied():
    pole = kp.plants.CartPole(dt=0.05)
    nmpc = kp.NMPC(pole, 10, Q=1.0, R=0.1, x_min=[-0.1, -np.inf, -np.inf, -np.inf],
                   x_max=[0.1, np.inf, np.inf, np.inf])
    ref = np.zeros((11, 4))
    nmpc(np.zeros(4), ref)
    assert nmpc.stats.success
    _, plan = nmpc.plan
    # moving at 3 m/s from x = 0.9, the cart cannot be inside |x| <= 0.1 one step later
    far = np.array([0.9, 3.0, 0.0, 0.0])
    u = nmpc(far, ref)
    assert not nmpc.stats.success
    np.testing.assert_allclose(u, plan[1])
    res = kp.simulate(pole, nmpc, far, ref, steps=3)
    assert res.metrics["failed_solves"] == 3
    assert np.all(np.abs(res.u) <= 2.0)


def test_bad_input_raises_koopoc_errors():
    car = kp.plants.DubinsCar(dt=0.05)
    with pytest.raises(kp.KoopocError, match="ipopt_options"):
        kp.NMPC(car, 5, Q=1.0, R=1.0, ipopt_options={"no_such_option": 3})
    with pytest.raises(kp.KoopocError, match="Q"):
        kp.NMPC(car, 5, Q=np.ones(3), R=1.0)
    with pytest.raises(kp.KoopocError, match="R"):
        kp.NMPC(car, 5, Q=1.0, R=-np.eye(2))
    with pytest.raises(kp.KoopocError, match="input bounds"):
        kp.NMPC(car, 5, Q=1.0, R=1.0, u_min=[1.0, 0.0], u_max=[0.0, 1.0])
    with pytest.raises(kp.KoopocError, match="horizon"):
        kp.NMPC(car, 0, Q=1.0, R=1.0)
    with pytest.raises(kp.KoopocError, match="initial_guess"):
        kp.NMPC(car, 5, Q=1.0, R=1.0, initial_guess="magic")
    nmpc = kp.NMPC(car, 5, Q=1.0, R=1.0)
    with pytest.raises(kp.KoopocError, match="reference"):
        nmpc(np.zeros(4), np.zeros((6, 3)))
    with pytest.raises(kp.KoopocError, match="x"):
        nmpc(np.array([0.0, np.nan, 0.0, 0.0]), np.zeros((6, 4)))


def test_output_bounds_hold_along_the_closed_loop():
    """A double integrator asked to reach x1 = 1 while the output y = x1 + 2 x2 stays <= 0.8: it
    must stop short: at rest y = x1, so x1 creeps up to 0.8, its speed held to (0.8 - x1) / 2."""
    import casadi as ca

    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    plant = kp.Plant(ca.vertcat(x[1], u), x=x, u=u, dt=0.1, u_min=-1, u_max=1)
    h = ca.Function("h", [x], [x[0] + 2 * x[1]])
    nmpc = kp.NMPC(plant, 20, Q=[10.0, 0.1], R=0.01, output_bounds=(h, -np.inf, 0.8))
    res = kp.simulate(plant, nmpc, np.zeros(2), np.tile([1.0, 0.0], (161, 1)))
    y = res.x[:, 0] + 2 * res.x[:, 1]
    assert res.metrics["failed_solves"] == 0
    assert y.max() <= 0.8 + 1e-6
    assert res.x[-1, 0] == pytest.approx(0.8, abs=1e-3)
    with pytest.raises(kp.KoopocError, match="output_bounds: expected"):
        kp.NMPC(plant, 5, Q=1.0, R=1.0, output_bounds=(lambda z: z, 0, 1))
