"""Delivery schedules, their metrics, and the schedule MPC on a learned (here: known) model."""
import casadi as ca
import numpy as np
import pytest

import koopoc as kp
from koopoc.pipeline import ScheduleMPC
from koopoc.pipeline.schedule import Schedule, ScheduleRun, run_schedule


def test_schedule_reads_seconds_and_timestamps_and_refuses_bad_rows(tmp_path):
    s = Schedule([0, 600, 1200], [800.0, 900.0, 700.0])
    assert s.at([0, 599, 600, 5000]).tolist() == [800.0, 800.0, 900.0, 700.0]
    (tmp_path / "a.csv").write_text("time,flow\n0,800\n600,900\n")
    (tmp_path / "b.csv").write_text("time,flow\n2026-03-01T06:00:00Z,800\n2026-03-01T06:10:00Z,900\n")
    for name in ("a.csv", "b.csv"):
        read = Schedule.from_csv(tmp_path / name)
        assert read.times.tolist() == [0.0, 600.0] and read.flows.tolist() == [800.0, 900.0]
    (tmp_path / "c.csv").write_text("time,flow\n0,800\n600,lots\n")
    with pytest.raises(kp.KoopocError, match=r"column 'flow', row 1: expected a flow in m3/h, got 'lots'"):
        Schedule.from_csv(tmp_path / "c.csv")
    now = "2026-03-01T06:05:00Z"   # the 800 row is in force; the change comes 300 s later
    relative = Schedule.from_csv(tmp_path / "b.csv", now=now)
    assert relative.times.tolist() == [0.0, 300.0] and relative.flows.tolist() == [800.0, 900.0]
    assert Schedule.from_csv(tmp_path / "b.csv", now="2026-03-01T06:05:00").times.tolist() == [0.0, 300.0]  # naive: UTC
    with pytest.raises(kp.KoopocError, match="it must say what flow holds now"):
        Schedule.from_csv(tmp_path / "b.csv", now="2026-03-01T05:00:00Z")
    with pytest.raises(kp.KoopocError, match="times: expected increasing change times starting at 0"):
        Schedule([0, 600, 600], [1.0, 2.0, 3.0])


def synthetic_run(flow, schedule, power=None, preview=True):
    t = np.arange(len(flow), dtype=float)
    outputs = {"delivery_flow": flow, "Ps_A": np.full_like(flow, 500.0), "Ps_B": np.full_like(flow, 400.0),
               "Pd_A": np.full_like(flow, 5000.0), "Pd_B": np.full_like(flow, 5000.0),
               "power": np.full_like(flow, 3600.0) if power is None else power}
    return ScheduleRun(t=t, outputs=outputs, target=schedule.at(t), u=np.zeros((1, 2)), stats=(), schedule=schedule,
                       control_interval=60.0, maop=6000.0, min_suction=300.0, tolerance=0.01, lead_s=100.0,
                       preview=preview)


def test_metrics_of_a_known_trace():
    schedule = Schedule([0, 1000], [800.0, 900.0])
    flow = np.full(2001, 800.0)
    flow[:50] = 700.0                 # settles after 50 s
    flow[950:1000] = 850.0            # leaves 50 s early: anticipation within the 100 s allowed
    flow[1000:1100] = np.linspace(850.0, 900.0, 100)
    flow[1100:] = 900.0
    flow[1300] = 880.0                # a blip out of the band while held: the hold ends there
    metrics = synthetic_run(flow, schedule).metrics
    first, second = metrics["periods"]
    assert first["settling_s"] == 50.0 and first["lead_s"] == 50.0 and first["settled"]
    assert second["settled"] and second["lead_s"] == 0.0
    assert second["settling_s"] == pytest.approx(1301 - 1000)  # the longest hold starts after the blip
    flow[1600] = 880.0                # two blips: no stretch of 10 min inside the band is left
    assert not synthetic_run(flow, schedule).metrics["periods"][1]["settled"]
    flow[1600] = 900.0
    assert metrics["energy_kwh"] == pytest.approx(2000.0)      # 3600 kW for 2000 s
    # 50 s at 700, 900 at 800, 50 at 850, the ramp's mean 875 for 100 s, 900 s at 900 less the blip's 20
    assert metrics["volume_m3"] == pytest.approx((50 * 700 + 900 * 800 + 50 * 850 + 100 * 875 + 900 * 900 - 20) / 3600)
    # without preview a controller has no reason to leave early: the same trace is not settled
    assert not synthetic_run(flow, schedule, preview=False).metrics["periods"][0]["settled"]
    assert metrics["maop_violation_s"] == 0 and metrics["suction_violation_s"] == 0
    assert metrics["line_pack_change_m3"] is None          # the trace carries no line pack
    flow[900:1000] = 850.0            # leaves 100 s early, then 1 s more: beyond the allowance
    flow[899] = 850.0
    assert not synthetic_run(flow, schedule).metrics["periods"][0]["settled"]


def toy_model():
    """A two-station 'line' whose measured state is (delivery_flow, Pd_A, Ps_B), linear in the
    speeds: flow lags 10 f_A + 8 f_B with time constant 2 steps; Pd_A = 80 f_A; Ps_B = 40 f_A - 10 f_B."""
    x = ca.SX.sym("x", 3)
    lift = ca.Function("lift", [x], [x])
    A = np.diag([0.6, 0.0, 0.0])
    B = np.array([[4.0, 3.2], [80.0, 0.0], [40.0, -10.0]])
    return A, B, kp.LiftedModel(lift, lift, A, B, C=np.eye(3), dt=60.0, state_names=["delivery_flow", "Pd_A", "Ps_B"],
                                input_names=["f_A", "f_B"])


class ToyLine:
    """The toy model with its flow gain off by ``gain``: the plant a schedule MPC meets."""

    def __init__(self, gain=1.0):
        self.A, self.B, _ = toy_model()
        self.B = self.B * np.array([[gain], [1.0], [1.0]])
        self.nx, self.nu, self.dt = 3, 2, 60.0

    def step(self, x, u):
        return self.A @ x + self.B @ u


@pytest.mark.parametrize("gain, bias_gain, offset_free", [(1.0, 0.3, True), (1.1, 0.3, True), (1.1, 0.0, False)])
def test_schedule_mpc_tracks_offset_free_within_the_pressure_limits(gain, bias_gain, offset_free):
    _, _, model = toy_model()
    mpc = ScheduleMPC(model, 20, f_min=[30.0, 30.0], f_max=[60.0, 60.0], maop=4400.0, min_suction=1500.0,
                      bias_gain=bias_gain, flow_weight=1.0, move_weight=1e-3, spread_weight=1e-3)
    line = ToyLine(gain)
    x = np.array([0.0, 0.0, 0.0])
    reference = np.zeros((21, 3))
    reference[:, 0] = 900.0
    for _ in range(60):
        u = mpc(x, reference)
        x = line.step(x, u)
    assert np.all(u >= 30.0 - 1e-9) and np.all(u <= 60.0 + 1e-9)
    assert x[1] <= 4400.0 * (1 + 1e-6)     # Pd_A = 80 f_A <= MAOP: f_A <= 55 Hz
    assert x[2] >= 1500.0 * (1 - 1e-6)     # Ps_B = 40 f_A - 10 f_B >= the minimum suction
    if offset_free:
        assert x[0] == pytest.approx(900.0, rel=1e-4)
    else:
        assert abs(x[0] - 900.0) > 5.0      # the gain error shows as a steady offset


def test_flow_integral_removes_the_offset_a_binding_limit_leaves():
    # the suction limit binds (Ps_B = 40 f_A - 10 f_B >= 1500) and the spread term then pulls against
    # the flow: the one-step bias alone settles 2.7 % off; the integral on the flow error removes it
    _, _, model = toy_model()
    settled = {}
    for integral_time in (None, 120.0):
        mpc = ScheduleMPC(model, 20, f_min=[30.0, 30.0], f_max=[60.0, 60.0], maop=4400.0, min_suction=1500.0,
                          flow_weight=1e-2, move_weight=1e-3, spread_weight=1.0, integral_time=integral_time,
                          integral_band=0.05)
        line, x = ToyLine(1.1), np.zeros(3)
        reference = np.tile([900.0, 0.0, 0.0], (21, 1))
        for _ in range(80):
            x = line.step(x, mpc(x, reference))
        assert x[2] >= 1500.0 * (1 - 1e-6)
        settled[integral_time] = x[0]
    assert abs(settled[None] - 900.0) > 0.02 * 900.0
    assert settled[120.0] == pytest.approx(900.0, rel=1e-5)
    with pytest.raises(kp.KoopocError, match="integral_time: expected a positive number"):
        ScheduleMPC(model, 5, f_min=[30.0, 30.0], f_max=[60.0, 60.0], maop=1e5, min_suction=0.0, integral_time=-1.0)


def test_schedule_mpc_holds_stopped_stations_at_zero():
    _, _, model = toy_model()
    mpc = ScheduleMPC(model, 10, f_min=[30.0, 30.0], f_max=[60.0, 60.0], maop=1e5, min_suction=-1e5, running=["A"])
    u = mpc(np.zeros(3), np.tile([500.0, 0.0, 0.0], (11, 1)))
    assert u[1] == 0.0 and 30.0 <= u[0] <= 60.0
    with pytest.raises(kp.KoopocError, match=r"running: expected station names from \['A', 'B'\]"):
        ScheduleMPC(model, 10, f_min=[30.0, 30.0], f_max=[60.0, 60.0], maop=1e5, min_suction=0.0, running=["C"])
    one = ScheduleMPC(model, 10, f_min=[30.0, 30.0], f_max=[60.0, 60.0], maop=1e5, min_suction=-1e5, running="A")
    np.testing.assert_array_equal(one(np.zeros(3), np.tile([500.0, 0.0, 0.0], (11, 1))), u)   # one name as a str


def test_rule_on_the_line_keeps_the_schedule():
    line = kp.pipeline.Pipeline()
    schedule = Schedule([0, 1800], [800.0, 900.0])
    x0 = line.steady_state(kp.pipeline.dispatch.common_frequency(line, 800.0).f)
    rule = kp.pipeline.CommonFrequencyPI(line.with_dt(60.0), dt=60.0)
    run = run_schedule(line, rule, schedule, x0, 3600)
    assert len(run.t) == 3601 and run.u.shape == (60, 5)
    first, second = run.metrics["periods"]
    assert first["settling_s"] == 0.0 and second["settled"]
    # the energy is the integral of the line's own power over the run (trapezoid rule as reference)
    p = run.outputs["power"]
    assert run.metrics["energy_kwh"] == pytest.approx(np.sum((p[1:] + p[:-1]) / 2) / 3600, rel=1e-4)
    with pytest.raises(kp.KoopocError, match="control_interval: the controller works at 60 s"):
        run_schedule(line, rule, schedule, x0, 600, control_interval=30)
    assert run.outputs["power"][0] == pytest.approx(kp.pipeline.dispatch.common_frequency(line, 800.0).power)
    # the run records the line's pack from its first state on (its physics: tests/test_pipeline.py)
    assert run.line_pack[0] == pytest.approx(line.line_pack(x0)) and run.line_pack.shape == run.t.shape
    assert run.metrics["line_pack_change_m3"] == pytest.approx(run.line_pack[-1] - run.line_pack[0])


def test_lineup_mpc_switches_models_with_the_line_up_the_table_gives():
    _, _, model = toy_model()
    table = lambda flow: ("A",) if flow < 600 else ("A", "B")  # noqa: E731
    mpc = kp.pipeline.LineupScheduleMPC({("A", "B"): model, ("A",): model}, table, 10, f_min=[30.0, 30.0],
                                   f_max=[60.0, 60.0], maop=1e5, min_suction=-1e5)
    line, x = ToyLine(), np.zeros(3)
    targets = [500.0] * 15 + [900.0] * 15
    for target in targets:
        u = mpc(x, np.tile([target, 0.0, 0.0], (11, 1)))
        if target < 600:
            assert u[1] == 0.0
        x = line.step(x, u)
    assert mpc.lineups == [("A",)] * 15 + [("A", "B")] * 15
    assert x[0] == pytest.approx(900.0, rel=1e-3)
    # stopping B: first the line-up in force holds it at its minimum speed; after shed_hold more
    # intervals there (and inside the limits) the line-up without it, on its own model, takes over
    _, _, alone = toy_model()
    mpc = kp.pipeline.LineupScheduleMPC({("A", "B"): model, ("A",): alone}, table, 10, f_min=[30.0, 30.0],
                                   f_max=[60.0, 60.0], maop=1e5, min_suction=-1e5, shed_hold=3)
    x, applied = np.zeros(3), []
    for target in [900.0] * 10 + [500.0] * 20:
        u = mpc(x, np.tile([target, 0.0, 0.0], (11, 1)))
        applied.append(u[1])
        x = line.step(x, u)
    assert mpc.shedding == [False] * 10 + [True] * 4 + [False] * 16   # one call to get there, three at it
    assert applied[10:14] == pytest.approx([30.0] * 4) and all(a == 0.0 for a in applied[14:])
    assert mpc.lineups == [("A", "B")] * 14 + [("A",)] * 16
    assert x[0] == pytest.approx(500.0, rel=1e-3)
    # a stop only from inside the limits: A alone cannot keep Pd_A = 80 f_A below 2300 kPa at its
    # minimum, so the shed never gets there and is given up after shed_limit intervals
    mpc = kp.pipeline.LineupScheduleMPC({("A", "B"): model, ("A",): alone}, table, 10, f_min=[30.0, 30.0],
                                   f_max=[60.0, 60.0], maop=2300.0, min_suction=-1e5, shed_hold=3, shed_limit=6)
    x = np.zeros(3)
    for target in [900.0] * 10 + [500.0] * 10 + [450.0]:
        x = line.step(x, mpc(x, np.tile([target, 0.0, 0.0], (11, 1))))
    assert mpc.shedding == [False] * 10 + [True] * 6 + [False] * 4 + [True]   # the new target tries again
    assert mpc.lineups == [("A", "B")] * 21 and mpc.shed_given_up == 1
    with pytest.raises(kp.KoopocError, match="du_max: a line-up switch caps a station"):
        kp.pipeline.LineupScheduleMPC({("A", "B"): model}, table, 10, f_min=[30.0, 30.0], f_max=[60.0, 60.0], maop=1e5,
                                 min_suction=-1e5, du_max=2.0)
    # seen ahead, a change within the line-up is started early; one that stops a station is not
    def first_move(flows):
        mpc = kp.pipeline.LineupScheduleMPC({("A", "B"): model, ("A",): model}, table, 10, f_min=[30.0, 30.0],
                                       f_max=[60.0, 60.0], maop=1e5, min_suction=-1e5)
        x = np.zeros(3)
        for _ in range(15):
            x = line.step(x, mpc(x, np.tile([900.0, 0.0, 0.0], (11, 1))))
        window = np.zeros((11, 3))
        window[:, 0] = flows
        return mpc(x, window)

    steady = first_move([900.0] * 11)
    np.testing.assert_array_equal(first_move([900.0] * 5 + [500.0] * 6), steady)
    assert np.abs(first_move([900.0] * 5 + [990.0] * 6) - steady).max() > 0.1
    # past a change within the line-up, the rows that need another one hold its last target
    np.testing.assert_array_equal(first_move([900.0] * 3 + [990.0] * 3 + [500.0] * 5),
                                  first_move([900.0] * 3 + [990.0] * 8))
    # a line-up without a model keeps the one in force
    mpc = kp.pipeline.LineupScheduleMPC({("A", "B"): model}, table, 10, f_min=[30.0, 30.0], f_max=[60.0, 60.0],
                                            maop=1e5, min_suction=-1e5)
    mpc(np.zeros(3), np.tile([500.0, 0.0, 0.0], (11, 1)))
    assert mpc.lineups == [("A", "B")]


def test_a_schedule_file_out_of_order_or_without_rows_is_refused(tmp_path):
    from koopoc.pipeline.schedule import Schedule

    path = tmp_path / "s.csv"
    path.write_text("time,flow\n")
    with pytest.raises(kp.KoopocError, match="only the header"):
        Schedule.from_csv(path)
    path.write_text("time,flow\n2026-03-01T00:00:00Z,800\n2026-03-01T02:00:00Z,900\n2026-03-01T01:00:00Z,850\n")
    with pytest.raises(kp.KoopocError, match="row 2: expected the changes in time order"):
        Schedule.from_csv(path, now="2026-03-01T00:30:00Z")
