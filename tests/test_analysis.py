"""kp.analysis on hand-built lifted models whose spectra and controllability are known."""
import casadi as ca
import control
import numpy as np
import pytest
from matplotlib.figure import Figure

import koopoc as kp
from koopoc import analysis


def linear_model(A, B, C="identity", dt=0.1):
    A = np.asarray(A, dtype=float)
    k = A.shape[0]
    y = ca.SX.sym("y", k)
    f = ca.Function("f", [y], [y])
    return kp.LiftedModel(f, f, A, B, np.eye(k) if isinstance(C, str) else C, dt=dt)


def rotation(mu, w):
    return mu * np.array([[np.cos(w), np.sin(w)], [-np.sin(w), np.cos(w)]])


def test_diagonal_spectrum_stability_and_rates():
    m = linear_model(np.diag([0.5, 0.9]), [[1.0], [1.0]], dt=0.1)
    np.testing.assert_allclose(analysis.eigenvalues(m), [0.9, 0.5])
    assert analysis.spectral_radius(m) == pytest.approx(0.9)
    assert analysis.is_stable(m)
    np.testing.assert_allclose(analysis.continuous_eigenvalues(m), np.log([0.9, 0.5]) / 0.1)


@pytest.mark.parametrize("mu, stable", [(0.95, True), (1.0, False), (1.02, False)])
def test_rotation_block_eigenvalues_are_mu_exp_plus_minus_iw(mu, stable):
    w, dt = 0.3, 0.05
    m = linear_model(rotation(mu, w), [[1.0], [0.0]], dt=dt)
    lam = analysis.eigenvalues(m)
    np.testing.assert_allclose(np.sort_complex(lam), np.sort_complex(mu * np.exp([1j * w, -1j * w])), atol=1e-14)
    assert analysis.spectral_radius(m) == pytest.approx(mu, rel=1e-14)
    assert analysis.is_stable(m) is stable  # mu = 1: on the unit circle, not stable (eq. 3.31)
    s = analysis.continuous_eigenvalues(m)
    np.testing.assert_allclose(np.sort(s.real), np.log(mu) / dt, atol=1e-12)
    np.testing.assert_allclose(np.sort(s.imag), [-w / dt, w / dt], atol=1e-12)
    assert analysis.controllability_rank(m) == 2


def test_is_stable_tolerance():
    m = linear_model(np.diag([1 - 1e-12, 0.5]), np.zeros((2, 1)))
    assert not analysis.is_stable(m) and analysis.is_stable(m, tol=0.0)
    with pytest.raises(kp.KoopocError, match="tol"):
        analysis.is_stable(m, tol=-1)


def test_zero_and_negative_eigenvalues_map_to_their_log():
    m = linear_model(np.diag([0.0, -0.5]), [[1.0], [1.0]], dt=0.5)
    s = analysis.continuous_eigenvalues(m)
    np.testing.assert_allclose(s[0], (np.log(0.5) + 1j * np.pi) / 0.5)
    assert s[1] == -np.inf


def test_controllability_rank_of_controllable_and_uncontrollable_pairs():
    A = np.diag([0.5, 0.9])
    assert analysis.controllability_rank(linear_model(A, [[1.0], [0.0]])) == 1  # mode 0.9 not reached
    assert analysis.controllability_rank(linear_model(A, [[1.0], [1.0]])) == 2
    assert analysis.controllability_rank(linear_model(0.7 * np.eye(2), [[1.0], [1.0]])) == 1  # repeated mode
    assert analysis.controllability_rank(linear_model(0.7 * np.eye(2), np.eye(2))) == 2
    assert analysis.controllability_rank(linear_model(A, np.zeros((2, 1)))) == 0
    assert not analysis.is_controllable(linear_model(A, [[1.0], [0.0]]))
    # uncontrollable by structure: a block that B never reaches, hidden by a change of basis
    rng = np.random.default_rng(0)
    T = np.linalg.qr(rng.normal(size=(6, 6)))[0]
    A6 = np.block([[rng.normal(size=(4, 4)) * 0.3, rng.normal(size=(4, 2))], [np.zeros((2, 4)), np.diag([0.2, 0.4])]])
    B6 = np.vstack([rng.normal(size=(4, 2)), np.zeros((2, 2))])
    assert analysis.controllability_rank(linear_model(T @ A6 @ T.T, T @ B6)) == 4
    assert analysis.controllability_rank(linear_model(T @ A6 @ T.T, T @ B6), tol=1e-3) == 4


def test_controllability_rank_where_the_controllability_matrix_misleads():
    """Distinct eigenvalues and a full B: controllable, though the Krylov matrix is so
    ill-conditioned that the rank of control.ctrb by SVD comes out short."""
    A, B = np.diag(np.linspace(0.1, 1.9, 20)), np.ones((20, 1))
    assert np.linalg.matrix_rank(control.ctrb(A, B)) < 20
    assert analysis.controllability_rank(linear_model(A, B)) == 20


def test_to_statespace_matches_the_model():
    A, B, C = rotation(0.9, 0.2), np.array([[1.0], [0.5]]), np.array([[1.0, 0.0]])
    x, y = ca.SX.sym("x"), ca.SX.sym("y", 2)
    m = kp.LiftedModel(ca.Function("l", [x], [ca.vertcat(x, 0)]), ca.Function("d", [y], [y[0]]), A, B, C,
                       dt=0.05, state_names=["p"], input_names=["force"])
    sys = analysis.to_statespace(m)
    assert isinstance(sys, control.StateSpace) and sys.dt == 0.05
    np.testing.assert_array_equal(sys.A, A)
    np.testing.assert_array_equal(sys.B, B)
    np.testing.assert_array_equal(sys.C, C)
    np.testing.assert_array_equal(sys.D, [[0.0]])
    assert sys.input_labels == ["force"] and sys.output_labels == ["p"]
    np.testing.assert_allclose(np.sort_complex(sys.poles()), np.sort_complex(analysis.eigenvalues(m)))
    no_c = kp.LiftedModel(m.lift_function, m.decode_function, A, B, None, dt=0.05)
    with pytest.raises(kp.KoopocError, match="linear read-out C"):
        analysis.to_statespace(no_c)


def test_analysis_of_an_edmd_model_recovers_the_plant_spectrum():
    rng = np.random.default_rng(4)
    A, B = rotation(0.97, 0.4), np.array([[0.0], [1.0]])
    U = rng.normal(size=(3, 40, 1))
    X = np.zeros((3, 41, 2))
    X[:, 0] = rng.normal(size=(3, 2))
    for t in range(40):
        X[:, t + 1] = X[:, t] @ A.T + U[:, t] @ B.T
    model = kp.EDMD(kp.dictionaries.Identity()).fit(kp.Trajectories(X, U, dt=0.1))
    np.testing.assert_allclose(np.sort_complex(analysis.eigenvalues(model)),
                               np.sort_complex(0.97 * np.exp([0.4j, -0.4j])), atol=1e-10)
    assert analysis.is_stable(model) and analysis.controllability_rank(model) == 2


def test_plot_eigenvalues_returns_a_figure(tmp_path):
    A = np.zeros((3, 3))
    A[:2, :2], A[2, 2] = rotation(0.9, 0.5), 1.1
    m = linear_model(A, np.ones((3, 1)))
    fig = analysis.plot_eigenvalues(m)
    assert isinstance(fig, Figure)
    fig.savefig(tmp_path / "eig.png")
    assert (tmp_path / "eig.png").stat().st_size > 0
    other = Figure()
    ax = other.add_subplot()
    assert analysis.plot_eigenvalues(m, ax=ax) is other and len(ax.lines) >= 3


def test_bad_model_names_the_field():
    with pytest.raises(kp.KoopocError, match="model: expected a koopoc LiftedModel"):
        analysis.eigenvalues(np.eye(2))
    with pytest.raises(kp.KoopocError, match="tol"):
        analysis.controllability_rank(linear_model(np.eye(2), np.eye(2)), tol=-1.0)


@pytest.mark.slow
def test_analysis_accepts_a_learner_as_koopman_mpc_does():
    data = kp.data.dubins_bezier(n_traj=2, n_points=30, seed=0)
    deep = kp.DeepKoopman(4, 2, num_real=2, num_complex_pairs=1, widths=(8,)).fit(data, epochs=1)
    lifted = deep.to_lifted()
    np.testing.assert_array_equal(kp.analysis.eigenvalues(deep), kp.analysis.eigenvalues(lifted))
    assert kp.analysis.to_statespace(deep).nstates == lifted.k
