"""The Riccati Gauss-Newton step (koopoc/mpc/rti.py) against the condensed QP it replaces and
against the batch least-squares solution of a linear problem."""
import casadi as ca
import numpy as np
import pytest

import koopoc as kp
from koopoc.mpc.rti import ReliftedRiccati


def car_features(x):
    th, v = x[2], x[3]
    return ca.vertcat(x, ca.cos(th), ca.sin(th), v * ca.cos(th), v * ca.sin(th))


@pytest.fixture(scope="module")
def car():
    plant = kp.plants.DubinsCar(dt=0.05)
    train, test = kp.data.dubins_bezier(plant, n_traj=12, n_points=120, seed=0).split((0.8, 0.2), seed=0)
    model = kp.EDMD(kp.dictionaries.Custom(car_features, 8, includes_state=True), input_form="bilinear").fit(train)
    return plant, model, test


def test_the_riccati_step_equals_the_qp_step_in_closed_loop(car):
    plant, model, test = car
    settings = dict(horizon=10, Q=[100, 100, 10, 10], R=[1e-2, 1e-2], prediction="relifted")
    riccati = kp.KoopmanMPC(model, **settings)
    qp = kp.KoopmanMPC(model, gauss_newton="qp", warm_start="shifted", **settings)
    assert (riccati.gauss_newton, qp.gauss_newton) == ("riccati", "qp")
    x_ref, u_ref = test[0]
    runs = [kp.simulate(plant, c, x_ref[0], x_ref, steps=25, u_reference=u_ref) for c in (riccati, qp)]
    np.testing.assert_allclose(runs[0].u, runs[1].u, rtol=0, atol=1e-9)
    assert runs[0].metrics["failed_solves"] == 0


def test_on_a_linear_model_one_step_is_the_batch_least_squares_optimum():
    rng = np.random.default_rng(3)
    nx, nu, N = 3, 2, 6
    A, B = np.eye(nx) + 0.1 * rng.normal(size=(nx, nx)), rng.normal(size=(nx, nu))
    x = ca.SX.sym("x", nx)
    model = kp.LiftedModel(ca.Function("lift", [x], [x]), ca.Function("decode", [x], [x]), A, B, C=np.eye(nx), dt=0.1)
    W = np.stack([np.diag(rng.uniform(1, 3, nx)) for _ in range(N)])
    R = np.diag(rng.uniform(0.1, 1, nu))
    x0, ref, u_ref = rng.normal(size=nx), rng.normal(size=(N, nx)), rng.normal(size=(N, nu))
    U, X = ReliftedRiccati(model, N, W, R, ()).step(x0, rng.normal(size=(N, nu)), ref, u_ref)
    # batch reference: x_{t+1} = A^{t+1} x0 + sum_j A^{t-j} B u_j, minimise the same cost over u at once
    G = np.zeros((N * nx, N * nu))
    free = np.vstack([np.linalg.matrix_power(A, t + 1) @ x0 for t in range(N)]).ravel()
    for t in range(N):
        for j in range(t + 1):
            G[t * nx:(t + 1) * nx, j * nu:(j + 1) * nu] = np.linalg.matrix_power(A, t - j) @ B
    Wb, Rb = np.kron(np.eye(N), np.eye(nx)), np.kron(np.eye(N), R)
    Wb = np.zeros((N * nx, N * nx))
    for t in range(N):
        Wb[t * nx:(t + 1) * nx, t * nx:(t + 1) * nx] = W[t]
    H = G.T @ Wb @ G + Rb
    g = G.T @ Wb @ (free - ref.ravel()) - Rb @ u_ref.ravel()
    np.testing.assert_allclose(U.ravel(), np.linalg.solve(H, -g), rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(X[0], x0)


def test_auto_takes_the_riccati_step_only_where_it_applies(car):
    _, model, _ = car
    base = dict(horizon=5, Q=[1, 1, 1, 1], R=[1, 1], prediction="relifted")
    assert kp.KoopmanMPC(model, **base).gauss_newton == "riccati"
    assert kp.KoopmanMPC(model, u_min=[-1, -1], u_max=[1, 1], **base).gauss_newton == "qp"
    assert kp.KoopmanMPC(model, sqp_iterations=2, **base).gauss_newton == "qp"
    assert kp.KoopmanMPC(model, **{**base, "prediction": "lifted"}).gauss_newton == "qp"
    with pytest.raises(kp.KoopocError, match="gauss_newton: 'riccati'.*input bounds, an input rate weight"):
        kp.KoopmanMPC(model, gauss_newton="riccati", u_max=[1, 1], R_delta=[1, 1], **base)
    with pytest.raises(kp.KoopocError, match="gauss_newton: expected one of"):
        kp.KoopmanMPC(model, gauss_newton="newton", **base)


def test_the_compiled_step_equals_the_virtual_machines(car):
    import shutil

    if shutil.which("gcc") is None and shutil.which("cc") is None:
        pytest.skip("needs a C compiler")
    _, model, test = car
    weights, R = np.stack([np.diag([100.0, 100, 10, 10])] * 6), np.diag([1e-2, 1e-2])
    plain, compiled = (ReliftedRiccati(model, 6, weights, R, (2,), jit=jit) for jit in (False, True))
    assert compiled.compiled and not plain.compiled and "-O1" in compiled.compile_note
    x_ref, u_ref = test[0]
    for start in (0, 7):
        args = (x_ref[start], u_ref[start:start + 6] + 0.01, x_ref[start + 1:start + 7], u_ref[start:start + 6])
        for a, b in zip(plain.step(*args), compiled.step(*args)):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_compiling_leaves_no_file_in_the_working_directory(car, tmp_path, monkeypatch):
    """CasADi's shell compiler writes its library into the working directory unless told where;
    the step builds in a folder of its own, removed with it, and computes what it did uncompiled."""
    import gc
    import os
    import shutil

    if shutil.which("gcc") is None and shutil.which("cc") is None:
        pytest.skip("needs a C compiler")
    monkeypatch.chdir(tmp_path)
    _, model, test = car
    weights, R = np.stack([np.diag([100.0, 100, 10, 10])] * 4), np.diag([1e-2, 1e-2])
    plain, compiled = (ReliftedRiccati(model, 4, weights, R, (2,), jit=jit) for jit in (False, True))
    assert compiled.compiled, compiled.compile_note
    x_ref, u_ref = test[0]
    args = (x_ref[3], u_ref[3:7] + 0.01, x_ref[4:8], u_ref[3:7])
    for a, b in zip(plain.step(*args), compiled.step(*args)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    assert sorted(os.listdir(tmp_path)) == []
    build = compiled._build.name
    assert any(name.startswith("tmp_casadi_compiler_shell") for name in os.listdir(build))
    del compiled
    gc.collect()
    assert not os.path.exists(build)
    assert sorted(os.listdir(tmp_path)) == []


def test_without_a_compiler_the_step_runs_uncompiled_and_says_so(car, monkeypatch):
    _, model, _ = car
    monkeypatch.setattr("shutil.which", lambda name: None)
    rti = ReliftedRiccati(model, 3, np.stack([np.eye(4)] * 3), np.eye(2), (), jit=True)
    assert not rti.compiled and rti.compile_note == "no C compiler (gcc or cc) on PATH"


@pytest.mark.slow
def test_the_dubins_problems_controller_tracks_references_it_was_not_fit_on():
    """The problem's car-feature bilinear EDMD, re-lifted with the Riccati step, within the task's
    bound at the coarse interval on references from seeds the problem does not use."""
    from koopoc.app.cache import cached_data
    from koopoc.app.problems import load_problem
    from koopoc.app.run import koopman_mpc, task_passed

    problem = load_problem("dubins")
    label, dictionary, options = next(b for b in problem.model.baselines if b[0].startswith("car-feature"))
    plant = problem.plant_at(5)
    train, _, _ = cached_data(problem, 5).split(problem.data.split, seed=problem.data.seed)   # as koopoc run fits it
    model = kp.EDMD(dictionary(), **options).fit(train)
    mpc = koopman_mpc(problem, plant, model)
    assert mpc.gauss_newton == "riccati"
    fresh = kp.data.dubins_bezier(plant, n_traj=3, n_points=200, seed=2026)
    N = problem.mpc.horizon
    for x_ref, u_ref in fresh:
        result = kp.simulate(plant, mpc, x_ref[0], x_ref, steps=len(u_ref) - N, u_reference=u_ref)
        assert result.metrics["mae"] <= problem.task.mae_max, result.metrics["mae"]
        assert task_passed(problem, result)
