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
non-numbers, bad timestamps   refused: a FileError naming the column, the row and the value
a tag missing from the file   refused, naming the tag and the model name it was mapped to
============================  ===================================================================

States are sampled at the grid instants k dt; the input of step k is the mean of the recorded set
points over [k dt, (k+1) dt) (equal to the set point itself when it held over the step).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ...errors import ArgumentError, FileError, KoopocError, check_positive
from ..trajectories import Trajectories


#: Cell texts that historians (PI, IP.21, PHD, ...) write where a tag had no good value; read as
#: missing samples, case and surrounding spaces ignored, and counted per column.
STATUS_STRINGS = ("I/O Timeout", "Bad Input", "Bad", "Bad Quality", "Comm Fail", "Calc Failed", "Configure",
                  "Scan Off", "Scan Timeout", "Shutdown", "No Data", "No Good Data", "Pt Created", "Over Range",
                  "Under Range", "Out of Serv", "Intf Shut", "Invalid Data", "Error")
#: A repair done to more than this share of the rows is also raised as a warning.
WARN_SHARE = 0.01


def _content_error(src: str, message: str) -> KoopocError:
    """The error for a historian whose content fails a check: a FileError for a file, an
    ArgumentError for a DataFrame the caller passed (``src`` is then ``"frame"``)."""
    return (ArgumentError if src == "frame" else FileError)(message)


def _load(source):
    import pandas as pd

    if isinstance(source, pd.DataFrame):
        return source.copy(), "frame"
    if not isinstance(source, (str, Path)):
        raise ArgumentError(f"source: expected a file path or a pandas DataFrame, got {type(source).__name__}")
    path = Path(source)
    if not path.exists():
        raise FileError(f"path: no historian file at {path}")
    try:
        if path.suffix == ".parquet":
            return pd.read_parquet(path), str(path)
        if path.suffix == ".csv":
            import csv

            with open(path, newline="") as f:
                header = next(csv.reader(f), [])
            df = pd.read_csv(path, dtype=str, keep_default_na=False)
            df.columns = header if len(header) == df.shape[1] else df.columns   # undo pandas' "name.1" renaming
            return df, str(path)
    except KoopocError:
        raise
    except Exception as exc:
        raise FileError(f"{path}: could not read the historian ({type(exc).__name__}: {exc})") from None
    raise FileError(f"path: expected a .csv or .parquet historian, got {path.name!r}")


def _clean_header(df, src) -> dict:
    """Strip spaces around column names (exports pad them); refuse names that then repeat.
    Returns {stripped: original} for the names that changed."""
    original = [str(c) for c in df.columns]
    stripped = [c.strip() for c in original]
    seen: dict = {}
    for i, name in enumerate(stripped):
        if name in seen:
            raise _content_error(src, f"{src}: columns {seen[name]} and {i} are both named {name!r}"
                                      f"{' (after stripping spaces)' if original[i] != name or original[seen[name]] != name else ''}; "
                                      "which one holds the tag is not known")
        seen[name] = i
    df.columns = stripped
    return {new: old for new, old in zip(stripped, original) if new != old}


def _columns(df, src, states, inputs, tags, time):
    """The file column of every state and input, checked against the file."""
    if time not in df.columns:
        raise _content_error(src, f"{src}: expected a time column {time!r}, got columns {list(df.columns)}")
    if tags is None:
        column_of = {}
    else:
        if not isinstance(tags, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in tags.items()):
            raise ArgumentError(f"tags: expected a dict of historian tag -> model name (strings), got {tags!r}")
        unknown = [t for t in tags if t not in df.columns]
        if unknown:
            raise _content_error(src, f"{src}: tags: tag {unknown[0]!r} (for {tags[unknown[0]]!r}) is not in the "
                                      f"historian; its columns are {list(df.columns)}")
        column_of = {}
        for tag, name in tags.items():
            if name in column_of:
                raise ArgumentError(f"tags: {name!r} is mapped from two tags, {column_of[name]!r} and {tag!r}")
            column_of[name] = tag
    cols = []
    for role, names in (("state", states), ("input", inputs)):
        for name in names:
            col = column_of.get(name, name)
            if col not in df.columns:
                raise _content_error(src, f"{src}: {role} {name!r}: expected a column {col!r} in the historian"
                                          f"{'' if tags is None else ' (or a tag mapped to it)'}, got columns "
                                          f"{list(df.columns)}")
            cols.append(col)
    return cols


_ZONE_TAIL = r"(?:\dZ|\d\s*[+-]\d\d(?::?\d\d)?)$"     # the end of a time with its zone


def timestamps(df, src, time: str, time_zone: str | None = None):
    """The time column as UTC timestamps.

    Times with a zone (``Z``, ``+01:00``) are converted to UTC. Times without one are local
    times of ``time_zone`` (an IANA name such as ``"Europe/Berlin"``, or ``"UTC"``), read with
    its daylight-saving rules: the repeated hour of an autumn change is told apart by its order
    in the file, a time that does not exist (the skipped spring hour) is refused. Without a
    ``time_zone`` such times are refused, as are columns that mix the two kinds.

    Parameters
    ----------
    df : pandas.DataFrame
        The historian's rows.
    src : str
        Where they came from, for error messages (a path, "frame").
    time : str
        The time column.
    time_zone : str, optional
        The IANA zone of times written without one.

    Returns
    -------
    pandas.Series
        The times as tz-aware UTC timestamps.
    """
    import pandas as pd

    raw = df[time]
    if isinstance(raw.dtype, pd.DatetimeTZDtype):
        return raw.dt.tz_convert("UTC")
    naive_dtype = pd.api.types.is_datetime64_dtype(raw)
    if naive_dtype:
        text, as_utc, aware = None, None, np.zeros(len(raw), bool)
    else:
        text = raw.astype(str).str.strip()
        as_utc = pd.to_datetime(text, utc=True, errors="coerce", format="ISO8601")   # parsed once: it is the
        bad = np.flatnonzero(as_utc.isna().to_numpy())                                 # answer for zoned times
        if bad.size:
            raise _content_error(src, f"{src}: column {time!r}, row {bad[0]}: expected an ISO 8601 timestamp, got "
                                      f"{raw.iloc[bad[0]]!r}")
        # a zone ends the text (Z, +01, +0100, +01:00) after a time; only the tail is searched (fast)
        aware = ((text.str.len() > 10) & text.str[-7:].str.contains(_ZONE_TAIL, regex=True)).to_numpy()
    if aware.any() and not aware.all():
        i, j = int(np.flatnonzero(aware)[0]), int(np.flatnonzero(~aware)[0])
        raise _content_error(src, f"{src}: column {time!r} mixes times with a zone (row {i}: {raw.iloc[i]!r}) and "
                                  f"without one (row {j}: {raw.iloc[j]!r}); give every time a zone, or none and a time_zone")
    if aware.all() and len(aware):
        ts = as_utc
    else:
        if time_zone is None:
            raise _content_error(src, f"{src}: column {time!r}: times without a zone (row 0: {raw.iloc[0]!r}); state the "
                                      "zone they were written in (time_zone='Europe/Berlin', or 'UTC'), so that "
                                      "daylight-saving changes are read right")
        ts = raw if naive_dtype else pd.to_datetime(text, errors="coerce", format="ISO8601")
    bad = np.flatnonzero(ts.isna().to_numpy())
    if bad.size:
        raise _content_error(src, f"{src}: column {time!r}, row {bad[0]}: expected an ISO 8601 timestamp, got "
                                  f"{raw.iloc[bad[0]]!r}")
    if not (aware.all() and len(aware)):
        try:
            ts = ts.dt.tz_localize(time_zone, ambiguous="infer", nonexistent="raise").dt.tz_convert("UTC")
        except (KeyError, ValueError) as exc:   # unknown zone; a time skipped or left ambiguous by a change
            message = str(exc).strip("'\"")
            raise _content_error(src, f"{src}: column {time!r} in time_zone {time_zone!r}: {message}") from None
    return ts


def _numbers(df, src, cols, status_strings) -> tuple[np.ndarray, dict]:
    """The columns as floats, empty and status cells missing; the status cells counted."""
    import pandas as pd

    statuses = {str(v).strip().lower() for v in status_strings}
    values = np.empty((len(df), len(cols)))
    counted = {}
    for j, col in enumerate(cols):
        raw = df[col]
        if np.iscomplexobj(raw.to_numpy()):
            raise _content_error(src, f"{src}: column {col!r}: expected real numbers, got complex values")
        if pd.api.types.is_numeric_dtype(raw) and not pd.api.types.is_bool_dtype(raw):   # no text to read
            column = raw.to_numpy(dtype=float, copy=True)
            infinite = np.flatnonzero(np.isinf(column))
            if infinite.size:
                raise _content_error(src, f"{src}: column {col!r}, row {infinite[0]}: expected a finite number, got "
                                          f"{raw.iloc[infinite[0]]!r}")
            values[:, j] = column
            continue
        num = pd.to_numeric(raw, errors="coerce")
        text = raw.astype(str).str.strip().str.lower()
        status = text.isin(statuses).to_numpy()
        missing = raw.isna().to_numpy() | text.isin(["", "nan", "null", "none"]).to_numpy() | status
        bad = np.flatnonzero(num.isna().to_numpy() & ~missing)
        if bad.size:
            raise _content_error(src, f"{src}: column {col!r}, row {bad[0]}: expected a number, an empty cell or a status "
                                      f"such as {status_strings[0]!r}, got {raw.iloc[bad[0]]!r}")
        column = num.to_numpy(dtype=float, copy=True)
        infinite = np.flatnonzero(np.isinf(column))
        if infinite.size:
            raise _content_error(src, f"{src}: column {col!r}, row {infinite[0]}: expected a finite number, got "
                                      f"{raw.iloc[infinite[0]]!r}")
        column[status] = np.nan
        if status.any():
            counted[col] = int(status.sum())
        values[:, j] = column
    return values, counted


def _runs(mask: np.ndarray):
    """(start, stop) of every maximal run of True in a 1-D boolean array."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def read(source, *, states, inputs, dt=None, tags=None, time: str = "time", time_zone: str | None = None,
         max_fill: float = 5.0, stuck_after: float | None = 120.0, stuck_input_after: float | None = 3600.0,
         min_steps: int = 10, status_strings=STATUS_STRINGS) -> Trajectories:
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
        Historian tag -> model name; without it the columns carry the model names. Spaces around
        the file's column names are ignored (the renaming is reported).
    time : str
        The name of the time column.
    time_zone : str, optional
        The IANA zone (``"Europe/Berlin"``, ``"UTC"``) of times written without one; needed for
        them, and then daylight-saving changes are read right. Times with a zone need none.
    max_fill : float
        Longest dropout (seconds) filled; longer gaps split the record.
    stuck_after : float or None
        A state repeating one exact value over this many seconds of samples (120 s: 120 samples
        at 1 s) or more is treated as missing there
        (a noisy sensor never repeats itself that long); None turns the check off, for noise-free
        records.
    stuck_input_after : float or None
        An input (set point) repeating one value this long is flagged in the report
        (``stuck_inputs``) but kept: a set point may truly hold for hours, so a person decides.
    min_steps : int
        Pieces between gaps with fewer grid steps are left out (counted in the report).
    status_strings : sequence of str
        Cell texts read as missing samples (counted per column in ``status_cells``); by default
        :data:`STATUS_STRINGS`, what common historians write for a bad value.

    Returns
    -------
    Trajectories
        One trajectory per piece between gaps; ``meta["historian"]`` reports every repair (counts,
        the stuck runs and gaps with their times, the pieces' start and end).

    Examples
    --------
    >>> import numpy as np, pandas as pd, koopoc as kp
    >>> frame = pd.DataFrame({"time": pd.date_range("2026-03-01", periods=600, freq="s", tz="UTC"),
    ...                       "FLOW": np.linspace(800.0, 830.0, 600), "SPEED_SP": 50.0})
    >>> frame = pd.concat([frame, frame.iloc[[7]]])       # a row sent twice
    >>> data = kp.data.historian.read(frame, states=["flow"], inputs=["f"],
    ...                               tags={"FLOW": "flow", "SPEED_SP": "f"}, dt=10)
    >>> data.dt, data.n_samples, data.meta["historian"]["duplicates"]
    (10.0, 59, 1)
    """
    states, inputs = ([c] if isinstance(c, str) else list(c) for c in (states, inputs))
    if not states:
        raise ArgumentError("states: expected at least one state name, got none")
    check_positive(max_fill, "max_fill")
    if stuck_after is not None:
        check_positive(stuck_after, "stuck_after")
    check_positive(min_steps, "min_steps", integer=True)
    if stuck_input_after is not None:
        check_positive(stuck_input_after, "stuck_input_after")
    if isinstance(status_strings, str) or not all(isinstance(v, str) for v in status_strings):
        raise ArgumentError(f"status_strings: expected a sequence of strings, got {status_strings!r}")
    if not isinstance(time, str):
        raise ArgumentError(f"time: expected the time column's name, got {type(time).__name__}")
    df, src = _load(source)
    if len(df) < 2:
        raise _content_error(src, f"{src}: expected at least two rows, got {len(df)}")
    renamed = _clean_header(df, src)
    cols = _columns(df, src, states, inputs, tags, time.strip())
    ts = timestamps(df, src, time.strip(), time_zone)
    values, status_cells = _numbers(df, src, cols, tuple(status_strings))
    seconds = (ts - ts.min()).dt.total_seconds().to_numpy()
    report = {"source": src, "rows": int(len(df)), "renamed_columns": renamed, "status_cells": status_cells,
              "time_zone": time_zone, "out_of_order": int(np.sum(np.diff(seconds) < 0))}

    # repeated timestamps: the last written wins
    import pandas as pd

    repeated = pd.Series(seconds).duplicated(keep="last").to_numpy()
    kept_of = pd.Series(np.arange(len(seconds))).groupby(seconds).transform("last").to_numpy()
    disagree = [i for i in np.flatnonzero(repeated)
                if not np.array_equal(values[i], values[kept_of[i]], equal_nan=True)]
    report.update(duplicates=int(repeated.sum()), conflicting_duplicates=len(disagree))
    seconds, values = seconds[~repeated], values[~repeated]
    kept_rows = np.flatnonzero(~repeated)
    order = np.argsort(seconds, kind="stable")
    seconds, values = seconds[order], values[order]

    period = float(np.median(np.diff(seconds)))
    if period <= 0:
        raise _content_error(src, f"{src}: column {time!r}: cannot infer the sampling period from the timestamps")
    if dt is None:
        dt = period
    check_positive(dt, "dt")
    stride = int(round(dt / period))
    if stride < 1 or abs(stride * period - dt) > 1e-6 * dt:
        raise ArgumentError(f"dt: expected a whole multiple of the historian's period {period:g} s, got {dt}")
    instants = int(np.rint(seconds.max() / period)) + 1
    if instants > max(20 * len(seconds), 100_000):     # a grid mostly of holes: one row's time is wrong
        far = int(np.argmax(np.abs(seconds - np.median(seconds))))
        raise _content_error(src, f"{src}: column {time!r}: {len(seconds)} rows spread over {seconds.max():.4g} s at a "
                                  f"{period:g} s period ({instants} instants); the time of row {kept_rows[order][far]} "
                                  f"({df[time.strip()].iloc[kept_rows[order][far]]!r}) lies far from the others")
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
    report["stuck_inputs"] = []
    hold_input = np.inf if stuck_input_after is None else int(np.ceil(stuck_input_after / period))
    for j in range(n_states, len(cols)):
        column = grid[:, j]
        same = np.concatenate([[False], column[1:] == column[:-1]])
        report["stuck_inputs"] += [{"tag": cols[j], "start": stamp(a - 1), "end": stamp(b - 1)}
                                   for a, b in _runs(same) if b - a + 1 >= hold_input]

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
    _warn_large_repairs(report, src)
    if not xs:
        raise _content_error(src, f"{src}: no piece of the record between gaps has {min_steps} steps of {dt} s "
                                  f"with every state and input present")
    return Trajectories(xs, us, float(dt), state_names=states, input_names=inputs,
                        meta={"historian": report, "tags": dict(tags or {})})


def _warn_large_repairs(report: dict, src) -> None:
    """Warn (beside the counts in the report) when a repair touched more than WARN_SHARE of the rows."""
    import warnings

    rows = max(report["rows"], 1)
    counts = {"repeated timestamps": report["duplicates"], "rows out of order": report["out_of_order"],
              "samples moved to the grid": report["snapped"],
              "filled samples": sum(report["filled"].values()), "status cells": sum(report["status_cells"].values())}
    large = {what: n for what, n in counts.items() if n > WARN_SHARE * rows}
    if large:
        warnings.warn(f"{src}: large repairs in the historian ({', '.join(f'{n} {w}' for w, n in large.items())} "
                      f"of {rows} rows); see meta['historian']", stacklevel=3)


def by_lineup(data: Trajectories, *, min_steps: int = 10) -> dict:
    """``data`` split wherever the line-up changes: a dict from each line-up (the tuple of the
    inputs that are not 0 over a step, i.e. the running stations' set points) to the Trajectories
    that ran it. Pieces with fewer than ``min_steps`` steps are left out. A model learned for one
    line-up is trained and judged on that line-up's data: a stopped station is bypassed, a change
    the inputs' values alone do not describe.

    Parameters
    ----------
    data : Trajectories
        Data whose inputs are the stations' set points (0 for a stopped station).
    min_steps : int, default 10
        The shortest piece kept, in steps.

    Returns
    -------
    dict
        {running inputs' names: Trajectories}.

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
