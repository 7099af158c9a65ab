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


# --- a time-delay model in closed loop: kp.DelayObserver gives the controller the delay vector ---

def measured_integrator():
    return kp.plants.BlackBox(lambda x, u: np.array([x[0] + 0.1 * x[1], x[1] + 0.1 * u[0]]), nx=2, nu=1, dt=0.1,
                              state_names=("p", "v"), input_names=("F",))


class WindowRecorder(Recorder):
    """A Recorder that also keeps the reference windows it was given."""
    horizon = 2

    def reset(self):
        super().reset()
        self.windows = []

    def __call__(self, x, window, u_reference=None):
        self.windows.append(np.array(window))
        return super().__call__(x, window)


def test_the_delay_observer_shows_the_controller_the_delay_embedding_of_what_was_measured():
    plant, d = measured_integrator(), 3
    obs = kp.DelayObserver(plant, ["p"], delays=d)
    assert obs.state_names == ("p", "p[k-1]", "p[k-2]", "F[k-1]", "F[k-2]")
    ctrl = WindowRecorder()
    res = kp.simulate(plant, ctrl, [1.0, -0.5], np.zeros((16, 2)), measurement=["p"], noise_std=0.05, seed=3,
                      estimator=obs)
    seen = np.array(ctrl.seen)
    np.testing.assert_array_equal(seen, res.estimates)
    # from the d-th sample on, the same vectors delay_embed makes of the recorded run (the layout
    # the delay model was trained in)
    recorded = kp.Trajectories([res.measurements], [res.u[:-1]], dt=0.1, state_names=("p",), input_names=("F",))
    np.testing.assert_array_equal(seen[d - 1:], kp.data.delay_embed(recorded, d).x_list[0])
    # before it, the history of a plant at rest at the first measurement under u0 = 0
    o = res.measurements[:, 0]
    np.testing.assert_array_equal(seen[0], [o[0], o[0], o[0], 0.0, 0.0])
    np.testing.assert_array_equal(seen[1], [o[1], o[0], o[0], res.u[0, 0], 0.0])
    # the reference reaches the controller in delay coordinates; the result's stays the plant's
    assert ctrl.windows[0].shape == (3, 5) and res.reference.shape == (16, 2)
    assert "estimate_rmse_per_state" not in res.metrics and res.estimate_names == obs.state_names
    # a reset starts the history again: the same seed gives the same run
    again = kp.simulate(plant, WindowRecorder(), [1.0, -0.5], np.zeros((16, 2)), measurement=["p"], noise_std=0.05,
                        seed=3, estimator=obs)
    np.testing.assert_array_equal(again.estimates, res.estimates)
    # with u_reference, each window's past inputs are its rows: row 2 of the window at step k holds
    # u_ref[k + 1], u_ref[k]
    u_ref = np.arange(20.0).reshape(20, 1)
    ctrl = WindowRecorder()
    kp.simulate(plant, ctrl, [1.0, -0.5], np.zeros((16, 2)), u_reference=u_ref, measurement=["p"], noise_std=0.05,
                seed=3, estimator=obs)
    for k in (0, 5):
        np.testing.assert_array_equal(ctrl.windows[k][2, 3:], [k + 1, k])


def test_the_reference_in_delay_coordinates():
    obs = kp.DelayObserver(measured_integrator(), ["p"], delays=3, u0=[0.5])
    window = np.column_stack([[1.0, 2.0, 3.0], [9.0, 9.0, 9.0]])      # p = 1, 2, 3; v is not measured
    np.testing.assert_array_equal(obs.reference(window), [[1, 1, 1, 0.5, 0.5], [2, 1, 1, 0.5, 0.5],
                                                          [3, 2, 1, 0.5, 0.5]])
    # the past inputs are the reference inputs of the rows before (before the first, the first)
    np.testing.assert_array_equal(obs.reference(window, [[10.0], [20.0], [30.0]])[:, 3:],
                                  [[10, 10], [10, 10], [20, 10]])
    # d = 1: the measured states themselves
    np.testing.assert_array_equal(kp.DelayObserver(measured_integrator(), ["v"], 1).reference(window), [[9], [9], [9]])


def test_delay_observer_refusals_name_the_field():
    plant = measured_integrator()
    with pytest.raises(KoopocError, match="^measurement: expected state indices in"):
        kp.DelayObserver(plant, ["theta"], delays=2)
    with pytest.raises(KoopocError, match="^delays: expected a positive integer, got 0"):
        kp.DelayObserver(plant, ["p"], delays=0)
    with pytest.raises(KoopocError, match=r"^u0: expected shape \(1\), got \(2,\)"):
        kp.DelayObserver(plant, ["p"], delays=2, u0=[0.0, 0.0])
    with pytest.raises(KoopocError, match="^plant: expected a plant with integer nx"):
        kp.DelayObserver(object(), ["p"], delays=2)
    obs, ref = kp.DelayObserver(plant, ["p"], delays=2), np.zeros((5, 2))
    with pytest.raises(KoopocError, match=r"^estimator: expected one built on the measurement simulate is given, "
                                          r"H = \[\[0.0, 1.0\]\], got H = \[\[1.0, 0.0\]\]"):
        kp.simulate(plant, Recorder(), [1.0, 0.0], ref, measurement=["v"], noise_std=0.1, estimator=obs)
    # a model of another delay vector than the observer's
    data = kp.data.random_excitation(plant, 5, 10, x0_low=-1, x0_high=1, u_low=-1, u_high=1, seed=0)
    model = kp.EDMD(kp.dictionaries.Delay(3, observed=["p"])).fit(data)
    mpc = kp.KoopmanMPC(model, 5, Q=[1, 0, 0, 0, 0], R=0.1)
    with pytest.raises(KoopocError, match=r"^state_names: expected controller.model's to be the estimator's "
                                          r"\('p', 'p\[k-1\]', 'F\[k-1\]'\), got \('p', 'p\[k-1\]', 'p\[k-2\]'"):
        kp.simulate(plant, mpc, [1.0, 0.0], ref, measurement=["p"], noise_std=0.1, estimator=obs)

    class Unnamed:
        def reset(self):
            pass

        def update(self, o):
            return np.zeros(3)

        def predict(self, u):
            pass

        def reference(self, window, u_reference=None):
            return np.zeros((len(window), 3))

    with pytest.raises(KoopocError, match="^estimator: one with reference.. gives the controller a state of its own "
                                          "and must name it in state_names, got None on Unnamed"):
        kp.simulate(plant, Recorder(), [1.0, 0.0], ref, measurement=["p"], noise_std=0.1, estimator=Unnamed())


def pendulum():
    """The torque-limited pendulum of examples/08, theta from upright: it can hold itself still only
    within 0.53 rad of upright."""
    import casadi as ca

    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    return kp.Plant(ca.vertcat(x[1], 9.81 * ca.sin(x[0]) - 0.1 * x[1] + u[0]), dt=0.05, x=x, u=u,
                    state_names=("theta", "omega"), input_names=("tau",), u_min=-5.0, u_max=5.0, name="pendulum")


def test_the_pendulum_is_held_upright_from_its_noisy_angle_alone_as_with_its_full_state():
    plant = pendulum()
    data = kp.data.random_excitation(plant, 150, 15, x0_low=[-0.6, -1.5], x0_high=[0.6, 1.5], u_low=-5, u_high=5,
                                     hold=3, seed=0)
    rng = np.random.default_rng(100)
    angles = kp.Trajectories([x[:, :1] + 0.01 * rng.standard_normal((len(x), 1)) for x in data.x_list],
                             data.u_list, data.dt, state_names=("theta",), input_names=("tau",))
    lift = kp.dictionaries.Polynomial(1, include_constant=False)
    full = kp.EDMD(lift, equilibria=[(np.zeros(2), [0.0])], regularization=1e-9).fit(data)
    mpc = kp.KoopmanMPC(full, 20, Q=[10, 0], R=1e-2, plant=plant)
    kf = kp.KalmanFilter(full, ["theta"], noise_std=0.01, data=data, x0=np.zeros(2))
    delay = kp.EDMD(kp.dictionaries.Delay(2, lift), regularization=1e-9).fit(angles)
    delay_mpc = kp.KoopmanMPC(delay, 20, Q=[10, 0, 0], R=1e-2, u_min=-5, u_max=5)
    obs = kp.DelayObserver(plant, ["theta"], delays=2)
    ref, judged = np.zeros((101, 2)), [0.05, np.inf]
    for x0 in ([0.5, 0.0], [0.2, 0.8]):          # tilted near the torque's limit; tilted and falling
        runs = {"full state": kp.simulate(plant, mpc, x0, ref)}
        for seed in (0, 1):
            runs[f"kf {seed}"] = kp.simulate(plant, mpc, x0, ref, measurement=["theta"], noise_std=0.01, seed=seed,
                                             estimator=kf)
            runs[f"delay {seed}"] = kp.simulate(plant, delay_mpc, x0, ref, measurement=["theta"], noise_std=0.01,
                                                seed=seed, estimator=obs)
        for name, res in runs.items():
            assert res.metrics["failed_solves"] == 0 and not res.diverged, (x0, name)
            # |theta| < 0.05 rad over the last second, reached within 3 s (about 1-2.5 s measured)
            assert res.holds_over_last(judged, 1.0) and res.settling_time(judged) < 3.0, (x0, name, res.x[-5:])
    # without its history (d = 1) the model has no rate: the same controller does not hold the pendulum
    blind = kp.EDMD(kp.dictionaries.Delay(1, lift), regularization=1e-9).fit(angles)
    res = kp.simulate(plant, kp.KoopmanMPC(blind, 20, Q=[10], R=1e-2, u_min=-5, u_max=5), [0.5, 0.0], ref,
                      measurement=["theta"], noise_std=0.01, seed=0, estimator=kp.DelayObserver(plant, ["theta"], 1))
    assert not res.holds_over_last(judged, 1.0)
