"""Closed loop: padding, metrics against hand computation, external plants, plots, reports."""
import numpy as np
import pytest

import koopoc as kp
from koopoc.mpc import SolveStats
from koopoc.plotting import save_figures
from koopoc.report import Row, markdown_table, text_table, write_report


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
