"""Read a historian export (timestamped CSV or Parquet) into Trajectories on a uniform grid.

What a historian does to data, and what :func:`read` does about each:

============================  ===================================================================
repeated timestamps           the row written last (in file order) is kept; counted, and counted
                              apart when the repeated rows disagree
rows out of time order        sorted; counted
samples off the grid          moved to the nearest grid instant; counted
short dropouts (NaN, empty)   filled when at most ``max_fill`` seconds long and inside the record:
                              states linearly, inputs (set points) by holding the last value
stuck sensors                 a state repeating one exact value for ``stuck_after`` seconds or more
                              is treated as missing over that run; flagged in the report
longer gaps, outages          the record is split there; nothing is ever interpolated across them
an input switching 0 <-> not  within one step of ``dt`` (a unit stopping or starting): the record is
                              split there and that step left out (its mean is neither state)
non-numbers, bad timestamps   refused: a KoopocError naming the column, the row and the value
a tag missing from the file   refused, naming the tag and the model name it was mapped to
============================  ===================================================================

States are sampled at the grid instants k dt; the input of step k is the mean of the recorded set
points over [k dt, (k+1) dt) (equal to the set point itself when it held over the step).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ...errors import KoopocError, check_positive
from ..trajectories import Trajectories


def _load(source):
    import pandas as pd

    if isinstance(source, pd.DataFrame):
        return source.copy(), "frame"
    path = Path(source)
    if not path.exists():
        raise KoopocError(f"path: no historian file at {path}")
    try:
        if path.suffix == ".parquet":
            return pd.read_parquet(path), str(path)
        if path.suffix == ".csv":
            return pd.read_csv(path, dtype=str, keep_default_na=False), str(path)
    except Exception as exc:
        raise KoopocError(f"{path}: could not read the historian ({type(exc).__name__}: {exc})") from None
    raise KoopocError(f"path: expected a .csv or .parquet historian, got {path.name!r}")


def _columns(df, src, states, inputs, tags, time):
    """The file column of every state and input, checked against the file."""
    if time not in df.columns:
        raise KoopocError(f"{src}: expected a time column {time!r}, got columns {list(df.columns)}")
    if tags is None:
        column_of = {}
    else:
        unknown = [t for t in tags if t not in df.columns]
        if unknown:
            raise KoopocError(f"{src}: tags: tag {unknown[0]!r} (for {tags[unknown[0]]!r}) is not in the "
                              f"historian; its columns are {list(df.columns)}")
        column_of = {}
        for tag, name in tags.items():
            if name in column_of:
                raise KoopocError(f"tags: {name!r} is mapped from two tags, {column_of[name]!r} and {tag!r}")
            column_of[name] = tag
    cols = []
    for role, names in (("state", states), ("input", inputs)):
        for name in names:
            col = column_of.get(name, name)
            if col not in df.columns:
                raise KoopocError(f"{src}: {role} {name!r}: expected a column {col!r} in the historian"
                                  f"{'' if tags is None else ' (or a tag mapped to it)'}, got columns "
                                  f"{list(df.columns)}")
            cols.append(col)
    return cols


def _timestamps(df, src, time):
    import pandas as pd

    raw = df[time]
    ts = pd.to_datetime(raw, utc=True, errors="coerce", format="ISO8601")
    bad = np.flatnonzero(ts.isna().to_numpy())
    if bad.size:
        raise KoopocError(f"{src}: column {time!r}, row {bad[0]}: expected an ISO 8601 timestamp, got "
                          f"{raw.iloc[bad[0]]!r}")
    return ts


def _numbers(df, src, cols) -> np.ndarray:
    import pandas as pd

    values = np.empty((len(df), len(cols)))
    for j, col in enumerate(cols):
        raw = df[col]
        num = pd.to_numeric(raw, errors="coerce")
        text = raw.astype(str).str.strip().str.lower()
        missing = raw.isna() | text.isin(["", "nan", "null", "none"])
        bad = np.flatnonzero((num.isna() & ~missing).to_numpy())
        if bad.size:
            raise KoopocError(f"{src}: column {col!r}, row {bad[0]}: expected a number or an empty cell, "
                              f"got {raw.iloc[bad[0]]!r}")
        values[:, j] = num.to_numpy(dtype=float)
    return values


def _runs(mask: np.ndarray):
    """(start, stop) of every maximal run of True in a 1-D boolean array."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def read(source, *, states, inputs, dt=None, tags=None, time: str = "time", max_fill: float = 5.0,
         stuck_after: float | None = 120.0, min_steps: int = 10) -> Trajectories:
    """Historian rows -> Trajectories: validated, sorted, de-duplicated, on a uniform grid, split
    at gaps (see the module docstring for each repair).

    Parameters
    ----------
    source : str, Path or pandas.DataFrame
        A .csv or .parquet file, or a frame, with a timestamp column and one column per tag.
    states, inputs : sequence of str
        Model names of the states and inputs, in order.
    dt : float, optional
        The grid in seconds; a whole multiple of the record's own period (default: that period,
        the median spacing of its timestamps).
    tags : dict, optional
        Historian tag -> model name; without it the columns carry the model names.
    max_fill : float
        Longest dropout (seconds) filled; longer gaps split the record.
    stuck_after : float or None
        A state repeating one exact value over this many seconds of samples (120 s: 120 samples
        at 1 s) or more is treated as missing there
        (a noisy sensor never repeats itself that long); None turns the check off, for noise-free
        records.
    min_steps : int
        Pieces between gaps with fewer grid steps are left out (counted in the report).

    Returns
    -------
    Trajectories
        One trajectory per piece between gaps; ``meta["historian"]`` reports every repair (counts,
        the stuck runs and gaps with their times, the pieces' start and end).

    Examples
    --------
    >>> import koopoc as kp
    >>> record = kp.data.historian.synthesize(hours=0.5, seed=1)
    >>> data = kp.data.historian.read(record.frame, states=["delivery_flow"], inputs=["f_HS"],
    ...                               tags={"DLV_FLOW": "delivery_flow", "HS_FREQ_SP": "f_HS"}, dt=10)
    >>> data.dt, data.meta["historian"]["duplicates"] == record.faults[-2]["rows"]
    (10.0, True)
    """
    states, inputs = ([c] if isinstance(c, str) else list(c) for c in (states, inputs))
    if not states:
        raise KoopocError("states: expected at least one state name, got none")
    check_positive(max_fill, "max_fill")
    if stuck_after is not None:
        check_positive(stuck_after, "stuck_after")
    check_positive(min_steps, "min_steps", integer=True)
    df, src = _load(source)
    if len(df) < 2:
        raise KoopocError(f"{src}: expected at least two rows, got {len(df)}")
    cols = _columns(df, src, states, inputs, tags, time)
    ts = _timestamps(df, src, time)
    values = _numbers(df, src, cols)
    seconds = (ts - ts.min()).dt.total_seconds().to_numpy()
    report = {"source": src, "rows": int(len(df)), "out_of_order": int(np.sum(np.diff(seconds) < 0))}

    # repeated timestamps: the last written wins
    import pandas as pd

    repeated = pd.Series(seconds).duplicated(keep="last").to_numpy()
    kept_of = pd.Series(np.arange(len(seconds))).groupby(seconds).transform("last").to_numpy()
    disagree = [i for i in np.flatnonzero(repeated)
                if not np.array_equal(values[i], values[kept_of[i]], equal_nan=True)]
    report.update(duplicates=int(repeated.sum()), conflicting_duplicates=len(disagree))
    seconds, values = seconds[~repeated], values[~repeated]
    order = np.argsort(seconds, kind="stable")
    seconds, values = seconds[order], values[order]

    period = float(np.median(np.diff(seconds)))
    if period <= 0:
        raise KoopocError(f"{src}: column {time!r}: cannot infer the sampling period from the timestamps")
    if dt is None:
        dt = period
    check_positive(dt, "dt")
    stride = int(round(dt / period))
    if stride < 1 or abs(stride * period - dt) > 1e-6 * dt:
        raise KoopocError(f"dt: expected a whole multiple of the historian's period {period:g} s, got {dt}")
    index = np.rint(seconds / period).astype(int)
    report["snapped"] = int(np.sum(np.abs(seconds - index * period) > 1e-6 * period))
    collide = pd.Series(index).duplicated(keep="last").to_numpy()  # two samples on one grid instant
    report["duplicates"] += int(collide.sum())
    index, values = index[~collide], values[~collide]
    grid = np.full((index[-1] + 1, len(cols)), np.nan)
    grid[index] = values
    t0 = ts.min()
    stamp = lambda k: (t0 + pd.Timedelta(seconds=float(k * period))).strftime("%Y-%m-%dT%H:%M:%SZ")  # noqa: E731

    n_states = len(states)
    report["stuck"] = []
    hold = np.inf if stuck_after is None else int(np.ceil(stuck_after / period))
    for j in range(n_states):
        column = grid[:, j]
        same = np.concatenate([[False], column[1:] == column[:-1]])
        for a, b in _runs(same):
            if b - a + 1 >= hold:
                column[a - 1:b] = np.nan
                report["stuck"].append({"tag": cols[j], "start": stamp(a - 1), "end": stamp(b - 1)})

    fill = int(np.floor(max_fill / period))
    report["filled"] = {}
    for j in range(len(cols)):
        column = grid[:, j]
        for a, b in _runs(np.isnan(column)):
            if a == 0 or b == len(column) or b - a > fill:
                continue
            if j < n_states:
                column[a:b] = np.interp(np.arange(a, b), [a - 1, b], [column[a - 1], column[b]])
            else:
                column[a:b] = column[a - 1]
            report["filled"][cols[j]] = report["filled"].get(cols[j], 0) + int(b - a)

    complete = ~np.isnan(grid).any(axis=1)
    report["gaps"] = [{"start": stamp(a), "end": stamp(b - 1), "seconds": float((b - a) * period)}
                      for a, b in _runs(~complete)]
    xs, us, pieces, short, switches = [], [], [], 0, 0
    for a, b in _runs(complete):
        steps = (b - a - 1) // stride
        blocks = grid[a:a + steps * stride, n_states:].reshape(steps, stride, len(inputs))
        # a step in which an input switches between 0 and non-zero (a unit stopping or starting)
        # has a mean that is neither: the record is split there and that step left out
        on = blocks != 0
        mixed = np.any(on.any(axis=1) & ~on.all(axis=1), axis=1)
        switches += int(mixed.sum())
        for c, d in _runs(~mixed):
            if d - c < min_steps:
                short += 1
                continue
            start = a + c * stride
            xs.append(grid[start:a + d * stride + 1:stride, :n_states])
            us.append(blocks[c:d].mean(axis=1))
            pieces.append({"start": stamp(start), "end": stamp(a + d * stride), "steps": int(d - c)})
    report.update(pieces=pieces, short_pieces_left_out=short, switching_steps_left_out=switches)
    if not xs:
        raise KoopocError(f"{src}: no piece of the record between gaps has {min_steps} steps of {dt} s "
                          f"with every state and input present")
    return Trajectories(xs, us, float(dt), state_names=states, input_names=inputs,
                        meta={"historian": report, "tags": dict(tags or {})})


def by_lineup(data: Trajectories, *, min_steps: int = 10) -> dict:
    """``data`` split wherever the line-up changes: a dict from each line-up (the tuple of the
    inputs that are not 0 over a step, i.e. the running stations' set points) to the Trajectories
    that ran it. Pieces with fewer than ``min_steps`` steps are left out. A model learned for one
    line-up is trained and judged on that line-up's data: a stopped station is bypassed, a change
    the inputs' values alone do not describe.

    Examples
    --------
    >>> import numpy as np, koopoc as kp
    >>> u = np.ones((1, 30, 2)); u[0, 20:, 1] = 0.0
    >>> parts = kp.data.historian.by_lineup(kp.Trajectories(np.zeros((1, 31, 1)), u, dt=1.0))
    >>> {k: v.n_samples for k, v in parts.items()}
    {('u0', 'u1'): 20, ('u0',): 10}
    """
    check_positive(min_steps, "min_steps", integer=True)
    pieces: dict = {}
    for x, u in zip(data.x_list, data.u_list):
        running = u != 0
        change = np.flatnonzero(np.any(running[1:] != running[:-1], axis=1)) + 1
        for a, b in zip(np.concatenate([[0], change]), np.concatenate([change, [len(u)]])):
            if b - a >= min_steps:
                key = tuple(n for n, on in zip(data.input_names, running[a]) if on)
                pieces.setdefault(key, ([], []))
                pieces[key][0].append(x[a:b + 1])
                pieces[key][1].append(u[a:b])
    meta = data.meta
    return {key: Trajectories(xs, us, data.dt, state_names=data.state_names, input_names=data.input_names,
                              state_units=data.state_units, input_units=data.input_units,
                              meta=dict(meta, lineup=list(key)))
            for key, (xs, us) in pieces.items()}
