"""The pump pipeline plant, its steady-state dispatch and the operator's PI rule."""
import itertools
import math

import numpy as np
import pytest

import koopoc as kp
from koopoc.pipeline.line import G, Segment, Station


@pytest.fixture(scope="module")
def line():
    return kp.pipeline.Pipeline()


def colebrook(reynolds, relative_roughness):
    """The implicit Colebrook-White friction factor by fixed-point iteration (the reference that
    Swamee-Jain approximates to about 1 %)."""
    f = 0.02
    for _ in range(100):
        f = (-2 * math.log10(relative_roughness / 3.7 + 2.51 / (reynolds * math.sqrt(f)))) ** -2
    return f


def test_friction_head_matches_darcy_weisbach_with_colebrook(line):
    p = line.params
    for flow_m3h in (300.0, 700.0, 1060.0):
        q = flow_m3h / 3600
        v = q / line.area
        reynolds = v * p["diameter"] / p["viscosity"]
        expected = colebrook(reynolds, p["roughness"] / p["diameter"]) * 50e3 / p["diameter"] * v**2 / (2 * G)
        assert float(line.friction_head(50e3, q)) == pytest.approx(expected, rel=0.015)
    assert float(line.friction_head(50e3, -0.2)) == pytest.approx(-float(line.friction_head(50e3, 0.2)))


def test_pump_curve_follows_the_affinity_laws_and_its_data_sheet(line):
    st = line.stations[0]
    rated = st.rated_flow / 3600
    assert float(line.pump_head(st, st.rated_frequency, rated)) == pytest.approx(st.rated_head)
    assert float(line.pump_head(st, st.rated_frequency, 0.0)) == pytest.approx(st.shutoff_head)
    # affinity: at speed ratio s the point (s Q, s^2 H) lies on the curve
    s = 0.75
    assert float(line.pump_head(st, s * st.rated_frequency, s * rated)) == pytest.approx(s**2 * st.rated_head)
    # at the best-efficiency point the power is rho g Q H / (eta_bep * 0.95)
    power = float(line.pump_power(st, st.rated_frequency, rated))
    assert power == pytest.approx(850 * G * rated * st.rated_head / (st.best_efficiency * 0.95) / 1e3)
    # off the best-efficiency point the same hydraulic power costs more shaft power
    for q in (0.6 * rated, 1.3 * rated):
        hydraulic = 850 * G * q * float(line.pump_head(st, st.rated_frequency, q)) / 1e3
        assert float(line.pump_power(st, st.rated_frequency, q)) > hydraulic / (st.best_efficiency * 0.95)
    # stopped: bypassed, no power
    assert float(line.pump_power(st, 0.0, rated)) == 0.0
    assert float(line.pump_head(st, 0.0, 1000 / 3600)) == pytest.approx(-line.params["bypass_loss"])


def test_steady_state_is_an_equilibrium_that_balances_the_heads(line):
    for f in ([60.0] * 5, [45.0, 50.0, 55.0, 40.0, 58.0], [60.0, 60.0, 60.0, 0.0, 60.0]):
        x = line.steady_state(f)
        assert np.abs(line.xdot(x, f)).max() < 1e-8
        assert np.allclose(x[:5], x[4])
        assert np.allclose(line.simulate(x, np.tile(f, (20, 1)))[-1], x, atol=1e-8)
    # the line's capacity, all stations at full speed: about 1060 m3/h
    assert line.outputs(line.steady_state([60.0] * 5))["delivery_flow"] == pytest.approx(1060, rel=0.01)


def test_outputs_are_pressures_and_power_of_the_state(line):
    f = [50.0] * 5
    y = line.outputs(line.steady_state(f))
    assert y["Ps_HS"] == pytest.approx(line.params["origin_pressure"])
    assert y["power"] == pytest.approx(sum(y[f"power_{s.name}"] for s in line.stations))
    # each station adds its pump head (rho g H) between suction and discharge
    for st in line.stations:
        head = float(line.pump_head(st, 50.0, y["delivery_flow"] / 3600))
        assert y[f"Pd_{st.name}"] - y[f"Ps_{st.name}"] == pytest.approx(850 * G * head / 1e3)


def test_line_pack_makes_an_upstream_step_slow_and_the_last_station_fast(line):
    def minutes_to_63_percent(station):
        f0 = np.full(5, 50.0)
        f1 = f0.copy()
        f1[station] = 55.0
        X = line.simulate(line.steady_state(f0), np.tile(f1, (3600, 1)))
        q = X[:, line.flow_index]
        final = line.steady_state(f1)[line.flow_index]
        return np.argmax((q - q[0]) / (final - q[0]) >= 0.63) / 60

    assert minutes_to_63_percent(0) > 15      # HS: the whole line's pack in between
    assert minutes_to_63_percent(4) < 0.5     # SF drives the delivery segment directly


def test_line_pack_changes_by_the_inflow_less_the_delivery(line):
    f0, f1 = np.full(5, 50.0), np.array([50.0, 50.0, 50.0, 0.0, 50.0])     # NB stops
    X = line.simulate(line.steady_state(f0), np.tile(f1, (1800, 1)))
    pack = line.line_pack(X)
    inflow, delivery = X[:, 0], X[:, line.flow_index]                    # m3/h
    stored = np.concatenate([[0.0], np.cumsum((inflow - delivery)[1:] + (inflow - delivery)[:-1]) / 2 * line.dt / 3600])
    assert pack[-1] - pack[0] > 10                                  # the stations upstream now supply NB's head
    np.testing.assert_allclose(pack - pack[0], stored, atol=1e-3 * np.ptp(pack))
    assert line.line_pack(X[0]) == pytest.approx(pack[0])


def test_speeds_between_stop_and_minimum_are_refused(line):
    with pytest.raises(kp.KoopocError, match="station WR must run within"):
        line.steady_state([50.0, 20.0, 50.0, 50.0, 50.0])
    with pytest.raises(kp.KoopocError, match="one segment downstream of each"):
        kp.pipeline.Pipeline(segments=line.segments[:3])
    with pytest.raises(kp.KoopocError, match="rated_head must be below shutoff_head"):
        Station("X", shutoff_head=100.0, rated_flow=900.0, rated_head=120.0, best_efficiency=0.8, elevation=0.0)


def test_common_frequency_delivers_the_flow(line):
    for flow in (650.0, 900.0, 1040.0):
        point = kp.pipeline.dispatch.common_frequency(line, flow)
        assert np.ptp(point.f) == 0
        assert point.flow == pytest.approx(flow, rel=1e-8)
    with pytest.raises(kp.KoopocError, match=r"above what stations .* deliver at their common maximum 60.0 Hz \(1060"):
        kp.pipeline.dispatch.common_frequency(line, 1200.0)


def two_station_line():
    stations = (Station("A", 900.0, 800.0, 700.0, 0.82, 0.0), Station("B", 700.0, 700.0, 560.0, 0.78, 20.0))
    return kp.pipeline.Pipeline(stations=stations, segments=(Segment(55e3, 20.0), Segment(50e3, 0.0)))


def brute_force_power(line, flow, grid=1201):
    """The least power over every line-up of two stations: a grid over one running station's speed,
    the other's by bisection on the head balance; points breaking a pressure limit dropped."""
    from scipy.optimize import brentq

    powers = []
    for lineup in ((True, True), (True, False), (False, True)):
        free = 1 if lineup[1] else 0  # the speed found by bisection
        for fg in np.linspace(36, 60, grid) if all(lineup) else [None]:
            def speeds(fb):
                f = [0.0, 0.0]
                f[free] = fb
                if fg is not None:
                    f[1 - free] = fg
                return f
            g = lambda fb: float(line.head_imbalance(speeds(fb), flow))  # noqa: E731
            if g(36.0) * g(60.0) > 0:  # no speed in range balances the heads
                continue
            f = speeds(brentq(g, 36.0, 60.0, xtol=1e-12))
            y = line.outputs(line.steady_state(f))
            if max(y["Pd_A"], y["Pd_B"]) <= line.maop and y["Ps_B"] >= line.min_suction:
                powers.append(y["power"])
    return min(powers)


@pytest.mark.slow
def test_optimal_dispatch_matches_a_brute_force_search():
    line = two_station_line()
    low, high = kp.pipeline.dispatch.deliverable_range(line)
    for flow in np.linspace(low, high, 5)[1:-1]:
        best = kp.pipeline.dispatch.optimal(line, flow)
        reference = brute_force_power(line, flow)
        assert best.power <= reference * (1 + 1e-6)
        assert best.power == pytest.approx(reference, rel=1e-4)
    with pytest.raises(kp.KoopocError, match=rf"the line delivers {low:.1f} to {high:.1f} m3/h"):
        kp.pipeline.dispatch.optimal(line, 0.9 * low)


@pytest.mark.slow
def test_optimal_dispatch_beats_the_rule_and_keeps_the_limits(line):
    for flow in (700.0, 950.0):
        best = kp.pipeline.dispatch.optimal(line, flow)
        rule = kp.pipeline.dispatch.common_frequency(line, flow)
        assert best.power <= rule.power + 1e-9
        assert best.flow == pytest.approx(flow, rel=1e-6)
        assert best.discharge.max() <= line.maop * (1 + 1e-6)
        assert best.suction[1:].min() >= line.min_suction * (1 - 1e-6)
        assert len(best.lineups) == 31
    with pytest.raises(kp.KoopocError, match=r"no line-up delivers 1500.0 m3/h .* to 106\d\.\d m3/h"):
        kp.pipeline.dispatch.optimal(line, 1500.0)
    assert kp.pipeline.dispatch.max_flow(line) == pytest.approx(1060, rel=0.01)


@pytest.mark.slow
def test_optimal_energy_sums_the_optimum_over_the_record(line):
    # on the grid the sum is exact: 30 min at 800 and 30 min at 900 m3/h
    flows = np.r_[np.full(1800, 800.0), np.full(1800, 900.0)]
    exact = (kp.pipeline.dispatch.optimal(line, 800.0).power + kp.pipeline.dispatch.optimal(line, 900.0).power) / 2
    assert kp.pipeline.dispatch.optimal_energy(line, flows, resolution=100.0) == pytest.approx(exact, rel=1e-9)
    # between grid points it interpolates: 853 m3/h between the optima at 850 and 860
    cache = {}
    record = np.r_[np.full(30, 850.0), np.full(30, 853.0), np.full(30, 860.0)]
    expected = [kp.pipeline.dispatch.optimal(line, q).power for q in (850.0, 853.0, 860.0)]
    interpolated = 0.7 * expected[0] + 0.3 * expected[2]
    assert kp.pipeline.dispatch.optimal_energy(line, record, dt=60.0, cache=cache) == pytest.approx(
        (expected[0] + interpolated + expected[2]) * 30 * 60 / 3600, rel=1e-9)
    assert interpolated == pytest.approx(expected[1], rel=5e-3)
    assert sorted(cache) == [850.0, 860.0]   # the optima it solved, kept for the next record
    with pytest.raises(kp.KoopocError, match="flows: expected positive finite flows"):
        kp.pipeline.dispatch.optimal_energy(line, [800.0, float("nan")])


def test_pi_rule_settles_on_the_target_and_never_leaves_the_speed_range():
    line = kp.pipeline.Pipeline(dt=10.0, substeps=10)
    rule = kp.pipeline.CommonFrequencyPI(line)
    x0 = line.steady_state([50.0] * 5)
    ref = np.tile(x0, (361, 1))
    ref[:, line.flow_index] = 900.0
    res = kp.simulate(line, rule, x0, ref)
    assert res.x[-1, line.flow_index] == pytest.approx(900.0, rel=1e-3)
    # the steady speed is the one the steady-state rule computes
    assert res.u[-1, 0] == pytest.approx(kp.pipeline.dispatch.common_frequency(line, 900.0).f[0], abs=5e-3)
    # a target beyond capacity holds the speed at the maximum, saturated, without winding up
    ref[:, line.flow_index] = 1500.0
    res = kp.simulate(line, rule, x0, ref)
    assert res.u.max() == 60.0 and res.stats[-1].status == "saturated"
    ref[:90, line.flow_index], ref[90:, line.flow_index] = 1500.0, 800.0
    res = kp.simulate(line, rule, x0, ref)
    assert res.u[91, 0] < 60.0  # leaves the limit on the first step the error changes sign
    with pytest.raises(kp.KoopocError, match="running: expected a non-empty list of station names"):
        kp.pipeline.CommonFrequencyPI(line, running=["XX"])


def test_pi_rule_restarts_from_a_given_frequency():
    line = kp.pipeline.Pipeline(dt=10.0, substeps=10)
    rule = kp.pipeline.CommonFrequencyPI(line)
    x = line.steady_state([50.0] * 5)
    x[line.speed_slice][3] = 0.0   # a station just restarted: its drive still near 0 Hz
    at_target = x.copy()            # no flow error: the first step stays where it starts
    rule.reset(frequency=47.5)
    assert np.allclose(rule(x, at_target)[0], 47.5)
    with pytest.raises(kp.KoopocError, match=r"frequency: expected within \[36.0, 60.0\] Hz, got 70"):
        rule.reset(frequency=70)


def test_dispatch_lineups_is_the_optimum_line_up_on_a_grid(line):
    from koopoc.pipeline import dispatch_lineups

    table = dispatch_lineups(line, resolution=10.0)
    assert table(700.0) == ("HS", "WR", "GL", "SF")          # NB stopped at low flow
    assert table(1000.0) == ("HS", "WR", "GL", "NB", "SF")
    assert table(702.0) == table(700.0)                        # the same grid point: looked up once


@pytest.mark.slow
def test_dispatch_lineups_runs_every_station_beyond_what_the_limits_allow(line):
    from koopoc.pipeline import dispatch_lineups

    assert dispatch_lineups(line, margin=150.0)(1100.0) == ("HS", "WR", "GL", "NB", "SF")
