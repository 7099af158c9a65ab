"""Steady-state dispatch of a pump pipeline: the cheapest station line-up and speeds for a flow.

At steady state every segment of a :class:`~koopoc.pipeline.Pipeline` carries the same flow Q, and the
stations' heads must balance friction, elevation and the terminal pressure. For a delivery flow Q
this is, for each line-up (which stations run), a small NLP over the running stations' speeds::

    minimise    sum_i P_i(f_i, Q)                       shaft power, kW
    subject to  terminal head from the stations = the terminal's held head
                Pd_i <= MAOP,  Ps_i >= min_suction     at every station
                f_min_i <= f_i <= f_max_i               running stations; stopped ones bypassed

solved with IPOPT from the line-up's common-frequency point; the cheapest feasible line-up wins.
This is the ceiling an MPC's energy is judged against, and a tool an operator uses on its own (:func:`optimal`).
The operator's own rule, one common frequency for all running stations, is :func:`common_frequency`.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.optimize import brentq

from ..defaults import IPOPT_QUIET
from ..errors import ArgumentError, KoopocError, check_positive


@dataclass(frozen=True)
class Dispatch:
    """A steady operating point: the delivery ``flow`` (m^3/h), the speed set points ``f`` (Hz, 0 =
    stopped), the total shaft ``power`` (kW), every station's suction and discharge pressure (kPa),
    and its state. ``lineups`` lists, for :func:`optimal`, every line-up tried: (running station
    names, power in kW or None, IPOPT's status).

    Parameters
    ----------
    flow : float
        Delivery flow in m^3/h.
    f : ndarray, shape (n_stations,)
        Speed set points in Hz, 0 for a stopped station.
    power : float
        Total shaft power in kW.
    suction, discharge : ndarray, shape (n_stations,)
        Each station's suction and discharge pressure in kPa.
    state : ndarray
        The line's steady state.
    lineups : tuple, optional
        For :func:`optimal`: every line-up tried, as (running station names, power in kW or None,
        IPOPT's status).
    """

    flow: float
    f: np.ndarray
    power: float
    suction: np.ndarray
    discharge: np.ndarray
    state: np.ndarray
    lineups: tuple = ()


def _operating_point(line, f, flow: float, lineups=()) -> Dispatch:
    x = line.steady_state(f)
    y = line.outputs(x)
    if abs(y["delivery_flow"] - flow) > 1e-3 * max(flow, 1.0):
        raise KoopocError(f"internal: the steady state at f={np.round(f, 3).tolist()} carries "
                          f"{y['delivery_flow']:.3f} m3/h, not the dispatched {flow:.3f}")
    return Dispatch(flow=y["delivery_flow"], f=np.asarray(f, dtype=float), power=y["power"],
                    suction=np.array([y[s.names.suction] for s in line.stations]),
                    discharge=np.array([y[s.names.discharge] for s in line.stations]), state=x, lineups=tuple(lineups))


def _check_flow(flow) -> float:
    check_positive(flow, "flow")
    return float(flow)


def common_frequency(line, flow, running=None) -> Dispatch:
    """The operator's rule at steady state: every running station at one frequency, the one that
    delivers ``flow`` (m^3/h). ``running`` names the running stations (default all).

    Raises a KoopocError when no frequency within every running station's range delivers the flow.

    Parameters
    ----------
    line : Pipeline
        The line (:class:`koopoc.pipeline.Pipeline`).
    flow : float
        Delivery flow in m^3/h.
    running : sequence of str, optional
        Names of the running stations (default all).

    Returns
    -------
    Dispatch

    Examples
    --------
    >>> import koopoc as kp
    >>> line = kp.pipeline.Pipeline()
    >>> round(float(kp.pipeline.dispatch.common_frequency(line, 900.0).f[0]), 2)
    51.41
    """
    flow = _check_flow(flow)
    mask = running_mask(line, running)
    lo = max(s.f_min for s, on in zip(line.stations, mask) if on)
    hi = min(s.f_max for s, on in zip(line.stations, mask) if on)
    speeds = lambda c: np.where(mask, c, 0.0)
    imbalance = lambda c: float(line.head_imbalance(speeds(c), flow))
    if imbalance(hi) < 0:
        raise ArgumentError(f"flow: {flow:.1f} m3/h is above what stations {_names(line, mask)} deliver at "
                            f"their common maximum {hi} Hz ({_max_flow(line, speeds(hi)):.1f} m3/h)")
    if imbalance(lo) > 0:
        raise ArgumentError(f"flow: {flow:.1f} m3/h is below what stations {_names(line, mask)} deliver at "
                            f"their common minimum {lo} Hz ({_max_flow(line, speeds(lo)):.1f} m3/h)")
    return _operating_point(line, speeds(brentq(imbalance, lo, hi, xtol=1e-10)), flow)


def optimal(line, flow, *, lineups=None) -> Dispatch:
    """The cheapest steady line-up and speeds that deliver ``flow`` (m^3/h) within the line's MAOP
    and minimum suction pressure.

    ``lineups``: the candidate sets of running stations (sequences of names); default every
    non-empty subset. Each one's NLP starts from its common-frequency point where that exists, else
    from mid-range speeds. Raises a KoopocError naming the highest deliverable flow when none of
    them delivers ``flow``.

    Parameters
    ----------
    line : Pipeline
        The line (:class:`koopoc.pipeline.Pipeline`).
    flow : float
        Delivery flow in m^3/h.
    lineups : sequence of sequence of str, optional
        Candidate sets of running stations (default every non-empty subset).

    Returns
    -------
    Dispatch

    Examples
    --------
    >>> import koopoc as kp
    >>> line = kp.pipeline.Pipeline()
    >>> best = kp.pipeline.dispatch.optimal(line, 900.0)
    >>> best.power <= kp.pipeline.dispatch.common_frequency(line, 900.0).power
    True
    """
    flow = _check_flow(flow)
    names = [s.name for s in line.stations]
    if lineups is None:
        masks = [np.array(m, dtype=bool) for m in itertools.product((True, False), repeat=line.n_stations)
                 if any(m)]
    else:
        masks = [running_mask(line, lineup) for lineup in lineups]
    best, tried = None, []
    for mask in masks:
        f, power, status = _solve_lineup(line, flow, mask)
        tried.append((tuple(n for n, on in zip(names, mask) if on), power, status))
        if f is not None and (best is None or power < best[1]):
            best = (f, power)
    if best is None:
        low, high = deliverable_range(line)
        raise ArgumentError(f"flow: no line-up delivers {flow:.1f} m3/h within the MAOP ({line.maop} kPa) "
                            f"and the minimum suction ({line.min_suction} kPa); the line delivers "
                            f"{low:.1f} to {high:.1f} m3/h")
    return _operating_point(line, best[0], flow, tried)


def optimal_energy(line, flows, *, dt: float = 1.0, resolution: float = 10.0, cache: dict | None = None) -> float:
    """The energy (kWh) the line would use at its steady optimum for a flow record: the sum over the
    samples ``flows`` (m^3/h, one every ``dt`` seconds) of :func:`optimal`'s power at each flow,
    interpolated linearly between optima at the record's lowest and highest flows and the multiples
    of ``resolution`` m^3/h between them.
    A controller's energy over the same record, against this, counts its transients too.
    ``cache``, a dict {flow: power}, keeps the optima solved for other records of the same line.
    Raises a KoopocError (from :func:`optimal`) when the record holds a flow no line-up delivers.

    Parameters
    ----------
    line : Pipeline
        The line (:class:`koopoc.pipeline.Pipeline`).
    flows : array_like
        The delivered flow in m^3/h, one sample every ``dt`` seconds.
    dt : float, default 1.0
        Seconds between samples.
    resolution : float, default 10.0
        Spacing in m^3/h of the flows the optimum is solved at.
    cache : dict, optional
        {flow: power} of optima already solved for this line; filled in.

    Returns
    -------
    float
        Energy in kWh.

    Examples
    --------
    >>> import koopoc as kp
    >>> line = kp.pipeline.Pipeline()
    >>> kwh = kp.pipeline.dispatch.optimal_energy(line, [800.0] * 3600)
    >>> round(kwh) == round(kp.pipeline.dispatch.optimal(line, 800.0).power)
    True
    """
    check_positive(dt, "dt")
    check_positive(resolution, "resolution")
    flows = np.asarray(flows, dtype=float).reshape(-1)
    if flows.size == 0 or not np.all(np.isfinite(flows)) or np.any(flows <= 0):
        raise ArgumentError(f"flows: expected positive finite flows (m3/h), got {flows.size} values with "
                            f"minimum {flows.min() if flows.size else None}")
    low, high = flows.min(), flows.max()     # the record's own ends: no optimum beyond what it delivered
    inside = np.arange(np.ceil(low / resolution), np.floor(high / resolution) + 1) * resolution
    grid = np.unique(np.concatenate([[low], inside, [high]]))
    cache = {} if cache is None else cache
    for q in grid:
        if float(q) not in cache:
            cache[float(q)] = optimal(line, float(q)).power
    power = np.array([cache[float(q)] for q in grid])
    return float(np.interp(flows, grid, power).sum() * dt / 3600)


def deliverable_range(line, running=None) -> tuple[float, float]:
    """The lowest and highest steady flows (m^3/h) that the line-up ``running`` (default: the best
    line-up for each end) delivers within the MAOP and minimum suction, each station free to take
    its own speed. Raises a KoopocError when it delivers none.

    Parameters
    ----------
    line : Pipeline
        The line (:class:`koopoc.pipeline.Pipeline`).
    running : sequence of str, optional
        Names of the running stations (default: the best line-up for each end).

    Returns
    -------
    tuple of float
        (lowest, highest) in m^3/h.
    """
    masks = [running_mask(line, running)] if running is not None else \
        [np.array(m, dtype=bool) for m in itertools.product((True, False), repeat=line.n_stations) if any(m)]
    ends = []
    for sense in (1.0, -1.0):
        flows = [_extreme_flow(line, mask, sense) for mask in masks]
        flows = [q for q in flows if q is not None]
        if not flows:
            raise ArgumentError(f"running: stations {running or 'in any line-up'} deliver no flow within the "
                                "pressure limits")
        ends.append(min(flows) if sense > 0 else max(flows))
    return ends[0], ends[1]


def max_flow(line, running=None) -> float:
    """The highest steady flow (m^3/h) within the limits: ``deliverable_range(...)[1]``.

    Parameters
    ----------
    line : Pipeline
        The line (:class:`koopoc.pipeline.Pipeline`).
    running : sequence of str, optional
        Names of the running stations (default: the best line-up).

    Returns
    -------
    float
    """
    return deliverable_range(line, running)[1]


def _extreme_flow(line, mask, sense):
    f, _, _ = _solve_lineup(line, None, mask, sense)
    return None if f is None else float(line.outputs(line.steady_state(f))["delivery_flow"])


def _solve_lineup(line, flow, mask, sense=-1.0):
    """IPOPT on one line-up: minimum power at ``flow``, or, when ``flow`` is None, the flow's
    minimum (sense 1) or maximum (sense -1).
    Returns (speeds or None, power or None, status); a solution is kept only when IPOPT succeeded
    and the steady state at its speeds meets the limits."""
    nlp = _lineup_nlp(line, mask, flow is not None, sense)
    running, lo, hi, opti, fr, q = nlp["running"], nlp["lo"], nlp["hi"], nlp["opti"], nlp["fr"], nlp["q"]
    if flow is not None:
        opti.set_value(q, flow)
    for name, holds in nlp["fixed_limits"]:     # a stopped station's pressures, set by the flow alone
        if not float(holds(0.0 if flow is None else flow)):
            return None, None, f"pressure limit at {name} broken whatever the speeds"
    if flow is None:
        opti.set_initial(q, 500.0)
    opti.set_initial(fr, _starting_speeds(line, flow, mask, lo, hi))
    try:
        sol = opti.solve()
    except RuntimeError:
        return None, None, opti.stats()["return_status"]
    f = np.zeros(line.n_stations)
    value = np.asarray(sol.value(fr)).reshape(-1)
    if np.any(value < lo - 1e-6) or np.any(value > hi + 1e-6):
        return None, None, "speeds outside their ranges at the solution"
    f[running] = np.clip(value, lo, hi)  # within IPOPT's bound relaxation (1e-8 relative)
    q_value = flow if flow is not None else float(sol.value(q))
    if not _meets_limits(line, f, q_value):
        return None, None, "limits not met at the solution"
    return f, float(sol.value(nlp["power"])), opti.stats()["return_status"]


_NLPS: dict = {}   # (line's steady-state data, line-up, flow fixed?, sense) -> its NLP, built once a process


def _lineup_nlp(line, mask, fixed, sense):
    """One line-up's NLP, built on first use and kept for every line with the same stations,
    segments and parameters (what the steady state depends on; the sampling time does not): the
    flow a parameter (set by each solve) when ``fixed``, else a variable whose minimum (sense 1)
    or maximum (-1) is sought. A pressure limit that the speeds cannot move (a stopped station's
    at a fixed flow) is no constraint: it is kept as a Function of the flow, checked before each
    solve."""
    key = (type(line), line.stations, line.segments, tuple(sorted(line.params.items())))
    built = _NLPS.setdefault(key, {})
    key = (tuple(bool(m) for m in mask), fixed, None if fixed else sense)
    if key in built:
        return built[key]
    running = np.flatnonzero(mask)
    lo = np.array([line.stations[i].f_min for i in running])
    hi = np.array([line.stations[i].f_max for i in running])
    opti = ca.Opti()
    fr = opti.variable(len(running))
    speeds = ca.vertcat(*[fr[list(running).index(i)] if on else 0 for i, on in enumerate(mask)])
    q = opti.parameter() if fixed else opti.variable()
    heads, gains = line.steady_heads(speeds, q)
    terminal = line.head_imbalance(speeds, q)
    opti.subject_to(terminal == 0)
    opti.subject_to(opti.bounded(lo, fr, hi))
    kpm = line._kpa_per_m
    fixed_limits = []
    for j, st in enumerate(line.stations):
        suction = (heads[j] - st.elevation) * kpm
        limits = [(suction + gains[j] * kpm) / line.maop <= 1] + ([suction / line.min_suction >= 1] if j else [])
        for limit in limits:
            if not ca.depends_on(limit, fr) and not (not fixed and ca.depends_on(limit, q)):
                fixed_limits.append((st.name, ca.Function("limit", [q], [limit])))
            else:
                opti.subject_to(limit)
    power = sum(line.pump_power(line.stations[i], speeds[i], q / 3600.0) for i in running)
    if fixed:
        opti.minimize(power / 1e3)
    else:
        opti.subject_to(q >= 0)
        opti.minimize(sense * q / 100.0)
    opti.solver("ipopt", {"print_time": False}, {**IPOPT_QUIET, "max_iter": 200, "tol": 1e-10})
    built[key] = dict(running=running, lo=lo, hi=hi, opti=opti, fr=fr, q=q, power=power, fixed_limits=fixed_limits)
    return built[key]


def _meets_limits(line, f, flow) -> bool:
    try:
        point = line.outputs(line.steady_state(f))
    except KoopocError:
        return False
    tol = 1e-6 * line.maop
    return (abs(point["delivery_flow"] - flow) <= 1e-3 * max(flow, 1.0)
            and all(point[s.names.discharge] <= line.maop + tol for s in line.stations)
            and all(point[s.names.suction] >= line.min_suction - tol for s in line.stations[1:]))


def _starting_speeds(line, flow, mask, lo, hi) -> np.ndarray:
    if flow is not None:
        try:
            return common_frequency(line, flow, running=_names(line, mask)).f[mask]
        except KoopocError:
            pass
    return (lo + hi) / 2


def running_mask(line, running) -> np.ndarray:
    """A boolean per station of ``line``: True for those named in ``running`` (all for None).

    The schedule controllers, which know their stations by name rather than by a line, use
    ``koopoc.pipeline.control.schedule_mpc.running_mask_of_names``.

    Parameters
    ----------
    line : Pipeline
        The line (:class:`koopoc.pipeline.Pipeline`).
    running : sequence of str or None
        Names of the running stations; None for all.

    Returns
    -------
    ndarray of bool
    """
    names = [s.name for s in line.stations]
    if running is None:
        return np.ones(line.n_stations, dtype=bool)
    running = [running] if isinstance(running, str) else list(running)
    unknown = [r for r in running if r not in names]
    if unknown or not running:
        raise ArgumentError(f"running: expected a non-empty list of station names from {names}, got {running}")
    return np.array([n in running for n in names])


def _names(line, mask) -> list[str]:
    return [s.name for s, on in zip(line.stations, mask) if on]


def _max_flow(line, f) -> float:
    try:
        return float(line.outputs(line.steady_state(f))["delivery_flow"])
    except KoopocError:
        return 0.0
