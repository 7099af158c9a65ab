"""Closed loop on measurements: simulate(measurement=, noise_std=, seed=, estimator=), and the
cart-pole held upright by Koopman MPC on a Kalman filter's estimate with its rates unmeasured."""
import numpy as np
import pytest

import koopoc as kp
from koopoc.errors import KoopocError

UPRIGHT = np.array([0.0, 0.0, np.pi, 0.0])
JUDGED = [0.05, np.inf, 0.05, np.inf]            # |x| and |theta - pi|, as examples/02 judges the swing-up


class Recorder:
    """A controller that records what it was shown and pushes back on the first state."""
    horizon = 0

    def __init__(self):
        self.seen = []

    def reset(self):
        self.seen = []

    def __call__(self, x, window):
        self.seen.append(np.array(x))
        return -0.5 * np.array(x[:1])


def integrator():
    return kp.plants.BlackBox(lambda x, u: np.array([x[0] + 0.1 * x[1], x[1] + 0.1 * u[0]]), nx=2, nu=1, dt=0.1)


def test_a_seed_gives_identical_noise_and_another_seed_other_noise():
    plant, ref = integrator(), np.zeros((21, 2))
    runs = [kp.simulate(plant, Recorder(), [1.0, 0.0], ref, noise_std=[0.1, 0.2], seed=s) for s in (7, 7, 8)]
    np.testing.assert_array_equal(runs[0].measurements, runs[1].measurements)
    np.testing.assert_array_equal(runs[0].x, runs[1].x)
    assert not np.allclose(runs[0].measurements, runs[2].measurements)
    # the noise is what the seed's generator draws, scaled per channel, on the true state
    v = np.random.default_rng(7).standard_normal((20, 2)) * [0.1, 0.2]
    np.testing.assert_allclose(runs[0].measurements, runs[0].x[:-1] + v, rtol=0, atol=1e-14)


def test_the_controller_sees_only_the_measurements_or_the_estimate():
    plant, ref = integrator(), np.zeros((11, 2))
    ctrl = Recorder()
    res = kp.simulate(plant, ctrl, [1.0, 0.0], ref, noise_std=0.05, seed=0)
    np.testing.assert_array_equal(np.array(ctrl.seen), res.measurements)
    assert res.estimates is None and "estimate_rmse_per_state" not in res.metrics
    plain = kp.simulate(plant, ctrl, [1.0, 0.0], ref)
    assert plain.measurements is None
    np.testing.assert_array_equal(np.array(ctrl.seen), plain.x[:-1])
    # with only the position measured, a Kalman filter on the exact model gives the controller its state
    data = kp.data.random_excitation(plant, 10, 20, x0_low=-1, x0_high=1, u_low=-1, u_high=1, seed=0)
    model = kp.EDMD(kp.dictionaries.Identity()).fit(data)
    kf = kp.KalmanFilter(model, ["x0"], noise_std=0.05, process_cov=1e-6 * np.eye(2), steady_state=False,
                         P0=np.eye(2))
    res = kp.simulate(plant, ctrl, [1.0, 0.0], ref, measurement=["x0"], noise_std=0.05, seed=0, estimator=kf)
    assert res.measurements.shape == (10, 1) and res.estimates.shape == (10, 2)
    np.testing.assert_array_equal(np.array(ctrl.seen), res.estimates)
    assert set(res.metrics["estimate_rmse_per_state"]) == {"x0", "x1"}


def test_measurement_refusals_name_the_field():
    plant, ref, ctrl = integrator(), np.zeros((5, 2)), Recorder()
    with pytest.raises(KoopocError, match="estimator: a measurement of 1 values that is not the state itself"):
        kp.simulate(plant, ctrl, [1.0, 0.0], ref, measurement=[0], noise_std=0.1)
    with pytest.raises(KoopocError, match="noise_std: expected a number >= 0 or 2"):
        kp.simulate(plant, ctrl, [1.0, 0.0], ref, noise_std=[0.1, 0.1, 0.1])
    with pytest.raises(KoopocError, match="noise_std: expected a number >= 0"):
        kp.simulate(plant, ctrl, [1.0, 0.0], ref, noise_std=-0.1)
    with pytest.raises(KoopocError, match="seed: expected a non-negative integer"):
        kp.simulate(plant, ctrl, [1.0, 0.0], ref, noise_std=0.1, seed=1.5)
    with pytest.raises(KoopocError, match="estimator: expected reset"):
        kp.simulate(plant, ctrl, [1.0, 0.0], ref, measurement=[0], noise_std=0.1, estimator=object())
    model = kp.EDMD(kp.dictionaries.Identity()).fit(
        kp.data.random_excitation(plant, 5, 10, x0_low=-1, x0_high=1, u_low=-1, u_high=1, seed=0))
    kf = kp.KalmanFilter(model, [0, 1], noise_std=0.1, process_cov=1e-4 * np.eye(2))
    with pytest.raises(KoopocError, match="estimator: expected a filter of the 1 measured values, got one of 2"):
        kp.simulate(plant, ctrl, [1.0, 0.0], ref, measurement=[0], noise_std=0.1, estimator=kf)


def upright_problem(seed=0):
    """An affine DMDc model of the cart-pole near upright (Polynomial(1) with a constant feature,
    upright held fixed), from 200 short random runs; Koopman MPC on it."""
    pole = kp.plants.CartPole(dt=0.05)
    spread = np.array([0.3, 0.3, 0.2, 0.3])
    data = kp.data.random_excitation(pole, 200, 10, x0_low=UPRIGHT - spread, x0_high=UPRIGHT + spread,
                                     u_low=-1, u_high=1, hold=3, seed=seed)
    model = kp.EDMD(kp.dictionaries.Polynomial(1, include_constant=True), equilibria=[(UPRIGHT, [0.0])]).fit(data)
    mpc = kp.KoopmanMPC(model, 20, Q=[10, 1, 10, 1], R=1e-2, u_min=-2, u_max=2)
    return pole, data, model, mpc


def test_estimator_fed_koopman_mpc_balances_the_cartpole_as_the_full_state_one_does():
    pole, data, model, mpc = upright_problem()
    ref = np.tile(UPRIGHT, (101, 1))
    kf = kp.KalmanFilter(model, ["x", "theta"], noise_std=[0.005, 0.01], data=data, x0=UPRIGHT)
    for x0 in (UPRIGHT + [0.2, 0.0, 0.15, 0.0], UPRIGHT + [-0.1, 0.2, -0.1, 0.3]):
        full = kp.simulate(pole, mpc, x0, ref)
        assert full.holds_over_last(JUDGED, 1.0) and full.settling_time(JUDGED) < 3.0
        for seed in (0, 1):
            est = kp.simulate(pole, mpc, x0, ref, measurement=["x", "theta"], noise_std=[0.005, 0.01], seed=seed,
                              estimator=kf)
            assert not est.diverged and est.metrics["failed_solves"] == 0
            assert est.holds_over_last(JUDGED, 1.0), (x0, seed, est.x[-5:])
            # the unmeasured rates are estimated, after the start-up, to a fraction of their swing
            err = est.estimates[40:] - est.x[40:-1]
            assert np.sqrt(np.mean(err[:, 3] ** 2)) < 0.3 * np.abs(est.x[:, 3]).max()


def test_with_the_angle_alone_the_pole_is_held_up_and_the_cart_stays_on_its_track():
    pole, data, model, _ = upright_problem()
    # the cart's position is not revealed by the angle (the dynamics do not depend on it): weighted lightly
    mpc = kp.KoopmanMPC(model, 20, Q=[1, 1, 10, 1], R=1e-2, u_min=-2, u_max=2)
    kf = kp.KalmanFilter(model, ["theta"], noise_std=0.01, data=data, x0=UPRIGHT)
    ref = np.tile(UPRIGHT, (101, 1))
    for x0 in (UPRIGHT + [0.2, 0.0, 0.15, 0.0], UPRIGHT + [-0.1, 0.2, -0.1, 0.3]):
        assert kp.simulate(pole, mpc, x0, ref).holds_over_last(JUDGED, 1.0)
        for seed in (0, 1):
            est = kp.simulate(pole, mpc, x0, ref, measurement=["theta"], noise_std=0.01, seed=seed, estimator=kf)
            assert est.holds_over_last([np.inf, np.inf, 0.05, np.inf], 1.0), (x0, seed, est.x[-5:])
            assert np.abs(est.x[:, 0]).max() < pole.x_max[0]
