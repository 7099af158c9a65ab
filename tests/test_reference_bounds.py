"""A reference outside a controller's state bounds is tracked at them: every engine of Koopman MPC
and NMPC give the same input for a reference as for its projection onto the bounds, and a
different one where the bound is lifted (so the projection, not the bound alone, decides)."""
import casadi as ca
import numpy as np
import pytest

import koopoc as kp
from koopoc.mpc.base import tracked_reference

N = 15


def cart(dt=0.1):
    """A cart x+ = x + dt v, v+ = v + dt u, as a linear lifted model (identity lift) and as the
    same model with a bilinear term (u also scales the speed), both state-inclusive."""
    x = ca.SX.sym("x", 2)
    identity = ca.Function("lift", [x], [x])
    A, B = np.array([[1.0, dt], [0.0, 1.0]]), np.array([[0.0], [dt]])
    linear = kp.LiftedModel(identity, identity, A, B, C=np.eye(2), dt=dt)
    bilinear = kp.LiftedModel(identity, identity, A, B, C=np.eye(2), dt=dt, N=[0.01 * np.eye(2)])
    return linear, bilinear


REFERENCE = np.tile([1.0, 0.3], (N + 1, 1))        # position beyond x_max = 0.5, speed beyond v_max = 0.2
PROJECTED = np.tile([0.5, 0.2], (N + 1, 1))
BOUNDS = {"x_min": [-0.5, -0.2], "x_max": [0.5, 0.2]}
X0 = np.array([0.1, 0.0])


def controllers():
    linear, bilinear = cart()
    kw = dict(Q=[10.0, 1.0], R=1.0, u_min=-5.0, u_max=5.0)
    yield "condensed", lambda b: kp.KoopmanMPC(linear, N, qp_form="condensed", **kw, **b)
    yield "structured", lambda b: kp.KoopmanMPC(linear, N, qp_form="structured", **kw, **b)
    yield "sequential (bilinear)", lambda b: kp.KoopmanMPC(bilinear, N, sqp_iterations=3, **kw, **b)
    yield "sequential (relifted)", lambda b: kp.KoopmanMPC(linear, N, prediction="relifted", gauss_newton="qp", **kw,
                                                            **b)


@pytest.mark.parametrize("name, make", list(controllers()), ids=[n for n, _ in controllers()])
def test_every_engine_tracks_the_projection_of_a_reference_outside_its_bounds(name, make):
    u = make(BOUNDS)(X0, REFERENCE)
    projected = make(BOUNDS)(X0, PROJECTED)
    np.testing.assert_allclose(u, projected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(make(BOUNDS).solve_with_opti(X0, REFERENCE), make(BOUNDS).solve_with_opti(X0, PROJECTED),
                               rtol=0, atol=1e-7)
    # the same bounds in the model's reach but ten times wider: the reference is inside them and
    # pulls the plan further, so the projection above was what kept u at the projected one's
    wide = make({"x_min": [-5.0, -2.0], "x_max": [5.0, 2.0]})(X0, REFERENCE)
    assert np.abs(wide - projected).max() > 1e-3


def test_nmpc_tracks_the_projection_too():
    plant = kp.plants.DubinsCar(dt=0.05)
    kw = dict(Q=[10.0, 10.0, 1.0, 1.0], R=[0.1, 0.1], x_min=[-np.inf, -np.inf, -np.inf, -0.5],
              x_max=[np.inf, np.inf, np.inf, 0.5])
    x0 = np.array([0.0, 0.0, 0.0, 0.2])
    ahead = np.column_stack([np.linspace(0, 1.5, N + 1), np.zeros(N + 1), np.zeros(N + 1), np.full(N + 1, 2.0)])
    projected = ahead.copy()
    projected[:, 3] = 0.5
    u = kp.NMPC(plant, N, **kw)(x0, ahead)
    np.testing.assert_allclose(u, kp.NMPC(plant, N, **kw)(x0, projected), rtol=0, atol=1e-7)


def test_a_reference_window_is_moved_near_the_state_then_projected_in_numpy_and_casadi():
    """State 0 bounded on both sides, state 1 free, state 2 an angle bounded above: the angle is
    moved to the state's branch first and then clipped (its bound is on the unwrapped angle)."""
    low, high = np.array([-1.0, -np.inf, 0.0]), np.array([1.0, np.inf, 2 * np.pi + 0.1])
    x = np.array([0.0, 0.0, 2 * np.pi + 0.1])
    ref = np.column_stack([[-3.0, 0.5, 2.0], [-9.0, 9.0, 0.0], [0.0, 0.2, 0.4]])       # rows in time
    expected = np.column_stack([[-1.0, 0.5, 1.0], [-9.0, 9.0, 0.0], [2 * np.pi, 2 * np.pi + 0.1, 2 * np.pi + 0.1]])
    np.testing.assert_allclose(tracked_reference(x, ref, (2,), low, high), expected, atol=1e-12)
    symbolic = ca.MX.sym("r", 3, 3)                                                     # columns in time
    f = ca.Function("f", [symbolic], [tracked_reference(ca.DM(x), symbolic, (2,), low, high)])
    np.testing.assert_allclose(np.asarray(f(ref.T)).T, expected, atol=1e-12)
    assert np.array_equal(tracked_reference(x, ref, (), np.full(3, -np.inf), np.full(3, np.inf)), ref)


@pytest.mark.slow
def test_the_shipped_cart_pole_controller_comes_to_rest_at_its_bound_for_a_target_on_the_tracks_end():
    """x* = 1 is the track's end and 2 cm beyond Koopman MPC's tightened bound: tracked as given
    the cart hunts along the bound (the input saturating); tracked at the bound it comes to rest."""
    plant, mpc = kp.plants.CartPole(dt=0.05), kp.load_controller("models/cartpole-controller")
    target = np.array([1.0, 0.0, np.pi, 0.0])
    steps = 200                                                       # 10 s
    result = kp.simulate(plant, mpc, np.array([1.0, 0.0, np.pi + 0.3, 0.0]), np.tile(target, (steps + 1, 1)), steps=steps)
    last = result.x[-40:]                                             # its last 2 s
    assert np.abs(last[:, 1]).max() < 1e-3 and np.abs(last[:, 3]).max() < 1e-3      # at rest
    assert np.abs(last[:, 0] - mpc.x_max[0]).max() < 2e-3                          # at its bound
    assert np.abs(kp.mpc.base.wrap_angle(last[:, 2] - np.pi)).max() < 1e-3
