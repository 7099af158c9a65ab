"""Tests of koopoc.Plant and the built-in plants (Dubins car, cart-pole, Van der Pol).

The continuous dynamics are checked against independent numpy expressions, the RK4
discretisation against its order of convergence, energy conservation and CVODES, and every
bad-input path against a KoopocError whose message names the problem.
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

import koopoc as kp
from koopoc import KoopocError
from koopoc.plants import CartPole, DubinsCar, VanDerPol

N_POINTS = 20

# Cart-pole parameters of the thesis, written out again here so the reference is independent.
CP = dict(M=0.5, m=0.2, l=0.3, I=0.006, d=0.1, g=9.81)


# -- independent numpy references --------------------------------------------------------------
def dubins_ref(x, u):
    _, _, th, v = x
    return np.array([v * np.cos(th), v * np.sin(th), u[0], u[1]])


def cartpole_ref(x, u, M=CP["M"], m=CP["m"], l=CP["l"], I=CP["I"], d=CP["d"], g=CP["g"]):
    """Thesis eq. 3.18, the 2x2 mass-matrix system solved numerically."""
    _, v, th, w = x
    mass = np.array([[M + m, m * l * np.cos(th)],
                     [m * l * np.cos(th), I + m * l**2]])
    rhs = np.array([-d * v + m * l * w**2 * np.sin(th) + u[0],
                    -m * g * l * np.sin(th)])
    vdot, wdot = np.linalg.solve(mass, rhs)
    return np.array([v, vdot, w, wdot])


def vanderpol_ref(x, u):
    x1, x2 = x
    return np.array([2 * x2, -0.8 * x1 + 2 * x2 - 10 * x1**2 * x2 + u[0]])


# (plant class, reference, state sampling box, input sampling box)
PLANTS = {
    "dubins": (DubinsCar, dubins_ref, ([-5, -5, -2 * np.pi, -3], [5, 5, 2 * np.pi, 3]), ([-2, -2], [2, 2])),
    "cartpole": (CartPole, cartpole_ref, ([-1, -3, -2 * np.pi, -8], [1, 3, 2 * np.pi, 8]), ([-2], [2])),
    "vanderpol": (VanDerPol, vanderpol_ref, ([-2, -2], [2, 2]), ([-3], [3])),
}


def _samples(name, n=N_POINTS, seed=0):
    _, _, (xlo, xhi), (ulo, uhi) = PLANTS[name]
    rng = np.random.default_rng(seed)
    return rng.uniform(xlo, xhi, (n, len(xlo))), rng.uniform(ulo, uhi, (n, len(ulo)))


def _oscillator(dt=0.1, **kwargs):
    """A harmonic oscillator x'' = -x + u as a Plant built from an expression."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    return kp.Plant(ca.vertcat(x[1], -x[0] + u[0]), dt, x=x, u=u, **kwargs), (x, u)


# -- 1. continuous dynamics -------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(PLANTS))
def test_xdot_matches_independent_numpy(name):
    cls, ref, _, _ = PLANTS[name]
    plant = cls()
    X, U = _samples(name)
    for x, u in zip(X, U):
        want = ref(x, u)
        got = plant.xdot(x, u)
        assert got.shape == (plant.nx,)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(want).max()))


def test_cartpole_parameters_are_used():
    # Non-default parameters reach the dynamics (the reference takes the same ones).
    params = dict(M=1.3, m=0.4, l=0.5, I=0.01, d=0.3, g=9.0)
    plant = CartPole(**params)
    X, U = _samples("cartpole", seed=5)
    for x, u in zip(X, U):
        want = cartpole_ref(x, u, **params)
        np.testing.assert_allclose(plant.xdot(x, u), want, rtol=1e-12, atol=1e-12 * np.abs(want).max())


def test_builtin_metadata():
    car, pole, vdp = DubinsCar(), CartPole(), VanDerPol()
    assert (car.nx, car.nu, pole.nx, pole.nu, vdp.nx, vdp.nu) == (4, 2, 4, 1, 2, 1)
    assert car.angles == (2,) and pole.angles == (2,) and vdp.angles == ()
    assert pole.state_names == ("x", "xdot", "theta", "thetadot")
    np.testing.assert_array_equal(pole.u_min, [-2.0])
    np.testing.assert_array_equal(pole.u_max, [2.0])
    np.testing.assert_array_equal(pole.x_max, [1.0, np.inf, np.inf, np.inf])
    np.testing.assert_array_equal(car.u_min, [-np.inf, -np.inf])
    # Hanging at rest is an equilibrium; upright too (unstable; f = O(sin(float pi)) ~ 4e-15).
    np.testing.assert_allclose(pole.step([0, 0, 0, 0], [0]), 0, atol=1e-15)
    np.testing.assert_allclose(pole.xdot([0, 0, np.pi, 0], [0]), 0, atol=1e-13)


# -- 2. RK4 order of convergence --------------------------------------------------------------
# Measured with the RK4 reference of 256 substeps (its own error is ~1e-13, far below err_8):
#   cart-pole   dt=0.1: err_s = 8.7e-4, 6.0e-5, 3.9e-6, 2.5e-7; orders 3.88, 3.93, 3.96
#   Van der Pol dt=0.2: err_s = 6.6e-5, 4.0e-6, 2.4e-7, 1.5e-8; orders 4.05, 4.05, 4.03
@pytest.mark.parametrize("cls, dt, x0, u0", [
    (CartPole, 0.1, [0.1, 0.5, 2.5, -1.0], [1.0]),
    (VanDerPol, 0.2, [0.5, -0.3], [0.4]),
], ids=["cartpole", "vanderpol"])
def test_rk4_is_fourth_order(cls, dt, x0, u0):
    ref = cls(dt=dt, substeps=256).step(x0, u0)
    errs = np.array([np.linalg.norm(cls(dt=dt, substeps=s).step(x0, u0) - ref) for s in (1, 2, 4, 8)])
    assert errs[-1] > 1e-10, f"errors {errs} too close to round-off to measure an order"
    orders = np.log2(errs[:-1] / errs[1:])
    assert np.all((orders >= 3.5) & (orders <= 4.5)), f"observed orders {orders}, errors {errs}"


# -- 3. energy conservation -------------------------------------------------------------------
# Measured: max |E - E0| / |E0| over the 200 steps = 4.1e-9 (theta swings from 3.0 to -3.0 rad);
# other large-swing starts gave 4.0e-9 and 4.4e-9. The tolerance 1e-7 leaves a margin of ~25.
ENERGY_RTOL = 1e-7


def test_frictionless_cartpole_conserves_energy():
    plant = CartPole(dt=0.01, d=0.0, substeps=4, f_max=None, x_max=None)
    X = plant.simulate([0.0, 0.0, 3.0, 0.0], np.zeros((200, 1)))
    assert X[:, 2].min() < -2.9, "the test state should swing through the bottom to the other side"
    E = np.array([plant.energy(x) for x in X])
    drift = np.max(np.abs(E - E[0])) / abs(E[0])
    assert drift < ENERGY_RTOL, f"relative energy drift {drift:.3e}"


def test_friction_dissipates_energy():
    # With d > 0 and no input dE/dt = -d v^2 <= 0.
    plant = CartPole(dt=0.01, d=0.5, f_max=None, x_max=None)
    X = plant.simulate([0.0, 1.0, 2.0, 0.0], np.zeros((200, 1)))
    E = np.array([plant.energy(x) for x in X])
    assert E[-1] < E[0] - 0.01
    assert np.all(np.diff(E) < 1e-9)


# -- 4. simulate equals repeated step ---------------------------------------------------------
@pytest.mark.parametrize("name", sorted(PLANTS))
def test_simulate_equals_repeated_step(name):
    cls = PLANTS[name][0]
    plant = cls()
    rng = np.random.default_rng(3)
    n, T = 3, 12
    X0, _ = _samples(name, n=n, seed=4)
    _, (ulo, uhi) = PLANTS[name][2], PLANTS[name][3]
    U = rng.uniform(ulo, uhi, (n, T, plant.nu))

    def by_steps(x0, u_seq):
        out = [np.asarray(x0, float)]
        for u in u_seq:
            out.append(plant.step(out[-1], u))
        return np.array(out)

    # single
    X = plant.simulate(X0[0], U[0])
    assert X.shape == (T + 1, plant.nx)
    np.testing.assert_array_equal(X[0], X0[0])
    np.testing.assert_allclose(X, by_steps(X0[0], U[0]), rtol=1e-12, atol=1e-12)

    # batched
    XB = plant.simulate(X0, U)
    assert XB.shape == (n, T + 1, plant.nx)
    np.testing.assert_array_equal(XB[:, 0], X0)
    for i in range(n):
        np.testing.assert_allclose(XB[i], by_steps(X0[i], U[i]), rtol=1e-12, atol=1e-12)

    # a batch of one, and zero steps
    np.testing.assert_allclose(plant.simulate(X0[:1], U[:1])[0], X, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(plant.simulate(X0[0], np.zeros((0, plant.nu))), X0[:1])
    np.testing.assert_array_equal(plant.simulate(X0, np.zeros((n, 0, plant.nu))), X0[:, None, :])


def test_simulate_does_not_alias_inputs():
    plant = VanDerPol()
    x0 = np.array([0.3, -0.2])
    X = plant.simulate(x0, np.zeros((0, 1)))
    X[0, 0] = 99.0
    assert x0[0] == 0.3


# -- 5. linearisation against finite differences ----------------------------------------------
def _central_jacobian(fun, z, h=1e-6):
    cols = []
    for j in range(z.size):
        e = np.zeros_like(z)
        e[j] = h
        cols.append((fun(z + e) - fun(z - e)) / (2 * h))
    return np.array(cols).T


@pytest.mark.parametrize("name", sorted(PLANTS))
def test_linearize_matches_finite_differences(name):
    plant = PLANTS[name][0]()
    X, U = _samples(name, n=3, seed=7)
    for x, u in zip(X, U):
        lin = plant.linearize(x, u)
        assert lin.A.shape == lin.Ad.shape == (plant.nx, plant.nx)
        assert lin.B.shape == lin.Bd.shape == (plant.nx, plant.nu)
        for (J, Jd), z, part in (((lin.A, lin.Ad), x, "x"), ((lin.B, lin.Bd), u, "u")):
            if part == "x":
                fc, fd = (lambda z_: plant.xdot(z_, u)), (lambda z_: plant.step(z_, u))
            else:
                fc, fd = (lambda z_: plant.xdot(x, z_)), (lambda z_: plant.step(x, z_))
            np.testing.assert_allclose(J, _central_jacobian(fc, z), rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(Jd, _central_jacobian(fd, z), rtol=1e-6, atol=1e-7)


def test_discrete_jacobian_matches_matrix_exponential_for_linear_plant():
    # For a linear plant Ad = expm(A dt) up to the RK4 error (dt/substeps)^5 / 120 per substep.
    plant, _ = _oscillator(dt=0.1)
    lin = plant.linearize([0.4, -0.1], [0.2])
    c, s = np.cos(0.1), np.sin(0.1)
    np.testing.assert_allclose(lin.A, [[0, 1], [-1, 0]], atol=0)
    np.testing.assert_allclose(lin.Ad, [[c, s], [-s, c]], atol=1e-9)
    np.testing.assert_allclose(lin.Bd, [[1 - c], [s]], atol=1e-9)


# -- 6. CVODES against RK4 --------------------------------------------------------------------
# Measured at each plant's default dt over the boxes below: max |cvodes - rk4(64)| =
# 5.8e-9 (cart-pole, dt=0.05), 1.5e-9 (Dubins, dt=0.01), 1.1e-9 (Van der Pol, dt=0.01).
# (The plant's CVODES runs with abstol = reltol = 1e-10; its global error is ~1e-8, not 1e-10.)
CVODES_BOXES = {
    "dubins": ([-2, -2, -np.pi, 0], [2, 2, np.pi, 2]),
    "cartpole": ([-1, -1, -np.pi, -3], [1, 1, np.pi, 3]),
    "vanderpol": ([-1, -1], [1, 1]),
}


@pytest.mark.parametrize("name", sorted(PLANTS))
def test_cvodes_agrees_with_rk4(name):
    cls = PLANTS[name][0]
    cv, rk = cls(integrator="cvodes"), cls(substeps=64)
    assert cv.integrator == "cvodes"
    rng = np.random.default_rng(11)
    xlo, xhi = CVODES_BOXES[name]
    for _ in range(N_POINTS):
        x, u = rng.uniform(xlo, xhi), rng.uniform(-2, 2, cv.nu)
        np.testing.assert_allclose(cv.step(x, u), rk.step(x, u), rtol=0, atol=1e-8)
    x, u = rng.uniform(xlo, xhi), rng.uniform(-2, 2, cv.nu)
    lc, lr = cv.linearize(x, u), rk.linearize(x, u)
    np.testing.assert_allclose(lc.Ad, lr.Ad, atol=1e-6)
    np.testing.assert_allclose(lc.Bd, lr.Bd, atol=1e-6)
    # simulate goes through the same discretisation
    U = rng.uniform(-1, 1, (5, cv.nu))
    np.testing.assert_allclose(cv.simulate(x, U), rk.simulate(x, U), rtol=0, atol=1e-7)


# -- 7. bad input -----------------------------------------------------------------------------
def _sym():
    return ca.SX.sym("x", 2), ca.SX.sym("u", 1)


def _bad_wrong_dimension():
    x, u = _sym()
    kp.Plant(ca.vertcat(x[1], -x[0] + u, x[0]), 0.1, x=x, u=u)


def _bad_row_expression():
    x, u = _sym()
    kp.Plant(ca.horzcat(x[1], -x[0] + u), 0.1, x=x, u=u)


def _bad_not_an_expression():
    x, u = _sym()
    kp.Plant(np.zeros(2), 0.1, x=x, u=u)


def _bad_function_inputs():
    x, u = _sym()
    kp.Plant(ca.Function("f", [x], [x]), 0.1)


def _bad_function_outputs():
    x, u = _sym()
    kp.Plant(ca.Function("f", [x, u], [x, x]), 0.1)


def _bad_function_dimension():
    x, u = _sym()
    kp.Plant(ca.Function("f", [x, u], [ca.vertcat(x, u)]), 0.1)


def _bad_no_symbols():
    x, u = _sym()
    kp.Plant(ca.vertcat(x[1], -x[0] + u), 0.1)


def _bad_no_u_symbol():
    x, u = _sym()
    kp.Plant(ca.vertcat(x[1], -x[0] + u), 0.1, x=x)


def _bad_non_symbolic_x():
    x, u = _sym()
    kp.Plant(ca.vertcat(x[1], -x[0] + u), 0.1, x=2 * x, u=u)


def _bad_free_symbol():
    x, u = _sym()
    z = ca.SX.sym("z")
    kp.Plant(ca.vertcat(x[1], -z * x[0] + u), 0.1, x=x, u=u)


def _bad_mixed_types():
    x, u = _sym()
    kp.Plant(ca.vertcat(x[1], -x[0] + u), 0.1, x=ca.MX.sym("x", 2), u=u)


def _oscillator_with(**kwargs):
    return lambda: _oscillator(**kwargs)


BAD_CONSTRUCTION = [
    ("wrong_dimension", _bad_wrong_dimension, r"^dynamics: .*nx=2"),
    ("row_expression", _bad_row_expression, r"^dynamics: .*column"),
    ("not_an_expression", _bad_not_an_expression, r"^dynamics: .*column"),
    ("function_inputs", _bad_function_inputs, r"^dynamics: .*1 inputs"),
    ("function_outputs", _bad_function_outputs, r"^dynamics: .*2 outputs"),
    ("function_dimension", _bad_function_dimension, r"^dynamics: .*dimension"),
    ("no_symbols", _bad_no_symbols, r"^dynamics: .*x=.*u="),
    ("no_u_symbol", _bad_no_u_symbol, r"^dynamics: .*symbols"),
    ("non_symbolic_x", _bad_non_symbolic_x, r"^dynamics: x must be .*symbolic"),
    ("free_symbol", _bad_free_symbol, r"^dynamics: .*'z'"),
    ("mixed_types", _bad_mixed_types, r"^dynamics: .*one CasADi type"),
    ("input_bounds", _oscillator_with(u_min=1.0, u_max=0.0), r"^input bound.*lower <= upper"),
    ("state_bounds", _oscillator_with(x_min=[0, 2], x_max=[1, 1]), r"^state bound.*lower\[1\]"),
    ("nan_bounds", _oscillator_with(u_min=np.nan), r"^input bound.*NaN"),
    ("bound_length", _oscillator_with(x_min=[0, 1, 2]), r"^state lower bound: expected shape \(2\)"),
    ("cartpole_f_max", lambda: CartPole(f_max=-1.0), r"^input bound"),
    ("integrator", _oscillator_with(integrator="euler"), r"^integrator: .*'euler'"),
    ("negative_dt", lambda: _oscillator(dt=-0.1), r"^dt: expected a positive number"),
    ("zero_dt", lambda: _oscillator(dt=0.0), r"^dt: "),
    ("nan_dt", lambda: _oscillator(dt=np.nan), r"^dt: "),
    ("string_dt", lambda: _oscillator(dt="0.1"), r"^dt: "),
    ("zero_substeps", _oscillator_with(substeps=0), r"^substeps: .*positive integer"),
    ("float_substeps", _oscillator_with(substeps=2.5), r"^substeps: "),
    ("state_names", _oscillator_with(state_names=["p"]), r"^state_names: expected 2 names, got 1"),
    ("input_names", _oscillator_with(input_names=["a", "b"]), r"^input_names: expected 1 names, got 2"),
    ("state_units", _oscillator_with(state_units=["m"]), r"^state_units: "),
    ("angle_name", _oscillator_with(state_names=["p", "q"], angles=["theta"]), r"^angles: expected state indices .* got 'theta'"),
    ("angle_index", _oscillator_with(angles=[2]), r"^angles: .*\[0, 2\)"),
    ("negative_angle_index", _oscillator_with(angles=[-1]), r"^angles: "),
    ("with_dt", lambda: VanDerPol().with_dt(-1.0), r"^dt: "),
]


@pytest.mark.parametrize("build, match", [b[1:] for b in BAD_CONSTRUCTION],
                         ids=[b[0] for b in BAD_CONSTRUCTION])
def test_bad_construction_raises(build, match):
    with pytest.raises(KoopocError, match=match):
        build()


BAD_CALLS = [
    ("step_nan_x", lambda p: p.step([np.nan, 0.0], [0.0]), r"^x: expected finite"),
    ("step_inf_x", lambda p: p.step([0.0, np.inf], [0.0]), r"^x: expected finite.*index \(1,\)"),
    ("step_nan_u", lambda p: p.step([0.0, 0.0], [np.nan]), r"^u: expected finite"),
    ("step_shape_x", lambda p: p.step([0.0, 0.0, 0.0], [0.0]), r"^x: expected shape \(2\), got \(3,\)"),
    ("step_shape_u", lambda p: p.step([0.0, 0.0], [0.0, 1.0]), r"^u: expected shape"),
    ("step_text_x", lambda p: p.step(["a", "b"], [0.0]), r"^x: expected numbers"),
    ("xdot_nan_x", lambda p: p.xdot([np.nan, 0.0], [0.0]), r"^x: expected finite"),
    ("linearize_nan_x", lambda p: p.linearize([np.nan, 0.0], [0.0]), r"^x: expected finite"),
    ("simulate_nan_x0", lambda p: p.simulate([np.nan, 0.0], np.zeros((3, 1))), r"^x0: expected finite"),
    ("simulate_nan_x0_batch", lambda p: p.simulate([[0.0, 0.0], [0.0, np.nan]], np.zeros((2, 3, 1))),
     r"^x0: expected finite.*index \(1, 1\)"),
    ("simulate_nan_U", lambda p: p.simulate([0.0, 0.0], [[0.0], [np.nan]]), r"^U: expected finite"),
    ("simulate_shape_x0", lambda p: p.simulate([0.0, 0.0, 0.0], np.zeros((3, 1))), r"^x0: expected shape"),
    ("simulate_shape_U", lambda p: p.simulate([0.0, 0.0], np.zeros((3, 2))), r"^U: expected shape"),
    ("simulate_batch_U_single", lambda p: p.simulate(np.zeros((2, 2)), np.zeros((3, 1))), r"^U: expected shape"),
    ("simulate_batch_U_count", lambda p: p.simulate(np.zeros((2, 2)), np.zeros((3, 4, 1))),
     r"^U: expected shape \(2, any, 1\)"),
]


@pytest.mark.parametrize("call, match", [b[1:] for b in BAD_CALLS], ids=[b[0] for b in BAD_CALLS])
def test_bad_calls_raise(call, match):
    plant = VanDerPol()
    with pytest.raises(KoopocError, match=match):
        call(plant)


def test_koopoc_error_is_a_value_error():
    assert issubclass(KoopocError, ValueError)


# -- 8. Function-built plants, with_dt, autonomous plants -------------------------------------
def test_function_plant_equals_expression_plant():
    expr_plant = CartPole(f_max=None, x_max=None)
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 1)
    f = ca.Function("f", [x, u], [expr_plant.f(x, u)])
    fun_plant = kp.Plant(f, expr_plant.dt)
    assert (fun_plant.nx, fun_plant.nu) == (4, 1)
    X, U = _samples("cartpole", n=5, seed=9)
    for xk, uk in zip(X, U):
        np.testing.assert_allclose(fun_plant.step(xk, uk), expr_plant.step(xk, uk), rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(fun_plant.xdot(xk, uk), expr_plant.xdot(xk, uk), rtol=1e-14, atol=1e-14)


def test_mx_function_plant():
    # A Function built from MX symbols, and an MX expression with MX symbols, work like SX ones.
    xm, um = ca.MX.sym("x", 2), ca.MX.sym("u", 1)
    f = ca.Function("f", [xm, um], [ca.vertcat(xm[1], -xm[0] + um)])
    plant = kp.Plant(f, 0.1)
    ref, _ = _oscillator(dt=0.1)
    np.testing.assert_allclose(plant.step([1.0, 0.5], [0.3]), ref.step([1.0, 0.5], [0.3]), rtol=1e-14)
    mx_expr = kp.Plant(ca.vertcat(xm[1], -xm[0] + um), 0.1, x=xm, u=um)
    np.testing.assert_allclose(mx_expr.step([1.0, 0.5], [0.3]), ref.step([1.0, 0.5], [0.3]), rtol=1e-14)


def test_with_dt():
    plant = CartPole(dt=0.05, substeps=3)
    other = plant.with_dt(0.02)
    assert other.dt == 0.02 and plant.dt == 0.05
    assert (other.nx, other.nu, other.substeps, other.integrator) == (4, 1, 3, "rk4")
    assert other.state_names == plant.state_names and other.input_names == plant.input_names
    assert other.state_units == plant.state_units and other.input_units == plant.input_units
    assert other.angles == plant.angles and other.name == plant.name
    for a, b in ((other.u_min, plant.u_min), (other.u_max, plant.u_max),
                 (other.x_min, plant.x_min), (other.x_max, plant.x_max)):
        np.testing.assert_array_equal(a, b)
    fresh = CartPole(dt=0.02, substeps=3)
    X, U = _samples("cartpole", n=5, seed=10)
    for x, u in zip(X, U):
        np.testing.assert_allclose(other.xdot(x, u), plant.xdot(x, u), rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(other.step(x, u), fresh.step(x, u), rtol=1e-13, atol=1e-14)
    assert not np.allclose(other.step(X[0], U[0]), plant.step(X[0], U[0]))
    cv = CartPole(integrator="cvodes").with_dt(0.02)
    assert cv.integrator == "cvodes"
    np.testing.assert_allclose(cv.step(X[0], U[0]), fresh.step(X[0], U[0]), atol=1e-8)


def test_autonomous_plant():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 0)
    plant = kp.Plant(ca.vertcat(x[1], -x[0]), 0.1, x=x, u=u)
    assert (plant.nx, plant.nu) == (2, 0)
    assert plant.input_names == () and plant.u_min.shape == (0,)
    x0 = np.array([1.0, 0.0])
    x1 = plant.step(x0, [])
    np.testing.assert_array_equal(plant.step(x0, np.zeros(0)), x1)
    # exact solution is a rotation; RK4 (4 substeps of 0.025) is accurate to ~1e-10 per step
    np.testing.assert_allclose(x1, [np.cos(0.1), -np.sin(0.1)], atol=1e-9)
    T = 20
    X = plant.simulate(x0, np.zeros((T, 0)))
    assert X.shape == (T + 1, 2)
    t = 0.1 * np.arange(T + 1)
    np.testing.assert_allclose(X, np.column_stack([np.cos(t), -np.sin(t)]), atol=1e-8)
    xs = [x0]
    for _ in range(T):
        xs.append(plant.step(xs[-1], []))
    np.testing.assert_allclose(X, np.array(xs), rtol=1e-12, atol=1e-12)
    XB = plant.simulate(np.array([x0, [0.0, 2.0]]), np.zeros((2, T, 0)))
    assert XB.shape == (2, T + 1, 2)
    np.testing.assert_allclose(XB[0], X, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(XB[1], 2 * np.column_stack([np.sin(t), np.cos(t)]), atol=2e-8)
    lin = plant.linearize(x0, [])
    assert lin.B.shape == lin.Bd.shape == (2, 0)
    cv = kp.Plant(ca.vertcat(x[1], -x[0]), 0.1, x=x, u=u, integrator="cvodes")
    np.testing.assert_allclose(cv.step(x0, []), x1, atol=1e-8)


def test_repr_names_the_plant():
    r = repr(CartPole())
    assert "cartpole" in r and "nx=4" in r and "nu=1" in r


def test_cartpole_cannot_catch_a_pole_tilted_past_the_force_limit():
    """From rest at phi = theta - pi, the best push (|F| = f_max toward the lean) reverses the
    pole's angular acceleration only while tan|phi| < f_max m l / ((M + m) m g l): 0.2834 rad with
    the thesis's parameters and |F| <= 2. Past it (the issue's 0.3 rad) no controller can stop the
    fall directly; the pole must swing through the bottom and back up."""
    pole = kp.plants.CartPole()
    p = pole.params
    limit = math.atan(2.0 * p["m"] * p["l"] / ((p["M"] + p["m"]) * p["m"] * p["g"] * p["l"]))
    assert limit == pytest.approx(0.2834, abs=1e-4)

    def best_recovery(phi):   # the angular acceleration back toward upright, best push of +-2 N
        return max(-np.sign(phi) * pole.xdot([0.0, 0.0, math.pi + phi, 0.0], [F])[3] for F in (-2.0, 2.0))

    for phi in (0.3, -0.3, limit + 1e-3, -(limit + 1e-3)):
        assert best_recovery(phi) < 0          # still falling away
    for phi in (0.25, -0.25, limit - 1e-3):
        assert best_recovery(phi) > 0
