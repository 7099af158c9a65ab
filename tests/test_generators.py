"""Data generators: Bezier/flatness Dubins data, multiple-shooting OCP samples, random excitation."""
import logging

import casadi as ca
import numpy as np
import pytest

import koopoc as kp
from koopoc.data import cartpole_swingup_boundary, dubins_bezier, ocp_sample, random_excitation
from koopoc.errors import KoopocError


def _replay_error(data, dt):
    """Largest |simulated - flat| state error when the plant replays the flat inputs."""
    plant = kp.plants.DubinsCar(dt=dt)
    return np.abs(plant.simulate(data.x[:, 0], data.u) - data.x).max()


# -- dubins_bezier ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bezier():
    return dubins_bezier(n_traj=70, n_points=1000, seed=0)


def test_bezier_shapes_and_meta(bezier):
    assert bezier.x.shape == (70, 1000, 4) and bezier.u.shape == (70, 999, 2)
    assert bezier.dt == 0.01 and bezier.state_names == ("x", "y", "theta", "v")
    meta = bezier.meta
    assert meta["generator"] == "dubins_bezier" and meta["seed"] == 0
    assert set(meta["rejected"]) == {"low_speed", "outside_box", "bounds"}
    assert meta["attempts"] == 70 + sum(meta["rejected"].values())


def test_bezier_flat_inputs_reproduce_flat_states(bezier):
    # Measured: max error 5.9e-3 over all 70 trajectories (median 1.4e-4) at dt = 0.01, 1000
    # points; the largest errors sit in tight turns (|omega| up to ~45 rad/s). Tolerance 1e-2.
    # Sampling u at t_k instead of the interval midpoint gives ~1e-1 on such data.
    assert _replay_error(bezier, 0.01) < 1e-2


def test_bezier_replay_error_is_second_order_in_dt():
    # Same curves (same seed, same duration 9.99 s), dt halved: measured 5.94e-3 -> 1.44e-3 (ratio 4.1).
    coarse = dubins_bezier(n_traj=20, n_points=1000, dt=0.01, seed=0)
    fine = dubins_bezier(n_traj=20, n_points=1999, dt=0.005, seed=0)
    assert np.allclose(coarse.x[:, 0], fine.x[:, 0])  # the same curves were accepted
    ratio = _replay_error(coarse, 0.01) / _replay_error(fine, 0.005)
    assert 3.3 < ratio < 4.8


def test_bezier_reproducible(bezier):
    again = dubins_bezier(n_traj=70, n_points=1000, seed=0)
    assert np.array_equal(again.x, bezier.x) and np.array_equal(again.u, bezier.u)
    other = dubins_bezier(n_traj=5, n_points=1000, seed=1)
    assert not np.allclose(other.x[:, 0], bezier.x[:5, 0])
    gen = dubins_bezier(n_traj=3, n_points=100, seed=np.random.default_rng(4))
    assert np.array_equal(gen.x, dubins_bezier(n_traj=3, n_points=100, seed=np.random.default_rng(4)).x)


def test_bezier_box_speed_and_unwrapped_heading(bezier):
    assert np.abs(bezier.x[..., :2]).max() <= 1.5
    assert bezier.x[..., 3].min() >= 0.05
    assert np.abs(np.diff(bezier.x[..., 2], axis=1)).max() < np.pi
    small = dubins_bezier(n_traj=5, n_points=300, box=0.5, seed=2)
    assert np.abs(small.x[..., :2]).max() <= 0.5


def test_bezier_rejections_counted_and_logged(caplog):
    with caplog.at_level(logging.INFO, logger="koopoc.data.flatness"):
        data = dubins_bezier(n_traj=5, n_points=500, min_speed=0.3, seed=0)
    assert data.meta["rejected"]["low_speed"] > 0
    assert data.x[..., 3].min() >= 0.3
    assert "rejected" in caplog.text


def test_bezier_plant_bounds_reject():
    car = kp.plants.DubinsCar(u_min=[-7.0, -4.0], u_max=[7.0, 4.0])  # about the median curve's peaks
    data = dubins_bezier(car, n_traj=5, n_points=1000, seed=0)
    assert data.meta["rejected"]["bounds"] > 0
    assert np.all(np.abs(data.u[..., 0]) <= 7.0) and np.all(np.abs(data.u[..., 1]) <= 4.0)


def test_bezier_errors():
    with pytest.raises(KoopocError, match="max_attempts"):
        dubins_bezier(n_traj=3, n_points=200, min_speed=100.0, max_attempts=20)
    with pytest.raises(KoopocError, match="plant"):
        dubins_bezier(kp.plants.CartPole(), n_traj=2)
    with pytest.raises(KoopocError, match="n_waypoints"):
        dubins_bezier(n_traj=2, n_waypoints=2)
    with pytest.raises(KoopocError, match="min_speed"):
        dubins_bezier(n_traj=2, min_speed=-1.0)


# -- ocp_sample ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cartpole():
    return kp.plants.CartPole()


@pytest.fixture(scope="module")
def swingups(cartpole):
    return ocp_sample(cartpole, 4, horizon_time=5.0, n_intervals=100,
                      sample_boundary=cartpole_swingup_boundary, seed=0)


def test_ocp_solutions_are_feasible(cartpole, swingups):
    assert swingups.x.shape == (4, 101, 4) and swingups.u.shape == (4, 100, 1)
    assert swingups.dt == pytest.approx(0.05)
    meta = swingups.meta
    assert meta["solved"] == 4 and meta["failed"] == 0 and meta["failures"] == []
    stepper = cartpole.with_dt(swingups.dt)
    for x, u in zip(swingups.x, swingups.u):
        nxt = np.array([stepper.step(x[k], u[k]) for k in range(len(u))])
        assert np.abs(nxt - x[1:]).max() < 1e-6
        assert np.all(np.abs(u) <= 2.0)  # inputs are clipped into their bounds exactly
        assert np.all(np.abs(x[:, 0]) <= 1.0 + 1e-6)  # states: within IPOPT's tolerance (seen 5e-9)
        assert np.abs(x[0, [1, 3]]).max() < 1e-6 and abs(x[0, 2]) <= np.pi / 8 + 1e-6
        assert np.abs(x[-1, 1:] - [0.0, np.pi, 0.0]).max() < 1e-6


def test_ocp_boundary_conditions_match_sampler(swingups):
    for i, x in zip(swingups.meta["indices"], swingups.x):
        rng = np.random.default_rng(np.random.SeedSequence(0, spawn_key=(i,)))
        x0, xT = cartpole_swingup_boundary(rng)
        assert np.abs(x[0] - x0).max() < 1e-6 and np.abs(x[-1] - xT).max() < 1e-6


@pytest.mark.slow
def test_ocp_workers_and_seeds(cartpole, swingups):
    par = ocp_sample(cartpole, 4, horizon_time=5.0, n_intervals=100,
                     sample_boundary=cartpole_swingup_boundary, seed=0, workers=2)
    assert np.array_equal(par.x, swingups.x) and np.array_equal(par.u, swingups.u)
    other = ocp_sample(cartpole, 2, horizon_time=5.0, sample_boundary=cartpole_swingup_boundary, seed=1)
    assert not np.allclose(other.x[:, 0], swingups.x[:2, 0])


def test_ocp_failures_counted_and_excluded(cartpole):
    draws = iter([False, True, False])  # True: swing up in 0.5 s with |F| <= 2, impossible

    def boundary(rng):
        x0 = np.zeros(4)
        return x0, (np.array([0.0, 0.0, np.pi, 0.0]) if next(draws) else x0)

    data = ocp_sample(cartpole, 3, horizon_time=0.5, sample_boundary=boundary, max_attempts=2,
                      ipopt_options={"max_iter": 100})
    meta = data.meta
    assert meta["solved"] == 2 and meta["failed"] == 1 and meta["indices"] == [0, 2]
    assert meta["failures"][0]["index"] == 1 and meta["failures"][0]["attempts"] == 2
    assert meta["failures"][0]["status"] not in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert len(data) == 2


def test_ocp_custom_cost_and_bounds(cartpole):
    def cost(X, U):
        return ca.sumsqr(U) + 10 * ca.sumsqr(X[0, :])

    data = ocp_sample(cartpole, 1, horizon_time=5.0, sample_boundary=cartpole_swingup_boundary,
                      cost=cost, u_min=-1.8, u_max=1.8, seed=3)
    assert data.meta["cost"] == "cost" and np.all(np.abs(data.u) <= 1.8)


def test_ocp_bad_boundary_raises(cartpole):
    kw = dict(horizon_time=1.0, n_intervals=10)
    with pytest.raises(KoopocError, match="x0: expected shape"):
        ocp_sample(cartpole, 1, sample_boundary=lambda rng: (np.zeros(3), np.zeros(4)), **kw)
    with pytest.raises(KoopocError, match="pair"):
        ocp_sample(cartpole, 1, sample_boundary=lambda rng: np.zeros(4), **kw)
    with pytest.raises(KoopocError, match="within the bounds"):
        ocp_sample(cartpole, 1, sample_boundary=lambda rng: (np.array([2.0, 0, 0, 0]), np.zeros(4)), **kw)
    with pytest.raises(KoopocError, match="sample_boundary"):
        ocp_sample(cartpole, 1, sample_boundary=None, **kw)
    with pytest.raises(KoopocError, match="cost"):
        ocp_sample(cartpole, 1, sample_boundary=cartpole_swingup_boundary, cost=lambda X, U: 1.0, **kw)


# -- random_excitation --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def vdp():
    return kp.plants.VanDerPol()


def test_excitation_piecewise(vdp):
    data = random_excitation(vdp, 6, 95, x0_low=[-1, -0.5], x0_high=[1, 0.5], hold=10,
                             u_low=-0.7, u_high=0.4, seed=0)
    assert data.x.shape == (6, 96, 2) and data.u.shape == (6, 95, 1)
    assert data.u.min() >= -0.7 and data.u.max() <= 0.4
    assert np.all(np.abs(data.x[:, 0, 0]) <= 1) and np.all(np.abs(data.x[:, 0, 1]) <= 0.5)
    for start in range(0, 95, 10):
        seg = data.u[:, start:start + 10, 0]
        assert np.all(seg == seg[:, :1])
    assert np.all(data.u[:, 10, 0] != data.u[:, 9, 0])
    assert np.allclose(vdp.simulate(data.x[:, 0], data.u), data.x)
    assert data.meta["generator"] == "random_excitation" and data.meta["diverged"] == 0


def test_excitation_smooth_and_plant_bounds(cartpole):
    data = random_excitation(cartpole, 5, 200, x0_low=[-0.5, 0, -0.2, 0], x0_high=[0.5, 0, 0.2, 0],
                             kind="smooth", smoothing=0.9, seed=1)
    assert np.all(np.abs(data.u) <= 2.0)  # the cart-pole's own bounds |F| <= 2
    white = random_excitation(cartpole, 5, 200, x0_low=0, x0_high=0, kind="smooth", smoothing=0.0, seed=1)
    assert np.abs(np.diff(data.u, axis=1)).mean() < 0.3 * np.abs(np.diff(white.u, axis=1)).mean()


def test_excitation_reproducible(vdp):
    kw = dict(x0_low=-1, x0_high=1, u_low=-1, u_high=1)
    a = random_excitation(vdp, 3, 40, seed=5, **kw)
    b = random_excitation(vdp, 3, 40, seed=5, **kw)
    c = random_excitation(vdp, 3, 40, seed=6, **kw)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)
    assert not np.allclose(a.u, c.u)


def test_excitation_errors(vdp):
    kw = dict(x0_low=-1, x0_high=1)
    with pytest.raises(KoopocError, match="kind"):
        random_excitation(vdp, 2, 10, kind="chirp", u_low=-1, u_high=1, **kw)
    with pytest.raises(KoopocError, match="u_low"):
        random_excitation(vdp, 2, 10, **kw)  # the Van der Pol input is unbounded
    with pytest.raises(KoopocError, match="smoothing"):
        random_excitation(vdp, 2, 10, kind="smooth", smoothing=1.0, u_low=-1, u_high=1, **kw)
    with pytest.raises(KoopocError, match="x0_low"):
        random_excitation(vdp, 2, 10, x0_low=[0, 0, 0], x0_high=1, u_low=-1, u_high=1)
    with pytest.raises(KoopocError, match="u_high"):
        random_excitation(kp.plants.CartPole(), 2, 10, x0_low=0, x0_high=0, u_high=5.0)
