"""The thesis's pipeline (section 3.3): five pump stations on a 16-inch crude/NGL line.

The models never see the simulator's equations: they learn from synthesized historians (14 days at
1 Hz, read at 60 s), ten days to train, two to validate, two held out to judge: the main one, with
every station running, from operators who run the common-frequency rule, and one per partial
line-up from operators who stop stations by the dispatch table. The Koopman MPC then
runs the true line against delivery schedules beside the operators' common-frequency PI rule, and
both beside the steady dispatch optimum at the flows they held.
"""
import koopoc as kp

STATIONS = [kp.pipeline.StationNames(s) for s in ("HS", "WR", "GL", "NB", "SF")]

problem = kp.PipelineProblem(
    name="pipeline",
    line=kp.pipeline.Pipeline,
    historian=kp.HistorianSpec(
        states=("delivery_flow",) + tuple(s.suction for s in STATIONS[1:]) + tuple(s.discharge for s in STATIONS)
        + ("power",),
        inputs=tuple(s.setpoint for s in STATIONS),
        dt=60.0, hours=14 * 24.0, seed=0, days=(10, 2, 2)),
    model=kp.ModelSpec(
        # stable, time_limit, a4, select, refit, window_stride, min_epoch_batches, threads,
        # extend_runs: the settings the shipped models were trained with, which are no longer the
        # defaults (issue 21)
        deep=dict(num_real=10, num_complex_pairs=5, widths=(64, 64), seed=0, stable=False),
        training=dict(epochs=300, num_shifts=30, num_shifts_middle=30, batch_size=128, lr=1e-3, patience=30,
                      time_limit=None, a4=0.0, select="loss", refit=False, window_stride=1, min_epoch_batches=0,
                      threads=None, extend_runs=None),
        refit=True,
        shipped={1: "models/pipeline"}),
    # pressure_margin: three times the shipped model's largest one-step RMS discharge error on the
    # validation days (50 kPa, GL): the model's pressures are right to about that
    # integral_time: the flow integral that removes what the offset estimate leaves (5 control intervals)
    mpc=dict(horizon=60, move_blocks=12, flow_weight=1e-2, move_weight=1.0, spread_weight=1.0, bias_gain=0.3,
             pressure_margin=kp.defaults.PRESSURE_MARGIN, integral_time=300.0),
    # the dispatch optimum stops NB at 650-850 m3/h and SF near 900: a model for each of those
    # line-ups, learned from a fortnight of operators who follow a line-up table
    lineups=((("HS", "WR", "GL", "SF"), "models/pipeline-without-NB"),
             (("HS", "WR", "GL", "NB"), "models/pipeline-without-SF")),
    lineup_historian=dict(synthesize={"lineup_table": True}),
    scenarios=(
        kp.ScheduleScenario("up, up, down", times=(0, 3 * 3600, 6 * 3600), flows=(800.0, 950.0, 700.0),
                            start_flow=760.0, duration=9 * 3600),
        kp.ScheduleScenario("low and high", times=(0, 2 * 3600, 5 * 3600), flows=(660.0, 1020.0, 850.0),
                            start_flow=900.0, duration=8 * 3600),
        kp.ScheduleScenario("high flow under a pressure restriction", times=(0, 3600), flows=(850.0, 1000.0),
                            start_flow=850.0, duration=3 * 3600, maop=8000.0),
        kp.ScheduleScenario("up, up, down, seen ahead", times=(0, 3 * 3600, 6 * 3600), flows=(800.0, 950.0, 700.0),
                            start_flow=760.0, duration=9 * 3600, preview=True),
        # starts and ends at 950 m3/h with every station running: the line pack it ends with is the
        # one it started with, so its energy against the steady optimum counts no stored oil
        kp.ScheduleScenario("stops and starts, back to the start", times=(0, 3 * 3600, 6 * 3600, 9 * 3600),
                            flows=(700.0, 950.0, 800.0, 950.0), start_flow=950.0, duration=12 * 3600),
    ),
    description="Delivery schedules on the true line: the operators' common-frequency PI rule against Koopman MPC "
                "(60 s control interval, 60-step horizon in 12 move blocks) on Deep Koopman models learned from "
                "historians alone, one per line-up, the line-up taken from the dispatch table.",
)
