"""The synthesized pipeline historian and the reader: every fault kind repaired or refused."""
import numpy as np
import pandas as pd
import pytest

import koopoc as kp
from koopoc.data import historian

STATES = ["delivery_flow", "Pd_GL", "Ps_NB", "power"]
INPUTS = ["f_HS", "f_GL"]


@pytest.fixture(scope="module")
def record():
    return kp.pipeline.synthesize(hours=2.0, seed=3)


def tags_for(record, names):
    return {tag: name for tag, name in record.tags.items() if name in names}


def clean_frame(rows=600, start="2026-01-01T00:00:00Z"):
    """A small noise-free record with known values: a ramp state and a stepped set point."""
    t = pd.Timestamp(start) + pd.to_timedelta(np.arange(rows), unit="s")
    return pd.DataFrame({"time": t.strftime("%Y-%m-%dT%H:%M:%SZ"), "Q": 100.0 + 0.5 * np.arange(rows),
                         "P": 2000.0 + np.sin(np.arange(rows) / 30.0), "F": np.repeat([40.0, 45.0], rows // 2)})


def read_clean(frame, **kw):
    return historian.read(frame, states=["Q", "P"], inputs=["F"], stuck_after=None, **kw)


def test_synthesized_record_is_the_simulated_line_and_is_reproducible(record):
    again = kp.pipeline.synthesize(hours=2.0, seed=3)
    pd.testing.assert_frame_equal(record.frame, again.frame)
    assert len(record.clean) == 7200
    # the clean record is the plant's own output: power equals the sum of the stations'
    stations = [c for c in record.clean.columns if c.endswith("_KW") and c != "LINE_KW"]
    assert np.allclose(record.clean[stations].sum(axis=1), record.clean["LINE_KW"])
    kinds = {f["kind"] for f in record.faults}
    assert {"dropout", "stuck", "outage", "duplicate", "out_of_order"} <= kinds
    assert len(kp.pipeline.synthesize(hours=2.0, seed=4).frame) != len(record.frame) or \
        not kp.pipeline.synthesize(hours=2.0, seed=4).frame.equals(record.frame)


def test_read_repairs_the_synthesized_faults_and_recovers_the_clean_record(record):
    data = historian.read(record.frame, states=STATES, inputs=INPUTS, tags=tags_for(record, STATES + INPUTS))
    report = data.meta["historian"]
    faults = {k: [f for f in record.faults if f["kind"] == k] for k in ("duplicate", "out_of_order", "stuck", "outage")}
    assert report["duplicates"] == faults["duplicate"][0]["rows"]
    assert report["out_of_order"] == faults["out_of_order"][0]["rows"]
    stuck_tags = {f["tag"] for f in faults["stuck"] if tags_for(record, STATES).get(f["tag"])}
    assert {s["tag"] for s in report["stuck"]} == stuck_tags
    # the outage and every stuck run split the record: no piece spans one
    for fault in faults["outage"] + [f for f in faults["stuck"] if f["tag"] in stuck_tags]:
        start, end = pd.Timestamp(fault["start"]), pd.Timestamp(fault["end"])
        for piece in report["pieces"]:
            assert pd.Timestamp(piece["end"]) < start or pd.Timestamp(piece["start"]) > end
    # away from the faults every sample equals the clean record up to the sensor noise
    clean = record.clean.set_index(pd.to_datetime(record.clean["time"], utc=True))
    sigma = {"delivery_flow": 1.5, "Pd_GL": 6.0, "Ps_NB": 4.0, "power": 8.0}
    column = {name: tag for tag, name in record.tags.items()}
    for piece, x, u in zip(report["pieces"], data.x_list, data.u_list):
        times = pd.date_range(piece["start"], periods=len(x), freq="1s")
        for j, name in enumerate(STATES):
            error = x[:, j] - clean.loc[times, column[name]].to_numpy()
            assert np.abs(error).max() < 6 * sigma[name]
        for j, name in enumerate(INPUTS):
            assert np.allclose(u[:, j], clean.loc[times[:-1], column[name]].to_numpy())


def test_out_of_order_rows_are_sorted():
    frame = clean_frame()
    shuffled = frame.sample(frac=1.0, random_state=0)
    a, b = read_clean(frame), read_clean(shuffled)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)
    assert b.meta["historian"]["out_of_order"] > 0 and a.meta["historian"]["out_of_order"] == 0


def test_repeated_timestamps_keep_the_row_written_last():
    frame = clean_frame()
    resent = frame.iloc[[10]].copy()
    conflicting = frame.iloc[[20]].copy()
    conflicting["Q"] = -1.0
    data = read_clean(pd.concat([frame, resent, conflicting]))
    assert data.x[0, 10, 0] == frame["Q"][10]
    assert data.x[0, 20, 0] == -1.0
    report = data.meta["historian"]
    assert report["duplicates"] == 2 and report["conflicting_duplicates"] == 1


def test_short_dropouts_are_filled_and_long_gaps_split_without_interpolation():
    frame = clean_frame()
    frame.loc[100:102, "Q"] = np.nan       # 3 s: filled linearly (exact on a ramp)
    frame["F"] = frame["F"].astype(object)
    frame.loc[150:151, "F"] = ""           # a set point missing for 2 s: held
    frame.loc[300:359, "P"] = np.nan       # 60 s: a gap
    data = read_clean(frame)
    assert data.n_traj == 2
    assert np.allclose(data.x_list[0][100:103, 0], frame["Q"][100:103].index * 0.5 + 100.0)
    assert np.all(data.u_list[0][150:152, 0] == 40.0)
    report = data.meta["historian"]
    assert report["filled"] == {"Q": 3, "F": 2}
    assert report["gaps"] == [{"start": "2026-01-01T00:05:00Z", "end": "2026-01-01T00:05:59Z", "seconds": 60.0}]
    # nothing crosses the gap: the first piece ends before it, the second starts after it
    assert len(data.x_list[0]) == 300 and np.isclose(data.x_list[1][0, 0], frame["Q"][360])
    # missing rows (an outage) split the same way
    data = read_clean(frame.drop(index=range(300, 360)).assign(P=clean_frame()["P"].drop(index=range(300, 360))))
    assert data.n_traj == 2 and data.meta["historian"]["gaps"][0]["seconds"] == 60.0


def test_samples_off_the_grid_are_moved_to_the_nearest_instant():
    frame = clean_frame()
    t = pd.to_datetime(frame["time"], utc=True)
    jitter = pd.to_timedelta(np.where(np.arange(len(frame)) % 7 == 3, 0.3, 0.0), unit="s")
    frame["time"] = (t + jitter).dt.strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    data = read_clean(frame)
    report = data.meta["historian"]
    assert report["snapped"] == int(np.sum(np.arange(len(frame)) % 7 == 3))
    assert data.n_traj == 1 and np.array_equal(data.x[0, :, 0], clean_frame()["Q"].to_numpy())


def test_a_unit_starting_inside_a_step_splits_the_record_there():
    frame = clean_frame()
    frame["F"] = 40.0
    frame.loc[295:304, "F"] = 0.0       # stopped for 10 s: steps 29 and 30 of 10 s hold both states
    data = read_clean(frame, dt=10)
    report = data.meta["historian"]
    assert report["switching_steps_left_out"] == 2
    assert list(data.lengths) == [29, 28]   # 59 steps in 600 s, steps 29 and 30 left out
    assert np.all(np.concatenate(data.u_list) == 40.0)


def test_stuck_sensors_are_flagged_and_left_out():
    frame = clean_frame()
    frame["P"] = frame["P"] + np.random.default_rng(0).normal(0, 1.0, len(frame))
    frame.loc[200:399, "P"] = frame["P"][199]
    data = historian.read(frame, states=["Q", "P"], inputs=["F"], stuck_after=60)
    assert data.meta["historian"]["stuck"] == [{"tag": "P", "start": "2026-01-01T00:03:19Z",
                                                "end": "2026-01-01T00:06:39Z"}]
    assert data.n_traj == 2 and sum(len(x) for x in data.x_list) == 600 - 201


def test_resampling_takes_states_at_the_grid_and_averages_inputs():
    frame = clean_frame()
    frame.loc[295:299, "F"] = 50.0  # a set point that changes inside a 10 s step
    data = read_clean(frame, dt=10)
    assert data.dt == 10.0 and data.x.shape == (1, 60, 2)
    assert np.array_equal(data.x[0, :, 0], frame["Q"][::10].to_numpy())
    assert data.u[0, 29, 0] == pytest.approx((5 * 40.0 + 5 * 50.0) / 10)
    with pytest.raises(kp.KoopocError, match="dt: expected a whole multiple of the historian's period 1 s, got 2.5"):
        read_clean(frame, dt=2.5)


def test_bad_input_is_refused_naming_column_row_and_value(tmp_path):
    frame = clean_frame()
    bad = frame.astype(object)
    bad.loc[7, "P"] = "12,5 kPa"
    with pytest.raises(kp.KoopocError, match=r"column 'P', row 7: expected a number, an empty cell or a status .*, got '12,5 kPa'"):
        read_clean(bad)
    bad = frame.copy()
    bad.loc[3, "time"] = "yesterday"
    with pytest.raises(kp.KoopocError, match=r"column 'time', row 3: expected an ISO 8601 timestamp, got 'yesterday'"):
        read_clean(bad)
    with pytest.raises(kp.KoopocError, match=r"tag 'XX_FLOW' \(for 'Q'\) is not in the historian"):
        historian.read(frame, states=["Q"], inputs=["F"], tags={"XX_FLOW": "Q"})
    with pytest.raises(kp.KoopocError, match=r"state 'Z': expected a column 'Z'"):
        historian.read(frame, states=["Z"], inputs=["F"])
    with pytest.raises(kp.KoopocError, match="no historian file"):
        historian.read(tmp_path / "missing.csv", states=["Q"], inputs=["F"])
    short = frame.astype(object)
    short.loc[5::6, "Q"] = np.nan
    short.loc[5::12, "Q"] = ""
    with pytest.raises(kp.KoopocError, match="no piece of the record between gaps has 10 steps"):
        read_clean(short, max_fill=0.5)


def test_csv_and_parquet_read_alike(record, tmp_path):
    names = STATES + INPUTS
    a = historian.read(record.write(tmp_path / "h.csv"), states=STATES, inputs=INPUTS, tags=tags_for(record, names))
    b = historian.read(record.write(tmp_path / "h.parquet"), states=STATES, inputs=INPUTS, tags=tags_for(record, names))
    for xa, xb in zip(a.x_list + a.u_list, b.x_list + b.u_list):
        assert np.allclose(xa, xb, rtol=1e-12, atol=1e-9)
    with pytest.raises(kp.KoopocError, match="expected a .csv or .parquet"):
        record.write(tmp_path / "h.xlsx")


def test_by_lineup_splits_where_a_station_stops_or_starts():
    u = np.full((2, 60, 3), 50.0)
    u[0, 20:35, 1] = 0.0      # station 1 down for 15 steps, then back
    u[1, 50:, 2] = 0.0        # station 2 stops for the last 10 steps
    x = np.arange(2 * 61 * 1, dtype=float).reshape(2, 61, 1)
    data = kp.Trajectories(x, u, dt=60.0, input_names=["f_A", "f_B", "f_C"])
    parts = historian.by_lineup(data)
    assert {k: list(v.lengths) for k, v in parts.items()} == {
        ("f_A", "f_B", "f_C"): [20, 25, 50], ("f_A", "f_C"): [15], ("f_A", "f_B"): [10]}
    # each piece keeps its own states: x[a..b] with the inputs u[a..b-1]
    assert np.array_equal(parts[("f_A", "f_C")].x_list[0][:, 0], x[0, 20:36, 0])
    assert list(historian.by_lineup(data, min_steps=16)) == [("f_A", "f_B", "f_C")]


@pytest.mark.slow
def test_operators_with_a_lineup_table_stop_stations_where_the_dispatch_does():
    record = kp.pipeline.synthesize(hours=6.0, seed=2, schedule_hours=(1.0, 1.5), lineup_table=True, faults=False)
    changes = [f for f in record.faults if f["kind"] == "lineup"]
    assert changes
    inputs = [f"f_{s}" for s in ("HS", "WR", "GL", "NB", "SF")]
    data = historian.read(record.clean, states=["delivery_flow"], inputs=inputs, stuck_after=None,
                          tags=tags_for(record, ["delivery_flow"] + inputs), dt=60)
    parts = historian.by_lineup(data, min_steps=1)
    assert len(parts) >= 2 and tuple(inputs) in parts
    line = kp.pipeline.Pipeline()
    clean = record.clean
    for change in changes:   # the line-up chosen is the dispatch optimum's for the target then
        row = clean[clean["time"] == change["start"]].iloc[0]
        best = kp.pipeline.dispatch.optimal(line, row["SCHEDULE_FLOW"]).f
        assert change["running"] == [s.name for s, f in zip(line.stations, best) if f > 0]
    # under a partial line-up the operators still trim single stations: steps where one running
    # station moves by a trim (>= 1 Hz) and the others hardly move (a model needs that to tell them apart)
    f = clean[[f"{s}_FREQ_SP" for s in ("HS", "WR", "GL", "NB", "SF")]].to_numpy()
    partial = (f == 0).any(axis=1)
    same = partial[1:] & partial[:-1] & ((f[1:] > 0) == (f[:-1] > 0)).all(axis=1)
    moves = np.abs(np.diff(f, axis=0))
    single = same & ((moves >= 0.9).sum(axis=1) == 1) & ((moves < 0.5).sum(axis=1) == 4)
    assert single.sum() >= 2


# -- exports as they come, and time zones ----------------------------------------------------------
def test_a_pi_style_export_reads_with_spaced_headers_and_status_cells(tmp_path):
    frame = clean_frame()
    export = frame.astype(object).rename(columns={"time": "Timestamp ", "Q": " FlowRate", "P": "P ", "F": " F"})
    export.loc[[10, 11], " FlowRate"] = "I/O Timeout"
    export.loc[40, "P "] = " bad input "
    path = tmp_path / "pi.csv"
    export.to_csv(path, index=False)
    data = historian.read(path, states=["Q", "P"], inputs=["F"], tags={"FlowRate": "Q"}, time="Timestamp",
                          stuck_after=None)
    meta = data.meta["historian"]
    assert meta["status_cells"] == {"FlowRate": 2, "P": 1}
    assert meta["renamed_columns"] == {"Timestamp": "Timestamp ", "FlowRate": " FlowRate", "P": "P ", "F": " F"}
    assert meta["filled"] == {"FlowRate": 2, "P": 1}                       # short dropouts, filled
    np.testing.assert_allclose(data.x_list[0][:, 0], frame["Q"].to_numpy()[:len(data.x_list[0])])   # a ramp: exact
    with pytest.raises(kp.KoopocError, match="expected a number, an empty cell or a status"):
        historian.read(path, states=["Q", "P"], inputs=["F"], tags={"FlowRate": "Q"}, time="Timestamp",
                       status_strings=("Scan Off",))


def test_duplicated_columns_infinities_and_complex_values_are_refused(tmp_path):
    frame = clean_frame()
    path = tmp_path / "dup.csv"
    frame.to_csv(path, index=False)
    path.write_text(path.read_text().replace("time,Q,P,F", "time,Q,P,Q", 1))
    with pytest.raises(kp.KoopocError, match="columns 1 and 3 are both named 'Q'"):
        historian.read(path, states=["Q"], inputs=["P"])
    spaced = frame.rename(columns={"F": "Q "})
    with pytest.raises(kp.KoopocError, match="both named 'Q' \\(after stripping spaces\\)"):
        historian.read(spaced, states=["Q"], inputs=["P"])
    bad = frame.copy()
    bad.loc[5, "P"] = np.inf
    with pytest.raises(kp.KoopocError, match="column 'P', row 5: expected a finite number"):
        read_clean(bad)
    bad = frame.astype({"P": complex})
    with pytest.raises(kp.KoopocError, match="complex"):
        read_clean(bad)


def test_naive_and_zoned_times_are_not_mixed_and_naive_ones_need_a_zone():
    frame = clean_frame()
    mixed = frame.copy()
    mixed.loc[3, "time"] = "2026-01-01T00:00:03"
    with pytest.raises(kp.KoopocError, match=r"mixes times with a zone \(row 0.*without one \(row 3"):
        read_clean(mixed)
    naive = frame.assign(time=frame["time"].str.rstrip("Z"))
    with pytest.raises(kp.KoopocError, match="times without a zone.*time_zone="):
        read_clean(naive)
    a, b = read_clean(naive, time_zone="UTC"), read_clean(frame)
    np.testing.assert_array_equal(a.x_list[0], b.x_list[0])
    with pytest.raises(kp.KoopocError, match="Not/AZone"):
        read_clean(naive, time_zone="Not/AZone")


def _local(start: str, end: str, zone: str):
    t = pd.date_range(start, end, freq="1min", tz=zone)
    return pd.DataFrame({"time": t.tz_localize(None).strftime("%Y-%m-%dT%H:%M:%S"), "Q": np.arange(len(t), dtype=float),
                         "P": np.ones(len(t)), "F": np.ones(len(t))})


def test_daylight_saving_changes_read_right_with_a_time_zone():
    autumn = _local("2026-10-25 00:00", "2026-10-25 04:00", "Europe/Berlin")     # 02:00-02:59 twice
    assert autumn["time"].duplicated().sum() == 60
    data = read_clean(autumn, time_zone="Europe/Berlin")
    meta = data.meta["historian"]
    assert meta["duplicates"] == 0 and meta["gaps"] == [] and len(data) == 1
    np.testing.assert_array_equal(data.x_list[0][:, 0], np.arange(len(autumn)))   # every row, in order
    spring = _local("2026-03-29 00:00", "2026-03-29 05:00", "Europe/Berlin")     # 02:00-02:59 never happens
    data = read_clean(spring, time_zone="Europe/Berlin")
    assert data.meta["historian"]["gaps"] == [] and data.x_list[0].shape[0] == len(spring)
    skipped = spring.copy()
    skipped.loc[3, "time"] = "2026-03-29T02:30:00"
    with pytest.raises(kp.KoopocError, match="2026-03-29 02:30:00 is a nonexistent time"):
        read_clean(skipped.sort_values("time"), time_zone="Europe/Berlin")


def test_a_row_dated_far_away_is_refused_naming_it():
    frame = clean_frame()
    frame.loc[123, "time"] = "2126-01-01T00:00:00Z"
    with pytest.raises(kp.KoopocError, match="the time of row 123 .*2126-01-01"):
        read_clean(frame)


def test_large_repairs_warn_and_a_held_set_point_is_flagged():
    frame = clean_frame()
    shuffled = frame.iloc[np.arange(len(frame)) ^ 1]                  # each pair of rows swapped
    with pytest.warns(UserWarning, match="large repairs.*rows out of order"):
        read_clean(shuffled)
    data = historian.read(frame, states=["Q", "P"], inputs=["F"], stuck_after=None, stuck_input_after=200.0)
    held = data.meta["historian"]["stuck_inputs"]
    assert [h["tag"] for h in held] == ["F", "F"]                      # 40 for 300 s, then 45 for 300 s
    assert held[0]["start"] == "2026-01-01T00:00:00Z" and held[1]["end"] == "2026-01-01T00:09:59Z"
