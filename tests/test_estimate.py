"""Kalman filters on lifted models (koopoc.koopman.estimate) against references: scipy's DARE,
python-control's dlqe, a hand-written time-varying filter, and the residuals computed by hand."""
import casadi as ca
import control
import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

import koopoc as kp
from koopoc.errors import KoopocError
from koopoc.koopman.estimate import measurement_matrix, one_step_residuals, residual_covariance

A2 = np.array([[0.99, 0.1], [-0.1, 0.99]])       # a lightly damped oscillator, position measured
B2 = np.array([[0.0], [0.1]])


def oscillator_data(n_traj=20, T=30, noise=1e-3, seed=0):
    rng = np.random.default_rng(seed)
    U = rng.normal(size=(n_traj, T, 1))
    X = np.zeros((n_traj, T + 1, 2))
    X[:, 0] = rng.normal(size=(n_traj, 2))
    for t in range(T):
        X[:, t + 1] = X[:, t] @ A2.T + U[:, t] @ B2.T + noise * rng.normal(size=(n_traj, 2))
    return kp.Trajectories(X, U, dt=0.1, state_names=("p", "v"))


def linear_model(A, B, C=None, N=None, angles=()):
    nx, k = (A.shape[0], A.shape[0]) if C is None else C.shape
    x, y = ca.SX.sym("x", nx), ca.SX.sym("y", k)
    C = np.eye(k) if C is None else C
    lift = ca.Function("lift", [x], [x]) if nx == k else None
    return kp.LiftedModel(lift, ca.Function("decode", [y], [ca.mtimes(ca.DM(C), y)]), A, B, C, dt=0.1, N=N,
                          angles=angles)


def test_measurement_matrix_by_index_name_and_matrix():
    names = ("x", "xdot", "theta", "thetadot")
    assert measurement_matrix(None, 2).tolist() == [[1, 0], [0, 1]]
    assert measurement_matrix(["theta", 0], 4, names).tolist() == [[0, 0, 1, 0], [1, 0, 0, 0]]
    H = [[1.0, 0.0, 0.5, 0.0]]
    assert np.array_equal(measurement_matrix(H, 4), H)
    with pytest.raises(KoopocError, match="measurement: expected state indices"):
        measurement_matrix(["phi"], 4, names)
    with pytest.raises(KoopocError, match="measurement: expected shape"):
        measurement_matrix([[1.0, 0.0]], 4)
    with pytest.raises(KoopocError, match="no zero row"):
        measurement_matrix([[0.0, 0.0, 0.0, 0.0]], 4)


def test_residual_covariance_is_the_second_moment_of_the_hand_computed_residuals():
    data = oscillator_data()
    model = kp.EDMD(kp.dictionaries.Polynomial(2)).fit(data)
    R = []
    for x, u in data:
        Y = np.asarray(model.lift_function.map(len(x))(x.T)).T
        R.append(Y[1:] - Y[:-1] @ model.A.T - u @ model.B.T)
    R = np.concatenate(R)
    np.testing.assert_allclose(one_step_residuals(model, data), R, rtol=0, atol=1e-12)
    np.testing.assert_allclose(residual_covariance(model, data), R.T @ R / len(R), rtol=1e-12, atol=1e-16)
    # the fit leaves (about) the noise it was given in the state rows: std 1e-3
    np.testing.assert_allclose(np.sqrt(np.diag(residual_covariance(model, data))[:2]), 1e-3, rtol=0.1)


def test_steady_state_gain_matches_scipy_dare_and_control_dlqe():
    data = oscillator_data()
    model = kp.EDMD(kp.dictionaries.Identity()).fit(data)
    kf = kp.KalmanFilter(model, measurement=["p"], noise_std=0.02, data=data)
    W, V, H = residual_covariance(model, data), np.array([[0.02**2]]), np.array([[1.0, 0.0]])
    np.testing.assert_allclose(kf.W, W, rtol=1e-12)
    P = solve_discrete_are(model.A.T, H.T, W, V)
    np.testing.assert_allclose(kf.P, P, rtol=1e-9)
    np.testing.assert_allclose(kf.gain, P @ H.T @ np.linalg.inv(H @ P @ H.T + V), rtol=1e-9)
    L_pred, P_dlqe, _ = control.dlqe(model.A, np.eye(2), H, W, V)     # x+ = A x + B u + L (o - H x)
    np.testing.assert_allclose(model.A @ kf.gain, L_pred, rtol=1e-7)
    np.testing.assert_allclose(kf.P, P_dlqe, rtol=1e-7)


def test_time_varying_filter_converges_to_the_steady_state_gain_and_matches_a_hand_written_one():
    data = oscillator_data()
    model = kp.EDMD(kp.dictionaries.Identity()).fit(data)
    steady = kp.KalmanFilter(model, ["p"], noise_std=0.02, data=data)
    tv = kp.KalmanFilter(model, ["p"], noise_std=0.02, data=data, steady_state=False, x0=[0.5, 0.0])
    rng = np.random.default_rng(1)
    O, U = rng.normal(size=(501, 1)), rng.normal(size=(500, 1))
    X_hat = tv.filter(O, U)
    # the reference: the textbook filter, written out
    A, B, H, W, V = model.A, model.B, np.array([[1.0, 0.0]]), tv.W, tv.V
    y, P, ref = np.array([0.5, 0.0]), tv.P0.copy(), []
    for k in range(501):
        S = H @ P @ H.T + V
        L = P @ H.T @ np.linalg.inv(S)
        y, P = y + L @ (O[k] - H @ y), (np.eye(2) - L @ H) @ P
        ref.append(y)
        if k < 500:
            y, P = A @ y + B @ U[k], A @ P @ A.T + W
    np.testing.assert_allclose(X_hat, np.array(ref), rtol=1e-9, atol=1e-12)
    # after 500 steps the a posteriori covariance is the steady filter's, (I - L H) P
    np.testing.assert_allclose(tv.P, (np.eye(2) - steady.gain @ H) @ steady.P, rtol=1e-6)


def test_bilinear_filter_is_the_exact_kalman_filter_of_the_input_varying_transition():
    N = np.array([[[0.0, 0.05], [-0.05, 0.0]]])
    model = linear_model(A2, B2, N=N)
    kf = kp.KalmanFilter(model, [0], noise_std=0.1, process_cov=1e-4 * np.eye(2), P0=np.eye(2), x0=[1.0, 0.0])
    assert not kf.steady_state and kf.gain is None
    y, P, H = np.array([1.0, 0.0]), np.eye(2), np.array([[1.0, 0.0]])
    rng = np.random.default_rng(2)
    for k in range(30):
        o, u = rng.normal(size=1), rng.normal(size=1)
        L = P @ H.T / (H @ P @ H.T + 0.01)
        y, P = y + L @ (o - H @ y), (np.eye(2) - L @ H) @ P
        np.testing.assert_allclose(kf.update(o), y, rtol=1e-10, atol=1e-13)
        F = A2 + u[0] * N[0]
        y, P = F @ y + B2 @ u, F @ P @ F.T + 1e-4 * np.eye(2)
        kf.predict(u)
        np.testing.assert_allclose(kf.P, P, rtol=1e-10)
    with pytest.raises(KoopocError, match="steady_state: a bilinear model"):
        kp.KalmanFilter(model, [0], noise_std=0.1, process_cov=1e-4 * np.eye(2), steady_state=True)


def test_extended_filter_linearises_a_decoder_read_out():
    # y = x, decode(y) = (y0 + y0^3 / 3, y1): the measurement p = y0 + y0^3 / 3 is nonlinear in y
    x, y = ca.SX.sym("x", 2), ca.SX.sym("y", 2)
    decode = ca.Function("decode", [y], [ca.vertcat(y[0] + y[0] ** 3 / 3, y[1])])
    model = kp.LiftedModel(ca.Function("lift", [x], [x]), decode, A2, B2, None, dt=0.1)
    kf = kp.KalmanFilter(model, [0], noise_std=0.1, process_cov=1e-4 * np.eye(2), P0=0.5 * np.eye(2))
    assert "extended" in repr(kf)
    y0, P = kf.y.copy(), 0.5 * np.eye(2)
    Hy = np.array([[1 + y0[0] ** 2, 0.0]])
    L = P @ Hy.T / (Hy @ P @ Hy.T + 0.01)
    x_hat = kf.update([0.3])
    y1 = y0 + L @ (np.array([0.3]) - (y0[0] + y0[0] ** 3 / 3))
    np.testing.assert_allclose(kf.y, y1, rtol=1e-12)
    np.testing.assert_allclose(x_hat, [y1[0] + y1[0] ** 3 / 3, y1[1]], rtol=1e-12)
    with pytest.raises(KoopocError, match="decoder only"):
        kp.KalmanFilter(model, [0], noise_std=0.1, process_cov=np.eye(2), steady_state=True)


def test_filter_estimates_the_unmeasured_rate_of_a_simulated_oscillator():
    data = oscillator_data(noise=1e-3)
    model = kp.EDMD(kp.dictionaries.Identity()).fit(data)
    kf = kp.KalmanFilter(model, ["p"], noise_std=0.02, data=data, x0=[0.0, 0.0])
    rng = np.random.default_rng(3)
    x, X, O, U = np.array([1.0, -0.5]), [], [], rng.normal(size=(300, 1))
    for k in range(301):
        X.append(x)
        O.append(x[:1] + 0.02 * rng.normal(size=1))
        if k < 300:
            x = A2 @ x + B2 @ U[k] + 1e-3 * rng.normal(size=2)
    err = kf.filter(O, U) - np.array(X)
    # after the start-up, the rate is known to a fraction of its spread (std about 0.7)
    assert np.sqrt(np.mean(err[100:, 1] ** 2)) < 0.05
    assert np.sqrt(np.mean(err[100:, 0] ** 2)) < 0.02        # better than the sensor itself


def test_measured_angle_innovation_is_wrapped():
    model = linear_model(np.eye(1), np.zeros((1, 1)), angles=(0,))
    kf = kp.KalmanFilter(model, [0], noise_std=0.1, process_cov=[[0.01]], x0=[np.pi - 0.05])
    x_hat = kf.update([-np.pi + 0.05])          # 0.1 rad ahead across +-pi, not 2 pi - 0.1 behind
    assert np.pi - 0.05 < x_hat[0] < np.pi + 0.05


def test_refusals_name_the_field():
    data = oscillator_data(n_traj=3)
    model = kp.EDMD(kp.dictionaries.Identity()).fit(data)
    with pytest.raises(KoopocError, match="data, process_cov: expected exactly one"):
        kp.KalmanFilter(model, [0], noise_std=0.1)
    with pytest.raises(KoopocError, match="noise_std: expected positive"):
        kp.KalmanFilter(model, [0], noise_std=0.0, data=data)
    with pytest.raises(KoopocError, match="noise_std: expected a positive number or 1"):
        kp.KalmanFilter(model, [0], noise_std=[0.1, 0.1], data=data)
    with pytest.raises(KoopocError, match="process_cov: expected a symmetric positive semidefinite"):
        kp.KalmanFilter(model, [0], noise_std=0.1, process_cov=[[1.0, 0.0], [0.0, -1.0]])
    with pytest.raises(KoopocError, match="data: expected nx=2"):
        kp.KalmanFilter(model, [0], noise_std=0.1, data=kp.Trajectories(np.zeros((1, 3, 1)), np.zeros((1, 2, 1)), 0.1))
    unstable = linear_model(np.diag([1.2, 0.5]), np.ones((2, 1)))     # the growing mode is not measured
    with pytest.raises(KoopocError, match="measurement: no steady-state Kalman filter"):
        kp.KalmanFilter(unstable, [1], noise_std=0.1, process_cov=np.eye(2))
    kf = kp.KalmanFilter(model, [0], noise_std=0.1, data=data)
    with pytest.raises(KoopocError, match="measurement: expected shape"):
        kf.update([1.0, 2.0])


def test_filter_on_a_delay_model_whose_shifted_entries_have_no_residual():
    # p_{k+1} = 1.8 p_k - 0.9 p_{k-1} + 0.1 u_k + w_k, only p measured: z = (p_k, p_{k-1}, u_{k-1})
    rng = np.random.default_rng(4)
    U = rng.normal(size=(10, 60, 1))
    P = np.zeros((10, 61, 1))
    P[:, 1] = rng.normal(size=(10, 1))
    for k in range(1, 60):
        P[:, k + 1] = 1.8 * P[:, k] - 0.9 * P[:, k - 1] + 0.1 * U[:, k] + 1e-3 * rng.normal(size=(10, 1))
    data = kp.Trajectories(P, U, dt=0.1, state_names=("p",), input_names=("u",))
    lift = kp.dictionaries.Delay(2)
    model = kp.EDMD(lift).fit(data)
    z = lift.embed(data)
    kf = kp.KalmanFilter(model, ["p"], noise_std=0.02, data=z)
    assert kf.W[1, 1] < 1e-20 and kf.W[2, 2] < 1e-20       # p[k-1] and u[k-1] are shifted in exactly
    Z, Uz = z.x_list[0], z.u_list[0]
    O = Z[:, :1] + 0.02 * rng.normal(size=(len(Z), 1))
    kf.reset(Z[0])
    err = kf.filter(O, Uz) - Z
    assert np.sqrt(np.mean(err[10:, 0] ** 2)) < 0.6 * 0.02          # better than the sensor
    np.testing.assert_allclose(err[1:, 2], 0.0, atol=1e-12)         # the applied input is known
