"""Black-box plants (a step function) and the gymnasium adapter: through the step-only data
generator, closed-loop simulation, Koopman MPC and `koopoc run`; refused where equations are needed."""
import json
import textwrap

import numpy as np
import pytest

import koopoc as kp
from koopoc.errors import KoopocError
from koopoc.problem import GoalTask

DT = 0.05


def pendulum(x, u):
    """Damped pendulum, one explicit Euler step: theta'' = -sin(theta) - 0.5 theta' + u."""
    return np.array([x[0] + DT * x[1], x[1] + DT * (-np.sin(x[0]) - 0.5 * x[1] + u[0])])


def pendulum_batch(X, U):
    return np.column_stack([X[:, 0] + DT * X[:, 1], X[:, 1] + DT * (-np.sin(X[:, 0]) - 0.5 * X[:, 1] + U[:, 0])])


def make(**kw):
    return kp.plants.BlackBox(pendulum, nx=2, nu=1, dt=DT, u_min=-1, u_max=1,
                              state_names=("theta", "omega"), **kw)


EXCITE = dict(x0_low=[-1, -1], x0_high=[1, 1], hold=5, seed=3)


def test_random_excitation_matches_a_plain_loop_batched_or_not():
    plain = kp.data.random_excitation(make(), 6, 40, **EXCITE)
    calls = []

    def counted(X, U):
        calls.append(X.shape[0])
        return pendulum_batch(X, U)

    batched = kp.data.random_excitation(make(batch_step=counted), 6, 40, **EXCITE)
    vectorized = kp.data.random_excitation(
        kp.plants.BlackBox(pendulum_batch, nx=2, nu=1, dt=DT, u_min=-1, u_max=1, vectorized=True), 6, 40, **EXCITE)
    # the reference: step each trajectory by hand from its recorded start under its recorded inputs
    for i in range(6):
        x = plain.x[i, 0]
        for k in range(40):
            x = pendulum(x, plain.u[i, k])
            np.testing.assert_allclose(plain.x[i, k + 1], x, rtol=0, atol=1e-15)
    np.testing.assert_allclose(batched.x, plain.x, rtol=0, atol=1e-15)
    np.testing.assert_allclose(vectorized.x, plain.x, rtol=0, atol=1e-15)
    assert calls == [6] * 40        # one call a step for all six trajectories
    assert plain.dt == DT and plain.state_names == ("theta", "omega")


def test_a_diverging_trajectory_is_dropped_and_counted():
    def blows_up(x, u):
        return np.array([np.inf, 0.0]) if x[0] > 0.7 else pendulum(x, u)

    plant = kp.plants.BlackBox(blows_up, nx=2, nu=1, dt=DT, u_min=-1, u_max=1)
    data = kp.data.random_excitation(plant, 8, 10, x0_low=[0, 0], x0_high=[1, 0], seed=0)
    # the generator's starts (its first draw); in 10 steps from rest no start below 0.7 rises
    # past it (|theta''| <= 1 - sin(theta) < 0.5 there) and every start above blows up at once
    starts = np.random.default_rng(0).uniform([0, 0], [1, 0], size=(8, 2))
    assert data.meta["diverged"] == int((starts[:, 0] > 0.7).sum()) == 4
    assert data.n_traj == 8 - data.meta["diverged"]
    with pytest.raises(KoopocError, match=r"^step: expected a finite next state, got inf in x0"):
        plant.step([0.75, 0.0], [0.0])


@pytest.mark.parametrize("bad, message", [
    (lambda x, u: np.zeros(3), r"^step: expected the next state of shape \(2,\) \(nx=2\), got shape \(3,\)"),
    (lambda x, u: np.zeros((2, 2)), r"^step: expected the next state of shape \(2,\)"),
    (lambda x, u: np.array([np.nan, 0.0]), r"^step: expected a finite next state, got nan in x0 \(index 0\)"),
    (lambda x, u: "next", r"^step: expected the next state as numbers of shape \(2,\)"),
])
def test_bad_step_outputs_are_refused_by_field(bad, message):
    plant = kp.plants.BlackBox(bad, nx=2, nu=1, dt=DT)
    with pytest.raises(KoopocError, match=message):
        plant.step([0.0, 0.0], [0.0])


def test_bad_batch_output_and_bad_construction_are_refused():
    plant = kp.plants.BlackBox(pendulum, nx=2, nu=1, dt=DT, batch_step=lambda X, U: X[:1])
    with pytest.raises(KoopocError, match=r"^batch_step: expected the next state of shape \(4, 2\)"):
        plant.simulate(np.zeros((4, 2)), np.zeros((4, 3, 1)))
    # (nx, 1) is the same numbers as (nx,): accepted
    column = kp.plants.BlackBox(lambda x, u: pendulum(x, u)[:, None], nx=2, nu=1, dt=DT)
    np.testing.assert_array_equal(column.step([0.1, 0.2], [0.3]), pendulum(np.array([0.1, 0.2]), [0.3]))
    with pytest.raises(KoopocError, match="^step: expected a callable"):
        kp.plants.BlackBox(None, nx=2, nu=1, dt=DT)
    with pytest.raises(KoopocError, match="^vectorized, batch_step: expected one way"):
        kp.plants.BlackBox(pendulum, nx=2, nu=1, dt=DT, batch_step=pendulum_batch, vectorized=True)
    with pytest.raises(KoopocError, match="^dt: expected a positive number"):
        kp.plants.BlackBox(pendulum, nx=2, nu=1, dt=0)
    with pytest.raises(KoopocError, match=r"^x: expected shape \(2\), got \(3,\)"):
        make().step([0, 0, 0], [0])


def test_with_dt_holds_the_input_over_whole_steps():
    plant = make()
    twice = plant.with_dt(2 * DT)
    x, u = np.array([0.3, -0.2]), np.array([0.7])
    np.testing.assert_array_equal(twice.step(x, u), pendulum(pendulum(x, u), u))
    assert twice.dt == 2 * DT and plant.dt == DT
    with pytest.raises(KoopocError, match="^dt: a black-box plant steps at 0.05 s; expected a whole multiple"):
        plant.with_dt(0.07)


def test_what_needs_equations_refuses_in_one_line():
    plant = make()
    expected = "needs the plant's equations (a kp.Plant with CasADi dynamics), got BlackBox"
    for call in (lambda: kp.NMPC(plant, 5, Q=1.0, R=1.0),
                 lambda: kp.data.ocp_sample(plant, 1, horizon_time=1.0,
                                            sample_boundary=lambda rng: (np.zeros(2), np.zeros(2))),
                 lambda: plant.linearize([0, 0], [0]),
                 lambda: plant.F):
        with pytest.raises(KoopocError) as info:
            call()
        assert expected in str(info.value) and "\n" not in str(info.value)


def test_koopman_mpc_on_an_edmd_model_holds_the_black_box_at_a_set_point():
    plant = make()
    data = kp.data.random_excitation(plant, 40, 60, x0_low=[-1, -1], x0_high=[1, 1], hold=5, seed=0)
    model = kp.EDMD(kp.dictionaries.Polynomial(3)).fit(data)
    mpc = kp.KoopmanMPC(model, 20, Q=[10.0, 1.0], R=1e-3, u_min=-1, u_max=1)
    target = np.array([0.5, 0.0])
    res = kp.simulate(plant, mpc, [0.0, 0.0], np.tile(target, (121, 1)))
    assert res.metrics["failed_solves"] == 0 and not res.diverged
    # at rest at theta = 0.5 the torque must balance gravity: u = sin(0.5)
    assert abs(res.x[-1, 0] - 0.5) < 0.02 and abs(res.x[-1, 1]) < 0.02
    assert abs(res.u[-1, 0] - np.sin(0.5)) < 0.05
    assert res.state_names == ("theta", "omega") and res.dt == DT


PROBLEM = '''
"""A damped pendulum known only by its step function: bring it to theta = 0.5."""
import numpy as np
import koopoc as kp
from koopoc.problem import GoalTask

DT = 0.05

def pendulum(x, u):
    return np.array([x[0] + DT * x[1], x[1] + DT * (-np.sin(x[0]) - 0.5 * x[1] + u[0])])

def plant(dt=DT):
    return kp.plants.BlackBox(pendulum, nx=2, nu=1, dt=DT, u_min=-1, u_max=1, state_names=("theta", "omega"),
                              name="pendulum").with_dt(dt)

class PD:
    """Gravity held off at theta = 0.5 plus a saturated PD term: needs no model."""
    horizon, stats = 0, None
    def reset(self):
        pass
    def __call__(self, x, reference, u_reference=None):
        return np.array([np.clip(np.sin(0.5) + 4.0 * (0.5 - x[0]) - 2.0 * x[1], -1.0, 1.0)])

problem = kp.Problem(
    name="pendulum-bb", plant=plant, dt=DT, description=__doc__,
    data=kp.DataSpec(kp.data.random_excitation,
                     params={"n_traj": 40, "n_steps": 60, "x0_low": [-1, -1], "x0_high": [1, 1], "hold": 5}),
    model=kp.ModelSpec(baselines=(("Polynomial(3) EDMD", lambda: kp.dictionaries.Polynomial(3)),)),
    mpc=kp.MPCSpec(horizon=20, Q=(10.0, 1.0), R=(1e-3,)),
    task=GoalTask(cases=(("from rest", (0.0, 0.0)), ("from -0.3", (-0.3, 0.0))), target=(0.5, 0.0),
                  goal_low=(0.48, -0.05), goal_high=(0.52, 0.05), max_steps=80),
    baseline_controllers=(("PD rule", lambda plant: PD()),),
)
'''


def test_koopoc_run_on_a_black_box_problem(tmp_path, monkeypatch, capsys):
    from koopoc.app.cli import main

    monkeypatch.setenv("KOOPOC_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "pendulum_bb.py"
    path.write_text(textwrap.dedent(PROBLEM))
    assert main(["run", str(path), "--out", str(tmp_path / "runs"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "NMPC" not in out
    folder = next((tmp_path / "runs").iterdir())
    goal = json.loads((folder / "goal.json").read_text())
    by = {(g["case"].split(", ")[1], g["controller"]): g for g in goal}
    assert set(c for _, c in by) == {"KoopmanMPC (Polynomial(3) EDMD)", "PD rule"}
    for (case, controller), g in by.items():
        assert g["passed"] and g["steps_to_goal"] is not None and g["steps_to_goal"] <= 80
    # the reference: the rule run by hand, steps counted to the first state in the goal box and
    # the energy summed over them
    x, energy = np.zeros(2), 0.0
    for k in range(80):
        if 0.48 <= x[0] <= 0.52 and abs(x[1]) <= 0.05:
            break
        u = np.clip(np.sin(0.5) + 4.0 * (0.5 - x[0]) - 2.0 * x[1], -1.0, 1.0)
        energy, x = energy + u**2, pendulum(x, [u])
    rule = by[("from rest", "PD rule")]
    assert rule["steps_to_goal"] == k and rule["energy"] == pytest.approx(energy, rel=1e-12)
    report = (folder / "report.md").read_text()
    assert "NMPC on the true model did not run: the plant is a black box" in report
    assert "| interval | controller | reached the goal |" in report


def test_goal_task_checks_and_judges():
    task = GoalTask(cases=(("a", (0.0, 0.0)),), target=(0.5, 0.0), goal_low=(0.45, -np.inf),
                    goal_high=(np.inf, np.inf), max_steps=10)
    assert task.reached([[0.0, 0.0], [0.4, 0.0], [0.46, -3.0]]) == 2
    assert task.reached([[0.0, 0.0]]) is None
    with pytest.raises(KoopocError, match=r"^target: expected a state inside the goal set"):
        GoalTask(cases=(("a", (0.0, 0.0)),), target=(0.0, 0.0), goal_low=(0.45, 0), goal_high=(1, 1), max_steps=10)
    with pytest.raises(KoopocError, match="^cases, seeds: expected at least one start"):
        GoalTask(target=(0.5, 0.0), goal_low=(0.45, 0), goal_high=(1, 1), max_steps=10)
    with pytest.raises(KoopocError, match=r"^cases 'a' x0: expected shape \(2\), got \(1,\)"):
        GoalTask(cases=(("a", (0.0,)),), target=(0.5, 0.0), goal_low=(0.45, 0), goal_high=(1, 1), max_steps=10)


# -- gymnasium ------------------------------------------------------------------------------------
def test_gymnasium_adapter_bounds_dt_and_refusals():
    gym = pytest.importorskip("gymnasium")
    car = kp.plants.Gymnasium("MountainCarContinuous-v0", dt=1.0)
    np.testing.assert_array_equal(car.u_min, [-1.0]) and np.testing.assert_array_equal(car.u_max, [1.0])
    np.testing.assert_allclose(car.x_min, [-1.2, -0.07], rtol=1e-6)
    np.testing.assert_allclose(car.x_max, [0.6, 0.07], rtol=1e-6)
    assert (car.nx, car.nu, car.dt) == (2, 1, 1.0)
    pendulum_env = kp.plants.Gymnasium("Pendulum-v1", state="internal")
    assert pendulum_env.dt == 0.05 and pendulum_env.nx == 2            # env.unwrapped.dt
    np.testing.assert_array_equal(pendulum_env.u_max, [2.0])
    with pytest.raises(KoopocError, match="^dt: MountainCarContinuous-v0 states no step length"):
        kp.plants.Gymnasium("MountainCarContinuous-v0")
    with pytest.raises(KoopocError, match="^dt: expected Pendulum-v1's own step length 0.05 s, got 0.1"):
        kp.plants.Gymnasium("Pendulum-v1", state="internal", dt=0.1)
    with pytest.raises(KoopocError, match=r"^state: expected Pendulum-v1's observation to be its whole state"):
        kp.plants.Gymnasium("Pendulum-v1")
    with pytest.raises(KoopocError, match=r"^env: expected a continuous \(Box\) action space, got Discrete\(2\)"):
        kp.plants.Gymnasium(gym.make("CartPole-v1"))
    with pytest.raises(KoopocError, match="^get_state, set_state: expected both or neither"):
        kp.plants.Gymnasium("MountainCarContinuous-v0", dt=1.0, get_state=lambda env: env.unwrapped.state)


def test_gymnasium_seeded_resets_and_steps_equal_the_environments_own():
    gym = pytest.importorskip("gymnasium")
    car = kp.plants.Gymnasium("MountainCarContinuous-v0", dt=1.0)
    U = np.random.default_rng(0).uniform(-1, 1, size=(60, 1))
    first = car.simulate(car.reset(seed=7), U)
    again = car.simulate(car.reset(seed=7), U)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(car.reset(seed=7), car.reset(seed=8))
    # the reference: the environment itself, reset with the same seed and stepped with the same actions
    env = gym.make("MountainCarContinuous-v0")
    obs, _ = env.reset(seed=7)
    np.testing.assert_array_equal(first[0], obs)
    for k in range(60):
        obs, *_ = env.step(U[k].astype(np.float32))
        np.testing.assert_array_equal(first[k + 1], obs)
    # one step from a state the environment was never in: its own equations (gymnasium's source)
    x = np.array([-0.3, 0.01])
    v = x[1] + 0.5 * 0.0015 - 0.0025 * np.cos(3 * x[0])
    np.testing.assert_allclose(car.step(x, [0.5]), [x[0] + v, v], rtol=1e-6)


def test_gymnasium_internal_state_steps_the_environments_equations():
    pytest.importorskip("gymnasium")
    pend = kp.plants.Gymnasium("Pendulum-v1", state="internal")
    th, thdot, u = 0.4, -0.3, 1.5
    # Pendulum-v1: thdot' = thdot + (3 g / (2 l) sin th + 3 / (m l^2) u) dt, clipped to 8; th' = th + thdot' dt
    new_thdot = thdot + (3 * 10.0 / 2 * np.sin(th) + 3.0 * u) * 0.05
    np.testing.assert_allclose(pend.step([th, thdot], [u]), [th + new_thdot * 0.05, new_thdot], rtol=1e-12)


def test_the_shipped_mountaincar_controller_reaches_the_goal_from_starts_the_task_does_not_have():
    pytest.importorskip("gymnasium")
    from koopoc.app.problems import load_problem
    from koopoc.app.run import shipped_controllers

    problem = load_problem("mountaincar")
    label, _ = problem.model.controllers[1]
    mpc = shipped_controllers(problem, 1)[label]       # loaded from its folder: no training, no torch
    assert mpc.prediction == "relifted" and mpc.horizon == problem.mpc.horizon
    car = problem.plant_at(1)
    ref = np.tile(problem.task.target, (121, 1))
    for seed in (5, 6):                                  # the task's cases are seeds 0-4
        res = kp.simulate(car, mpc, car.reset(seed), ref, steps=120)
        k = problem.task.reached(res.x)
        assert k is not None and k < 100, (seed, k)      # the energy-pumping rule takes 106-109 from 0-4
        assert all(s.success for s in res.stats[:k])


def test_the_mountaincar_models_need_no_torch_where_the_refits_controller_is_shipped(tmp_path, monkeypatch):
    pytest.importorskip("gymnasium")
    import koopoc.app.run as run
    import koopoc.app.training as training
    from koopoc.app.problems import load_problem

    problem = load_problem("mountaincar")
    monkeypatch.setattr(training, "learner_class", lambda: pytest.fail("torch was asked for"))
    car = problem.plant_at(1)
    data = kp.data.random_excitation(car, 12, 40, x0_low=[-1.2, -0.07], x0_high=[0.6, 0.07], hold=20, seed=0)
    shipped = run.shipped_controllers(problem, 1)
    models = run.fit_models(problem, 1, data, data, tmp_path, False, False, skip=set(shipped))
    assert sorted(models) == ["DMDc", "Deep Koopman", "RBF EDMD"] and list(shipped) == [problem.model.controllers[1][0]]
