"""EDMD and its dictionaries: exact recovery of linear (and Koopman-closed) systems, RBF seeding,
read-outs, Tikhonov shrinkage, the Gram and SVD routes of the regression against numpy.linalg.lstsq,
the numpy features against the CasADi expressions, save/load, evaluation metrics checked by
hand, bad input."""
import casadi as ca
import numpy as np
import pytest

import koopoc as kp
from koopoc.errors import KoopocError
from koopoc.koopman.edmd import (GRAM_COND_MAX, GRAM_CORRECT_ABOVE, equality_constrained, least_squares,
                                 regression_rank)
from koopoc.blas import one_blas_thread
from koopoc.koopman.evaluate import errors_table, koopman_loss, one_step_mse, prediction_errors

D = kp.dictionaries


def random_stable_system(nx=3, nu=2, seed=0, radius=0.9):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(nx, nx))
    A *= radius / np.max(np.abs(np.linalg.eigvals(A)))
    return A, rng.normal(size=(nx, nu))


def linear_data(A, B, n_traj=6, T=50, seed=1, dt=0.1):
    """Noise-free trajectories of x+ = A x + B u from random states with random (exciting) inputs."""
    rng = np.random.default_rng(seed)
    U = rng.normal(size=(n_traj, T, B.shape[1]))
    X = np.zeros((n_traj, T + 1, A.shape[0]))
    X[:, 0] = rng.normal(size=(n_traj, A.shape[0]))
    for t in range(T):
        X[:, t + 1] = X[:, t] @ A.T + U[:, t] @ B.T
    return kp.Trajectories(X, U, dt)


@pytest.fixture(scope="module")
def system():
    A, B = random_stable_system()
    return A, B, linear_data(A, B)


# -- dictionaries ------------------------------------------------------------------------------
def test_polynomial_counts_order_and_values():
    assert D.Polynomial(3).n_features(4) == 34  # thesis section 4.1.3 without the intercept
    assert D.Polynomial(3, include_constant=True).n_features(4) == 35
    x = ca.SX.sym("x", 2)
    f = ca.Function("f", [x], [D.Polynomial(3, include_constant=True).expression(x)])
    a, b = 2.0, -3.0
    expected = [a, b, 1, a * a, a * b, b * b, a**3, a * a * b, a * b * b, b**3]
    np.testing.assert_allclose(f([a, b]).full().ravel(), expected)
    assert D.Polynomial(3).includes_state and D.Identity().includes_state
    mx = D.Polynomial(2).expression(ca.MX.sym("x", 3))  # MX works as well
    assert mx.shape == (9, 1)


def test_rbf_shape_seed_reproducibility_and_centres():
    X = np.random.default_rng(3).uniform([-1, 0, 5], [1, 2, 6], size=(200, 3))
    a, b = D.ThinPlateRBF(20, seed=4).fit(X), D.ThinPlateRBF(20, seed=4).fit(X)
    c = D.ThinPlateRBF(20, seed=5).fit(X)
    assert a.centers.shape == (20, 3) and a.n_features(3) == 23 and a.includes_state
    np.testing.assert_array_equal(a.centers, b.centers)
    assert not np.allclose(a.centers, c.centers)
    assert np.all(a.centers >= X.min(0)) and np.all(a.centers <= X.max(0))
    d = D.ThinPlateRBF(10, seed=0, centers="data", standardize=True).fit(X)
    assert all(np.any(np.all(X == ci, axis=1)) for ci in d.centers)
    lift = d.function(3)
    at_centre = lift(d.centers[0]).full().ravel()
    assert np.all(np.isfinite(at_centre)) and at_centre[3] == 0.0  # r^2 log r = 0 at r = 0
    # r^2 log r with r measured in units of the data's std
    x = X[7]
    r = np.linalg.norm((x - d.centers[1]) / X.std(0))
    np.testing.assert_allclose(lift(x).full()[4, 0], r**2 * np.log(r), rtol=1e-12)
    raw = D.ThinPlateRBF(10, seed=0, centers="data").fit(X)   # the default: the states' own units
    r = np.linalg.norm(x - raw.centers[1])
    np.testing.assert_allclose(raw.function(3)(x).full()[4, 0], r**2 * np.log(r), rtol=1e-12)
    assert not raw.standardize and raw.config()["scale"] == [1.0, 1.0, 1.0]
    no_state = D.ThinPlateRBF(5, include_state=False).fit(X)
    assert no_state.n_features(3) == 5 and not no_state.includes_state
    again = D.from_config(d.config())
    np.testing.assert_array_equal(again.function(3)(x).full(), lift(x).full())


def test_custom_dictionary_and_configs():
    trig = D.Custom(lambda x: [x[0], ca.sin(x[0])], n_features=2, includes_state=True, name="trig")
    assert trig.expression(ca.SX.sym("x", 1)).shape == (2, 1)
    assert trig.config() == {"type": "custom", "name": "trig", "n_features": 2, "includes_state": True}
    for dic in (D.Identity(), D.Polynomial(2, include_constant=True)):
        assert D.from_config(dic.config()).config() == dic.config()
    with pytest.raises(kp.KoopocError, match="cannot be rebuilt"):
        D.from_config(trig.config())



def _casadi_features(dic, X):
    """The reference: the dictionary's CasADi expression mapped over the rows of X."""
    return np.asarray(dic.function(X.shape[1]).map(len(X))(X.T)).T


@pytest.mark.parametrize("make", [
    lambda X: D.Identity(),
    lambda X: D.Polynomial(1),
    lambda X: D.Polynomial(3),
    lambda X: D.Polynomial(4, include_constant=True),
    lambda X: D.ThinPlateRBF(9, seed=2).fit(X),
    lambda X: D.ThinPlateRBF(40, seed=1, include_state=False, standardize=False).fit(X),
    lambda X: D.ThinPlateRBF(6, centers="data", standardize=True).fit(X),
    lambda X: D.Custom(lambda x: ca.vertcat(x, ca.sin(x[0]) * x[-1]), 4, includes_state=True),
], ids=["identity", "poly1", "poly3", "poly4+1", "rbf", "rbf-raw-nostate", "rbf-data", "custom"])
def test_numpy_features_equal_the_casadi_expression(make):
    rng = np.random.default_rng(7)
    X = rng.normal(size=(500, 3)) * [1.0, 20.0, 0.05] + [0.0, 5.0, -1.0]   # unequal scales and offsets
    dic = make(X)
    states = np.vstack([rng.normal(size=(300, 3)) * [3.0, 60.0, 0.2], X[:50]])
    if getattr(dic, "centers", None) is not None:
        states = np.vstack([states, dic.centers])   # r = 0 exactly: the fmax branch
    ref, got = _casadi_features(dic, states), dic.evaluate(states)
    assert got.shape == ref.shape == (len(states), dic.n_features(3))
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    assert dic.evaluate(np.zeros((0, 3))).shape == (0, dic.n_features(3))


def test_feature_evaluation_checks_its_input():
    with pytest.raises(KoopocError, match="fit"):
        D.ThinPlateRBF(3).evaluate(np.zeros((2, 2)))
    rbf = D.ThinPlateRBF(3).fit(np.random.default_rng(0).normal(size=(20, 2)))
    with pytest.raises(KoopocError, match=r"X: expected shape \(any, 2\), got \(4, 3\)"):
        rbf.evaluate(np.zeros((4, 3)))
    with pytest.raises(KoopocError, match="X: expected shape"):
        D.Polynomial(2).evaluate(np.zeros(3))

# -- EDMD on systems where the lift is exact ----------------------------------------------------
def test_identity_edmd_is_dmdc_and_recovers_a_linear_system(system):
    A, B, data = system
    model = kp.EDMD(D.Identity()).fit(data)
    assert isinstance(model, kp.LiftedModel) and model.kind == "edmd"
    np.testing.assert_allclose(model.A, A, atol=1e-8)
    np.testing.assert_allclose(model.B, B, atol=1e-8)
    np.testing.assert_array_equal(model.C, np.eye(3))
    assert model.info["readout"] == "exact" and model.info["dictionary"] == {"type": "identity"}
    assert model.info["train_one_step_mse"] < 1e-20 and model.info["regression_rank"] == 5
    np.testing.assert_allclose(model.x_mean, data.scaling().x_mean)
    np.testing.assert_allclose(model.x_std, data.scaling().x_std)
    X, U = data.windows(20)
    np.testing.assert_allclose(model.predict(X[:, 0], U), X, atol=1e-9)


def test_polynomial_edmd_recovers_the_state_block(system):
    A, B, data = system
    model = kp.EDMD(D.Polynomial(3)).fit(data)
    assert model.k == 19 and model.info["readout"] == "exact"
    np.testing.assert_allclose(model.A[:3, :3], A, atol=1e-8)
    np.testing.assert_allclose(model.A[:3, 3:], 0.0, atol=1e-8)
    np.testing.assert_allclose(model.B[:3], B, atol=1e-8)
    X, U = data.windows(10)
    np.testing.assert_allclose(model.predict(X[:, 0], U), X, atol=1e-7)


def test_koopman_closed_nonlinear_system_without_input():
    """x1+ = a x1, x2+ = b x2 + c x1^2: the lift (x1, x2, x1^2) is exactly linear (nu = 0)."""
    a, b, c = 0.9, 0.5, 0.3
    rng = np.random.default_rng(2)
    X = np.zeros((4, 31, 2))
    X[:, 0] = rng.uniform(-1, 1, size=(4, 2))
    for t in range(30):
        X[:, t + 1] = np.c_[a * X[:, t, 0], b * X[:, t, 1] + c * X[:, t, 0] ** 2]
    data = kp.Trajectories(X, None, 0.1)
    lift = D.Custom(lambda x: ca.vertcat(x, x[0] ** 2), 3, includes_state=True, name="x1^2")
    model = kp.EDMD(lift).fit(data)
    np.testing.assert_allclose(model.A, [[a, 0, 0], [0, b, c], [0, 0, a * a]], atol=1e-10)
    assert model.B.shape == (3, 0)
    np.testing.assert_allclose(model.predict(X[:, 0], np.zeros((4, 30, 0))), X, atol=1e-10)


def test_exact_versus_regression_readout(system):
    A, B, data = system
    exact = kp.EDMD(D.Polynomial(2)).fit(data)
    fitted = kp.EDMD(D.Polynomial(2), readout="regression").fit(data)
    assert exact.info["readout"] == "exact" and fitted.info["readout"] == "regression"
    np.testing.assert_allclose(fitted.C, exact.C, atol=1e-10)  # x is in the span: the fit finds [I 0]
    rbf = kp.EDMD(D.ThinPlateRBF(30, include_state=False)).fit(data)  # auto: no state, so regression
    assert rbf.info["readout"] == "regression" and rbf.C.shape == (3, 30)
    y = rbf.lift(data.x_list[0])
    np.testing.assert_allclose(rbf.decode(y), y @ rbf.C.T, rtol=1e-12)
    with pytest.raises(kp.KoopocError, match="readout: 'exact' needs"):
        kp.EDMD(D.ThinPlateRBF(5, include_state=False), readout="exact")


def test_tikhonov_shrinks_and_matches_the_ridge_formula(system):
    A, B, data = system
    norms = []
    for lam in (0.0, 1.0, 100.0, 1e4):
        m = kp.EDMD(D.Identity(), regularization=lam).fit(data)
        norms.append(np.linalg.norm(np.hstack([m.A, m.B])))
    assert all(n1 > n2 for n1, n2 in zip(norms, norms[1:]))
    rng = np.random.default_rng(0)
    Z, T = rng.normal(size=(40, 4)) * [1, 10, 0.1, 3], rng.normal(size=(40, 2))
    ridge = np.linalg.solve(Z.T @ Z + 2.5 * np.eye(4), Z.T @ T)
    np.testing.assert_allclose(least_squares(Z, T, 2.5)[0], ridge, rtol=1e-10)
    np.testing.assert_allclose(least_squares(Z, T)[0], np.linalg.lstsq(Z, T, rcond=None)[0], rtol=1e-10)


def test_rank_deficient_regression_is_logged(caplog):
    Z = np.random.default_rng(1).normal(size=(30, 2))
    Z = np.c_[Z, Z[:, 0]]  # a repeated regressor
    with caplog.at_level("WARNING", logger="koopoc.koopman.edmd"):
        W, rank = least_squares(Z, Z[:, :1])
    assert rank == 2 and "rank 2 of 3" in caplog.text
    np.testing.assert_allclose(Z @ W, Z[:, :1], atol=1e-12)  # still a least-squares solution


def reference_least_squares(Z, T, regularization=0.0):
    """The solve EDMD used before the Gram route: SVD-based lstsq on the column-scaled (and, when
    regularised, stacked) system."""
    norms = np.linalg.norm(Z, axis=0)
    norms = np.where(norms > 0, norms, 1.0)
    Zs = Z / norms
    if regularization > 0:
        Zs = np.vstack([Zs, np.diag(np.sqrt(regularization) / norms)])
        T = np.vstack([T, np.zeros((Z.shape[1], T.shape[1]))])
    Ws, _, rank, _ = np.linalg.lstsq(Zs, T, rcond=None)
    return Ws / norms[:, None], rank


def conditioned(cond, n=2000, p=20, q=6, seed=0, noise=1e-3):
    """Z (n, p) whose column-scaled singular values span cond (up to the scaling's effect),
    columns scaled 1e-2..1e2, and targets T = Z W + noise."""
    rng = np.random.default_rng(seed)
    U, _ = np.linalg.qr(rng.normal(size=(n, p)))
    V, _ = np.linalg.qr(rng.normal(size=(p, p)))
    Z = (U * np.logspace(0, -np.log10(cond), p)) @ V.T * np.logspace(-2, 2, p)
    T = Z @ rng.normal(size=(p, q))
    return Z, T + noise * np.abs(T).max() * rng.normal(size=T.shape)


def _cond(Z, regularization=0.0):
    """The condition number of the column-scaled (stacked) regressors, by SVD."""
    norms = np.linalg.norm(Z, axis=0)
    Zs = np.vstack([Z / norms, np.diag(np.sqrt(regularization) / norms)])
    s = np.linalg.svd(Zs, compute_uv=False)
    return s[0] / s[-1]


@pytest.mark.parametrize("cond, regularization, route", [
    (10.0, 0.0, "Gram route,"),
    (1e4, 0.0, "Gram route with a correction step"),
    (3e5, 0.0, "Gram route with a correction step"),
    (3e5, 1e-6, "Gram route with a correction step"),
    (10.0, 1.0, "Gram route,"),
    (1e8, 0.0, "SVD route"),
    (1e8, 1e-16, "SVD route"),
])
def test_least_squares_matches_the_lstsq_reference(cond, regularization, route, caplog):
    Z, T = conditioned(cond)
    c = _cond(Z, regularization)   # the matrices land on the route meant
    assert {"Gram route,": c <= GRAM_CORRECT_ABOVE, "SVD route": c > GRAM_COND_MAX}.get(
        route, GRAM_CORRECT_ABOVE < c <= GRAM_COND_MAX)
    with caplog.at_level("DEBUG", logger="koopoc.koopman.edmd"):
        W, rank = least_squares(Z, T, regularization)
    assert route in caplog.text
    W_ref, rank_ref = reference_least_squares(Z, T, regularization)
    assert rank == rank_ref == Z.shape[1]
    assert np.abs(W - W_ref).max() <= 1e-8 * np.abs(W_ref).max()


def test_a_failed_cholesky_falls_back_to_the_svd_route(monkeypatch, caplog):
    from koopoc.koopman import edmd

    def refuse(G):
        raise np.linalg.LinAlgError("not positive definite")

    monkeypatch.setattr(edmd, "cho_factor", refuse)
    Z, T = conditioned(10.0)
    with caplog.at_level("DEBUG", logger="koopoc.koopman.edmd"):
        W, rank = least_squares(Z, T)
    assert "SVD route" in caplog.text and rank == Z.shape[1]
    np.testing.assert_allclose(W, reference_least_squares(Z, T)[0], rtol=1e-10, atol=1e-12 * np.abs(W).max())


def test_regularization_moves_an_ill_conditioned_problem_onto_the_gram_route(caplog):
    Z, T = conditioned(1e8)
    with caplog.at_level("DEBUG", logger="koopoc.koopman.edmd"):
        W, rank = least_squares(Z, T, 1e-2)
    assert "Gram route" in caplog.text and rank == Z.shape[1]
    np.testing.assert_allclose(W, reference_least_squares(Z, T, 1e-2)[0], rtol=0, atol=1e-8 * np.abs(W).max())


def test_fewer_samples_than_regressors_take_the_minimum_norm_solution(caplog):
    rng = np.random.default_rng(3)
    Z, T = rng.normal(size=(5, 8)), rng.normal(size=(5, 2))
    with caplog.at_level("DEBUG", logger="koopoc.koopman.edmd"):
        W, rank = least_squares(Z, T)
    assert rank == 5 and "SVD route" in caplog.text and "rank 5 of 8" in caplog.text
    np.testing.assert_allclose(Z @ W, T, atol=1e-12)   # interpolates
    np.testing.assert_allclose(W, reference_least_squares(Z, T)[0], atol=1e-12)
    assert regression_rank(Z) == 5


def test_regression_rank_is_the_scaled_svd_rank():
    rng = np.random.default_rng(4)
    Z = rng.normal(size=(200, 4)) * [1e-3, 1.0, 1e3, 5.0]
    assert regression_rank(Z) == 4
    deficient = np.c_[Z, Z[:, 0] - 2e3 * Z[:, 2]]
    scaled = deficient / np.linalg.norm(deficient, axis=0)
    assert regression_rank(deficient) == np.linalg.matrix_rank(scaled) == 4
    assert regression_rank(np.zeros((10, 0))) == 0


def test_least_squares_checks_its_input():
    Z = np.ones((4, 2))
    for call, match in [(lambda: least_squares(Z, np.ones(4)), "T: expected regressors Z"),
                        (lambda: least_squares(Z, np.ones((3, 1))), r"got shapes \(4, 2\) and \(3, 1\)"),
                        (lambda: least_squares(np.c_[Z[:, :1], [np.nan] * 4], np.ones((4, 1))), "Z: expected finite"),
                        (lambda: least_squares(Z, np.full((4, 1), np.inf)), "T: expected finite"),
                        (lambda: regression_rank(np.ones(3)), "Z: expected regressors")]:
        with pytest.raises(KoopocError, match=match):
            call()


def test_one_blas_thread_limits_blas_and_restores_it():
    threadpoolctl = pytest.importorskip("threadpoolctl")
    before = [p["num_threads"] for p in threadpoolctl.threadpool_info() if p["user_api"] == "blas"]
    with one_blas_thread():
        inside = [p["num_threads"] for p in threadpoolctl.threadpool_info() if p["user_api"] == "blas"]
    after = [p["num_threads"] for p in threadpoolctl.threadpool_info() if p["user_api"] == "blas"]
    assert inside and all(n == 1 for n in inside) and after == before


@pytest.mark.parametrize("make, regularization, input_form", [
    (lambda: D.Identity(), 0.0, "linear"),
    (lambda: D.Polynomial(3), 0.0, "linear"),
    (lambda: D.Polynomial(3), 1e-3, "bilinear"),
    (lambda: D.ThinPlateRBF(15, seed=1), 0.0, "linear"),
    (lambda: D.ThinPlateRBF(15, seed=1, include_state=False, standardize=True), 1e-6, "linear"),
])
def test_edmd_fit_equals_the_casadi_lift_and_lstsq_route(make, regularization, input_form):
    """The fit before the numpy features and the Gram route: CasADi map, hstack, lstsq."""
    data = _vanderpol_data()
    model = kp.EDMD(make(), regularization=regularization, input_form=input_form).fit(data)
    dic = D.from_config(model.info["dictionary"])
    Z, T = [], []
    for x, u in zip(data.x_list, data.u_list):
        Y = _casadi_features(dic, x)
        Z.append(np.hstack([Y[:-1], u] + ([u[:, [0]] * Y[:-1]] if input_form == "bilinear" else [])))
        T.append(Y[1:])
    Z, T = np.vstack(Z), np.vstack(T)
    W, rank = reference_least_squares(Z, T, regularization)
    got = np.vstack([model.A.T, model.B.T] + ([model.N[0].T] if input_form == "bilinear" else []))
    assert np.abs(got - W).max() <= 1e-8 * np.abs(W).max()
    assert model.info["regression_rank"] == rank
    assert model.info["train_one_step_mse"] == pytest.approx(np.mean((T - Z @ W) ** 2), rel=1e-8)
    scaling = data.scaling()    # read from the fit's channel-major arrays, bit for bit the data's own
    assert np.array_equal(model.x_mean, scaling.x_mean) and np.array_equal(model.x_std, scaling.x_std)
    if model.info["readout"] == "regression":
        Y_all = _casadi_features(dic, np.concatenate(data.x_list))
        C_ref = reference_least_squares(Y_all, np.concatenate(data.x_list))[0].T
        assert np.abs(model.C - C_ref).max() <= 1e-8 * np.abs(C_ref).max()


def test_save_load_round_trip_gives_the_same_predictions(system, tmp_path):
    A, B, data = system
    model = kp.EDMD(D.ThinPlateRBF(12, seed=3), regularization=1e-6).fit(data, val=data[:2])
    assert "val_one_step_mse" in model.info
    model.save(tmp_path / "edmd")
    back = kp.load(tmp_path / "edmd")
    X, U = data.windows(15)
    np.testing.assert_array_equal(back.predict(X[:, 0], U), model.predict(X[:, 0], U))
    assert back.kind == "edmd" and back.info == model.info
    rbf = D.from_config(back.info["dictionary"])  # the model card rebuilds the same lift
    np.testing.assert_allclose(rbf.function(3)(X[0, 0]).full().ravel(), back.lift(X[0, 0]), rtol=1e-14)


# -- evaluation metrics, by hand ----------------------------------------------------------------
def scalar_model(a=0.5, b=1.0, c=2.0, mean=1.0, std=2.0):
    """x in R, y = c x, y+ = a y + b u, x = y / c: every loss term is analytic."""
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    return kp.LiftedModel(ca.Function("lift", [x], [c * x]), ca.Function("decode", [y], [y / c]),
                          [[a]], [[b]], [[1 / c]], dt=1.0, x_mean=[mean], x_std=[std])


def test_koopman_loss_matches_a_hand_computation():
    a, b, c, std = 0.5, 1.0, 2.0, 2.0
    model = scalar_model(a, b, c, std=std)
    x = np.array([1.0, 3.0, 2.0, 0.0, -1.0])  # not the model's own dynamics: nonzero errors
    u = np.array([0.5, -1.0, 2.0, 1.0])
    data = kp.Trajectories(x[None, :, None], u[None, :, None], 1.0)
    Sp, T = 2, 2  # windows of max(Sp, T) = 2 transitions: starts 0, 1, 2
    recon, pred, lin, inf1, inf2 = [], [], [], [], []
    for k in range(3):
        y1 = a * c * x[k] + b * u[k]
        y2 = a * y1 + b * u[k + 1]
        recon.append(0.0)  # decode(lift(x)) = x exactly
        e1, e2 = (x[k + 1] - y1 / c) / std, (x[k + 2] - y2 / c) / std
        pred.append((e1**2 + e2**2) / Sp)
        lin.append(((c * x[k + 1] - y1) ** 2 + (c * x[k + 2] - y2) ** 2) / T)
        inf2.append(abs(e1))
    got = koopman_loss(model, data, num_shifts=Sp, num_shifts_middle=T, a1=0.7, a2=0.2)
    assert got["n_windows"] == 3
    np.testing.assert_allclose([got["recon"], got["pred"], got["lin"], got["inf"]],
                               [0.0, np.mean(pred), np.mean(lin), max(inf2)], rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(got["total"], 0.7 * np.mean(pred) + np.mean(lin) + 0.2 * max(inf2), rtol=1e-13)
    # a lossy read-out: the reconstruction terms are (x - 0.9 x)^2 / std^2
    x_, y_ = ca.SX.sym("x"), ca.SX.sym("y")
    lossy = kp.LiftedModel(ca.Function("l", [x_], [x_]), ca.Function("d", [y_], [0.9 * y_]), [[a]], [[b]],
                           dt=1.0, x_std=[std])
    got = koopman_loss(lossy, data, 1, 1)  # windows of one transition: starts 0..3
    np.testing.assert_allclose(got["recon"], np.mean((0.1 * x[:4] / std) ** 2), rtol=1e-13)
    # T shifts of linearity, Sp of prediction: only the first T (Sp) rollout steps count
    one = koopman_loss(model, data, num_shifts=1, num_shifts_middle=1)
    lin1 = np.mean([(c * x[k + 1] - (a * c * x[k] + b * u[k])) ** 2 for k in range(4)])
    np.testing.assert_allclose(one["lin"], lin1, rtol=1e-13)


def test_one_step_mse_and_prediction_errors_by_hand():
    a, b, c = 0.5, 1.0, 2.0
    model = scalar_model(a, b, c)
    x, u = np.array([1.0, 3.0, 2.0, 0.0]), np.array([0.5, -1.0, 2.0])
    data = kp.Trajectories(x[None, :, None], u[None, :, None], 1.0)
    e = c * x[1:] - (a * c * x[:-1] + b * u)
    assert one_step_mse(model, data) == pytest.approx(np.mean(e**2), rel=1e-14)
    assert one_step_mse(model, data, reduction="samples") == pytest.approx(np.mean(e**2), rel=1e-14)
    errs = prediction_errors(model, data, horizons=(1, 2))
    assert errs["horizon"] == [1, 2] and errs["n_windows"] == 2  # windows of 2 steps: starts 0 and 1
    one = np.array([(a * c * x[k] + b * u[k]) / c - x[k + 1] for k in (0, 1)])
    two = np.array([(a * (a * c * x[k] + b * u[k]) + b * u[k + 1]) / c - x[k + 2] for k in (0, 1)])
    for i, err in enumerate((one, two)):
        truth = x[[1 + i, 2 + i]]
        assert errs["mae"][i] == pytest.approx(np.mean(np.abs(err)), rel=1e-14)
        assert errs["rmse"][i] == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-14)
        assert errs["relative"][i] == pytest.approx(np.linalg.norm(err) / np.linalg.norm(truth), rel=1e-14)
        assert errs["rmse_standardized"][i] == pytest.approx(errs["rmse"][i] / 2.0, rel=1e-14)
    assert "| 1 |" in errors_table(errs)


def test_prediction_errors_wrap_angle_errors():
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    f = ca.Function("f", [x], [x])
    model = kp.LiftedModel(f, ca.Function("g", [y], [y]), [[1.0]], [[1.0]], dt=1.0, angles=[0])
    data = kp.Trajectories(np.array([[[0.0], [0.1]]]), np.array([[[0.1 + 2 * np.pi]]]), 1.0)
    assert prediction_errors(model, data, horizons=[1])["mae"][0] == pytest.approx(0.0, abs=1e-12)
    assert prediction_errors(model, data, horizons=[1], wrap_angles=False)["mae"][0] == pytest.approx(2 * np.pi)


# -- bad input -----------------------------------------------------------------------------------
@pytest.mark.parametrize("make, match", [
    (lambda: D.Polynomial(0), "degree"),
    (lambda: D.Polynomial(2.5), "degree"),
    (lambda: D.Polynomial(2, include_constant="yes"), "include_constant"),
    (lambda: D.ThinPlateRBF(0), "n_centers"),
    (lambda: D.ThinPlateRBF(5, seed=-1), "seed"),
    (lambda: D.ThinPlateRBF(5, centers="grid"), "centers"),
    (lambda: D.ThinPlateRBF(5).expression(ca.SX.sym("x", 2)), "fit"),
    (lambda: D.ThinPlateRBF(5, centers="data").fit(np.zeros((3, 2))), "n_centers=5"),
    (lambda: D.ThinPlateRBF(5).fit(np.array([[np.nan, 1.0]])), "X"),
    (lambda: D.Polynomial(2).expression(np.zeros(2)), "CasADi"),
    (lambda: D.Custom(lambda x: x, n_features=2).expression(ca.SX.sym("x", 3)), "expected 2 features"),
    (lambda: D.Custom(lambda x: x.undefined, n_features=1).expression(ca.SX.sym("x")), "failed"),
    (lambda: D.Custom("not callable", n_features=1), "fn"),
    (lambda: D.from_config({"type": "fourier"}), "type"),
    (lambda: kp.EDMD("poly"), "dictionary"),
    (lambda: kp.EDMD(D.Identity(), regularization=-1.0), "regularization"),
    (lambda: kp.EDMD(D.Identity(), regularization=float("nan")), "regularization"),
    (lambda: kp.EDMD(D.Identity(), readout="linear"), "readout"),
    (lambda: kp.EDMD(D.Identity()).fit(np.zeros((2, 3, 1))), "train"),
])
def test_bad_input_names_the_field(make, match):
    with pytest.raises(kp.KoopocError, match=match):
        make()


def test_bad_evaluation_input(system):
    A, B, data = system
    model = kp.EDMD(D.Identity()).fit(data)
    other = kp.Trajectories(np.zeros((1, 5, 2)), np.zeros((1, 4, 2)), 0.1)
    for call, match in [(lambda: prediction_errors(model, other), "nx=3"),
                        (lambda: prediction_errors(model, data, horizons=(0, 5)), "horizons"),
                        (lambda: prediction_errors(model, data, horizons=(1.5,)), "horizons"),
                        (lambda: prediction_errors(model, data, horizons=(100,)), "steps"),
                        (lambda: koopman_loss(model, data, 7, 0), "num_shifts_middle"),
                        (lambda: koopman_loss(model, data, 0, 7), "num_shifts"),
                        (lambda: koopman_loss(model, data, 7, 7, a1=-1), "a1"),
                        (lambda: one_step_mse(model, data, reduction="sum"), "reduction"),
                        (lambda: one_step_mse("model", data), "model")]:
        with pytest.raises(kp.KoopocError, match=match):
            call()


def _vanderpol_data():
    plant = kp.plants.VanDerPol(dt=0.1)
    return kp.data.random_excitation(plant, 20, 30, x0_low=-1.5, x0_high=1.5, hold=3, u_low=-1, u_high=1, seed=0)


# Van der Pol with a constant input u rests at x = (u, 0)
RESTS = [([0.5, 0.0], [0.5]), ([-0.3, 0.0], [-0.3])]


@pytest.mark.parametrize("input_form", ["linear", "bilinear"])
def test_edmd_holds_the_equilibria_it_is_given_exactly(input_form):
    data = _vanderpol_data()
    free = kp.EDMD(kp.dictionaries.Polynomial(3), input_form=input_form).fit(data)
    held = kp.EDMD(kp.dictionaries.Polynomial(3), input_form=input_form, equilibria=RESTS).fit(data)
    for x_e, u_e in RESTS:
        y_e = held.lift(np.array(x_e))
        assert np.allclose(held.advance(y_e[None], np.array([u_e]))[0], y_e, atol=1e-10)
        y_free = free.lift(np.array(x_e))
        assert np.abs(free.advance(y_free[None], np.array([u_e]))[0] - y_free).max() > 1e-6   # the plain fit drifts
    assert held.info["equilibria"] == [[list(map(float, x)), list(map(float, u))] for x, u in RESTS]
    # the constraint costs little where the data are: one-step MSE within 2x of the free fit
    assert held.info["train_one_step_mse"] <= 2 * free.info["train_one_step_mse"]


def test_deep_refit_holds_the_equilibria_and_refuses_them_in_the_eigen_form():
    data = _vanderpol_data()
    deep = kp.DeepKoopman(2, 1, num_real=2, num_complex_pairs=1, widths=(8,)).fit(data, epochs=2)
    held = deep.refit(data, keep_eigen_form=False, input_form="bilinear", equilibria=RESTS).to_lifted()
    for x_e, u_e in RESTS:
        y_e = held.lift(np.array(x_e))
        assert np.allclose(held.advance(y_e[None], np.array([u_e]))[0], y_e, atol=1e-9)
    with pytest.raises(KoopocError, match="equilibria: available with keep_eigen_form=False"):
        deep.refit(data, equilibria=RESTS)


def test_equilibria_are_checked():
    data = _vanderpol_data()
    with pytest.raises(KoopocError, match=r"equilibria\[0\]: expected finite x_e of 2 and u_e of 1 values"):
        kp.EDMD(kp.dictionaries.Polynomial(2), equilibria=[([0.5], [0.5])]).fit(data)
    with pytest.raises(KoopocError, match="equilibria: expected a sequence of"):
        kp.EDMD(kp.dictionaries.Polynomial(2), equilibria=[0.5]).fit(data)
    # Z_e W = T_e with two equal rows and different targets: no W satisfies both
    solve = lambda Z, T: least_squares(Z, T)[0]
    Z = np.random.default_rng(0).normal(size=(20, 3))
    with pytest.raises(KoopocError, match="conflicting"):
        equality_constrained(solve, Z, Z @ [[1.0], [2.0], [3.0]], np.array([[1.0, 0, 0], [1.0, 0, 0]]), [[1.0], [2.0]])


def test_equality_constrained_least_squares_against_the_kkt_system():
    rng = np.random.default_rng(1)
    Z, T = rng.normal(size=(30, 4)), rng.normal(size=(30, 2))
    Z_e, T_e = rng.normal(size=(2, 4)), rng.normal(size=(2, 2))
    W = equality_constrained(lambda Z_, T_: least_squares(Z_, T_)[0], Z, T, Z_e, T_e)
    kkt = np.block([[2 * Z.T @ Z, Z_e.T], [Z_e, np.zeros((2, 2))]])
    expected = np.linalg.solve(kkt, np.vstack([2 * Z.T @ T, T_e]))[:4]
    assert np.allclose(W, expected, atol=1e-10) and np.allclose(Z_e @ W, T_e, atol=1e-12)


def test_a_dictionary_too_large_to_fit_is_refused_before_any_work():
    data = kp.data.dubins_bezier(n_traj=2, n_points=30, seed=0)
    with pytest.raises(kp.KoopocError, match=r"Polynomial\(degree=50.*316,250 features, more than EDMD fits"):
        kp.EDMD(kp.dictionaries.Polynomial(50)).fit(data)
