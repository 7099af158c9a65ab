"""Closed loop: padding, metrics against hand computation, external plants, plots, reports."""
import numpy as np
import pytest

import koopoc as kp
from koopoc.app.report import Row, markdown_table, text_table, write_report
from koopoc.mpc import SolveStats
from koopoc.plotting import save_figures


class Integrator:
    """An external simulator with only step(): x+ = x + dt u, with no koopoc Plant behind it."""

    dt = 0.1

    def step(self, x, u):
        return x + self.dt * u


class Proportional:
    """u = gain (r_1 - x): follows the protocol, records a fixed fake solve time."""

    def __init__(self, gain, horizon=1):
        self.gain, self.horizon, self.calls, self.stats = gain, horizon, [], None

    def reset(self):
        self.calls = []

    def __call__(self, x, reference, u_reference=None):
        self.calls.append(reference.copy())
        self.stats = SolveStats(time=1e-3 * len(self.calls), iterations=1, status="ok", success=len(self.calls) != 2)
        return self.gain * (reference[min(1, len(reference) - 1)] - x)


def test_metrics_match_a_hand_computation():
    ctrl = Proportional(gain=5.0)            # x+ = x + 0.5 (1 - x): error halves every step
    res = kp.simulate(Integrator(), ctrl, [0.0], np.ones((5, 1)))
    err = 0.5 ** np.arange(5)
    np.testing.assert_allclose(res.x[:, 0], 1 - err)
    m = res.metrics
    assert m["mae"] == pytest.approx(err.mean())
    assert m["rmse"] == pytest.approx(np.sqrt((err**2).mean()))
    assert m["max_abs_error"]["x0"] == pytest.approx(1.0)
    assert m["final_error"]["x0"] == pytest.approx(err[-1])
    assert m["solve_ms_p50"] == pytest.approx(np.percentile([1, 2, 3, 4], 50))
    assert m["solve_ms_max"] == pytest.approx(4.0)
    assert m["failed_solves"] == 1
    assert res.settling_time([0.2]) == pytest.approx(0.3)
    assert res.holds_over_last([0.2], 0.1) and not res.holds_over_last([0.2], 0.3)


def test_short_reference_is_padded_with_its_last_row():
    ctrl = Proportional(gain=1.0, horizon=3)
    res = kp.simulate(Integrator(), ctrl, [0.0], np.array([[0.0], [1.0]]), steps=4)
    assert res.reference.shape == (5, 1)
    assert all(c.shape == (4, 1) for c in ctrl.calls)
    np.testing.assert_allclose(ctrl.calls[-1][:, 0], 1.0)


def test_angle_errors_are_wrapped():
    car = kp.plants.DubinsCar(dt=0.1)

    class Still:
        horizon, stats = 0, None

        def __call__(self, x, reference, u_reference=None):
            return np.zeros(2)

    ref = np.tile([0.0, 0.0, 2 * np.pi + 0.1, 0.0], (3, 1))
    res = kp.simulate(car, Still(), np.zeros(4), ref)
    np.testing.assert_allclose(res.error[:, 2], -0.1, atol=1e-12)


def test_bad_input():
    ctrl = Proportional(gain=1.0)
    with pytest.raises(kp.KoopocError, match="x0"):
        kp.simulate(Integrator(), ctrl, [np.nan], np.ones((3, 1)))
    with pytest.raises(kp.KoopocError, match="reference"):
        kp.simulate(kp.plants.DubinsCar(), ctrl, np.zeros(4), np.ones((3, 3)))
    with pytest.raises(kp.KoopocError, match="x0"):
        kp.simulate(kp.plants.DubinsCar(), ctrl, np.zeros(3), np.ones((3, 3)))
    with pytest.raises(kp.KoopocError, match="steps"):
        kp.simulate(Integrator(), ctrl, [0.0], np.ones((3, 1)), steps=0)

    class Exploding:
        def step(self, x, u):
            return x * np.inf

    with pytest.raises(kp.KoopocError, match="non-finite"):
        kp.simulate(Exploding(), ctrl, [1.0], np.ones((3, 1)))


def test_figures_and_report_are_written(tmp_path):
    car = kp.plants.DubinsCar(dt=0.05)
    nmpc = kp.NMPC(car, 5, Q=[10, 10, 1, 1], R=0.01)
    ref = np.column_stack([np.linspace(0, 0.5, 11), np.zeros((11, 2)), np.ones(11)])
    res = kp.simulate(car, nmpc, ref[0], ref)
    paths = save_figures({"NMPC": res}, tmp_path / "fig", xy=(0, 1))
    assert {p.name for p in paths} == {"states.png", "inputs.png", "solve_times.png", "path.png"}
    assert all(p.stat().st_size > 1000 for p in paths)
    rows = [Row("line", "NMPC", res, True)]
    report = write_report(tmp_path, "test", rows, settings={"N": 5}, figures=paths)
    text = report.read_text()
    assert "| line | NMPC |" in text and "fig/path.png" in text
    assert f"{res.metrics['mae']:.3e}" in markdown_table(rows)
    assert text_table(rows).splitlines()[0].startswith("case")


# -- diverged runs, envelopes and model checks (issue 17 item 4, issue 16 item 3) -------------
class Unstable:
    """x+ = 1.5 x + 0.1 u: the plant of an unstable lifted model, identity lift."""

    dt = 0.1

    def step(self, x, u):
        return 1.5 * np.asarray(x) + 0.1 * np.asarray(u)


def unstable_model(n, dt=0.1, **names):
    import casadi as ca

    x = ca.SX.sym("x", n)
    identity = ca.Function("lift", [x], [x])
    return kp.LiftedModel(identity, identity, 1.5 * np.eye(n), 0.1 * np.eye(n), np.eye(n), dt=dt, **names)


def weak_mpc(n, **names):
    """Koopman MPC on the unstable model with inputs too small (|u| <= 0.01) to hold it."""
    return kp.KoopmanMPC(unstable_model(n, **names), 5, Q=1.0, R=1e-4, u_min=-0.01, u_max=0.01)


def test_a_diverging_run_stops_where_it_leaves_the_envelope():
    # the reference holds x = 1, which needs u = -5; at u = -0.01 the state runs away as
    # x_k = 1.5^k (x0 - c) + c, c = 0.002. The envelope's top is 1 + 100 max(0, |1|, 1) = 101,
    # first passed at k = 12 (x_11 = 86.3, x_12 = 129.5)
    res = kp.simulate(Unstable(), weak_mpc(1), [1.0], np.ones((51, 1)))
    np.testing.assert_allclose(res.u, -0.01, atol=1e-9)
    k = np.arange(13)
    np.testing.assert_allclose(res.x[:, 0], 1.5 ** k * 0.998 + 0.002, rtol=1e-9)
    assert res.diverged and res.diverged_step == 12 and res.left_envelope == ("x0",)
    np.testing.assert_allclose(res.envelope, ([-99.0], [101.0]))
    assert res.x.shape == (13, 1) and res.u.shape == (12, 1) and res.reference.shape == (13, 1)
    m = res.metrics
    assert m["diverged"] and m["diverged_step"] == 12 and m["diverged_time"] == pytest.approx(1.2)
    assert m["steps"] == 12 and m["requested_steps"] == 50
    assert m["mae"] == pytest.approx(np.mean(np.abs(res.x[:, 0] - 1.0)))
    numbers = [v for v in m.values() if isinstance(v, float)] + [v for d in m.values() if isinstance(d, dict)
                                                                  for v in d.values()]
    assert numbers and np.all(np.isfinite(numbers))
    # the same run with the check off runs its 50 steps, and an explicit envelope is honoured
    assert not kp.simulate(Unstable(), weak_mpc(1), [1.0], np.ones((51, 1)), envelope=None).diverged
    tight = kp.simulate(Unstable(), weak_mpc(1), [1.0], np.ones((51, 1)), envelope=(-np.inf, 2.0))
    assert tight.diverged_step == 2                       # x_1 = 1.499, x_2 = 2.2475 > 2
    # multiple 10: top 1 + 10 = 11, x_5 = 7.58, x_6 = 11.37
    assert kp.simulate(Unstable(), weak_mpc(1), [1.0], np.ones((51, 1)), envelope=10.0).diverged_step == 6


def test_the_default_envelope_follows_its_rule():
    from koopoc.simulate import reference_envelope

    lo, hi = reference_envelope([0.0, 5.0, 0.0], [[2.0, 5.0, 0.0], [-1.0, 5.0, 0.0]])
    # spans 3, 0, 0; magnitudes 2, 5, 0; floor 1: scales 3, 5, 1
    np.testing.assert_allclose(lo, [-1 - 300, 5 - 500, -100])
    np.testing.assert_allclose(hi, [2 + 300, 5 + 500, 100])


def test_bad_envelopes_name_the_field():
    for bad in (True, "wide", (1.0, 2.0, 3.0), -1.0, 0.0):
        with pytest.raises(kp.KoopocError, match="envelope"):
            kp.simulate(Integrator(), Proportional(1.0), [0.0], np.ones((3, 1)), envelope=bad)
    with pytest.raises(kp.KoopocError, match=r"envelope: expected x0 inside it, got x0\[0\] = 0.0"):
        kp.simulate(Integrator(), Proportional(1.0), [0.0], np.ones((3, 1)), envelope=(0.5, 2.0))
    with pytest.raises(kp.KoopocError, match="envelope bounds: expected lower <= upper"):
        kp.simulate(Integrator(), Proportional(1.0), [0.0], np.ones((3, 1)), envelope=(1.0, -1.0))


class Deadbeat:
    """u = (r_1 - 1.5 x) / 0.1: puts the unstable plant exactly on the next reference row."""

    horizon, stats = 1, None

    def reset(self):
        pass

    def __call__(self, x, reference, u_reference=None):
        self.stats = SolveStats(time=1e-4, iterations=1, status="ok", success=True)
        return (reference[1] - 1.5 * np.asarray(x)) / 0.1


def test_figures_keep_the_reference_scale_and_mark_the_diverged_run(tmp_path):
    from koopoc.plotting import plot_inputs, plot_states, plot_xy

    k = np.arange(41)
    ref = np.column_stack([0.02 * k, 0.5 * np.sin(0.1 * k)])
    bad = kp.simulate(Unstable(), weak_mpc(2), [0.2, 0.2], ref)
    good = kp.simulate(Unstable(), Deadbeat(), ref[0], ref)
    np.testing.assert_allclose(good.x, ref, atol=1e-12)
    assert bad.diverged and not good.diverged and np.abs(bad.x[-1]).max() > 100
    results = {"diverging": bad, "deadbeat": good}
    lo, hi = ref.min(axis=0), ref.max(axis=0)
    span = hi - lo

    fig = plot_xy(results)
    fig.canvas.draw()                         # applies the equal aspect to the limits
    ax = fig.axes[0]
    for lim, i in ((ax.get_xlim(), 0), (ax.get_ylim(), 1)):
        # 5 % padding, and the equal aspect may widen one axis to about the other's span
        assert lo[i] - span.max() <= lim[0] <= lo[i] and hi[i] <= lim[1] <= hi[i] + span.max()
    crosses = [ln for ln in ax.get_lines() if ln.get_marker() == "X"]
    assert len(crosses) == 1
    cx, cy = crosses[0].get_xdata()[0], crosses[0].get_ydata()[0]
    assert ax.get_xlim()[0] <= cx <= ax.get_xlim()[1] and ax.get_ylim()[0] <= cy <= ax.get_ylim()[1]
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert f"diverging: diverged at t = {bad.diverged_step * 0.1:.2f} s (step {bad.diverged_step})" in texts

    fig = plot_states(results)
    for i, ax in enumerate(fig.axes):
        low, high = ax.get_ylim()
        assert lo[i] - 0.1 * span[i] <= low <= lo[i] and hi[i] <= high <= hi[i] + 0.1 * span[i]
    fig = plot_inputs(results)
    for i, ax in enumerate(fig.axes):           # the inputs that set the axes are the deadbeat's
        low, high = ax.get_ylim()
        assert low <= good.u[:, i].min() and high >= good.u[:, i].max()
        assert high - low <= 1.2 * np.ptp(np.concatenate([good.u[:, i], bad.u[:, i]]))
    paths = save_figures(results, tmp_path, xy=(0, 1))
    assert all(p.stat().st_size > 1000 for p in paths)


def test_a_diverged_run_is_reported_and_fails(tmp_path):
    import json

    res = kp.simulate(Unstable(), weak_mpc(1), [1.0], np.ones((51, 1)))
    row = Row("hold 1", "weak MPC", res, True)
    assert row.passed is False                   # a diverged run counts as failed, whatever was given
    assert "| t = 1.20 s (step 12 of 50) | NO |" in markdown_table([row])
    text = write_report(tmp_path, "test", [row], settings={}, figures=[]).read_text()
    assert "## Diverged runs" in text
    assert "- hold 1, weak MPC: stopped at t = 1.20 s (step 12 of 50): x0 = 129 outside [-99, 101]." in text
    raw = (tmp_path / "metrics.json").read_text()
    metrics = json.loads(raw)[0]
    assert metrics["diverged"] is True and metrics["diverged_step"] == 12 and metrics["passed"] is False
    assert "Infinity" not in raw and "NaN" not in raw


def test_a_model_at_another_dt_is_refused():
    car = kp.plants.DubinsCar(dt=0.05)
    mpc = kp.KoopmanMPC(unstable_model(4, dt=0.01), 5, Q=1.0, R=1.0)
    ref = np.zeros((11, 4))
    with pytest.raises(kp.KoopocError, match=r"^dt: expected controller.model at the plant's sampling "
                                             r"interval 0.05 s, got 0.01 s"):
        kp.simulate(car, mpc, np.zeros(4), ref)
    nmpc = kp.NMPC(kp.plants.DubinsCar(dt=0.01), 5, Q=1.0, R=1.0)
    with pytest.raises(kp.KoopocError, match=r"^dt: expected controller.plant .* 0.05 s, got 0.01 s"):
        kp.simulate(car, nmpc, np.zeros(4), ref)


def test_a_model_with_other_state_or_input_names_is_refused():
    car = kp.plants.DubinsCar(dt=0.1)
    ref = np.zeros((4, 4))
    other = weak_mpc(4, state_names=("x", "y", "v", "theta"))
    with pytest.raises(kp.KoopocError, match=r"^state_names: expected controller.model's to be the plant's "
                                             r"\('x', 'y', 'theta', 'v'\), got \('x', 'y', 'v', 'theta'\)"):
        kp.simulate(car, other, np.zeros(4), ref)
    model = unstable_model(4, state_names=car.state_names)
    swapped = kp.LiftedModel(model.lift_function, model.decode_function, model.A, 0.1 * np.ones((4, 2)), model.C,
                             dt=0.1, state_names=car.state_names, input_names=("a", "omega"))
    with pytest.raises(kp.KoopocError, match=r"^input_names: expected controller.model's to be the plant's "
                                             r"\('omega', 'a'\), got \('a', 'omega'\)"):
        kp.simulate(car, kp.KoopmanMPC(swapped, 3, Q=1.0, R=1.0), np.zeros(4), ref)
    # placeholders (x0, x1, ... / u0, u1, ...) on either side say nothing, so they are not compared
    unnamed = kp.LiftedModel(model.lift_function, model.decode_function, model.A, 0.1 * np.ones((4, 2)), model.C,
                             dt=0.1)
    assert kp.simulate(car, kp.KoopmanMPC(unnamed, 3, Q=1.0, R=1.0), np.zeros(4), ref).x.shape == (4, 4)
    named = kp.LiftedModel(model.lift_function, model.decode_function, model.A, 0.1 * np.ones((4, 2)), model.C,
                           dt=0.1, state_names=car.state_names, input_names=car.input_names)
    assert kp.simulate(car, kp.KoopmanMPC(named, 3, Q=1.0, R=1.0), np.zeros(4), ref).x.shape == (4, 4)


def test_a_controller_without_the_protocols_horizon_or_a_plant_without_step_is_refused():
    plant = kp.plants.DubinsCar(dt=0.05)
    ref = np.zeros((5, 4))

    def bare(x, window, u_reference=None):     # no horizon: its window length is unknown
        return np.zeros(2)

    with pytest.raises(kp.KoopocError, match="controller: expected the controller protocol's horizon"):
        kp.simulate(plant, bare, ref[0], ref)
    bare.horizon = -1
    with pytest.raises(kp.KoopocError, match="integer >= 0"):
        kp.simulate(plant, bare, ref[0], ref)
    bare.horizon = 0
    assert kp.simulate(plant, bare, ref[0], ref).x.shape == (5, 4)
    with pytest.raises(kp.KoopocError, match="plant: expected a koopoc Plant or an object with step"):
        kp.simulate("car", bare, ref[0], ref)
    with pytest.raises(kp.KoopocError, match="controller: expected a callable"):
        kp.simulate(plant, 5, ref[0], ref)


def test_the_loop_runs_on_one_blas_thread_and_restores_the_count():
    threadpoolctl = pytest.importorskip("threadpoolctl")

    def blas_threads():
        return [p["num_threads"] for p in threadpoolctl.threadpool_info() if p["user_api"] == "blas"]

    class Recording(Proportional):
        def __call__(self, x, reference, u_reference=None):
            self.threads = blas_threads()
            return super().__call__(x, reference, u_reference)

    before = blas_threads()
    if not before:
        pytest.skip("threadpoolctl finds no BLAS library here")
    controller = Recording(1.0)
    kp.simulate(Integrator(), controller, [0.0], np.ones((5, 1)))
    assert controller.threads and all(n == 1 for n in controller.threads) and blas_threads() == before
    kp.simulate(Integrator(), controller, [0.0], np.ones((5, 1)), single_blas_thread=False)
    assert controller.threads == before


def test_the_report_says_where_the_relifted_prediction_ran_and_the_load():
    from koopoc.app.report import machine_note

    fell_back = machine_note(1.5, {"fallback", "kernel"}, "no C compiler found (neither cc nor gcc on the path)")
    assert "predicted in numpy, not in its compiled C kernel" in fell_back and "neither cc nor gcc" in fell_back
    assert "load average of 1.5 at the start" in fell_back and "one BLAS thread" in fell_back
    assert "compiled C kernel." in machine_note(0.3, {"kernel"})
    assert "kernel" not in machine_note(0.3, set(), "ignored: no network re-lifted")


def test_the_report_finds_the_path_each_controller_re_lifted_on(monkeypatch):
    """The shipped cart-pole controller re-lifts its network in the kernel, or in the fallback
    when the kernel is off; the linear Koopman MPC and NMPC re-lift nothing."""
    from koopoc.app.run import network_path

    shipped = kp.load_controller("models/cartpole-controller")
    assert network_path(shipped) == ("kernel" if kp.mpc.kernel.kernel_library()[0] is not None else "fallback")
    monkeypatch.setenv("KOOPOC_COMPILE", "0")
    assert network_path(kp.load_controller("models/cartpole-controller")) == "fallback"
    assert network_path(kp.NMPC(kp.plants.CartPole(dt=0.05), 5, Q=1.0, R=1.0)) is None
    assert network_path(Proportional(1.0)) is None
